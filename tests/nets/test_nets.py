"""Shapes, identity at init, gradient flow and checkpoints of D_S."""

from __future__ import annotations

import pytest
import torch

from mi_lego.nets import (CheckpointError, DeformationNet, MappingNet, NetConfig, SurfaceDeformationNet,
                          load_checkpoint, read_checkpoint, save_checkpoint)

SMALL = dict(shape_hidden=[32], exp_hidden=[16], z_shape=24, z_exp=8, width=32, n_hidden=2, film_hidden=16)


def _net(**kw) -> SurfaceDeformationNet:
    torch.manual_seed(0)
    return SurfaceDeformationNet(NetConfig(**{**SMALL, **kw}))


def test_mapping_shapes_and_lego_sizes():
    m = MappingNet(100, [512, 256], 256)
    assert m(torch.zeros(5, 100)).shape == (5, 256)
    dims = [(l.in_features, l.out_features) for l in m.net if isinstance(l, torch.nn.Linear)]
    assert dims == [(100, 512), (512, 256), (256, 256)]
    with pytest.raises(ValueError, match=r"\(B, 100\)"):
        m(torch.zeros(5, 99))


@pytest.mark.parametrize("conditioning", ["film", "concat", "film_out"])
def test_shapes_any_point_count(conditioning):
    net = _net(conditioning=conditioning)
    ident, expr = torch.randn(3, 100), torch.rand(3, 53)
    for n in (1, 7, 500):
        assert net(torch.randn(n, 3), ident, expr).shape == (3, n, 3)
    z = net.latent(ident, expr)
    assert z.shape == (3, net.latent_dim) == (3, 32)
    assert net.deform_points(torch.randn(3, 11, 3), z).shape == (3, 11, 3)  # per-sample points


def test_flame_sizes_by_config_only():
    net = _net(n_identity=300, n_expression=100)
    assert net(torch.randn(4, 3), torch.randn(2, 300), torch.rand(2, 100)).shape == (2, 4, 3)


@pytest.mark.parametrize("conditioning", ["film", "concat", "film_out"])
def test_zero_init_is_identity(conditioning):
    net = _net(conditioning=conditioning)
    pts = torch.randn(200, 3) * 0.5
    out = net(pts, torch.randn(4, 100) * 3, torch.rand(4, 53))
    assert torch.equal(out, pts[None].expand(4, -1, -1))


@pytest.mark.parametrize("conditioning", ["film", "concat", "film_out"])
def test_gradient_reaches_both_mapping_networks(conditioning):
    net = _net(conditioning=conditioning)
    # Zero-init output means zero gradient upstream at step 0; one plain step makes it non-zero.
    torch.nn.init.normal_(net.deform.out.weight, std=1e-2)
    if net.deform.out_hyper is not None:
        torch.nn.init.normal_(net.deform.out_hyper.weight, std=1e-2)
    pts, ident, expr = torch.randn(64, 3), torch.randn(2, 100), torch.rand(2, 53)
    net(pts, ident, expr).square().mean().backward()
    for name, sub in (("shape_map", net.shape_map), ("exp_map", net.exp_map), ("deform", net.deform)):
        g = sum(float(p.grad.abs().sum()) for p in sub.parameters())
        assert g > 0, f"no gradient reaches {name}"


def test_deformation_net_rejects_bad_shapes():
    d = DeformationNet(latent_dim=8, width=16, n_hidden=1)
    with pytest.raises(ValueError, match="z must have shape"):
        d(torch.zeros(5, 3), torch.zeros(2, 7))
    with pytest.raises(ValueError, match="points must have shape"):
        d(torch.zeros(3, 5, 3), torch.zeros(2, 8))
    with pytest.raises(ValueError, match="conditioning"):
        DeformationNet(conditioning="hyper")


def test_checkpoint_roundtrip(tmp_path):
    net = _net()
    torch.nn.init.normal_(net.deform.out.weight, std=1e-2)  # make the output depend on the weights
    p = save_checkpoint(tmp_path / "d.pt", net, step=7, meta={"note": "x"},
                        resume={"optimizer": torch.optim.Adam(net.parameters()).state_dict()})
    assert sorted(x.name for x in tmp_path.iterdir()) == ["d.pt"]  # no temp file left behind
    loaded, meta = load_checkpoint(p)
    assert isinstance(loaded, SurfaceDeformationNet) and not loaded.training
    assert meta["step"] == 7 and meta["meta"] == {"note": "x"} and meta["network"] == "SurfaceDeformationNet"
    assert meta["config"]["width"] == 32 and "torch" in meta["versions"]
    pts, ident, expr = torch.randn(9, 3), torch.randn(2, 100), torch.rand(2, 53)
    with torch.no_grad():
        assert torch.equal(loaded(pts, ident, expr), net(pts, ident, expr))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a mi-lego checkpoint"):
        read_checkpoint(bad)
    torch.save({"a": 1}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a mi-lego checkpoint .no .mi-lego-checkpoint. format"):
        read_checkpoint(tmp_path / "foreign.pt")


@pytest.mark.parametrize("conditioning", ["film", "film_out"])
def test_film_matches_plain_formula(conditioning):
    """The folded fast path equals sin(w (1 + gamma) (W h + b) + beta) written out plainly."""
    net = _net(conditioning=conditioning)
    d = net.deform
    for p in d.parameters():  # non-trivial weights everywhere, also in the zero-initialised layers
        torch.nn.init.normal_(p, std=0.05)
    pts, z = torch.randn(50, 3) * 0.5, torch.randn(3, d.latent_dim)
    mod = d.film(z).view(3, len(d.layers), 2, d.width)
    h = pts[None].expand(3, -1, -1)
    for i, layer in enumerate(d.layers):
        h = torch.sin(d.omega0 * (1 + mod[:, i, 0, None]) * layer(h) + mod[:, i, 1, None])
    off = d.out(h)
    if d.out_hyper is not None:
        hw = d.out_hyper(z)
        off = off + torch.einsum("bnw,bkw->bnk", h, hw[:, :3 * d.width].view(3, 3, d.width)) + hw[:, None, 3 * d.width:]
    torch.testing.assert_close(d(pts, z), pts + off, rtol=1e-3, atol=1e-4)  # omega0 = 30 amplifies rounding
