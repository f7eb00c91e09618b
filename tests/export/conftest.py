"""Fixtures of the export tests: two exports made once per session (the D_T evaluations of a rig
take ~10-20 s on two cores), the tools' availability."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest



@pytest.fixture(scope="session")
def model():
    from tests.conftest import face_model  # the session's one head model (tests/conftest.py sets the data)

    return face_model("head")


def nonlinear_style():
    """big_eyes with its FiLM read-out perturbed, named ``big_eyes``: a D_T whose expressions are
    *not* linear, so the export has something to bake. (The shipped D_T are exactly linear in the
    expression, D_T - D_S being one field: their morph targets are exact and need no bake.)"""
    import copy

    import torch

    from mi_lego.lego.stylize import Style, load_style

    st = load_style("big_eyes")
    net = copy.deepcopy(st.net)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        w = net.deform.film[2].weight
        w.add_(0.02 * torch.randn(w.shape, generator=g))
    return Style(net.eval(), "big_eyes", dict(st.meta), st.path)


@pytest.fixture(scope="session")
def exports(tmp_path_factory, model):
    """``glb``: big_eyes (:func:`nonlinear_style`) on identity:0, head template, the demo clip, baked; ``gltf``: D_S (no
    style), albedo texture, no clip, no pairs; their reports."""
    from PIL import Image

    from mi_lego.export import export_face

    d = tmp_path_factory.mktemp("export")
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(d / "albedo.png")
    style = nonlinear_style()
    rep = export_face(d / "big_eyes.glb", style, "identity:0", bake=True, model=model)
    rep2 = export_face(d / "plain.gltf", None, "identity:1", albedo=d / "albedo.png", clip=None, pairs=(), model=model)
    return {"dir": d, "glb": d / "big_eyes.glb", "gltf": d / "plain.gltf", "report": rep, "report_gltf": rep2,
            "style": style,
            "albedo": d / "albedo.png"}


def validator_or_skip():
    from mi_lego.export.validate import validator_available

    why = validator_available()
    if why:
        pytest.skip(f"glTF-Validator not available: {why}")


def chromium_or_skip() -> str:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    exe = os.environ.get("MI_LEGO_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not exe:
        pytest.skip("no Chromium browser installed (apt-get install -y chromium, or scripts/install_web_tools.sh); "
                    "set MI_LEGO_CHROMIUM to use another one")
    return exe
