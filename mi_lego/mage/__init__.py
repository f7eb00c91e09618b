"""MAGE, the mesh-agnostic encoder: target surfaces into D_S's latent space.

- :func:`encode_mesh` ``(verts (V, 3), faces (F, 3) | None, model) -> latent float32 (1, 320)``.
- :class:`MAGE`, :class:`MageConfig`, :func:`load_mage` (:mod:`.model`; checkpoint: the
  ``mi_lego.nets`` format).
- :mod:`.align`: the input normalisation (similarity ICP onto the neutral head + units snapping,
  on :mod:`mi_lego.mesh.registration`).
- :mod:`.operators`: cached Laplacian / mass / eigenbasis / gradient operators.
- :mod:`.diffusion_net`: the DiffusionNet layers.
- :mod:`.train`: self-supervised training (``mi-lego train-mage``).
- :func:`fit_latent` (:mod:`.latent_fit`): the optimisation fallback (Chamfer fit through D_S).
"""

from .align import ReferenceAligner, Similarity
from .diffusion_net import DiffusionNet
from .latent_fit import fit_latent
from .model import DEFAULT_CHECKPOINT, MAGE, MageConfig, encode_mesh, input_features, load_mage
from .operators import Operators, OperatorError, compute_operators, get_operators

__all__ = [
    "ReferenceAligner", "Similarity", "DiffusionNet", "fit_latent", "DEFAULT_CHECKPOINT", "MAGE",
    "MageConfig", "encode_mesh", "input_features", "load_mage", "Operators", "OperatorError",
    "compute_operators", "get_operators",
]
