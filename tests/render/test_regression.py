"""The render regression workflow: ``render --reference`` + ``compare REF TEST`` (exit 0 / 1 / 2)."""

import shutil
from pathlib import Path

import pytest
import torch

from mi_lego.cli import main
from mi_lego.render import read_exr

SCENES = Path(__file__).resolve().parents[2] / "scenes"


@pytest.fixture(scope="module")
def sphere_objs(tmp_path_factory):
    from mi_lego.mesh import save_mesh
    from mi_lego.testing import icosphere

    d = tmp_path_factory.mktemp("meshes")
    v, f = icosphere(2)
    save_mesh(d / "s.obj", v, f)
    save_mesh(d / "moved.obj", v + [0.02, 0, 0], f)  # 0.6 px at 32 px
    return d


def _render(tmp, mesh, out, *extra):
    return main(["render", str(mesh), "--rig", str(SCENES / "single_front.xml"), "--res", "32",
                 "--frame", "as-is", "--out", str(tmp / out), *extra])


def test_reference_and_compare_exit_codes(tmp_path, sphere_objs, capsys):
    assert _render(tmp_path, sphere_objs / "s.obj", "ref", "--reference", "--spp", "2048") == 0
    ch, hdr = read_exr(tmp_path / "ref" / "l0_front.exr")
    assert ch["variance"].shape == (32, 32, 3) and hdr["variance_of"] == "mean" and hdr["passes"] == "32"
    assert _render(tmp_path, sphere_objs / "s.obj", "same", "--spp", "256", "--seed", "3") == 0
    assert _render(tmp_path, sphere_objs / "moved.obj", "moved", "--spp", "256", "--seed", "3") == 0
    cmp = lambda ref, test: main(["compare", str(tmp_path / ref), str(tmp_path / test)])  # noqa: E731
    assert cmp("ref", "same") == 0
    assert "PASS" in capsys.readouterr().out
    assert cmp("ref", "moved") == 1
    assert "l0_front:" in capsys.readouterr().out
    # the test render's own variance counts too
    assert _render(tmp_path, sphere_objs / "s.obj", "same_ref", "--reference", "--spp", "512", "--seed", "5") == 0
    assert cmp("ref", "same_ref") == 0
    # a view missing from the test folder, or one too many: differs
    shutil.copy(tmp_path / "ref" / "l0_front.exr", tmp_path / "ref" / "l0_back.exr")
    assert cmp("ref", "same") == 1
    assert "missing views: l0_back" in capsys.readouterr().out
    (tmp_path / "ref" / "l0_back.exr").unlink()
    shutil.copy(tmp_path / "same" / "l0_front.exr", tmp_path / "same" / "l9.exr")
    assert cmp("ref", "same") == 1
    assert "extra views: l9" in capsys.readouterr().out
    # bad input: a reference without variance
    assert cmp("moved", "same") == 2
    assert "--reference" in capsys.readouterr().err


def test_compare_help_documents_exit_codes(capsys):
    with pytest.raises(SystemExit):
        main(["compare", "--help"])
    out = capsys.readouterr().out
    assert "exit status" in out and "0  the test matches" in out and "2  bad input" in out


def test_cli_defaults_agree_with_library():
    from mi_lego.cli import render as cli_render
    from mi_lego.render import regression

    assert (cli_render.PASSES, cli_render.SIGNIFICANCE, cli_render.VARIANCE_FLOOR) == (
        regression.PASSES, regression.SIGNIFICANCE, regression.VARIANCE_FLOOR)


def test_assert_matches_reference(tmp_path, sphere_objs, capsys):
    from mi_lego.mesh import load_mesh
    from mi_lego.testing import assert_matches_reference

    assert _render(tmp_path, sphere_objs / "s.obj", "ref", "--reference", "--spp", "2048") == 0
    m = load_mesh(sphere_objs / "s.obj")
    rig = SCENES / "single_front.xml"
    assert_matches_reference(tmp_path / "ref", m.verts, m.faces, rig, spp=256, out_dir=tmp_path / "fail")
    with pytest.raises(AssertionError, match="renders differ") as e:
        assert_matches_reference(tmp_path / "ref", torch.from_numpy(m.verts) + 0.02, m.faces, rig, spp=256,
                                 name="moved", out_dir=tmp_path / "fail")
    assert (tmp_path / "fail" / "moved" / "l0_front_error.exr").is_file() and "fail/moved" in str(e.value)
