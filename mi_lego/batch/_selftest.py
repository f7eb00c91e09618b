"""Toy task functions for the engine's tests and for checking a cluster by hand.

They live in the package (not in ``tests/``) because worker processes import task
functions by dotted path. Every function writes ``config["out"]`` (relative to the job
folder) atomically, as JSON ``{"value": ...}``.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

from ..io import atomic_path, atomic_write_text


def _value(path: Path) -> float:
    return json.loads(Path(path).read_text())["value"]


def _write(out_dir: Path, config: dict, value) -> None:
    atomic_write_text(Path(out_dir) / config["out"], json.dumps({"value": value}, sort_keys=True) + "\n")


def square(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """``value = config["x"] ** 2``."""
    time.sleep(float(config.get("sleep", 0)))
    _write(out_dir, config, config["x"] ** 2)


def add(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """``value = config.get("x", 0) + sum of every dependency output's value``."""
    time.sleep(float(config.get("sleep", 0)))
    total = config.get("x", 0) + sum(_value(p) for paths in dep_outputs.values() for p in paths)
    _write(out_dir, config, total)


def fail(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """Raise ``ValueError(config["message"])``."""
    raise ValueError(config.get("message", "toy failure"))


def die_once(config: dict, out_dir: Path, dep_outputs: dict) -> None:
    """Like :func:`add`, but the first run (no ``config["marker"]`` file yet) starts writing its
    output, then SIGKILLs its own process halfway (a worker dying mid-task)."""
    marker = Path(config["marker"])
    if not marker.exists():
        with atomic_path(Path(out_dir) / config["out"]) as tmp:
            tmp.write_text('{"value": ')  # half a file, never renamed
            marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
            time.sleep(60)  # pragma: no cover - the signal arrives first
    add(config, out_dir, dep_outputs)
