"""MAGE validation on held-out faces -> results/mage_validation.md and .json.

For each held-out face (coefficients never drawn in training) and each input kind
(original topology, Loop-1, simplified 1/4, face-only mask, 5k-point cloud, random remesh):

- encode the target with MAGE, deform with D_S, and measure, in % of the neutral head's
  bounding-box diagonal (2.0 in the normalised frame):
  * ``vertex``: mean per-vertex error of D_S(template of that kind, z) against the target
    (every kind is built from the neutral template, so correspondence always exists);
  * ``chamfer``: mean symmetric Chamfer distance between D_S's head (the neutral head
    deformed) and the target surface (one-sided target -> head for the partial mask);
- the same for the optimisation fallback (:func:`mi_lego.mage.latent_fit.fit_latent`) with its
  run time, on the first ``--fit-faces`` faces;
- the D_S floor: the same errors with the true latent ``[M_shape(beta); M_exp(psi)]``;
- spread: outputs (D_S's head, or D_T's with ``--style``) from every input kind of the same
  face: the largest mean vertex distance of one kind's output to the mean over kinds;
- placement: the original mesh in ICT OBJ units (cm), rotated 30 degrees and translated;
- for a MAGE with a linear readout (``mage.linear_readout``): the same errors with the
  networks' share switched off (the mapper's output layer zeroed), i.e. what the closed-form
  readout alone gives, so the table shows what the DiffusionNets add.

    python scripts/mage_validation.py [--mage mi_lego/assets/mage/mage.pt] [--base D_S.pt] [--n 6]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

KINDS = ("original", "loop1", "simplified", "mask", "points", "remesh")
LABELS = {"original": "original topology", "loop1": "Loop-1", "simplified": "simplified 1/4",
          "mask": "mask (face only)", "points": "5k-point cloud", "remesh": "random remesh"}
DIAG = 2.0
VAL_TAG = 0x51DE


def build_target(kind, face, posed: np.ndarray, seed: int):
    """(template points on the neutral (N, 3), target verts (N, 3), target faces | None)."""
    from mi_lego.mage.train import carry_to_posed
    from mi_lego.mesh import interpolate_barycentric, loop_subdivide, mask_crop, sample_surface, simplify
    from scipy.spatial import cKDTree

    nv, nf = face.neutral.numpy(), face.faces.numpy()
    if kind == "original":
        return nv, posed, nf
    if kind == "loop1":
        tv, tf = loop_subdivide(nv, nf, 1)
        return tv, loop_subdivide(posed, nf, 1)[0], tf
    if kind == "simplified":
        sv, sf = simplify(nv, nf, 0.25)
        return sv, carry_to_posed(sv, nv, nf, posed), sf
    if kind == "mask":
        mv, mf = mask_crop(nv, nf)
        return mv, posed[cKDTree(nv).query(mv)[1]], mf
    if kind == "points":
        g = torch.Generator().manual_seed(seed)
        fi, bary = sample_surface(face.neutral, face.faces, 5000, generator=g)
        return (interpolate_barycentric(face.neutral, face.faces, fi, bary)[0].numpy(),
                interpolate_barycentric(torch.from_numpy(posed), face.faces, fi, bary)[0].numpy(), None)
    if kind == "remesh":
        r = float(np.random.default_rng(seed).uniform(0.2, 0.35))
        sv, sf = simplify(nv, nf, r)
        tv, tf = loop_subdivide(sv, sf, 1)
        return tv, loop_subdivide(carry_to_posed(sv, nv, nf, posed), sf, 1)[0], tf
    raise ValueError(kind)


def surface_samples(verts, faces, n=20000, seed=0) -> np.ndarray:
    from mi_lego.mesh import sample_points

    if faces is None:
        return np.asarray(verts, np.float64)
    return np.concatenate([sample_points(verts, faces, n, seed), verts]).astype(np.float64)


def chamfer_pct(a: np.ndarray, b: np.ndarray, one_sided: bool) -> float:
    """Mean Chamfer (a -> b, and b -> a unless one-sided) in % of the diagonal."""
    from scipy.spatial import cKDTree

    ab = cKDTree(b).query(a)[0].mean()
    if one_sided:
        return float(100 * ab / DIAG)
    ba = cKDTree(a).query(b)[0].mean()
    return float(100 * 0.5 * (ab + ba) / DIAG)


@torch.no_grad()
def deform(net, points, z) -> np.ndarray:
    return net.deform_points(torch.as_tensor(points, dtype=torch.float32), z)[0].numpy()


def errors(net, z, tv, target, tf, head_pts, head_faces, tgt_samples, partial) -> dict:
    rec = deform(net, tv, z)
    head = deform(net, head_pts, z)
    return {"vertex": float(100 * np.linalg.norm(rec - target, axis=1).mean() / DIAG),
            "chamfer": chamfer_pct(tgt_samples, surface_samples(head, head_faces, seed=1), partial)}, head


def main(argv=None) -> int:
    from mi_lego.mage import DEFAULT_CHECKPOINT, load_mage
    from mi_lego.mesh.registration import axis_rotation as rotation_matrix
    from mi_lego.mage.align import Similarity, unit_candidates
    from mi_lego.mage.latent_fit import fit_latent
    from mi_lego.mage.train import load_base
    from mi_lego.face import FaceModel
    from mi_lego.io import atomic_write_text
    from mi_lego.train.ds_eval import heldout_coefficients

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mage", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--base", default=str(REPO / "mi_lego" / "assets" / "ds_ict_head" / "model.pt"))
    ap.add_argument("--style", default=None, help="a D_T checkpoint for the spread (default: D_S)")
    ap.add_argument("--n", type=int, default=6, help="held-out faces")
    ap.add_argument("--fit-faces", type=int, default=2, help="faces for the optimisation fallback")
    ap.add_argument("--fit-steps", type=int, default=100)
    ap.add_argument("--fit-points", type=int, default=1500, help="points per fit step")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(REPO / "results" / "mage_validation.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    face = FaceModel("head")
    mage = load_mage(args.mage)
    base, _ = load_base(args.base)
    if mage.config.output == "coefficients" and not mage.config.has_mapping:
        mage.attach_mapping(base)
    style = load_base(args.style)[0] if args.style else base
    readout_only = None
    if getattr(mage, "readout", None) is not None:
        import copy

        readout_only = copy.deepcopy(mage)
        torch.nn.init.zeros_(readout_only.mapper[-1].weight)
        torch.nn.init.zeros_(readout_only.mapper[-1].bias)
    ident, expr = heldout_coefficients(face, args.n, VAL_TAG, "random")
    expr[1::3] = face.expression_vector({"jawOpen": 0.6})  # some strong expressions too
    expr[2::3] = face.expression_vector({"mouthSmile_L": 0.7, "mouthSmile_R": 0.7})
    hv, hf = face.neutral.numpy(), face.faces.numpy()
    with torch.no_grad():  # the no-information baseline: the mean face (zero coefficients)
        z_mean = base.latent(torch.zeros(1, face.n_identity), torch.zeros(1, face.n_expression))
    rows, spreads, placement = [], [], []
    t_start = time.perf_counter()
    for i in range(args.n):
        with torch.no_grad():
            posed = face(ident[i:i + 1], expr[i:i + 1])[0].numpy()
            z_true = base.latent(ident[i:i + 1], expr[i:i + 1])
        heads = []
        for kind in KINDS:
            tv, target, tf = build_target(kind, face, posed, seed=100 + i)
            partial = kind == "mask"
            tgt_s = surface_samples(target, tf)
            t0 = time.perf_counter()
            prep, feats, ops = mage.inputs(target, tf)  # what MAGE.encode does, once for both models
            with torch.no_grad():
                z = mage(feats, ops)[None]
            t_enc = time.perf_counter() - t0
            info = prep.info
            e_mage, head = errors(base, z, tv, target, tf, hv, hf, tgt_s, partial)
            heads.append(deform(style, hv, z))
            e_true, _ = errors(base, z_true, tv, target, tf, hv, hf, tgt_s, partial)
            e_mean, _ = errors(base, z_mean, tv, target, tf, hv, hf, tgt_s, partial)
            row = {"face": i, "kind": kind, "n_verts": int(len(target)), "mage": e_mage, "mage_s": t_enc,
                   "ds_floor": e_true, "mean_face": e_mean, "units": info["units"],
                   "latent_rel_err": float((z - z_true).norm() / z_true.norm())}
            if readout_only is not None:
                with torch.no_grad():
                    z_ro = readout_only(feats, ops)[None]
                row["readout_only"], _ = errors(base, z_ro, tv, target, tf, hv, hf, tgt_s, partial)
            if i < args.fit_faces:
                z_fit, finfo = fit_latent(tgt_s if tf is not None else target, base, torch.from_numpy(hv),
                                          steps=args.fit_steps, n_points=args.fit_points, partial=partial)
                row["fit"], _ = errors(base, z_fit, tv, target, tf, hv, hf, tgt_s, partial)
                row["fit_s"] = finfo["wall_s"]
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items()}), flush=True)
        H = np.stack(heads)
        dev = np.linalg.norm(H - H.mean(0), axis=2).mean(1)  # (kinds,)
        spreads.append({"face": i, "spread_pct": float(100 * dev.max() / DIAG),
                        "per_kind_pct": {k: float(100 * d / DIAG) for k, d in zip(KINDS, dev)}})
        # placement: OBJ units (cm), 30 degrees about a random axis, translated
        A = Similarity(unit_candidates()["cm (ICT OBJ)"], rotation_matrix(np.random.default_rng(i).normal(size=3), 30),
                       np.array([4.0, -7.0, 2.5]))
        z0 = mage.encode(posed, hf)
        z1 = mage.encode(A.apply(posed), hf)
        placement.append({"face": i, "latent_rel_diff": float((z1 - z0).norm() / z0.norm()),
                          "vertex_err_pct_untransformed": float(
                              100 * np.linalg.norm(deform(base, hv, z0) - posed, axis=1).mean() / DIAG),
                          "vertex_err_pct": float(100 * np.linalg.norm(deform(base, hv, z1) - posed, axis=1).mean()
                                                  / DIAG)})
    summary = {}
    for kind in KINDS:
        rk = [r for r in rows if r["kind"] == kind]
        s = {f"mage_{m}": float(np.mean([r["mage"][m] for r in rk])) for m in ("vertex", "chamfer")}
        s.update({f"ds_floor_{m}": float(np.mean([r["ds_floor"][m] for r in rk])) for m in ("vertex", "chamfer")})
        s.update({f"mean_face_{m}": float(np.mean([r["mean_face"][m] for r in rk])) for m in ("vertex", "chamfer")})
        s["mage_s"] = float(np.mean([r["mage_s"] for r in rk]))
        if readout_only is not None:
            s.update({f"readout_only_{m}": float(np.mean([r["readout_only"][m] for r in rk]))
                      for m in ("vertex", "chamfer")})
        s["latent_rel_err"] = float(np.mean([r["latent_rel_err"] for r in rk]))
        rf = [r for r in rk if "fit" in r]
        if rf:
            s.update({f"fit_{m}": float(np.mean([r["fit"][m] for r in rf])) for m in ("vertex", "chamfer")})
            s["fit_s"] = float(np.mean([r["fit_s"] for r in rf]))
        s["target_pct"] = 1.0 if kind == "original" else 2.0
        s["pass"] = bool(s["mage_vertex"] < s["target_pct"] and s["mage_chamfer"] < s["target_pct"])
        summary[kind] = s
    spread = float(np.mean([s["spread_pct"] for s in spreads]))
    out = {"n_faces": args.n, "fit_faces": min(args.fit_faces, args.n), "fit_steps": args.fit_steps,
           "mage": str(args.mage), "base": str(args.base), "style": args.style,
           "mage_config": mage.to_config(), "mage_meta": {k: v for k, v in getattr(mage, "meta", {}).items()
                                                          if k in ("step", "meta")},
           "summary": summary, "spread_mean_pct": spread, "spread": spreads, "placement": placement, "rows": rows,
           "wall_s": time.perf_counter() - t_start}
    atomic_write_text(args.out, json.dumps(out, indent=2, default=str))

    L = ["# MAGE validation", "",
         f"Generated by `scripts/mage_validation.py` ({args.n} held-out faces: random identities; expressions "
         "random / jawOpen 0.6 / smile 0.7 in turn). Errors in % of the neutral head's bounding-box diagonal. "
         "`vertex`: mean per-vertex error of D_S(template of that kind, latent) against the target; "
         "`chamfer`: mean symmetric Chamfer distance between D_S's head and the target (one-sided for the mask). "
         "`D_S floor`: the same with the true latent (D_S's own error, a lower bound for any encoder); "
         "`mean face`: the same with the mean face's latent (no information). "
         f"Fallback: Chamfer fit of the coefficients ({args.fit_steps} Adam steps) on the first "
         f"{min(args.fit_faces, args.n)} faces.", "",
         f"MAGE: `{args.mage}`; D_S: `{args.base}`. Command: `python scripts/mage_validation.py "
         + " ".join(sys.argv[1:] if argv is None else argv) + "`.", "",
         "| input kind | MAGE vertex | MAGE chamfer | target | pass | MAGE s | fit vertex | fit chamfer | fit s | "
         "D_S floor vertex | D_S floor chamfer | mean face vertex | mean face chamfer |"
         + (" readout-only vertex | readout-only chamfer |" if readout_only is not None else ""),
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|---|" if readout_only is not None else "")]
    for kind in KINDS:
        s = summary[kind]
        fit = (f"{s['fit_vertex']:.3f} | {s['fit_chamfer']:.3f} | {s['fit_s']:.1f}" if "fit_vertex" in s
               else "- | - | -")
        L.append(f"| {LABELS[kind]} | {s['mage_vertex']:.3f} | {s['mage_chamfer']:.3f} | < {s['target_pct']:.0f} | "
                 f"{'yes' if s['pass'] else '**no**'} | {s['mage_s']:.2f} | {fit} | "
                 f"{s['ds_floor_vertex']:.3f} | {s['ds_floor_chamfer']:.3f} | {s['mean_face_vertex']:.3f} | "
                 f"{s['mean_face_chamfer']:.3f} |"
                 + (f" {s['readout_only_vertex']:.3f} | {s['readout_only_chamfer']:.3f} |"
                    if readout_only is not None else ""))
    L += ["", f"Spread of the outputs ({'D_T ' + args.style if args.style else 'D_S'}) across the six input kinds "
          f"of the same face (largest mean vertex distance of one kind's output to the mean output): "
          f"mean {spread:.3f} % (target < 1.5 %; {'pass' if spread < 1.5 else '**fail**'}); per face: "
          + ", ".join(f"{s['spread_pct']:.3f}" for s in spreads) + ".", "",
          "Placement (original mesh in ICT OBJ units / cm, rotated 30 degrees about a random axis, translated): "
          "relative latent change " + ", ".join(f"{p['latent_rel_diff']:.4f}" for p in placement)
          + "; vertex error of the result " + ", ".join(f"{p['vertex_err_pct']:.3f}" for p in placement)
          + " % (untransformed input: " + ", ".join(f"{p['vertex_err_pct_untransformed']:.3f}" for p in placement)
          + " %).", "",
          "`mean face`: D_S with the latent of zero coefficients, i.e. an encoder that knows nothing; an encoder "
          "is useful only where it beats this column."
          + (" `readout-only`: the same MAGE with the networks' share switched off (its closed-form linear "
             "readout of the anchor-pooled signed distance alone)." if readout_only is not None else ""), ""]
    atomic_write_text(Path(args.out).with_suffix(".md"), "\n".join(L) + "\n")
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
