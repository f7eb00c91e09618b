"""Deprecated: moved to :mod:`mi_lego.lego.finetune` (issue 21). Kept for one release."""

from .._compat import deprecated_module

__getattr__, __dir__ = deprecated_module(__name__)
