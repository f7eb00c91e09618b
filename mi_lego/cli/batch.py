"""``mi-lego batch stylize | render | score``: one task per mesh on Dask (resumable; see mi_lego.batch)."""

from __future__ import annotations

import sys

from . import CLIError

_INPUTS = ("folder(s) of meshes (.obj, .ply, .off, .stl), mesh files, or list files (one path a line, "
           "a JSON list, or an earlier batch's manifest.json)")


def _common(p) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUTS", help=_INPUTS)
    p.add_argument("--out", required=True, help="output folder (rerun with the same folder to resume)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="tcp://HOST:PORT of a running `dask scheduler`, or sync (in this process, one after "
                        "another); default: a local cluster of worker processes")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local cluster worker processes (default: one per CPU core)")
    p.add_argument("--retries", type=int, default=1,
                   help="local cluster: times a task whose worker process died is tried again (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def register(sub) -> None:
    p = sub.add_parser("batch", help="run stylize / render / score over many meshes (Dask; resumable)")
    bs = p.add_subparsers(dest="batch_cmd", metavar="<stylize|render|score>")

    q = bs.add_parser("stylize", help="stylize every mesh: OUT/<stem>.obj")
    _common(q)
    q.add_argument("--style", required=True, help="style run folder (runs/<name>), D_T checkpoint or shipped style")
    q.add_argument("--template", default="head", help="head | narrow | loop1 | simplified | PATH.obj")
    q.add_argument("--frame", default="model", choices=("model", "target"),
                   help="output in the normalised frame (default) or each target's coordinates")
    q.add_argument("--neutral", action="store_true", help="drop the fitted expression")
    q.add_argument("--encode", default="auto", choices=("auto", "mage", "fit", "mage+fit"),
                   help="target encoder (auto: mage+fit when a MAGE ships, else fit)")
    q.add_argument("--mage", help="MAGE checkpoint for --encode mage")
    q.set_defaults(func=batch_stylize)

    q = bs.add_parser("render", help="render every mesh through a rig: OUT/<stem>/<view>.exr + contact sheet")
    _common(q)
    q.add_argument("--rig", default="scenes/lego_hierarchical.xml", help="rig scene (default: %(default)s)")
    q.add_argument("--res", type=int, default=224, help="image width = height (default 224)")
    q.add_argument("--spp", type=int, default=64, help="samples per pixel (default 64)")
    q.add_argument("--seed", type=int, default=0, help="sampler seed")
    q.add_argument("--jitter-seed", type=int, default=None, help="draw the rig's training jitter with this seed")
    q.add_argument("--integrator", default=None, help="integrator plugin (default: the rig's)")
    q.add_argument("--frame", default="auto", choices=("auto", "as-is", "ict", "bbox"),
                   help="how to bring each mesh into the normalised frame (see `mi-lego render`)")
    q.set_defaults(func=batch_render)

    q = bs.add_parser("score", help="SP (and IP) of every mesh: OUT/<stem>.scores.json + OUT/scores.{json,csv}")
    _common(q)
    q.add_argument("--exemplar", required=True, help="the style exemplar M_T")
    q.add_argument("--targets", nargs="+", default=None, metavar="TARGETS",
                   help="deformation targets (same kinds of inputs), matched to the meshes by file stem; "
                        "adds IP")
    q.add_argument("--encoder", default="embedded", help="embedded | clip:MODEL | clip:MODEL:WEIGHTS")
    q.add_argument("--rig", default="scenes/eval.xml")
    q.add_argument("--res", type=int, default=224)
    q.add_argument("--spp", type=int, default=8)
    q.set_defaults(func=batch_score)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _run(args, tasks):
    """Run the job; BatchError (a MiLegoError) reaches the CLI as one line, exit 2."""
    from ..batch import run_tasks

    if args.workers is not None and args.workers < 1:
        raise CLIError(f"--workers {args.workers}: need at least 1")
    m = run_tasks(tasks, args.out, scheduler=args.scheduler, n_workers=args.workers, retries=args.retries,
                  progress=not args.no_progress)
    for r in list(m.failed.values()) + list(m.skipped.values()):
        print(f"  {r.key}: {r.status}: {r.error}", file=sys.stderr)
    return m


def _finish(args, m) -> int:
    print(f"batch {args.batch_cmd}: {len(m.tasks)} tasks: {m.summary()} ({m.wall_s:.1f} s) -> {args.out} "
          f"(manifest.json)")
    return 0 if len(m.done) == len(m.tasks) else 1


def batch_render(args) -> int:
    from ..batch import jobs

    meshes = jobs.collect_meshes(args.inputs)
    tasks = jobs.render_tasks(meshes, args.rig, args.res, args.spp, args.seed, args.frame,
                   args.jitter_seed, args.integrator)
    return _finish(args, _run(args, tasks))


def batch_stylize(args) -> int:
    from ..batch import jobs

    meshes = jobs.collect_meshes(args.inputs)
    tasks = jobs.stylize_tasks(meshes, args.style, args.template, args.frame, args.neutral, args.encode,
                   args.mage)
    return _finish(args, _run(args, tasks))


def batch_score(args) -> int:
    from ..batch import jobs

    meshes = jobs.collect_meshes(args.inputs)
    targets = jobs.collect_meshes(args.targets) if args.targets else None
    tasks = jobs.score_tasks(meshes, args.exemplar, targets, args.encoder, args.rig, args.res, args.spp)
    m = _run(args, tasks)
    summary = jobs.write_score_table(m, tasks, args.out)
    means = "  ".join(f"{k} = {v:.4f}" for k, v in summary.items() if k.startswith(("SP[", "IP[")) and v is not None)
    print(f"batch score: {summary['n_scored']} of {len(tasks) - 1} meshes scored"
          + (f"; mean {means}" if means else "") + f" -> {args.out}/scores.csv, scores.json")
    return _finish(args, m)
