"""Fixtures for the render tests (importable by users' own conftest.py the same way)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from mi_lego.testing import drjit_reset, render_matches  # noqa: F401  (fixtures)

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "scenes"
REFS = Path(__file__).resolve().parent / "refs"

# failing Z-tests write their EXRs here (absolute: some tests chdir into temporary folders)
os.environ.setdefault("MI_LEGO_RENDER_FAILURES", str(ROOT / "tests" / "_render_failures"))


@pytest.fixture(autouse=True)
def _fresh_drjit(drjit_reset):  # noqa: F811
    """Every render test starts with 2 Dr.Jit threads and empty kernel / allocation caches."""
    yield


@pytest.fixture(scope="session")
def narrow_face():
    """The 6,706-vertex ICT FaceModel (skips when the ICT-FaceKit data is not installed)."""
    from mi_lego.face import DataNotFoundError, FaceModel

    try:
        return FaceModel("narrow")
    except DataNotFoundError as e:
        pytest.skip(f"ICT-FaceKit data not available: {e}")


@pytest.fixture(scope="session")
def sphere():
    """642-vertex icosphere (radius 0.3 at the level-0 target): verts float32 (1, V, 3), faces int64."""
    import torch
    from mi_lego.testing import icosphere

    v, f = icosphere(3)
    return torch.from_numpy(v)[None], f


@pytest.fixture(scope="session")
def small_sphere():
    """162-vertex icosphere for gradient tests."""
    import torch
    from mi_lego.testing import icosphere

    v, f = icosphere(2)
    return torch.from_numpy(v)[None], f
