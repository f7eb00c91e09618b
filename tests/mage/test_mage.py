"""MAGE: alignment invariance, point clouds, errors, checkpoints, encode_mesh."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mi_lego.mage import MAGE, OperatorError, encode_mesh, input_features
from mi_lego.mage.align import Similarity, unit_candidates
from mi_lego.mesh import MeshError, sample_points, simplify, surface_samples
from mi_lego.mesh.registration import axis_rotation as rotation_matrix


def sample_input(v, f, n):
    """MAGE's alignment samples (the ``"numpy"`` stream, seed 0)."""
    return surface_samples(v, f, n)[0]


@pytest.mark.parametrize("kind", ["mesh", "points"])
def test_alignment_undoes_units_rotation_and_translation(tiny_mage, narrow_model, posed, kind):
    v, f = simplify(posed(narrow_model, 3), narrow_model.faces.numpy(), 0.3)
    if kind == "points":
        v, f = sample_points(v, f, 3000, seed=0), None
    T0, info0 = tiny_mage.aligner.align(sample_input(v, f, 1000))
    assert info0["units"] == "frame"
    assert np.abs(T0.apply(v) - v).max() < 0.1  # already in the frame: nearly the identity
    for deg, axis, units in [(30, [0, 1, 0], "cm (ICT OBJ)"), (30, [1, 0.3, 0], "mm"), (25, [0.2, 0.1, 1], "m")]:
        A = Similarity(unit_candidates()[units], rotation_matrix(axis, deg), np.array([3.0, -1.0, 2.0]))
        T1, info1 = tiny_mage.aligner.align(sample_input(A.apply(v), f, 1000))
        assert info1["units"] == units
        # both inputs land on the same normalised positions (bbox diagonal of the face ~ 1.3)
        assert np.abs(T1.apply(A.apply(v)) - T0.apply(v)).max() < 0.02


def test_encode_is_invariant_to_placement(tiny_mage, narrow_model, posed, tmp_path):
    v, f = simplify(posed(narrow_model, 4), narrow_model.faces.numpy(), 0.3)
    z0 = tiny_mage.encode(v, f, cache_dir=tmp_path)
    assert z0.shape == (1, tiny_mage.config.latent_dim) and torch.isfinite(z0).all()
    A = Similarity(unit_candidates()["cm (ICT OBJ)"], rotation_matrix([1, 1, 0], 30), np.array([5.0, 0, -2]))
    z1 = tiny_mage.encode(A.apply(v), f, cache_dir=tmp_path)
    w, g = simplify(posed(narrow_model, 5), narrow_model.faces.numpy(), 0.3)
    z_other = tiny_mage.encode(w, g, cache_dir=tmp_path)
    # untrained weights separate faces only weakly; the placement must matter much less than identity
    assert (z1 - z0).norm() < 0.5 * (z_other - z0).norm()
    p0, p1 = tiny_mage.prepare(v, f), tiny_mage.prepare(A.apply(v), f)
    assert np.abs(p0.verts - p1.verts).max() < 0.02  # the network sees the same normalised input


def test_point_cloud_and_large_inputs(tiny_mage, narrow_model, tmp_path):
    v, f = narrow_model.neutral.numpy(), narrow_model.faces.numpy()
    pts = sample_points(v, f, 2000, seed=1)
    z, info = tiny_mage.encode(pts, None, cache_dir=tmp_path, return_info=True)
    assert info["point_cloud"] and info["n_verts_work"] == 500 and torch.isfinite(z).all()
    z_mesh, info = tiny_mage.encode(v, f, cache_dir=tmp_path, return_info=True)
    assert not info["point_cloud"] and info["n_verts_work"] <= 550  # simplified to the working resolution


def test_bad_inputs_raise_clear_errors(tiny_mage, small_mesh):
    v, f = small_mesh
    bad = v.copy()
    bad[3] = np.nan
    with pytest.raises(OperatorError, match="NaN"):
        tiny_mage.encode(bad, f)
    with pytest.raises(MeshError):
        tiny_mage.encode(v, f + 10_000)
    with pytest.raises(MeshError):
        tiny_mage.encode(v[:, :2], f)


def test_checkpoint_round_trip_and_encode_mesh(tiny_mage, small_mesh, tmp_path):
    from mi_lego.nets import save_checkpoint

    v, f = small_mesh
    tiny_mage.set_latent_stats(torch.linspace(-1, 1, 320), torch.full((320,), 0.5))
    path = save_checkpoint(tmp_path / "mage.pt", tiny_mage, step=7)
    a = tiny_mage.encode(v, f, cache_dir=tmp_path / "ops")
    b = encode_mesh(torch.from_numpy(v), torch.from_numpy(f), path, cache_dir=tmp_path / "ops")
    assert torch.allclose(a, b, atol=1e-6)
    from mi_lego.mage import load_mage

    m = load_mage(path)
    assert isinstance(m, MAGE) and torch.equal(m.out_std, tiny_mage.out_std) and m.meta["step"] == 7
    assert sum(p.numel() for p in m.parameters()) == sum(p.numel() for p in tiny_mage.parameters())


def test_reference_sizes_fit_the_asset_budget():
    from mi_lego.mage import MageConfig

    m = MAGE(MageConfig())
    n = sum(p.numel() for p in m.parameters()) + sum(b.numel() for b in m.buffers())
    assert n * 4 < 20e6  # float32 bytes under 20 MB
    assert len(m.id_encoder.blocks) == 2 and len(m.exp_encoder.blocks) == 4 and m.id_encoder.first.out_features == 256


def test_signed_distance_feature(tiny_mage, narrow_model):
    from mi_lego.mage.model import SDIST_SCALE
    from mi_lego.mage.operators import vertex_normals_np

    v, f = narrow_model.neutral.numpy(), narrow_model.faces.numpy()
    n = vertex_normals_np(v, f)
    inner = np.abs(v[:, 0]) < 0.3  # away from the open border
    for offset in (0.0, 0.01, -0.02):
        feats = input_features(v + offset * n, f, None, tiny_mage.aligner)
        assert feats.shape == (len(v), 7)
        np.testing.assert_allclose(np.median(feats[inner, 6]), SDIST_SCALE * offset, atol=0.02)
    assert input_features(v, f).shape == (len(v), 6)


def test_stylize_and_fit_encode_with_a_coefficients_mage(narrow_model, tmp_path):
    """--encode mage plumbing: a coefficients MAGE whose output is pinned to a face's true
    coefficients (std ~ 0) must hand exactly those to the style, and frame="target" must map
    the result back into the input's (scaled, rotated, moved) coordinates."""
    from mi_lego.mage import MageConfig
    from mi_lego.lego.fit import fit_coefficients
    from mi_lego.lego.stylize import Style, StyleError, stylize_target

    torch.manual_seed(0)
    m = MAGE(MageConfig(width=16, k_eig=12, id_blocks=1, exp_blocks=2, id_code=8, exp_code=8, hidden=16,
                        max_verts=500, n_ref=1500, output="coefficients"))
    m.set_reference(narrow_model.neutral.numpy(), narrow_model.faces.numpy())
    ident = narrow_model.sample_identity(1, seed=3, sigma=0.8)
    expr = torch.zeros(1, 53)
    expr[0, 5] = 0.7
    m.set_output_stats(torch.cat([ident[0], expr[0]]), torch.zeros(153))
    with torch.no_grad():
        target = narrow_model(ident, expr)[0].numpy()
    cm = unit_candidates()["cm (ICT OBJ)"]  # the input in ICT's OBJ units, rotated and moved
    T = Similarity(cm, rotation_matrix(np.array([0.3, 1.0, 0.2]), 20.0), np.array([5.0, -3.0, 2.0]))
    moved = T.apply(target)

    r = fit_coefficients((moved, narrow_model.faces.numpy()), narrow_model, method="mage", mage=m)
    assert r.method == "mage"
    assert torch.allclose(r.identity, ident, atol=1e-4) and torch.allclose(r.expression, expr, atol=1e-4)
    assert r.rms < 2e-3  # the aligned input lies on the predicted face (alignment error only)

    class FaceNet(torch.nn.Module):  # D_T's interface around the face model: output = the face
        def latent(self, i, e):
            return torch.cat([i, e], 1)

        def deform_points(self, points, z):
            return narrow_model(z[:, :100], z[:, 100:])

    style = Style(FaceNet(), "face")
    out = stylize_target((moved, narrow_model.faces.numpy()), style, "narrow", narrow_model, encode="mage",
                         mage=m, frame="target", transfer="vertex")   # no D_S / exemplar behind this 'style'
    with pytest.raises(StyleError, match="exemplar coefficients"):
        stylize_target((moved, narrow_model.faces.numpy()), style, "narrow", narrow_model, encode="mage", mage=m)
    err = np.linalg.norm(out["verts"].numpy() - moved, axis=1).mean() / np.ptp(moved, 0).max()
    # surface alignment without correspondences: the residual is mostly tangential sliding
    assert err < 5e-3, err
    m.config.output = "latent"
    with pytest.raises(StyleError, match="coefficients MAGE"):
        fit_coefficients((moved, narrow_model.faces.numpy()), narrow_model, method="mage", mage=m)
    with pytest.raises(StyleError, match="encode method"):
        fit_coefficients((moved, None), narrow_model, method="magic")


def encode_is_discretisation_robust(m, mesh, tol: float = 0.1) -> torch.Tensor:
    """A Loop-subdivided copy of ``mesh`` (4x the vertices) encodes to nearly the same
    latent (relative difference < ``tol``); returns the original's latent (1, 320)."""
    from mi_lego.mesh import loop_subdivide

    v, f = mesh
    z = m.encode(v, f, use_cache=False)
    lv, lf = loop_subdivide(v, f, 1)
    z2 = m.encode(lv, lf, use_cache=False)
    assert z.shape == (1, 320) and torch.isfinite(z).all()
    assert float((z - z2).norm() / z.norm()) < tol
    return z


def test_grid_pooling_mage_encodes_and_is_discretisation_robust(narrow_model, small_mesh):
    """pooling = "grid": same interface; a Loop-subdivided copy of the same surface (4x the
    vertices) encodes to nearly the same latent, as with mean pooling."""
    from mi_lego.mage import MageConfig
    from mi_lego.mage.model import GridPool

    pool = GridPool(3)
    pos = torch.rand(50, 3) * 1.6 - 0.8
    out = pool(torch.ones(50, 4), pos, torch.ones(50))
    cells = out.reshape(27, 5)
    assert torch.allclose(cells[:, 4].sum(), torch.tensor(1.0), atol=1e-5)  # surface shares sum to 1
    occupied = cells[:, 4] > 0
    assert torch.allclose(cells[occupied, :4], torch.ones(int(occupied.sum()), 4), atol=1e-5)  # means of ones

    torch.manual_seed(0)
    m = MAGE(MageConfig(width=16, k_eig=12, id_blocks=1, exp_blocks=1, id_code=8, exp_code=8, hidden=16,
                        max_verts=5000, n_ref=1500, pooling="grid", grid=3, grid_channels=8))
    m.set_reference(narrow_model.neutral.numpy(), narrow_model.faces.numpy())
    encode_is_discretisation_robust(m, small_mesh)
    with pytest.raises(ValueError, match="pooling"):
        MAGE(MageConfig(pooling="max"))


def test_anchor_pooling_reads_where_and_survives_checkpoints(narrow_model, small_mesh, tmp_path):
    """pooling = "anchors": anchors are a farthest-point subset of the template samples, the
    pool returns per-anchor weighted means plus coverage (mean 1), a field that differs only
    on one side of the head changes only the anchors there, and the anchors travel with the
    checkpoint; a Loop-subdivided copy of the same surface encodes to nearly the same latent."""
    from mi_lego.mage import MageConfig
    from mi_lego.mage.model import AnchorPool, farthest_points, load_mage
    from mi_lego.nets import save_checkpoint

    pts = np.random.default_rng(0).uniform(-1, 1, (400, 3))
    idx = farthest_points(pts, 20)
    assert len(set(idx.tolist())) == 20
    d = np.linalg.norm(pts[:, None] - pts[idx][None], axis=-1).min(1)
    dr = np.linalg.norm(pts[:, None] - pts[:20][None], axis=-1).min(1)
    assert d.max() < dr.max()  # covers the set better than the first 20 points

    pool = AnchorPool(20)
    pool.set_anchors(pts)
    pos = torch.as_tensor(pts, dtype=torch.float32)
    h = torch.ones(400, 2)
    out = pool(h, pos, torch.ones(400)).reshape(20, 3)
    assert torch.allclose(out[:, :2], torch.ones(20, 2), atol=1e-5)  # weighted means of ones
    assert torch.allclose(out[:, 2].mean(), torch.tensor(1.0), atol=1e-5)
    h2 = h.clone()
    h2[pos[:, 0] > 0.5, 0] = 3.0  # change the field on the +x side only
    out2 = pool(h2, pos, torch.ones(400)).reshape(20, 3)
    side = pool.anchors[:, 0]
    changed = (out2[:, 0] - out[:, 0]).abs()
    assert changed[side < -0.5].max() < 0.2 * changed[side > 0.7].min()  # local, up to kernel tails

    torch.manual_seed(0)
    cfg = MageConfig(width=16, k_eig=12, id_blocks=1, exp_blocks=1, id_code=8, exp_code=8, hidden=16,
                     max_verts=5000, n_ref=1500, pooling="anchors", n_anchors=32, grid_channels=4)
    m = MAGE(cfg)
    m.set_reference(narrow_model.neutral.numpy(), narrow_model.faces.numpy())
    assert float(m.id_encoder.pool.anchors.abs().sum()) > 0 and float(m.id_encoder.pool.sigma) > 0
    z = encode_is_discretisation_robust(m, small_mesh)
    v, f = small_mesh
    path = save_checkpoint(tmp_path / "m.pt", m, config=m.to_config(), step=0)
    m2 = load_mage(path)
    assert torch.equal(m2.id_encoder.pool.anchors, m.id_encoder.pool.anchors)
    assert torch.allclose(m2.encode(v, f, use_cache=False), z, atol=1e-6)


@pytest.mark.skipif(not (__import__("mi_lego.mage", fromlist=["x"]).DEFAULT_CHECKPOINT.is_file()),
                    reason="no shipped MAGE")
def test_shipped_mage_reconstructs_a_heldout_face(head_model):
    """The shipped model on one held-out face (seed never drawn in training), placed in cm,
    rotated 20 degrees and shifted: D_S(MAGE(target)) within 1 % of the bounding-box
    diagonal for the mesh (issue target for the original topology) and 2 % for a 5k-point
    cloud; a model that learned nothing sits at ~1.4 % (the mean face, results/mage_validation.md)."""
    from mi_lego.mage import DEFAULT_CHECKPOINT, load_mage
    from mi_lego.nets import load_checkpoint
    from mi_lego.train.ds_eval import heldout_coefficients

    REPO_DS = DEFAULT_CHECKPOINT.parents[1] / "ds_ict_head" / "model.pt"
    mage = load_mage(DEFAULT_CHECKPOINT)
    ds, _ = load_checkpoint(REPO_DS)
    ident, expr = heldout_coefficients(head_model, 1, 0xC0FFEE, "random")
    with torch.no_grad():
        target = head_model(ident, expr)[0].numpy()
    f = head_model.faces.numpy()
    A = Similarity(unit_candidates()["cm (ICT OBJ)"], rotation_matrix([0.3, 1, 0.1], 20), np.array([5.0, -3, 2]))
    with torch.no_grad():
        z_mean = ds.latent(torch.zeros(1, head_model.n_identity), torch.zeros(1, head_model.n_expression))

    def err_pct(z):
        with torch.no_grad():
            rec = ds.deform_points(head_model.neutral, z)[0].numpy()
        return 100 * np.linalg.norm(rec - target, axis=1).mean() / 2.0

    floor = err_pct(z_mean)  # no information: ~2 % for this face
    for verts, faces, bar in [(target, f, 1.0), (sample_points(target, f, 5000, seed=3), None, 2.0)]:
        e = err_pct(mage.encode(A.apply(verts), faces, use_cache=False))
        assert e < bar and e < 0.5 * floor, (faces is None, e, floor)  # measured: 0.54 / 0.70 vs 1.97


def test_alignment_of_a_rotated_head_lands_where_the_unrotated_one_does(head_model):
    """A full ICT head (held-out face) in cm, rotated 30 degrees about a random axis and
    moved: the aligned positions match the untransformed input's to 0.01 frame units (0.5 %
    of the diagonal). Refining only the best coarse start, in one pass, misses this face by
    0.18 (a neighbouring basin), which the test also checks, so it would catch a regression."""
    from mi_lego.mage.align import ReferenceAligner
    from mi_lego.train.ds_eval import heldout_coefficients

    m = MAGE()  # reference samples only; no network needed
    m.set_reference(head_model.neutral.numpy(), head_model.faces.numpy())
    al: ReferenceAligner = m.aligner
    ident, expr = heldout_coefficients(head_model, 2, 0x51DE, "random")
    with torch.no_grad():
        v = head_model(ident[1:2], expr[1:2])[0].numpy()
    f = head_model.faces.numpy()
    rng = np.random.default_rng(1001)
    A = Similarity(unit_candidates()["cm (ICT OBJ)"], rotation_matrix(rng.normal(size=3), 30), rng.normal(size=3) * 5)

    def gap(**kw):
        T0, _ = al.align(sample_input(v, f, 1000), **kw)
        T1, info = al.align(sample_input(A.apply(v), f, 1000), **kw)
        assert info["units"] == "cm (ICT OBJ)"
        return np.abs(T1.apply(A.apply(v)) - T0.apply(v)).max()

    assert gap() < 0.01
    assert gap(n_refine=1, passes=1) > 0.05
