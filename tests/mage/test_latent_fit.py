"""The optimisation fallback: Chamfer fit of coefficients through D_S."""

from __future__ import annotations

import torch

from mi_lego.mage.latent_fit import fit_latent


def test_fit_reduces_the_chamfer_error(ds_tiny, small_mesh):
    tpl = torch.from_numpy(small_mesh[0])
    g = torch.Generator().manual_seed(0)
    ident = torch.randn(1, 100, generator=g) * 2
    with torch.no_grad():
        target = ds_tiny.deform_points(tpl, ds_tiny.latent(ident, torch.zeros(1, 53)))[0]
        start = ds_tiny.deform_points(tpl, ds_tiny.latent(torch.zeros(1, 100), torch.zeros(1, 53)))[0]
    z, info = fit_latent(target.numpy(), ds_tiny, tpl, steps=40, lr=0.1, n_points=400)
    with torch.no_grad():
        fitted = ds_tiny.deform_points(tpl, z)[0]
    assert z.shape == (1, 320) and info["wall_s"] > 0
    assert (fitted - target).norm(dim=1).mean() < 0.5 * (start - target).norm(dim=1).mean()
