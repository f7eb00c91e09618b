"""DiffusionNet (Sharp et al. 2022), reimplemented from the paper and nmwsharp/diffusion-net's
layer definitions: learned spectral heat diffusion + spatial gradient features + per-vertex
MLPs, residual blocks, optional global mean pooling.

One surface at a time: features ``x float32 (V, C)`` with that surface's
:class:`~mi_lego.mage.operators.TorchOperators`. Nothing here depends on the mesh's
connectivity beyond the operators, so meshes and point clouds go through the same code.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

#: diffusion times are kept above this (the reference clamps the parameter in place)
MIN_DIFFUSION_TIME = 1e-8


def to_basis(x: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """Spectral coefficients ``evecs^T M x``: ``x (V, C)``, ``evecs (V, k)``, ``mass (V,)`` -> ``(k, C)``."""
    return evecs.T @ (x * mass[:, None])


def from_basis(c: torch.Tensor, evecs: torch.Tensor) -> torch.Tensor:
    """``(k, C)`` spectral coefficients -> ``(V, C)`` vertex values."""
    return evecs @ c


class LearnedTimeDiffusion(nn.Module):
    """Per-channel heat diffusion ``exp(-t_c L) x_c`` in the truncated eigenbasis.

    ``t`` (C,) is learned, initialised at 0 (no diffusion), kept >= ``MIN_DIFFUSION_TIME``.
    """

    def __init__(self, width: int):
        super().__init__()
        self.diffusion_time = nn.Parameter(torch.zeros(width))

    def forward(self, x: torch.Tensor, evals: torch.Tensor, evecs: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
        t = self.diffusion_time.clamp(min=MIN_DIFFUSION_TIME)
        coefs = torch.exp(-evals[:, None] * t[None, :])  # (k, C)
        return from_basis(coefs * to_basis(x, evecs, mass), evecs)


class SpatialGradientFeatures(nn.Module):
    """``tanh(Re(conj(g) * (A g)))`` per channel, ``g`` the complex tangent gradient.

    ``A`` is a learned complex-linear map (``A_re + i A_im``) over channels; the dot product
    is invariant to the choice of tangent frame (a frame rotation multiplies every ``g`` at a
    vertex by the same unit complex number).
    """

    def __init__(self, width: int, with_rotations: bool = True):
        super().__init__()
        self.with_rotations = with_rotations
        self.A_re = nn.Linear(width, width, bias=False)
        self.A_im = nn.Linear(width, width, bias=False) if with_rotations else None

    def forward(self, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
        """``gx``, ``gy`` float32 (V, C) gradient components -> features (V, C) in (-1, 1)."""
        if self.with_rotations:
            bx = self.A_re(gx) - self.A_im(gy)
            by = self.A_re(gy) + self.A_im(gx)
        else:
            bx, by = self.A_re(gx), self.A_re(gy)
        return torch.tanh(gx * bx + gy * by)


class MiniMLP(nn.Sequential):
    """``Linear -> ReLU (-> Dropout)`` for every hidden size, then a plain ``Linear``."""

    def __init__(self, sizes: Sequence[int], dropout: float = 0.0):
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-2], sizes[1:-1]):
            layers += [nn.Linear(a, b), nn.ReLU()] + ([nn.Dropout(dropout)] if dropout > 0 else [])
        layers.append(nn.Linear(sizes[-2], sizes[-1]))
        super().__init__(*layers)


class DiffusionNetBlock(nn.Module):
    """``x + MLP([x, diffuse(x), gradfeat(diffuse(x))])`` on ``(V, width)``."""

    def __init__(self, width: int, mlp_hidden: Sequence[int], dropout: float = 0.0,
                 with_gradient_features: bool = True, with_gradient_rotations: bool = True):
        super().__init__()
        self.diffusion = LearnedTimeDiffusion(width)
        self.with_gradient_features = with_gradient_features
        self.gradient_features = (SpatialGradientFeatures(width, with_gradient_rotations)
                                  if with_gradient_features else None)
        n_in = width * (3 if with_gradient_features else 2)
        self.mlp = MiniMLP([n_in, *mlp_hidden, width], dropout)

    def forward(self, x: torch.Tensor, ops) -> torch.Tensor:
        xd = self.diffusion(x, ops.evals, ops.evecs, ops.mass)
        feats = [x, xd]
        if self.with_gradient_features:
            feats.append(self.gradient_features(torch.sparse.mm(ops.grad_x, xd), torch.sparse.mm(ops.grad_y, xd)))
        return x + self.mlp(torch.cat(feats, dim=-1))


class DiffusionNet(nn.Module):
    """``Linear(c_in -> width) -> n_blocks x DiffusionNetBlock -> Linear(width -> c_out)``.

    Args:
        c_in, c_out: input / output channels.
        width: block width (reference: 256 in Neural Face Rigging's encoders).
        n_blocks: residual blocks (NFR: identity 2, expression 4).
        mlp_hidden: hidden sizes of each block's MLP (default ``[width, width]``).
        outputs_at: ``"vertices"`` -> ``(V, c_out)``; ``"global_mean"`` -> mass-weighted mean
            over the surface ``(c_out,)`` (a discretisation-independent surface average).
        dropout: dropout in the block MLPs (reference default 0.5; 0 disables).
    """

    def __init__(self, c_in: int, c_out: int, width: int = 256, n_blocks: int = 4,
                 mlp_hidden: Sequence[int] | None = None, outputs_at: str = "global_mean", dropout: float = 0.0,
                 with_gradient_features: bool = True, with_gradient_rotations: bool = True):
        super().__init__()
        if outputs_at not in ("vertices", "global_mean"):
            raise ValueError(f"outputs_at must be 'vertices' or 'global_mean', got {outputs_at!r}")
        self.outputs_at = outputs_at
        hidden = list(mlp_hidden) if mlp_hidden is not None else [width, width]
        self.first = nn.Linear(c_in, width)
        self.blocks = nn.ModuleList([DiffusionNetBlock(width, hidden, dropout, with_gradient_features,
                                                       with_gradient_rotations) for _ in range(n_blocks)])
        self.last = nn.Linear(width, c_out)

    def forward(self, x: torch.Tensor, ops) -> torch.Tensor:
        """``x float32 (V, c_in)``, ``ops`` :class:`TorchOperators` -> ``(V, c_out)`` or ``(c_out,)``."""
        if x.ndim != 2 or x.shape[0] != ops.mass.shape[0]:
            raise ValueError(f"x must be (V={ops.mass.shape[0]}, C), got {tuple(x.shape)}")
        h = self.first(x)
        for block in self.blocks:
            h = block(h, ops)
        h = self.last(h)
        if self.outputs_at == "global_mean":
            return (h * ops.mass[:, None]).sum(0) / ops.mass.sum()
        return h
