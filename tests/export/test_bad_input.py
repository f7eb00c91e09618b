"""Bad input to ``mi-lego export`` / ``view``: one clear line each (exit 2), before any D_T work."""

from __future__ import annotations

import pytest

from mi_lego.cli import main


def _err(capsys, argv) -> str:
    rc = main(argv)
    cap = capsys.readouterr()
    assert rc == 2, cap
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"mi-lego {argv[0]}: error: "), cap.err
    return lines[0]


def test_missing_style(capsys, tmp_path, model):
    msg = _err(capsys, ["export", "--style", "no_such_style", "--out", str(tmp_path / "a.glb")])
    assert "no_such_style: no such style run or checkpoint" in msg


def test_missing_target_mesh(capsys, tmp_path, model):
    msg = _err(capsys, ["export", "--target", str(tmp_path / "nope.obj"), "--out", str(tmp_path / "a.glb")])
    assert "nope.obj: no such mesh file" in msg


def test_bad_output_extension(capsys, tmp_path):
    msg = _err(capsys, ["export", "--out", str(tmp_path / "a.obj")])
    assert "must end in .glb (binary) or .gltf" in msg and "'.obj'" in msg
    msg = _err(capsys, ["export", "--out", str(tmp_path / "noext")])
    assert "no extension" in msg


def test_template_vertex_count_mismatch(capsys, tmp_path, model):
    from mi_lego.mesh import save_mesh

    v, f = model.neutral[:100].numpy(), model.faces.numpy()
    f = f[(f < 100).all(1)]
    save_mesh(tmp_path / "small.obj", v, f)
    msg = _err(capsys, ["export", "--style", "big_eyes", "--template", str(tmp_path / "small.obj"),
                        "--out", str(tmp_path / "a.glb")])
    assert "100 vertices" in msg and "11248 vertices" in msg and "big_eyes" in msg


def test_missing_template_and_albedo(capsys, tmp_path, model):
    msg = _err(capsys, ["export", "--template", str(tmp_path / "t.obj"), "--out", str(tmp_path / "a.glb")])
    assert "t.obj" in msg and "no such file" in msg
    msg = _err(capsys, ["export", "--albedo", str(tmp_path / "a.png"), "--out", str(tmp_path / "a.glb")])
    assert "--albedo" in msg and "no such image file" in msg


def test_unknown_clip_shape(capsys, tmp_path, model):
    msg = _err(capsys, ["export", "--clip", "jawOpn=0:1", "--out", str(tmp_path / "a.glb")])
    assert "jawOpn" in msg and "did you mean jawOpen" in msg


def test_view_nothing_to_show(capsys, tmp_path):
    (tmp_path / "notes.txt").write_text("no results here")
    msg = _err(capsys, ["view", str(tmp_path)])
    assert "nothing to show" in msg and "mi-lego export" in msg
    msg = _err(capsys, ["view", str(tmp_path / "missing")])
    assert "no such folder" in msg


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_output_extensions_accepted(ext, tmp_path):
    from mi_lego.export import check_output_path

    assert check_output_path(tmp_path / f"a{ext}").suffix == ext
