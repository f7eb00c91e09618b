"""Deprecated: moved (issue 21); see :data:`mi_lego._compat.MOVED`. Kept for one release."""

from ._compat import deprecated_module

__getattr__, __dir__ = deprecated_module(__name__)
