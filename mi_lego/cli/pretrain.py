"""``mi-lego pretrain``: SIMS pretraining of D_S against the face model."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("pretrain", help="pretrain the surface deformation network D_S (SIMS / hybrid / vertex)")
    p.add_argument("--config", default="configs/pretrain.toml", help="TOML config (default configs/pretrain.toml)")
    p.add_argument("--out", required=True, help="run folder: checkpoints, resolved config, logs")
    p.add_argument("--resume", action="store_true", help="continue bit-for-bit from OUT/ckpt_last.pt")
    p.add_argument("--steps", type=int, help="total training steps")
    p.add_argument("--sampling", choices=("sims", "hybrid", "vertex"), help="query-point sampling")
    p.add_argument("--points-factor", type=float, help="SIMS surface points per step, in units of V")
    p.add_argument("--batch-size", type=int, help="faces per step")
    p.add_argument("--lr", type=float, help="initial learning rate")
    p.add_argument("--seed", type=int, help="seed of the whole run")
    p.add_argument("--ckpt-every", type=int, help="steps between checkpoints")
    p.add_argument("--threads", type=int, help="torch threads (0: torch's default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override any config key, e.g. --set net.width=256 (repeatable)")
    p.set_defaults(func=pretrain)


def _overrides(args) -> dict:
    from . import parse_set

    ov = {"steps": args.steps, "sampling": args.sampling, "points_factor": args.points_factor,
          "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed, "ckpt_every": args.ckpt_every,
          "num_threads": args.threads, "progress": False if args.no_progress else None}
    ov.update(parse_set(args.set))
    return {k: v for k, v in ov.items() if v is not None}


def pretrain(args) -> int:
    from ..config import load_config
    from ..train import PretrainConfig, run_pretrain

    cfg = load_config(PretrainConfig, args.config, _overrides(args))
    s = run_pretrain(cfg, args.out, resume=args.resume)
    init = f"linear-basis init ({s['init']['steps']} fit steps) + " if "init" in s else ""
    loss = f", loss {s['final_loss']:.4g}" if s["final_loss"] is not None else ""
    line = f"pretrain: {init}{s['steps']} steps{loss}, {s['wall_s'] / 60:.1f} min -> {args.out}/model.pt"
    if "eval" in s:
        e = s["eval"]
        line += (f"; held-out error {e['random']['err_pct']:.3f}% of the bbox diagonal "
                 f"(expressive {e['expressive']['err_pct']:.3f}%)")
    print(line)
    return 0
