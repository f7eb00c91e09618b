"""Small shared objects for the encoder tests: a tiny random D_S and a tiny MAGE."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[2]


def tiny_ds():
    from mi_lego.nets import NetConfig, SurfaceDeformationNet

    torch.manual_seed(0)
    net = SurfaceDeformationNet(NetConfig(width=16, n_hidden=1, shape_hidden=[32], exp_hidden=[16], film_hidden=16))
    with torch.no_grad():  # a visible (random) deformation instead of the zero-initialised identity
        net.deform.out.weight.normal_(0, 0.02)
    return net.eval()


@pytest.fixture(scope="session")
def small_mesh(narrow_model):
    """The narrow face simplified to ~700 vertices: verts float32 (V, 3), faces int64."""
    from mi_lego.mesh import simplify

    return simplify(narrow_model.neutral.numpy(), narrow_model.faces.numpy(), 0.1)


@pytest.fixture(scope="session")
def tiny_mage(narrow_model):
    from mi_lego.mage import MAGE, MageConfig

    torch.manual_seed(0)
    m = MAGE(MageConfig(width=16, k_eig=12, id_blocks=1, exp_blocks=2, id_code=8, exp_code=8, hidden=16,
                        max_verts=500, n_ref=1500))
    m.set_reference(narrow_model.neutral.numpy(), narrow_model.faces.numpy())
    return m.eval()


def _posed(model, seed: int) -> np.ndarray:
    with torch.no_grad():
        return model(model.sample_identity(1, seed=seed), model.sample_expression(1, seed=seed))[0].numpy()


@pytest.fixture(scope="session")
def posed():
    """``posed(face_model, seed) -> verts float32 (V, 3)``: a random face of that model."""
    return _posed


@pytest.fixture(scope="session")
def ds_tiny():
    return tiny_ds()
