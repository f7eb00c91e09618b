"""Package data: the shipped Mitsuba rigs (``mi_lego.data.scenes``), style recipes
(``mi_lego.data.styles``) and default configs (``mi_lego.data.configs``).

The files live once, in the repository's top-level ``scenes/``, ``styles/`` and ``configs/``
folders; ``pyproject.toml`` maps those folders onto these packages (``package-dir``), so a
wheel carries them here and an editable install finds them in place. Read them through
:mod:`mi_lego.resources`, never by a path into the source tree.
"""
