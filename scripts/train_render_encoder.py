#!/usr/bin/env python
"""Train the embedded render encoder and ship it to mi_lego/assets/render_encoder/.

    python scripts/train_render_encoder.py [--config configs/render_encoder.toml] [--out runs/render_encoder]
        [--steps N] [--set KEY=VALUE ...] [--resume] [--max-minutes M] [--ship]

Renders random faces on the fly with scenes/encoder.xml (see mi_lego.image_encoders.training for
the objective and why). ``--ship`` copies the weights + config into the package assets, runs
the validation (scripts/validate_encoders.py -> results/encoder_validation.md) and records its
numbers in the assets' config.json. ``--resume --ship`` on a finished run ships it without
training again.
"""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mi_lego.cli import parse_set  # noqa: E402
from mi_lego.config import load_config  # noqa: E402
from mi_lego.image_encoders.embedded import ASSET_DIR  # noqa: E402
from mi_lego.image_encoders.training import EncoderTrainConfig, train_render_encoder  # noqa: E402
from mi_lego.errors import MiLegoError  # noqa: E402
from mi_lego.io import atomic_write_text, machine_info  # noqa: E402


def _shown(path: str) -> str:
    """``path`` relative to the repository when it lies inside it."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(REPO / "configs" / "render_encoder.toml"))
    p.add_argument("--out", default=str(REPO / "runs" / "render_encoder"))
    p.add_argument("--steps", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config entry (TOML value; repeat: --set light_pairs=2 --set light_weight=30)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this wall time")
    p.add_argument("--ship", action="store_true", help="copy the result into mi_lego/assets/render_encoder/")
    a = p.parse_args()
    over = parse_set(a.set)
    cfg = load_config(EncoderTrainConfig, a.config, {**over, "steps": a.steps, "seed": a.seed})
    try:
        summary = train_render_encoder(cfg, a.out, resume=a.resume,
                                       max_seconds=None if a.max_minutes is None else a.max_minutes * 60)
    except MiLegoError as e:  # e.g. a --resume checkpoint that is not one: one line, no traceback
        print(f"train_render_encoder: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    if a.ship:
        ASSET_DIR.mkdir(parents=True, exist_ok=True)
        for name in ("encoder.pt", "config.json", "config.resolved.toml", "log.jsonl"):
            shutil.copyfile(Path(a.out) / name, ASSET_DIR / name)
        subprocess.run([sys.executable, str(REPO / "scripts" / "validate_encoders.py")], check=True)
        val = json.loads((REPO / "results" / "encoder_validation.json").read_text())
        meta = json.loads((ASSET_DIR / "config.json").read_text())
        meta.update({"validation": {"source": "results/encoder_validation.md (scripts/validate_encoders.py)",
                                    "embedded": val["results"]["embedded"], "bars": val["bars"]},
                     "data_seed": cfg.seed,
                     "reproduce": f"python scripts/train_render_encoder.py --config {_shown(a.config)} --ship",
                     "machine": machine_info()})
        atomic_write_text(ASSET_DIR / "config.json", json.dumps(meta, indent=2))
        print(f"shipped to {ASSET_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
