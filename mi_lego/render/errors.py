"""Errors of the render area."""

from __future__ import annotations

from ..errors import MiLegoError


class RenderError(MiLegoError, RuntimeError):
    """A rig, renderer or image problem the user can fix (message says how).

    Mesh problems (NaN vertices, empty meshes, bad faces) raise
    :class:`mi_lego.mesh.MeshError` instead, like everywhere else in mi-lego.
    """
