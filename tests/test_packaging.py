"""Packaging: torch ranges + exact pins in constraints.txt, optional extras with clear errors, LICENSE."""

import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ranges_pins_extras_license():
    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    deps = proj["dependencies"]
    assert "torch>=2.13,<3" in deps and not any(d.startswith(("torch==", "torchvision==")) for d in deps)
    assert not any(d.startswith(("open-clip", "dlib", "face_recognition")) for d in deps)
    extras = proj["optional-dependencies"]
    assert any(d.startswith("open-clip-torch") for d in extras["clip"])
    assert {d.split(">")[0] for d in extras["dlib"]} == {"dlib-bin", "face_recognition_models"}
    pins = dict(ln.split("==") for ln in (ROOT / "constraints.txt").read_text().splitlines()
                if ln and not ln.startswith("#"))
    assert pins["torch"] == "2.14.1" and pins["torchvision"] == "0.29.1"
    named = {d.split(">")[0].split("=")[0].split("<")[0].strip().lower().replace("_", "-")
             for d in deps + extras["clip"] + extras["dlib"]}
    assert named <= {k.lower().replace("_", "-") for k in pins}, named - set(pins)
    assert "-c constraints.txt -e '.[test,clip,dlib]'" in (ROOT / "install.sh").read_text()
    assert "Copyright (c) 2026 the mi-lego authors" in (ROOT / "LICENSE").read_text()


def test_missing_extra_names_it(monkeypatch):
    from mi_lego.encoders.clip import cached_weights
    from mi_lego.errors import MissingExtraError

    monkeypatch.setitem(sys.modules, "open_clip", None)  # import open_clip -> ImportError
    with pytest.raises(MissingExtraError, match=r"mi-lego\[clip\]"):
        cached_weights("ViT-B-32", "openai")
    from mi_lego.encoders import dlib_resnet

    monkeypatch.setitem(sys.modules, "dlib", None)
    with pytest.raises(MissingExtraError, match=r"mi-lego\[dlib\]"):
        dlib_resnet.import_extra("dlib", "dlib")
