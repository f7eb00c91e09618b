#!/usr/bin/env python
"""How close does each target encoding put the encoded face to the true vertices, and what does
carrying the target's surface onto it keep? (docs/lego.md sections 4 and 7: why ``stylize``
encodes with ``mage+fit`` and carries the surface onto ``face(c)``.)

Validation faces only (seed 5000, neutral + one expression each: never Table 1's held-out seed
7000), in Table 1's five input forms, and rotated copies of the simplified form in ICT's OBJ
units (cm) to test the placement. For every face, form and encoding
(:func:`mi_lego.lego.fit.fit_coefficients`: ``mage``, ``fit``, ``mage+fit``) it reports the mean
per-vertex distance to the true head-topology vertices, face region, % of the diagonal, of

- ``face(c)``: the face model's face of the encoded coefficients;
- ``D_S(c)``: D_S's face of them (D_S's own error included);
- ``S from face(c)`` / ``S from D_S(c)``: that face carried onto the target's surface
  (:func:`mi_lego.lego.transport.with_detail`: the detail read from the target's vertices);
- ``S from face(c), facets``: the same with the detail read from the target's triangles
  (``carry_detail(source="facets")``, the carry before 20 December; local surface fits for the cloud).

A second table repeats the carry on the same faces with a smooth 0.5 % bump at the nose tip, a
surface the face model cannot express (``mage+fit`` only): there the carry must keep the bump.

Writes results/encode_study.md and .json.

    MI_LEGO_DATA=../shared/ict_facekit python scripts/encode_study.py [--n-identities 3]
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
ENCODINGS = ("mage", "fit", "mage+fit")
ROTATIONS = (10.0, 25.0, 45.0, 90.0)   # degrees about a tilted axis, plus cm units and a shift


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-identities", type=int, default=3)
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args()

    from mi_lego.eval import table1 as T
    from mi_lego.eval.benchmark import FORMS, benchmark_faces, make_form
    from mi_lego.eval.judges import diagonal
    from mi_lego.lego.fit import fit_coefficients
    from mi_lego.lego.stylize import stylize
    from mi_lego.lego.transport import carry_detail, with_detail
    from mi_lego.mage.align import Similarity, unit_candidates
    from mi_lego.mesh.registration import axis_rotation

    torch.set_num_threads(2)
    t0 = time.time()
    model, ds, skin, mask = T._model(), T._ds(), T._skin(), T._masks()["face"]
    faces = benchmark_faces(model, args.n_identities, VALIDATION_SEED, True)
    forms: dict = {}
    placement: dict = {}
    bump: dict = {}
    for face in faces:
        with torch.no_grad():
            truth = model(face["identity"][None], face["expression"][None])[0].numpy()
        diag = diagonal(truth)
        for i, form in enumerate(FORMS):
            fv, ff = make_form(truth, model.faces.numpy(), form, seed=VALIDATION_SEED + i)
            for enc in ENCODINGS:
                t1 = time.time()
                r = fit_coefficients((fv, ff), model, method=enc)
                secs = time.time() - t1

                def err(x):
                    x = x.numpy() if torch.is_tensor(x) else x
                    return float(np.linalg.norm(r.from_model_frame(x) - truth, axis=1)[mask].mean() / diag * 100)

                with torch.no_grad():
                    fc = model(r.identity, r.expression)[0]
                    dsc = stylize(ds, r.identity, r.expression, model.neutral)[0]
                tv = r.to_model_frame(fv)
                row = {"face(c)": err(fc), "D_S(c)": err(dsc),
                       "S from face(c)": err(with_detail(fc, fc, model.faces, tv, ff, skin)[0]),
                       "S from D_S(c)": err(with_detail(dsc, dsc, model.faces, tv, ff, skin)[0]),
                       "s": secs}
                if form != "original":  # the template's own topology is taken exactly, by either carry
                    row["S from face(c), facets"] = err(carry_detail(fc, fc, model.faces, tv, ff, skin, source="facets")[0])
                forms.setdefault(form, {}).setdefault(enc, []).append(row)
            print(f"{face['name']} {form} done ({time.time() - t0:.0f} s)", flush=True)
        # beyond the model's span: a smooth bump of 0.01 units (0.5 % of the diagonal) at the nose tip
        tip = truth[model.landmarks[30].item()]
        w = np.clip(1 - (np.linalg.norm(truth - tip, axis=1) / 0.15) ** 2, 0, None) ** 2
        bumped = (truth + 0.01 * w[:, None] * np.array([0.0, 0.0, 1.0])).astype(np.float32)
        for i, form in enumerate(FORMS):
            if form == "original":
                continue
            fv, ff = make_form(bumped, model.faces.numpy(), form, seed=VALIDATION_SEED + i)
            r = fit_coefficients((fv, ff), model, method="mage+fit")

            def err_b(x):
                x = x.numpy() if torch.is_tensor(x) else x
                return float(np.linalg.norm(r.from_model_frame(x) - bumped, axis=1)[mask].mean() / diag * 100)

            with torch.no_grad():
                fc = model(r.identity, r.expression)[0]
            tv = r.to_model_frame(fv)
            bump.setdefault(form, []).append(
                {"face(c)": err_b(fc), "S from face(c)": err_b(with_detail(fc, fc, model.faces, tv, ff, skin)[0]),
                 "S from face(c), facets": err_b(carry_detail(fc, fc, model.faces, tv, ff, skin, source="facets")[0])})
        sv, sf = make_form(truth, model.faces.numpy(), "simplified", seed=VALIDATION_SEED + 2)
        for deg in ROTATIONS:
            A = Similarity(unit_candidates()["cm (ICT OBJ)"], axis_rotation([0.3, 1.0, 0.2], deg),
                           np.array([5.0, -3.0, 2.0]))
            for enc in ENCODINGS:
                r = fit_coefficients((A.apply(sv), sf), model, method=enc)
                with torch.no_grad():
                    fc = model(r.identity, r.expression)[0].numpy()
                e = float(np.linalg.norm(A.inverse(r.from_model_frame(fc)) - truth, axis=1)[mask].mean() / diag * 100)
                placement.setdefault(str(deg), {}).setdefault(enc, []).append(e)

    mean = lambda rows, k: float(np.mean([r[k] for r in rows if k in r]))  # noqa: E731
    summary = {form: {enc: {k: mean(rows, k) for k in rows[0]} for enc, rows in per.items()}
               for form, per in forms.items()}
    place = {deg: {enc: {"mean": float(np.mean(v)), "max": float(np.max(v))} for enc, v in per.items()}
             for deg, per in placement.items()}
    cmd = "python scripts/encode_study.py" + (f" --n-identities {args.n_identities}" if args.n_identities != 3 else "")
    bump_summary = {form: {k: mean(rows, k) for k in rows[0]} for form, rows in bump.items()}
    doc = {"command": cmd, "seed": VALIDATION_SEED, "faces": [f["name"] for f in faces], "forms": summary,
           "bump": bump_summary,
           "placement": place, "wall_s": time.time() - t0, "versions": package_versions(), "machine": machine_info()}
    out = Path(args.out)
    atomic_write_text(out / "encode_study.json", json.dumps(doc, indent=1))
    keys = ["face(c)", "D_S(c)", "S from face(c)", "S from D_S(c)", "S from face(c), facets"]
    lines = ["# Target encodings: the encoded face against the true vertices", "",
             f"Generated by `{cmd}` ({time.strftime('%Y-%m-%d')}, {doc['wall_s'] / 60:.1f} min on "
             f"{machine_info().get('cpu_count', '?')} cores): validation faces of seed {VALIDATION_SEED} "
             f"({len(faces)} faces: {args.n_identities} identities x neutral / expression), never Table 1's held-out "
             "faces. Mean per-vertex distance to the true head-topology vertices, face region, % of the "
             "diagonal; `S from X`: X carried onto the target's surface (`mi_lego.lego.transport.with_detail`, "
             "the detail read from the target's vertices or points); `facets`: read from its triangles instead "
             "(the carry before 20 December; local surface fits for the cloud). Versions and machine in `encode_study.json`.", "",
             "| form | encoding | " + " | ".join(keys) + " | s per target |",
             "|---|---|" + "---|" * (len(keys) + 1)]
    for form, per in summary.items():
        for enc, v in per.items():
            lines.append(f"| {form} | {enc} | " + " | ".join(f"{v[k]:.3f}" if k in v else "-" for k in keys)
                         + f" | {v['s']:.1f} |")
    bkeys = ["face(c)", "S from face(c)", "S from face(c), facets"]
    lines += ["", "## Beyond the model's span: the same faces with a 0.5 % bump at the nose tip (mage+fit)", "",
              "Distance to the bumped truth, as above. `face(c)` cannot hold the bump; the carry must.", "",
              "| form | " + " | ".join(bkeys) + " |", "|---|" + "---|" * len(bkeys)]
    for form, v in bump_summary.items():
        lines.append(f"| {form} | " + " | ".join(f"{v[k]:.3f}" for k in bkeys) + " |")
    lines += ["", "## Placement: the simplified form in cm, rotated about a tilted axis and moved", "",
              "`face(c)` against the truth after undoing the placement, mean (max) over the faces.", "",
              "| rotation (deg) | " + " | ".join(ENCODINGS) + " |", "|---|" + "---|" * len(ENCODINGS)]
    for deg, per in place.items():
        lines.append(f"| {float(deg):.0f} | " + " | ".join(f"{per[e]['mean']:.3f} ({per[e]['max']:.3f})"
                                                           for e in ENCODINGS) + " |")
    atomic_write_text(out / "encode_study.md", "\n".join(lines) + "\n")
    print(f"wrote {out / 'encode_study.md'}")


if __name__ == "__main__":
    main()
