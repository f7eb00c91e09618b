#!/usr/bin/env python
"""Table 2 of LeGO, regenerated on ICT-FaceKit: D_S reconstruction by query-point sampling.

Trains (or, with --load, reuses) three D_S variants with the same budget (steps x batch, same
seed and network) -- SIMS (surface points, ``--sims-factor`` x V per face), hybrid (vertices +
0.1 V surface points), vertex (vertices only) -- and evaluates each on held-out coefficients
(never drawn in training) on the original template, its QEM simplification to 1/4 of the
vertices, Loop-1 and Loop-2, plus area-uniform surface points. Ground truth: see
``mi_lego.train.ds_eval``. Writes results/table2_sampling.md and .json.

    python scripts/table2_sampling.py --steps 300 --batch-size 4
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

from mi_lego.config import load_config, to_dict  # noqa: E402
from mi_lego.face import FaceModel  # noqa: E402
from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402
from mi_lego.nets import load_checkpoint  # noqa: E402
from mi_lego.train import PretrainConfig, run_pretrain  # noqa: E402
from mi_lego.train.ds_eval import evaluate, heldout_coefficients, make_template, nearest_vertex_distance  # noqa: E402

PAPER = {  # LeGO Table 2 (FLAME), MSE x 1e-5
    "sims": {"original": 1.790, "simplified": 1.635, "loop1": 1.612, "loop2": 1.591},
    "hybrid": {"original": 2.300, "simplified": 2.019, "loop1": 2.138, "loop2": 2.118},
    "vertex": {"original": 1.955, "simplified": 5.866, "loop1": 3.258, "loop2": 2.959},
}
#: rows: the paper's three, plus SIMS with the vertex mode's point count (isolates the distribution)
VARIANTS = {"sims": {"sampling": "sims"}, "hybrid": {"sampling": "hybrid"}, "vertex": {"sampling": "vertex"},
            "sims_x1": {"sampling": "sims", "points_factor": 1.0}}
#: extra rows: the shipped recipe's stage 1 (linear-basis init, no SGD), its trunk fitted on
#: area-uniform surface points (as shipped) or on template vertices (--linear-steps fit steps)
LINEAR_VARIANTS = {"linear_sims": {"init_sampling": "sims"}, "linear_vertex": {"init_sampling": "vertex"}}
LINEAR_BASE = {"init": "linear_basis", "steps": 0, "init_lr": 2e-4, "init_points": 4096}
COLUMNS = ("original", "simplified", "loop1", "loop2")
EXTRA = ("points",)


def dense_share(face, tpl_points: torch.Tensor) -> float:
    """Share of points near the densely meshed half of the surface.

    The original triangles sorted by area; the smallest ones that make up half the total
    area are the "dense half" (the face, where ICT has most vertices). Area-uniform
    sampling puts 50% of its points there; a vertex-based template puts far more.
    """
    from scipy.spatial import cKDTree

    v, f = face.neutral.double(), face.faces
    a = 0.5 * torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]], dim=-1).norm(dim=-1)
    order = torch.argsort(a)
    dense = torch.zeros(len(a), dtype=torch.bool)
    dense[order[torch.cumsum(a[order], 0) <= 0.5 * a.sum()]] = True
    cent = v[f].mean(1).numpy()
    idx = cKDTree(cent).query(tpl_points.double().numpy())[1]
    return float(dense[torch.as_tensor(idx)].float().mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(REPO / "configs/pretrain_sgd.toml"), help="base config (net, lr, seed)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--sims-factor", type=float, default=4.0, help="SIMS points per face, x V (paper: ~4)")
    ap.add_argument("--point-scale", type=float, default=1 / 64,
                    help="every variant's per-face point budget times this (1: the paper's budgets)")
    ap.add_argument("--linear-steps", type=int, default=0,
                    help="add two linear-basis-init rows with this many fit steps (0: none, as in the committed table)")
    ap.add_argument("--n-eval", type=int, default=8, help="held-out faces per template")
    ap.add_argument("--eval-seed", type=int, default=1)
    ap.add_argument("--runs", default=str(REPO / "runs/table2"), help="where the three variants train")
    ap.add_argument("--load", action="store_true", help="reuse runs/<variant>/model.pt when present")
    ap.add_argument("--out", default=str(REPO / "results/table2_sampling"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    face = FaceModel("head")
    base = load_config(PretrainConfig, args.config, {"steps": args.steps, "batch_size": args.batch_size,
                                                    "points_factor": args.sims_factor, "progress": False,
                                                    "point_scale": args.point_scale,
                                                    "n_eval": 0, "num_threads": 1})
    nets, train = {}, {}
    variants = dict(VARIANTS)
    if args.linear_steps > 0:
        variants.update({k: {**LINEAR_BASE, "init_steps": args.linear_steps, **v} for k, v in LINEAR_VARIANTS.items()})
    for variant in variants:
        cfg = load_config(PretrainConfig, None, {**to_dict(base), **variants[variant]})
        run = Path(args.runs) / variant
        if not (args.load and (run / "model.pt").is_file()):
            t = time.perf_counter()
            s = run_pretrain(cfg, run, face=face)
            loss = "init only" if s["final_loss"] is None else f"loss {s['final_loss']:.4g}"
            print(f"{variant}: {s['steps']} steps, {time.perf_counter() - t:.0f} s, {loss}",
                  flush=True)
        nets[variant], meta = load_checkpoint(run / "model.pt")
        train[variant] = {"steps": meta["step"], "wall_s": meta["meta"]["wall_s"],
                          "points_per_face": int(json.loads((run / "metrics.json").read_text())["n_query_points"])
                          if (run / "metrics.json").is_file() else None, "config": meta["meta"]["config"]}
        if variant in LINEAR_VARIANTS:  # per fit step, not per face: the init integrates the faces out
            train[variant].update(points_per_face=cfg.init_points, steps=cfg.init_steps)
    ident, expr = heldout_coefficients(face, args.n_eval, args.eval_seed, "random")
    table, diag = {v: {} for v in nets}, {}
    for kind in COLUMNS + EXTRA:
        tpl = make_template(kind, face.neutral, face.faces)
        cache: dict = {}
        diag[kind] = {"n_points": int(tpl.points.shape[0]),
                      "mean_dist_to_nearest_original_vertex": nearest_vertex_distance(tpl, face.neutral),
                      "share_in_dense_half": dense_share(face, tpl.points)}
        for v, net in nets.items():
            table[v][kind] = evaluate(net, face, tpl, ident, expr, cache=cache)
        diag[kind]["zero_deformation_mse"] = table["sims"][kind]["zero_mse"]
        print(kind, {v: f"{table[v][kind]['mse'] * 1e5:.3f}" for v in nets}, flush=True)
    e = face.neutral[face.faces[:, [1, 2, 0]]] - face.neutral[face.faces]
    mean_edge = float(e.norm(dim=-1).mean())
    doc = {"script": "scripts/table2_sampling.py", "argv": sys.argv[1:], "base_config": to_dict(base),
           "eval": {"n_heldout": args.n_eval, "seed": args.eval_seed, "kind": "random (N(0,1) identity, "
                    "sparse random expression)", "frame": "normalised (neutral head bbox half-diagonal = 1)",
                    "mse": "mean squared error per coordinate"},
           "train": train, "results": table, "templates": diag, "mean_original_edge_length": mean_edge,
           "paper_mse_1e-5": PAPER, "versions": package_versions(), "machine": machine_info()}
    out = Path(args.out)
    atomic_write_text(out.with_suffix(".json"), json.dumps(doc, indent=2))
    atomic_write_text(out.with_suffix(".md"), render_md(doc))
    print(f"wrote {out}.md/.json")
    return 0


def render_md(doc: dict) -> str:
    r, tr, tp = doc["results"], doc["train"], doc["templates"]
    L = ["# Table 2: D_S reconstruction by query-point sampling (ICT-FaceKit head)", "",
         "MSE x 1e-5 (mean squared error per coordinate, normalised frame: the neutral head's "
         "bounding-box half-diagonal is 1), held-out coefficients "
         f"(n = {doc['eval']['n_heldout']}, seed {doc['eval']['seed']}, never drawn in training). "
         "In brackets: the paper's FLAME numbers, for the ordering only. Same budget for every row: "
         f"{doc['base_config']['steps']} steps x {doc['base_config']['batch_size']} faces, per-face point budgets "
         f"scaled by point_scale = {doc['base_config']['point_scale']:.4g} from the paper's 4 V / 1.1 V / V (CPU budget).", "",
         "| sampling | points/face | steps | train s | " + " | ".join(COLUMNS) + " | average | surface points |",
         "|---|---|---|---|" + "---|" * (len(COLUMNS) + 2)]
    for v in [v for v in r if v in VARIANTS or v in LINEAR_VARIANTS]:
        if v == "linear_sims":
            L.append("| *linear-basis init, no SGD (points per fit step, fit steps):* | | | | "
                     + "| " * len(COLUMNS) + "| |")
        vals = [r[v][k]["mse"] * 1e5 for k in COLUMNS]
        paper = doc["paper_mse_1e-5"].get(v)
        cells = [f"{x:.3f}" + (f" ({paper[k]:.3f})" if paper else "") for x, k in zip(vals, COLUMNS)]
        pavg = f" ({np.mean([paper[k] for k in COLUMNS]):.3f})" if paper else ""
        name = {"sims_x1": "SIMS, 1x V points (extra)", "linear_sims": "linear init, SIMS points (shipped kind)",
                "linear_vertex": "linear init, vertices"}.get(v, v)
        L.append(f"| {name} | {tr[v]['points_per_face']} | {tr[v]['steps']} | {tr[v]['wall_s']:.0f} | "
                 + " | ".join(cells) + f" | {np.mean(vals):.3f}{pavg} | {r[v]['points']['mse'] * 1e5:.3f} |")
    L.append("| zero deformation | | | | " + " | ".join(f"{tp[k]['zero_deformation_mse'] * 1e5:.3f}" for k in COLUMNS)
             + f" | | {tp['points']['zero_deformation_mse'] * 1e5:.3f} |")
    L += ["", "Mean point error, % of the bounding-box diagonal:", "",
          "| sampling | " + " | ".join(COLUMNS + EXTRA) + " |", "|---|" + "---|" * len(COLUMNS + EXTRA)]
    for v in r:
        L.append(f"| {v} | " + " | ".join(f"{r[v][k]['err_pct']:.3f}" for k in COLUMNS + EXTRA) + " |")
    L += ["", "Where the templates' points lie (why vertex-only sampling can win on vertex-based templates):", "",
          "| template | points | mean distance to nearest original vertex (x mean edge) | share in the densely meshed half |",
          "|---|---|---|---|"]
    for k in COLUMNS + EXTRA:
        L.append(f"| {k} | {tp[k]['n_points']} | {tp[k]['mean_dist_to_nearest_original_vertex'] / doc['mean_original_edge_length']:.2f} "
                 f"| {100 * tp[k]['share_in_dense_half']:.0f}% |")
    L += ["", "Reading: area-uniform sampling (SIMS) spends half of its points on the half of the surface "
          "area that holds few vertices (scalp, neck, back of the head); vertex sampling, and every template "
          "made from the vertices (Loop subdivision keeps the vertex density, QEM keeps vertices near the "
          "original ones), concentrate on the dense face. A vertex-averaged test error therefore weights the "
          "regions like vertex sampling does, while the 'surface points' column weights them like SIMS.", "",
          f"Script `{doc['script']}` {' '.join(doc['argv'])}; base config in the json; versions "
          f"{doc['versions']}; machine {doc['machine']}.", ""]
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())
