"""``mi-lego train-mage`` and ``mi-lego encode``: the mesh-agnostic encoder."""

from __future__ import annotations

from . import CLIError, parse_set


def register(sub) -> None:
    p = sub.add_parser("train-mage", help="train MAGE (mesh -> latent) self-supervised against a frozen D_S")
    p.add_argument("--base", help="D_S checkpoint (default: the config's `base`)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs, model.pt)")
    p.add_argument("--config", default=None, help="TOML config (default: built-in defaults)")
    p.add_argument("--steps", type=int, help="override `steps`")
    p.add_argument("--seed", type=int, help="override `seed`")
    p.add_argument("--threads", type=int, help="torch threads (default: the config's num_threads)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key (dotted, e.g. mage.width=128); repeatable")
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt_last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--attach-only", action="store_true",
                   help="only copy --base's mapping networks into OUT/model.pt (a coefficients MAGE)")
    p.set_defaults(func=train_mage)

    q = sub.add_parser("encode", help="encode a mesh or point cloud into D_S's latent [z_s; z_e] with MAGE")
    q.add_argument("mesh", help="mesh (.obj/.ply/.off) or point cloud (.ply/.xyz ...), any units / placement")
    q.add_argument("--model", help="MAGE checkpoint (default: the shipped mi_lego/assets/mage/mage.pt)")
    q.add_argument("--out", help="save the latent: .npy (float32 (1, 320)), .pt or .json")
    q.add_argument("--cache-dir", help="operator cache (default: $MI_LEGO_OPS_CACHE or ~/.cache/mi-lego/ops)")
    q.add_argument("--quiet", action="store_true", help="print nothing but errors")
    q.set_defaults(func=encode)


def train_mage(args) -> int:
    import json

    from ..config import load_config
    from ..mage.train import TrainMageConfig, run_train_mage

    overrides = {**parse_set(args.set), "base": args.base, "steps": args.steps, "seed": args.seed,
                 "num_threads": args.threads}
    if args.no_progress:
        overrides["progress"] = False
    cfg = load_config(TrainMageConfig, args.config, overrides)
    from pathlib import Path

    from ..mage.train import attach_base_to_checkpoint

    if args.attach_only:
        if not cfg.base:
            raise CLIError("--attach-only needs --base")
        try:
            path = attach_base_to_checkpoint(Path(args.out) / "model.pt", cfg.base)
        except ValueError as e:
            raise CLIError(str(e)) from None
        print(f"attached {cfg.base}'s mapping networks to {path}")
        return 0
    summary = run_train_mage(cfg, args.out, resume=args.resume)
    print(json.dumps({k: summary[k] for k in ("steps", "final_loss", "wall_s", "val", "has_mapping")}, indent=2))
    print(f"wrote {args.out}/model.pt")
    return 0


def encode(args) -> int:
    import json
    from pathlib import Path

    import numpy as np
    import torch

    from ..mage import load_mage
    from ..io import atomic_path, atomic_write_text
    from ..mesh import load_mesh

    mesh = load_mesh(args.mesh)
    model = load_mage(args.model)
    try:
        z, info = model.encode(mesh.verts, mesh.faces, cache_dir=args.cache_dir, return_info=True)
    except RuntimeError as e:  # e.g. a coefficients MAGE without D_S's mapping networks
        raise CLIError(str(e)) from None
    z_np = z.numpy().astype(np.float32)
    zs, ze = model.config.z_shape, model.config.z_exp
    if args.out:
        out = Path(args.out)
        if out.suffix == ".npy":
            with atomic_path(out) as tmp:
                with open(tmp, "wb") as fh:
                    np.save(fh, z_np)
        elif out.suffix == ".pt":
            with atomic_path(out) as tmp:
                torch.save({"latent": z, "z_shape": zs, "z_exp": ze, "source": str(args.mesh)}, tmp)
        elif out.suffix == ".json":
            atomic_write_text(out, json.dumps({"latent": z_np[0].tolist(), "z_shape": zs, "z_exp": ze,
                                               "source": str(args.mesh), "alignment": info}, indent=1))
        else:
            raise CLIError(f"--out {out}: use .npy, .pt or .json")
    if not args.quiet:
        kind = "point cloud" if mesh.faces is None else f"{len(mesh.faces)} triangles"
        print(f"{args.mesh}: {len(mesh.verts)} vertices, {kind}; working resolution {info['n_verts_work']}; "
              f"units {info['units'] or 'estimated (scale %.4g)' % info['transform']['scale']}; "
              f"alignment residual {info['residual']:.4f}")
        print(f"latent (1, {zs + ze}): |z_s| = {np.linalg.norm(z_np[0, :zs]):.4f}, "
              f"|z_e| = {np.linalg.norm(z_np[0, zs:]):.4f}")
        print(np.array2string(z_np[0], precision=4, max_line_width=100, threshold=10_000))
        if args.out:
            print(f"wrote {args.out}")
    return 0
