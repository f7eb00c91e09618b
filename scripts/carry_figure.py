#!/usr/bin/env python
"""Where the surface carry errs: per-vertex distance to the true vertices of one validation face
(seed 5000, never Table 1's), front view of the face region, for the encoded face ``face(c)``, the
facet carry (``carry_detail(source="facets")``) and the vertex carry (the default), on the isotropic
remesh and the Loop-1 mesh, each without and with a 0.5 % bump at the nose tip that the face model
cannot express (docs/lego.md section 7).

Writes results/carry_figure.png and results/carry_figure.json (per-panel means, config, versions,
machine). About a minute on 2 cores.

    MI_LEGO_DATA=../shared/ict_facekit python scripts/carry_figure.py
"""

from __future__ import annotations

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

from mi_lego.io import atomic_path, atomic_write_text, machine_info, package_versions  # noqa: E402

VALIDATION_SEED = 5000
FORMS = ("isotropic", "loop1")
VMAX = 0.4   # colour scale, % of the diagonal


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mi_lego.eval import table1 as T
    from mi_lego.eval.benchmark import FORMS as ALL_FORMS, benchmark_faces, make_form
    from mi_lego.eval.judges import diagonal
    from mi_lego.lego.fit import fit_coefficients
    from mi_lego.lego.transport import carry_detail, with_detail

    torch.set_num_threads(2)
    t0 = time.time()
    model, skin, mask = T._model(), T._skin(), T._masks()["face"]
    face = benchmark_faces(model, 1, VALIDATION_SEED, False)[0]
    with torch.no_grad():
        truth = model(face["identity"][None], face["expression"][None])[0].numpy()
    diag = diagonal(truth)
    tip = truth[model.landmarks[30].item()]
    w = np.clip(1 - (np.linalg.norm(truth - tip, axis=1) / 0.15) ** 2, 0, None) ** 2
    bumped = (truth + 0.01 * w[:, None] * np.array([0.0, 0.0, 1.0])).astype(np.float32)
    f = model.faces.numpy()
    tri = f[mask[f].all(1)]                                   # face-region triangles, front view
    cols = ("face(c), no carry", "facet carry", "vertex carry (default)")
    rows, means = [], {}
    for form in FORMS:
        for tag, t in (("", truth), (" + bump", bumped)):
            fv, ff = make_form(t, f, form, seed=VALIDATION_SEED + ALL_FORMS.index(form))
            r = fit_coefficients((fv, ff), model, method="mage+fit")
            with torch.no_grad():
                fc = model(r.identity, r.expression)[0]
            tv = r.to_model_frame(fv)
            outs = (fc, carry_detail(fc, fc, model.faces, tv, ff, skin, source="facets")[0],
                    with_detail(fc, fc, model.faces, tv, ff, skin)[0])
            errs = [np.linalg.norm(r.from_model_frame(o.numpy()) - t, axis=1) / diag * 100 for o in outs]
            rows.append((form + tag, errs))
            means[form + tag] = {c: float(e[mask].mean()) for c, e in zip(cols, errs)}
            print(f"{form + tag}: " + ", ".join(f"{c} {m:.3f}" for c, m in means[form + tag].items()), flush=True)
    lo, hi = truth[mask, :2].min(0), truth[mask, :2].max(0)
    fig, axes = plt.subplots(len(rows), len(cols), figsize=(2.2 * len(cols) + 0.9, 2.6 * len(rows) + 0.4),
                             squeeze=False, constrained_layout=True)
    for i, (label, errs) in enumerate(rows):
        for j, e in enumerate(errs):
            ax = axes[i, j]
            im = ax.tripcolor(truth[:, 0], truth[:, 1], tri, e, shading="gouraud", cmap="magma", vmin=0, vmax=VMAX)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{cols[j]}\nmean {e[mask].mean():.3f} %" if i == 0 else f"mean {e[mask].mean():.3f} %",
                         fontsize=7)
            if j == 0:
                ax.set_ylabel(label, fontsize=8)
            for sp in ax.spines.values():
                sp.set_visible(False)
    fig.colorbar(im, ax=axes, shrink=0.5, label="distance to the true vertex, % of the diagonal")
    fig.suptitle(f"validation face {face['name']} (seed {VALIDATION_SEED}), mage+fit; scripts/carry_figure.py",
                 fontsize=8)
    out = REPO / "results"
    with atomic_path(out / "carry_figure.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    doc = {"command": "python scripts/carry_figure.py", "seed": VALIDATION_SEED, "face": face["name"],
           "forms": list(FORMS), "colour_max_pct": VMAX, "face_mean_pct": means, "wall_s": time.time() - t0,
           "versions": package_versions(), "machine": machine_info()}
    atomic_write_text(out / "carry_figure.json", json.dumps(doc, indent=1))
    print(f"wrote {out / 'carry_figure.png'}")


if __name__ == "__main__":
    main()
