"""Losses: zero for identical inputs, correct gradients, documented reductions."""

import pytest
import torch

from mi_lego.lego import losses as L


def _emb(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def _mesh():
    v = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.3]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    return v, f


def test_zero_for_identical_inputs():
    e = _emb(2, 10, 8)
    e1 = e[:1]
    assert L.l_clip(e1, e1[0]) == 0
    assert L.l_in(e, e1[0], e, e1[0]) == 0
    assert L.l_across(e1[0], e1[0], e, e) == 0
    v, f = _mesh()
    assert L.l_vert(v[None], v) == 0
    assert L.l_style(v[None], v, f).abs() < 1e-12


def test_values_and_reductions():
    a, b = _emb(3, 10, 4, seed=1), _emb(10, 4, seed=2)
    assert torch.allclose(L.l_clip(a, b), (a - b).pow(2).sum((1, 2)).mean())
    p, t = _emb(2, 5, 3, seed=3), _emb(5, 3, seed=4)
    assert torch.allclose(L.l_vert(p, t), (p - t).pow(2).mean())
    # the reference (l2) L_in and L_across are the same polynomial; the cosine forms differ
    es, et, ess, ets = _emb(10, 4, seed=5), _emb(10, 4, seed=6), _emb(2, 10, 4, seed=7), _emb(2, 10, 4, seed=8)
    assert torch.allclose(L.l_in(ess, es, ets, et), L.l_across(et, es, ets, ess))
    assert not torch.allclose(L.l_in(ess, es, ets, et, "direction"), L.l_across(et, es, ets, ess, "direction"))
    # a partly bent face costs in (0, 2); turning every face by 90 degrees costs 1 per face
    v, f = _mesh()
    flip = v.clone()
    flip[3, 2] = 0.0
    n = L.l_style(flip[None], v, f)
    assert 0 < n < 2
    rot = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)  # 90 degrees about x
    assert torch.allclose(L.l_style((flip @ rot.T)[None], flip, f), torch.tensor(2.0, dtype=torch.float64))


def test_gradients():
    es, et = _emb(3, 2, seed=9), _emb(3, 2, seed=10)
    ess = _emb(2, 3, 2, seed=11).requires_grad_(True)
    ets = _emb(2, 3, 2, seed=12).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: L.l_in(a, es, b, et), (ess, ets))
    assert torch.autograd.gradcheck(lambda a, b: L.l_across(et, es, b, a, "direction"), (ess, ets))
    v, f = _mesh()
    w = (v + 0.1 * _emb(4, 3, seed=13)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: L.l_style(x[None], v, f), (w,))
    p = _emb(4, 3, seed=14).requires_grad_(True)
    L.l_vert(p, v).backward()
    assert torch.allclose(p.grad, 2 * (p - v) / p.numel())


def test_style_latent_and_total():
    zs, zr = _emb(2, 6, seed=15), _emb(1, 6, seed=16)
    z = L.style_latent(zs, zr, 4)
    assert torch.equal(z[:, :4], zs[:, :4]) and torch.equal(z[:, 4:], zr[:, 4:].expand(2, -1))
    assert torch.equal(L.style_latent(zs, zr, 4, "direct"), zs)
    with pytest.raises(ValueError):
        L.style_latent(zs, zr, 4, "other")
    t = L.total({"vert": torch.tensor(1.0), "style": torch.tensor(10.0)})
    assert float(t) == pytest.approx(80 + 0.04)
