"""Package data of mi-lego: this folder is the package ``mi_lego.data.scenes`` (pyproject.toml,
``package-dir``); read it through :mod:`mi_lego.resources`."""
