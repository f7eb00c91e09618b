"""``mi-lego score`` end to end on tiny renders with a randomly initialised CLIP."""

import json

import pytest

from mi_lego.cli import main


def test_score_sp_ip(tmp_path, head_model):
    from mi_lego.mesh import save_mesh

    ex = save_mesh(tmp_path / "ex.obj", head_model(head_model.sample_identity(1, 1, sigma=2.0))[0], head_model.faces)
    tgt = save_mesh(tmp_path / "t.obj", head_model(head_model.sample_identity(1, 2))[0], head_model.faces)
    out_same = save_mesh(tmp_path / "o.obj", head_model(head_model.sample_identity(1, 2))[0], head_model.faces)
    js = tmp_path / "s.json"
    assert main(["score", str(out_same), "--exemplar", str(ex), "--targets", str(tgt), "--encoder",
                 "clip:ViT-B-32:random", "--res", "32", "--spp", "1", "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert s["IP[clip:ViT-B-32:random]"] == pytest.approx(1.0, abs=1e-5)  # output == target
    assert s["SP[clip:ViT-B-32:random]"] < 1.0 and len(s["rows"][0]["SP_per_view"]) == 10


def test_score_needs_one_target_per_output(tmp_path, capsys):
    assert main(["score", "a.obj", "b.obj", "--exemplar", "e.obj", "--targets", "t.obj"]) == 2
    assert "one target per output" in capsys.readouterr().err


def test_score_with_dlib_identity(tmp_path, head_model):
    pytest.importorskip("dlib", reason="ID[dlib] needs dlib-bin (a project dependency)")
    from mi_lego.mesh import save_mesh

    ex = save_mesh(tmp_path / "ex.obj", head_model(head_model.sample_identity(1, 1, sigma=2.0))[0], head_model.faces)
    faces = head_model(head_model.sample_identity(2, 3, sigma=1.5))
    tg = [str(save_mesh(tmp_path / f"t{i}.obj", f, head_model.faces)) for i, f in enumerate(faces)]
    js = tmp_path / "s.json"
    # outputs = targets in the other order: every output is far from its own target
    assert main(["score", tg[1], tg[0], "--exemplar", str(ex), "--targets", *tg, "--encoder", "embedded",
                 "--res", "32", "--spp", "1", "--dlib", "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert s["ID[dlib]_retrieval"] == 0.0 and s["ID[dlib]_dist"] > 0.2
    assert main(["score", *tg, "--exemplar", str(ex), "--targets", *tg, "--encoder", "embedded",
                 "--res", "32", "--spp", "1", "--dlib", "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert s["ID[dlib]_retrieval"] == 1.0 and s["ID[dlib]_dist"] < 1e-6
