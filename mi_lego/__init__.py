"""mi-lego: one-example animatable stylized 3D faces (LeGO) on Mitsuba 3 / Dr.Jit.

The package is split by what things are; imports point one way (``docs/architecture.md``):

- :mod:`mi_lego.mesh`           mesh I/O and validation, remeshing, normals, sampling, Laplacians, registration
- :mod:`mi_lego.face`           ICT-FaceKit loading, regions, landmarks, sampling
- :mod:`mi_lego.render`         rigs, the differentiable renderer, EXR, compare / regression
- :mod:`mi_lego.nets`           mapping networks, D_S, the checkpoint format
- :mod:`mi_lego.train`          the training-run scaffold, D_S pretraining
- :mod:`mi_lego.image_encoders` image encoders (embedded, CLIP, dlib port)
- :mod:`mi_lego.mage`           the mesh-agnostic encoder
- :mod:`mi_lego.lego`           the LeGO workflow: exemplars, losses, fitting, fine-tune, stylize, demo
- :mod:`mi_lego.eval`, :mod:`mi_lego.batch`, :mod:`mi_lego.export`, :mod:`mi_lego.reconstruct`
- :mod:`mi_lego.config`, :mod:`mi_lego.resources` (shipped files), :mod:`mi_lego.cli` (the thin ``mi-lego`` command)

Conventions (frame, shapes, configs) are in ``docs/conventions.md``. Every error the user
can fix derives from :class:`MiLegoError` (:mod:`mi_lego.errors`).
"""

__version__ = "0.1.0"

from .errors import CheckpointError, MiLegoError  # noqa: E402

__all__ = ["CheckpointError", "MiLegoError", "__version__"]
