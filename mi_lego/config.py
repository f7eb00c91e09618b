"""Configuration as dataclasses loaded from small TOML files.

``load_config(PretrainConfig, "configs/pretrain.toml", {"train.steps": 100})`` builds the
dataclass from its defaults, the file, then the overrides (dotted keys for nested
dataclasses), in that order, and refuses unknown keys so a typo never goes unnoticed.
``write_resolved`` records the result next to an output, with seeds, versions and machine.

Paths in a config file are relative to that file: a field declared with ``metadata=PATH``
whose relative value names something next to the file becomes that absolute path (so a
shipped config in package data finds the rigs shipped with it, and a user's config the files
beside it, from any working directory). A value that names nothing there is kept as written:
a shipped item's name (a style, a rig, ``ds_ict_head``) or a path relative to the working
directory. Overrides (``--set``, flags) are never rewritten: they are relative to the shell's
folder, as typed. A config path that does not exist names a shipped config
(:func:`mi_lego.resources.config_file`: ``configs/finetune.toml`` works from any folder).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

from .errors import MiLegoError
from .io import atomic_write_text, machine_info, package_versions

T = TypeVar("T")
#: ``dataclasses.field(metadata=PATH)``: a file or folder, resolved against the config file's folder.
PATH = {"path": True}


class ConfigError(MiLegoError, ValueError):
    """A config file or override that does not fit the config dataclass."""


def to_dict(cfg) -> dict[str, Any]:
    """A dataclass config as plain nested dicts (TOML-serialisable)."""
    return dataclasses.asdict(cfg)


def _build(cls, values: Mapping[str, Any], where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)} for {cls.__name__}; "
                          f"known: {sorted(names)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v, t = values[f.name], hints[f.name]
        if dataclasses.is_dataclass(t):
            if not isinstance(v, Mapping):
                raise ConfigError(f"{where}.{f.name}: expected a table, got {v!r}")
            base = to_dict(f.default_factory()) if f.default_factory is not dataclasses.MISSING else {}
            v = _build(t, {**base, **v}, f"{where}.{f.name}")
        else:
            v = _coerce(v, t, f"{where}.{f.name}")
        kwargs[f.name] = v
    return cls(**kwargs)


def _coerce(v, t, where: str):
    origin = typing.get_origin(t)
    if t is float and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    if (t is tuple or origin is tuple) and isinstance(v, list):
        return tuple(v)
    if (t is list or origin is list) and isinstance(v, tuple):
        return list(v)
    if t in (int, float, str, bool) and not isinstance(v, t):
        try:
            if t is bool and isinstance(v, str):
                if v.lower() in ("1", "true", "yes", "on"):
                    return True
                if v.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(v)
            return t(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected {t.__name__}, got {v!r}") from None
    return v


def from_dict(cls: type[T], values: Mapping[str, Any]) -> T:
    """``cls`` from its defaults updated by ``values`` (a nested dict, e.g. a checkpoint's config);
    unknown keys raise :class:`ConfigError`."""
    base = to_dict(cls())
    _merge(base, dict(values))
    return _build(cls, base, cls.__name__)


def _set_dotted(d: dict, key: str, value) -> None:
    parts = key.split(".")
    for p in parts[:-1]:
        d = d.setdefault(p, {})
        if not isinstance(d, dict):
            raise ConfigError(f"override {key!r}: {p!r} is not a table")
    d[parts[-1]] = value


def load_config(cls: type[T], path: str | os.PathLike | None = None,
                overrides: Mapping[str, Any] | None = None) -> T:
    """Defaults of ``cls`` <- TOML file ``path`` <- ``overrides`` (dotted keys; None values skipped)."""
    from .resources import config_file

    values = to_dict(cls())
    where = cls.__name__
    if path is not None:
        p = config_file(path)
        try:
            file_values = _relative_to(cls, tomllib.loads(p.read_text()), p.resolve().parent)
        except FileNotFoundError:
            raise ConfigError(f"config file {p} not found") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML ({e})") from None
        _merge(values, file_values)
        where = str(p)
    for k, v in (overrides or {}).items():
        if v is not None:
            _set_dotted(values, k, v)
    return _build(cls, values, where)


def _relative_to(cls, values: dict, folder: Path) -> dict:
    """``values`` (a config file's table for ``cls``) with every :data:`PATH` field that names
    something in ``folder`` made absolute (see the module docstring); nested tables too."""
    hints = typing.get_type_hints(cls)
    out = dict(values)
    for f in dataclasses.fields(cls):
        v = out.get(f.name)
        if dataclasses.is_dataclass(hints[f.name]) and isinstance(v, Mapping):
            out[f.name] = _relative_to(hints[f.name], dict(v), folder)
        elif f.metadata.get("path") and isinstance(v, str) and v and not Path(v).is_absolute() and (folder / v).exists():
            out[f.name] = str((folder / v).resolve())
    return out


def _merge(base: dict, new: Mapping) -> None:
    for k, v in new.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v


def _toml_safe(x):
    if isinstance(x, dict):
        return {k: _toml_safe(v) for k, v in x.items() if v is not None}
    if isinstance(x, (list, tuple)):
        return [_toml_safe(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def write_resolved(cfg, out_dir: str | os.PathLike, seeds: Mapping[str, int] | None = None,
                   extra: Mapping[str, Any] | None = None, name: str = "config.resolved.toml") -> Path:
    """Write the resolved config, seeds, package versions and machine next to an output."""
    import tomli_w

    doc = {"config": _toml_safe(to_dict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg)),
           "seeds": dict(seeds or {}), "versions": package_versions(), "machine": machine_info()}
    if extra:
        doc["extra"] = _toml_safe(dict(extra))
    return atomic_write_text(Path(out_dir) / name, tomli_w.dumps(doc))
