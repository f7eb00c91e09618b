"""Fixtures of the LeGO tests: a tiny D_S, a tiny render encoder, the face model (session-wide)."""

import os

import pytest
import torch

os.environ.setdefault("MI_LEGO_DATA", "/work/shared/ict_facekit")


def tiny_ds(seed: int = 0):
    """A small random D_S (identity deformation at init: its output layer is zero)."""
    from mi_lego.nets import NetConfig, SurfaceDeformationNet

    torch.manual_seed(seed)
    cfg = NetConfig(z_shape=16, z_exp=8, shape_hidden=[16], exp_hidden=[8], width=16, n_hidden=1,
                    conditioning="film_out", film_hidden=16)
    return SurfaceDeformationNet(cfg).eval()


def tiny_encoder():
    from mi_lego.image_encoders.embedded import EmbeddedEncoder, RenderEncoderNet

    torch.manual_seed(0)
    enc = EmbeddedEncoder(RenderEncoderNet(dim=16, widths=(8, 8), size=32), name="tiny")
    for p in enc.parameters():
        p.requires_grad_(False)
    return enc.eval()


@pytest.fixture(scope="session")
def face():
    from mi_lego.face import FaceModel

    try:
        return FaceModel("head")
    except Exception as e:  # no data on this machine
        pytest.skip(f"ICT-FaceKit data not available: {e}")


@pytest.fixture(scope="session")
def exemplar(face, tmp_path_factory):
    """The big_eyes style regenerated into a temp folder."""
    from mi_lego.lego.exemplars import STYLE_ROOT, sculpt_recipe

    return sculpt_recipe(STYLE_ROOT / "big_eyes" / "recipe.toml", tmp_path_factory.mktemp("big_eyes"), face)


@pytest.fixture
def make_ds():
    """``make_ds(seed) -> tiny D_S``."""
    return tiny_ds


@pytest.fixture
def encoder():
    return tiny_encoder()
