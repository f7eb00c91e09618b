#!/usr/bin/env python
"""A style whose exemplar was not made by the recipe ops: `exemplar init` + a hand-style edit
(radial warps around landmarks, `mi_lego.face.edits.hand_style`), fine-tuned with the default
config, read out as ``mi-lego stylize`` does (the landmark warp, and per vertex for comparison) and judged on Table 1's held-out faces against the same warp applied to each of them.

Writes results/hand_exemplar.md and .json (config, seed, versions, machine). Resumable: the
fine-tune checkpoints into RUNS/dt.

    MI_LEGO_DATA=../shared/ict_facekit python scripts/hand_exemplar.py [--runs runs/hand_exemplar]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MI_LEGO_DATA", str(REPO.parent / "shared" / "ict_facekit"))

from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402

IDENTITY_SEED = 111


def main() -> int:
    from mi_lego.config import load_config, to_dict
    from mi_lego.eval.benchmark import HELD_OUT_SEED, benchmark_faces
    from mi_lego.eval.deformation_transfer import deformation_transfer, dt_markers
    from mi_lego.eval.judges import region_masks, style_fraction
    from mi_lego.face import FaceModel
    from mi_lego.face.edits import HAND_WARPS, hand_style
    from mi_lego.lego.exemplars import init_exemplar, load_exemplar
    from mi_lego.lego.finetune import FinetuneConfig, finetune
    from mi_lego.lego.stylize import load_style, style_ds, stylize
    from mi_lego.lego.warp import style_field
    from mi_lego.mesh import save_mesh
    from mi_lego.resources import config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", default=str(REPO / "runs" / "hand_exemplar"))
    ap.add_argument("--results", default=str(REPO / "results"))
    ap.add_argument("--iterations", type=int, help="fine-tune iterations (default: the config's)")
    ap.add_argument("--n-identities", type=int, default=10)
    args = ap.parse_args()
    runs, t0 = Path(args.runs), time.time()
    model = FaceModel("head")
    ex_dir = runs / "exemplar"
    if not (ex_dir / "M_T.obj").is_file():
        ex = init_exemplar(ex_dir, IDENTITY_SEED, 0.8, "head", model)
        save_mesh(ex_dir / "M_T.obj", hand_style(ex.ms, model.landmarks), model.faces)
    ex = load_exemplar(ex_dir)
    ov = {"style": str(ex_dir), "progress": True}
    if args.iterations:
        ov["iterations"] = args.iterations
    cfg = load_config(FinetuneConfig, config("finetune"), ov)
    run = runs / "dt"
    if not (run / "D_T.pt").is_file():
        finetune(cfg, run, resume=(run / "checkpoint.pt").is_file())
    style = load_style(run)
    ds = style_ds(style)
    masks, faces = region_masks(model), model.faces.numpy()
    mk = dt_markers(model)
    ms, mt = ex.ms.numpy(), ex.mt.numpy()
    rows = []
    warp = style.warp("head", model.neutral, model.faces, model)
    for f in benchmark_faces(model, args.n_identities):
        i, e = f["identity"][None], f["expression"][None]
        with torch.no_grad():
            t = model(i, e)[0]
            d_vertex = style_field(style.net, ds, i, e, model.neutral)[0].numpy()
            d_lego = style_field(style.net, ds, i, e, warp(t))[0].numpy()   # the shipped read-out
        d_gt = (hand_style(t, model.landmarks) - t).numpy()
        tv = t.numpy()
        d_dt = deformation_transfer(ms, faces, mt, tv, faces, mk, mk) - tv
        rows.append({"face": f["name"], **{k: style_fraction(d, d_gt, masks["surface"])
                                           for k, d in (("lego", d_lego), ("lego_vertex", d_vertex),
                                                        ("offset", mt - ms), ("dt", d_dt))}})
    with torch.no_grad():
        rec = stylize(style.net, ex.identity, ex.expression, model.neutral)[0].numpy()
    diag = float(np.linalg.norm(mt.max(0) - mt.min(0)))
    summary = {k: {"mean": float(np.mean([r[k] for r in rows])), "min": float(np.min([r[k] for r in rows]))}
               for k in ("lego", "lego_vertex", "offset", "dt")}
    summary["exemplar_error_pct_diag"] = float(100 * np.linalg.norm(rec - mt, axis=1).mean() / diag)
    summary["exemplar_max_displacement_pct_diag"] = float(100 * np.linalg.norm(mt - ms, axis=1).max() / diag)
    cmd = "python scripts/hand_exemplar.py" + "".join(f" {a}" for a in sys.argv[1:])
    doc = {"command": cmd, "summary": summary, "rows": rows, "warps": [list(w) for w in HAND_WARPS],
           "exemplar_identity_seed": IDENTITY_SEED, "held_out_seed": HELD_OUT_SEED, "finetune": to_dict(cfg),
           "run": str(run), "wall_s": time.time() - t0, "machine": machine_info(), "versions": package_versions()}
    out = Path(args.results)
    atomic_write_text(out / "hand_exemplar.json", json.dumps(doc, indent=1, default=str))
    s = summary
    md = ["# A hand-made exemplar (not a recipe): does the shipped method carry it?", "",
          f"Generated by `{cmd}`; config, seeds, versions and machine in `hand_exemplar.json`.", "",
          f"Exemplar: `mi_lego.lego.exemplars.init_exemplar` (identity seed {IDENTITY_SEED}) and M_T = "
          "`mi_lego.face.edits.hand_style(M_S)`: radial warps around landmarks 1 / 15 (cheekbones pushed out) "
          "and 36 / 45 (outer eye corners lifted), largest move "
          f"{s['exemplar_max_displacement_pct_diag']:.2f} % of the diagonal. Fine-tuned with the default "
          "`configs/finetune.toml`. Ground truth on each held-out face (seed "
          f"{HELD_OUT_SEED}, {args.n_identities} identities, neutral + one expression, true coefficients): the "
          "same warps around *its* landmarks.", "",
          "| method | style fraction, mean | lowest |", "|---|---|---|",
          f"| LeGO (shipped method: landmark-warp read-out) | {s['lego']['mean']:.3f} | {s['lego']['min']:.3f} |",
          f"| LeGO, the style read at each vertex's own template point | {s['lego_vertex']['mean']:.3f} | "
          f"{s['lego_vertex']['min']:.3f} |",
          f"| offset M_T - M_S | {s['offset']['mean']:.3f} | {s['offset']['min']:.3f} |",
          f"| Deformation Transfer | {s['dt']['mean']:.3f} | {s['dt']['min']:.3f} |", "",
          f"D_T(z_ref) is {s['exemplar_error_pct_diag']:.3f} % of the diagonal from M_T (mean per vertex; "
          "the bar: 0.3 %).", ""]
    atomic_write_text(out / "hand_exemplar.md", "\n".join(md))
    print("\n".join(md[-7:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
