"""The demo job (``mi-lego demo``): what a fresh machine runs first.

Two parts: the face model (:func:`run_demo`: three random identities with and without an
expression, the Loop-subdivided variant of the first, the model's facts), then LeGO itself
(:func:`run_lego_demo`: three held-out identities and a Loop-subdivided target stylized with
two styles, one animated, EXRs and ``lego/overview.png``). Styles are the shipped ones
(``mi_lego/assets/styles``), then ``runs/*/D_T.pt`` (``mi-lego finetune``); where none exists,
the pretrained D_S stands in and ``lego/summary.json`` says so.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ..io import atomic_path, atomic_write_text
from ..mesh import save_mesh
from ..resources import scene
from .stylize import (STYLE_ASSETS, Style, StyleError, animate, load_style, render_front, stylize,  # noqa: F401
                      stylize_target, surface_offset, template)

#: The two shipped styles the demo shows (the most visible edits: several features, the cranium).
DEMO_STYLES = ("caricature", "big_cranium")


@dataclass
class DemoConfig:
    region: str = "head"
    identity_seeds: tuple = (0, 1, 2)
    sigma: float = 1.0
    expression: dict = field(default_factory=lambda: {"jawOpen": 0.6, "mouthSmile_L": 0.5, "mouthSmile_R": 0.5})
    lego: bool = True          # run the stylization part
    res: int = 160             # LeGO part: render size
    spp: int = 8
    frames: int = 12           # animation frames


def run_demo(out: str | Path = "demo_out", data=None, cfg: DemoConfig | None = None,
             log: Callable[[str], None] = lambda s: None) -> dict:
    """Run the demo into ``out``; returns the summary it also writes as ``summary.json``."""
    from tqdm import tqdm

    from ..config import write_resolved
    from ..face import FaceModel
    from ..mesh import loop_subdivide

    cfg = cfg or DemoConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    model = FaceModel(cfg.region, data)
    log(f"face model: {model}  (data: {model.data_path})")
    files = []
    with torch.no_grad():
        for seed in tqdm(cfg.identity_seeds, desc="sampling faces", unit="face"):
            ident = model.sample_identity(1, seed, cfg.sigma)
            for tag, expr in (("neutral", None), ("expr", cfg.expression)):
                path = out / f"identity{seed:02d}_{tag}.obj"
                save_mesh(path, model(ident, expr)[0], model.faces)
                files.append(str(path))
        v, f = loop_subdivide(model(model.sample_identity(1, cfg.identity_seeds[0], cfg.sigma))[0].numpy(),
                              model.faces.numpy(), 1)
        path = out / f"identity{cfg.identity_seeds[0]:02d}_loop1.obj"
        save_mesh(path, v, f)
        files.append(str(path))
    summary = {"model": {"region": cfg.region, "verts": model.n_verts, "faces": int(model.faces.shape[0]),
                         "identity": model.n_identity, "expression": model.n_expression},
               "files": files}
    if cfg.lego:
        log("LeGO: stylizing held-out targets ...")
        lego = run_lego_demo(out / "lego", res=cfg.res, spp=cfg.spp, frames=cfg.frames, model=model)
        summary["lego"] = {"summary": str(out / "lego" / "summary.json"), "overview": str(out / "lego" / "overview.png"),
                           "note": lego.get("note")}
        if lego.get("note"):
            log(f"LeGO: {lego['note']}")
    summary["seconds"] = round(time.time() - t0, 2)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    write_resolved(cfg, out, seeds={"identity_seeds": list(cfg.identity_seeds)})
    for p in files:
        log(f"wrote {p}")
    if cfg.lego:
        log(f"wrote {out / 'lego'}/ (overview: {out / 'lego' / 'overview.png'})")
    log(f"demo finished in {summary['seconds']} s -> {out}/")
    return summary


def demo_styles(styles: Sequence[str | os.PathLike | Style] | None = None, ds_fallback: bool = True
                ) -> tuple[list[Style], str | None]:
    """The demo's styles and a note: ``styles`` as given (loaded), else the shipped styles
    (:data:`DEMO_STYLES` first) then ``runs/*/D_T.pt``, two at most; with none and
    ``ds_fallback``, the pretrained D_S as an unstylized stand-in (the note says so)."""
    if styles:
        runs = list(styles)
    else:  # the shipped styles first (DEMO_STYLES leading), then the user's own runs
        shipped = sorted((p.parent for p in STYLE_ASSETS.glob("*/D_T.pt")),
                         key=lambda d: (DEMO_STYLES.index(d.name) if d.name in DEMO_STYLES else len(DEMO_STYLES), d.name))
        runs = (shipped + sorted(p.parent for p in Path("runs").glob("*/D_T.pt")))[:2]
    loaded = [s if isinstance(s, Style) else load_style(s) for s in runs]
    if loaded:
        return loaded, None
    if not ds_fallback:
        raise StyleError("no fine-tuned styles found (runs/*/D_T.pt); run `mi-lego finetune` first")
    from ..nets import load_checkpoint
    from .finetune import DS_ASSET, resolve_ds_path

    ds, _ = load_checkpoint(resolve_ds_path(DS_ASSET))
    return [Style(ds, "D_S (no style)")], "no fine-tuned D_T found: D_S stands in (unstylized output)"


def demo_targets(model, out: Path, n_targets: int = 3, seed: int = 900, sigma: float = 0.8) -> list[tuple]:
    """``n_targets`` held-out faces and one Loop-subdivided face, written to ``out/*.obj``:
    ``[(name, verts float32 (V, 3), faces int (F, 3), template name)]``."""
    from ..mesh import loop_subdivide

    out.mkdir(exist_ok=True)
    ids = model.sample_identity(n_targets + 1, seed=seed, sigma=sigma)
    with torch.no_grad():
        tv = model(ids, torch.zeros(1, model.n_expression))
    targets = []
    for i in range(n_targets):
        save_mesh(out / f"target_{i}.obj", tv[i], model.faces)
        targets.append((f"target_{i}", tv[i].numpy(), model.faces.numpy(), "head"))
    lv, lf = loop_subdivide(tv[n_targets].numpy(), model.faces.numpy(), 1)
    save_mesh(out / "target_loop1.obj", lv, lf)
    targets.append(("target_loop1", lv, lf, "loop1"))
    return targets


def run_lego_demo(out: str | os.PathLike, styles: Sequence[str | os.PathLike | Style] | None = None,
                  n_targets: int = 3, target_seed: int = 900, sigma: float = 0.8, frames: int = 12,
                  res: int = 192, spp: int = 8, ds_fallback: bool = True, model=None,
                  encode: str = "auto") -> dict[str, Any]:
    """End-to-end LeGO demo: three held-out identities and one Loop-subdivided target,
    stylized with two styles; one animated.

    Args:
        out: output folder.
        styles: two style runs (``runs/<name>`` with ``D_T.pt``, or :class:`Style` objects);
            default :func:`demo_styles`.
        encode: how targets are encoded (:func:`mi_lego.lego.fit.fit_coefficients`: auto | mage | fit).
        res, spp: render size (px) and samples per pixel.
    Writes ``out/targets/*.obj`` (the held-out faces, Loop target), ``out/<style>/*.obj`` and
    ``*.exr`` (eval-rig front render, linear), ``out/animation/`` (OBJ, PNG, GIF),
    ``out/overview.png`` (rows: targets; columns: target, each style), ``out/summary.json``.
    Returns the summary.
    """
    import imageio.v2 as imageio

    from ..face import FaceModel
    from ..render import Renderer, write_exr
    from .fit import FitConfig, fit_coefficients

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model or FaceModel("head")
    loaded, note = demo_styles(styles, ds_fallback)
    targets = demo_targets(model, out / "targets", n_targets, target_seed, sigma)
    tmpl_cache = {k: template(k, model) for k in ("head", "loop1")}
    summary: dict[str, Any] = {"styles": [s.name for s in loaded], "note": note, "targets": {}}
    fcfg = FitConfig(rounds=8)
    fits = {}
    for name, v, f, tk in targets:
        fits[name] = fit_coefficients((v, f), model, fcfg, encode)
        summary["targets"][name] = {"encode": fits[name].method, "fit_rms": fits[name].rms, "template": tk}
    grid: list[list[np.ndarray]] = []
    for name, v, f, tk in targets:
        row = [render_front(torch.from_numpy(np.asarray(v))[None], torch.from_numpy(np.asarray(f)), res, spp)[0]]
        pts, faces = tmpl_cache[tk]
        for s in loaded:
            sdir = out / _safe(s.name)
            sdir.mkdir(exist_ok=True)
            # the shipped pipeline (mi-lego stylize): the target's surface, the style read by the
            # landmark warp (per vertex for a style without exemplar coefficients, e.g. the D_S fallback)
            transfer = "warp" if s.has_reference else "vertex"
            sv = stylize_target((np.asarray(v), None if f is None else np.asarray(f)), s, tk, model,
                                transfer=transfer, fit=fits[name])["verts"][None]
            save_mesh(sdir / f"{name}.obj", sv[0], faces)
            r = Renderer(scene("eval"), faces, res=res, spp=spp, sppc=1)
            with torch.no_grad():
                img = r(sv, seed=0)[0, 0]
            write_exr(sdir / f"{name}.exr", {"RGB": img.numpy()}, {"style": s.name, "target": name})
            row.append(render_front(sv, faces, res, spp)[0])
        grid.append(row)
    overview = np.concatenate([np.concatenate(r, axis=1) for r in grid], axis=0)
    with atomic_path(out / "overview.png") as tmp:
        imageio.imwrite(tmp, overview, format="png")
    # the first target as `mi-lego animate` gives it: the face stylize writes, under each frame's expression
    _, v0, f0, _ = targets[0]
    so = surface_offset((np.asarray(v0), None if f0 is None else np.asarray(f0)), loaded[0], "head", model,
                        fit=fits["target_0"])
    anim = animate(loaded[0], fits["target_0"].identity, {"jawOpen": (0.0, 1.0), "mouthSmile_L": (0.0, 0.8)},
                   frames, out / "animation", "head", model, res=res, spp=max(2, spp // 2), offset=so["offset"])
    summary["animation"] = {"style": loaded[0].name, "frames": frames, "mouth_opening": anim.get("mouth_opening"),
                            "surface": anim["surface"]}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
