"""mi_lego.lego.transport: the target's own surface carried onto its stylized face."""

import numpy as np
import pytest
import torch

from mi_lego.lego.transport import carry_detail, same_topology, skin_mask, with_detail


def _point_surface_distance(p, v, f):
    from mi_lego.mesh.registration import closest_points

    return np.sqrt(closest_points(p, v, f)[0])


@pytest.fixture(scope="module")
def faces_and_target(head_model):
    """A sampled identity (the 'fit') and a target that differs from it by a smooth bump off the
    model's span, given as a Loop-subdivided mesh (another topology)."""
    from mi_lego.mesh import loop_subdivide

    m = head_model
    with torch.no_grad():
        base = m(m.sample_identity(1, 11, 0.8))[0]
    v = base.numpy().astype(np.float64)
    c = v[m.landmarks[30].item()]                                 # nose tip
    w = np.clip(1 - (np.linalg.norm(v - c, axis=1) / 0.15) ** 2, 0, None) ** 2
    target = v + 0.01 * w[:, None] * np.array([0.0, 0.0, 1.0])   # 0.5 % of the 2.0 diagonal at the tip
    tv, tf = loop_subdivide(target.astype(np.float32), m.faces.numpy(), 1)
    return m, base, target, tv, tf


def test_same_topology_is_exact(head_model, faces_and_target):
    m, base, target, _, _ = faces_and_target
    styl = base + 0.003
    assert same_topology(target, m.faces.numpy(), m.faces, len(base))
    out, det = with_detail(styl, base, m.faces, target, m.faces.numpy(), skin_mask(m.neutral, m))
    np.testing.assert_allclose(out.numpy(), target + 0.003, atol=1e-6)
    assert det.coverage == 1.0


def test_mesh_detail_lands_on_target_surface(faces_and_target):
    """Loop-1 target with a bump off the model's span, carried onto the (bump-free) fitted face.

    The default carry reads the target's *vertices* and lands on the true (bumped) surface; the
    facet carry lands exactly on the target's triangles, whose chords cut that surface."""
    m, base, target, tv, tf = faces_and_target
    skin = skin_mask(m.neutral, m)
    f = m.faces.numpy()
    assert not same_topology(tv, tf, m.faces, len(base))
    face = (np.arange(len(base)) < 6706) & skin
    before = _point_surface_distance(base.numpy()[face], target, f)
    out, det = carry_detail(base, base, m.faces, tv, tf, skin)      # no style: out should be the target
    facets, _ = carry_detail(base, base, m.faces, tv, tf, skin, source="facets")
    after = _point_surface_distance(out.numpy()[face], target, f)
    after_facets = _point_surface_distance(facets.numpy()[face], target, f)
    # the bump is 0.01 units at the tip; the carried face lies on the true surface
    assert before.max() > 0.008
    assert after.mean() < 0.45 * before.mean() and after.max() < 3e-3, (before.mean(), after.mean(), after.max())
    assert after.mean() < after_facets.mean(), (after.mean(), after_facets.mean())
    # per vertex too: closer to the true positions than the facet carry
    err = lambda x: np.linalg.norm(x.numpy() - target, axis=1)[face].mean()  # noqa: E731
    assert err(out) < err(facets) < np.linalg.norm(base.numpy() - target, axis=1)[face].mean() * 1.1
    on_facets = _point_surface_distance(facets.numpy()[face], tv, tf)
    assert on_facets.mean() < 1e-5 and on_facets.max() < 2e-3, (on_facets.mean(), on_facets.max())
    assert det.coverage > 0.95
    # the style displacement is added unchanged on top
    d = torch.zeros_like(base)
    d[:, 1] = 0.004
    out2, _ = carry_detail(base + d, base, m.faces, tv, tf, skin)
    np.testing.assert_allclose((out2 - out).numpy(), d.numpy(), atol=1e-6)


def test_vertex_carry_reads_vertices_not_facets(faces_and_target):
    """The target's vertices on the true surface, its triangles replaced by a coarse fan that cuts
    it: the vertex carry does not see the triangles (same output for any triangulation)."""
    m, base, target, tv, tf = faces_and_target
    skin = skin_mask(m.neutral, m)
    flipped = tf[:, [0, 2, 1]]
    a, _ = carry_detail(base, base, m.faces, tv, tf, skin)
    b, _ = carry_detail(base, base, m.faces, tv, flipped, skin)
    np.testing.assert_array_equal(a.numpy(), b.numpy())
    with pytest.raises(ValueError, match="source"):
        carry_detail(base, base, m.faces, tv, tf, skin, source="rays")


def test_point_cloud_detail(faces_and_target):
    from mi_lego.mesh import sample_points

    m, base, target, tv, tf = faces_and_target
    skin = skin_mask(m.neutral, m)
    pts = sample_points(tv, tf, 40000, 0)
    out, det = carry_detail(base, base, m.faces, pts, None, skin)
    near_tip = np.linalg.norm(base.numpy() - base.numpy()[m.landmarks[30].item()], axis=1) < 0.05
    before = _point_surface_distance(base.numpy()[near_tip], tv, tf)
    after = _point_surface_distance(out.numpy()[near_tip], tv, tf)
    assert after.mean() < 0.2 * before.mean(), (before.mean(), after.mean())
    assert det.coverage > 0.8


def test_a_sparse_cloud_carries_detail(faces_and_target):
    """Half as many points as template vertices: each point's offset still reaches the template
    (a 2 h Gaussian of the points' spacing h), so the bump is carried, the style on top."""
    from mi_lego.mesh import sample_points

    m, base, target, tv, tf = faces_and_target
    skin = skin_mask(m.neutral, m)
    styl = base + 0.002
    pts = sample_points(tv, tf, len(base) // 2, 0)
    out, det = with_detail(styl, base, m.faces, pts, None, skin)
    near_tip = np.linalg.norm(base.numpy() - base.numpy()[m.landmarks[30].item()], axis=1) < 0.05
    f = m.faces.numpy()
    before = _point_surface_distance(base.numpy()[near_tip], target, f)
    after = _point_surface_distance((out - 0.002).numpy()[near_tip], target, f)
    assert after.mean() < 0.3 * before.mean(), (before.mean(), after.mean())
    assert det.coverage > 0.8


def test_missing_surface_fades_to_fit(faces_and_target):
    """A cropped target (front half only): the back of the head keeps the fitted face exactly."""
    m, base, target, _, _ = faces_and_target
    f = m.faces.numpy()
    keep = (target[f].mean(1)[:, 2] > 0.2)                     # front-facing part only
    tf = f[keep]
    styl = base + 0.002
    out, det = carry_detail(styl, base, m.faces, target, tf, skin_mask(m.neutral, m))
    back = base.numpy()[:, 2] < -0.3
    np.testing.assert_allclose(out.numpy()[back], styl.numpy()[back], atol=1e-6)
    assert (det.weight[back] == 0).all() and (det.weight[~back] > 0).any()


def test_behind_the_skin_follows_the_skin(faces_and_target):
    m, base, target, tv, tf = faces_and_target
    skin = skin_mask(m.neutral, m)
    out, _ = carry_detail(base, base, m.faces, tv, tf, skin)
    off = (out - base).numpy()
    from scipy.spatial import cKDTree

    b = base.numpy()
    _, j = cKDTree(b[skin]).query(b[~skin])
    np.testing.assert_allclose(off[~skin], off[skin][j], atol=1e-7)


def test_bad_target_is_one_error(faces_and_target):
    m, base, _, _, _ = faces_and_target
    with pytest.raises(ValueError, match="finite"):
        carry_detail(base, base, m.faces, np.full((10, 3), np.nan), None, skin_mask(m.neutral, m))


def test_stylize_target_keeps_the_target(faces_and_target):
    """With D_S as the 'style', stylize_target must give back the target itself (its own surface,
    not its projection onto the face model), in its topology and in a different one."""
    from mi_lego.lego.stylize import Style, stylize_target, style_ds

    m, base, target, tv, tf = faces_and_target
    ref = {"identity_ref": [0.0] * m.n_identity, "expression_ref": [0.0] * m.n_expression}
    ds = Style(style_ds(Style(None, "x")), "ds", ref)   # the default warp read-out needs the exemplar's coefficients
    r = stylize_target((target.astype(np.float32), m.faces.numpy()), ds, "head", m, frame="target")
    np.testing.assert_allclose(r["verts"].numpy(), target, atol=2e-5)
    plain = stylize_target((target.astype(np.float32), m.faces.numpy()), ds, "head", m, frame="target", detail=False)
    assert np.abs(plain["verts"].numpy() - target).max() > 5e-3 and plain["detail"] is None
    r2 = stylize_target((tv, tf), ds, "head", m, frame="target")       # Loop-1: another topology
    face = (np.arange(len(target)) < 6706) & skin_mask(m.neutral, m)
    d_det = _point_surface_distance(r2["verts"].numpy()[face], tv, tf)
    d_plain = _point_surface_distance(plain["verts"].numpy()[face], tv, tf)
    assert d_det.mean() < 0.2 * d_plain.mean(), (d_det.mean(), d_plain.mean())
