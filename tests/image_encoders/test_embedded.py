"""The embedded encoder: interface, loading, training loop (tiny), validation checks."""

import json
import math

import pytest
import torch

from mi_lego.image_encoders import EncoderError, get_encoder
from mi_lego.image_encoders.embedded import EmbeddedEncoder, RenderEncoderNet
from mi_lego.image_encoders.training import (EncoderTrainConfig, OffsetBasis, encoder_loss, sample_faces,
                                      train_render_encoder)

TINY = dict(steps=3, faces_per_step=2, basis_faces=40, n_basis=8, checkpoint_every=2, res=32, spp=1,
            torch_threads=1, drjit_threads=1, arch={"dim": 8, "widths": [8, 8], "size": 32})


def test_net_shapes_any_resolution():
    net = RenderEncoderNet(dim=16, widths=(8, 16), size=32)
    assert net(torch.rand(3, 3, 50, 70)).shape == (3, 16)
    grid = RenderEncoderNet(dim=16, widths=(8, 16), size=32, pool=4)  # 8 x 8 trunk output read from 4 x 4 cells
    assert grid.head.in_features == 16 * 16 and grid(torch.rand(2, 3, 40, 40)).shape == (2, 16)


def test_shipped_encoder_records_its_weights_fingerprint():
    import hashlib

    from mi_lego.image_encoders.embedded import ASSET_DIR

    enc = EmbeddedEncoder.load()
    assert enc.fingerprint == hashlib.sha256((ASSET_DIR / "encoder.pt").read_bytes()).hexdigest()[:12]


def test_offset_basis_preserves_rms_distance(head_model):
    g = torch.Generator().manual_seed(0)
    cfg = EncoderTrainConfig(edit_prob=0.0, hard_pair_share=0.0, expression_prob=0.0)
    v = sample_faces(head_model, 60, g, cfg)
    basis = OffsetBasis.fit(v, 59)  # full rank of 60 centred samples: exact
    c = basis.coords(v)
    rms = torch.sqrt(((v[0] - v[1]) ** 2).sum(-1).mean())
    torch.testing.assert_close((c[0] - c[1]).norm(), rms, rtol=1e-3, atol=0)
    torch.testing.assert_close(basis.basis.T @ basis.basis, torch.eye(59), atol=1e-4, rtol=0)


def test_hard_pairs_are_edited_copies(head_model):
    cfg = EncoderTrainConfig(edit_prob=0.0, hard_pair_share=0.5, expression_prob=0.0)
    v = sample_faces(head_model, 4, torch.Generator().manual_seed(1), cfg)
    d = (v[2] - v[0]).norm(dim=-1)
    assert 0 < float(d.max()) < 0.2 and float((d > 0).float().mean()) < 0.5  # local, not global


def test_tiny_training_run_and_resume(tmp_path):
    cfg = EncoderTrainConfig(**TINY)
    s = train_render_encoder(cfg, tmp_path / "run", log=lambda *_: None)
    assert s["steps"] == 3 and (tmp_path / "run" / "encoder.pt").is_file()
    meta = json.loads((tmp_path / "run" / "config.json").read_text())
    assert meta["arch"]["dim"] == 8 and meta["summary"]["images_seen"] == 3 * 2 * 5
    # resume: a run stopped after step 2 continues to the same weights as the straight run
    cfg2 = EncoderTrainConfig(**{**TINY, "steps": 3})
    train_render_encoder(cfg2, tmp_path / "r2", log=lambda *_: None, max_seconds=0.0)  # stops after step 1
    train_render_encoder(cfg2, tmp_path / "r2", resume=True, log=lambda *_: None)
    a = torch.load(tmp_path / "run" / "encoder.pt")
    b = torch.load(tmp_path / "r2" / "encoder.pt")
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4)
    # resuming a finished run trains nothing and keeps its summary (what `--resume --ship` relies on)
    again = train_render_encoder(cfg, tmp_path / "run", resume=True, log=lambda *_: None)
    assert again["steps"] == 3 and again["final_loss"] == s["final_loss"]
    assert all(torch.equal(a[k], v) for k, v in torch.load(tmp_path / "run" / "encoder.pt").items())
    enc = get_encoder(f"embedded:{tmp_path / 'run'}")
    e = enc.embed(torch.rand(2, 32, 32, 3, requires_grad=True))
    assert e.shape == (2, 8) and enc.name.startswith("embedded:")


def test_checkpoint_is_a_safe_checkpoint_and_old_files_resume(tmp_path):
    """checkpoint.pt loads with weights_only=True (tensors and plain values only); a file of the
    format before it (keys net / opt / sched / basis*) still resumes, to the same weights."""
    import shutil

    from mi_lego.nets import load_checkpoint, read_checkpoint

    cfg = EncoderTrainConfig(**TINY)
    train_render_encoder(cfg, tmp_path / "new", log=lambda *_: None, max_seconds=0.0)  # stops after step 1
    ck = torch.load(tmp_path / "new" / "checkpoint.pt", weights_only=True)
    assert read_checkpoint(tmp_path / "new" / "checkpoint.pt", resume=True)["step"] == 1
    assert ck["format"] == "mi-lego-checkpoint" and ck["network"] == "RenderEncoderNet" and ck["step"] == 1
    assert set(ck["resume"]) == {"optimizer", "scheduler", "basis"} and math.isfinite(ck["meta"]["loss"])
    net, _ = load_checkpoint(tmp_path / "new" / "checkpoint.pt")
    shipped = torch.load(tmp_path / "new" / "encoder.pt", weights_only=True)
    assert all(torch.equal(v, shipped[k]) for k, v in net.state_dict().items())
    shutil.copytree(tmp_path / "new", tmp_path / "old")
    r, b = ck["resume"], ck["resume"]["basis"]
    torch.save({"net": ck["state_dict"], "opt": r["optimizer"], "sched": r["scheduler"], "step": ck["step"],
                "elapsed": ck["meta"]["elapsed"], "loss": ck["meta"]["loss"], "basis_mean": b["mean"],
                "basis": b["basis"], "basis_scale": b["scale"]}, tmp_path / "old" / "checkpoint.pt")
    for run in ("new", "old"):
        assert train_render_encoder(cfg, tmp_path / run, resume=True, log=lambda *_: None)["steps"] == 3
    a, b = (torch.load(tmp_path / run / "encoder.pt", weights_only=True) for run in ("new", "old"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert read_checkpoint(tmp_path / "old" / "checkpoint.pt", resume=True)["step"] == 3  # rewritten as new


def test_loss_terms_vanish_exactly_where_they_should():
    # 4 faces x 2 views, the last one an edited copy of the first (n_pairs = 1), + 1 light pair
    cfg = EncoderTrainConfig(faces_per_step=4, light_pairs=1, light_weight=10.0, pair_weight=2.0)
    g = torch.Generator().manual_seed(0)
    t = torch.randn(5, 2, 6, generator=g)
    t[4] = t[0]                                      # the light pair shares its original's target
    e = t.clone()
    assert encoder_loss(e.flatten(0, 1), t.flatten(0, 1), 2, 4, 1, cfg) == 0
    e_light = e.clone()
    e_light[4] += 0.1                                # light changes the embedding: only the two terms see it
    base = EncoderTrainConfig(faces_per_step=4)
    reg = encoder_loss(e_light.flatten(0, 1), t.flatten(0, 1), 2, 4, 1, base)
    full = encoder_loss(e_light.flatten(0, 1), t.flatten(0, 1), 2, 4, 1, cfg)
    torch.testing.assert_close(full - reg, torch.tensor(10.0 * 0.1 ** 2))  # per component, mean over views
    e_shift = e + 1.0                                # a common shift: the edit displacement is unchanged
    assert encoder_loss(e_shift.flatten(0, 1), t.flatten(0, 1), 2, 4, 1,
                        EncoderTrainConfig(faces_per_step=4, pair_weight=5.0)) == pytest.approx(1.0)
    e_flat = e.clone()
    e_flat[3] = e_flat[0]                            # the edit is ignored: relative error 1
    assert encoder_loss(e_flat.flatten(0, 1), t.flatten(0, 1), 2, 4, 1,
                        EncoderTrainConfig(faces_per_step=4, pair_weight=1.0)) > 1.0
    # view consistency: a shift common to a face's views costs nothing, a view-dependent one does
    views, plain = EncoderTrainConfig(faces_per_step=4, view_weight=3.0), EncoderTrainConfig(faces_per_step=4)
    tv = t[:, :1].repeat(1, 2, 1)                    # as in training: every view of a face shares its target
    e_face = tv.clone()
    e_face[2] += 0.5                                 # face 2 off target, the same in both views
    assert encoder_loss(e_face.flatten(0, 1), tv.flatten(0, 1), 2, 4, 1, views) == \
        encoder_loss(e_face.flatten(0, 1), tv.flatten(0, 1), 2, 4, 1, plain) > 0
    e_view = tv.clone()
    e_view[2, 0] += 0.2                              # one view of face 2 moves: spread 0.1 per view
    reg = encoder_loss(e_view.flatten(0, 1), tv.flatten(0, 1), 2, 4, 1, plain)
    full = encoder_loss(e_view.flatten(0, 1), tv.flatten(0, 1), 2, 4, 1, views)
    # 2 of the 10 images are 0.1 from their face's mean in every component
    torch.testing.assert_close(full - reg, torch.tensor(3.0 * 2 * 0.1 ** 2 / 10))


def test_light_pairs_and_shared_pair_noise_train(tmp_path):
    cfg = EncoderTrainConfig(**{**TINY, "steps": 2, "faces_per_step": 4, "hard_pair_share": 0.25,
                                "light_pairs": 1, "light_weight": 5.0, "pair_weight": 1.0, "pair_noise": "shared"})
    s = train_render_encoder(cfg, tmp_path / "run", log=lambda *_: None)
    assert s["images_seen"] == 2 * (4 + 1) * 5 and math.isfinite(s["final_loss"])
    warm = EncoderTrainConfig(**{**TINY, "steps": 1, "lr": 0.0, "init_from": str(tmp_path / "run" / "encoder.pt")})
    train_render_encoder(warm, tmp_path / "warm", log=lambda *_: None)
    a, b = torch.load(tmp_path / "run" / "encoder.pt"), torch.load(tmp_path / "warm" / "encoder.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)  # a warm start begins at the given weights
    with pytest.raises(ValueError, match="pair_noise"):
        train_render_encoder(EncoderTrainConfig(**{**TINY, "pair_noise": "same"}), tmp_path / "bad")


def test_missing_weights_message(tmp_path):
    with pytest.raises(EncoderError, match="train_render_encoder"):
        EmbeddedEncoder.load(str(tmp_path))


def test_checks_on_the_ceiling(head_model):
    """The vertex-offset ceiling: perfect invariance and retrieval, by construction of the checks."""
    from mi_lego.image_encoders.validation import ValidationSet, run_checks

    v = head_model(head_model.sample_identity(12, seed=3))
    from mi_lego.face.edits import nose_exaggeration

    nose = nose_exaggeration(v, head_model.landmarks)
    img = torch.rand(12, 8, 8, 3)
    vs = ValidationSet(img, torch.stack([img, img]), img, img, img, v, nose)
    neutral = head_model.neutral.reshape(1, -1)
    r = run_checks(lambda images, verts: verts.reshape(len(verts), -1) - neutral, vs, n_spearman=12)
    assert r["light_ratio"] == 0 and r["cross_view_retrieval"] == 1.0 and r["spearman"] > 0.5


#: The shipped encoder's numbers as the README and docs/encoders.md publish them (v3).
PUBLISHED = {"light_ratio": 0.012, "edit_over_light": 4.30, "cross_view_retrieval": 0.94, "spearman": 0.47}


@pytest.mark.slow
def test_shipped_encoder_meets_checks_2_to_4(head_model):
    """The shipped weights on the full held-out set (about 1 min): the published numbers
    reproduce (to their printed precision) and checks 2, 3 and 4 pass (check 1 cannot: see the
    ceiling above)."""
    from mi_lego.image_encoders.validation import embed_fn, make_validation_set, passes, run_checks
    from mi_lego.resources import scene

    vs = make_validation_set(head_model, str(scene("encoder")), res=96, threads=2)
    r = run_checks(embed_fn(EmbeddedEncoder.load()), vs)
    for k, v in PUBLISHED.items():
        assert r[k] == pytest.approx(v, abs=0.5 * 10 ** -(len(str(v).split(".")[1]))), (k, r[k])
    ok = passes(r)
    assert ok["light_ratio"] and ok["edit_over_light"] and ok["cross_view_retrieval"]
