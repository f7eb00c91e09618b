"""Photo -> animatable ICT-FaceKit face: dlib landmarks, a landmark fit, a photometric
refinement through Mitsuba (shape, expression, pose, UV albedo, lighting). See docs/reconstruct.md."""

from .image import Photo, ReconstructError, load_photo
from .pipeline import prepare, reconstruct

__all__ = ["Photo", "ReconstructError", "load_photo", "prepare", "reconstruct"]
