"""One checkpoint format for every network: weights + config + versions (+ resume state).

A checkpoint is a ``torch.save`` dict::

    {"format": "mi-lego-checkpoint", "format_version": 1,
     "network": "<registered class name>", "config": {...}, "state_dict": {...},
     "step": int | None, "versions": {...}, "meta": {...},
     "resume": None | {"optimizer": ..., "scheduler": ..., "rng": {...}}}

It is loaded with ``weights_only=True`` (no pickled code), and rebuilt from the registered
class and its config alone: no training code state is needed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from torch import nn

from ..errors import CheckpointError, DEFAULT_HINT, checkpoint_content, load_torch, not_a_checkpoint
from ..io import atomic_path, package_versions

FORMAT = "mi-lego-checkpoint"
FORMAT_VERSION = 1

#: Network class name -> constructor taking the config dict.
NETWORKS: dict[str, Callable[[dict], nn.Module]] = {}


def register_network(name: str, factory: Callable[[dict], nn.Module]) -> None:
    """Make ``name`` loadable by :func:`load_checkpoint` (``factory(config_dict) -> module``)."""
    NETWORKS[name] = factory


def rng_state() -> dict[str, Any]:
    """Global torch + numpy RNG states as tensors (storable with ``weights_only``)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached": float(cached)}}


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))


def save_checkpoint(path: str | os.PathLike, module: nn.Module, config: Mapping[str, Any] | None = None, *,
                    network: str | None = None, step: int | None = None, meta: Mapping[str, Any] | None = None,
                    resume: Mapping[str, Any] | None = None) -> Path:
    """Write ``module``'s weights and config atomically (temp file + ``os.replace``).

    Args:
        module: the network; its class name (or ``network``) must be registered.
        config: the constructor config; default ``module.to_config()``.
        step: training step the weights belong to.
        meta: free JSON-like facts (run config, wall time, metrics).
        resume: optimizer / scheduler / RNG state for ``--resume`` (omit for a shipped file).
    """
    name = network or type(module).__name__
    if name not in NETWORKS:
        raise CheckpointError(f"network {name!r} is not registered (known: {sorted(NETWORKS)})")
    cfg = dict(config) if config is not None else module.to_config()
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, "network": name, "config": cfg,
               "state_dict": {k: v.detach().clone() for k, v in module.state_dict().items()},
               "step": step, "versions": package_versions(), "meta": dict(meta or {}),
               "resume": dict(resume) if resume is not None else None}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def read_checkpoint(path: str | os.PathLike, hint: str = DEFAULT_HINT, resume: bool = False) -> dict[str, Any]:
    """The raw checkpoint dict (loaded safely, validated; with ``resume``, one that has resume
    state); raises :class:`CheckpointError`."""
    return check_checkpoint(load_torch(path, hint), path, hint, resume)


def check_checkpoint(ck: Any, path: str | os.PathLike, hint: str = DEFAULT_HINT,
                     resume: bool = False) -> dict[str, Any]:
    """``ck`` (what :func:`mi_lego.errors.load_torch` read from ``path``) if it is a checkpoint of this format."""
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise not_a_checkpoint(path, f"no {FORMAT!r} format entry", hint)
    if resume and not isinstance(ck.get("resume"), dict):
        raise not_a_checkpoint(path, "no resume state: a finished model, not a run's checkpoint", hint)
    if ck.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {ck['format_version']} is newer than {FORMAT_VERSION}; "
                              "update mi-lego to read it")
    return ck


def load_checkpoint(path: str | os.PathLike) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the network from a checkpoint: ``(module in eval mode, meta)``.

    ``meta`` holds every other entry of the file (``config``, ``step``, ``versions``,
    ``meta``, ``resume``).
    """
    ck = read_checkpoint(path)
    name = ck.get("network")
    if name not in NETWORKS:
        raise CheckpointError(f"{path}: unknown network {name!r} (known: {sorted(NETWORKS)})")
    with checkpoint_content(path):
        module = NETWORKS[name](ck["config"])
        module.load_state_dict(ck["state_dict"])
    module.eval()
    return module, {k: v for k, v in ck.items() if k != "state_dict"}
