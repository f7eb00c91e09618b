"""The one source of normals, surface samples and Laplacians (mi_lego.mesh.normals / sampling / laplacian)."""

import numpy as np
import pytest
import torch

from mi_lego.mesh import (knn, laplacian, pca_normals, sample_points, sample_surface, surface_samples,
                          vertex_normals, vertex_normals_np)
from mi_lego.testing import icosphere


@pytest.fixture(scope="module")
def sphere():
    v, f = icosphere(3, radius=1.0, center=(0, 0, 0))
    return v.astype(np.float64), f


def test_vertex_normals_numpy_match_torch_and_point_outward(sphere):
    v, f = sphere
    n = vertex_normals_np(v, f)
    assert np.allclose(n, vertex_normals(torch.from_numpy(v), torch.from_numpy(f))[0].numpy(), atol=1e-12)
    assert (np.einsum("nd,nd->n", n, v) > 0.99).all()  # the unit sphere's normal is the position
    cloud = vertex_normals_np(v, None)  # PCA, oriented away from the centroid
    assert (np.einsum("nd,nd->n", cloud, v) > 0.95).all()


def test_degenerate_vertices_are_an_explicit_choice(sphere):
    v, f = sphere
    v = np.concatenate([v, [[0.0, 0.0, 1.02]]])  # an isolated vertex: its face normals sum to zero
    up = vertex_normals_np(v, f, degenerate="up")
    pca = vertex_normals_np(v, f, degenerate="pca")
    assert np.array_equal(up[-1], [0, 0, 1]) and np.isclose(np.linalg.norm(pca[-1]), 1)
    assert np.array_equal(up[:-1], pca[:-1])
    with pytest.raises(ValueError, match="degenerate"):
        vertex_normals_np(v, f, degenerate="zero")


def test_pca_solvers_agree_up_to_sign(sphere):
    v, _ = sphere
    nb = knn(v, 12)
    assert nb.shape == (len(v), 12) and not (nb == np.arange(len(v))[:, None]).any()  # other points only
    a, b = pca_normals(v, nb, "eigh"), pca_normals(v, nb, "svd")
    assert np.allclose(np.abs(np.einsum("nd,nd->n", a, b)), 1, atol=1e-9)
    q = knn(v, 5, query=v[:3])
    assert np.array_equal(q[:, 0], [0, 1, 2])  # a query point that is in the cloud finds itself first


@pytest.mark.parametrize("method", ["torch", "numpy", "trimesh"])
def test_surface_samples_lie_on_the_surface_and_are_seeded(sphere, method):
    v, f = sphere
    pts, fi, nrm = surface_samples(v, f, 500, seed=3, method=method, normals=True)
    again, fi2 = surface_samples(v, f, 500, seed=3, method=method)
    assert pts.shape == (500, 3) and np.array_equal(pts, again) and np.array_equal(fi, fi2)
    assert not np.array_equal(pts, surface_samples(v, f, 500, seed=4, method=method)[0])
    a, b, c = (v[f[fi, k]] for k in range(3))
    plane = np.cross(b - a, c - a)
    assert np.abs(np.einsum("nd,nd->n", pts - a, plane)).max() < 1e-8  # in its face's plane (torch: float32 weights)
    assert np.allclose(np.abs(np.einsum("nd,nd->n", nrm, plane / np.linalg.norm(plane, axis=1, keepdims=True))), 1)
    assert np.linalg.norm(pts, axis=1).min() > 0.98  # inside the triangles (the polyhedron hugs the sphere)


def test_cloud_subset_and_the_torch_sampler(sphere):
    v, f = sphere
    sub, fi = surface_samples(v, None, 100, seed=0)
    assert fi is None and len(sub) == 100 and len({tuple(p) for p in sub}) == 100
    assert all(any(np.array_equal(p, q) for q in v) for p in sub[:5])
    assert surface_samples(v, None, 10_000)[0] is not None and len(surface_samples(v, None, 10_000)[0]) == len(v)
    g = torch.Generator().manual_seed(0)
    fi, bary = sample_surface(torch.from_numpy(v).float(), torch.from_numpy(f), 1000, generator=g)
    assert (bary >= 0).all() and torch.allclose(bary.sum(1), torch.ones(1000))
    assert sample_points(v, f, 50, seed=1).dtype == np.float32
    with pytest.raises(ValueError, match="method"):
        surface_samples(v, f, 5, method="poisson")


@pytest.mark.parametrize("kind", ["robust", "cotan", "uniform"])
def test_laplacians_are_psd_with_constant_null_space(sphere, kind):
    v, f = sphere
    L, mass = laplacian(v, f, kind)
    dense = L.toarray()
    assert np.allclose(dense, dense.T) and np.abs(dense @ np.ones(len(v))).max() < 1e-9
    assert np.linalg.eigvalsh(dense).min() > -1e-9 and (np.diag(dense) > 0).all()
    assert mass.shape == (len(v),) and (mass > 0).all()
    if kind != "uniform":
        assert mass.sum() == pytest.approx(4 * np.pi, rel=0.01)  # the sphere's area
        # L x / mass is the mean-curvature normal: 2 x on the unit sphere (robust's intrinsic
        # Delaunay triangulation differs from the mesh's, so only on average)
        hn = (dense @ v) / mass[:, None]
        assert np.einsum("nd,nd->n", hn, v).mean() == pytest.approx(2, abs=0.01)
        if kind == "cotan":
            assert np.abs(hn - 2 * v).max() < 0.05


def test_uniform_laplacian_is_degree_minus_adjacency(sphere):
    v, f = sphere
    L, mass = laplacian(len(v), f, "uniform")
    assert np.array_equal(mass, np.ones(len(v)))
    d = np.diag(L.toarray())
    assert set(d.tolist()) == {5.0, 6.0}  # icosphere valences
    assert L.toarray()[f[0, 0], f[0, 1]] == -1.0
    assert np.allclose(laplacian(v, None, "robust")[0].toarray() @ np.ones(len(v)), 0, atol=1e-9)
    with pytest.raises(ValueError, match="point cloud"):
        laplacian(v, None, "cotan")
