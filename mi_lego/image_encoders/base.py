"""The encoder interface and the spec-string factory."""

from __future__ import annotations

import torch

from ..errors import MiLegoError
from .colour import linear_to_srgb


class EncoderError(MiLegoError, RuntimeError):
    """An encoder that cannot be built (missing weights, bad spec); the message says what to do."""


class ImageEncoder(torch.nn.Module):
    """Base class: subclasses implement :meth:`forward_srgb` on display-encoded images.

    Attributes: ``name`` (the spec string recorded in every output and score name),
    ``dim`` (embedding size D), ``fingerprint`` (first 12 hex digits of the weights file's
    SHA-256, "" when there is no file): ``embedded`` names whichever weights ship, so outputs
    record this too.
    """

    name: str = "encoder"
    dim: int = 0
    fingerprint: str = ""

    def forward_srgb(self, images_nchw: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def embed(self, images: torch.Tensor, space: str = "linear") -> torch.Tensor:
        """Embed images.

        Args:
            images: float32 (N, H, W, 3) in [0, 1]; linear radiance (``space="linear"``, what
                the renderer returns) or display sRGB (``space="srgb"``).
        Returns:
            float32 (N, D), differentiable with respect to ``images``.
        """
        if images.ndim != 4 or images.shape[-1] != 3:
            raise EncoderError(f"images must have shape (N, H, W, 3), got {tuple(images.shape)}")
        if space not in ("linear", "srgb"):
            raise EncoderError(f"space must be 'linear' or 'srgb', got {space!r}")
        x = linear_to_srgb(images) if space == "linear" else images.clamp(0, 1)
        return self.forward_srgb(x.permute(0, 3, 1, 2).contiguous())

    def train(self, mode: bool = True):
        # Encoders are frozen feature extractors here: always eval (no dropout, fixed norms).
        return super().train(False)


def get_encoder(spec: str = "embedded", device: str | torch.device = "cpu") -> ImageEncoder:
    """Build an encoder from its spec string (see :mod:`mi_lego.image_encoders`)."""
    kind, _, rest = spec.partition(":")
    if kind == "embedded":
        from .embedded import EmbeddedEncoder

        enc = EmbeddedEncoder.load(rest or None)
    elif kind == "clip":
        from .clip import ClipEncoder

        model, _, weights = rest.partition(":")
        if not model:
            raise EncoderError("clip spec needs a model name, e.g. clip:ViT-B-32")
        enc = ClipEncoder(model, weights or None)
    else:
        raise EncoderError(f"unknown encoder {spec!r}: use 'embedded', 'clip:MODEL' or 'clip:MODEL:WEIGHTS'")
    for p in enc.parameters():
        p.requires_grad_(False)
    return enc.to(device).eval()
