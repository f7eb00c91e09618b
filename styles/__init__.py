"""Package data of mi-lego: this folder is the package ``mi_lego.data.styles`` (pyproject.toml,
``package-dir``); read it through :mod:`mi_lego.resources`."""
