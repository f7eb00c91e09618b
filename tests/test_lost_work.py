"""Items that lost or mixed work (refuse or --overwrite), and small input checks with one-line errors."""

import json
import sys
from pathlib import Path

import pytest

from mi_lego.cli import main

ROOT = Path(__file__).resolve().parents[1]
TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def test_remesh_refuses_to_overwrite_its_input(tmp_path, capsys):
    src = tmp_path / "f.obj"
    main(["sample", "--region", "narrow", "--out", str(src)])
    before = src.read_bytes()
    assert main(["remesh", str(src), str(src), "--loop", "1"]) == 2
    assert "is the input" in capsys.readouterr().err and src.read_bytes() == before


def test_finetune_out_resume_and_finished_run(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "log.jsonl").write_text('{"step": 1}\n')
    (run / "sheet_00050.png").write_bytes(b"png")
    assert main(["finetune", "--out", str(run), "--iterations", "5"]) == 2
    assert "holds a finetune run" in capsys.readouterr().err and (run / "log.jsonl").is_file()
    assert main(["finetune", "--out", str(tmp_path / "new"), "--resume"]) == 2
    assert "checkpoint.pt not found" in capsys.readouterr().err
    assert main(["finetune", "--out", str(run), "--resume"]) == 2  # a log but no checkpoint: no silent restart
    assert (run / "log.jsonl").is_file()
    metrics = {"style": "x", "iterations": 5, "last": {"total": 0.5}}
    (run / "metrics.json").write_text(json.dumps(metrics))
    (run / "D_T.pt").write_bytes(b"weights")
    assert main(["finetune", "--out", str(run), "--resume", "--iterations", "5"]) == 0
    assert "already finished" in capsys.readouterr().out
    assert json.loads((run / "metrics.json").read_text()) == metrics


def test_pretrain_resume_tolerates_torn_log_and_keeps_final_loss(tmp_path, head_model):
    sys.path.insert(0, str(ROOT / "tests" / "train"))
    from test_pretrain import _cfg

    from mi_lego.train import run_pretrain

    first = run_pretrain(_cfg(steps=2, n_eval=0, log_every=1), tmp_path, face=head_model)
    with open(tmp_path / "log.jsonl", "a") as f:
        f.write('{"step": 3, "lo')  # killed while writing
    again = run_pretrain(_cfg(steps=2, n_eval=0, log_every=1), tmp_path, face=head_model, resume=True)
    assert again["final_loss"] == first["final_loss"] is not None


def test_render_out_checks(tmp_path, capsys):
    (tmp_path / "s.obj").write_text("v 0 0 0.5\nv 0.3 0 0\nv 0 0.3 0\nv -0.3 -0.3 0\nf 1 2 3\nf 1 3 4\nf 1 4 2\n")
    base = ["render", str(tmp_path / "s.obj"), "--res", "8", "--spp", "1", "--frame", "as-is"]
    assert main([*base, "--out", str(tmp_path / "s.obj")]) == 2
    assert "is a file" in capsys.readouterr().err
    out = tmp_path / "r"
    assert main([*base, "--rig", str(ROOT / "scenes" / "lego_hierarchical.xml"), "--out", str(out)]) == 0
    assert main([*base, "--rig", str(ROOT / "scenes" / "single_front.xml"), "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main([*base, "--rig", str(ROOT / "scenes" / "single_front.xml"), "--out", str(out), "--overwrite"]) == 0
    assert sorted(p.name for p in out.glob("*.exr")) == ["l0_front.exr"]  # no stale views of the other rig


@pytest.mark.parametrize("text,cmd,match", [
    ("v 0 0 0\nv 1e38 0 0\nv 0 1e38 0\nf 1 2 3\n", ["remesh", "{m}", "{d}/o.obj", "--loop", "1"], "beyond 1e+09"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", ["remesh", "{m}", "{d}/o.obj", "--loop", "1"], "OBJ vertex indices start at 1"),
    (TRI, ["fit", "{m}"], "m.obj: vertices of shape (3, 3)"),
    (TRI, ["animate", "--style", "toon", "--target", "{m}", "--expressions", "jawOpen=0:1", "--out", "{d}/a"],
     "m.obj: vertices of shape"),
    (None, ["sample", "--region", "narrow", "--out", "{d}/face.txt"], "cannot write .txt"),
])
def test_small_input_errors_are_one_line(tmp_path, capsys, text, cmd, match, recwarn):
    m = tmp_path / "m.obj"
    if text:
        m.write_text(text)
    assert main([c.format(m=m, d=tmp_path) for c in cmd]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err and err.count("\n") == 1
    assert not [w for w in recwarn if "overflow" in str(w.message)]
