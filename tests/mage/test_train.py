"""train-mage: a few steps with a tiny random D_S; checkpoints, resume, CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from mi_lego.config import ConfigError, load_config
from mi_lego.mage.train import TRAIN_KINDS, TrainMageConfig, run_train_mage, template_variant

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def tiny_cfg(**over):
    return load_config(TrainMageConfig, REPO / "configs" / "mage_tiny.toml", over)


def test_every_template_variant_lies_on_the_neutral_surface(narrow_model):
    from scipy.spatial import cKDTree

    v, f = narrow_model.neutral.numpy(), narrow_model.faces.numpy()
    tree = cKDTree(v)
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    rng = np.random.default_rng(0)
    sizes = {}
    for kind in TRAIN_KINDS:
        tv, tf = template_variant(kind, v, f, rng)
        sizes[kind] = len(tv)
        assert tree.query(tv)[0].max() < 3 * edge, kind  # on (near) the neutral surface
        assert (tf is None) == (kind == "points")
    assert sizes["loop1"] > 3.5 * len(v) and sizes["simplify"] < 0.55 * len(v) and sizes["mask"] < len(v)


def test_train_resume_and_outputs(tmp_path, narrow_model, ds_tiny):
    cfg = tiny_cfg()
    full = run_train_mage(cfg, tmp_path / "full", face=narrow_model)
    assert np.isfinite(full["final_loss"]) and set(full["val"]) >= {"all"}
    assert full["val"]["all"]["err_pct"] > 0 and not full["has_mapping"]  # no D_S given: coefficients only
    for name in ("model.pt", "ckpt_last.pt", "config.resolved.toml", "log.jsonl", "metrics.json"):
        assert (tmp_path / "full" / name).is_file(), name
    assert len((tmp_path / "full" / "log.jsonl").read_text().splitlines()) == 3

    class Crash(Exception):
        pass

    def crash(step, loss):
        if step == 2:
            raise Crash

    with pytest.raises(Crash):
        run_train_mage(tiny_cfg(), tmp_path / "part", face=narrow_model, callback=crash)
    resumed = run_train_mage(tiny_cfg(), tmp_path / "part", resume=True, face=narrow_model)
    assert resumed["resumed_from_step"] == 2
    assert resumed["final_loss"] == pytest.approx(full["final_loss"], rel=1e-5)

    from mi_lego.mage import load_mage

    a, b = load_mage(tmp_path / "full" / "model.pt"), load_mage(tmp_path / "part" / "model.pt")
    for (n, p), (_, q) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.allclose(p, q, atol=1e-6), n
    with pytest.raises(ConfigError, match="lr"):
        run_train_mage(tiny_cfg(lr=0.5), tmp_path / "part", resume=True, face=narrow_model)


def test_config_errors():
    with pytest.raises(ConfigError, match="D_S checkpoint"):
        TrainMageConfig(target="latent").validate()
    with pytest.raises(ConfigError, match="kinds"):
        TrainMageConfig(base="x", kinds=("cubes",)).validate()
    cfg = load_config(TrainMageConfig, REPO / "configs" / "mage.toml")
    assert cfg.mage.width == 256 and cfg.mage.k_eig == 128 and cfg.mage.id_blocks == 2 and cfg.mage.exp_blocks == 4


def test_cli_train_and_encode(tmp_path, narrow_model, ds_tiny, small_mesh, capsys):
    from mi_lego.cli import main
    from mi_lego.mage import load_mage
    from mi_lego.mesh import save_mesh
    from mi_lego.nets import save_checkpoint

    base = save_checkpoint(tmp_path / "ds.pt", ds_tiny)
    rc = main(["train-mage", "--base", str(base), "--out", str(tmp_path / "run"), "--config",
               str(REPO / "configs" / "mage_tiny.toml"), "--steps", "1", "--set", "n_val=0", "--set", "pool_size=2"])
    assert rc == 0 and load_mage(tmp_path / "run" / "model.pt").config.has_mapping
    # the paper's variant: latents regressed directly through D_S
    rc = main(["train-mage", "--base", str(base), "--out", str(tmp_path / "run_latent"), "--config",
               str(REPO / "configs" / "mage_tiny.toml"), "--steps", "1", "--set", "n_val=1", "--set", "pool_size=2",
               "--set", 'target="latent"'])
    assert rc == 0 and load_mage(tmp_path / "run_latent" / "model.pt").config.output == "latent"
    mesh = tmp_path / "face.obj"
    save_mesh(mesh, small_mesh[0] * 23.7, small_mesh[1])
    rc = main(["encode", str(mesh), "--model", str(tmp_path / "run" / "model.pt"), "--out", str(tmp_path / "z.npy"),
               "--cache-dir", str(tmp_path / "ops")])
    out = capsys.readouterr().out
    assert rc == 0 and "latent (1, 320)" in out and "cm (ICT OBJ)" in out
    z = np.load(tmp_path / "z.npy")
    assert z.shape == (1, 320) and np.isfinite(z).all()
    rc = main(["encode", str(mesh), "--model", str(tmp_path / "run" / "model.pt"), "--out", str(tmp_path / "z.json"),
               "--cache-dir", str(tmp_path / "ops"), "--quiet"])
    assert rc == 0 and np.allclose(json.loads((tmp_path / "z.json").read_text())["latent"], z[0], atol=1e-6)
    assert main(["encode", str(mesh), "--model", str(tmp_path / "missing.pt")]) == 2
    # the latent target without --base: a one-line error, nothing trained
    assert main(["train-mage", "--out", str(tmp_path / "x"), "--set", 'target="latent"']) == 2


def test_linear_readout_is_fitted_in_closed_form_then_frozen(tmp_path, narrow_model):
    """mage.linear_readout: the ridge readout on the anchor-pooled signed distance alone
    beats the mean predictor on its held-out share, the training steps leave it untouched
    (frozen), and a run killed before its first checkpoint resumes with the same fit."""
    cfg = tiny_cfg(steps=2, n_readout=60, n_val=2, **{"mage.linear_readout": True, "mage.pooling": "anchors",
                                                       "mage.n_anchors": 24, "mage.grid_channels": 4})
    summary = run_train_mage(cfg, tmp_path / "run", face=narrow_model)
    rep = summary["linear_readout"]
    assert rep["n"] == 60 and rep["holdout"] == 12
    best = rep["holdout_err_pct"][rep["lambda"]]
    assert best < 0.9 * rep["mean_predictor_err_pct"], rep  # 48 samples of a 153-output problem
    assert json.loads((tmp_path / "run" / "readout.json").read_text())["lambda"] == rep["lambda"]

    from mi_lego.mage import load_mage
    from mi_lego.mage.train import fit_linear_readout

    m = load_mage(tmp_path / "run" / "model.pt")
    assert not any(p.requires_grad for p in m.readout.parameters())

    class Crash(Exception):
        pass

    def crash(step, loss):
        raise Crash

    with pytest.raises(Crash):  # killed at step 1: the step-0 checkpoint already holds the fit
        run_train_mage(dataclasses.replace(cfg, ckpt_every=10), tmp_path / "part", face=narrow_model, callback=crash)
    resumed = run_train_mage(cfg, tmp_path / "part", resume=True, face=narrow_model)
    assert resumed["resumed_from_step"] == 0
    assert resumed["final_loss"] == pytest.approx(summary["final_loss"], rel=1e-5)
    assert resumed["linear_readout"]["lambda"] == rep["lambda"]
    assert torch.equal(load_mage(tmp_path / "part" / "model.pt").readout.weight, m.readout.weight)

    from mi_lego.mage.model import MAGE, MageConfig

    with pytest.raises(ConfigError, match="linear_readout"):
        fit_linear_readout(MAGE(MageConfig(output="coefficients")), cfg, narrow_model)
