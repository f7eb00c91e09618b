#!/usr/bin/env python
"""The shipped method's two choices, checked on validation faces (seed 5000, never Table 1's
held-out seed 7000; true coefficients, the Table 1 judge): the jaw-opened style input of D_T
(``style_jaw``) and the landmark-warp read-out of ``mi-lego stylize`` (``--transfer warp``).

For each style: the exemplar's offset ``M_T - M_S`` (the naive baseline), and the style field
``s = D_T - D_S`` read at each vertex's own template point and through the warp, for the shipped
D_T and for every ``--compare`` folder of D_T (e.g. the styles shipped before, without the jaw
input: ``git show <commit>:mi_lego/assets/styles/<style>/D_T.pt``). Also the style fraction of the
offset read through the warp (what a perfect field would give).

Writes results/lego_validation.md and .json.

    MI_LEGO_DATA=../shared/ict_facekit python scripts/lego_validation.py [--compare runs/old_styles]

``runs/old_styles`` as in results/lego_validation.md (the styles shipped before the jaw input):

    for s in big_eyes short_nose wide_jaw big_cranium caricature long_face pointed_chin toon; do
      mkdir -p runs/old_styles/$s
      git show 152ae8e:mi_lego/assets/styles/$s/D_T.pt > runs/old_styles/$s/D_T.pt
    done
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

VALIDATION_SEED = 5000


def main() -> int:
    from mi_lego.eval.benchmark import STYLES, benchmark_faces, ground_truth
    from mi_lego.eval.judges import region_masks, style_fraction
    from mi_lego.face import FaceModel
    from mi_lego.lego.exemplars import ensure_style
    from mi_lego.lego.stylize import load_style, style_ds, template
    from mi_lego.lego.warp import JAW, SIGMA, style_field
    from mi_lego.mesh.registration import closest_points

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-identities", type=int, default=6)
    ap.add_argument("--compare", nargs="*", default=[], help="folders of <style>/D_T.pt to compare with")
    ap.add_argument("--results", default=str(REPO / "results"))
    args = ap.parse_args()
    t0 = time.time()
    model = FaceModel("head")
    skin = region_masks(model)["surface"]
    pts, faces = template("head", model)
    val = benchmark_faces(model, args.n_identities, VALIDATION_SEED)
    with torch.no_grad():
        targets = [model(f["identity"][None], f["expression"][None])[0] for f in val]
    sources = {"shipped": None} | {Path(c).name: Path(c) for c in args.compare}
    res: dict[str, dict[str, float]] = {}
    for style in STYLES:
        ex = ensure_style(style, model)
        o = (ex.mt - ex.ms).numpy()
        gts = [ground_truth(style, t.numpy(), model) - t.numpy() for t in targets]   # once per face, not per source
        rows: dict[str, list[float]] = {}
        for name, folder in sources.items():
            st = load_style(style if folder is None else folder / style)
            ds = style_ds(st)
            warp = st.warp("head", pts, faces, model)
            for f, t in zip(val, targets):
                xs = warp(t)
                i, e = f["identity"][None], f["expression"][None]
                with torch.no_grad():
                    rows.setdefault(f"{name}, vertex", []).append(
                        style_field(st.net, ds, i, e, pts)[0].numpy())
                    rows.setdefault(f"{name}, warp", []).append(style_field(st.net, ds, i, e, xs)[0].numpy())
                if name == "shipped":
                    rows.setdefault("offset", []).append(o)
                    # the offset read through the same warp (barycentric on the template)
                    _, fi, bc = closest_points(xs.numpy(), pts.numpy(), faces.numpy())
                    rows.setdefault("offset, warp", []).append(np.einsum("nk,nkd->nd", bc, o[faces.numpy()[fi]]))
        res[style] = {k: float(np.mean([style_fraction(d, g, skin) for d, g in zip(v, gts)])) for k, v in rows.items()}
        print(style, {k: round(v, 3) for k, v in res[style].items()}, flush=True)
    keys = list(res[STYLES[0]])
    mean = {k: float(np.mean([res[s][k] for s in STYLES])) for k in keys}
    above = {k: int(sum(res[s][k] > res[s]["offset"] for s in STYLES)) for k in keys}
    cmd = "python scripts/lego_validation.py" + "".join(f" {a}" for a in sys.argv[1:])
    doc = {"command": cmd, "seed": VALIDATION_SEED, "n_identities": args.n_identities, "warp_sigma": SIGMA,
           "warp_jaw": JAW, "compare": args.compare, "per_style": res, "mean": mean, "styles_above_offset": above,
           "wall_s": time.time() - t0, "machine": machine_info(), "versions": package_versions()}
    out = Path(args.results)
    atomic_write_text(out / "lego_validation.json", json.dumps(doc, indent=1))
    md = ["# The shipped method's choices on validation faces", "",
          f"Generated by `{cmd}`; versions and machine in `lego_validation.json`. Seed {VALIDATION_SEED}, "
          f"{args.n_identities} identities x (neutral + one expression), true coefficients; style fraction against "
          "`GT(T) = sculpt(T, recipe)` (Table 1's judge) over the head surface. `vertex`: the style field read at "
          "each vertex's own template point; `warp`: read where the face lands on the exemplar once aligned by the "
          f"landmarks (`mi_lego.lego.warp`, sigma {SIGMA}, jaw {JAW}); `shipped`: mi_lego/assets/styles"
          + (f"; compared with {', '.join(f'`{c}`' for c in args.compare)}" if args.compare else "") + ".", "",
          "| field, read-out | mean | styles above the offset | " + " | ".join(STYLES) + " |",
          "|---|---|---|" + "---|" * len(STYLES)]
    for k in keys:
        md.append(f"| {k} | {mean[k]:.3f} | {above[k]} / {len(STYLES)} | "
                  + " | ".join(f"{res[s][k]:.3f}" for s in STYLES) + " |")
    atomic_write_text(out / "lego_validation.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
