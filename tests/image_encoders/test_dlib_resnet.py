"""The torch port of dlib's face-recognition ResNet against dlib itself, on real renders."""

import numpy as np
import pytest
import torch

dlib = pytest.importorskip("dlib", reason="the dlib port is checked against dlib-bin (a project dependency)")

from mi_lego.image_encoders.dlib_resnet import (  # noqa: E402
    DifferentiableDlibID, DlibFormatError, chip_grid, default_weights, load_dlib_resnet)
from mi_lego.eval.dlib_id import DlibIdentity, to_uint8_srgb  # noqa: E402


@pytest.fixture(scope="module")
def renders(head_model):
    """Two faces, front view, 160 px, linear radiance (2, H, W, 3)."""
    from mi_lego.render import Renderer

    r = Renderer("scenes/encoder.xml", head_model.faces, res=160, spp=4, threads=2)
    with torch.no_grad():
        img = r(head_model(head_model.sample_identity(2, seed=3)))
    return img[:, list(r.view_ids).index("front")]


@pytest.fixture(scope="module")
def found(renders):
    """dlib's own pipeline on the renders: (uint8 images, chip details, chips, descriptors)."""
    d = DlibIdentity()
    out = []
    for im in renders.numpy():
        img = to_uint8_srgb(im)
        shape = d.landmarks(img)
        det = dlib.get_face_chip_details(shape, size=150, padding=0.25)
        chip = dlib.get_face_chip(img, shape, size=150, padding=0.25)
        out.append((img, det, chip, np.asarray(d.net.compute_face_descriptor(chip))))
    return out


def test_port_matches_dlib_on_the_same_chips(found):
    net = load_dlib_resnet()
    chips = torch.tensor(np.stack([c for _, _, c, _ in found]), dtype=torch.float32).permute(0, 3, 1, 2)
    with torch.no_grad():
        ours = net(chips).double().numpy()
    ref = np.stack([r for *_, r in found])
    # float32 convolutions in another order: agreement to float precision (descriptors have norm ~1.3)
    assert np.abs(ours - ref).max() < 1e-4
    assert np.linalg.norm(ref[0] - ref[1]) > 0.1  # and the two faces differ


def test_chip_grid_reproduces_dlibs_chip(found):
    img, det, chip, _ = found[0]
    grid = chip_grid(det, img.shape[0], img.shape[1])
    x = torch.tensor(img, dtype=torch.float32).permute(2, 0, 1)[None]
    ours = torch.nn.functional.grid_sample(x, grid[None], mode="bilinear", align_corners=False)[0]
    diff = np.abs(ours.permute(1, 2, 0).numpy() - chip.astype(np.float32))
    inside = diff[20:-20, 20:-20]  # away from the image border (dlib and grid_sample pad alike, but round)
    assert inside.max() <= 1.0 + 1e-3  # uint8 rounding only


def test_differentiable_descriptor_matches_and_has_gradients(renders, found):
    did = DifferentiableDlibID()
    images = renders.clone().requires_grad_(True)
    grids = did.align(images)
    desc = did(images, grids)
    ref = torch.tensor(np.stack([r for *_, r in found]), dtype=torch.float32)
    # the only difference from dlib's pipeline: chips are not rounded to uint8
    assert (desc - ref).norm(dim=1).max() < 0.05
    (desc[0] - desc[1]).square().sum().backward()
    g = images.grad
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    with pytest.raises(ValueError, match="no face"):
        did.align(torch.full((1, 160, 160, 3), 0.5))


def test_bad_weight_files_give_one_clear_error(tmp_path):
    data = default_weights().read_bytes()
    bad = tmp_path / "truncated.dat"
    bad.write_bytes(data[:len(data) // 2])
    with pytest.raises(DlibFormatError):
        load_dlib_resnet(bad)
    header = data.index(b"\x01\x05con_4") + 7  # the first tensor's packed header
    bad.write_bytes(data[:header + 3])
    with pytest.raises(DlibFormatError):
        load_dlib_resnet(bad)
    other = tmp_path / "other.dat"
    other.write_bytes(b"\x01\x05con_4" + data[:1000])
    with pytest.raises(DlibFormatError):
        load_dlib_resnet(other)
