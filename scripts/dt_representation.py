#!/usr/bin/env python
"""Why the shipped D_T carries 0.013 less style than the offset it distils (docs/lego.md section 7).

The shipped D_T is ``D_S + P o``: the exemplar's offset ``o = M_T - M_S`` projected on the span of
trunk features of the template position x (section 7). Two measurements, on the validation faces
(seed 5000, the Table 1 judge, true coefficients):

1. **where D_T misses o**: per style, the share of ``sum_v |D_T(z) - D_S(z) - o|`` (mean face, over
   the skin) that lies within 0.03 of the *lip contact*: vertices with a mesh neighbour within 0.01
   in space that is more than 0.04 away along the surface (upper against lower lip; a function of
   template position cannot tell them apart), next to the share of those vertices;
2. **a larger field does not help**: o fitted by least squares on 6,000 compactly supported radial
   basis functions (Wendland C2, centres by farthest-point sampling of the template, support 2.5 x
   1.5 x their spacing) instead of the network's features; style fraction of that field and of o;
3. **a field of other coordinates does**: the same 6,000-RBF fit with the basis evaluated on the
   template with the jaw opened, ``x + JAW_OPEN * J(x)``: J the face model's jawOpen blend shape
   (exact per vertex), or D_S's own jawOpen field ``D_S(x, jawOpen = 1) - D_S(x, 0)`` (a function
   of x alone, as a mesh-agnostic D_T would need).

Writes results/dt_representation.md and .json.

    MI_LEGO_DATA=../shared/ict_facekit python scripts/dt_representation.py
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

from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402

VALIDATION_SEED = 5000
CONTACT_RADIUS, CONTACT_GEODESIC, CONTACT_BAND = 0.01, 0.04, 0.03
N_RBF, RBF_SPACING = 6000, 1.5
JAW_OPEN = 0.3


def lip_contact(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """bool (V,): vertices with a neighbour within CONTACT_RADIUS in space but beyond
    CONTACT_GEODESIC along the mesh edges."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    e = np.r_[faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]
    w = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    G = sp.coo_matrix((w, (e[:, 0], e[:, 1])), (len(x), len(x))).tocsr()
    G = G.maximum(G.T)
    pairs = cKDTree(x).query_pairs(CONTACT_RADIUS, output_type="ndarray")
    src = np.unique(pairs.ravel())
    D = dijkstra(G, indices=src, limit=CONTACT_GEODESIC + 0.01)
    row = {v: k for k, v in enumerate(src)}
    out = np.zeros(len(x), bool)
    far = np.array([D[row[a], b] > CONTACT_GEODESIC for a, b in pairs], bool)
    out[pairs[far].ravel()] = True
    return out


def rbf_basis(x: np.ndarray, k: int, seed: int = 0):
    """Sparse (V, k) Wendland C2 basis on k farthest-point centres of ``x``."""
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    idx = [int(rng.integers(len(x)))]
    d = np.linalg.norm(x - x[idx[0]], axis=1)
    for _ in range(k - 1):
        i = int(d.argmax())
        idx.append(i)
        d = np.minimum(d, np.linalg.norm(x - x[i], axis=1))
    c = x[idx]
    R = 2.5 * RBF_SPACING * cKDTree(c).query(c, 2)[0][:, 1].mean()
    nb = cKDTree(c).query_ball_point(x, R)
    rows = np.repeat(np.arange(len(x)), [len(p) for p in nb])
    cols = np.concatenate(nb)
    r = np.linalg.norm(x[rows] - c[cols], axis=1) / R
    return sp.csr_matrix(((1 - r) ** 4 * (4 * r + 1), (rows, cols)), (len(x), k))


def main() -> int:
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    from scipy.spatial import cKDTree

    from mi_lego.eval.benchmark import STYLES, benchmark_faces, ground_truth
    from mi_lego.eval.judges import region_masks, style_fraction
    from mi_lego.face import FaceModel
    from mi_lego.lego.exemplars import ensure_style
    from mi_lego.lego.stylize import load_style, style_ds, stylize, template

    t0 = time.time()
    model = FaceModel("head")
    masks = region_masks(model)
    skin = masks["surface"]
    x = model.neutral.numpy().astype(np.float64)
    contact = lip_contact(x, model.faces.numpy())
    near = cKDTree(x[contact]).query(x, distance_upper_bound=CONTACT_BAND)[0] < np.inf
    pts, _ = template("head", model)
    e = torch.zeros(1, model.n_expression)
    e[0, model.expression_names.index("jawOpen")] = 1.0
    zero_id, zero_ex = torch.zeros(1, model.n_identity), torch.zeros(1, model.n_expression)
    with torch.no_grad():
        jaw_model = model(zero_id, e)[0].numpy().astype(np.float64) - x
        ds0 = style_ds(load_style(STYLES[0]))
        jaw_ds = (stylize(ds0, zero_id, e, pts) - stylize(ds0, zero_id, zero_ex, pts))[0].numpy().astype(np.float64)
    bases = {}
    for name, xin in ((f"RBF {N_RBF}", x), ("RBF, jaw-opened (model)", x + JAW_OPEN * jaw_model),
                      ("RBF, jaw-opened (D_S)", x + JAW_OPEN * jaw_ds)):
        Phi = rbf_basis(xin, N_RBF)
        bases[name] = (Phi, (Phi.T @ Phi + 1e-6 * sp.eye(N_RBF)).tocsc())
    val = benchmark_faces(model, 3, VALIDATION_SEED)
    with torch.no_grad():
        faces = [model(f["identity"][None], f["expression"][None])[0].numpy().astype(np.float64) for f in val]
    res = {}
    for style in STYLES:
        st = load_style(style)
        ds = style_ds(st)
        ex = ensure_style(style, model)
        o = (ex.mt - ex.ms).numpy().astype(np.float64)
        dd = (stylize(st.net, zero_id, zero_ex, pts) - stylize(ds, zero_id, zero_ex, pts))[0].numpy()
        err = np.linalg.norm(dd - o, axis=1)
        fields = {"offset": o, "shipped D_T": None}
        fields.update({k: Phi @ sla.spsolve(A, Phi.T @ o) for k, (Phi, A) in bases.items()})
        sf = {k: [] for k in fields}
        for f, t in zip(val, faces):
            d_gt = ground_truth(style, t, model).astype(np.float64) - t
            d_dt = (stylize(st.net, f["identity"][None], f["expression"][None], pts)
                    - stylize(ds, f["identity"][None], f["expression"][None], pts))[0].numpy()
            for k, v in fields.items():
                sf[k].append(style_fraction(d_dt if v is None else v, d_gt, skin))
        res[style] = {"miss_share_lip_contact": float(err[skin & near].sum() / err[skin].sum()),
                      "miss_share_eyes": float(err[skin & masks["eyes"]].sum() / err[skin].sum()),
                      "miss_relative": float(err[skin].sum() / np.linalg.norm(o, axis=1)[skin].sum()),
                      **{f"style_fraction {k}": float(np.mean(v)) for k, v in sf.items()}}
        print(style, {k: round(v, 3) for k, v in res[style].items()}, flush=True)
    cmd = "python scripts/dt_representation.py"
    doc = {"command": cmd, "seed": VALIDATION_SEED, "n_identities": 3, "contact_vertices": int(contact.sum()),
           "skin_share_near_contact": float((skin & near).sum() / skin.sum()), "n_rbf": N_RBF, "jaw_open": JAW_OPEN,
           "per_style": res, "wall_s": time.time() - t0, "machine": machine_info(), "versions": package_versions()}
    out = REPO / "results"
    atomic_write_text(out / "dt_representation.json", json.dumps(doc, indent=1))
    keys = ["style_fraction offset", "style_fraction shipped D_T"] + [f"style_fraction {k}" for k in bases]
    md = ["# Where the shipped D_T misses the offset it distils (validation faces)", "",
          f"Generated by `{cmd}`; definitions in the script's docstring, versions and machine in "
          f"`dt_representation.json`. Seed {VALIDATION_SEED}, 3 identities x (neutral + one expression), true "
          f"coefficients. Lip contact: {int(contact.sum())} vertices; the skin within {CONTACT_BAND} of them is "
          f"{100 * doc['skin_share_near_contact']:.0f} % of the skin vertices.", "",
          "| style | D_T's miss, relative to o | share of the miss at the lip contact | at the eyes | style fraction: offset "
          f"| shipped D_T | o on {N_RBF} RBFs | the same on the template with the jaw open {JAW_OPEN} (face model) "
          "| (D_S's jawOpen field) |", "|---|---|---|---|---|---|---|---|---|"]
    for s in STYLES:
        r = res[s]
        md.append(f"| {s} | {r['miss_relative']:.3f} | {r['miss_share_lip_contact']:.2f} | {r['miss_share_eyes']:.2f} | "
                  + " | ".join(f"{r[k]:.3f}" for k in keys) + " |")
    md.append("| mean | | | | " + " | ".join(f"{np.mean([res[s][k] for s in STYLES]):.3f}" for k in keys) + " |")
    atomic_write_text(out / "dt_representation.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
