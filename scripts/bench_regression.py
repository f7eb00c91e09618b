#!/usr/bin/env python
"""Measure the render regression test (``mi-lego render --reference`` + ``mi-lego compare``):

    MI_LEGO_DATA=/work/shared/ict_facekit python scripts/bench_regression.py [--seeds 20]

Per rig: one reference of the neutral 6,706-vertex ICT face (REF_SPP samples in PASSES passes),
then, per seed, a plain render of the unchanged face and of a local nose edit
(:func:`mi_lego.face.edits.local_exaggeration` at the nose tip, radius 0.15, scaled so the
largest vertex move is EDIT_FRACTION of the bounding-box diagonal) at TEST_SPP samples, each
compared with the reference through :func:`mi_lego.render.regression.regression_test`.

- false-alarm rate: share of seeds whose unchanged render fails (target <= 1%).
- detection per view: share of seeds where the edited render fails in that view. A view
  *sees* the edit when the mean over the seeds of the paired difference (edited - unchanged,
  same sampler seed) moves some pixel by at least SEES (linear radiance; the background is 1)
  by more than 6 standard errors. Target: detected in every seed in every view that sees it.

Writes results/bench/regression.json and .md.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RES, REF_SPP, PASSES, TEST_SPP, EDIT_FRACTION, SEES = 32, 4096, 32, 512, 0.0025, 0.05


def nose_edit(face) -> torch.Tensor:
    from mi_lego.face.edits import local_exaggeration

    v = face.neutral
    tip, diag = v[face.landmarks[30]], float((v.max(0).values - v.min(0).values).norm())
    unit = float((local_exaggeration(v, tip, 0.15, 1.0) - v).norm(dim=-1).max())
    return local_exaggeration(v, tip, 0.15, EDIT_FRACTION * diag / unit)


def bench_rig(rig: Path, face, seeds: int, tmp: Path) -> dict:
    from mi_lego.render import Renderer, write_exr
    from mi_lego.render.regression import regression_test, render_reference

    t0 = time.time()
    r = Renderer(rig, face.faces, res=RES, spp=REF_SPP // PASSES, groups=face.vertex_groups, threads=2)
    neutral, edited = face.neutral[None], nose_edit(face)[None]
    mean, var = render_reference(r, neutral, PASSES, seed=0)
    ref = tmp / rig.stem / "ref"
    for view, m, s in zip(r.view_ids, mean, var):
        write_exr(ref / f"{view}.exr", {"RGB": m, "variance": s},
                  {"spp": REF_SPP, "passes": PASSES, "variance_of": "mean"})
    t_ref = time.time() - t0
    r.spp = TEST_SPP
    for s in r.sensors:
        s.sampler().set_sample_count(TEST_SPP)
    false_alarms, detect, diffs, failed_px = 0, {v: 0 for v in r.view_ids}, [], {v: [] for v in r.view_ids}
    t1 = time.time()
    for seed in range(1, seeds + 1):
        imgs = {}
        for kind, verts in (("same", neutral), ("edit", edited)):
            with torch.no_grad():
                img = r(verts, seed=seed)[0].numpy()
            imgs[kind] = img
            folder = tmp / rig.stem / f"{kind}_{seed}"
            for view, im in zip(r.view_ids, img):
                write_exr(folder / f"{view}.exr", {"RGB": im}, {"spp": TEST_SPP})
            res = regression_test(ref, folder)
            if kind == "same":
                false_alarms += not res["passed"]
                for v in r.view_ids:
                    failed_px[v].append(res["views"][v]["failed_pixels"])
            else:
                for v in r.view_ids:
                    detect[v] += res["views"][v]["failed_pixels"] > 0
        diffs.append(imgs["edit"] - imgs["same"])
    d = np.array(diffs, np.float64)[..., 0]  # (seeds, views, H, W), grey
    dm, se = d.mean(0), d.std(0, ddof=1) / np.sqrt(len(d))
    views = {}
    for i, v in enumerate(r.view_ids):
        sig = np.abs(dm[i]) > 6 * np.maximum(se[i], 1e-9)
        change = float(np.abs(dm[i])[sig].max()) if sig.any() else 0.0
        views[v] = {"edit_change": change, "sees_edit": change >= SEES, "detection_rate": detect[v] / seeds,
                    "false_alarm_pixels_max": int(max(failed_px[v]))}
    seen = [v for v in views.values() if v["sees_edit"]]
    return {"rig": rig.name, "views": views, "false_alarm_rate": false_alarms / seeds,
            "false_alarm_target_met": false_alarms / seeds <= 0.01,
            "views_seeing_edit": len(seen), "detection_target_met": all(v["detection_rate"] == 1.0 for v in seen),
            "seconds_reference": round(t_ref, 1), "seconds_tests": round(time.time() - t1, 1)}


def markdown(rec: dict) -> str:
    s = rec["settings"]
    lines = [f"# Render regression benchmark\n\n{s['res']} px, reference {s['ref_spp']} spp in {s['passes']} passes, "
             f"test renders {s['test_spp']} spp, {s['seeds']} seeds, nose edit {s['edit_fraction']:.2%} of the "
             f"diagonal, significance {s['significance']}, variance floor {s['variance_floor']}; a view sees the "
             f"edit when it changes a pixel by >= {s['sees']} (background 1).\n"]
    for r in rec["rigs"]:
        lines += [f"## {r['rig']}\n", f"false-alarm rate {r['false_alarm_rate']:.0%} (target <= 1%: "
                  f"{'met' if r['false_alarm_target_met'] else 'NOT met'}); detection in every view that sees the "
                  f"edit ({r['views_seeing_edit']} views): {'met' if r['detection_target_met'] else 'NOT met'}; reference {r['seconds_reference']} s, "
                  f"tests {r['seconds_tests']} s\n", "| view | edit change | sees edit | detection rate | "
                  "max false-alarm pixels |", "|---|---|---|---|---|"]
        lines += [f"| {v} | {x['edit_change']:.3f} | {'yes' if x['sees_edit'] else 'no'} | {x['detection_rate']:.0%} | "
                  f"{x['false_alarm_pixels_max']} |" for v, x in r["views"].items()]
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    from mi_lego.face import FaceModel
    from mi_lego.io import atomic_write_text, machine_info, package_versions
    from mi_lego.render.regression import SIGNIFICANCE, VARIANCE_FLOOR

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="test seeds per rig (default 20)")
    ap.add_argument("--rigs", nargs="+", default=["lego_hierarchical", "single_front"],
                    help="rig names under scenes/ (default: lego_hierarchical single_front)")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench" / "regression.json"),
                    help="output JSON; the .md goes next to it (default: results/bench/regression.json)")
    args = ap.parse_args()
    face = FaceModel("narrow")
    with tempfile.TemporaryDirectory() as tmp:
        rigs = [bench_rig(ROOT / "scenes" / f"{n}.xml", face, args.seeds, Path(tmp)) for n in args.rigs]
    rec = {"settings": {"res": RES, "ref_spp": REF_SPP, "passes": PASSES, "test_spp": TEST_SPP, "seeds": args.seeds,
                        "edit_fraction": EDIT_FRACTION, "sees": SEES, "significance": SIGNIFICANCE,
                        "variance_floor": VARIANCE_FLOOR},
           "rigs": rigs, "versions": package_versions(), "machine": machine_info()}
    out = Path(args.out)
    atomic_write_text(out, json.dumps(rec, indent=1) + "\n")
    atomic_write_text(out.with_suffix(".md"), markdown(rec))
    print(markdown(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
