"""DiffusionNet layers: diffusion, gradient features, pooling."""

from __future__ import annotations

import numpy as np
import torch

from mi_lego.mage import operators as O
from mi_lego.mage.diffusion_net import DiffusionNet, LearnedTimeDiffusion, SpatialGradientFeatures


def _sphere_ops(subdiv=3, k=16):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdiv)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    return v, f, O.compute_operators(v, f, k_eig=k)


def test_diffusion_matches_heat_kernel_decay():
    v, f, ops = _sphere_ops()
    t_ops = ops.to_torch()
    layer = LearnedTimeDiffusion(3)
    with torch.no_grad():
        layer.diffusion_time.copy_(torch.tensor([0.0, 0.1, 0.5]))
    # x, y, z are l = 1 spherical harmonics (eigenvalue 2): exp(-2 t) decay; a constant stays
    x = torch.tensor(np.stack([np.ones(len(v)), v[:, 0], v[:, 2]], 1), dtype=torch.float32)
    out = layer(x, t_ops.evals, t_ops.evecs, t_ops.mass).detach()
    np.testing.assert_allclose(out[:, 0].numpy(), 1.0, atol=1e-4)
    np.testing.assert_allclose(out[:, 1].numpy(), np.exp(-2 * 0.1) * v[:, 0], atol=2e-3)
    np.testing.assert_allclose(out[:, 2].numpy(), np.exp(-2 * 0.5) * v[:, 2], atol=2e-3)
    with torch.no_grad():  # negative times are clamped, never amplify
        layer.diffusion_time.fill_(-5.0)
    assert torch.allclose(layer(x, t_ops.evals, t_ops.evecs, t_ops.mass), x, atol=3e-3)  # = truncated basis


def test_gradient_features_do_not_depend_on_the_tangent_frame():
    torch.manual_seed(0)
    gf = SpatialGradientFeatures(8)
    gx, gy = torch.randn(50, 8), torch.randn(50, 8)
    theta = torch.rand(50, 1) * 6.28  # rotate every vertex's frame by its own angle
    rx, ry = torch.cos(theta) * gx - torch.sin(theta) * gy, torch.sin(theta) * gx + torch.cos(theta) * gy
    assert torch.allclose(gf(gx, gy), gf(rx, ry), atol=1e-5)


def test_global_mean_is_discretisation_robust_and_shapes():
    torch.manual_seed(0)
    net = DiffusionNet(3, 5, width=16, n_blocks=2, outputs_at="global_mean")
    outs = []
    for subdiv in (3, 4):
        v, f, ops = _sphere_ops(subdiv, k=12)
        x = torch.tensor(v, dtype=torch.float32)
        outs.append(net(x, ops.to_torch()))
    assert outs[0].shape == (5,)
    scale = outs[0].abs().max()
    assert (outs[0] - outs[1]).abs().max() < 0.05 * scale  # same sphere, 642 vs 2562 vertices
    per_vertex = DiffusionNet(3, 5, width=16, n_blocks=1, outputs_at="vertices")
    assert per_vertex(x, ops.to_torch()).shape == (len(v), 5)


def test_backward_reaches_every_parameter():
    v, f, ops = _sphere_ops(2, k=8)
    net = DiffusionNet(6, 4, width=8, n_blocks=2)
    with torch.no_grad():
        for b in net.blocks:
            b.diffusion.diffusion_time.fill_(0.01)
    x = torch.tensor(np.concatenate([v, v], 1), dtype=torch.float32)
    net(x, ops.to_torch()).sum().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
