#!/usr/bin/env python
"""Which rule for carrying one exemplar's displacement ``d = M_T - M_S`` onto another face T
predicts the ground truth best? (docs/lego.md section 7: why the shipped method distils the
offset.) Validation faces only (seed 5000: never Table 1's held-out seed 7000), true
coefficients, the eight benchmark styles; the judge is Table 1's style fraction.

Rules (local frames from Gaussian-weighted neighbourhoods of radius r on M_S, normals added
so every fit is full rank):

- ``offset``: ``d``;
- ``J r``: ``J_i d_i``, J the local affine Jacobian of the identity map M_S -> T;
- ``det r``: ``det(J_i)^(1/3) d_i`` (its isotropic part); ``stretch r``: J with the rotation removed;
- ``affine r``: ``d_i + (A_i - I) delta_i``, A the style's local affine map (M_S -> M_T) and
  delta T's difference to M_S minus its local mean;
- ``gated r``: the same, weighted by ``exp(-residual_i / 0.05)`` where the style is not locally affine;
- ``warp s``: the style as a deformation of space attached to the landmarks: every skin vertex of T
  is carried into the exemplar's frame by the landmarks' offsets ``L_S - L_T`` (Gaussian weights of
  width s over the distance to each landmark, normalised) and takes ``d`` at the closest point of
  M_S's skin there (barycentric);
- ``warp s, linear``: that rule as a D_T linear in the identity code can carry it: the per-vertex
  least-squares fit ``d(T) ~ a + B c`` (c: T's identity coefficients, ridge ``RIDGE``) over
  ``--n-train`` neutral training faces (seed ``TRAIN_SEED``), evaluated on the validation faces.

Writes results/transfer_rules.md and .json.

    MI_LEGO_DATA=../shared/ict_facekit python scripts/transfer_rules.py [--n-identities 6]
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
TRAIN_SEED = 4100
RADII = (0.1, 0.2)
GATE = 0.05
WARP_SIGMA = 0.05
RIDGE = 10.0


def _weights(src: np.ndarray, r: float):
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    pairs = cKDTree(src).query_pairs(r, output_type="ndarray")
    w = np.exp(-((src[pairs[:, 0]] - src[pairs[:, 1]]) ** 2).sum(1) / (2 * (r / 2) ** 2))
    i, j = np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]]
    return sp.coo_matrix((np.r_[w, w], (i, j)), (len(src), len(src))).tocsr()


def _moment(W, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``sum_j w_ij (a_j - a_i)(b_j - b_i)^T``: float64 (V, 3, 3)."""
    ws = np.asarray(W.sum(1)).ravel()
    ab = (W @ (a[:, :, None] * b[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    wa, wb = W @ a, W @ b
    return ab - a[:, :, None] * wb[:, None, :] - wa[:, :, None] * b[:, None, :] + ws[:, None, None] * a[:, :, None] * b[:, None, :]


def _local_map(W, src, dst, n_src, n_dst, r) -> np.ndarray:
    """Least-squares linear part of the map src -> dst around every vertex (normals as a 4th pair)."""
    A = _moment(W, dst, src) + r * r * n_dst[:, :, None] * n_src[:, None, :]
    B = _moment(W, src, src) + r * r * n_src[:, :, None] * n_src[:, None, :] + 1e-9 * np.eye(3)
    return A @ np.linalg.inv(B)


class WarpRule:
    """``warp sigma`` for one exemplar: ``ms``, ``d`` (V, 3) float64, ``skin_faces`` (F', 3) M_S's skin
    triangles, ``skin`` bool (V,) vertices moved, ``lm`` (68,) landmark vertex indices. The exemplar's
    mesh and the support tree are built once; calling it on a face ``t`` (V, 3) gives float64 (V, 3)."""

    def __init__(self, ms: np.ndarray, d: np.ndarray, skin_faces: np.ndarray, skin: np.ndarray, lm: np.ndarray,
                 sigma: float = WARP_SIGMA):
        import trimesh
        from scipy.spatial import cKDTree

        self.ms, self.d, self.skin_faces, self.lm, self.sigma = ms, d, skin_faces, lm, sigma
        self.v = np.nonzero(skin)[0]
        moved = np.linalg.norm(d, axis=1) > 1e-7
        self.tree = cKDTree(ms[moved]) if moved.any() else None
        self.mesh = trimesh.Trimesh(ms, skin_faces, process=False)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        import trimesh

        out = np.zeros_like(self.d)
        if self.tree is None:
            return out
        v, lm = self.v, self.lm
        dist2 = ((t[v][:, None, :] - t[lm][None]) ** 2).sum(-1)
        w = np.exp(-(dist2 - dist2.min(1, keepdims=True)) / (2 * self.sigma * self.sigma))
        p = t[v] + (w / w.sum(1, keepdims=True)) @ (self.ms[lm] - t[lm])
        # only points within 0.1 of the style's support can land where d is not zero (a speed-up)
        near = self.tree.query(p, distance_upper_bound=0.1)[0] < np.inf
        cp, _, tri = trimesh.proximity.closest_point(self.mesh, p[near])
        bc = trimesh.triangles.points_to_barycentric(self.mesh.triangles[tri], cp)
        out[v[near]] = np.einsum("nk,nkj->nj", bc, self.d[self.skin_faces[tri]])
        return out


def main() -> int:
    from mi_lego.eval.benchmark import STYLES, benchmark_faces, ground_truth
    from mi_lego.eval.judges import region_masks, style_fraction
    from mi_lego.face import FaceModel
    from mi_lego.lego.exemplars import ensure_style
    from mi_lego.mesh.ops import vertex_normals

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n-identities", type=int, default=6)
    ap.add_argument("--n-train", type=int, default=120, help="training faces of the 'warp, linear' rule")
    ap.add_argument("--results", default=str(REPO / "results"))
    args = ap.parse_args()
    t0 = time.time()
    model = FaceModel("head")
    masks = region_masks(model)
    nrm = lambda v: vertex_normals(torch.as_tensor(v, dtype=torch.float32)[None], model.faces)[0].double().numpy()  # noqa: E731
    skin = masks["surface"]
    F = model.faces.numpy()
    skin_faces = F[skin[F].all(1)]
    lm = model.landmarks.numpy()
    val = benchmark_faces(model, args.n_identities, VALIDATION_SEED)
    train_ids = model.sample_identity(args.n_train, TRAIN_SEED, 0.8)
    with torch.no_grad():
        faces = [model(f["identity"][None], f["expression"][None])[0].numpy().astype(np.float64) for f in val]
        train = model(train_ids).numpy().astype(np.float64)
    X = np.c_[np.ones(args.n_train), train_ids.numpy()]
    Xv = [np.r_[1.0, f["identity"].numpy()] for f in val]
    res: dict[str, dict[str, float]] = {}
    for style in STYLES:
        ex = ensure_style(style, model)
        ms, mt = ex.ms.numpy().astype(np.float64), ex.mt.numpy().astype(np.float64)
        d = mt - ms
        n_s, n_t = nrm(ms), nrm(mt)
        per_r = {}
        for r in RADII:
            W = _weights(ms, r)
            A = _local_map(W, ms, mt, n_s, n_t, r)
            resid = (np.trace(_moment(W, mt, mt), axis1=1, axis2=2) - 2 * np.einsum("nij,nij->n", A, _moment(W, mt, ms))
                     + np.einsum("nij,njk,nik->n", A, _moment(W, ms, ms), A))
            rel = np.clip(resid, 0, None) / (np.trace(_moment(W, d, d), axis1=1, axis2=2) + 1e-12)
            per_r[r] = (W, A - np.eye(3), np.asarray(W.sum(1)).ravel(), np.exp(-rel / GATE)[:, None])
        warp = WarpRule(ms, d, skin_faces, skin, lm)
        Yw = np.stack([warp(t).ravel() for t in train])
        Wlin = np.linalg.solve(X.T @ X + RIDGE * np.diag(np.r_[0.0, np.ones(X.shape[1] - 1)]), X.T @ Yw)
        rows: dict[str, list[float]] = {}
        for t, xv in zip(faces, Xv):
            d_gt = ground_truth(style, t, model).astype(np.float64) - t
            cand = {"offset": d}
            for r, (W, AI, ws, gate) in per_r.items():
                J = _local_map(W, ms, t, n_s, nrm(t), r)
                cand[f"J {r}"] = np.einsum("nij,nj->ni", J, d)
                cand[f"det {r}"] = np.clip(np.linalg.det(J), 1e-6, None)[:, None] ** (1 / 3) * d
                _, S, Vt = np.linalg.svd(J)
                P = np.einsum("nji,nj,njk->nik", Vt, S, Vt)
                cand[f"stretch {r}"] = np.einsum("nij,nj->ni", P, d)
                diff = t - ms
                corr = np.einsum("nij,nj->ni", AI, diff - (W @ diff) / np.maximum(ws, 1e-12)[:, None])
                cand[f"affine {r}"] = d + corr
                cand[f"gated {r}"] = d + gate * corr
            cand[f"warp {WARP_SIGMA}"] = warp(t)
            cand[f"warp {WARP_SIGMA}, linear"] = (xv @ Wlin).reshape(-1, 3)
            for k, v in cand.items():
                rows.setdefault(k, []).append(style_fraction(v, d_gt, masks["surface"]))
        res[style] = {k: float(np.mean(v)) for k, v in rows.items()}
        print(style, {k: round(v, 3) for k, v in res[style].items()}, flush=True)
    rules = list(res[STYLES[0]])
    mean = {k: float(np.mean([res[s][k] for s in STYLES])) for k in rules}
    above = {k: int(sum(res[s][k] > res[s]["offset"] for s in STYLES)) for k in rules}
    cmd = "python scripts/transfer_rules.py" + "".join(f" {a}" for a in sys.argv[1:])
    doc = {"command": cmd, "seed": VALIDATION_SEED, "n_identities": args.n_identities, "radii": list(RADII),
           "gate": GATE, "warp_sigma": WARP_SIGMA, "ridge": RIDGE, "train_seed": TRAIN_SEED, "n_train": args.n_train, "per_style": res, "mean": mean, "styles_above_offset": above, "wall_s": time.time() - t0,
           "machine": machine_info(), "versions": package_versions()}
    out = Path(args.results)
    atomic_write_text(out / "transfer_rules.json", json.dumps(doc, indent=1))
    md = ["# Transfer rules for one exemplar's displacement (validation faces)", "",
          f"Generated by `{cmd}`; seeds, versions and machine in `transfer_rules.json`. Seed {VALIDATION_SEED}, "
          f"{args.n_identities} identities x (neutral + one expression), true coefficients; style fraction against "
          "`GT(T) = sculpt(T, recipe)` (Table 1's judge). Rules: the script's docstring.", "",
          "| rule | mean | styles above the offset | " + " | ".join(STYLES) + " |",
          "|---|---|---|" + "---|" * len(STYLES)]
    for k in rules:
        md.append(f"| {k} | {mean[k]:.3f} | {above[k]} / {len(STYLES)} | " + " | ".join(f"{res[s][k]:.3f}" for s in STYLES) + " |")
    atomic_write_text(out / "transfer_rules.md", "\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
