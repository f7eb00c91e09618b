"""Inference: style blending (eq. 10), animation, templates, the exemplar / stylize commands."""


import numpy as np
import pytest
import torch

from mi_lego.lego.stylize import (Style, animate, blend_styles, expression_sweep, interpolate, parse_ranges,
                             stylize, template)


class FaceNet(torch.nn.Module):
    """The face model behind D_T's interface (latent = coefficients): a known-good 'style'."""

    def __init__(self, face):
        super().__init__()
        self.face = face

    def latent(self, identity, expression):
        B = max(identity.shape[0], expression.shape[0])
        return torch.cat([identity.expand(B, -1), expression.expand(B, -1)], 1)

    def deform_points(self, points, z):
        return self.face(z[:, :100], z[:, 100:])[:, : points.shape[0]]


def _nonzero(net, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return net


def test_blend_endpoints_and_midpoint(face, make_ds):
    a, b = _nonzero(make_ds(0), 1), _nonzero(make_ds(1), 2)
    pts = face.neutral[:500]
    ident, expr = face.sample_identity(1, 0, 0.8), torch.zeros(1, 53)
    va, vb = stylize(a, ident, expr, pts), stylize(b, ident, expr, pts)
    assert not torch.allclose(va, vb)
    assert torch.allclose(stylize(blend_styles(a, b, 1.0), ident, expr, pts), va, atol=1e-6)
    assert torch.allclose(stylize(blend_styles(a, b, 0.0), ident, expr, pts), vb, atol=1e-6)
    mid = blend_styles(a, b, 0.5).state_dict()
    k = next(iter(mid))
    assert torch.allclose(mid[k], 0.5 * (a.state_dict()[k] + b.state_dict()[k]))


def test_animation_is_monotone_in_jaw_open(face, tmp_path):
    ranges = parse_ranges("jawOpen=0:1, mouthSmile_L=0.3")
    assert ranges == {"jawOpen": (0.0, 1.0), "mouthSmile_L": (0.3, 0.3)}
    info = animate(Style(FaceNet(face), "face"), face.sample_identity(1, 4, 0.8), ranges, 5, tmp_path, "head",
                   face, res=24, spp=1)
    gap = np.array(info["mouth_opening"])
    assert (np.diff(gap) > 0).all() and gap[-1] > gap[0] + 0.02
    assert len(list(tmp_path.glob("frame_*.obj"))) == 5 and (tmp_path / "animation.gif").is_file()
    e = expression_sweep(face, ranges, 3)
    assert e[:, face.expression_names.index("jawOpen")].tolist() == [0.0, 0.5, 1.0]


def test_interpolate_writes_blends_and_strip(face, tmp_path, make_ds):
    a, b = Style(_nonzero(make_ds(0), 1), "a"), Style(_nonzero(make_ds(1), 2), "b")
    r = interpolate(a, b, [0.0, 0.5, 1.0], face.sample_identity(1, 0, 0.8), tmp_path, "narrow", res=24)
    assert r["verts"].shape == (3, 6706, 3)
    assert (tmp_path / "strip.png").is_file() and (tmp_path / "alpha_0.50.obj").is_file()


def test_templates(face, tmp_path):
    from mi_lego.mesh import save_mesh

    p, f = template("head", face)
    assert torch.equal(p, face.neutral) and torch.equal(f, face.faces)
    p, f = template("loop1", face)
    V, F = face.n_verts, face.faces.shape[0]
    edges = {tuple(sorted(e)) for t in face.faces.tolist() for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert p.shape == (V + len(edges), 3) and f.shape == (4 * F, 3)  # one new vertex per edge, 4 triangles per one
    shift = (p[:V] - face.neutral).norm(dim=1)  # Loop's smoothing moves the original vertices (same indices) a little
    assert 0 < float(shift.max()) < 0.02 and float(shift.median()) < 0.002
    save_mesh(tmp_path / "t.obj", face.neutral[:100], face.faces[(face.faces < 100).all(1)])
    p, f = template(tmp_path / "t.obj", face)
    assert p.shape == (100, 3) and torch.allclose(p, face.neutral[:100], atol=1e-6)
    with pytest.raises(Exception, match="template"):
        template("nonsense", face)


def test_encoded_face_is_the_face_model_on_its_own_topology(face, make_ds):
    """The surface carry starts from face(c) on the head template (no D_S error), from D_S(c) elsewhere."""
    from mi_lego.lego.fit import FitResult
    from mi_lego.lego.stylize import encoded_face, stylize

    ident = face.sample_identity(1, 4, 0.8)
    expr = face.expression_vector({"jawOpen": 0.4})[None]
    fit = FitResult(ident, expr, (np.eye(3), np.zeros(3), 1.0), 0.0)
    ds = make_ds(0)
    pts, _ = template("head", face)
    loop, _ = template("loop1", face)
    with torch.no_grad():
        assert torch.equal(encoded_face(face, fit, pts, stylize(ds, ident, expr, pts)[0]), face(ident, expr)[0])
        on_loop = stylize(ds, ident, expr, loop)[0]
        assert encoded_face(face, fit, loop, on_loop) is on_loop


def test_cli_exemplar_commands(tmp_path, capsys):
    from mi_lego.cli import main

    assert main(["exemplar", "init", "--identity-seed", "2", "--out", str(tmp_path / "ex")]) == 0
    assert (tmp_path / "ex" / "M_S.obj").is_file()
    assert main(["exemplar", "check", str(tmp_path / "ex")]) == 2
    assert "M_T.obj is missing" in capsys.readouterr().err
    assert main(["stylize", "x.obj", "--style", str(tmp_path / "nothing"), "--out", str(tmp_path / "o.obj")]) == 2


def test_surface_offset_animates_the_stylized_target(face, tmp_path):
    """``D_T(c, e) + surface_offset`` is ``stylize_target(expression=e)`` for every expression e, so
    ``animate`` / ``export`` of a mesh target give the face ``stylize`` writes, under each frame's
    expression (D_T - D_S does not change with the expression)."""
    from mi_lego.lego.stylize import StyleError, load_style, stylize_target, surface_offset
    from mi_lego.mesh import loop_subdivide

    style = load_style("big_eyes")
    with torch.no_grad():
        v = face(face.sample_identity(1, 21, 0.8))[0].numpy()
    tv, tf = loop_subdivide(v, face.faces.numpy(), 1)         # another topology: the carry matters
    so = surface_offset((tv, tf), style, "head", face)
    assert so["transfer"] == "warp" and so["detail"].coverage > 0.9
    ident = so["fit"].identity
    smile = face.expression_vector({"jawOpen": 0.6, "mouthSmile_L": 0.4})[None]
    for e in (torch.zeros(1, 53), smile):
        want = stylize_target((tv, tf), style, "head", face, expression=e, fit=so["fit"])["verts"]
        got = stylize(style.net, ident, e, face.neutral)[0] + so["offset"]
        assert float((got - want).abs().max()) < 2e-5
    plain = stylize(style.net, ident, torch.zeros(1, 53), face.neutral)[0]
    # the offset is not nothing: the target's surface and the warp read-out differ from D_T(c)
    assert float(so["offset"].norm(dim=1).max()) > 1e-3
    info = animate(style, ident, {"jawOpen": (0.0, 0.6)}, 2, tmp_path, "head", face, render=False,
                   offset=so["offset"])
    last = stylize_target((tv, tf), style, "head", face, expression=face.expression_vector({"jawOpen": 0.6})[None],
                          fit=so["fit"])["verts"]
    assert info["surface"] == "target" and float((info["verts"][-1] - last).abs().max()) < 2e-5
    np.testing.assert_allclose(info["verts"][0].numpy(), (plain + so["offset"]).numpy(), atol=1e-6)
    with pytest.raises(StyleError, match="offset has shape"):
        animate(style, ident, {"jawOpen": (0.0, 0.6)}, 2, tmp_path, "head", face, render=False,
                offset=so["offset"][:10])
