"""The per-point deformation network: a SIREN on 3D points conditioned on a latent.

``deformed = x + offset(x, z)``, ``x`` a template point in the normalised frame and
``z = [z_s; z_e]``. Because it acts on points, any template lying on the mean face
surface (original, Loop-subdivided, simplified, masked, a point cloud) can be deformed.

Conditioning (LeGO generates every SIREN weight with a hypernetwork: tens of millions of
parameters). Two lean alternatives, chosen by ``conditioning``:

- ``"film"``: a small MLP maps ``z`` to a per-layer scale and shift of every SIREN
  layer's pre-activation, ``sin(omega0 * (1 + gamma) * (W h + b) + beta)``
  (pi-GAN style). gamma = beta = 0 at ``z``-independent init.
- ``"concat"``: ``[x; z]`` is the SIREN's input (the reference alternative).
- ``"film_out"``: FiLM as above, and the output layer's weights are generated from ``z``
  by a linear hypernetwork (``W_out(z) h(x) + b_out(z)``): a one-layer hypernetwork, linear in
  ``z`` like the 3DMM is linear in its coefficients.

The last layer is zero-initialised: the deformation is the identity at init.

**Jaw-opened style input** (``style_jaw > 0``, a widened D_T only: ``style_from`` = D_S's width).
The neurons from index ``style_from`` on read ``x + style_jaw * J(x)`` instead of ``x``, with
``J(x) = [h_0(x), 1] @ jaw_field`` D_S's own jawOpen displacement (``h_0`` the trunk of the first
``style_from`` neurons, FiLM off; ``jaw_field`` float32 (style_from + 1, 3), a buffer). A field of
the template position cannot give the upper and lower lip different displacements where they
touch (0.01 apart in space); on the jaw-opened template they are apart (docs/lego.md section 7).
"""

from __future__ import annotations

import math

import torch
from torch import nn

CONDITIONINGS = ("film", "concat", "film_out")


def _siren_init_(layer: nn.Linear, omega0: float, first: bool) -> None:
    # Sitzmann et al. 2020: U(-1/n, 1/n) for the first layer, U(-sqrt(6/n)/omega0, ...) after.
    n = layer.in_features
    bound = 1.0 / n if first else math.sqrt(6.0 / n) / omega0
    with torch.no_grad():
        layer.weight.uniform_(-bound, bound)
        layer.bias.uniform_(-1.0 / math.sqrt(n), 1.0 / math.sqrt(n))


class DeformationNet(nn.Module):
    """SIREN ``3 -> width -> (n_hidden x width) -> 3`` producing an offset.

    Args:
        latent_dim: size of ``z`` (LeGO: 256 + 64 = 320).
        width: SIREN width (LeGO: 256).
        n_hidden: hidden width->width layers after the first (LeGO: 3).
        omega0: SIREN frequency (LeGO: 30).
        conditioning: ``"film"`` or ``"concat"``.
        film_hidden: hidden width of the FiLM generator MLP (0: one linear layer).
    """

    def __init__(self, latent_dim: int = 320, width: int = 128, n_hidden: int = 3, omega0: float = 30.0,
                 conditioning: str = "film", film_hidden: int = 256, style_jaw: float = 0.0, style_from: int = 0):
        super().__init__()
        if conditioning not in CONDITIONINGS:
            raise ValueError(f"conditioning must be one of {CONDITIONINGS}, got {conditioning!r}")
        self.style_jaw, self.style_from = float(style_jaw), int(style_from)
        if self.style_jaw and (conditioning == "concat" or not 0 < self.style_from < width):
            raise ValueError(f"style_jaw needs a FiLM conditioning and 0 < style_from < width, got {conditioning!r}, "
                             f"style_from {style_from}, width {width}")
        if self.style_jaw:  # set by widen_net from D_S's read-out of the jawOpen latent direction
            self.register_buffer("jaw_field", torch.zeros(self.style_from + 1, 3))
        self.latent_dim, self.width, self.omega0 = int(latent_dim), int(width), float(omega0)
        self.conditioning = conditioning
        in_dim = 3 + (self.latent_dim if conditioning == "concat" else 0)
        self.layers = nn.ModuleList([nn.Linear(in_dim, width)] + [nn.Linear(width, width) for _ in range(n_hidden)])
        for i, layer in enumerate(self.layers):
            _siren_init_(layer, self.omega0, first=(i == 0))
        self.out = nn.Linear(width, 3)
        nn.init.zeros_(self.out.weight)  # identity deformation at init
        nn.init.zeros_(self.out.bias)
        self.film = self.out_hyper = None
        if conditioning == "film_out":
            self.out_hyper = nn.Linear(self.latent_dim, 3 * width + 3)
            with torch.no_grad():  # zero: identity deformation at init, like self.out
                self.out_hyper.weight.zero_()
                self.out_hyper.bias.zero_()
        if conditioning in ("film", "film_out"):
            n_mod = 2 * width * len(self.layers)
            self.film = (nn.Sequential(nn.Linear(self.latent_dim, film_hidden), nn.ReLU(),
                                       nn.Linear(film_hidden, n_mod))
                         if film_hidden > 0 else nn.Linear(self.latent_dim, n_mod))
            last = self.film[-1] if isinstance(self.film, nn.Sequential) else self.film
            with torch.no_grad():  # start near the plain SIREN; z learns to modulate it
                last.weight.mul_(0.1)
                last.bias.zero_()

    def jaw(self, points: torch.Tensor) -> torch.Tensor:
        """``J(x)``: D_S's jawOpen displacement at ``points`` (..., 3) -> (..., 3) (``style_jaw > 0`` only)."""
        k, h = self.style_from, points
        for layer in self.layers:  # the old neurons read no style neuron (widen_net)
            h = torch.sin(self.omega0 * (h @ layer.weight[:k, :h.shape[-1]].T + layer.bias[:k]))
        return h @ self.jaw_field[:k] + self.jaw_field[k]

    def _inputs(self, points: torch.Tensor) -> torch.Tensor | None:
        """The style neurons' input ``x + style_jaw J(x)``, None without a jaw-opened input."""
        return points + self.style_jaw * self.jaw(points) if self.style_jaw else None

    def _first_features(self, points: torch.Tensor) -> torch.Tensor:
        """The first layer's features with FiLM off: float32 (N, width)."""
        layer, xs = self.layers[0], self._inputs(points)
        pre = layer(points)
        if xs is not None:
            k = self.style_from
            pre = torch.cat([pre[..., :k], xs @ layer.weight[k:].T + layer.bias[k:]], -1)
        return torch.sin(self.omega0 * pre)

    def trunk_features(self, points: torch.Tensor) -> torch.Tensor:
        """``h(x)`` float32 (N, width) with FiLM off (gamma = beta = 0): what the output layers read."""
        h = self._first_features(points)
        for layer in self.layers[1:]:
            h = torch.sin(self.omega0 * layer(h))
        return h

    def forward(self, points: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Deform points.

        Args:
            points: float32 (N, 3) shared by the batch, or (B, N, 3); normalised frame.
            z: float32 (B, latent_dim).
        Returns:
            deformed points: float32 (B, N, 3) = points + offset.
        """
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(f"z must have shape (B, {self.latent_dim}), got {tuple(z.shape)}")
        B = z.shape[0]
        xs = None
        if points.ndim == 2:
            if self.style_jaw and points.shape[-1:] == (3,):  # J(x) once for the shared points, not per latent
                xs = self._inputs(points)[None].expand(B, -1, -1)
            points = points[None].expand(B, -1, -1)
        if points.ndim != 3 or points.shape[-1] != 3 or points.shape[0] != B:
            raise ValueError(f"points must have shape (N, 3) or ({B}, N, 3), got {tuple(points.shape)}")
        w = self.omega0
        if self.conditioning == "concat":
            first = self.layers[0]
            # [x; z] @ W^T = x @ Wx^T + z @ Wz^T: the z part once per latent, not per point.
            pre = points @ first.weight[:, :3].T + (z @ first.weight[:, 3:].T + first.bias)[:, None]
            h = torch.sin(w * pre)
            for layer in self.layers[1:]:
                h = torch.sin(w * layer(h))
        else:
            mod = self.film(z).view(B, len(self.layers), 2, self.width)
            h = points
            xs = xs if xs is not None else self._inputs(points)
            for i, layer in enumerate(self.layers):
                # sin(w (1 + gamma) (W h + b) + beta), with the per-latent scale folded into W and b:
                # one batched matmul + one sin per layer (the elementwise passes dominate on CPU).
                scale = w * (1.0 + mod[:, i, 0])                              # (B, width)
                shift = scale * layer.bias + mod[:, i, 1]                     # (B, width)
                weight = layer.weight[None] * scale[:, :, None]               # (B, width, in)
                if i == 0 and xs is not None:  # the style neurons read the jaw-opened template
                    k = self.style_from
                    pre = torch.cat([torch.baddbmm(shift[:, None, :k], h, weight[:, :k].transpose(1, 2)),
                                     torch.baddbmm(shift[:, None, k:], xs, weight[:, k:].transpose(1, 2))], -1)
                else:
                    pre = torch.baddbmm(shift[:, None], h, weight.transpose(1, 2))
                h = torch.sin(pre) if torch.is_grad_enabled() else pre.sin_()  # in place: inference only
        if self.out_hyper is None:
            offset = self.out(h)
        else:
            hw = self.out_hyper(z)
            w_out = self.out.weight[None] + hw[:, :3 * self.width].view(B, 3, self.width)
            b_out = self.out.bias + hw[:, 3 * self.width:]
            offset = torch.baddbmm(b_out[:, None], h, w_out.transpose(1, 2))
        return points + offset
