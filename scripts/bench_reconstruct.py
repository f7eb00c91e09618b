#!/usr/bin/env python
"""Benchmark the photometric fit's step (`mi-lego reconstruct`'s refinement): seconds per step with
the default `PhotoScene` (a differentiable forward leaves its positions in the scene, so a step
rebuilds the acceleration structure once) against the baseline that writes them again in the
backward (`scene.REUSE_POSITIONS = False`: two rebuilds per step), and against the default run
with one Dr.Jit and one torch thread (`reconstruct --deterministic`, `render.backend.single_threaded`:
bit-reproducible; the record says whether its calls were bit-identical), interleaved in one run.

One synthetic photo of a *training* face (identity seed 9100, face 0: never a tuning or validation
face), 512 px; the landmark fit once; then per round one `refine` of `--iters` steps with each path,
in turns, so that a drifting shared CPU slows both alike; a call's time per step is its median step
(timed through refine's progress callback). Steady = median over the rounds; paired = median of each
round's ratio. Writes results/bench/reconstruct.json and reconstruct.md.

    python scripts/bench_reconstruct.py                     # 12 rounds x 30 steps, 160 px
    python scripts/bench_reconstruct.py --rounds 3 --iters 20
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MI_LEGO_DATA", "/work/shared/ict_facekit")

from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--iters", type=int, default=30, help="photometric steps per timed refine call")
    ap.add_argument("--res", type=int, default=160, help="fitting render size (the default fit's)")
    ap.add_argument("--spp", type=int, default=8)
    ap.add_argument("--out", default=str(REPO / "results" / "bench" / "reconstruct"),
                    help="output stem (.json and .md are added)")
    args = ap.parse_args(argv)

    import mi_lego.reconstruct.scene as scene_mod
    from mi_lego.export.uv import ict_uvs
    from mi_lego.face import FaceModel
    from mi_lego.reconstruct.landmark_fit import fit_landmarks
    from mi_lego.reconstruct.photometric import LIGHT_FIRST, make_crop, refine
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    model = FaceModel("head")
    uvs = ict_uvs(model.faces.numpy(), model.n_verts)
    ident = model.sample_identity(1, 9100)[0].numpy()
    shot = render_photo({}, model, uvs, procedural_albedo(model, uvs, 9100), ident,
                        np.zeros(model.n_expression, np.float32), size=512, spp=16, seed=0)
    lm = shot.landmarks.astype(np.float64)  # the true projections: the benchmark times steps, not dlib
    init = fit_landmarks(model, [lm], [(512, 512)], iters=100)
    crop = make_crop(shot.rgb, lm, args.res)[0]
    kw = dict(res=args.res, iters=args.iters, spp=args.spp, slide_contour=True, **LIGHT_FIRST)

    from contextlib import nullcontext

    from mi_lego.render.backend import single_threaded

    # name -> (positions left in the scene, one thread each)
    paths = {"default (positions left in the scene: one rebuild per step)": (True, False),
             "baseline (the backward writes them again: two rebuilds per step)": (False, False),
             "deterministic (the default with one Dr.Jit and one torch thread)": (True, True)}
    refine(model, uvs, [crop], [lm], init, **{**kw, "iters": 3})  # kernel cache and allocator warm
    times = {name: [] for name in paths}
    det_fits = []  # the deterministic path's (identity, albedo) of every round
    try:
        for r in range(args.rounds):
            for name, (reuse, det) in paths.items():
                scene_mod.REUSE_POSITIONS = reuse
                stamps = [time.perf_counter()]
                with single_threaded() if det else nullcontext():
                    fit = refine(model, uvs, [crop], [lm], init, progress=lambda n: stamps.append(time.perf_counter()),
                                 **kw)
                if det:
                    det_fits.append((fit.identity, fit.albedo))
                # median step (the call's set-up, direction search and final renders left out)
                times[name].append(statistics.median(np.diff(stamps[1:])))
            print(f"round {r + 1}/{args.rounds}: " + ", ".join(f"{t[-1]:.3f}" for t in times.values()) + " s/step",
                  flush=True)
    finally:
        scene_mod.REUSE_POSITIONS = True
    dt, bt, st = times.values()

    def paired_ratio(other):
        """Median and interquartile range over the rounds of ``other`` / the default, per round."""
        r = [o / d for d, o in zip(dt, other)]
        q = statistics.quantiles(r, n=4) if len(r) > 1 else [r[0]] * 3
        return {"median": statistics.median(r), "iqr": [q[0], q[2]]}

    pb, ps = paired_ratio(bt), paired_ratio(st)
    identical = all(np.array_equal(a, det_fits[0][0]) and np.array_equal(b, det_fits[0][1]) for a, b in det_fits)
    rec = {"script": "scripts/bench_reconstruct.py",
           "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "config": {"rounds": args.rounds, "iters_per_call": args.iters, "res": args.res, "spp": args.spp,
                      "photo": "512 px synthetic, training identity seed 9100, neutral", "schedule": "LIGHT_FIRST",
                      "slide_contour": True, "threads": os.cpu_count()},
           "machine": machine_info(), "versions": package_versions(),
           "seconds_per_step": {n: t for n, t in times.items()},
           "steady_s_per_step": {n: statistics.median(t) for n, t in times.items()},
           "paired_baseline_over_default": pb, "paired_deterministic_over_default": ps,
           "deterministic_calls_bit_identical": bool(identical), "deterministic_calls": len(det_fits)}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out.with_suffix(".json"), json.dumps(rec, indent=1))
    md = ["# Photometric fit step benchmark", "",
          f"Generated by `python scripts/bench_reconstruct.py` ({rec['date_utc']}); config {rec['config']}; "
          f"machine {rec['machine']}; versions {rec['versions']}.", "",
          "Wall seconds per photometric step: the median step of one refine call (set-up, the light "
          "direction search and the final renders left out); the paths take turns, one call each per round.", "",
          "| path | steady s / step | per round |", "|---|---|---|"]
    for n, t in times.items():
        md.append(f"| {n} | {statistics.median(t):.3f} | {', '.join(f'{x:.3f}' for x in t)} |")
    md += ["", f"Baseline / default, paired over the rounds: **{pb['median']:.2f}x** "
               f"(IQR {pb['iqr'][0]:.2f}-{pb['iqr'][1]:.2f}).",
           f"Deterministic / default, paired over the rounds: **{ps['median']:.2f}x** "
           f"(IQR {ps['iqr'][0]:.2f}-{ps['iqr'][1]:.2f}); its {len(det_fits)} calls' identity and albedo "
           f"{'bit-identical' if identical else 'NOT bit-identical'}.", ""]
    atomic_write_text(out.with_suffix(".md"), "\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
