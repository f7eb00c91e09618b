"""The differentiable colour step between renders and encoders.

The sRGB transfer function (IEC 61966-2-1) in torch, so gradients reach the renders;
tests check it against colour-science's ``colour.cctf_encoding(x, "sRGB")``, which the
non-differentiable parts of the project (``mi-lego compare``) use directly.
"""

from __future__ import annotations

import torch

_A, _GAMMA, _SLOPE, _CUT = 0.055, 2.4, 12.92, 0.0031308


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """Linear radiance -> display-encoded sRGB, elementwise; input clamped to [0, 1].

    The clamp is where HDR radiance above 1 saturates, as on a display. The power branch is
    evaluated on ``max(x, cut)`` so its gradient is finite everywhere (no NaN at 0).
    """
    x = x.clamp(0.0, 1.0)
    hi = (1 + _A) * torch.clamp_min(x, _CUT) ** (1 / _GAMMA) - _A
    return torch.where(x <= _CUT, _SLOPE * x, hi)


def srgb_to_linear(y: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`linear_to_srgb` on [0, 1]."""
    y = y.clamp(0.0, 1.0)
    hi = ((torch.clamp_min(y, _CUT * _SLOPE) + _A) / (1 + _A)) ** _GAMMA
    return torch.where(y <= _CUT * _SLOPE, y / _SLOPE, hi)
