"""Fine-tuning machinery on a tiny D_S, a tiny encoder and 16 px renders."""

import json

import pytest
import torch

from mi_lego.nets import read_checkpoint
from mi_lego.lego.finetune import FinetuneConfig, finetune, make_dt


def _cfg(**kw):
    base = dict(iterations=3, res=16, spp=1, lr=1e-4, ckpt_every=1, sheet_every=0, sheet_res=24, progress=False)
    base.update(kw)
    return FinetuneConfig(**base)


def test_make_dt_freezes_ds_and_trains_the_deformation_net(make_ds):
    ds = make_ds()
    dt, params = make_dt(ds)
    assert not any(p.requires_grad for p in ds.parameters())
    names = [n for n, p in dt.named_parameters() if p.requires_grad]
    assert names and all(n.startswith("deform.") for n in names)
    assert len(params) == len(names)


def test_finetune_reduces_l_vert_and_logs_every_term(face, exemplar, tmp_path, make_ds, encoder):
    torch.set_num_threads(1)
    cfg = _cfg(w_clip=0.0, w_in=0.0, w_across=0.0, w_style=0.0)
    m = finetune(cfg, tmp_path, ds=make_ds(), encoder=encoder, model=face, exemplar=exemplar)
    rows = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2]
    assert {"total", "vert", "clip", "in", "across", "style", "s_per_it"} <= set(rows[0])
    assert rows[-1]["vert"] < rows[0]["vert"]
    assert m["vert_rmse_dt"] < m["vert_rmse_ds"]
    for name in ("D_T.pt", "checkpoint.pt", "losses.png", "sheet_00003.png", "metrics.json", "config.resolved.toml"):
        assert (tmp_path / name).is_file(), name
    ck = read_checkpoint(tmp_path / "D_T.pt")
    assert ck["meta"]["style"] == "big_eyes" and len(ck["meta"]["identity_ref"]) == 100


def test_resume_continues_from_the_checkpoint(face, exemplar, tmp_path, make_ds, encoder):
    torch.set_num_threads(1)
    kw = dict(single_view=True, style_loss="direct", embedding_loss="direction")
    finetune(_cfg(iterations=2, **kw), tmp_path, ds=make_ds(), encoder=encoder, model=face, exemplar=exemplar)
    m = finetune(_cfg(iterations=3, **kw), tmp_path, resume=True, ds=make_ds(), encoder=encoder, model=face,
                 exemplar=exemplar)
    assert m["resumed_from"] == 2
    rows = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 1, 2]
    assert all(r["in"] != r["across"] for r in rows)  # the cosine forms differ
    assert read_checkpoint(tmp_path / "checkpoint.pt")["step"] == 3


def test_bad_config_is_one_clear_error():
    from mi_lego.config import ConfigError

    with pytest.raises(ConfigError, match="style_loss"):
        FinetuneConfig(style_loss="both").validate()


def test_gradient_smoother_keeps_values_and_damps_high_frequencies(face):
    from mi_lego.lego.finetune import GradientSmoother

    sm = GradientSmoother(face.faces, face.n_verts, lam=10.0)
    v = face.neutral[None].clone().requires_grad_(True)
    out = sm(v)
    assert torch.equal(out, v)
    (out * torch.ones_like(out)).sum().backward()
    assert torch.allclose(v.grad, torch.ones_like(v.grad), atol=1e-6)  # constants pass unchanged
    v.grad = None
    noise = torch.randn(v.shape, generator=torch.Generator().manual_seed(0))
    (sm(v) * noise).sum().backward()
    assert v.grad.norm() < 0.5 * noise.norm()  # per-vertex noise is damped


def test_dlib_identity_term_is_logged_and_differentiable(face, exemplar, tmp_path, make_ds, encoder):
    pytest.importorskip("dlib", reason="L_id uses dlib's detector and weights (dlib-bin)")
    torch.set_num_threads(1)
    cfg = _cfg(iterations=2, w_clip=0.0, w_in=0.0, w_across=0.0, w_style=0.0, w_id=1.0, id_res=128,
               single_view=True)
    m = finetune(cfg, tmp_path, ds=make_ds(), encoder=encoder, model=face, exemplar=exemplar)
    rows = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    # step 0: D_T is D_S, the same render under one alignment -> exactly 0; then L_vert moves D_T
    assert rows[0]["id"] == 0.0
    assert 0.0 < rows[1]["id"] < 1.0
    assert m["id_alignment_fallbacks"] == 0
    with pytest.raises(Exception, match="id_res"):
        FinetuneConfig(w_id=1.0, id_res=64).validate()


def test_one_step_by_parts_is_the_first_iteration_of_a_run(face, exemplar, tmp_path, make_ds, encoder):
    """setup / step / finish: one step moves D_T's deformation net only, logs one row and writes
    no final file; finishing it gives the same D_T as a one-iteration finetune()."""
    from mi_lego.lego.finetune import finish, setup, step

    torch.set_num_threads(1)
    cfg = _cfg(iterations=1, single_view=True, ckpt_every=0)
    ft = setup(cfg, tmp_path / "parts", ds=make_ds(), encoder=encoder, model=face, exemplar=exemplar)
    assert ft.step0 == 0 and ft.e_s.shape == ft.e_t.shape == (1, 1, encoder.dim)
    before = {k: v.clone() for k, v in ft.dt.state_dict().items()}
    assert all(torch.equal(before[k], v) for k, v in ft.ds.state_dict().items())  # D_T starts as D_S
    terms = step(ft, 0)
    assert set(terms) == {"vert", "clip", "in", "across", "style"} and all(v >= 0 for v in terms.values())
    moved = {k for k, v in ft.dt.state_dict().items() if not torch.equal(v, before[k])}
    assert moved and all(k.startswith("deform.") for k in moved)
    rows = [json.loads(x) for x in (tmp_path / "parts" / "log.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["step"] == 0 and rows[0]["vert"] == pytest.approx(terms["vert"])
    assert not (tmp_path / "parts" / "D_T.pt").exists() and not (tmp_path / "parts" / "checkpoint.pt").exists()
    m = finish(ft)
    assert m["iterations"] == 1 and m["last"] == terms and (tmp_path / "parts" / "D_T.pt").is_file()
    # bit for bit without renders (Dr.Jit's gradient scatter-adds are not order-deterministic)
    geo = _cfg(iterations=1, skip_renders=True, w_clip=0.0, w_in=0.0, w_across=0.0, ckpt_every=0)
    ft = setup(geo, tmp_path / "geo_parts", ds=make_ds(), model=face, exemplar=exemplar)
    terms = step(ft, 0)
    finish(ft)
    whole = finetune(geo, tmp_path / "geo_whole", ds=make_ds(), model=face, exemplar=exemplar)
    a, b = (read_checkpoint(tmp_path / d / "D_T.pt")["state_dict"] for d in ("geo_parts", "geo_whole"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert whole["last"] == terms and set(terms) == {"vert", "style"}


def test_divergence_guard_stops_a_wrecking_run_and_force_goes_on(face, exemplar, tmp_path, make_ds, encoder):
    """A learning rate that wrecks D_T: the guard stops after its warm-up with one clear error and
    keeps the checkpoint; force = true warns once and finishes."""
    from mi_lego.lego.finetune import FinetuneDiverged

    torch.set_num_threads(1)
    kw = dict(iterations=8, lr=0.05, w_clip=0.0, w_in=0.0, w_across=0.0, w_style=0.0, single_view=True,
              guard_warmup=2)
    with pytest.raises(FinetuneDiverged, match=r"stopped at iteration \d: .*--force") as e:
        finetune(_cfg(**kw), tmp_path / "a", ds=make_ds(), encoder=encoder, model=face, exemplar=exemplar)
    stopped = int(str(e.value).split("iteration ")[1].split(":")[0])
    assert 3 <= stopped < 8
    assert read_checkpoint(tmp_path / "a" / "checkpoint.pt")["step"] == stopped
    assert not (tmp_path / "a" / "D_T.pt").exists()
    with pytest.warns(RuntimeWarning, match="force = true"):
        m = finetune(_cfg(force=True, **kw), tmp_path / "b", ds=make_ds(), encoder=encoder, model=face,
                     exemplar=exemplar)
    assert m["iterations"] == 8 and m["vert_rmse_dt"] > m["vert_rmse_ds"]
    # a healthy run (the test above's settings) never trips it
    finetune(_cfg(iterations=8, w_clip=0.0, w_in=0.0, w_across=0.0, w_style=0.0, single_view=True, guard_warmup=2),
             tmp_path / "c", ds=make_ds(), encoder=encoder, model=face, exemplar=exemplar)


def test_render_threads_1_makes_the_fine_tune_bit_reproducible(face, exemplar, tmp_path, make_ds, encoder):
    """render_threads = 1 (with the default one torch thread): two fine-tunes with renders give the
    same D_T bit for bit (with 2 Dr.Jit threads the adjoint's float scatter-adds land in another
    order on every run); the test's own thread counts are given back afterwards."""
    from mi_lego.render.backend import single_threaded

    cfg = _cfg(iterations=3, ckpt_every=0, render_threads=1)
    with single_threaded():  # finetune sets the counts process-wide; give the suite its own back
        for d in ("a", "b"):
            finetune(cfg, tmp_path / d, ds=make_ds(), encoder=encoder, model=face, exemplar=exemplar)
    a, b = (read_checkpoint(tmp_path / d / "D_T.pt")["state_dict"] for d in ("a", "b"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    moved = [k for k in a if not torch.equal(a[k], make_ds().state_dict()[k])]
    assert moved  # the runs did train (D_T is not D_S)
