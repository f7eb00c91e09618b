"""L_transfer (mi_lego.lego.losses.TransferLoss): Deformation Transfer of the exemplar onto sampled faces."""

import json

import numpy as np
import pytest
import torch

from mi_lego.lego import losses as L


def _grid(n=7, seed=0, scale=1.0):
    """An n x n grid surface (V = n^2, F = 2 (n-1)^2) with small random bumps: float64 (V, 3), (F, 3)."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    verts = np.stack([scale * u.ravel(), v.ravel(), 0.1 * rng.standard_normal(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return torch.from_numpy(verts), torch.from_numpy(faces)


def _pair():
    """M_S and M_T: the middle of the grid scaled by 1.3 in x and lifted, the border unchanged."""
    ms, faces = _grid(seed=0)
    r = ms[:, :2].abs().max(1).values
    w = (1 - r / 0.7).clamp(0, 1)  # 0 beyond 0.7: those vertices stay exactly where they are
    mt = ms.clone()
    mt[:, 0] = ms[:, 0] * (1 + 0.3 * w)
    mt[:, 2] = ms[:, 2] + 0.2 * w
    return ms, mt, faces


@pytest.mark.parametrize("kind", ["energy", "solve", "offset"])
def test_zero_on_the_exemplar_itself(kind):
    ms, mt, faces = _pair()
    tl = L.TransferLoss(ms, mt, faces, kind, mu=0.1)
    assert float(tl(mt[None], ms[None])) < 1e-10
    assert 0 < int(tl.unmoved.sum()) < len(ms)


def test_zero_at_the_transferred_face_and_energy_stationary_there():
    ms, mt, faces = _pair()
    base = _grid(seed=1, scale=1.2)[0][None].repeat(2, 1, 1)   # "another identity", a batch of 2
    base[1, :, 1] *= 0.8
    for mu, anchor in ((0.1, 0.0), (0.0, 10.0), (1.0, 1.0)):
        solve = L.TransferLoss(ms, mt, faces, "solve", mu=mu, anchor=anchor)
        energy = L.TransferLoss(ms, mt, faces, "energy", mu=mu, anchor=anchor)
        star = solve.solve(base)
        assert float(solve(star, base)) < 1e-14          # the loss is 0 at the deformation-transferred face
        x = star.clone().requires_grad_(True)
        energy(x, base).backward()
        x0 = base.clone().requires_grad_(True)
        energy(x0, base).backward()
        assert float(x.grad.norm()) < 1e-6 * float(x0.grad.norm())   # the energy's minimiser is the solve
        assert float(energy(star, base)) < float(energy(base, base))


@pytest.mark.parametrize("kind", ["energy", "solve", "offset"])
def test_gradient_points_toward_the_transferred_face(kind):
    ms, mt, faces = _pair()
    base = _grid(seed=2, scale=0.9)[0][None]
    tl = L.TransferLoss(ms, mt, faces, kind, mu=0.1)
    target = base + tl.offset.double() if kind == "offset" else L.TransferLoss(ms, mt, faces, "solve", mu=0.1).solve(base)
    x = base.clone().requires_grad_(True)              # D_T = D_S: the style is missing
    loss = tl(x, base)
    loss.backward()
    step = -x.grad
    assert float((step * (target - base)).sum()) > 0      # descent moves toward the styled face
    with torch.no_grad():
        lr = 1e-3 / float(step.abs().max())
        assert float(tl(x + lr * step, base)) < float(loss)


def test_bad_settings_are_errors():
    ms, mt, faces = _pair()
    with pytest.raises(ValueError, match="kind"):
        L.TransferLoss(ms, mt, faces, "dt")
    with pytest.raises(ValueError, match="null space"):
        L.TransferLoss(ms, mt, faces, "energy", mu=0.0, anchor=0.0)
    tl = L.TransferLoss(ms, mt, faces)
    with pytest.raises(ValueError, match="must both be"):
        tl(mt[None, :5], ms[None, :5])


def test_finetune_config_validates_the_transfer_fields():
    from mi_lego.config import ConfigError
    from mi_lego.lego.finetune import FinetuneConfig

    FinetuneConfig().validate()                         # off by default
    assert FinetuneConfig().w_transfer == 0 and not FinetuneConfig().skip_renders
    with pytest.raises(ConfigError, match="transfer_loss"):
        FinetuneConfig(transfer_loss="both").validate()
    with pytest.raises(ConfigError, match="skip_renders"):
        FinetuneConfig(skip_renders=True).validate()     # the image terms are on by default
    with pytest.raises(ConfigError, match="null space"):
        FinetuneConfig(w_transfer=1.0, transfer_mu=0.0).validate()


@pytest.mark.parametrize("kind", ["energy", "solve"])
def test_tiny_geometric_finetune_runs(face, exemplar, tmp_path, make_ds, kind):
    from mi_lego.lego.finetune import FinetuneConfig, finetune

    torch.set_num_threads(1)
    cfg = FinetuneConfig(iterations=3, batch_size=2, lr=1e-4, ckpt_every=1, sheet_every=0, sheet_res=24,
                         progress=False, skip_renders=True, w_clip=0.0, w_in=0.0, w_across=0.0, w_style=0.0,
                         style_loss="none", w_transfer=1000.0 if kind == "energy" else 20000.0, transfer_loss=kind)
    m = finetune(cfg, tmp_path, ds=make_ds(), model=face, exemplar=exemplar)
    rows = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2]
    assert {"vert", "transfer"} <= set(rows[0]) and not {"clip", "in", "across"} & set(rows[0])
    assert all(np.isfinite(r["transfer"]) and r["transfer"] > 0 for r in rows)
    assert m["encoder_weights"] is None and (tmp_path / "D_T.pt").is_file()


def _linear_ds(make_ds, seed=0):
    """A tiny D_S that is linear in z, like the shipped one: FiLM off, a random output hypernetwork."""
    ds = make_ds(seed)
    with torch.no_grad():
        ds.deform.film[-1].weight.zero_()
        ds.deform.film[-1].bias.zero_()
        g = torch.Generator().manual_seed(seed)
        ds.deform.out_hyper.weight.copy_(0.02 * torch.randn(ds.deform.out_hyper.weight.shape, generator=g))
    return ds


def test_widen_net_keeps_the_outputs(make_ds):
    from mi_lego.lego.finetune import widen_net

    ds = _linear_ds(make_ds)
    with torch.no_grad():
        ds.deform.film[-1].weight.normal_(0, 0.01)       # FiLM on: its rows must be carried over too
    dt = widen_net(ds, 5).eval()
    assert dt.deform.width == ds.deform.width + 5
    pts = torch.rand(50, 3) - 0.5
    ident, expr = torch.randn(3, 100), torch.rand(3, 53)
    with torch.no_grad():
        assert torch.allclose(dt(pts, ident, expr), ds(pts, ident, expr), atol=1e-6)


def test_jaw_opened_style_neurons_read_ds_jaw_field_and_keep_the_outputs(make_ds, tmp_path):
    """style_jaw: the new neurons read x + k J(x), J D_S's displacement along the jaw latent; at
    widening the outputs are D_S's, after an update only the style neurons change them, and the
    checkpoint round-trips the jaw field."""
    from mi_lego.lego.finetune import widen_net
    from mi_lego.nets import load_checkpoint, save_checkpoint

    ds = _linear_ds(make_ds).eval()
    dz = torch.randn(ds.latent_dim, generator=torch.Generator().manual_seed(3))
    dt = widen_net(ds, 6, style_jaw=0.3, jaw_latent=dz).eval()
    pts = torch.rand(40, 3) - 0.5
    ident, expr = torch.randn(2, 100), torch.rand(2, 53)
    z0 = ds.latent(ident, expr)
    with torch.no_grad():
        jaw_ref = ds.deform_points(pts, z0[:1] + dz[None]) - ds.deform_points(pts, z0[:1])
        assert torch.allclose(dt.deform.jaw(pts), jaw_ref[0], atol=1e-5)
        assert torch.allclose(dt(pts, ident, expr), ds(pts, ident, expr), atol=1e-6)
        k = ds.deform.width
        plain = widen_net(ds, 6, style_jaw=0.0).eval()
        for net in (dt, plain):   # the same read-out of the style neurons
            net.deform.out.weight[:, k:] = 0.1
        # the jaw-opened input changes the style neurons' features, not the old ones
        h_j, h_p = dt.deform.trunk_features(pts), plain.deform.trunk_features(pts)
        assert torch.allclose(h_j[:, :k], h_p[:, :k], atol=1e-6)
        assert float((h_j[:, k:] - h_p[:, k:]).abs().max()) > 1e-3
        xs = pts + 0.3 * dt.deform.jaw(pts)
        first = dt.deform.layers[0]   # the style neurons' first layer reads the jaw-opened points
        assert torch.allclose(dt.deform._first_features(pts)[:, k:],
                              torch.sin(dt.deform.omega0 * (xs @ first.weight[k:].T + first.bias[k:])), atol=1e-5)
        assert not torch.allclose(dt(pts, ident, expr), ds(pts, ident, expr), atol=1e-4)
    save_checkpoint(tmp_path / "dt.pt", dt)
    back = load_checkpoint(tmp_path / "dt.pt")[0].eval()
    with torch.no_grad():
        assert torch.equal(back(pts, ident, expr), dt(pts, ident, expr))
    with pytest.raises(Exception, match="jawOpen latent direction"):
        widen_net(ds, 6, style_jaw=0.3)


def test_linear_transfer_is_the_exact_expectation_of_the_offset_error(make_ds):
    from mi_lego.lego.finetune import widen_net

    ds = _linear_ds(make_ds)
    ms, mt, faces = _pair()
    pts = ms.float()
    ms_f = (pts + 0.01 * torch.randn(pts.shape, generator=torch.Generator().manual_seed(1)))
    mt_f = ms_f + (mt - ms).float()
    z = ds.latent(torch.randn(400, 100) * 0.8, (torch.rand(400, 53) < 0.15).float() * torch.rand(400, 53)).detach()
    lin = L.LinearTransfer(ds, pts, ms_f, mt_f, z)
    for dt in (widen_net(ds, 4), widen_net(ds, 0)):
        with torch.no_grad():
            dt.deform.layers[0].weight.add_(0.05 * torch.randn(dt.deform.layers[0].weight.shape))  # a changed trunk
        lin.write(dt.deform)
        with torch.no_grad():
            err = dt.deform_points(pts, z) - ds.deform_points(pts, z) - (mt_f - ms_f)
        mc = float(err.double().pow(2).sum(-1).mean())
        assert abs(float(lin(dt.deform).detach()) - mc) < 1e-4 * mc + 1e-12
    with pytest.raises(ValueError, match="linear in z"):
        L.LinearTransfer(make_ds(0), pts, ms_f, mt_f, z)    # FiLM on


def test_tiny_linear_finetune_runs_and_keeps_expressions(face, exemplar, tmp_path, make_ds):
    from mi_lego.lego.finetune import FinetuneConfig, finetune

    torch.set_num_threads(1)
    ds = _linear_ds(make_ds)
    cfg = FinetuneConfig(iterations=3, lr=1e-3, ckpt_every=0, sheet_every=0, sheet_res=24, progress=False,
                         skip_renders=True, w_clip=0.0, w_in=0.0, w_across=0.0, w_style=0.0, style_loss="none",
                         w_vert=0.0, w_transfer=1.0, transfer_loss="linear", transfer_samples=500,
                         extra_width=4, extra_only=True)
    finetune(cfg, tmp_path, ds=ds, model=face, exemplar=exemplar)
    rows = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert rows[-1]["transfer"] < rows[0]["transfer"]
    from mi_lego.nets import load_checkpoint

    dt = load_checkpoint(tmp_path / "D_T.pt")[0]
    pts = face.neutral[:200]
    ident = torch.randn(2, 100)
    expr = torch.zeros(2, 53)
    expr[1, 0] = 1.0
    with torch.no_grad():
        d = dt(pts, ident, expr) - ds(pts, ident, expr)
    assert torch.allclose(d[0], d[1], atol=1e-5)        # one style field for every identity and expression
    assert float(d.abs().max()) > 0
