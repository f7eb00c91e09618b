"""The training-run scaffold every trainer uses (D_S pretraining, the LeGO fine-tune, MAGE,
the embedded render encoder).

A run is a folder holding

- ``log.jsonl``: one JSON record per line, appended and flushed as it is written (a run
  killed mid-line leaves a torn last line, which :meth:`TrainingRun.read_log` drops);
- a resume checkpoint (``mi_lego.nets`` format: weights + optimiser / RNG state, written
  atomically by :meth:`TrainingRun.save`);
- whatever else the trainer writes (``config.resolved.toml``, the final model, metrics, a
  loss plot: :func:`plot_losses`).

The loops stay with their methods; what they share lives here: the folder, the log and its
truncation on resume (records after the checkpoint are redone), the progress bar, the
checkpoint read / write with one error for a missing or foreign file, the check that a
resumed run keeps its trajectory (:func:`check_same_trajectory`), the learning-rate schedule
(:func:`cosine_lr`) and the loss plot.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from ..config import ConfigError
from ..errors import RESUME_HINT
from ..io import atomic_path, atomic_write_text


def read_jsonl(path: str | Path) -> list[dict]:
    """The records of a JSONL log; a torn last line (a run killed while writing it) is dropped.

    A broken line before the last raises :class:`~mi_lego.config.ConfigError` naming it."""
    path = Path(path)
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()] if path.is_file() else []
    out = []
    for i, ln in enumerate(lines):
        try:
            out.append(json.loads(ln))
        except json.JSONDecodeError:
            if i < len(lines) - 1:
                raise ConfigError(f"{path}, line {i + 1}: not JSON; delete the file to resume without it") from None
    return out


def check_same_trajectory(saved: Mapping[str, Any], now: Mapping[str, Any], free: Iterable[str] = (),
                          defaults: Mapping[str, Any] | None = None) -> None:
    """Raise :class:`~mi_lego.config.ConfigError` unless a checkpoint's config ``saved`` and the
    run's ``now`` (plain nested dicts) agree on every key outside ``free`` (keys that may change
    on ``--resume`` without changing the finished steps: step counts, logging, threads).

    ``defaults``: the config class's defaults, filled in for keys the checkpoint predates
    (new keys default to the old behaviour). Lists and tuples compare equal."""
    free = set(free)

    def norm(x):
        if isinstance(x, Mapping):
            return {k: norm(v) for k, v in x.items()}
        return tuple(norm(v) for v in x) if isinstance(x, (list, tuple)) else x

    def merged(base, new):
        out = dict(base)
        for k, v in new.items():
            out[k] = merged(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
        return out

    a = norm({k: v for k, v in merged(defaults or {}, saved).items() if k not in free})
    b = norm({k: v for k, v in now.items() if k not in free})
    if a != b:
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise ConfigError(f"--resume: config differs from the checkpoint's in {diff}")


def cosine_lr(lr: float, lr_final: float, step: int, steps: int, warmup_steps: int = 0) -> float:
    """Cosine decay from ``lr`` (step 0) to ``lr_final`` (step ``steps``); with ``warmup_steps > 0``
    the first steps are scaled by ``(step + 1) / warmup_steps``."""
    t = min(1.0, step / max(1, steps))
    out = lr_final + 0.5 * (lr - lr_final) * (1 + math.cos(math.pi * t))
    return out * min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else out


def plot_losses(log_path: str | Path, out_png: str | Path, keys: Iterable[str], x: str = "step") -> None:
    """Loss curves from a JSONL log -> PNG: one panel per key of ``keys`` present in the first
    record (log y; titles ``L_<key>`` except ``total`` / ``loss``). Nothing is written for an
    empty log."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_jsonl(log_path)
    if not rows:
        return
    keys = [k for k in keys if k in rows[0]]
    fig, axes = plt.subplots(1, len(keys), figsize=(3 * len(keys), 2.6), squeeze=False)
    steps = [r[x] for r in rows]
    for ax, k in zip(axes[0], keys):
        ax.plot(steps, [max(r[k], 1e-12) for r in rows], lw=1)
        ax.set_yscale("log")
        ax.set_title(k if k in ("total", "loss") else f"L_{k}")
        ax.set_xlabel("iteration")
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


class TrainingRun:
    """One run folder (created): its log, progress bar and resume checkpoint.

    Args:
        out: the folder.
        checkpoint: file name of the resume checkpoint inside ``out``.
        desc: progress-bar label.
        progress: show a progress bar (tqdm) at all.

    Use as a context manager (or call :meth:`close`): the log file and the bar are closed.
    """

    def __init__(self, out: str | Path, checkpoint: str = "ckpt_last.pt", desc: str = "train",
                 progress: bool = True, log_name: str = "log.jsonl"):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.log_path = self.out / log_name
        self.checkpoint_path = self.out / checkpoint
        self.desc, self.show_progress = desc, bool(progress)
        self.bar = None
        self._log = None

    # -- the log ---------------------------------------------------------------------------
    def read_log(self) -> list[dict]:
        """:func:`read_jsonl` of the run's log (``[]`` without one)."""
        return read_jsonl(self.log_path)

    def keep_log(self, keep: Callable[[dict], bool]) -> None:
        """Rewrite the log atomically with only the records ``keep(record)`` accepts (a torn
        last line goes too): a resumed run drops what was logged after its checkpoint."""
        if self.log_path.is_file():
            atomic_write_text(self.log_path, "".join(json.dumps(r) + "\n" for r in self.read_log() if keep(r)))

    def clear_log(self) -> None:
        """Remove the log (a fresh start)."""
        self.log_path.unlink(missing_ok=True)

    def log(self, record: Mapping[str, Any]) -> None:
        """Append one record and flush (readable at once by another process)."""
        if self._log is None:
            self._log = self.log_path.open("a")
        self._log.write(json.dumps(record) + "\n")
        self._log.flush()

    def last_logged(self, key: str, step: int | None = None, default: Any = None) -> Any:
        """The last logged value of ``key`` (at ``step`` when given), else ``default``."""
        for r in reversed(self.read_log()):
            if key in r and (step is None or r.get("step") == step):
                return r[key]
        return default

    # -- progress --------------------------------------------------------------------------
    def start(self, total: int, initial: int = 0, open_log: bool = True, **kw):
        """Start the loop: open the log for appending (``open_log``; else on the first record)
        and the run's tqdm bar (disabled with ``progress=False``), which is returned."""
        from tqdm import tqdm

        if open_log and self._log is None:
            self._log = self.log_path.open("a")
        self.bar = tqdm(total=total, initial=initial, desc=self.desc, disable=not self.show_progress,
                        dynamic_ncols=True, **kw)
        return self.bar

    def tick(self, **postfix) -> None:
        """Advance the bar by one step, showing ``postfix`` (values formatted ``.4g``)."""
        if self.bar is not None:
            self.bar.set_postfix({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in postfix.items()},
                                 refresh=False)
            self.bar.update(1)

    # -- checkpoints -----------------------------------------------------------------------
    def resume_checkpoint(self, required: bool = True, hint: str = RESUME_HINT) -> dict | None:
        """The run's checkpoint dict with its resume state (read safely, ``weights_only``).

        A missing file raises :class:`~mi_lego.config.ConfigError` with ``required``, else
        gives None; a foreign or broken file raises :class:`~mi_lego.errors.CheckpointError`."""
        from ..nets import read_checkpoint

        if not self.checkpoint_path.is_file():
            if required:
                raise ConfigError(f"--resume: {self.checkpoint_path} not found")
            return None
        return read_checkpoint(self.checkpoint_path, hint, resume=True)

    def save(self, module, step: int, meta: Mapping[str, Any] | None = None, resume: Mapping[str, Any] | None = None,
             path: str | Path | None = None, **kw) -> Path:
        """:func:`mi_lego.nets.save_checkpoint` (atomic) to the run's checkpoint or to ``path``
        (a name inside the run folder or any path); ``kw``: ``config``, ``network``."""
        from ..nets import save_checkpoint

        target = self.checkpoint_path if path is None else (self.out / path if isinstance(path, str) else Path(path))
        return save_checkpoint(target, module, step=step, meta=meta, resume=resume, **kw)

    # -- closing ---------------------------------------------------------------------------
    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> "TrainingRun":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
