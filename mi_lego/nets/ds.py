"""D_S: mapping networks + deformation network, one module with one config."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import torch
from torch import nn

from .deformation import DeformationNet
from .mapping import MappingNet


@dataclass
class NetConfig:
    """Sizes of D_S. Defaults: ICT-FaceKit (100 identity + 53 expression coefficients).

    For FLAME set ``n_identity = 300, n_expression = 100``; nothing else changes.
    """

    n_identity: int = 100
    n_expression: int = 53
    z_shape: int = 256
    z_exp: int = 64
    shape_hidden: list[int] = field(default_factory=lambda: [512, 256])
    exp_hidden: list[int] = field(default_factory=lambda: [128, 64])
    width: int = 128
    n_hidden: int = 3
    omega0: float = 30.0
    conditioning: str = "film"
    film_hidden: int = 256
    style_jaw: float = 0.0      # > 0: a D_T whose style neurons (from style_from) read the jaw-opened template
    style_from: int = 0

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "NetConfig":
        from ..config import from_dict

        return from_dict(cls, d)


class SurfaceDeformationNet(nn.Module):
    """``D([M_shape(identity); M_exp(expression)])``: deforms template points.

    Submodules: ``shape_map`` (M_shape), ``exp_map`` (M_exp), ``deform`` (the SIREN).
    """

    def __init__(self, config: NetConfig | Mapping[str, Any] | None = None):
        super().__init__()
        cfg = config if isinstance(config, NetConfig) else NetConfig.from_dict(dict(config or {}))
        self.config = cfg
        self.shape_map = MappingNet(cfg.n_identity, cfg.shape_hidden, cfg.z_shape)
        self.exp_map = MappingNet(cfg.n_expression, cfg.exp_hidden, cfg.z_exp)
        self.deform = DeformationNet(cfg.z_shape + cfg.z_exp, cfg.width, cfg.n_hidden, cfg.omega0,
                                     cfg.conditioning, cfg.film_hidden, cfg.style_jaw, cfg.style_from)

    @property
    def latent_dim(self) -> int:
        return self.config.z_shape + self.config.z_exp

    def latent(self, identity: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        """``identity (B, n_identity)``, ``expression (B, n_expression)`` -> ``z float32 (B, z_shape + z_exp)``.

        A batch of 1 on either side broadcasts against the other.
        """
        zs, ze = self.shape_map(identity), self.exp_map(expression)
        B = max(zs.shape[0], ze.shape[0])
        return torch.cat([zs.expand(B, -1), ze.expand(B, -1)], dim=1)

    def deform_points(self, points: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``points (N, 3) | (B, N, 3)``, ``z (B, latent_dim)`` -> deformed ``(B, N, 3)`` (normalised frame)."""
        return self.deform(points, z)

    def forward(self, points: torch.Tensor, identity: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        """Deform template points for 3DMM coefficients.

        Args:
            points: float32 (N, 3) template points (normalised frame, on the mean face surface).
            identity: float32 (B, n_identity); expression: float32 (B, n_expression).
        Returns:
            float32 (B, N, 3), normalised frame.
        """
        return self.deform(points, self.latent(identity, expression))

    def to_config(self) -> dict[str, Any]:
        return dataclasses.asdict(self.config)
