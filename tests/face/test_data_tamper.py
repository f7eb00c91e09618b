"""Damaged face-model data: one-line errors naming the data file (tests tamper with a copy)."""

import json
import shutil

import numpy as np
import pytest

from mi_lego.cli import main
from mi_lego.face import DataNotFoundError, FaceModel, FaceModelError
from mi_lego.face.data import MODEL_FILES

NPZ = MODEL_FILES["narrow"]


@pytest.fixture
def copy(tmp_path, data_folder):
    dst = tmp_path / "ict"
    shutil.copytree(data_folder, dst)
    for p in dst.iterdir():
        p.chmod(0o644)
    return dst


def _rewrite(folder, **changes):
    with np.load(folder / NPZ) as z:
        arrays = {k: z[k] for k in z.files}
    for k, f in changes.items():
        arrays[k] = f(arrays[k])
    np.savez(folder / NPZ, **arrays)
    (folder / "SHA256SUMS.txt").unlink()  # a consistent but wrong conversion: content checks alone


def test_checksums_verify_and_load(copy, capsys):
    assert main(["data", "info", "--data", str(copy), "--verify"]) == 0
    assert "files ok" in capsys.readouterr().out
    data = (copy / NPZ).read_bytes()
    (copy / NPZ).write_bytes(data[: len(data) // 2])  # truncated
    assert main(["data", "info", "--data", str(copy), "--verify"]) == 2
    err = capsys.readouterr().err
    assert f"{copy / NPZ} differs" in err and "Traceback" not in err and err.count("\n") == 1
    with pytest.raises(DataNotFoundError, match=f"{NPZ}: does not match its SHA256SUMS"):
        FaceModel("narrow", copy)
    (copy / "SHA256SUMS.txt").unlink()  # no checksums: the load itself names the file
    with pytest.raises(DataNotFoundError, match=f"{NPZ}: not a readable ICT-FaceKit npz"):
        FaceModel("narrow", copy)


@pytest.mark.parametrize("key,change,match", [
    ("identity", lambda a: a[:, :100], "array 'identity' has shape"),
    ("faces", lambda a: a[:, :2], "array 'faces' has shape"),
    ("neutral", lambda a: np.where(np.arange(len(a))[:, None] == 7, np.nan, a).astype(a.dtype), "NaN"),
])
def test_bad_arrays_name_the_npz(copy, key, change, match):
    _rewrite(copy, **{key: change})
    with pytest.raises(FaceModelError, match=match) as e:
        FaceModel("narrow", copy)
    assert NPZ in str(e.value)


def test_nan_data_blamed_on_data_not_output(copy, tmp_path, capsys, monkeypatch):
    _rewrite(copy, neutral=lambda a: np.where(np.arange(len(a))[:, None] == 7, np.nan, a).astype(a.dtype))
    monkeypatch.setenv("MI_LEGO_DATA", str(copy))
    assert main(["sample", "--region", "narrow", "--out", str(tmp_path / "out.obj")]) == 2
    err = capsys.readouterr().err
    assert NPZ in err and "out.obj" not in err


@pytest.mark.parametrize("text,match", [
    ("{not json", "not ICT-FaceKit's landmark file"),
    (json.dumps({"other": []}), "no key"),
    (json.dumps({"idx_to_landmark_verts": list(range(67)) + [10 ** 6]}), "outside 0..6705"),
])
def test_bad_landmark_file(copy, text, match):
    (copy / "vertex_indices.json").write_text(text)
    (copy / "SHA256SUMS.txt").unlink()
    with pytest.raises(FaceModelError, match=match) as e:
        FaceModel("narrow", copy)
    assert "vertex_indices.json" in str(e.value)
