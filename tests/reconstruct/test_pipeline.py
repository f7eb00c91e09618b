"""`mi-lego reconstruct` end to end on a real photo (tiny settings): the outputs exist and the JSON
records the schedule that ran."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("dlib", reason="the [dlib] extra is not installed")
skimage_data = pytest.importorskip("skimage.data")


@pytest.mark.parametrize("light_first", [False, True])
def test_cli_reconstruct_records_the_schedule(tmp_path, capsys, light_first):
    from PIL import Image

    from mi_lego.cli import main
    from mi_lego.reconstruct.photometric import LIGHT_FIRST

    photo = tmp_path / "astronaut.png"
    Image.fromarray(skimage_data.astronaut()).save(photo)
    out = tmp_path / "out"
    args = ["reconstruct", str(photo), "--out", str(out), "--quiet", "--min-eye-px", "40", "--iters", "4",
            "--lm-iters", "20", "--res", "32", "--spp", "1"] + (["--light-first"] if light_first else [])
    assert main(args) == 0, capsys.readouterr().err
    rec = json.loads((out / "reconstruction.json").read_text())
    assert rec["settings"]["light_first"] is light_first and rec["settings"]["iters"] == 4
    assert rec["settings"]["refine"] == (LIGHT_FIRST if light_first else {})
    assert all((out / f).is_file() for f in rec["files"])
