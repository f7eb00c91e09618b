"""Deprecated: moved to :mod:`mi_lego.lego.stylize` (targets: :mod:`mi_lego.lego.fit`, the demo:
:mod:`mi_lego.lego.demo`) (issue 21). Kept for one release."""

from ._compat import deprecated_module


def _closest_on_mesh():
    from .mesh.registration import closest_points

    return closest_points


__getattr__, __dir__ = deprecated_module(__name__, {"_closest_on_mesh": _closest_on_mesh})
