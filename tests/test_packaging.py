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
    from mi_lego.image_encoders.clip import cached_weights
    from mi_lego.errors import MissingExtraError

    monkeypatch.setitem(sys.modules, "open_clip", None)  # import open_clip -> ImportError
    with pytest.raises(MissingExtraError, match=r"mi-lego\[clip\]"):
        cached_weights("ViT-B-32", "openai")
    from mi_lego.image_encoders import dlib_resnet

    monkeypatch.setitem(sys.modules, "dlib", None)
    with pytest.raises(MissingExtraError, match=r"mi-lego\[dlib\]"):
        dlib_resnet.import_extra("dlib", "dlib")


def test_every_package_is_listed_and_the_data_folders_map_into_the_package():
    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "mi_lego").rglob("__init__.py")
             if "__pycache__" not in p.parts}
    assert found <= set(setup["packages"]), found - set(setup["packages"])
    assert setup["package-dir"] == {"mi_lego.data.scenes": "scenes", "mi_lego.data.styles": "styles",
                                    "mi_lego.data.configs": "configs"}
    for pkg, folder in setup["package-dir"].items():
        assert pkg in setup["packages"] and (ROOT / folder / "__init__.py").is_file()


def test_package_data_is_found_through_importlib_resources(tmp_path, monkeypatch):
    import importlib.resources

    from mi_lego import resources

    monkeypatch.chdir(tmp_path)  # nothing depends on the working directory
    assert Path(str(importlib.resources.files("mi_lego.data.scenes"))) == resources.scenes_dir()
    assert resources.scene("scenes/eval.xml").is_file() and resources.scene("eval") == resources.scene("eval.xml")
    assert resources.config("configs/finetune.toml").is_file()
    assert {p.parent.name for p in resources.styles_dir().glob("*/recipe.toml")} >= {"caricature", "big_eyes"}
    assert resources.config_file("configs/finetune.toml") == resources.config("finetune")
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "finetune.toml").write_text("")  # a file of the user's own wins
    assert resources.config_file("configs/finetune.toml") == Path("configs/finetune.toml")
    assert resources.ASSETS.is_relative_to(resources.PACKAGE) and (resources.ASSETS / "ds_ict_head").is_dir()


def test_config_paths_resolve_against_the_config_file(tmp_path, monkeypatch):
    from mi_lego.config import load_config
    from mi_lego.lego.finetune import FinetuneConfig, resolve_ds_path
    from mi_lego.resources import ASSETS, scene

    from mi_lego.image_encoders.training import EncoderTrainConfig

    monkeypatch.chdir(tmp_path)
    shipped = load_config(FinetuneConfig, "configs/finetune.toml")  # the default config, from any folder
    assert resolve_ds_path(shipped.ds).is_file()
    assert resolve_ds_path("ds_ict_head") == ASSETS / "ds_ict_head" / "model.pt"  # a shipped D_S by name
    enc = load_config(EncoderTrainConfig, "configs/render_encoder.toml")  # rig = "../scenes/encoder.xml"
    assert Path(enc.rig) == scene("encoder").resolve()  # relative to the shipped config's own folder
    own = tmp_path / "mine"
    (own / "rigs").mkdir(parents=True)
    (own / "rigs" / "r.xml").write_text("<scene/>")
    (own / "ex").mkdir()
    (own / "ft.toml").write_text('rig = "rigs/r.xml"\nstyle = "ex"\nds = "ds_ict_head"\nencoder = "embedded"\n')
    cfg = load_config(FinetuneConfig, own / "ft.toml", {"res": 16})
    assert cfg.rig == str(own / "rigs" / "r.xml") and cfg.style == str(own / "ex")  # next to the file
    assert cfg.ds == "ds_ict_head" and cfg.encoder == "embedded"  # a shipped name, and not a path field
    # overrides are the shell's: kept as typed
    assert load_config(FinetuneConfig, own / "ft.toml", {"rig": "rigs/r.xml"}).rig == "rigs/r.xml"
