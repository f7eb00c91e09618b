"""Files that ship with mi-lego, found through :mod:`importlib.resources`, never by a path into the
source tree, so an installed wheel works from any folder.

- :data:`ASSETS`: the shipped weights (package data of ``mi_lego``: ``mi_lego/assets/``: D_S,
  MAGE, the render encoder, the fine-tuned styles);
- :func:`scenes_dir`, :func:`scene`: the Mitsuba rigs (package ``mi_lego.data.scenes``);
- :func:`styles_dir`: the style recipes, ``<name>/recipe.toml`` (``mi_lego.data.styles``);
- :func:`configs_dir`, :func:`config`, :func:`config_file`: the default configs
  (``mi_lego.data.configs``);
- :func:`cache_dir`: where generated files go that do not belong in the package (the
  exemplar meshes of shipped styles when running from an installed wheel);
- :func:`tools_dir`: development tools outside the package (the glTF validator).

The ``mi_lego.data.*`` packages are the repository's top-level ``scenes/``, ``styles/`` and
``configs/`` folders (``pyproject.toml``, ``package-dir``): one copy of every file, in place for
an editable install, under ``mi_lego/data/`` in a wheel (``docs/architecture.md``).
"""

from __future__ import annotations

import os
from functools import lru_cache
from importlib import resources
from pathlib import Path

#: The package folder.
PACKAGE = Path(__file__).resolve().parent
#: Shipped weights and their records.
ASSETS = PACKAGE / "assets"


@lru_cache(maxsize=None)
def _data(name: str) -> Path:
    try:
        return Path(str(resources.files(f"mi_lego.data.{name}")))
    except ModuleNotFoundError:  # a source tree on sys.path that was never installed
        return PACKAGE.parent / name


def scenes_dir() -> Path:
    """The folder of the shipped Mitsuba rigs (``*.xml``)."""
    return _data("scenes")


def styles_dir() -> Path:
    """The folder of the shipped style recipes (``<name>/recipe.toml``)."""
    return _data("styles")


def configs_dir() -> Path:
    """The folder of the default configs (``*.toml``)."""
    return _data("configs")


def _named(folder: Path, name: str | os.PathLike, suffix: str) -> Path:
    p = Path(name)
    return folder / (p.name if p.suffix else p.name + suffix)


def scene(name: str | os.PathLike) -> Path:
    """A shipped rig by name: ``"eval"``, ``"eval.xml"`` or ``"scenes/eval.xml"`` (it may not exist)."""
    return _named(scenes_dir(), name, ".xml")


def config(name: str | os.PathLike) -> Path:
    """A default config by name: ``"finetune"``, ``"finetune.toml"`` or ``"configs/finetune.toml"``."""
    return _named(configs_dir(), name, ".toml")


def config_file(path: str | os.PathLike) -> Path:
    """A config file: ``path`` as given when it exists, else the shipped config of that name
    (``configs/finetune.toml`` from any folder means the default fine-tune config)."""
    p = Path(path)
    if p.is_file() or p.is_absolute() or not config(p).is_file():
        return p
    return config(p)


def tools_dir(name: str) -> Path:
    """A development tool that is not package data (``tools/<name>``, e.g. the node glTF
    validator): ``$MI_LEGO_TOOLS/<name>``, else the source checkout's ``tools/<name>``. It may not
    exist; its users then say how to install it."""
    env = os.environ.get("MI_LEGO_TOOLS")
    return Path(env) / name if env else PACKAGE.parent / "tools" / name


def is_installed_copy() -> bool:
    """True when the package data is inside the installed package (a wheel), not a source tree."""
    return PACKAGE in styles_dir().resolve().parents


def cache_dir() -> Path:
    """``$MI_LEGO_CACHE``, else ``$XDG_CACHE_HOME/mi-lego`` (``~/.cache/mi-lego``)."""
    env = os.environ.get("MI_LEGO_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mi-lego"
