#!/usr/bin/env python
"""Benchmark the renderer; write results/bench/render.json and render.md.

    MI_LEGO_DATA=/work/shared/ict_facekit python scripts/bench_render.py            # benchmark
    MI_LEGO_DATA=... python scripts/bench_render.py --study                        # + integrator study
    MI_LEGO_DATA=... python scripts/bench_render.py --study-only                   # study only (merges)

Benchmark: the 10-view LeGO rig at 224 x 224, forward and forward+backward, for the 6,706-
and 11,248-vertex ICT faces; first call vs steady state (training jitter on, new seed each
iteration); peak RSS; against a naive path run in the same process (one ``dr.wrap``-ped
``mi.render`` per view, the scene loaded from XML for every view, stock Mitsuba silhouettes).

Study: gradient quality per second of integrators / sample counts. Loss: MSE to renders
of a different identity; reference gradient: the mean of 4 direct_projective runs at
sppc = sppp = 16; error = ||g - g_ref|| / ||g_ref|| over 3 seeds; efficiency = 1 / (err^2 t).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def bench_optimized(region: str, rig: str, res: int, spp: int, sppc: int, sppp: int, iters: int) -> dict:
    from mi_lego.face import FaceModel
    from mi_lego.render import Renderer

    m = FaceModel(region)
    r, t_init, _ = timed(lambda: Renderer(rig, m.faces, res=res, spp=spp, sppc=sppc, sppp=sppp,
                                          groups=m.vertex_groups, threads=2))
    v0 = m.neutral[None].clone()
    rows = []
    for it in range(iters + 1):
        v = (v0 + 1e-3 * it).requires_grad_(True)
        img, tf, cf = timed(lambda: r(v, seed=it, jitter_seed=it))
        _, tb, cb = timed(lambda: img.mean().backward())
        rows.append({"fwd_s": tf, "fwdbwd_s": tf + tb, "fwd_cpu_s": cf, "fwdbwd_cpu_s": cf + cb})
    steady = rows[1:]
    return {
        "region": region, "verts": int(m.neutral.shape[0]), "init_s": t_init,
        "first": rows[0],
        "steady_median": {k: statistics.median(x[k] for x in steady) for k in steady[0]},
        "steady_all": steady, "peak_rss_mb_after": peak_rss_mb(), "renderer": repr(r),
    }


def bench_naive(region: str, rig: str, res: int, spp: int, sppc: int, sppp: int, iters: int) -> dict:
    """The straightforward path: for every view, load the scene from XML and render it
through a ``dr.wrap``-ped ``mi.render`` (one render call per view, scene rebuilt each call)."""
    import drjit as dr
    import mitsuba as mi

    from mi_lego.face import FaceModel
    from mi_lego.render import read_rig
    from mi_lego.render.rig import draw_jitter, group_targets, place_view

    m = FaceModel(region)
    rig_info = read_rig(rig)
    faces = mi.UInt32(m.faces.numpy().astype(np.uint32).reshape(-1))

    def call(v: torch.Tensor, it: int) -> torch.Tensor:
        jit = draw_jitter(rig_info, it)
        targets = group_targets(v[0].detach().numpy(), m.vertex_groups, rig_info)
        imgs = []
        for i, view in enumerate(rig_info.views):
            # One render call per view, the scene rebuilt for each (the naive path).
            scene = mi.load_file(rig, res=res, spp=spp, sppc=sppc, sppp=sppp)
            params = mi.traverse(scene)
            params["face.faces"] = faces
            sensor = next(s for s in scene.sensors() if s.id() == view.id)
            o, t, u = place_view(view, jit.cams[i], targets)
            params[f"{view.id}.to_world"] = mi.ScalarTransform4f().look_at(o.tolist(), t.tolist(), u.tolist())

            @dr.wrap(source="torch", target="drjit")
            def render_view(x, scene=scene, params=params, sensor=sensor, seed=it * 31 + i):
                params["face.vertex_positions"] = dr.ravel(x)
                params.update()
                return mi.render(scene, params, sensor=sensor, seed=seed, spp=0)

            imgs.append(render_view(v[0]))
        return torch.stack(imgs)[None]

    v0 = m.neutral[None].clone()
    rows = []
    for it in range(iters + 1):
        v = (v0 + 1e-3 * it).requires_grad_(True)
        img, tf, cf = timed(lambda: call(v, it))
        _, tb, cb = timed(lambda: img.mean().backward())
        rows.append({"fwd_s": tf, "fwdbwd_s": tf + tb, "fwd_cpu_s": cf, "fwdbwd_cpu_s": cf + cb})
    steady = rows[1:]
    return {"region": region, "verts": int(m.neutral.shape[0]), "first": rows[0],
            "steady_median": {k: statistics.median(x[k] for x in steady) for k in steady[0]},
            "steady_all": steady, "peak_rss_mb_after": peak_rss_mb()}


def study(rig: str, res: int, reps: int = 3) -> list[dict]:
    from mi_lego.face import FaceModel
    from mi_lego.render import Renderer

    m = FaceModel("narrow")
    ident = torch.zeros(1, m.n_identity)
    ident[0, :4] = torch.tensor([1.5, -1.0, 1.0, 0.8])
    target_verts = m(identity=ident).detach()
    v0 = m.neutral[None].clone()

    def grad_of(r, seed):
        target = r(target_verts, seed=10_000 + seed).detach()
        v = v0.clone().requires_grad_(True)
        t = time.perf_counter()
        img = r(v, seed=seed)
        ((img - target) ** 2).mean().backward()
        return v.grad.clone(), time.perf_counter() - t

    ref = Renderer(rig, m.faces, res=res, spp=16, sppc=16, sppp=16, groups=m.vertex_groups, threads=2)
    g_ref = torch.stack([grad_of(ref, 100 + s)[0] for s in range(4)]).mean(0)
    del ref
    configs = [("direct_projective", 4, 1, 1), ("direct_projective", 4, 2, 1), ("direct_projective", 4, 4, 1),
               ("direct_projective", 4, 4, 4), ("direct_projective", 4, 2, 2), ("direct_projective", 4, 1, 4),
               ("prb_projective", 4, 4, 1), ("direct", 4, 4, 0), ("prb", 4, 4, 0)]
    out = []
    for integ, spp, sppc, sppp in configs:
        r = Renderer(rig, m.faces, res=res, spp=spp, sppc=sppc, sppp=sppp, integrator=integ,
                     groups=m.vertex_groups, threads=2)
        grad_of(r, 999)  # warm-up (compilation)
        errs, cos, times = [], [], []
        for s in range(reps):
            g, t = grad_of(r, s)
            errs.append(float((g - g_ref).norm() / g_ref.norm()))
            cos.append(float(torch.nn.functional.cosine_similarity(g.flatten(), g_ref.flatten(), dim=0)))
            times.append(t)
        e, t = statistics.mean(errs), statistics.median(times)
        out.append({"integrator": integ, "spp": spp, "sppc": sppc, "sppp": sppp, "rel_error": e,
                    "cosine": statistics.mean(cos), "fwdbwd_s": t, "efficiency": 1.0 / (e * e * t)})
        print(json.dumps(out[-1]), flush=True)
    return out


def write_md(path: Path, data: dict) -> None:
    lines = ["# Renderer benchmark", "",
             f"Machine: {data['machine']}; Dr.Jit threads 2; versions {data['versions']}.",
             f"Config: {data.get('config', '-')}.", "",
             "Wall-clock seconds (CPU seconds in brackets; the machine is shared, so CPU time is",
             "the steadier number). Steady state = median of the iterations after the first.", "",
             "| verts | path | first fwd | first fwd+bwd | steady fwd | steady fwd+bwd | peak RSS MB |",
             "|---|---|---|---|---|---|---|"]
    for row in data.get("bench", []):
        for name in ("optimized", "naive"):
            b = row[name]
            f, s = b["first"], b["steady_median"]
            lines.append(f"| {b['verts']} | {name} | {f['fwd_s']:.2f} ({f['fwd_cpu_s']:.2f}) | "
                         f"{f['fwdbwd_s']:.2f} ({f['fwdbwd_cpu_s']:.2f}) | {s['fwd_s']:.2f} ({s['fwd_cpu_s']:.2f}) | "
                         f"{s['fwdbwd_s']:.2f} ({s['fwdbwd_cpu_s']:.2f}) | {b['peak_rss_mb_after']:.0f} |")
        lines.append(f"| {row['optimized']['verts']} | naive / optimized (steady fwd+bwd) | | | | "
                     f"{row['speedup_fwdbwd']:.2f}x | |")
    if data.get("study"):
        lines += ["", f"## Integrator study ({data['study_config']})", "",
                  "| integrator | spp | sppc | sppp | rel. error | cosine | fwd+bwd s | efficiency 1/(err^2 t) |",
                  "|---|---|---|---|---|---|---|---|"]
        for s in data["study"]:
            lines.append(f"| {s['integrator']} | {s['spp']} | {s['sppc']} | {s['sppp']} | {s['rel_error']:.3f} | "
                         f"{s['cosine']:.3f} | {s['fwdbwd_s']:.2f} | {s['efficiency']:.2f} |")
    atomic_write_text(path, "\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default=str(ROOT / "scenes" / "lego_hierarchical.xml"))
    ap.add_argument("--res", type=int, default=224)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--sppc", type=int, default=None, help="default: the Renderer's default")
    ap.add_argument("--sppp", type=int, default=None)
    ap.add_argument("--iters", type=int, default=3, help="steady-state iterations (optimized)")
    ap.add_argument("--naive-iters", type=int, default=2)
    ap.add_argument("--regions", default="narrow,head")
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--study-only", action="store_true")
    ap.add_argument("--study-res", type=int, default=128)
    ap.add_argument("--out", default=str(ROOT / "results" / "bench"))
    ap.add_argument("--warm-cache", action="store_true",
                    help="keep Dr.Jit's on-disk kernel cache ($HOME/.drjit); default: a fresh one, so the "
                         "naive path pays for the kernels its moving cameras compile, as in training")
    a = ap.parse_args()
    if not a.warm_cache:  # before Dr.Jit initialises: it reads $HOME/.drjit
        import os
        import tempfile

        os.environ["HOME"] = tempfile.mkdtemp(prefix="mi_lego_bench_home_")

    from mi_lego.render import Renderer, use_variant

    use_variant("llvm_ad_rgb", threads=2)
    import inspect

    sig = inspect.signature(Renderer.__init__).parameters
    sppc = a.sppc if a.sppc is not None else sig["sppc"].default
    sppp = a.sppp if a.sppp is not None else sig["sppp"].default
    out = Path(a.out)
    jpath = out / "render.json"
    # Merge: a benchmark run keeps the last study and vice versa.
    data = json.loads(jpath.read_text()) if jpath.is_file() else {}
    data.update(machine=machine_info(), versions=package_versions())
    if not a.study_only:
        data["config"] = {"rig": Path(a.rig).name, "res": a.res, "spp": a.spp, "sppc": sppc, "sppp": sppp,
                          "jitter": "on (training), new seed per iteration", "threads": 2, "iters": a.iters,
                          "naive_iters": a.naive_iters, "kernel_cache": "warm" if a.warm_cache else "fresh",
                          "load_average_at_start": open("/proc/loadavg").read().split()[:3]}
        data["bench"] = []
        for region in a.regions.split(","):
            opt = bench_optimized(region, a.rig, a.res, a.spp, sppc, sppp, a.iters)
            print(json.dumps({"optimized": opt["steady_median"], "first": opt["first"]}), flush=True)
            nav = bench_naive(region, a.rig, a.res, a.spp, sppc, sppp, a.naive_iters)
            print(json.dumps({"naive": nav["steady_median"], "first": nav["first"]}), flush=True)
            data["bench"].append({"optimized": opt, "naive": nav,
                                  "speedup_fwdbwd": nav["steady_median"]["fwdbwd_s"] / opt["steady_median"]["fwdbwd_s"],
                                  "speedup_fwdbwd_cpu": nav["steady_median"]["fwdbwd_cpu_s"]
                                  / opt["steady_median"]["fwdbwd_cpu_s"]})
    if a.study or a.study_only:
        data["study_config"] = f"10-view rig, {a.study_res} x {a.study_res}, 6,706-vertex face, 3 seeds"
        data["study"] = study(a.rig, a.study_res)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(jpath, json.dumps(data, indent=1, default=str) + "\n")
    write_md(out / "render.md", data)
    print(f"wrote {jpath} and {out / 'render.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
