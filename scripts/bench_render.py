#!/usr/bin/env python
"""Benchmark the renderer; write results/bench/render.json and render.md.

    MI_LEGO_DATA=/work/shared/ict_facekit python scripts/bench_render.py            # benchmark
    MI_LEGO_DATA=... python scripts/bench_render.py --study                        # + integrator study
    MI_LEGO_DATA=... python scripts/bench_render.py --study-only                   # study only (merges)
    MI_LEGO_VARIANT=cuda_ad_rgb python scripts/bench_render.py --out runs/gpu      # on a GPU

Benchmark (all in one process, one after the other, on the 10-view LeGO rig at training
settings: 224 px, spp 4, sppc 4, sppp 1, jitter on, a new seed and a moved face every
iteration):
- ``fused``: the Renderer as shipped (backward through render_backward_fused, BSDF rays as
  occlusion tests and the rig's one BSDF and emitters called directly: mi_lego.render.escape);
- ``fused, view after view``: the same with each view's primary silhouette sampled just before
  its adjoint (``Renderer.prepare_first = False``; the default until 24 December), to show what
  sampling every view's silhouette first buys (its compactions wait for the queued kernels);
- ``fused, mesh virtual call``: the same with the face mesh's surface interactions computed
  through Mitsuba's virtual call over the scene's shapes (the default until 24 December), to
  show what calling the mesh directly buys;
- ``fused, virtual calls``: the same with the BSDF, the emitters and the mesh reached through
  Mitsuba's virtual calls (the default until 23 December night), to show what the direct calls buy;
- ``fused, sampling order``: the same with the visible silhouette samples shaded in sampling
  order (``adjoint.SORT_TILE = None``; the default until 23 December evening), to show what the
  tile order buys;
- ``fused, Mitsuba sample``: the same with Mitsuba's own direct_projective ``sample``, to show
  what the escape rays buy;
- ``fused, full silhouette``: the same, but every primary-silhouette sample shaded (the
  default until 20 December; ``Renderer.compact_silhouette = False``), to show what compaction buys;
- ``stock backward``: the same Renderer with Mitsuba's own render_backward, to show what the
  fused adjoint buys;
- ``naive``: one ``dr.wrap``-ped ``mi.render`` per view, the scene loaded from XML for every
  view, stock Mitsuba silhouettes (what a Mitsuba tutorial would write);
- first call of a fresh process, with a cold and with a warm Dr.Jit kernel cache (warm: the median
  of FIRST_CALL_RUNS processes, every run recorded);
- a profile of one steady iteration (phases timed with a sync at each boundary; Dr.Jit's
  kernel history for the kernels' own execution time);
- the Monte Carlo bound: the rays one iteration traces (counted by type in an instrumented
  pass) divided by this machine's measured ray throughput in the same scene (bare BVH
  queries: primary rays, secondary rays, shadow tests), i.e. the time that tracing alone
  would take at 100 % efficiency; the bare queries are timed once before the rounds and again
  at the end of every round, and the "paired" ratio divides each round's iteration by the
  bound of its own round;
- the default path alone (``--alone-rounds``, 16): after the interleaved rounds, the other
  renderers freed, its iteration and the bound timed in turn, as a training loop runs one
  renderer (the same paired ratio);
- a ``dr.freeze`` check: a frozen 10-view forward replayed while the face moves, compared
  with the unrecorded renders.

Study: gradient quality per second of integrators / sample counts. Loss: MSE to renders
of a different identity; reference gradient: the mean of 4 direct_projective runs at
sppc = sppp = 16; error = ||g - g_ref|| / ||g_ref|| over 3 seeds; efficiency = 1 / (err^2 t).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402

#: The issue's targets (docs/render.md): steady fwd+bwd, first call, speed-up, bound ratio.
TARGETS = {"steady_fwdbwd_s": 0.8, "first_call_s": 2.0, "speedup_vs_naive": 2.5, "bound_ratio": 1.6}
#: Fresh processes timed for the warm-cache first call (the median is the reported number).
FIRST_CALL_RUNS = 5


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def _renderer(region, rig, res, spp, sppc, sppp, fused=True, compact=True, escape=True, direct=True,
              direct_shape=True):
    from mi_lego.face import FaceModel
    from mi_lego.render import Renderer
    from mi_lego.render.escape import patch_escape_rays

    m = FaceModel(region)
    r, t_init, _ = timed(lambda: Renderer(rig, m.faces, res=res, spp=spp, sppc=sppc, sppp=sppp,
                                          groups=m.vertex_groups, threads=2, escape_rays=escape))
    if escape and not direct:  # escape rays through Mitsuba's virtual calls (the 23 December default)
        patch_escape_rays(r.integrator, r.scene, direct=False)
    if r.escape_direct and not direct_shape:  # the mesh through Mitsuba's virtual calls (the 24 December default)
        r.integrator.escape_direct.shape = None
    r.fused_backward = fused
    r.compact_silhouette = compact
    return m, r, t_init


def optimized_path(region, rig, res, spp, sppc, sppp, fused: bool = True, compact: bool = True,
                   escape: bool = True, sort_tile: int | None = 8, direct: bool = True, direct_shape: bool = True,
                   prepare_first: bool = True):
    """(verts (1, V, 3), call(v, it) -> images, description) through mi_lego's Renderer; the
    call sets ``mi_lego.render.adjoint.SORT_TILE`` (read by the backward that follows it)."""
    from mi_lego.render import adjoint

    m, r, _ = _renderer(region, rig, res, spp, sppc, sppp, fused, compact, escape, direct, direct_shape)
    calls = "escape rays, virtual calls"
    if r.escape_direct:
        calls = ("escape rays, direct calls (mesh included)" if r.integrator.escape_direct.shape is not None
                 else "escape rays, direct calls (mesh through a virtual call)")
    parts = ["fused backward" if fused else "Mitsuba's render_backward",
             calls if r.escape_rays else "Mitsuba's direct_projective sample"]
    if fused:
        parts.append(("visible silhouette samples in tile order" if sort_tile else
                      "visible silhouette samples in sampling order") if compact else "every silhouette sample shaded")
        r.prepare_first = prepare_first
        parts.append("every view's silhouette sampled first" if prepare_first else "view after view")
    default = fused and compact and escape and sort_tile == 8 and direct and direct_shape and prepare_first
    what = "Renderer, " + ", ".join(parts) + (" (the default)" if default else "")

    def call(v, it):
        adjoint.SORT_TILE = sort_tile
        return r(v, seed=it, jitter_seed=it)

    return m.neutral[None].clone(), call, what


def first_call(region, rig, res, spp, sppc, sppp) -> dict:
    """Renderer construction and the first forward / forward+backward of this process."""
    m, r, t_init = _renderer(region, rig, res, spp, sppc, sppp)
    v = m.neutral[None].clone().requires_grad_(True)
    img, tf, _ = timed(lambda: r(v, seed=0, jitter_seed=0))
    _, tb, _ = timed(lambda: img.mean().backward())
    return {"init_s": t_init, "fwd_s": tf, "fwdbwd_s": tf + tb}


def first_call_subprocess(home: str, args: list[str]) -> dict:
    env = dict(os.environ, HOME=home)
    out = subprocess.run([sys.executable, __file__, "--first-call", *args], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def profile(region, rig, res, spp, sppc, sppp, iters: int = 2) -> dict:
    """Per-iteration wall seconds by phase and kernel execution seconds by kind (medians)."""
    import drjit as dr

    m, r, _ = _renderer(region, rig, res, spp, sppc, sppp)
    v0 = m.neutral[None].clone()
    n_pix = res * res
    mc_min = n_pix * min(sppp, sppc, spp)
    runs = []
    for it in range(iters + 1):
        v = (v0 + 1e-3 * it).requires_grad_(True)
        r.profile = {}
        dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        t = time.perf_counter()
        img = r(v, seed=it, jitter_seed=it)
        img.mean().backward()
        dr.sync_thread()
        wall = time.perf_counter() - t
        hist = dr.kernel_history()
        dr.set_flag(dr.JitFlag.KernelHistory, False)
        # Monte Carlo kernels: wide (every sample) or, for the silhouette shading that runs
        # over the compacted visible samples only, narrow but long
        mc = [k for k in hist if str(k["type"]).endswith("JIT") and (k.get("operation_count") or 0) > 300
              and ((k.get("size") or 0) >= mc_min or (k.get("operation_count") or 0) > 1000)]
        other = [k for k in hist if k not in mc]
        row = dict(r.profile)
        row.update(wall=wall, mc_kernels_s=sum(k["execution_time"] for k in mc) / 1e3,
                   mc_kernels=len(mc), other_kernels_s=sum(k["execution_time"] for k in other) / 1e3,
                   other_kernels=len(other),
                   codegen_s=sum(k.get("codegen_time", 0) + k.get("backend_time", 0) for k in hist) / 1e3)
        runs.append(row)
    r.profile = None
    steady = runs[1:]
    return {k: statistics.median(x.get(k, 0.0) for x in steady) for k in steady[0]}


def _count_rays(r, v, it: int) -> dict:
    """Rays issued by one forward + backward of ``r`` (all views), by kind, counted by
    wrapping the scene's ray queries (masks evaluated: a separate, slower pass)."""
    import drjit as dr
    import mitsuba as mi

    counts = {"primary": 0, "secondary": 0, "shadow": 0, "escape": 0}

    def n_active(ray, active):
        if isinstance(active, bool) or active is None:
            return dr.width(ray.o) if (active is None or active) else 0
        return int(dr.count(active)[0]) if dr.width(active) > 1 else (dr.width(ray.o) if bool(active[0]) else 0)

    orig = {k: getattr(mi.Scene, k) for k in ("ray_intersect", "ray_intersect_preliminary", "ray_test",
                                              "sample_emitter_direction")}

    def ray_intersect(self, ray, *a, **k):
        active = k.get("active", a[-1] if a and not isinstance(a[-1], (bool, mi.RayFlags)) else True)
        coherent = k.get("coherent", False)
        counts["primary" if coherent else "secondary"] += n_active(ray, active)
        return orig["ray_intersect"](self, ray, *a, **k)

    def ray_intersect_preliminary(self, ray, *a, **k):
        # render.escape's direct mesh call traces the camera rays here (coherent=True)
        coherent = k.get("coherent", a[0] if a else False)
        counts["primary" if coherent else "secondary"] += n_active(ray, k.get("active", a[1] if len(a) > 1 else True))
        return orig["ray_intersect_preliminary"](self, ray, *a, **k)

    def ray_test(self, ray, *a, **k):
        # render.escape's BSDF rays: incoherent occlusion tests, a throughput of their own; its
        # direct-call emitter sample traces the shadow rays
        caller = sys._getframe(1)
        kind = ("escape" if caller.f_globals.get("__name__") == "mi_lego.render.escape"
                and caller.f_code.co_name != "sample_emitter_direction" else "shadow")
        counts[kind] += n_active(ray, k.get("active", a[-1] if a else True))
        return orig["ray_test"](self, ray, *a, **k)

    def sample_emitter_direction(self, ref, sample, test_visibility=True, active=True):
        if test_visibility:
            counts["shadow"] += n_active(ref.p, active) if not isinstance(active, bool) else dr.width(ref.p)
        return orig["sample_emitter_direction"](self, ref, sample, test_visibility, active)

    try:
        for k, f in (("ray_intersect", ray_intersect), ("ray_intersect_preliminary", ray_intersect_preliminary),
                     ("ray_test", ray_test), ("sample_emitter_direction", sample_emitter_direction)):
            setattr(mi.Scene, k, f)
        vv = v.clone().requires_grad_(True)
        img = r(vv, seed=it, jitter_seed=it)
        img.mean().backward()
    finally:
        for k, f in orig.items():
            setattr(mi.Scene, k, f)
    return counts


def ray_probe(r, v):
    """Bare BVH queries in ``r``'s scene with face ``v``, prepared once: primary rays (camera
    rays of every view at the renderer's res and spp, coherent), secondary rays
    (cosine-distributed from the primary hits), shadow tests (hits -> the key light) and escape
    tests (the secondary rays as occlusion tests, as render.escape traces BSDF rays). Returns
    ``measure(reps) -> {kind: rays / second}`` (each query timed ``reps`` times, the fastest kept),
    which can be called again later (the benchmark's rounds) on the same rays."""
    import drjit as dr
    import mitsuba as mi

    st = r.plan(v, 0, 0)[0]
    with dr.suspend_grad():
        r._write_mesh(mi.Float(st.verts.reshape(-1)))
        r._write_cameras(st)
        r.params.update()
    light = -np.asarray(st.light if st.light is not None else [0, 0, 1], dtype=np.float64)
    queries = []  # (kind, query, rays)
    for sensor in r.sensors:
        res, spp = r.res, r.spp
        idx = dr.arange(mi.UInt32, res * res * spp)
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(1, res * res * spp)
        pix = mi.Point2f(mi.Float(idx // spp % res), mi.Float(idx // spp // res))
        pos = (pix + sampler.next_2d()) / res
        ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
        dr.eval(ray)
        si = r.scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=True)
        hit = si.is_valid()
        dr.eval(si, hit)
        idh = dr.compress(hit)
        p = dr.gather(mi.Point3f, si.p, idh)
        nrm = dr.gather(mi.Normal3f, si.n, idh)
        d2 = mi.warp.square_to_cosine_hemisphere(sampler.next_2d())
        frame = mi.Frame3f(nrm)
        sec = mi.Ray3f(p + nrm * 1e-4, frame.to_world(dr.gather(mi.Vector3f, d2, idh)))
        shd = mi.Ray3f(p + nrm * 1e-4, mi.Vector3f(*[float(x) for x in light]))
        dr.eval(sec, shd)
        queries += [("primary", lambda ray=ray: r.scene.ray_intersect_preliminary(ray, coherent=True), ray),
                    ("secondary", lambda sec=sec: r.scene.ray_intersect_preliminary(sec, coherent=False), sec),
                    ("shadow", lambda shd=shd: r.scene.ray_test(shd), shd),
                    ("escape", lambda sec=sec: r.scene.ray_test(sec), sec)]

    def measure(reps: int = 3) -> dict:
        secs = {"primary": 0.0, "secondary": 0.0, "shadow": 0.0, "escape": 0.0}
        n = dict.fromkeys(secs, 0)
        for kind, fn, rays in queries:
            secs[kind] += min(_timed_eval(fn) for _ in range(reps))
            n[kind] += dr.width(rays.o)
        return {k: n[k] / secs[k] for k in secs}

    return measure


def bound_seconds(counts: dict, throughput: dict) -> float:
    """Seconds the rays ``counts`` (kind -> rays per iteration) take at ``throughput``."""
    return sum(counts[k] / throughput[k] for k in counts)


def _timed_eval(fn) -> float:
    import drjit as dr

    dr.sync_thread()
    t = time.perf_counter()
    res = fn()
    dr.eval(res)
    dr.sync_thread()
    return time.perf_counter() - t


def mc_bound(region, rig, res, spp, sppc, sppp) -> dict:
    m, r, _ = _renderer(region, rig, res, spp, sppc, sppp)
    v = m.neutral[None].clone()
    counts = _count_rays(r, v, 1)
    measure = ray_probe(r, v)
    thr = measure()
    return {"rays": counts, "rays_total": sum(counts.values()), "throughput_rays_per_s": thr,
            "bound_s": bound_seconds(counts, thr), "measure": measure}


def freeze_check(region, rig, res, spp, sppc, sppp, calls: int = 6) -> dict:
    """dr.freeze of the 10-view forward (scene and seeds as inputs), the face moved before
    every call; max |frozen - unrecorded| per call and the replay speed."""
    import drjit as dr
    import mitsuba as mi

    m, r, _ = _renderer(region, rig, res, spp, sppc, sppp)

    def fwd(scene, seeds):
        return [mi.render(scene, sensor=s, integrator=r.integrator, seed=seeds[i], spp=0)
                for i, s in enumerate(r.sensors)]

    frozen = dr.freeze(fwd)
    v0 = m.neutral[None].clone()
    diffs, t_plain, t_frozen = [], [], []
    for it in range(calls):
        st = r.plan(v0 + 1e-2 * it, it, it)[0]
        with dr.suspend_grad():
            r._write_mesh(mi.Float(st.verts.reshape(-1)))
            r._write_cameras(st)
            r.params.update()
            seeds = [mi.UInt32(s) for s in st.seeds]
            a, ta, _ = timed(lambda: [np.array(x) for x in fwd(r.scene, seeds)])
            b, tb, _ = timed(lambda: [np.array(x) for x in frozen(r.scene, seeds)])
        diffs.append(float(max(np.abs(x - y).max() for x, y in zip(a, b))))
        t_plain.append(ta)
        t_frozen.append(tb)
    return {"max_abs_diff_per_call": diffs, "recordings": int(frozen.n_recordings),
            "plain_fwd_s_median": statistics.median(t_plain[2:]),
            "frozen_fwd_s_median": statistics.median(t_frozen[2:]),
            "bit_identical": all(d == 0.0 for d in diffs)}


def naive_path(region: str, rig: str, res: int, spp: int, sppc: int, sppp: int):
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

    return m.neutral[None].clone(), call, "naive: mi.load_file + dr.wrap(mi.render) per view"


def bench_paths(paths: dict, rounds: int, probe=None) -> tuple[dict, list]:
    """Time ``paths`` (name -> (verts, call, description)) interleaved: one first call each,
    then ``rounds`` rounds of one iteration per path, so that a drifting machine (shared
    CPU) affects all paths alike. A new face (+1e-3 per iteration), seed and jitter every call.
    ``probe()`` (e.g. the Monte Carlo bound's bare ray queries), if given, runs once at the end
    of every steady round. Returns (per-path timings, the probe's value per round)."""
    out = {k: {"first": None, "steady": [], "what": d} for k, (_, _, d) in paths.items()}
    probes = []
    it = 0
    for rnd in range(rounds + 1):
        for name, (v0, call, _) in paths.items():
            it += 1
            v = (v0 + 1e-3 * it).requires_grad_(True)
            img, tf, cf = timed(lambda: call(v, it))
            _, tb, cb = timed(lambda: img.mean().backward())
            row = {"fwd_s": tf, "fwdbwd_s": tf + tb, "fwd_cpu_s": cf, "fwdbwd_cpu_s": cf + cb}
            if rnd == 0:
                out[name]["first"] = row
            else:
                out[name]["steady"].append(row)
            print(name, rnd, json.dumps({k: round(x, 3) for k, x in row.items()}), flush=True)
        if rnd and probe is not None:
            probes.append(float(probe()))
            print("probe", rnd, round(probes[-1], 3), flush=True)
    for name, o in out.items():
        o["steady_median"] = {k: statistics.median(x[k] for x in o["steady"]) for k in o["steady"][0]}
    return out, probes


def paired_ratio(times: list[float], base: list[float]) -> tuple[float, float, float]:
    """(lower quartile, median, upper quartile) of times[i] / base[i] over the rounds."""
    import numpy as np

    r = np.asarray(times, float) / np.asarray(base, float)
    return tuple(float(x) for x in np.percentile(r, [25, 50, 75]))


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


PHASES = (("render", "forward renders (mi.render: tracing + kernels)"),
          ("backward", "backward (prepare_backward for every view, then finish_backward: tracing + kernels)"),
          ("bvh", "positions + acceleration-structure rebuild (params.update)"),
          ("normals", "vertex normals (gather kernels)"), ("cameras", "camera / light transforms"),
          ("plan", "camera placement (numpy)"), ("interop", "torch <-> Dr.Jit (DLPack)"))


def targets(data: dict) -> list[tuple[str, float, float, bool]]:
    """(what, measured, target, met) for the issue's four numbers (11,248-vertex face)."""
    row = next((r for r in data["bench"] if r["verts"] == 11248), data["bench"][-1])
    fused = row["paths"]["fused"]["steady_median"]["fwdbwd_s"]
    naive = row["paths"]["naive"]["steady_median"]["fwdbwd_s"] if "naive" in row["paths"] else float("nan")
    first = data["first_call"]["warm"]["fwdbwd_s"]
    ratio = fused / data["bound"]["bound_s"]  # the steady iteration (the profiled one adds syncs)
    paired = bound_paired(data)
    alone = bound_paired(data, alone=True)
    out = [("steady fwd+bwd s", fused, TARGETS["steady_fwdbwd_s"], fused <= TARGETS["steady_fwdbwd_s"]),
           ("first call fwd+bwd s (warm kernel cache)", first, TARGETS["first_call_s"], first <= TARGETS["first_call_s"]),
           ("naive / fused", naive / fused, TARGETS["speedup_vs_naive"], naive / fused >= TARGETS["speedup_vs_naive"]),
           ("steady iteration / Monte Carlo bound (bound measured once, best of 3, before the rounds)",
            ratio, TARGETS["bound_ratio"], ratio <= TARGETS["bound_ratio"])]
    if paired is not None:
        out.append(("steady iteration / Monte Carlo bound, paired: median over the rounds of each "
                    f"round's iteration / the bound timed in that round (IQR {paired[0]:.2f}-{paired[2]:.2f})",
                    paired[1], TARGETS["bound_ratio"], paired[1] <= TARGETS["bound_ratio"]))
    if alone is not None:
        out.append(("the same, paired, the default path alone after the interleaved rounds (as a training loop runs "
                    f"it; {len(data['alone']['steady'])} rounds, IQR {alone[0]:.2f}-{alone[2]:.2f})",
                    alone[1], TARGETS["bound_ratio"], alone[1] <= TARGETS["bound_ratio"]))
    return out


def bound_paired(data: dict, alone: bool = False):
    """(lower quartile, median, upper quartile) over the rounds of the default path's iteration
    divided by the Monte Carlo bound timed at the end of the same round; ``alone``: of its rounds
    alone after the interleaved ones. None for runs without."""
    if alone:
        al = data.get("alone")
        return paired_ratio([x["fwdbwd_s"] for x in al["steady"]], al["rounds_bound_s"]) if al else None
    rounds = data.get("bound", {}).get("rounds_bound_s")
    if not rounds:
        return None
    row = next((r for r in data["bench"] if r["verts"] == 11248), data["bench"][-1])
    return paired_ratio([x["fwdbwd_s"] for x in row["paths"]["fused"]["steady"]], rounds)


def write_md(path: Path, data: dict) -> None:
    cfg = data.get("config", {})
    lines = ["# Renderer benchmark", "",
             f"Generated by `python scripts/bench_render.py`; everything but the integrator study comes from "
             f"one run ({data.get('date', '')}). Machine: {data['machine']}; versions {data['versions']}.",
             f"Config: {cfg}.", ""]
    if data.get("bench"):
        lines += ["## Steady state, all paths interleaved", "",
                  "Wall seconds (CPU seconds in brackets). The paths take turns, one iteration each per "
                  "round, so a drifting shared CPU slows them alike; steady = median over the rounds; "
                  "'vs fused' = ratio of the medians, 'paired' = median over the rounds of each round's "
                  "ratio to the fused path's iteration of the same round (less sensitive to drift; "
                  "the spread is the rounds' interquartile range).", "",
                  "| verts | path | first fwd+bwd | steady fwd | steady fwd+bwd | vs fused | paired |",
                  "|---|---|---|---|---|---|---|"]
        for row in data["bench"]:
            base = row["paths"]["fused"]["steady_median"]["fwdbwd_s"]
            base_rounds = [x["fwdbwd_s"] for x in row["paths"]["fused"]["steady"]]
            for name, p in row["paths"].items():
                f, st = p["first"], p["steady_median"]
                q = paired_ratio([x["fwdbwd_s"] for x in p["steady"]], base_rounds)
                lines.append(f"| {row['verts']} | {p['what']} | {f['fwdbwd_s']:.2f} | {st['fwd_s']:.2f} "
                             f"({st['fwd_cpu_s']:.2f}) | {st['fwdbwd_s']:.2f} ({st['fwdbwd_cpu_s']:.2f}) | "
                             f"{st['fwdbwd_s'] / base:.2f}x | {q[1]:.2f}x ({q[0]:.2f}-{q[2]:.2f}) |")
        fc = data["first_call"]
        lines += ["", "## First call of a fresh process (11,248 vertices)", "",
                  "| kernel cache | Renderer() s | first fwd s | first fwd+bwd s |", "|---|---|---|---|"]
        for k in ("cold", "warm"):
            lines.append(f"| {k}{' (median process)' if 'runs' in fc[k] else ''} | {fc[k]['init_s']:.2f} | "
                         f"{fc[k]['fwd_s']:.2f} | {fc[k]['fwdbwd_s']:.2f} |")
        if "runs" in fc["warm"]:
            lines += ["", f"Warm first fwd+bwd of each of {len(fc['warm']['runs'])} fresh processes: "
                      + ", ".join(f"{r['fwdbwd_s']:.2f}" for r in fc["warm"]["runs"]) + " s."]
        pr = data["profile"]
        lines += ["", "## Where one steady iteration goes (11,248 vertices, fused)", "",
                  "Phases timed with a `dr.sync_thread()` at each boundary (so the iteration is slower "
                  "than above: no overlap of tracing with kernels); kernel times from Dr.Jit's kernel history.", "",
                  "| phase | s | share |", "|---|---|---|"]
        for key, what in PHASES:
            lines.append(f"| {what} | {pr.get(key, 0):.3f} | {pr.get(key, 0) / pr['wall']:.0%} |")
        rest = pr["wall"] - sum(pr.get(k, 0) for k, _ in PHASES)
        lines.append(f"| torch autograd, Python glue (the rest) | {rest:.3f} | {rest / pr['wall']:.0%} |")
        lines.append(f"| **iteration** | **{pr['wall']:.3f}** | |")
        lines += ["", "| kernels | count | execution s | share of the iteration |", "|---|---|---|---|",
                  f"| Monte Carlo (render, adjoint and silhouette kernels; silhouette shading over the visible samples) | {pr['mc_kernels']:.0f} | "
                  f"{pr['mc_kernels_s']:.3f} | {pr['mc_kernels_s'] / pr['wall']:.0%} |",
                  f"| all others (BVH-side, normals, reductions, memsets, copies) | {pr['other_kernels']:.0f} | "
                  f"{pr['other_kernels_s']:.3f} | {pr['other_kernels_s'] / pr['wall']:.0%} |",
                  f"| compilation (codegen + backend, cache hits) | | {pr['codegen_s']:.3f} | {pr['codegen_s'] / pr['wall']:.0%} |",
                  f"| tracing + launch (Python, Dr.Jit, outside kernels) | | "
                  f"{pr['wall'] - pr['mc_kernels_s'] - pr['other_kernels_s'] - pr['codegen_s']:.3f} | "
                  f"{(pr['wall'] - pr['mc_kernels_s'] - pr['other_kernels_s'] - pr['codegen_s']) / pr['wall']:.0%} |"]
        bd = data["bound"]
        lines += ["", "## Monte Carlo bound", "",
                  "Rays one iteration issues (forward + fused backward, all 10 views; counted by wrapping the "
                  "scene's ray queries in a separate pass), over this machine's throughput for bare BVH queries "
                  "in the same scene and face. Escape: BSDF rays traced as occlusion tests "
                  "(`mi_lego.render.escape`), timed as such.", "",
                  "| rays | per iteration | throughput (M rays/s) | seconds |", "|---|---|---|---|"]
        for k, n in bd["rays"].items():
            thr = bd["throughput_rays_per_s"][k]
            lines.append(f"| {k} | {n:,} | {thr / 1e6:.1f} | {n / thr:.3f} |")
        lines.append(f"| **bound** | {bd['rays_total']:,} | | **{bd['bound_s']:.3f}** |")
        lines += ["", f"Profiled iteration / bound: {pr['wall'] / bd['bound_s']:.2f}x "
                  f"(steady iteration from the interleaved table / bound: "
                  f"{data['bench'][-1]['paths']['fused']['steady_median']['fwdbwd_s'] / bd['bound_s']:.2f}x)."]
        q = bound_paired(data)
        if q is not None:
            rb = bd["rounds_bound_s"]
            lines += ["", f"The same bare queries timed again at the end of every steady round (best of 3 each "
                      f"time): bound {min(rb):.3f}-{max(rb):.3f} s over the {len(rb)} rounds (median "
                      f"{statistics.median(rb):.3f}); the default path's iteration over the bound of its own round: "
                      f"median **{q[1]:.2f}x** (IQR {q[0]:.2f}-{q[2]:.2f}). The bound above was timed once, "
                      "before the rounds: on a host whose speed drifts, the two sides of its ratio come from "
                      "different minutes."]
        al = data.get("alone")
        if al:
            qa = bound_paired(data, alone=True)
            lines += ["", f"The default path alone after the interleaved rounds (the other renderers freed; as a "
                      f"training loop runs one renderer), {len(al['steady'])} rounds, the bound timed after each: "
                      f"steady {al['steady_median']['fwdbwd_s']:.2f} s, bound median "
                      f"{statistics.median(al['rounds_bound_s']):.3f} s, paired **{qa[1]:.2f}x** "
                      f"(IQR {qa[0]:.2f}-{qa[2]:.2f})."]
        fz = data.get("freeze")
        if fz:
            lines += ["", "## `dr.freeze` check", "",
                      f"A frozen 10-view forward, the face moved before each of {len(fz['max_abs_diff_per_call'])} "
                      f"calls: max |frozen - unrecorded| per call {['%.3g' % d for d in fz['max_abs_diff_per_call']]} "
                      f"({fz['recordings']} recordings); forward {fz['frozen_fwd_s_median']:.3f} s frozen vs "
                      f"{fz['plain_fwd_s_median']:.3f} s unrecorded. "
                      + ("Bit-identical (since the mesh is called directly; docs/render.md). The renderer "
                         "still does not freeze: the forward gains nothing from it here, and Mitsuba's projective "
                         "integrators refuse to run in a frozen backward." if fz["bit_identical"] else
                         "**Replays render stale geometry, so the renderer does not freeze.**")]
        lines += ["", "## Targets (issue 18)", "", "| what | measured | target | met |", "|---|---|---|---|"]
        for what, got, want, ok in targets(data):
            lines.append(f"| {what} | {got:.2f} | {want} | {'yes' if ok else '**no**'} |")
    if data.get("study"):
        lines += ["", f"## Integrator study ({data['study_config']})", "",
                  f"Run {data.get('study_date', 'on a date it did not record (before 20 December)')} "
                  f"(`--study` or `--study-only`); versions {data.get('study_versions', 'not recorded')}.", "",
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
    ap.add_argument("--rounds", type=int, default=4, help="interleaved steady-state rounds")
    ap.add_argument("--alone-rounds", type=int, default=16,
                    help="rounds of the default path alone after the interleaved ones, the bound timed in each "
                         "(a training loop runs one renderer; 0: skip)")
    ap.add_argument("--regions", default="head", help="comma list of FaceModel regions (head: 11,248 vertices)")
    ap.add_argument("--no-naive", action="store_true", help="skip the naive path (slow to compile)")
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--study-only", action="store_true")
    ap.add_argument("--study-res", type=int, default=128)
    ap.add_argument("--out", default=str(ROOT / "results" / "bench"))
    ap.add_argument("--first-call", default=None, help=argparse.SUPPRESS)  # internal: one region, print JSON
    ap.add_argument("--rewrite-md", action="store_true", help="only rewrite OUT/render.md from OUT/render.json")
    ap.add_argument("--warm-cache", action="store_true",
                    help="keep Dr.Jit's on-disk kernel cache ($HOME/.drjit); default: a fresh one, so the "
                         "naive path pays for the kernels its moving cameras compile, as in training")
    a = ap.parse_args()
    if a.rewrite_md:
        data = json.loads((Path(a.out) / "render.json").read_text())
        if data.get("bench") and any("naive" in r["paths"] for r in data["bench"]):
            data["targets"] = [dict(zip(("what", "measured", "target", "met"), t)) for t in targets(data)]
            atomic_write_text(Path(a.out) / "render.json", json.dumps(data, indent=1, default=str) + "\n")
        write_md(Path(a.out) / "render.md", data)
        return 0
    if not a.warm_cache and a.first_call is None:  # before Dr.Jit initialises: it reads $HOME/.drjit
        os.environ["HOME"] = tempfile.mkdtemp(prefix="mi_lego_bench_home_")

    from mi_lego.render import DEFAULT_VARIANT, Renderer, use_variant

    use_variant(DEFAULT_VARIANT, threads=2)
    import inspect

    sig = inspect.signature(Renderer.__init__).parameters
    sppc = a.sppc if a.sppc is not None else sig["sppc"].default
    sppp = a.sppp if a.sppp is not None else sig["sppp"].default
    settings = (a.rig, a.res, a.spp, sppc, sppp)
    if a.first_call is not None:
        print(json.dumps(first_call(a.first_call, *settings)))
        return 0
    out = Path(a.out)
    jpath = out / "render.json"
    # Merge: a benchmark run keeps the last study and vice versa.
    data = json.loads(jpath.read_text()) if jpath.is_file() else {}
    now = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    if not a.study_only:
        data.update(machine=machine_info(), versions=package_versions(), variant=DEFAULT_VARIANT, date=now)
        data["config"] = {"rig": Path(a.rig).name, "res": a.res, "spp": a.spp, "sppc": sppc, "sppp": sppp,
                          "jitter": "on (training), new seed per iteration", "threads": 2, "rounds": a.rounds,
                          "alone_rounds": a.alone_rounds,
                          "variant": DEFAULT_VARIANT,
                          "kernel_cache": "warm" if a.warm_cache else "fresh",
                          "load_average_at_start": open("/proc/loadavg").read().split()[:3]}
        fc_args = ["--rig", a.rig, "--res", str(a.res), "--spp", str(a.spp), "--sppc", str(sppc), "--sppp", str(sppp)]
        cold_home = tempfile.mkdtemp(prefix="mi_lego_bench_cold_")
        cold = first_call_subprocess(cold_home, ["head", *fc_args])
        # the warm first call varies 1.5-4.6 s between processes on this shared machine: report the
        # median of FIRST_CALL_RUNS fresh processes and keep every run
        warm_runs = [first_call_subprocess(cold_home, ["head", *fc_args]) for _ in range(FIRST_CALL_RUNS)]
        med = sorted(warm_runs, key=lambda r: r["fwdbwd_s"])[len(warm_runs) // 2]
        data["first_call"] = {"cold": cold, "warm": dict(med, runs=warm_runs)}
        print("first call", json.dumps(data["first_call"]), flush=True)
        # The bound's rays are counted and its bare queries prepared before the rounds, so that
        # they are timed again at the end of every round: a bound measured at the same minutes as
        # the iterations it is compared with (this shared host drifts 1.5x within minutes).
        bound = mc_bound("head", *settings)
        measure = bound.pop("measure")
        print("bound", json.dumps(bound), flush=True)
        data["bench"] = []
        for region in a.regions.split(","):
            paths = {"fused": optimized_path(region, *settings, fused=True),
                     "fused, view after view": optimized_path(region, *settings, fused=True, prepare_first=False),
                     "fused, mesh virtual call": optimized_path(region, *settings, fused=True, direct_shape=False),
                     "fused, virtual calls": optimized_path(region, *settings, fused=True, direct=False),
                     "fused, sampling order": optimized_path(region, *settings, fused=True, sort_tile=None),
                     "fused, Mitsuba sample": optimized_path(region, *settings, fused=True, escape=False),
                     "fused, full silhouette": optimized_path(region, *settings, fused=True, compact=False),
                     "stock backward": optimized_path(region, *settings, fused=False)}
            if not a.no_naive:
                paths["naive"] = naive_path(region, *settings)
            from mi_lego.render import adjoint

            sort_default = adjoint.SORT_TILE
            try:
                probe = (lambda: bound_seconds(bound["rays"], measure())) if region == "head" else None
                res, probes = bench_paths(paths, a.rounds, probe)
            finally:
                adjoint.SORT_TILE = sort_default  # the paths set it per call
            data["bench"].append({"region": region, "verts": int(paths["fused"][0].shape[1]), "paths": res,
                                  "peak_rss_mb_after": peak_rss_mb()})
            if probes:
                bound["rounds_bound_s"] = probes
            if probe is not None and a.alone_rounds > 0:
                # the default path alone, as a training loop runs it (the other renderers freed first)
                fused = paths.pop("fused")
                paths.clear()
                gc.collect()
                res_alone, probes_alone = bench_paths({"fused": fused}, a.alone_rounds, probe)
                data["alone"] = {"steady": res_alone["fused"]["steady"], "rounds_bound_s": probes_alone,
                                 "steady_median": res_alone["fused"]["steady_median"]}
        data["profile"] = profile("head", *settings)
        print("profile", json.dumps(data["profile"]), flush=True)
        data["bound"] = bound
        data["freeze"] = freeze_check("head", *settings)
        print("freeze", json.dumps(data["freeze"]), flush=True)
        if not a.no_naive:
            data["targets"] = [dict(zip(("what", "measured", "target", "met"), t)) for t in targets(data)]
    if a.study or a.study_only:
        data["study_config"] = f"10-view rig, {a.study_res} x {a.study_res}, 6,706-vertex face, 3 seeds"
        data["study"] = study(a.rig, a.study_res)
        # a study-only run keeps the benchmark's numbers: it dates itself
        data.update(study_date=now, study_versions=package_versions(), study_machine=machine_info())
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(jpath, json.dumps(data, indent=1, default=str) + "\n")
    write_md(out / "render.md", data)
    print(f"wrote {jpath} and {out / 'render.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
