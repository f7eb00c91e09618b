"""Inference with fine-tuned styles: stylize a target, animate it, blend two styles.

- :func:`load_style` -- a fine-tuned D_T (``runs/<name>/D_T.pt``) with its style meta.
- :func:`template` -- template points / faces of an output topology (head, narrow, loop1,
  simplified, or an OBJ lying on the mean face, normalised frame).
- :func:`stylize` -- ``D_T(template, [z_s; z_e])`` for coefficients (B, n_id), (B, n_exp).
- :func:`stylize_target` -- target mesh / point cloud -> coefficients
  (:func:`mi_lego.lego.fit.fit_coefficients`: MAGE when a trained one ships, else the
  optimisation fit) -> stylized mesh on a template.
- :func:`animate` -- an expression sweep: OBJ sequence, rendered frames, animated GIF.
- :func:`blend_styles` -- ``W = alpha W_A + (1 - alpha) W_B`` (LeGO eq. 10); :func:`interpolate`
  writes the blends and a strip figure over alpha.

The end-to-end demo is :mod:`mi_lego.lego.demo`.

All vertices: float32 (B, N, 3), normalised frame (``docs/conventions.md``).
"""

from __future__ import annotations

import copy
import functools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ..io import atomic_path, atomic_write_text
from ..mesh import MeshError, load_mesh, save_mesh
from ..resources import ASSETS, scene
from .fit import ENCODE_METHODS, FitResult, _target_arrays, default_encode_method, fit_coefficients  # noqa: F401

#: Fine-tuned styles that ship with the package (``mi_lego/assets/styles/<name>/D_T.pt``).
STYLE_ASSETS = ASSETS / "styles"
TEMPLATES = ("head", "narrow", "loop1", "simplified")
#: Inner-lip landmarks (Multi-PIE 68: 62 upper, 66 lower) for the mouth-opening measure.
LIP_UPPER, LIP_LOWER = 62, 66


class StyleError(MeshError):
    """A style run or template that cannot be used; the message says what to do."""


@dataclass
class Style:
    """A fine-tuned D_T: ``net`` (``SurfaceDeformationNet``, eval), ``name``, ``meta`` (the
    checkpoint's style meta: exemplar coefficients, D_S path, encoder, config), ``path``."""

    net: torch.nn.Module
    name: str
    meta: dict = field(default_factory=dict)
    path: Path | None = None
    warps: dict = field(default_factory=dict, repr=False)   # LandmarkWarp per template, built on first use

    @property
    def has_reference(self) -> bool:
        """Whether the meta records the exemplar's coefficients (needed by the warp read-out)."""
        return "identity_ref" in self.meta and "expression_ref" in self.meta

    def reference(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The exemplar's coefficients ``(identity (1, n_id), expression (1, n_exp))`` from the meta."""
        try:
            return (torch.tensor(self.meta["identity_ref"], dtype=torch.float32)[None],
                    torch.tensor(self.meta["expression_ref"], dtype=torch.float32)[None])
        except (KeyError, TypeError, ValueError):
            raise StyleError(f"style {self.name}: its checkpoint records no exemplar coefficients "
                             "(identity_ref / expression_ref); use transfer='vertex' (--transfer vertex)") from None

    def warp(self, tmpl: str, points: torch.Tensor, faces: torch.Tensor, model):
        """The :class:`~mi_lego.lego.warp.LandmarkWarp` of this style on a template (cached)."""
        if tmpl not in self.warps:
            from .transport import skin_mask
            from .warp import LandmarkWarp

            ident, expr = self.reference()
            self.warps[tmpl] = LandmarkWarp(style_ds(self), model, ident, expr, points, faces,
                                            skin_mask(points, model))
        return self.warps[tmpl]


def load_style(path: str | os.PathLike) -> Style:
    """A style from a run folder (``D_T.pt``, else ``checkpoint.pt``), a checkpoint file, or the
    name of a shipped style (``mi_lego/assets/styles/<name>``)."""
    from ..nets import load_checkpoint

    p = Path(path)
    if not p.exists() and (STYLE_ASSETS / str(path)).is_dir():
        p = STYLE_ASSETS / str(path)
    if p.is_dir():
        for name in ("D_T.pt", "checkpoint.pt"):
            if (p / name).is_file():
                p = p / name
                break
        else:
            raise StyleError(f"{path}: no D_T.pt in this folder; fine-tune one with "
                             f"`mi-lego finetune --style NAME --out {path}`")
    if not p.is_file():
        raise StyleError(f"{path}: no such style run or checkpoint")
    net, info = load_checkpoint(p)
    if info["network"] != "SurfaceDeformationNet":
        raise StyleError(f"{p}: a {info['network']} checkpoint, not a fine-tuned D_T")
    meta = dict(info.get("meta") or {})
    return Style(net.eval(), str(meta.get("style") or p.parent.name), meta, p)


def template(kind: str | os.PathLike = "head", model=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Template ``(points float32 (N, 3), faces int64 (F, 3))`` lying on the mean face.

    ``head`` / ``narrow``: the face model's neutral region; ``loop1``: head, Loop-subdivided
    once (original vertices keep their indices); ``simplified``: head, quadric-simplified to
    1/4 of the vertices; otherwise a mesh file (normalised frame, on the mean face).
    """
    from ..face import FaceModel
    from ..mesh import loop_subdivide, simplify

    kind = str(kind)
    if kind in ("head", "narrow"):
        m = model if (model is not None and model.region == kind) else FaceModel(kind)
        return m.neutral.clone(), m.faces.clone()
    if kind in ("loop1", "simplified"):
        m = model if (model is not None and model.region == "head") else FaceModel("head")
        v, f = m.neutral.numpy(), m.faces.numpy()
        v, f = loop_subdivide(v, f, 1) if kind == "loop1" else simplify(v, f, 0.25)
        return torch.from_numpy(v), torch.from_numpy(f)
    p = Path(kind)
    if not p.is_file():
        raise StyleError(f"template {kind!r}: choose one of {TEMPLATES} or give a mesh file")
    mesh = load_mesh(p)
    if mesh.faces is None:
        return torch.from_numpy(mesh.verts), torch.zeros(0, 3, dtype=torch.int64)
    return torch.from_numpy(mesh.verts), torch.from_numpy(mesh.faces)


@torch.no_grad()
def stylize(net: torch.nn.Module, identity: torch.Tensor, expression: torch.Tensor, points: torch.Tensor,
            chunk: int = 8) -> torch.Tensor:
    """``D_T(points, [M_shape(identity); M_exp(expression)])``.

    ``identity`` (B, n_id), ``expression`` (B, n_exp) or (1, n_exp); ``points`` (N, 3).
    Returns float32 (B, N, 3). Works for D_S too (the unstylized face)."""
    z = net.latent(identity.float(), expression.float())
    return torch.cat([net.deform_points(points, z[i:i + chunk]) for i in range(0, z.shape[0], chunk)])


#: How a target reads the style field: ``warp`` (default) where its surface lands on the exemplar
#: once aligned by the landmarks (:mod:`mi_lego.lego.warp`), ``vertex`` at its own template point,
#: ``auto`` ``warp`` for a target of the template's own topology (its vertices are then known
#: exactly) and ``vertex`` otherwise (docs/lego.md section 7: what each costs on Table 1).
TRANSFERS = ("warp", "vertex", "auto")


def stylize_target(target, style: Style, tmpl: str | os.PathLike = "head", model=None, fit_config=None,
                   expression: torch.Tensor | None = None, frame: str = "model", encode: str = "auto",
                   mage=None, detail: bool = True, transfer: str = "warp", fit: FitResult | None = None) -> dict[str, Any]:
    """Stylize one target: encode its coefficients ``c``, then ``D_T`` on the template.

    Args:
        target: mesh path, ``Mesh`` or (verts (N, 3), faces (F, 3) | None).
        style: from :func:`load_style`. tmpl: see :func:`template`.
        expression: (1, n_exp) to override the fitted expression (None: keep it).
        frame: ``model`` (normalised frame) or ``target`` (mapped back to the target's input
            coordinates with the inverse fit transform).
        encode: ``auto`` | ``mage`` | ``fit`` | ``mage+fit`` (see :func:`fit_coefficients`; ``auto``:
            ``mage+fit`` when a MAGE ships); ``mage``: a MAGE
            model or checkpoint path (None: the shipped one).
        detail: True (default): keep the target's own surface under the style,
            ``D_T(c') + S(c) - D_S(c)`` (:mod:`mi_lego.lego.transport`; ``c'`` the output's
            coefficients: ``c`` with ``expression`` when given; ``S(c)`` the encoded face
            (:func:`encoded_face`) carried onto the target's surface); False: ``D_T(c')`` only, the
            paper's output, which loses what the coefficients cannot express.
        transfer: with ``detail``: ``warp`` (default) reads the style ``s = D_T - D_S`` where the
            target's surface lands on the exemplar once aligned by the 68 landmarks
            (:class:`mi_lego.lego.warp.LandmarkWarp`): ``S(c) + D_S(c') - D_S(c) + s(x*)``;
            ``vertex`` reads it at each vertex's own template point: ``D_T(c') + S(c) - D_S(c)``;
            ``auto``: ``warp`` for a target of the template's own topology, else ``vertex``
            (:data:`TRANSFERS`).
        fit: the target's coefficients when already computed (a :class:`FitResult` of this target).
    Returns ``{"verts": (N, 3), "faces": (F, 3), "fit": FitResult, "detail": Detail | None,
    "transfer": the read-out used ("warp" / "vertex"; None without detail)}``.
    """
    from ..face import FaceModel

    if transfer not in TRANSFERS:
        raise StyleError(f"transfer must be one of {', '.join(TRANSFERS)}, got {transfer!r}")
    model = model or FaceModel("head")
    v_in, f_in = _target_arrays(target)
    fit = fit if fit is not None else fit_coefficients((v_in, f_in), model, fit_config, encode, mage)
    pts, faces = template(tmpl, model)
    expr = fit.expression if expression is None else expression
    det = None
    if not detail:
        with torch.no_grad():
            v = stylize(style.net, fit.identity, expr, pts)[0]                # D_T(c'), the paper's output
    else:
        if not len(faces):
            raise StyleError(f"template {tmpl}: a point template has no surface to carry detail onto; "
                             "use detail=False (--no-detail)")
        from .transport import same_topology, skin_mask, with_detail
        from .warp import style_field

        ds = style_ds(style)
        with torch.no_grad():
            base = stylize(ds, fit.identity, fit.expression, pts)[0]      # D_S(c)
            moved = 0 if expression is None else stylize(ds, fit.identity, expr, pts)[0] - base  # D_S(c') - D_S(c)
        face_c = encoded_face(model, fit, pts, base)
        v_model = fit.to_model_frame(v_in)
        surf, det = with_detail(face_c, face_c, faces, v_model, f_in, skin_mask(pts, model))
        if transfer == "auto":
            transfer = "warp" if same_topology(v_model, f_in, faces, len(pts)) else "vertex"
        xs = style.warp(str(tmpl), pts, faces, model)(surf) if transfer == "warp" else pts
        with torch.no_grad():                                            # S(c) + D_S(c') - D_S(c) + s(x*)
            v = surf + moved + style_field(style.net, ds, fit.identity, expr, xs)[0]
    if frame == "target":
        v = torch.from_numpy(fit.from_model_frame(v.numpy()))
    elif frame != "model":
        raise StyleError(f"frame must be 'model' or 'target', got {frame!r}")
    return {"verts": v, "faces": faces, "fit": fit, "detail": det, "transfer": transfer if detail else None}


def surface_offset(target, style: Style, tmpl: str | os.PathLike = "head", model=None, encode: str = "auto",
                   mage=None, fit: FitResult | None = None, transfer: str = "warp") -> dict[str, Any]:
    """What :func:`stylize_target` adds to ``D_T(c)``, as one offset for animating or rigging the
    shipped output: ``offset`` float32 (N, 3), normalised model frame, such that for every
    expression e ``D_T(c_id, e) + offset`` is ``stylize_target(target, style, expression=e)``.

    That holds when D_T - D_S is one field of the template position, as for every D_T of the
    shipped method (the style does not change with the expression, docs/lego.md section 7):
    ``stylize_target`` at e is ``S(c) + D_S(c_e) - D_S(c) + s(x*)`` and ``D_T(c_e) = D_S(c_e) +
    s(x)``, so their difference does not depend on e (checked by tests/lego/test_stylize.py). For a
    D_T whose style changes with the expression (the paper's losses) it is the neutral pose's offset,
    carried unchanged. Taken at the neutral expression. A style that is D_S
    itself (``s = 0``), or one whose checkpoint records no exemplar, reads the style per vertex
    (``transfer="vertex"``; the warp needs the exemplar's coefficients).

    Returns ``{"offset", "fit": FitResult, "detail": Detail, "transfer"}``."""
    from ..face import FaceModel

    model = model or FaceModel("head")
    v_in, f_in = _target_arrays(target)
    fit = fit if fit is not None else fit_coefficients((v_in, f_in), model, None, encode, mage)
    pts, _ = template(tmpl, model)
    zero = torch.zeros(1, model.n_expression)
    if not style.has_reference:
        transfer = "vertex"
    r = stylize_target((v_in, f_in), style, tmpl, model, expression=zero, fit=fit, transfer=transfer)
    with torch.no_grad():
        plain = stylize(style.net, fit.identity, zero, pts)[0]
    return {"offset": (r["verts"] - plain).float(), "fit": fit, "detail": r["detail"], "transfer": r["transfer"]}


def encoded_face(model, fit: FitResult, pts: torch.Tensor, ds_face: torch.Tensor) -> torch.Tensor:
    """The face the coefficients describe, on the template points ``pts`` float32 (N, 3): the
    face model itself, ``face(c)``, when ``pts`` are its own vertices (the ``head`` template), else
    ``ds_face``, D_S(c) on ``pts`` as the caller computed it (any other template; D_S's own error,
    0.12 % of the diagonal, included). ``fit``: anything with ``identity`` / ``expression``.

    This is the face the target's surface is carried onto (:func:`mi_lego.lego.transport.with_detail`):
    with the ``mage+fit`` encoding the face model's face lies 0.05-0.10 % from the true vertices
    of a remeshed validation face, D_S(c) 0.13-0.16 % (``results/encode_study.md``)."""
    if not (pts.shape == model.neutral.shape and torch.equal(pts, model.neutral)):
        return ds_face
    with torch.no_grad():
        return model(fit.identity, fit.expression)[0]


def style_ds(style: Style) -> torch.nn.Module:
    """The D_S a style was fine-tuned from (its meta's ``ds``; the shipped D_S when that path
    is not on this machine, as for every shipped style), eval mode."""
    from .finetune import DS_ASSET, resolve_ds_path

    p = style.meta.get("ds")
    path = Path(p) if p and Path(p).exists() else DS_ASSET
    return _cached_ds(str(resolve_ds_path(path)))


@functools.lru_cache(maxsize=2)
def _cached_ds(path: str) -> torch.nn.Module:
    from ..nets import load_checkpoint

    return load_checkpoint(path)[0].eval()


# -- animation -------------------------------------------------------------------------------
def parse_ranges(spec: str) -> dict[str, tuple[float, float]]:
    """``"jawOpen=0:1, mouthSmile_L=0:0.8"`` -> ``{"jawOpen": (0, 1), "mouthSmile_L": (0, 0.8)}``.

    ``NAME=W`` is a constant weight ``(W, W)``."""
    out: dict[str, tuple[float, float]] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        name, sep, val = item.partition("=")
        if not sep:
            raise StyleError(f"expression {item!r}: expected NAME=A:B or NAME=W")
        a, _, b = val.partition(":")
        try:
            out[name.strip()] = (float(a), float(b if b else a))
        except ValueError:
            raise StyleError(f"expression {item!r}: {val!r} is not A:B numbers") from None
    if not out:
        raise StyleError("no expressions given (e.g. \"jawOpen=0:1\")")
    return out


def expression_sweep(model, ranges: Mapping[str, tuple[float, float]], frames: int,
                     base: torch.Tensor | None = None) -> torch.Tensor:
    """Linear sweep of blend-shape weights: float32 (frames, n_exp); others from ``base`` (1, n_exp)."""
    if frames < 1:
        raise StyleError(f"frames must be >= 1, got {frames}")
    t = torch.linspace(0, 1, frames) if frames > 1 else torch.zeros(1)
    out = (base.reshape(1, -1).clone() if base is not None else torch.zeros(1, model.n_expression)).repeat(frames, 1)
    for name, (a, b) in ranges.items():
        i = model.expression_vector({name: 1.0}).nonzero()[0, 0]
        out[:, i] = a + (b - a) * t
    return out


def mouth_opening(verts: torch.Tensor, model) -> torch.Tensor:
    """Inner-lip gap (normalised units) per frame: ``|v[lm 62] - v[lm 66]|`` for (T, N, 3) verts
    of a template whose first vertices are the face model's (head, narrow, loop1)."""
    lm = model.landmarks
    return (verts[:, lm[LIP_UPPER]] - verts[:, lm[LIP_LOWER]]).norm(dim=-1)


def render_front(verts: torch.Tensor, faces: torch.Tensor, res: int = 256, spp: int = 8,
                 rig: str | os.PathLike | None = None) -> np.ndarray:
    """First-view renders as display sRGB uint8 (B, res, res, 3)."""
    from ..image_encoders import linear_to_srgb
    from ..render import Renderer

    r = Renderer(rig or scene("single_front"), faces, res=res, spp=spp, sppc=1)
    with torch.no_grad():
        img = torch.cat([r(verts[i:i + 4].float(), seed=0)[:, 0] for i in range(0, verts.shape[0], 4)])
    return (linear_to_srgb(img.clamp(0, 1)).numpy() * 255 + 0.5).astype(np.uint8)


def animate(style: Style, identity: torch.Tensor, ranges: Mapping[str, tuple[float, float]], frames: int,
            out: str | os.PathLike, tmpl: str | os.PathLike = "head", model=None, base_expression=None,
            render: bool = True, res: int = 192, spp: int = 4, fps: int = 12,
            offset: torch.Tensor | None = None) -> dict[str, Any]:
    """Animate a stylized face: ``out/frame_XXX.obj``, ``out/frame_XXX.png``, ``out/animation.gif``,
    ``out/animation.json`` (weights per frame, mouth opening).

    ``identity`` (1, n_id); ``ranges``: from :func:`parse_ranges`; ``offset`` float32 (N, 3) added
    to every frame (:func:`surface_offset`: the frames are then ``stylize_target``'s output, the
    target's own surface under the style; None: ``D_T(c)``, the paper's output). Returns the json
    dict plus ``verts`` (frames, N, 3)."""
    from ..face import FaceModel

    model = model or FaceModel("head")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts, faces = template(tmpl, model)
    expr = expression_sweep(model, ranges, frames, base_expression)
    verts = stylize(style.net, identity.reshape(1, -1).expand(frames, -1), expr, pts)
    if offset is not None:
        if tuple(offset.shape) != tuple(pts.shape):
            raise StyleError(f"animate: offset has shape {tuple(offset.shape)}, the template {tuple(pts.shape)}")
        verts = verts + offset[None].to(verts.dtype)
    for i in range(frames):
        save_mesh(out / f"frame_{i:03d}.obj", verts[i], faces if len(faces) else None)
    info: dict[str, Any] = {"style": style.name, "template": str(tmpl), "frames": frames,
                            "ranges": {k: list(v) for k, v in ranges.items()},
                            "surface": "target" if offset is not None else "D_T(c)"}
    if str(tmpl) in ("head", "narrow", "loop1"):
        info["mouth_opening"] = mouth_opening(verts, model).tolist()
    if render and len(faces):
        import imageio.v2 as imageio

        imgs = render_front(verts, faces, res=res, spp=spp)
        for i, im in enumerate(imgs):
            with atomic_path(out / f"frame_{i:03d}.png") as tmp:
                imageio.imwrite(tmp, im, format="png")
        with atomic_path(out / "animation.gif") as tmp:
            imageio.mimsave(tmp, list(imgs), format="gif", duration=1.0 / fps, loop=0)
    atomic_write_text(out / "animation.json", json.dumps(info, indent=1))
    return {**info, "verts": verts}


# -- style interpolation (eq. 10) -------------------------------------------------------------
def blend_styles(a: torch.nn.Module, b: torch.nn.Module, alpha: float) -> torch.nn.Module:
    """``W = alpha W_A + (1 - alpha) W_B`` for every parameter and float buffer (LeGO eq. 10).

    Both networks must share architecture (same config). alpha = 1 gives A, 0 gives B."""
    sa, sb = a.state_dict(), b.state_dict()
    if sa.keys() != sb.keys() or any(sa[k].shape != sb[k].shape for k in sa):
        raise StyleError("styles to blend must come from the same D_S architecture")
    out = copy.deepcopy(a)
    out.load_state_dict({k: (alpha * sa[k] + (1 - alpha) * sb[k]) if sa[k].is_floating_point() else sa[k]
                         for k in sa})
    return out.eval()


def interpolate(style_a: Style, style_b: Style, alphas: Sequence[float], identity: torch.Tensor, out: str | os.PathLike,
                tmpl: str | os.PathLike = "head", model=None, expression: torch.Tensor | None = None,
                render: bool = True, res: int = 160) -> dict[str, Any]:
    """Blend two styles for each alpha: ``out/alpha_0.50.obj`` ...; ``out/strip.png`` (renders
    over alpha, when ``render``). ``identity`` (1, n_id). Returns ``{"alphas", "verts" (A, N, 3)}``."""
    from ..face import FaceModel

    model = model or FaceModel("head")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts, faces = template(tmpl, model)
    expr = expression if expression is not None else torch.zeros(1, model.n_expression)
    vs = []
    for al in alphas:
        v = stylize(blend_styles(style_a.net, style_b.net, float(al)), identity.reshape(1, -1), expr, pts)[0]
        save_mesh(out / f"alpha_{float(al):.2f}.obj", v, faces if len(faces) else None)
        vs.append(v)
    verts = torch.stack(vs)
    if render and len(faces):
        import imageio.v2 as imageio

        imgs = render_front(verts, faces, res=res, spp=4)
        with atomic_path(out / "strip.png") as tmp:
            imageio.imwrite(tmp, np.concatenate(list(imgs), axis=1), format="png")
    atomic_write_text(out / "interpolate.json", json.dumps(
        {"a": style_a.name, "b": style_b.name, "alphas": [float(x) for x in alphas],
         "rule": "W = alpha W_a + (1 - alpha) W_b"}, indent=1))
    return {"alphas": list(alphas), "verts": verts}
