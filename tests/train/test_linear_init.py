"""The linear-basis initialisation of D_S (mi_lego/train/linear_init.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mi_lego.config import ConfigError, load_config, to_dict
from mi_lego.nets import NetConfig, SurfaceDeformationNet, load_checkpoint, read_checkpoint
from mi_lego.nets.mapping import MappingNet
from mi_lego.train import PretrainConfig, run_pretrain
from mi_lego.train.ds_eval import evaluate, heldout_coefficients, make_template
from mi_lego.train.linear_init import PASS_OFFSET, TWO_SIDED_OFFSET, linear_basis_init, set_pass_through

REPO = Path(__file__).resolve().parents[2]
TINY = REPO / "configs" / "pretrain_tiny.toml"
# the tiny config's sizes, widened just enough for the pass-through (two-sided for M_shape)
LIN_NET = {"z_shape": 100, "z_exp": 53, "shape_hidden": [200], "exp_hidden": [53], "width": 32}


def _net(**ov) -> SurfaceDeformationNet:
    torch.manual_seed(0)
    return SurfaceDeformationNet(NetConfig(**{"conditioning": "film_out", **LIN_NET, **ov}))


@pytest.mark.parametrize("hidden, mode", [([24, 26], "two_sided"), ([24, 16], "offset")])
def test_pass_through_is_exact_and_leaves_other_units_trainable(hidden, mode):
    torch.manual_seed(0)
    m = MappingNet(10, hidden, 12)
    assert set_pass_through(m, 10) == mode
    lo = -0.99 * (TWO_SIDED_OFFSET if mode == "two_sided" else PASS_OFFSET)  # exact above it
    c = (torch.rand(64, 10) * 2 - 1) * (-lo)
    c[0, 0], c[1, :] = lo, 0.0
    z = m(c)
    torch.testing.assert_close(z[:, :10], c, rtol=0, atol=1e-5)
    z[:, 10:].pow(2).sum().backward()  # the spare units still get gradients
    assert m.net[0].weight.grad[2 * 10 if mode == "two_sided" else 10:].abs().sum() > 0
    # d z / d c is the identity, also at c = 0 (the fits start there: a kink at 0 would stall them)
    c0 = torch.zeros(1, 10, requires_grad=True)
    jac = torch.autograd.functional.jacobian(lambda x: m(x)[:, :10], c0).reshape(10, 10)
    torch.testing.assert_close(jac, torch.eye(10), rtol=0, atol=1e-6)
    with pytest.raises(ConfigError, match="at least 10 wide"):
        set_pass_through(MappingNet(10, [8], 12), 10)


def test_untrained_init_is_linear_in_the_coefficients(head_model):
    """steps=0: D(x, c) - x is linear in c and zero at c = 0 (the face model's form)."""
    net = _net()
    linear_basis_init(net, head_model, steps=0)
    x = head_model.neutral[:500]
    g = torch.Generator().manual_seed(3)
    i1, i2 = 0.8 * torch.randn(1, 100, generator=g), 0.8 * torch.randn(1, 100, generator=g)  # within |c| < 6
    e1, e2 = torch.rand(1, 53, generator=g), torch.rand(1, 53, generator=g)
    with torch.no_grad():
        def off(i, e):
            return net(x, i, e) - x
        torch.testing.assert_close(off(torch.zeros(1, 100), torch.zeros(1, 53)), torch.zeros(1, 500, 3),
                                   rtol=0, atol=1e-6)
        torch.testing.assert_close(off(i1 + i2, e1 + e2), off(i1, e1) + off(i2, e2), rtol=0, atol=2e-5)
        torch.testing.assert_close(off(1.5 * i1, 0 * e1), 1.5 * off(i1, 0 * e1), rtol=0, atol=2e-5)


def test_trunk_fit_cuts_the_heldout_error(head_model):
    """A random SIREN trunk with the solved head already beats the zero deformation; 60 fit
    steps halve its error (measured at width 32, 4 faces: 1.09% -> 0.50%, zero deformation 1.42%)."""
    tpl = make_template("original", head_model.neutral, head_model.faces)
    coeffs = heldout_coefficients(head_model, 4, 0, "random")
    errs = {}
    for steps in (0, 60):
        net = _net()
        stats = linear_basis_init(net, head_model, steps=steps, lr=1e-3, points=1024)
        errs[steps] = evaluate(net.eval(), head_model, tpl, *coeffs)
    e0, e1 = errs[0]["err_pct"], errs[60]["err_pct"]
    assert e0 < 0.9 * errs[0]["zero_err_pct"], errs
    assert e1 < 0.6 * e0 and e1 < 0.5 * errs[0]["zero_err_pct"], (e0, e1)
    assert stats["fit_rmse"] < stats["fit_rmse_start"]


def test_bad_configs_are_refused(head_model):
    with pytest.raises(ConfigError, match="film_out"):
        linear_basis_init(_net(conditioning="film"), head_model, steps=0)
    with pytest.raises(ConfigError, match="z_shape >= n_identity"):
        linear_basis_init(_net(z_shape=16), head_model, steps=0)
    with pytest.raises(ConfigError, match="init must be one of"):
        load_config(PretrainConfig, TINY, {"init": "pca"}).validate()


def _same_weights(a: Path, b: Path) -> bool:
    sa, sb = read_checkpoint(a)["state_dict"], read_checkpoint(b)["state_dict"]
    return all(torch.equal(sa[k], sb[k]) for k in sa)


def test_pretrain_with_linear_init_writes_stage_one_and_resumes_bit_for_bit(tmp_path, head_model):
    cfg = load_config(PretrainConfig, TINY, {"init": "linear_basis", "init_steps": 5, "init_points": 512,
                                             "lr": 1e-5, "warmup_steps": 3, "n_eval": 0,
                                             "net": {**LIN_NET, "conditioning": "film_out", "n_hidden": 2,
                                                     "film_hidden": 32}})
    run_pretrain(cfg, tmp_path / "ref", face=head_model)
    for name in ("init.pt", "init.json", "model.pt"):
        assert (tmp_path / "ref" / name).is_file(), name
    init, meta = load_checkpoint(tmp_path / "ref" / "init.pt")
    assert meta["step"] == 0

    def crash(step, loss):
        if step == 3:
            raise RuntimeError("injected crash")

    with pytest.raises(RuntimeError, match="injected"):
        run_pretrain(cfg, tmp_path / "cut", face=head_model, callback=crash)
    assert read_checkpoint(tmp_path / "cut" / "ckpt_last.pt")["step"] == 2
    summary = run_pretrain(cfg, tmp_path / "cut", face=head_model, resume=True)  # no second init
    assert summary["resumed_from_step"] == 2 and summary["init"]["steps"] == 5
    assert _same_weights(tmp_path / "ref" / "model.pt", tmp_path / "cut" / "model.pt")
    assert _same_weights(tmp_path / "ref" / "init.pt", tmp_path / "cut" / "init.pt")


def test_run_killed_during_the_init_resumes_it_bit_for_bit(tmp_path, head_model):
    cfg = load_config(PretrainConfig, TINY, {"init": "linear_basis", "init_steps": 6, "init_points": 512,
                                             "steps": 2, "ckpt_every": 2, "n_eval": 0,
                                             "net": {**LIN_NET, "conditioning": "film_out", "n_hidden": 2,
                                                     "film_hidden": 32}})
    run_pretrain(cfg, tmp_path / "ref", face=head_model)

    def crash(step, loss):
        if step == 3:  # after the init's step-2 checkpoint
            raise RuntimeError("injected crash")

    with pytest.raises(RuntimeError, match="injected"):
        run_pretrain(cfg, tmp_path / "cut", face=head_model, init_callback=crash)
    assert read_checkpoint(tmp_path / "cut" / "init_ckpt.pt")["step"] == 2
    assert not (tmp_path / "cut" / "ckpt_last.pt").exists()
    with pytest.raises(ConfigError, match="init_lr"):
        run_pretrain(load_config(PretrainConfig, None, {**to_dict(cfg), "init_lr": 0.5}), tmp_path / "cut",
                     face=head_model, resume=True)
    run_pretrain(cfg, tmp_path / "cut", face=head_model, resume=True)
    assert not (tmp_path / "cut" / "init_ckpt.pt").exists()  # superseded by ckpt_last.pt
    for name in ("init.pt", "model.pt"):
        assert _same_weights(tmp_path / "ref" / name, tmp_path / "cut" / name), name


def test_shipped_ds_moves_with_every_coefficient_at_the_mean_face(head_model):
    """Fits start at zero coefficients: D_S must have a gradient there for each of them (a
    relu kink at c = 0 in the pass-through once froze every fit at the mean face)."""
    ds, _ = load_checkpoint(REPO / "mi_lego" / "assets" / "ds_ict_head" / "model.pt")
    ident = torch.zeros(1, head_model.n_identity, requires_grad=True)
    expr = torch.zeros(1, head_model.n_expression, requires_grad=True)
    jac = []
    for c in range(3):  # d (sum of one coordinate over the points) / d coefficients
        gi, ge = torch.autograd.grad(ds(head_model.neutral[::7], ident, expr)[..., c].sum(), (ident, expr))
        jac.append(torch.cat([gi, ge], 1).abs())
    assert (torch.cat(jac).amax(0) > 1e-4).all()
