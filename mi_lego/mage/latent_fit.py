"""The optimisation fallback (``--encode fit``): latent by fitting D_S's surface to the target.

Optimises face-model coefficients ``(identity, expression)``, mapped to ``[z_s; z_e]`` by
D_S's mapping networks, so that D_S's deformed template matches the target surface in the
Chamfer sense (no correspondence needed, so any topology or a point cloud works):

``loss = mean_t min_r |t - r|^2 (+ mean_r min_t |r - t|^2 unless partial)
        + reg_id * mean(identity^2) + reg_exp * mean(expression^2)``

``t`` target points (normalised frame, after MAGE's alignment if an aligner is given),
``r`` D_S's deformed template points. Adam; the nearest-neighbour pairs are recomputed
every step (cdist on a few thousand points).
"""

from __future__ import annotations

import time

import numpy as np
import torch


def fit_latent(target: np.ndarray, base, template_points: torch.Tensor, steps: int = 150, lr: float = 0.05,
               n_points: int = 2500, partial: bool = False, reg_id: float = 1e-5, reg_exp: float = 1e-5,
               seed: int = 0) -> tuple[torch.Tensor, dict]:
    """Fit a latent to target points.

    Args:
        target: float (N, 3) target surface samples (or cloud), normalised frame.
        base: D_S (``latent``, ``deform_points``, ``config.n_identity / n_expression``).
        template_points: float32 (V, 3) D_S template (query) points.
        steps, lr: Adam iterations and step size on the coefficients.
        n_points: template / target points per step (random subsets, seeded).
        partial: the target covers only part of the template (a mask): one-sided Chamfer.
    Returns:
        ``z float32 (1, latent_dim)`` and ``{"wall_s", "loss", "identity", "expression"}``.
    """
    g = torch.Generator().manual_seed(seed)
    tgt = torch.as_tensor(np.asarray(target), dtype=torch.float32)
    tpl = torch.as_tensor(template_points, dtype=torch.float32)
    ident = torch.zeros(1, base.config.n_identity, requires_grad=True)
    expr = torch.zeros(1, base.config.n_expression, requires_grad=True)
    opt = torch.optim.Adam([ident, expr], lr=lr)
    t0 = time.perf_counter()
    loss = torch.tensor(float("nan"))
    for it in range(steps):
        ti = torch.randperm(len(tgt), generator=g)[:n_points]
        pi = torch.randperm(len(tpl), generator=g)[:n_points]
        rec = base.deform_points(tpl[pi], base.latent(ident, expr.clamp(0, 1)))[0]
        d = torch.cdist(tgt[ti], rec) ** 2
        loss = d.min(1).values.mean() + (0 if partial else d.min(0).values.mean())
        loss = loss + reg_id * ident.pow(2).mean() + reg_exp * expr.pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        z = base.latent(ident, expr.clamp(0, 1))
    return z, {"wall_s": time.perf_counter() - t0, "loss": float(loss.detach()), "identity": ident.detach(),
               "expression": expr.detach().clamp(0, 1)}
