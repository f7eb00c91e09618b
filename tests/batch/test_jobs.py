"""``mi-lego batch``: a folder with two small face meshes and one corrupt file, rendered on a local
cluster of 2 worker processes at 32 px / 1 spp through the one-view rig; inputs and job building."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mi_lego.batch import BatchError, load_manifest, run_tasks
from mi_lego.batch.jobs import collect_meshes, keyed, render_tasks, score_tasks, stylize_tasks
from mi_lego.cli import main
from mi_lego.mesh import save_mesh
from mi_lego.render import read_exr

RENDER = ["--rig", "single_front", "--res", "32", "--spp", "1", "--seed", "3", "--no-progress"]


@pytest.fixture
def meshes(tmp_path, narrow_model) -> Path:
    d = tmp_path / "in"
    with torch.no_grad():
        save_mesh(d / "mean.obj", narrow_model()[0], narrow_model.faces)
        save_mesh(d / "id1.ply", narrow_model(narrow_model.sample_identity(1, 1, 0.5))[0], narrow_model.faces)
    (d / "broken.obj").write_text("v 0 0 0\nv 1 0\nf 1 2 3\n")
    (d / "notes.txt").write_text("not a mesh, not picked up from a folder\n")
    return d


def test_batch_render_cluster_failure_resume(meshes, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["batch", "render", str(meshes), "--out", str(out), "--workers", "2", *RENDER])
    assert rc == 1
    cap = capsys.readouterr()
    m = load_manifest(out)
    assert m.statuses == {"broken": "failed", "id1": "done", "mean": "done"}
    assert m.scheduler.startswith("tcp://127.0.0.1:")
    err = m.failed["broken"].error
    assert err.startswith("MeshError: ") and f"{meshes / 'broken.obj'}: cannot be read as a mesh" in err
    assert f"broken: failed: {err}" in cap.err
    assert "2 done, 0 cached, 1 failed" in cap.out
    assert not (out / "broken").exists()
    imgs = {}
    for key in ("mean", "id1"):
        ch, hdr = read_exr(out / key / "l0_front.exr")
        assert ch["RGB"].shape == (32, 32, 3) and hdr["spp"] == "1" and hdr["seed"] == "3"
        assert hdr["mesh"] == {"mean": "mean.obj", "id1": "id1.ply"}[key]
        assert 0.1 < ch["mask"].mean() < 0.9 and ch["RGB"].max() > 0  # a face in the frame
        assert (out / key / "contact_sheet.png").stat().st_size > 0
        imgs[key] = ch["RGB"]
    assert not np.array_equal(imgs["mean"], imgs["id1"])
    assert sorted(p.name for p in (out / ".tasks").glob("*.json")) == ["id1.json", "mean.json"]

    # the single-process reference renders the same pixels
    ref = tmp_path / "ref"
    tasks = [t for t in render_tasks([meshes / "mean.obj"], "single_front", 32, 1, 3)]
    assert run_tasks(tasks, ref, scheduler="sync", progress=False).statuses == {"mean": "done"}
    assert np.array_equal(read_exr(ref / "mean/l0_front.exr")[0]["RGB"], imgs["mean"])

    # rerun: the two meshes are cached, the corrupt one fails again; without it, all cached
    assert main(["batch", "render", str(meshes), "--out", str(out), "--scheduler", "sync", *RENDER]) == 1
    assert load_manifest(out).statuses == {"broken": "failed", "id1": "cached", "mean": "cached"}
    (meshes / "broken.obj").unlink()
    capsys.readouterr()
    assert main(["batch", "render", str(meshes), "--out", str(out), "--workers", "2", *RENDER]) == 0
    assert load_manifest(out).statuses == {"id1": "cached", "mean": "cached"}
    assert "0 done, 2 cached" in capsys.readouterr().out


def test_collect_meshes(tmp_path, meshes):
    a, b, bad = meshes / "id1.ply", meshes / "mean.obj", meshes / "broken.obj"
    assert collect_meshes([meshes]) == [bad, a, b]
    (tmp_path / "list.txt").write_text(f"# two meshes\nin/mean.obj\n\n{a}  # absolute\nin/mean.obj\n")
    assert collect_meshes([tmp_path / "list.txt"]) == [b, a]
    (tmp_path / "list.json").write_text(json.dumps(["in/id1.ply"]))
    assert collect_meshes([tmp_path / "list.json", b]) == [a, b]
    (tmp_path / "m.json").write_text(json.dumps({"out_dir": str(meshes), "tasks": {
        "x": {"status": "done", "outputs": ["mean.obj"]}, "y": {"status": "failed", "outputs": ["id1.ply"]}}}))
    assert collect_meshes([tmp_path / "m.json"]) == [b]  # an earlier batch's finished meshes
    with pytest.raises(BatchError, match="no such file or folder"):
        collect_meshes([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(BatchError, match=r"no mesh files \(.obj, .ply, .off, .stl\) in this folder"):
        collect_meshes([tmp_path / "empty"])
    with pytest.raises(BatchError, match="would both write 'mean'"):
        keyed([b, tmp_path / "other" / "mean.ply"])
    assert [k for k, _ in keyed([tmp_path / "a face (1).obj", tmp_path / ".x.obj"])] == ["a_face__1_", "_.x"]


def test_job_building(tmp_path, meshes, capsys):
    mesh = [meshes / "mean.obj"]
    fp = render_tasks(mesh, "single_front", 32, 1)[0].fingerprint()
    assert render_tasks(mesh, "single_front", 32, 1)[0].fingerprint() == fp
    with open(mesh[0], "a") as f:
        f.write("# edited\n")
    assert render_tasks(mesh, "single_front", 32, 1)[0].fingerprint() != fp  # an edited input reruns
    t = stylize_tasks(mesh, "big_eyes")[0]
    assert t.outputs == ("mean.obj",) and Path(t.config["style"]).is_absolute()
    with pytest.raises(BatchError, match="no_style: no such style run or checkpoint"):
        stylize_tasks(mesh, "no_style")
    s = score_tasks(mesh, meshes / "id1.ply")
    assert [x.key for x in s] == ["_exemplar", "mean"] and s[1].deps == ("_exemplar",)
    with pytest.raises(BatchError, match=r"no target for mean \(targets are matched to meshes by file stem\)"):
        score_tasks(mesh, meshes / "id1.ply", targets=[meshes / "id1.ply"])
    with pytest.raises(BatchError, match="rig file not found"):
        render_tasks(mesh, "no_such_rig")
    # the CLI: one line, exit 2, nothing written
    assert main(["batch", "render", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"mi-lego batch: error: {tmp_path / 'nope'}: no such file "
                                                             "or folder"]
    assert not (tmp_path / "o").exists()
