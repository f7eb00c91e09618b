"""Inference with fine-tuned styles: stylize a target, animate it, blend two styles.

- :func:`load_style` -- a fine-tuned D_T (``runs/<name>/D_T.pt``) with its style meta.
- :func:`template` -- template points / faces of an output topology (head, narrow, loop1,
  simplified, or an OBJ lying on the mean face, normalised frame).
- :func:`stylize` -- ``D_T(template, [z_s; z_e])`` for coefficients (B, n_id), (B, n_exp).
- :func:`stylize_target` -- target mesh / point cloud -> coefficients (MAGE,
  :mod:`mi_lego.encode`, when a trained one ships; else the optimisation fit,
  :mod:`mi_lego.fit`) -> stylized mesh on a template.
- :func:`animate` -- an expression sweep: OBJ sequence, rendered frames, animated GIF.
- :func:`blend_styles` -- ``W = alpha W_A + (1 - alpha) W_B`` (LeGO eq. 10); :func:`interpolate`
  writes the blends and a strip figure over alpha.
- :func:`run_lego_demo` -- the end-to-end demo (meshes, EXRs, overview PNG).

All vertices: float32 (B, N, 3), normalised frame (``docs/conventions.md``).
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from .io import atomic_path, atomic_write_text
from .mesh import MeshError, load_mesh, save_mesh

REPO = Path(__file__).resolve().parents[1]
#: Fine-tuned styles that ship with the package (``mi_lego/assets/styles/<name>/D_T.pt``).
STYLE_ASSETS = Path(__file__).resolve().parent / "assets" / "styles"
TEMPLATES = ("head", "narrow", "loop1", "simplified")
#: The two shipped styles the demo shows (the most visible edits: several features, the cranium).
DEMO_STYLES = ("caricature", "big_cranium")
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


def load_style(path: str | os.PathLike) -> Style:
    """A style from a run folder (``D_T.pt``, else ``checkpoint.pt``), a checkpoint file, or the
    name of a shipped style (``mi_lego/assets/styles/<name>``)."""
    from .nets import load_checkpoint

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
    from .face import FaceModel
    from .mesh import loop_subdivide, simplify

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


#: Target encoders: ``mage`` (the shipped mesh-agnostic encoder), ``fit`` (optimisation).
ENCODE_METHODS = ("auto", "mage", "fit")


def default_encode_method() -> str:
    """``mage`` when a trained MAGE ships (``mi_lego/assets/mage/mage.pt``), else ``fit``."""
    from .encode.mage import DEFAULT_CHECKPOINT

    return "mage" if DEFAULT_CHECKPOINT.is_file() else "fit"


#: Fewest vertices of a target mesh (the encoders' operators need 4).
MIN_TARGET_VERTS = 4


def _target_arrays(target) -> tuple[np.ndarray, np.ndarray | None]:
    from .mesh import Mesh, MeshError

    if isinstance(target, (str, os.PathLike)):
        target = load_mesh(target, allow_degenerate=True)
    if isinstance(target, Mesh):
        (v, f), name = (target.verts, target.faces), target.path
    else:
        (v, f), name = target, "target"
    v = v.detach().cpu().numpy() if torch.is_tensor(v) else np.asarray(v)
    f = None if f is None else (f.detach().cpu().numpy() if torch.is_tensor(f) else np.asarray(f))
    if v.ndim != 2 or v.shape[-1] != 3 or len(v) < MIN_TARGET_VERTS:
        raise MeshError(f"{name}: vertices of shape {v.shape}; a target face needs (V >= {MIN_TARGET_VERTS}, 3)")
    return v, f


def fit_coefficients(target, model, config=None, method: str = "fit", mage=None):
    """Target (path, ``Mesh`` or (verts, faces)) -> :class:`mi_lego.fit.FitResult`.

    ``method``: ``fit`` (:func:`mi_lego.fit.fit_target`), ``mage`` (a coefficients MAGE,
    ``mage`` = model, checkpoint path or None for the shipped one; ``rms`` is then the RMS
    distance of aligned target samples to the predicted face's surface, as for ``fit``) or ``auto``
    (:func:`default_encode_method`)."""
    from .fit import fit_target

    v, f = _target_arrays(target)
    method = default_encode_method() if method == "auto" else method
    if method == "fit":
        return fit_target(v, f, model, config)
    if method != "mage":
        raise StyleError(f"encode method {method!r}: choose one of {ENCODE_METHODS}")
    return _mage_coefficients(v, f, model, mage)


def _mage_coefficients(v: np.ndarray, f: np.ndarray | None, model, mage=None):
    from .encode import MAGE, load_mage
    from .encode.align import sample_input
    from .fit import FitResult, _closest_on_mesh, icp_similarity

    m = mage if isinstance(mage, MAGE) else load_mage(mage)
    if m.config.output != "coefficients":
        raise StyleError("this MAGE predicts latents, not face-model coefficients; stylize needs a "
                         "coefficients MAGE (train-mage with target = \"coefficients\")")
    m.eval()
    with torch.no_grad():
        prep = m.prepare(v, f)
        ops = m.operators(prep)
        ident, expr = m.coefficients(m.features(prep, ops), ops.to_torch())
        ident, expr = ident[None].float(), expr[None].clamp(0, 1).float()
        face = model(ident, expr)[0].numpy()
    # MAGE aligned the input to the *neutral* head; refine the transform onto the predicted
    # face (a few ICP steps), so frame="target" and the RMS refer to this face. A scale that
    # snapped to known units (cm, mm, ...) is exact and stays; otherwise it is refined too.
    T = prep.transform
    P0 = float(T.scale) * sample_input(v, f, 4000)  # at MAGE's scale: an ICP without scale keeps it
    mf = model.faces.numpy()
    R, t, s2 = icp_similarity(P0, face, mf, (T.R, T.t, 1.0), 8, scale=prep.info.get("units") is None)
    sc = s2 * float(T.scale)
    history = [float(np.sqrt(np.mean(_closest_on_mesh(P0 @ T.R.T + T.t, face, mf)[0]))),
               float(np.sqrt(np.mean(_closest_on_mesh(s2 * P0 @ R.T + t, face, mf)[0])))]
    return FitResult(ident, expr, (R, t, sc), history[-1], history, method="mage")


def stylize_target(target, style: Style, tmpl: str | os.PathLike = "head", model=None, fit_config=None,
                   expression: torch.Tensor | None = None, frame: str = "model", encode: str = "auto",
                   mage=None) -> dict[str, Any]:
    """Stylize one target: encode its coefficients, then ``D_T`` on the template.

    Args:
        target: mesh path, ``Mesh`` or (verts (N, 3), faces (F, 3) | None).
        style: from :func:`load_style`. tmpl: see :func:`template`.
        expression: (1, n_exp) to override the fitted expression (None: keep it).
        frame: ``model`` (normalised frame) or ``target`` (mapped back to the target's input
            coordinates with the inverse fit transform).
        encode: ``auto`` | ``mage`` | ``fit`` (see :func:`fit_coefficients`); ``mage``: a MAGE
            model or checkpoint path (None: the shipped one).
    Returns ``{"verts": (N, 3), "faces": (F, 3), "fit": FitResult}``.
    """
    from .face import FaceModel

    model = model or FaceModel("head")
    fit = fit_coefficients(target, model, fit_config, encode, mage)
    pts, faces = template(tmpl, model)
    expr = fit.expression if expression is None else expression
    v = stylize(style.net, fit.identity, expr, pts)[0]
    if frame == "target":
        v = torch.from_numpy(fit.from_model_frame(v.numpy()))
    elif frame != "model":
        raise StyleError(f"frame must be 'model' or 'target', got {frame!r}")
    return {"verts": v, "faces": faces, "fit": fit}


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
    from .encoders import linear_to_srgb
    from .render import Renderer

    r = Renderer(rig or REPO / "scenes" / "single_front.xml", faces, res=res, spp=spp, sppc=1)
    with torch.no_grad():
        img = torch.cat([r(verts[i:i + 4].float(), seed=0)[:, 0] for i in range(0, verts.shape[0], 4)])
    return (linear_to_srgb(img.clamp(0, 1)).numpy() * 255 + 0.5).astype(np.uint8)


def animate(style: Style, identity: torch.Tensor, ranges: Mapping[str, tuple[float, float]], frames: int,
            out: str | os.PathLike, tmpl: str | os.PathLike = "head", model=None, base_expression=None,
            render: bool = True, res: int = 192, spp: int = 4, fps: int = 12) -> dict[str, Any]:
    """Animate a stylized face: ``out/frame_XXX.obj``, ``out/frame_XXX.png``, ``out/animation.gif``,
    ``out/animation.json`` (weights per frame, mouth opening).

    ``identity`` (1, n_id); ``ranges``: from :func:`parse_ranges`. Returns the json dict plus
    ``verts`` (frames, N, 3)."""
    from .face import FaceModel

    model = model or FaceModel("head")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts, faces = template(tmpl, model)
    expr = expression_sweep(model, ranges, frames, base_expression)
    verts = stylize(style.net, identity.reshape(1, -1).expand(frames, -1), expr, pts)
    for i in range(frames):
        save_mesh(out / f"frame_{i:03d}.obj", verts[i], faces if len(faces) else None)
    info: dict[str, Any] = {"style": style.name, "template": str(tmpl), "frames": frames,
                            "ranges": {k: list(v) for k, v in ranges.items()}}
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
    from .face import FaceModel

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


# -- the demo ---------------------------------------------------------------------------------
def run_lego_demo(out: str | os.PathLike, styles: Sequence[str | os.PathLike] | None = None,
                  n_targets: int = 3, target_seed: int = 900, sigma: float = 0.8, frames: int = 12,
                  res: int = 192, spp: int = 8, ds_fallback: bool = True, model=None,
                  encode: str = "auto") -> dict[str, Any]:
    """End-to-end LeGO demo: three held-out identities and one Loop-subdivided target,
    stylized with two styles; one animated.

    Args:
        out: output folder.
        styles: two style runs (``runs/<name>`` with ``D_T.pt``, or :class:`Style` objects); default: the
            shipped styles (``mi_lego/assets/styles``), then ``runs/*`` holding a ``D_T.pt``. With none there and ``ds_fallback``, the pretrained
            D_S is used as an (unstylized) stand-in so the pipeline still runs end to end, and
            the summary says so.
        encode: how targets are encoded (:func:`fit_coefficients`: auto | mage | fit).
    Writes ``out/targets/*.obj`` (the held-out faces, Loop target), ``out/<style>/*.obj`` and
    ``*.exr`` (eval-rig front render, linear), ``out/animation/`` (OBJ, PNG, GIF),
    ``out/overview.png`` (rows: targets; columns: target, each style), ``out/summary.json``.
    """
    from .face import FaceModel
    from .mesh import loop_subdivide
    from .render import write_exr

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model or FaceModel("head")
    if styles:
        runs = list(styles)
    else:  # the shipped styles first (DEMO_STYLES leading), then the user's own runs
        shipped = sorted((p.parent for p in STYLE_ASSETS.glob("*/D_T.pt")),
                         key=lambda d: (DEMO_STYLES.index(d.name) if d.name in DEMO_STYLES else len(DEMO_STYLES), d.name))
        runs = (shipped + sorted(p.parent for p in (REPO / "runs").glob("*/D_T.pt")))[:2]
    note = None
    loaded = [s if isinstance(s, Style) else load_style(s) for s in runs]
    if not loaded:
        if not ds_fallback:
            raise StyleError("no fine-tuned styles found (runs/*/D_T.pt); run `mi-lego finetune` first")
        from .nets import load_checkpoint
        from .train.finetune import DS_ASSET, resolve_ds_path

        ds, _ = load_checkpoint(resolve_ds_path(DS_ASSET))
        loaded = [Style(ds, "D_S (no style)")]
        note = "no fine-tuned D_T found: D_S stands in (unstylized output)"
    ids = model.sample_identity(n_targets + 1, seed=target_seed, sigma=sigma)
    zero = torch.zeros(1, model.n_expression)
    tdir = out / "targets"
    tdir.mkdir(exist_ok=True)
    targets = []  # (name, verts, faces, template)
    with torch.no_grad():
        tv = model(ids, zero)
    for i in range(n_targets):
        save_mesh(tdir / f"target_{i}.obj", tv[i], model.faces)
        targets.append((f"target_{i}", tv[i].numpy(), model.faces.numpy(), "head"))
    lv, lf = loop_subdivide(tv[n_targets].numpy(), model.faces.numpy(), 1)
    save_mesh(tdir / "target_loop1.obj", lv, lf)
    targets.append(("target_loop1", lv, lf, "loop1"))
    tmpl_cache = {k: template(k, model) for k in ("head", "loop1")}
    grid: list[list[np.ndarray]] = []
    summary: dict[str, Any] = {"styles": [s.name for s in loaded], "note": note, "targets": {}}
    from .fit import FitConfig

    fcfg = FitConfig(rounds=8)
    fits = {}
    for name, v, f, tk in targets:
        fits[name] = fit_coefficients((v, f), model, fcfg, encode)
        summary["targets"][name] = {"encode": fits[name].method, "fit_rms": fits[name].rms, "template": tk}
    for name, v, f, tk in targets:
        row = [render_front(torch.from_numpy(np.asarray(v))[None], torch.from_numpy(np.asarray(f)), res, spp)[0]]
        for s in loaded:
            sdir = out / _safe(s.name)
            sdir.mkdir(exist_ok=True)
            pts, faces = tmpl_cache[tk]
            fit = fits[name]
            sv = stylize(s.net, fit.identity, fit.expression, pts)
            save_mesh(sdir / f"{name}.obj", sv[0], faces)
            from .render import Renderer

            r = Renderer(REPO / "scenes" / "eval.xml", faces, res=res, spp=spp, sppc=1)
            with torch.no_grad():
                img = r(sv, seed=0)[0, 0]
            write_exr(sdir / f"{name}.exr", {"RGB": img.numpy()}, {"style": s.name, "target": name})
            row.append(render_front(sv, faces, res, spp)[0])
        grid.append(row)
    overview = np.concatenate([np.concatenate(r, axis=1) for r in grid], axis=0)
    import imageio.v2 as imageio

    with atomic_path(out / "overview.png") as tmp:
        imageio.imwrite(tmp, overview, format="png")
    anim = animate(loaded[0], fits["target_0"].identity, {"jawOpen": (0.0, 1.0), "mouthSmile_L": (0.0, 0.8)},
                   frames, out / "animation", "head", model, res=res, spp=max(2, spp // 2))
    summary["animation"] = {"style": loaded[0].name, "frames": frames, "mouth_opening": anim.get("mouth_opening")}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
