#!/usr/bin/env python
"""Benchmark D_S: held-out quality of a checkpoint, forward speed, and two equal-wall-time
comparisons (conditioning: film / film_out / concat; SIMS query-point budget per step).

Writes results/bench/deformation_net.json (merging parts run separately). Units: the
normalised frame; errors are mean point errors in % of the neutral head's bbox diagonal.

    python scripts/bench_deformation_net.py --ckpt mi_lego/assets/ds_ict_head/model.pt --parts quality speed
    python scripts/bench_deformation_net.py --parts conditioning budget --budget-s 240
    python scripts/bench_deformation_net.py --ckpt OLD.pt --parts quality --quality-key quality_sgd_recipe
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mi_lego.config import load_config, to_dict  # noqa: E402
from mi_lego.face import FaceModel  # noqa: E402
from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402
from mi_lego.nets import SurfaceDeformationNet, load_checkpoint  # noqa: E402
from mi_lego.train import PretrainConfig, train_step  # noqa: E402
from mi_lego.train.ds_eval import evaluate, heldout_coefficients, make_template, nearest_vertex_distance  # noqa: E402

TARGETS = {"heldout_err_pct_max": 0.25, "expressive_err_pct_max": 0.4, "pretrain_minutes_max": 60,
           "forward_ms_max_11248_points": 25.0}


def quality(ckpt: str, face, n: int, seed: int) -> dict:
    net, meta = load_checkpoint(ckpt)
    out = {"checkpoint": ckpt, "step": meta["step"], "train_wall_s": meta["meta"].get("wall_s"),
           "config": meta["config"], "n_heldout": n, "heldout_seed": seed, "templates": {}}
    for kind in ("original", "simplified", "loop1", "loop2", "mask", "points"):
        tpl = _template(kind, face)
        n_k = n if kind not in ("loop2",) else max(2, n // 2)
        res = {"n_points": int(tpl.points.shape[0])}
        for hk in ("random", "expressive"):
            res[hk] = evaluate(net, face, tpl, *heldout_coefficients(face, n_k, seed, hk))
        out["templates"][kind] = res
    o = out["templates"]["original"]
    out["heldout_err_pct"] = o["random"]["err_pct"]
    out["heldout_err_fraction_of_zero_deformation"] = o["random"]["err_ratio"]
    out["expressive_err_pct"] = o["expressive"]["err_pct"]
    out["expressive_err_fraction_of_zero_deformation"] = o["expressive"]["err_ratio"]
    return out


def _template(kind: str, face):
    if kind == "mask":
        from mi_lego.mesh import mask_crop
        from mi_lego.train.ds_eval import Template, _project

        v, f = mask_crop(face.neutral.numpy(), face.faces.numpy())
        tri, bary, res = _project(face.neutral.numpy(), face.faces.numpy(), v)
        from mi_lego.mesh import interpolate_barycentric

        return Template("mask", torch.from_numpy(v), torch.from_numpy(f),
                        lambda posed: interpolate_barycentric(posed, face.faces, tri, bary) + res)
    return make_template(kind, face.neutral, face.faces)


def speed(ckpt: str | None, face) -> dict:
    net = load_checkpoint(ckpt)[0] if ckpt else SurfaceDeformationNet()
    net.eval()
    pts = face.neutral
    ident, expr = face.sample_identity(1, 0), face.sample_expression(1, 0)
    out = {"n_points": int(pts.shape[0]), "latents": 1}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        with torch.no_grad():
            for _ in range(3):
                net(pts, ident, expr)
            ts, cs = [], []
            for _ in range(20):
                t, c = time.perf_counter(), time.process_time()
                net(pts, ident, expr)
                ts.append(time.perf_counter() - t)
                cs.append(time.process_time() - c)
        ts.sort()
        cs.sort()
        # Wall time suffers from other jobs on this shared machine; CPU time of this process is the
        # contention-free cost (for 1 thread it is the wall time of an idle core).
        out[f"threads_{threads}"] = {"wall_median_ms": 1e3 * ts[len(ts) // 2], "wall_min_ms": 1e3 * ts[0],
                                     "cpu_median_ms": 1e3 * cs[len(cs) // 2]}
    torch.set_num_threads(1)
    out["load_average_1min"] = __import__("os").getloadavg()[0]
    out["n_params"] = sum(p.numel() for p in net.parameters())
    return out


def train_round_robin(cfgs: dict[str, PretrainConfig], face, budget_s: float, n_eval: int, seed: int) -> dict:
    """Train every config from scratch, one step each in turn, until each has used ``budget_s``
    seconds of its own step time (constant lr); then evaluate on held-out faces.

    Interleaving makes the machine's varying load (other jobs) hit all variants alike.
    """
    state = {}
    for name, cfg in cfgs.items():
        torch.manual_seed(cfg.seed)
        net = SurfaceDeformationNet(cfg.net)
        state[name] = {"net": net, "opt": torch.optim.Adam(net.parameters(), lr=cfg.lr), "t": 0.0, "step": 0,
                       "losses": []}
    while any(st["t"] < budget_s for st in state.values()):
        for name, st in state.items():
            if st["t"] >= budget_s:
                continue
            t = time.perf_counter()
            st["losses"].append(train_step(st["net"], st["opt"], face, cfgs[name], st["step"]))
            st["t"] += time.perf_counter() - t
            st["step"] += 1
    tpl = make_template("original", face.neutral, face.faces)
    out = {}
    for name, st in state.items():
        net = st["net"].eval()
        ev = {k: evaluate(net, face, tpl, *heldout_coefficients(face, n_eval, seed, k))
              for k in ("random", "expressive")}
        out[name] = {"steps": st["step"], "train_s": st["t"], "s_per_step": st["t"] / max(1, st["step"]),
                     "loss_mean_last20": sum(st["losses"][-20:]) / max(1, len(st["losses"][-20:])),
                     "heldout_err_pct": ev["random"]["err_pct"], "expressive_err_pct": ev["expressive"]["err_pct"],
                     "heldout_mse": ev["random"]["mse"], "n_params": sum(p.numel() for p in net.parameters())}
        print(name, out[name], flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default=str(REPO / "mi_lego/assets/ds_ict_head/model.pt"))
    ap.add_argument("--config", default=str(REPO / "configs/pretrain_sgd.toml"),
                    help="base config of the from-scratch comparisons (conditioning, budget)")
    ap.add_argument("--parts", nargs="+", default=["quality", "speed", "conditioning", "budget"],
                    choices=["quality", "speed", "conditioning", "budget"])
    ap.add_argument("--budget-s", type=float, default=240.0, help="wall time per variant in the comparisons")
    ap.add_argument("--quality-key", default="quality",
                    help="json key of the quality part (e.g. quality_sgd_recipe for an older checkpoint)")
    ap.add_argument("--n-eval", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(REPO / "results/bench/deformation_net.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    face = FaceModel("head")
    out_p = Path(args.out)
    doc = json.loads(out_p.read_text()) if out_p.is_file() else {}
    doc.update({"script": "scripts/bench_deformation_net.py", "argv": sys.argv[1:], "targets": TARGETS,
                "versions": package_versions(), "machine": machine_info(),
                "units": "mean point error in % of the neutral head bbox diagonal (2 normalised units); "
                         "mse: mean squared error per coordinate, normalised frame"})
    base = load_config(PretrainConfig, args.config, {"progress": False})
    base.lr_final = base.lr  # constant lr: the comparisons stop on wall time, not on a step count
    if "quality" in args.parts:
        doc[args.quality_key] = quality(args.ckpt, face, args.n_eval, args.seed)
    if "speed" in args.parts:
        doc["speed"] = speed(args.ckpt if Path(args.ckpt).is_file() else None, face)
    if "conditioning" in args.parts:
        cfgs = {cond: load_config(PretrainConfig, None, {**to_dict(base), "net": {**to_dict(base.net),
                                                                                 "conditioning": cond}})
                for cond in ("film_out", "film", "concat")}
        res = train_round_robin(cfgs, face, args.budget_s, args.n_eval, args.seed)
        doc["conditioning"] = {"budget_s": args.budget_s, "base_config": to_dict(base), "results": res}
    if "budget" in args.parts:
        cfgs = {}
        for factor, batch in ((4.0, 2), (1.0, 8), (0.25, 32), (0.0625, 32)):
            cfgs[f"sims_x{factor:g}_batch{batch}"] = load_config(
                PretrainConfig, None, {**to_dict(base), "sampling": "sims", "points_factor": factor, "batch_size": batch})
        res = train_round_robin(cfgs, face, args.budget_s, args.n_eval, args.seed)
        for k, c in cfgs.items():
            res[k].update(points_per_face=int(round(c.points_factor * face.n_verts)), batch_size=c.batch_size)
        doc["query_budget"] = {"budget_s": args.budget_s, "base_config": to_dict(base), "results": res}
    atomic_write_text(out_p, json.dumps(doc, indent=2))
    print(f"wrote {out_p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
