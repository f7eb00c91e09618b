"""The mi-lego command: its surface, data info, sample, remesh, demo; errors are one line (exit 2)."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mi_lego.cli import build_parser, main
from mi_lego.mesh import load_mesh

#: Every command path with its flags and positionals (recorded before the package redesign of
#: issue 21, plus ``finetune --force``, ``--no-detail`` on stylize / animate / export and
#: ``reconstruct --light-first`` / ``--no-light-first`` / ``--smooth-fit`` / ``--slide-contour`` /
#: ``--no-slide-contour`` / ``--deterministic`` / ``--light-peak`` / ``--light-colour`` since): the CLI is a contract, so a command or flag that
#: disappears, or a new one not recorded here, fails this test.
SURFACE = Path(__file__).with_name("cli_surface.json")


def _surface(parser, path=()):
    flags = sorted(s for a in parser._actions for s in a.option_strings)
    pos = [a.dest for a in parser._actions if not a.option_strings and not isinstance(a, argparse._SubParsersAction)]
    yield " ".join(path), {"flags": flags, "positionals": pos}
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _surface(sub, (*path, name))


def test_every_command_and_flag_is_kept(capsys):
    expected = json.loads(SURFACE.read_text())
    now = dict(_surface(build_parser()))
    assert sorted(now) == sorted(expected), {"gone": sorted(set(expected) - set(now)),
                                             "new": sorted(set(now) - set(expected))}
    for cmd, want in expected.items():
        assert now[cmd] == want, cmd
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    listed = capsys.readouterr().out
    top = sorted(c for c in expected if c and " " not in c)
    assert len(top) == 21 and all(c in listed for c in top), top  # the top-level help lists every command


def test_console_script_is_installed():
    r = subprocess.run([sys.executable, "-m", "mi_lego.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "mi-lego" in r.stdout


def test_data_info(capsys):
    assert main(["data", "info"]) == 0
    out = capsys.readouterr().out
    assert "11248 vertices" in out and "6706 vertices" in out and "26719 vertices" in out and "MIT" in out


def test_sample(tmp_path, head_model):
    out = tmp_path / "face.obj"
    assert main(["sample", "--identity-seed", "3", "--expression", "jawOpen=0.7", "--region", "head",
                 "--out", str(out)]) == 0
    m = load_mesh(out)
    expected = head_model(head_model.sample_identity(1, 3), {"jawOpen": 0.7})[0].numpy()
    np.testing.assert_allclose(m.verts, expected, atol=1e-6)
    np.testing.assert_array_equal(m.faces, head_model.faces.numpy())


def test_sample_bad_expression_is_one_line(tmp_path, capsys):
    assert main(["sample", "--expression", "jawOpn=1", "--out", str(tmp_path / "x.obj")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "did you mean jawOpen" in err


@pytest.mark.parametrize("flags,check", [
    (["--loop", "1"], lambda m, src: len(m.faces) == 4 * len(src.faces)),
    (["--simplify", "0.25"], lambda m, src: abs(len(m.verts) / len(src.verts) - 0.25) < 0.03),
    (["--mask"], lambda m, src: len(m.verts) < len(src.verts)),
    (["--points", "300"], lambda m, src: m.is_point_cloud and len(m.verts) == 300),
])
def test_remesh(tmp_path, flags, check):
    src = tmp_path / "f.obj"
    main(["sample", "--region", "narrow", "--out", str(src)])
    out = tmp_path / ("o.ply" if "--points" in flags else "o.obj")
    assert main(["remesh", str(src), str(out)] + flags) == 0
    assert check(load_mesh(out), load_mesh(src))


def test_remesh_bad_input_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv nan 1 0\nv 0 1 0\nf 1 2 3\n")
    assert main(["remesh", str(bad), str(tmp_path / "o.obj"), "--loop", "1"]) == 2
    assert "NaN" in capsys.readouterr().err


def test_demo(tmp_path, head_model):
    import imageio.v2 as imageio

    from mi_lego.render import read_exr

    assert main(["demo", "--out", str(tmp_path / "demo"), "--res", "32", "--spp", "1", "--frames", "2"]) == 0
    d = tmp_path / "demo"
    faces = [f"identity{i:02d}_{tag}.obj" for i in (0, 1, 2) for tag in ("neutral", "expr")] + ["identity00_loop1.obj"]
    assert sorted(p.name for p in d.glob("*.obj")) == sorted(faces)
    assert (d / "config.resolved.toml").is_file() and (d / "summary.json").is_file()
    a, b = load_mesh(d / "identity00_neutral.obj"), load_mesh(d / "identity01_neutral.obj")
    assert a.verts.shape == (11248, 3) and np.abs(a.verts - b.verts).max() > 0.01  # different identities
    assert len(load_mesh(d / "identity00_loop1.obj").faces) == 4 * len(a.faces)
    lego = d / "lego"
    targets = ["target_0", "target_1", "target_2", "target_loop1"]
    assert sorted(p.stem for p in (lego / "targets").glob("*.obj")) == targets
    for style in ("caricature", "big_cranium"):  # the two shipped styles the demo shows
        for t in targets:
            out = load_mesh(lego / style / f"{t}.obj")
            assert len(out.verts) == (11248 if t != "target_loop1" else len(load_mesh(lego / "targets" / f"{t}.obj").verts))
            ch, hdr = read_exr(lego / style / f"{t}.exr")
            assert ch["RGB"].shape == (32, 32, 3) and hdr["style"] == style and hdr["target"] == t
        moved = load_mesh(lego / style / "target_0.obj").verts - load_mesh(lego / "targets" / "target_0.obj").verts
        assert np.abs(moved).max() > 0.01  # the style changes the face
    assert imageio.imread(lego / "overview.png").shape == (4 * 32, 3 * 32, 3)  # rows: targets; target + 2 styles
    anim = lego / "animation"
    assert sorted(p.name for p in anim.iterdir()) == ["animation.gif", "animation.json", "frame_000.obj", "frame_000.png",
                                                       "frame_001.obj", "frame_001.png"]


def test_set_overrides_parse_toml_literals_and_refuse_bad_items():
    from mi_lego.cli import CLIError, parse_set

    assert parse_set(["lr=1e-4", "name=x y", "flag=true", "xs=[1, 2]", " k =\"q\""]) == {
        "lr": 1e-4, "name": "x y", "flag": True, "xs": [1, 2], "k": "q"}
    for bad in ("lr", "=3"):
        with pytest.raises(CLIError, match="expected KEY=VALUE"):
            parse_set([bad])
