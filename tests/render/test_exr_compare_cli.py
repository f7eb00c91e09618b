"""EXR I/O, comparison metrics and the render / compare commands."""

from pathlib import Path

import numpy as np
import pytest

from mi_lego.render import RenderError, compare_images, read_exr, write_exr
from mi_lego.render.compare import ciede2000, to_display

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "scenes"


def test_exr_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.random((5, 7, 3), dtype=np.float32) * 4
    depth = rng.random((5, 7), dtype=np.float32)
    write_exr(tmp_path / "a.exr", {"RGB": rgb, "depth": depth, "variance": rgb * 0.1}, {"spp": 16, "seed": "3"})
    ch, hdr = read_exr(tmp_path / "a.exr")
    assert np.array_equal(ch["RGB"], rgb) and np.array_equal(ch["depth"], depth)
    assert np.array_equal(ch["variance"], rgb * 0.1)
    assert hdr == {"spp": "16", "seed": "3"}
    with pytest.raises(RenderError, match="no such EXR"):
        read_exr(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    with pytest.raises(RenderError, match="not a readable EXR"):
        read_exr(tmp_path / "junk.exr")


def test_compare_metrics():
    rng = np.random.default_rng(1)
    a = rng.random((16, 16, 3)).astype(np.float32)
    m, maps = compare_images(a, a)
    assert m["rmse"] == 0 and m["psnr"] == float("inf") and m["ssim"] == pytest.approx(1.0)
    assert m["ciede2000_max"] == 0
    m2, maps2 = compare_images(np.clip(a + 0.05, 0, 1), a)
    assert 0 < m2["rmse"] <= 0.05 + 1e-6 and m2["psnr"] < 60 and m2["ciede2000_mean"] > 0
    assert maps2["ciede2000"].shape == (16, 16) and maps2["abs_error"].shape == (16, 16, 3)
    # colour-science conversions: white is sRGB 1, identical greys have dE 0
    assert np.allclose(to_display(np.ones(3)), 1.0)
    assert ciede2000(np.full((2, 2, 3), 0.5), np.full((2, 2, 3), 0.5)).max() < 1e-6


def test_cli_render_is_deterministic_and_compare_works(tmp_path, narrow_face, capsys):
    from mi_lego.cli import main
    from mi_lego.mesh import save_mesh

    mesh = tmp_path / "face.obj"
    save_mesh(mesh, narrow_face.neutral.numpy(), narrow_face.faces.numpy())
    args = [str(mesh), "--rig", str(SCENES / "lego_hierarchical.xml"), "--res", "16", "--spp", "4", "--seed", "5"]
    assert main(["render", *args, "--out", str(tmp_path / "a")]) == 0
    assert main(["render", *args, "--out", str(tmp_path / "b")]) == 0
    files = sorted(p.name for p in (tmp_path / "a").glob("*.exr"))
    assert len(files) == 10 and (tmp_path / "a" / "contact_sheet.png").is_file()
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    ch, hdr = read_exr(tmp_path / "a" / "l2_nose.exr")
    assert {"RGB", "mask", "depth", "normal.X", "normal.Y", "normal.Z"} <= set(ch)
    for key in ("camera.origin", "camera.target", "camera.fov_deg", "spp", "seed", "integrator", "mitsuba"):
        assert key in hdr
    assert hdr["spp"] == "4" and hdr["seed"] == "5" and hdr["integrator"] == "direct_projective"
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--metrics-only",
                 "--out", str(tmp_path / "cmp")]) == 0
    assert "PSNR inf" in capsys.readouterr().out
    assert (tmp_path / "cmp" / "metrics.json").is_file() and (tmp_path / "cmp" / "l0_front_ciede2000.png").is_file()


def test_cli_compare_ztest_verdict(tmp_path, sphere):
    """A render against a reference with variance channels gets a Z-test verdict."""
    from mi_lego.cli import main
    from mi_lego.render import Renderer

    v, f = sphere
    img = Renderer(SCENES / "single_front.xml", f, res=32, spp=64)(v, seed=7)[0, 0].numpy()
    write_exr(tmp_path / "img.exr", {"RGB": img}, {"spp": 64})
    ref = Path(__file__).resolve().parent / "refs" / "sphere_l0_front.exr"
    assert main(["compare", str(ref), str(tmp_path / "img.exr")]) == 0
    bad = Renderer(SCENES / "single_front.xml", f, res=32, spp=64)(v * 1.05, seed=7)[0, 0].numpy()
    write_exr(tmp_path / "bad.exr", {"RGB": bad}, {"spp": 64})
    assert main(["compare", str(ref), str(tmp_path / "bad.exr")]) == 1


def test_cli_errors_are_one_line(tmp_path, capsys):
    from mi_lego.cli import main

    (tmp_path / "rig.xml").write_text("<scene version='3.0.0'/>")
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert main(["render", str(tmp_path / "m.obj"), "--rig", str(tmp_path / "rig.xml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no <sensor" in err and "Traceback" not in err
    (tmp_path / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert main(["render", str(tmp_path / "nan.obj"), "--out", str(tmp_path)]) == 2
    assert "NaN" in capsys.readouterr().err
