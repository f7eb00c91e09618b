"""Deprecated module paths of the package redesign (issue 21), kept for one release.

Each old module is a file that calls :func:`deprecated_module`: importing it emits one
:class:`DeprecationWarning` naming the new place, and every attribute is looked up in the
new module(s). Old packages (``mi_lego.encode``, ``mi_lego.encoders``) also alias their
submodules (``mi_lego.encode.mage`` is ``mi_lego.mage.model``). Nothing inside the package,
its tests or scripts imports these paths.
"""

from __future__ import annotations

import importlib
import sys
import warnings
from typing import Any, Callable, Mapping

#: Old module path -> the new one(s) (attributes are looked up in this order).
MOVED: dict[str, tuple[str, ...]] = {
    "mi_lego.encode": ("mi_lego.mage",),
    "mi_lego.encoders": ("mi_lego.image_encoders",),
    "mi_lego.styles": ("mi_lego.lego.exemplars",),
    "mi_lego.stylize": ("mi_lego.lego.stylize", "mi_lego.lego.fit", "mi_lego.lego.demo"),
    "mi_lego.fit": ("mi_lego.lego.fit", "mi_lego.mesh.registration", "mi_lego.mesh.normals"),
    "mi_lego.losses": ("mi_lego.lego.losses",),
    "mi_lego.demo": ("mi_lego.lego.demo",),
    "mi_lego.train.finetune": ("mi_lego.lego.finetune",),
}
#: Submodules of the old packages -> their new modules.
SUBMODULES: dict[str, str] = {
    "mi_lego.encode.align": "mi_lego.mage.align",
    "mi_lego.encode.diffusion_net": "mi_lego.mage.diffusion_net",
    "mi_lego.encode.fit": "mi_lego.mage.latent_fit",
    "mi_lego.encode.mage": "mi_lego.mage.model",
    "mi_lego.encode.operators": "mi_lego.mage.operators",
    "mi_lego.encode.train": "mi_lego.mage.train",
    **{f"mi_lego.encoders.{m}": f"mi_lego.image_encoders.{m}"
       for m in ("base", "clip", "colour", "dlib_resnet", "embedded", "training", "validation")},
}


def deprecated_module(name: str, extra: Mapping[str, Callable[[], Any]] | None = None) -> tuple[Callable, Callable]:
    """Warn that module ``name`` moved, alias its submodules, and return ``(__getattr__, __dir__)``
    for it. ``extra``: old names that no longer exist under that name, as zero-argument
    factories (renamed functions, old signatures)."""
    targets = MOVED[name]
    warnings.warn(f"{name} is deprecated and will be removed in the next release; use "
                  f"{' / '.join(targets)}", DeprecationWarning, stacklevel=3)
    parent = sys.modules[name]
    for old, new in SUBMODULES.items():
        if old.rpartition(".")[0] == name:
            mod = importlib.import_module(new)
            sys.modules[old] = mod
            setattr(parent, old.rpartition(".")[2], mod)
    modules = [importlib.import_module(t) for t in targets]
    extra = dict(extra or {})

    def __getattr__(attr: str):
        if attr in extra:
            return extra[attr]()
        for m in modules:
            if hasattr(m, attr):
                return getattr(m, attr)
        raise AttributeError(f"module {name!r} has no attribute {attr!r} (it moved to {' / '.join(targets)})")

    def __dir__():
        return sorted(set(extra).union(*(dir(m) for m in modules)))

    return __getattr__, __dir__
