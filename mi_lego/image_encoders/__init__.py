"""Image encoders behind one interface, for the losses and the SP / IP metrics.

``encoder.embed(images: float32 (N, H, W, 3), linear radiance in [0, 1]) -> float32 (N, D)``,
differentiable with respect to the images, batched, deterministic (eval mode).

Renders are linear radiance; encoders were trained on display-encoded sRGB. The one
conversion between them is :func:`linear_to_srgb`, applied by every encoder as the first
documented step of ``embed`` (pass ``space="srgb"`` for images that are already encoded).

Choose an encoder by spec string (config entry ``encoder`` / ``--encoder``):
``embedded`` (default; the project's own face-render encoder), ``clip:ViT-B-32`` (open_clip,
weights from the local open_clip / Hugging Face cache), ``clip:ViT-B-32:/path/to/weights``
(a local checkpoint), ``clip:ViT-B-32:random`` (random initialisation: tests and floors).
"""

from .base import EncoderError, ImageEncoder, get_encoder
from .colour import linear_to_srgb, srgb_to_linear

__all__ = ["EncoderError", "ImageEncoder", "get_encoder", "linear_to_srgb", "srgb_to_linear"]
