"""The training-run scaffold (mi_lego.train.run): log, resume checkpoint, trajectory check, schedule, plot."""

import json
import math

import pytest
import torch

from mi_lego.config import ConfigError
from mi_lego.errors import CheckpointError
from mi_lego.train.run import TrainingRun, check_same_trajectory, cosine_lr, plot_losses, read_jsonl


def test_log_appends_flushes_and_resume_truncates(tmp_path):
    with TrainingRun(tmp_path / "run", progress=False) as run:
        run.start(5)
        for s in range(1, 6):
            run.log({"step": s, "loss": 1.0 / s})
            # flushed at once: another process (or a kill -9) sees every finished record
            assert len((tmp_path / "run" / "log.jsonl").read_text().splitlines()) == s
            run.tick(loss=1.0 / s)
    with open(run.log_path, "a") as f:
        f.write('{"step": 6, "lo')  # killed while writing
    assert [r["step"] for r in run.read_log()] == [1, 2, 3, 4, 5]
    assert run.last_logged("loss") == pytest.approx(0.2) and run.last_logged("loss", step=2) == pytest.approx(0.5)
    run.keep_log(lambda r: r["step"] <= 3)  # resumed from a step-3 checkpoint
    assert run.log_path.read_text() == "".join(json.dumps({"step": s, "loss": 1.0 / s}) + "\n" for s in (1, 2, 3))
    run.clear_log()
    assert not run.log_path.exists() and run.read_log() == [] and run.last_logged("loss", default=7) == 7


def test_a_broken_line_before_the_last_is_an_error(tmp_path):
    p = tmp_path / "log.jsonl"
    p.write_text('{"step": 1}\nnot json\n{"step": 3}\n')
    with pytest.raises(ConfigError, match="line 2: not JSON"):
        read_jsonl(p)


def test_checkpoints_save_atomically_and_resume(tmp_path):
    from mi_lego.nets import NetConfig, SurfaceDeformationNet, load_checkpoint

    run = TrainingRun(tmp_path, checkpoint="ckpt.pt", progress=False)
    with pytest.raises(ConfigError, match="--resume: .*ckpt.pt not found"):
        run.resume_checkpoint()
    assert run.resume_checkpoint(required=False) is None
    net = SurfaceDeformationNet(NetConfig(width=8, n_hidden=1, shape_hidden=[8], exp_hidden=[8], film_hidden=8))
    opt = torch.optim.Adam(net.parameters())
    run.save(net, 3, {"note": "x"}, {"optimizer": opt.state_dict()})
    run.save(net, 3, {"note": "final"}, None, "model.pt")
    ck = run.resume_checkpoint()
    assert ck["step"] == 3 and ck["meta"]["note"] == "x" and "optimizer" in ck["resume"]
    assert load_checkpoint(tmp_path / "model.pt")[1]["meta"]["note"] == "final"
    with pytest.raises(CheckpointError, match="no resume state"):
        TrainingRun(tmp_path, checkpoint="model.pt").resume_checkpoint()
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # no temporary files left


def test_trajectory_check():
    saved = {"lr": 1e-3, "steps": 10, "net": {"width": 8, "hidden": [8, 8]}}
    check_same_trajectory(saved, {"lr": 1e-3, "steps": 20, "net": {"width": 8, "hidden": (8, 8)}}, free={"steps"})
    with pytest.raises(ConfigError, match=r"differs from the checkpoint's in \['lr'\]"):
        check_same_trajectory(saved, {"lr": 2e-3, "steps": 10, "net": {"width": 8, "hidden": [8, 8]}})
    # a key the checkpoint predates takes its default (nested too)
    now = {"lr": 1e-3, "steps": 10, "new": 0, "net": {"width": 8, "hidden": [8, 8], "extra": 1}}
    check_same_trajectory(saved, now, defaults={"new": 0, "net": {"extra": 1}})
    with pytest.raises(ConfigError, match="new"):
        check_same_trajectory(saved, {**now, "new": 5}, defaults={"new": 0, "net": {"extra": 1}})


def test_cosine_schedule():
    assert cosine_lr(1.0, 0.0, 0, 10) == 1.0 and cosine_lr(1.0, 0.0, 10, 10) == pytest.approx(0.0, abs=1e-15)
    assert cosine_lr(1.0, 0.1, 5, 10) == pytest.approx(0.55)
    assert cosine_lr(1.0, 0.1, 20, 10) == pytest.approx(0.1)  # stays at the floor after the end
    assert cosine_lr(1.0, 0.0, 0, 10, warmup_steps=4) == pytest.approx(0.25)
    assert cosine_lr(1.0, 0.0, 1, 10, warmup_steps=4) == pytest.approx(0.5 * 0.5 * (1 + math.cos(math.pi / 10)))


def test_loss_plot(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text("".join(json.dumps({"step": s, "total": 1.0 / (s + 1), "vert": 0.0}) + "\n" for s in range(5)))
    plot_losses(log, tmp_path / "losses.png", ("total", "vert", "absent"))
    assert (tmp_path / "losses.png").stat().st_size > 1000
    log.write_text("")
    plot_losses(log, tmp_path / "empty.png", ("total",))
    assert not (tmp_path / "empty.png").exists()
