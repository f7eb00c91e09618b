"""How often the contour check (:func:`mi_lego.reconstruct.detect.off_skin_contour`) flags dlib's jaw
points, and whether they were off the face, on synthetic photos with known truth of *training*
faces (the landmark offsets' faces, identity seed 9100: never used to choose the check's threshold).

For each photo (faces x yaws, random light, clutter on every other photo, JPEG q88, as
:func:`mi_lego.reconstruct.landmark_offsets.collect` renders them), each of dlib's 17 contour points
counts as **off the face** when at least 4 of the check's 6 samples inside it fall outside the
photo's true face coverage (the rendered mesh). Writes results/reconstruct_contour_check.{json,md}.

    MI_LEGO_DATA=../shared/ict_facekit .venv/bin/python scripts/reconstruct_contour_check.py [--faces 16]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main() -> int:
    from mi_lego.export.uv import ict_uvs
    from mi_lego.face import FaceModel
    from mi_lego.io import atomic_write_text, machine_info, package_versions
    from mi_lego.reconstruct.detect import OFF_SKIN, LandmarkDetector, contour_samples, eye_distance, off_skin_contour
    from mi_lego.reconstruct.image import Photo, ReconstructError
    from mi_lego.reconstruct.landmark_offsets import TRAIN_EXPR_SEED, TRAIN_ID_SEED, TRAIN_YAWS
    from mi_lego.reconstruct.synth import clutter, interior_truth, procedural_albedo, render_photo

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--faces", type=int, default=16)
    ap.add_argument("--out", default="results/reconstruct_contour_check")
    args = ap.parse_args()
    t0 = time.time()
    model = FaceModel("head")
    uvs = ict_uvs(model.faces.numpy(), model.n_verts)
    det = LandmarkDetector()
    ids = model.sample_identity(args.faces, TRAIN_ID_SEED)
    exprs = model.sample_expression(args.faces, TRAIN_EXPR_SEED, p_active=0.08, max_weight=0.6)
    rng = np.random.default_rng(TRAIN_ID_SEED)
    cache: dict = {}
    full = None
    rows = []
    for k in range(args.faces):
        alb = procedural_albedo(model, uvs, TRAIN_ID_SEED + k)
        inner = interior_truth(TRAIN_ID_SEED + k, full)
        full = inner[0]
        ex = (exprs[k] * float(rng.uniform(0, 1))).numpy()
        for j, yaw in enumerate(TRAIN_YAWS):
            sd = np.array([rng.uniform(-0.7, 0.7), rng.uniform(-0.8, -0.1), -1.0])
            cl = bool((k + j) % 2)
            ph = render_photo(cache, model, uvs, alb, ids[k].numpy(), ex, yaw_deg=yaw + rng.normal(0, 3),
                              pitch_deg=rng.normal(0, 4), size=640, fov=30.0,
                              background=clutter(640, TRAIN_ID_SEED + 100 * k + j) if cl else None,
                              sun_dir=tuple(sd / np.linalg.norm(sd)), sun=rng.uniform(1.6, 2.4),
                              ambient=rng.uniform(0.35, 0.55), seed=int(rng.integers(1 << 20)), interior=inner)
            try:
                d = det.detect(Photo(path=Path(f"train_{k}_{j}"), rgb=ph.rgb), min_eye_px=1.0)
            except ReconstructError as e:
                print(f"face {k} yaw {yaw}: {e}", file=sys.stderr)
                continue
            s = np.rint(contour_samples(d.landmarks)).astype(int)
            x, y = np.clip(s[..., 0], 0, 639), np.clip(s[..., 1], 0, 639)
            outside = (~ph.mask[y, x]).sum(1)
            off = outside >= 4
            flag = off_skin_contour(ph.rgb, d.landmarks)[:17]
            # dlib's own error against the true landmark projections (% of the true eye distance):
            # a photo where dlib fails outright also misplaces the nose tip the check measures skin at
            rms = 100 * float(np.sqrt(((d.landmarks - ph.landmarks) ** 2).sum(1).mean()) / eye_distance(ph.landmarks))
            rows.append({"face": k, "yaw": float(yaw), "clutter": cl, "off": np.flatnonzero(off).tolist(),
                         "flagged": np.flatnonzero(flag).tolist(), "outside_samples": outside.tolist(),
                         "dlib_rms_pct_eye": rms})
            print(f"face {k} yaw {yaw:+.0f} clutter {cl}: dlib {rms:.1f} % off {rows[-1]['off']} "
                  f"flagged {rows[-1]['flagged']} (samples outside: {outside[flag].tolist()})", flush=True)
    n = 17 * len(rows)
    tp = sum(len(set(r["off"]) & set(r["flagged"])) for r in rows)
    fp = sum(len(set(r["flagged"]) - set(r["off"])) for r in rows)
    fn = sum(len(set(r["off"]) - set(r["flagged"])) for r in rows)
    by = {}
    for cl in (False, True):
        rs = [r for r in rows if r["clutter"] == cl]
        by["clutter" if cl else "plain"] = {
            "photos": len(rs), "points": 17 * len(rs), "off": sum(len(r["off"]) for r in rs),
            "flagged": sum(len(r["flagged"]) for r in rs),
            "flagged_and_off": sum(len(set(r["off"]) & set(r["flagged"])) for r in rs),
            "photos_with_a_flag": sum(bool(r["flagged"]) for r in rs)}
    rec = {"script": "scripts/reconstruct_contour_check.py", "faces": args.faces, "yaws": list(TRAIN_YAWS),
           "identity_seed": TRAIN_ID_SEED, "expression_seed": TRAIN_EXPR_SEED, "threshold": OFF_SKIN,
           "points": n, "flagged_and_off": tp, "flagged_not_off": fp, "off_not_flagged": fn, "by_background": by,
           "photos": rows, "time_s": time.time() - t0,
           "versions": package_versions(), "machine": machine_info()}
    out = Path(args.out)
    atomic_write_text(out.with_suffix(".json"), json.dumps(rec, indent=1))
    lines = ["# The contour check on training faces (synthetic photos, known truth)", "",
             f"Written by `{rec['script']}`; {len(rows)} photos of {args.faces} training faces (identity seed "
             f"{TRAIN_ID_SEED}, expression seed {TRAIN_EXPR_SEED}; yaws {', '.join(f'{y:g}' for y in TRAIN_YAWS)} deg "
             f"+ noise), threshold {OFF_SKIN:g}; a contour point is *off the face* when 4 or more of the check's 6 "
             "samples inside it fall outside the true face coverage. "
             f"Versions {rec['versions']}; {rec['time_s']:.0f} s.", "",
             "| background | photos | contour points | off the face | flagged | flagged and off | photos with a flag |",
             "|---|---|---|---|---|---|---|"]
    for name, b in by.items():
        lines.append(f"| {name} | {b['photos']} | {b['points']} | {b['off']} | {b['flagged']} | "
                     f"{b['flagged_and_off']} | {b['photos_with_a_flag']} |")
    lines += ["", f"All: {tp} flagged and off, {fp} flagged but on the face, {fn} off but not flagged "
              f"(of {n} points).", "", "Photos with a flagged or an off point:", "",
              "| face | yaw | clutter | dlib RMS % IOD | off | flagged (samples outside the face, of 6) |",
              "|---|---|---|---|---|---|"]
    for r in rows:
        if r["off"] or r["flagged"]:
            flagged = ", ".join(f"{i} ({r['outside_samples'][i]})" for i in r["flagged"]) or "-"
            lines.append(f"| {r['face']} | {r['yaw']:g} | {'yes' if r['clutter'] else 'no'} | {r['dlib_rms_pct_eye']:.1f} | "
                         f"{', '.join(map(str, r['off'])) or '-'} | {flagged} |")
    lines.append("")
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
