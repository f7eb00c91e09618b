"""The landmark-attached read-out of a style (mi_lego.lego.warp.LandmarkWarp)."""

import numpy as np
import pytest
import torch

from mi_lego.lego.stylize import load_style, style_ds, stylize, stylize_target, template
from mi_lego.lego.transport import skin_mask
from mi_lego.lego.warp import LandmarkWarp, style_field


@pytest.fixture(scope="module")
def big_eyes():
    return load_style("big_eyes")


@pytest.fixture(scope="module")
def warp_and_ms(face, big_eyes):
    pts, faces = template("head", face)
    ident, expr = big_eyes.reference()
    with torch.no_grad():
        ms = stylize(style_ds(big_eyes), ident, expr, pts)[0]
    return big_eyes.warp("head", pts, faces, face), ms, pts


def test_exemplar_reads_its_own_points(face, warp_and_ms):
    """On the exemplar's own source face every skin point reads the style at its own template
    point (x* = x), so the exemplar is reproduced exactly as the plain read-out does."""
    warp, ms, pts = warp_and_ms
    xs = warp(ms)
    skin = skin_mask(pts, face)
    assert float((xs - pts)[skin].norm(dim=1).max()) < 1e-4
    assert torch.equal(xs[~skin], pts[~skin])   # off the skin: the vertex's own point


def test_invariant_to_a_translation_of_the_target(face, warp_and_ms):
    """All landmark offsets equal: the warp undoes a translated face exactly (weights sum to 1)."""
    warp, ms, pts = warp_and_ms
    xs = warp(ms + torch.tensor([0.05, -0.03, 0.02]))
    skin = skin_mask(pts, face)
    assert float((xs - pts)[skin].norm(dim=1).max()) < 1e-4


def test_reads_where_the_surface_lies_not_the_vertex_index(face, warp_and_ms):
    """A target that is the exemplar's own surface with its vertices slid to a mesh neighbour's
    place (landmarks kept): each vertex reads the style at the template point of the place it
    sits, not at its own index's template point."""
    warp, ms, pts = warp_and_ms
    skin = skin_mask(pts, face)
    F = face.faces.numpy()
    rng = np.random.default_rng(0)
    nb = np.arange(len(pts))
    order = rng.permutation(len(F))
    for f in F[order]:          # a random 1-ring neighbour for every vertex (last writer wins)
        nb[f] = f[[1, 2, 0]]
    nb[~skin] = np.nonzero(~skin)[0]
    lm = face.landmarks.numpy()
    nb[lm] = lm
    ok = skin[nb] & skin
    target = ms[torch.from_numpy(nb)]
    xs = warp(target).numpy()
    head = pts.numpy()
    moved = np.linalg.norm(head[nb] - head, axis=1)[ok & (nb != np.arange(len(nb)))]
    err = np.linalg.norm(xs - head[nb], axis=1)[ok & (nb != np.arange(len(nb)))]
    assert np.median(err) < 0.2 * np.median(moved), (np.median(err), np.median(moved))


def test_bad_surface_is_one_error(warp_and_ms):
    warp, ms, _ = warp_and_ms
    with pytest.raises(ValueError, match="finite"):
        warp(torch.full_like(ms, float("nan")))
    with pytest.raises(ValueError, match="shape"):
        warp(ms[:100])


def test_stylize_target_reproduces_the_exemplar(face, big_eyes):
    """``mi-lego stylize`` of M_S with the warp read-out gives M_T within 0.3 % of the diagonal
    (the issue's exemplar bar), as the per-vertex read-out does."""
    from mi_lego.lego.exemplars import ensure_style

    ex = ensure_style("big_eyes", face)
    diag = float(np.linalg.norm(np.ptp(ex.mt.numpy(), 0)))
    for transfer in ("warp", "vertex"):
        r = stylize_target((ex.ms.numpy(), face.faces.numpy()), big_eyes, "head", face, encode="fit",
                           transfer=transfer)
        err = float(np.linalg.norm(r["verts"].numpy() - ex.mt.numpy(), axis=1).mean()) / diag
        assert err < 3e-3, (transfer, err)
    # auto: the warp for a target of the template's topology, the per-vertex read-out otherwise
    r = stylize_target((ex.ms.numpy(), face.faces.numpy()), big_eyes, "head", face, encode="fit", transfer="auto")
    assert r["transfer"] == "warp"
    from mi_lego.mesh import loop_subdivide

    lv, lf = loop_subdivide(ex.ms.numpy(), face.faces.numpy(), 1)
    fit = r["fit"]
    ra = stylize_target((lv, lf), big_eyes, "head", face, fit=fit, transfer="auto")
    rv = stylize_target((lv, lf), big_eyes, "head", face, fit=fit, transfer="vertex")
    assert ra["transfer"] == "vertex" and torch.equal(ra["verts"], rv["verts"])
    with pytest.raises(Exception, match="transfer must be"):
        stylize_target((ex.ms.numpy(), face.faces.numpy()), big_eyes, "head", face, transfer="nearest")


def test_style_field_is_dt_minus_ds(face, big_eyes):
    pts = face.neutral[:500]
    ident, expr = face.sample_identity(2, 1, 0.8), torch.zeros(2, face.n_expression)
    s = style_field(big_eyes.net, style_ds(big_eyes), ident, expr, pts)
    ref = stylize(big_eyes.net, ident, expr, pts) - stylize(style_ds(big_eyes), ident, expr, pts)
    assert s.shape == (2, 500, 3) and torch.allclose(s, ref)


def test_other_templates_locate_the_landmarks(face, big_eyes):
    """On a Loop-subdivided template the mean face's landmarks are found within 1e-2 of the head's."""
    pts, faces = template("loop1", face)
    w = LandmarkWarp(style_ds(big_eyes), face, *big_eyes.reference(), pts, faces, skin_mask(pts, face))
    lm = w.landmarks(pts.numpy())
    ref = face.neutral[face.landmarks].numpy()
    assert np.abs(lm - ref).max() < 1e-2
