"""mi-lego: one-example animatable stylized 3D faces (LeGO) on Mitsuba 3 / Dr.Jit.

The package is split by what things are:

- :mod:`mi_lego.face`   ICT-FaceKit loading, regions, landmarks, sampling
- :mod:`mi_lego.mesh`   robust mesh I/O, validation, remeshing, normals, sampling
- :mod:`mi_lego.config` dataclass configs from TOML, resolved-config records
- :mod:`mi_lego.cli`    the ``mi-lego`` command (thin)

Conventions (frame, shapes, configs) are in ``docs/conventions.md``. Every error the user
can fix derives from :class:`MiLegoError` (:mod:`mi_lego.errors`).
"""

__version__ = "0.1.0"

from .errors import CheckpointError, MiLegoError  # noqa: E402

__all__ = ["CheckpointError", "MiLegoError", "__version__"]
