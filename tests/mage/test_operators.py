"""Operators: Laplacian, eigenbasis, gradients, point clouds, cache, safeguards."""

from __future__ import annotations

import numpy as np
import pytest

from mi_lego.mage import operators as O


def grid(n: int = 15, jitter: float = 0.0, seed: int = 0):
    """Flat triangulated n x n grid in the z = 0 plane, [0, 1]^2: verts (n^2, 3), faces."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    if jitter:
        rng = np.random.default_rng(seed)
        inner = ((v[:, 0] > 0) & (v[:, 0] < 1) & (v[:, 1] > 0) & (v[:, 1] < 1))
        v[inner, :2] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) / (n - 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    interior = np.where(((v[:, 0] > 1e-9) & (v[:, 0] < 1 - 1e-9) & (v[:, 1] > 1e-9) & (v[:, 1] < 1 - 1e-9)))[0]
    return v, f, interior


def sphere(subdiv: int = 3):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdiv)
    return np.asarray(s.vertices), np.asarray(s.faces, np.int64)


def test_laplacian_kills_linear_functions_on_flat_grid():
    v, f, interior = grid(15, jitter=0.3)
    L, mass = O.laplacian_and_mass(v, f)
    for fn in (v[:, 0], 2 * v[:, 1] - 0.5 * v[:, 0] + 3):
        assert np.abs((L @ fn)[interior]).max() < 1e-8
    assert abs(mass.sum() - 1.0) < 1e-6  # total area of the unit square
    assert abs(L.sum()) < 1e-8 and (L.diagonal() > 0).all()


def test_sphere_eigenvalues_follow_l_l_plus_1():
    v, f = sphere(3)  # 642 vertices: dense path
    L, mass = O.laplacian_and_mass(v, f)
    evals, evecs = O.eigenbasis(L, mass, 20)  # ARPACK may swap the last member of a degenerate cluster
    assert abs(evals[0]) < 1e-6
    np.testing.assert_allclose(evals[1:4], 2.0, rtol=0.03)
    np.testing.assert_allclose(evals[4:9], 6.0, rtol=0.03)
    np.testing.assert_allclose(evals[9:16], 12.0, rtol=0.05)
    gram = evecs.T @ (mass[:, None] * evecs)
    np.testing.assert_allclose(gram, np.eye(20), atol=1e-6)


def test_sparse_eigensolver_agrees_with_dense():
    v, f = sphere(4)  # 2562 vertices: ARPACK path
    L, mass = O.laplacian_and_mass(v, f)
    evals, evecs = O.eigenbasis(L, mass, 12)
    np.testing.assert_allclose(evals[1:4], 2.0, rtol=0.01)
    np.testing.assert_allclose(evals[4:9], 6.0, rtol=0.01)
    assert np.abs(evecs.T @ (mass[:, None] * evecs) - np.eye(12)).max() < 1e-5


def test_eigensolve_retries_with_larger_shift(monkeypatch):
    import scipy.sparse.linalg as sla

    v, f = sphere(4)
    L, mass = O.laplacian_and_mass(v, f)
    real, shifts = sla.eigsh, []

    def flaky(A, **kw):
        shifts.append(-kw["sigma"])
        if len(shifts) < 3:
            raise RuntimeError("factor is exactly singular")
        return real(A, **kw)

    monkeypatch.setattr(sla, "eigsh", flaky)
    evals, _ = O.eigenbasis(L, mass, 8)
    assert shifts == pytest.approx([1e-8, 1e-7, 1e-6])
    np.testing.assert_allclose(evals[1:4], 2.0, rtol=0.01)

    def broken(A, **kw):
        raise RuntimeError("always")

    monkeypatch.setattr(sla, "eigsh", broken)
    with pytest.raises(O.OperatorError, match="eigensolve failed after 5 tries"):
        O.eigenbasis(L, mass, 8)


def test_gradient_of_linear_field_on_grid():
    v, f, interior = grid(12, jitter=0.2, seed=1)
    ops = O.compute_operators(v, f, k_eig=8)
    fn = 3 * v[:, 0] - 2 * v[:, 1]
    gx, gy = ops.grad_x @ fn, ops.grad_y @ fn
    world = gx[:, None] * ops.frames[:, 0] + gy[:, None] * ops.frames[:, 1]
    np.testing.assert_allclose(world[interior], np.tile([3.0, -2.0, 0.0], (len(interior), 1)), atol=5e-3)  # eps_reg bias ~1e-3
    # normals of the flat grid: +z (counter-clockwise seen from +z)
    np.testing.assert_allclose(ops.frames[:, 2], np.tile([0, 0, 1.0], (len(v), 1)), atol=1e-6)


def test_point_cloud_operators():
    v, f = sphere(4)
    ops = O.compute_operators(v, None, k_eig=9)
    np.testing.assert_allclose(ops.evals[1:4], 2.0, rtol=0.08)
    np.testing.assert_allclose(ops.evals[4:9], 6.0, rtol=0.08)
    # PCA normals, oriented outward
    assert (np.sum(ops.frames[:, 2] * v, 1) > 0.99).all()
    # gradient of z on the unit sphere: (e_z - n n_z), tangential
    fn = v[:, 2]
    world = (ops.grad_x @ fn)[:, None] * ops.frames[:, 0] + (ops.grad_y @ fn)[:, None] * ops.frames[:, 1]
    expect = np.array([0, 0, 1.0]) - v * v[:, 2:3]
    assert np.median(np.linalg.norm(world - expect, axis=1)) < 0.05


def test_nan_and_bad_input_raise_clear_errors():
    v, f = sphere(2)
    bad = v.copy()
    bad[5, 1] = np.nan
    with pytest.raises(O.OperatorError, match="NaN"):
        O.compute_operators(bad, f, k_eig=8)
    with pytest.raises(O.OperatorError, match="NaN"):
        O.get_operators(bad, None, k_eig=8, use_cache=False)
    with pytest.raises(O.OperatorError, match="outside"):
        O.compute_operators(v, f + len(v), k_eig=8)


def test_cache_hit_returns_identical_arrays(tmp_path, monkeypatch):
    v, f = sphere(2)
    a = O.get_operators(v, f, k_eig=8, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob(".*tmp*"))

    def fail(*a, **k):
        raise AssertionError("recomputed despite a cache hit")

    monkeypatch.setattr(O, "compute_operators", fail)
    b = O.get_operators(v, f, k_eig=8, cache_dir=tmp_path)
    for name in ("mass", "evals", "evecs", "frames"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    for name in ("L", "grad_x", "grad_y"):
        assert (getattr(a, name) != getattr(b, name)).nnz == 0
    # another k or another geometry is another entry
    monkeypatch.undo()
    O.get_operators(v * 1.01, f, k_eig=8, cache_dir=tmp_path)
    O.get_operators(v, f, k_eig=6, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 3
    # a torn cache file is recomputed, not trusted
    files[0].write_bytes(b"garbage")
    c = O.get_operators(v, f, k_eig=8, cache_dir=tmp_path)
    assert np.array_equal(a.evecs, c.evecs)


def test_eigenbasis_does_not_depend_on_earlier_arpack_calls():
    """ARPACK's default start vector comes from a generator that every ARPACK call advances;
    eigenbasis passes its own, so the same mesh gives bit-identical eigenpairs whatever ran
    before (above the dense-solver size)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    v, f = sphere(4)
    assert len(v) > 600  # the ARPACK path, not the dense one
    a = O.compute_operators(v, f, k_eig=12)
    m = sp.random(800, 800, density=0.01, random_state=6)
    sla.eigsh((m + m.T + sp.eye(800) * 5).tocsc(), k=6, v0=None)  # advance ARPACK's generator
    b = O.compute_operators(v, f, k_eig=12)
    np.testing.assert_array_equal(a.evals, b.evals)
    np.testing.assert_array_equal(a.evecs, b.evecs)
