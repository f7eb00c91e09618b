"""User files that torch.load reads: loaded with weights_only=True everywhere, refused in one line.

A crafted file whose unpickling would create a marker file never runs (library loaders and
every CLI path); a corrupt, truncated or crafted file on a CLI path ends in exit 2 and one
line naming the file, without a traceback or torch's advice to load the file unsafely.
"""

from __future__ import annotations

import os
import pickle
import subprocess
from pathlib import Path

import pytest
import torch

import mi_lego
from mi_lego.cli import main
from mi_lego.errors import CheckpointError, MiLegoError

REPO = Path(__file__).resolve().parents[1]
ASSETS = Path(mi_lego.__file__).resolve().parent / "assets"
DS, MAGE_PT, ENC, DT = (ASSETS / "ds_ict_head" / "model.pt", ASSETS / "mage" / "mage.pt",
                        ASSETS / "render_encoder" / "encoder.pt", ASSETS / "styles" / "caricature" / "D_T.pt")


class _Evil:
    """Unpickling this creates the marker file (what a malicious checkpoint could do, and worse)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def make_bad(kind: str, path: Path, real: Path, marker: Path) -> Path:
    """Write a bad ``path``: ``random`` bytes, ``truncated`` copy of ``real``, ``crafted``
    torch.save file, ``pickle`` (a bare crafted pickle)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "random":
        path.write_bytes(os.urandom(4096))
    elif kind == "truncated":
        data = real.read_bytes()
        path.write_bytes(data[:len(data) // 2])
    elif kind == "crafted":
        torch.save({"format": "mi-lego-checkpoint", "state_dict": _Evil(marker)}, path)
    else:
        path.write_bytes(pickle.dumps(_Evil(marker)))
    return path


@pytest.fixture
def marker(tmp_path):
    m = tmp_path / "PWNED"
    yield m
    assert not m.exists(), "the crafted file ran code"


def _refused(e: object, path: Path) -> None:
    msg = str(e)
    assert str(path) in msg and "not a mi-lego checkpoint" in msg and "refused" in msg
    assert "weights_only" not in msg and "\n" not in msg


# ----------------------------------------------------------------------------- library loaders


def _library_loaders():
    from mi_lego.mage import load_mage
    from mi_lego.mage.train import attach_base_to_checkpoint, load_base
    from mi_lego.image_encoders import get_encoder
    from mi_lego.nets import load_checkpoint, read_checkpoint
    from mi_lego.lego.stylize import load_style

    return {
        "load_checkpoint": load_checkpoint, "read_checkpoint": read_checkpoint, "load_style": load_style,
        "load_style folder": lambda p: load_style(p.parent), "load_mage": load_mage, "load_base": load_base,
        "embedded encoder": lambda p: get_encoder(f"embedded:{p}"),
        "attach_base (MAGE)": lambda p: attach_base_to_checkpoint(p, DS, p.with_name("out.pt")),
    }


@pytest.mark.parametrize("kind", ["crafted", "pickle"])
@pytest.mark.parametrize("name", list(_library_loaders()))
def test_library_loaders_refuse_crafted_files(tmp_path, marker, name, kind):
    bad = make_bad(kind, tmp_path / "d" / ("D_T.pt" if "folder" in name else "x.pt"), DT, marker)
    with pytest.raises(CheckpointError) as e:
        _library_loaders()[name](bad)
    _refused(e.value, bad)


def test_training_resumes_refuse_crafted_files(tmp_path, marker, head_model):
    """pretrain, its linear init, the render-encoder trainer and train-mage, in-process (finetune and
    the rest: the CLI tests below)."""
    from mi_lego.mage.train import TrainMageConfig, run_train_mage
    from mi_lego.image_encoders.training import EncoderTrainConfig, train_render_encoder
    from mi_lego.nets import NetConfig, SurfaceDeformationNet
    from mi_lego.train import PretrainConfig, run_pretrain
    from mi_lego.train.linear_init import linear_basis_init

    net = NetConfig(z_shape=100, z_exp=53, shape_hidden=[128], exp_hidden=[64], width=16, n_hidden=1,
                    conditioning="film_out", film_hidden=16)
    enc = EncoderTrainConfig(rig=str(REPO / "scenes" / "encoder.xml"), steps=1, res=16, spp=1,
                             arch={"dim": 8, "widths": [8], "size": 16})
    runs = {
        "pretrain": ("ckpt_last.pt", lambda out: run_pretrain(
            PretrainConfig(steps=2, net=net, progress=False, n_eval=0), out, resume=True, face=head_model)),
        "linear init": ("init_ckpt.pt", lambda out: linear_basis_init(
            SurfaceDeformationNet(net), head_model, steps=1, checkpoint=out / "init_ckpt.pt", resume=True)),
        "render encoder": ("checkpoint.pt", lambda out: train_render_encoder(enc, out, resume=True,
                                                                             log=lambda *_: None)),
        "train-mage": ("ckpt_last.pt", lambda out: run_train_mage(
            TrainMageConfig(progress=False), out, resume=True, base=SurfaceDeformationNet(net))),
    }
    for name, (file, run) in runs.items():
        bad = make_bad("crafted", tmp_path / name / file, DT, marker)
        with pytest.raises(CheckpointError) as e:
            run(bad.parent)
        _refused(e.value, bad)


def test_train_render_encoder_script_resume_is_one_line(tmp_path, marker):
    import sys

    bad = make_bad("crafted", tmp_path / "run" / "checkpoint.pt", DT, marker)
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "train_render_encoder.py"), "--out", str(bad.parent),
                        "--resume", "--steps", "1", "--set", "res=16", "--set", "spp=1"],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    _refused(r.stderr.strip(), bad)


def test_clip_weights_refuse_crafted_files(tmp_path, marker):
    pytest.importorskip("open_clip")
    from mi_lego.image_encoders import EncoderError, get_encoder

    bad = make_bad("crafted", tmp_path / "clip.pt", DT, marker)
    with pytest.raises(EncoderError) as e:
        get_encoder(f"clip:ViT-S-32:{bad}")
    assert str(bad) in str(e.value) and "refused" in str(e.value) and "weights_only" not in str(e.value)


def test_npz_files_with_pickled_objects_are_refused(tmp_path, marker, head_model):
    """The face-model data and the operator cache are npz files read with allow_pickle off."""
    import numpy as np

    from mi_lego.mage.operators import content_hash, get_operators
    from mi_lego.face import DataNotFoundError, FaceModel

    evil = np.array([_Evil(marker)], dtype=object)
    np.savez(tmp_path / "ict_face_model_head11248_f32.npz", neutral=evil, faces=evil)
    with pytest.raises(DataNotFoundError, match="not a readable"):
        FaceModel("head", tmp_path)
    v, f = np.random.default_rng(0).random((4, 3)), np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    cached = tmp_path / "ops" / f"{content_hash(v, f, 2)}.npz"
    cached.parent.mkdir()
    np.savez(cached, mass=evil)
    assert get_operators(v, f, k_eig=2, cache_dir=cached.parent).n_verts == 4  # recomputed, nothing ran
    assert "evecs" in np.load(cached).files  # and the entry rewritten


def test_wrong_content_is_a_checkpoint_error(tmp_path):
    """Loadable files of another kind: a clear CheckpointError / StyleError, not a KeyError."""
    from mi_lego.mage import load_mage
    from mi_lego.image_encoders import get_encoder
    from mi_lego.lego.stylize import StyleError, load_style

    with pytest.raises(CheckpointError, match="not MAGE"):
        load_mage(DS)
    with pytest.raises(StyleError, match="not a fine-tuned D_T"):
        load_style(MAGE_PT)
    with pytest.raises(CheckpointError, match="unexpected content"):
        get_encoder(f"embedded:{DT}")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="not a mi-lego checkpoint"):
        load_style(tmp_path / "list.pt")
    assert issubclass(StyleError, MiLegoError) and issubclass(CheckpointError, MiLegoError)


def test_house_rule_no_unsafe_loads_in_tracked_files():
    rule = r"weights_only *= *False|allow_pickle *= *True|pickle\.loads?\("
    r = subprocess.run(["git", "grep", "--untracked", "-n", "-E", rule, "--", "*.py"], cwd=REPO, capture_output=True,
                       text=True)
    if r.returncode not in (0, 1):
        pytest.skip("not a git checkout")
    assert r.stdout == ""


def test_every_user_error_class_derives_from_mi_lego_error():
    from mi_lego.cli import CLIError
    from mi_lego.config import ConfigError
    from mi_lego.mage.operators import OperatorError
    from mi_lego.image_encoders import EncoderError
    from mi_lego.image_encoders.dlib_resnet import DlibFormatError
    from mi_lego.eval.dlib_id import DlibUnavailable
    from mi_lego.face import DataNotFoundError, FaceModelError
    from mi_lego.mesh import MeshError
    from mi_lego.render.errors import RenderError
    from mi_lego.lego.exemplars import ExemplarError
    from mi_lego.lego.stylize import StyleError

    for cls in (CLIError, ConfigError, OperatorError, EncoderError, DlibFormatError, DlibUnavailable,
                DataNotFoundError, FaceModelError, MeshError, RenderError, ExemplarError, StyleError,
                CheckpointError):
        assert issubclass(cls, MiLegoError), cls
    assert mi_lego.MiLegoError is MiLegoError


# ----------------------------------------------------------------------------- CLI paths


def _cli_cases(t: Path, target: Path) -> dict:
    """name -> (real file to truncate, where the bad file goes, argv using it)."""
    cfg = REPO / "configs"
    ft = ["finetune", "--config", str(cfg / "finetune_paper.toml"), "--style", "caricature", "--out", str(t / "ft"),
          "--no-progress"]
    anim = ["--target", "identity:0", "--out", str(t / "o")]
    return {
        "pretrain --resume": (DT, t / "pt" / "ckpt_last.pt", lambda f: [
            "pretrain", "--config", str(cfg / "pretrain.toml"), "--out", str(t / "pt"), "--resume", "--no-progress"]),
        "finetune --resume": (DT, t / "ft" / "checkpoint.pt", lambda f: ft + ["--resume"]),
        "finetune --ds": (DS, t / "ds.pt", lambda f: ft + ["--ds", str(f)]),
        "finetune --ds folder": (DS, t / "dsdir" / "model.pt", lambda f: ft + ["--ds", str(f.parent)]),
        "finetune --encoder": (ENC, t / "enc.pt", lambda f: ft + ["--encoder", f"embedded:{f}"]),
        "fit --mage": (MAGE_PT, t / "m.pt", lambda f: ["fit", str(target), "--mage", str(f)]),
        "stylize --mage": (MAGE_PT, t / "m.pt", lambda f: [
            "stylize", str(target), "--style", "caricature", "--mage", str(f), "--out", str(t / "o.obj")]),
        "stylize --style": (DT, t / "s.pt", lambda f: ["stylize", str(target), "--style", str(f), "--out",
                                                       str(t / "o.obj")]),
        "stylize --style folder": (DT, t / "style" / "D_T.pt", lambda f: [
            "stylize", str(target), "--style", str(f.parent), "--out", str(t / "o.obj")]),
        "animate --style": (DT, t / "s.pt", lambda f: [
            "animate", "--style", str(f), "--expressions", "jawOpen=0:1", "--frames", "2", "--no-render"] + anim),
        "interpolate --styles": (DT, t / "s.pt", lambda f: ["interpolate", "--styles", "caricature", str(f)] + anim),
        "score --encoder": (ENC, t / "enc" / "encoder.pt", lambda f: [
            "score", str(target), "--exemplar", str(target), "--targets", str(target), "--encoder",
            f"embedded:{f.parent}"]),
        "encode --model": (MAGE_PT, t / "m.pt", lambda f: ["encode", str(target), "--model", str(f)]),
        "train-mage --base": (DS, t / "ds.pt", lambda f: ["train-mage", "--base", str(f), "--out", str(t / "tm")]),
        "train-mage --resume": (DT, t / "tm" / "ckpt_last.pt", lambda f: [
            "train-mage", "--base", str(DS), "--out", str(t / "tm"), "--resume", "--no-progress"]),
    }


CLI_CASES = list(_cli_cases(Path("."), Path(".")))


@pytest.fixture(scope="module")
def target_mesh(tmp_path_factory, head_model):
    from mi_lego.mesh import save_mesh

    return save_mesh(tmp_path_factory.mktemp("target") / "face.obj", head_model.neutral, head_model.faces)


@pytest.mark.parametrize("kind", ["random", "truncated", "crafted"])
@pytest.mark.parametrize("case", CLI_CASES)
def test_cli_bad_checkpoint_is_one_line(tmp_path, marker, target_mesh, capsys, recwarn, case, kind):
    real, where, argv = _cli_cases(tmp_path, target_mesh)[case]
    bad = make_bad(kind, where, real, marker)
    assert main(argv(bad)) == 2
    out = capsys.readouterr()
    err = out.err.strip()
    assert err.count("\n") == 0 and err.startswith("mi-lego ") and ": error: " in err, err
    assert str(bad) in err and "not a mi-lego checkpoint" in err, err
    for text in (err, out.out, *(str(w.message) for w in recwarn)):
        assert "weights_only" not in text and "Traceback" not in text


def test_cli_resume_of_a_checkpoint_without_resume_state(tmp_path, capsys):
    """A valid checkpoint of the wrong kind on --resume (a shipped D_S has no optimizer state)."""
    (tmp_path / "pt").mkdir()
    (tmp_path / "pt" / "ckpt_last.pt").write_bytes(DS.read_bytes())
    assert main(["pretrain", "--config", str(REPO / "configs" / "pretrain.toml"), "--out", str(tmp_path / "pt"),
                 "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no resume state" in err and "ckpt_last.pt" in err, err
