#!/usr/bin/env python
"""Fine-tune every benchmark style with one config and ship the D_T into mi_lego/assets/styles/.

Each style is one task of the batch engine (a local Dask cluster; rerun = resume): it
fine-tunes into ``RUNS/<style>`` and, when done, the shipped folder
``mi_lego/assets/styles/<style>`` is replaced by the run's ``D_T.pt``, ``config.resolved.toml``,
``metrics.json``, ``log.jsonl`` and ``losses.png``.

    python scripts/ship_styles.py --config configs/finetune.toml --runs runs/ship
    python scripts/ship_styles.py --config configs/finetune.toml --styles big_eyes toon --no-ship
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MI_LEGO_DATA", str(REPO.parent / "shared" / "ict_facekit"))

SHIPPED = ("D_T.pt", "config.resolved.toml", "metrics.json", "log.jsonl", "losses.png")


def finetune_style(config: dict, out_dir: Path, deps: dict) -> None:
    """Task: fine-tune one style (``config``: ``toml`` path, ``style``, ``run``); writes ``<style>.json``."""
    from mi_lego.config import load_config
    from mi_lego.io import atomic_write_text
    from mi_lego.lego.finetune import FinetuneConfig, finetune

    cfg = load_config(FinetuneConfig, config["toml"], {"style": config["style"], "progress": False})
    run = Path(config["run"])
    metrics = finetune(cfg, run, resume=(run / "checkpoint.pt").is_file())
    atomic_write_text(out_dir / f"{config['style']}.json", json.dumps(metrics, indent=1, default=float))


def main() -> int:
    from mi_lego.batch import Task, run_tasks
    from mi_lego.eval.benchmark import STYLES
    from mi_lego.lego.stylize import STYLE_ASSETS

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="fine-tune TOML (the shipped styles: configs/finetune.toml)")
    ap.add_argument("--styles", nargs="+", default=list(STYLES))
    ap.add_argument("--runs", default=str(REPO / "runs" / "ship"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-ship", action="store_true", help="fine-tune only; leave mi_lego/assets/styles alone")
    args = ap.parse_args()
    runs = Path(args.runs).resolve()
    toml = str(Path(args.config).resolve())
    tasks = [Task(f"finetune.{s}", "ship_styles:finetune_style", {"toml": toml, "style": s, "run": str(runs / s)},
                  (f"{s}.json",)) for s in args.styles]
    sys.path.insert(0, str(Path(__file__).resolve().parent))  # workers import this module as ship_styles
    os.environ["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parent), str(REPO),
                                                os.environ.get("PYTHONPATH", "")])
    m = run_tasks(tasks, runs / "_tasks", n_workers=args.workers)
    for k, r in m.failed.items():
        print(f"failed: {k}: {r.error}")
    if args.no_ship:
        return 1 if m.failed else 0
    for s in args.styles:
        if f"finetune.{s}" not in m.done:
            continue
        dest = STYLE_ASSETS / s
        dest.mkdir(parents=True, exist_ok=True)
        for name in SHIPPED:
            if (runs / s / name).is_file():
                shutil.copy2(runs / s / name, dest / name)
        print(f"shipped {s}: {dest}")
    return 1 if m.failed else 0


if __name__ == "__main__":
    sys.exit(main())
