"""``mi-lego demo``: the main job on the embedded defaults (README command 1)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the shipped defaults (no download)")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out/)")
    p.add_argument("--data", help="data folder")
    p.add_argument("--res", type=int, help="render size of the LeGO part (default 160)")
    p.add_argument("--spp", type=int, help="samples per pixel (default 8)")
    p.add_argument("--frames", type=int, help="animation frames (default 12)")
    p.add_argument("--no-lego", action="store_true", help="only the face-model part")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..config import load_config
    from ..lego.demo import DemoConfig, run_demo

    cfg = load_config(DemoConfig, None, {"res": args.res, "spp": args.spp, "frames": args.frames,
                                         "lego": False if args.no_lego else None})
    run_demo(args.out, data=args.data, cfg=cfg, log=print)
    return 0
