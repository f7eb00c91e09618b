"""The Table 1 judges on hand-made displacements: exact, nothing, opposite, and units."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mi_lego.eval import judges
from tests.conftest import face_model


@pytest.fixture(scope="module")
def model():
    return face_model("head")


@pytest.fixture(scope="module")
def masks(model):
    return judges.region_masks(model)


def test_region_masks_are_on_the_surface_and_named_regions_are_distinct(masks):
    surf = masks["surface"]
    for name in ("face", "eyes", "nose", "mouth", "jaw", "cranium"):
        assert masks[name].any(), name
        assert not (masks[name] & ~surf).any(), f"{name} leaves the head surface"
    assert not (masks["jaw"] & masks["mouth"]).any()
    assert not (masks["cranium"] & masks["eyes"]).any()


def test_style_fraction_exact_nothing_opposite():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    assert judges.style_fraction(d, d) == pytest.approx(1.0)
    assert judges.style_fraction(np.zeros_like(d), d) == pytest.approx(0.0)
    assert judges.style_fraction(-d, d) == pytest.approx(-1.0)
    assert judges.style_fraction(0.5 * d, d) == pytest.approx(0.5)
    mask = np.arange(500) < 100
    half = d.copy()
    half[100:] = 0  # wrong only outside the mask
    assert judges.style_fraction(half, d, mask) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="moves nothing"):
        judges.style_fraction(d, np.zeros_like(d))


def test_gt_error_is_in_percent_of_the_diagonal(model, masks):
    v = model.neutral.numpy()
    diag = judges.diagonal(v)
    assert diag == pytest.approx(2.0, rel=1e-3)
    shifted = v + np.array([0.01, 0.0, 0.0], np.float32)  # 0.5 % of the 2.0 diagonal everywhere
    e = judges.gt_error(shifted, v, {"face": masks["face"], "none": np.zeros(len(v), bool)}, diag)
    assert e["face_mean"] == pytest.approx(0.5, rel=1e-3)
    assert e["face_p95"] == pytest.approx(0.5, rel=1e-3)
    assert np.isnan(e["none_mean"])


def test_normal_error_degrees(model, masks):
    v = model.neutral.numpy()
    f = model.faces
    assert judges.normal_error(v, v, f, masks["face"]) == pytest.approx(0.0, abs=1e-3)
    a = np.radians(10.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]], np.float32)
    from mi_lego.mesh import vertex_normals

    # a rotation turns each normal n by arccos(n . R n): 10 degrees where n is normal to the axis
    n = vertex_normals(torch.from_numpy(v)[None], f)[0].numpy()[masks["face"]].astype(np.float64)
    expected = np.degrees(np.arccos(np.clip((n * (n @ R.T.astype(np.float64))).sum(1), -1, 1))).mean()
    got = judges.normal_error(v @ R.T, v, f, masks["face"])
    assert got == pytest.approx(expected, abs=0.01) and 5.0 < got <= 10.0


def test_moved_mask_and_spearman():
    d = np.zeros((10, 3))
    d[:3, 0] = [1.0, 0.5, 0.01]
    assert judges.moved_mask(d).tolist() == [True, True] + [False] * 8
    assert judges.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert judges.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert np.isnan(judges.spearman([1, 2], [1, 2]))


def test_expression_ratios_of_a_net_against_itself_and_a_damped_copy(model):
    """D_S against itself is exactly 1; a net whose expression code is halved damps every shape."""
    from mi_lego.eval.table1 import _ds

    ds = _ds()
    ids = model.sample_identity(1, 3, 0.8)
    pts = model.neutral[:2000]
    r = judges.expression_ratios(ds, ds, ids, pts, model.n_expression)
    np.testing.assert_allclose(r, 1.0, rtol=1e-6)

    class Damped(torch.nn.Module):  # the same net, expression weights halved
        def __init__(self, net):
            super().__init__()
            self.net = net

        def latent(self, identity, expression):
            return self.net.latent(identity, 0.5 * expression)

        def deform_points(self, points, z):
            return self.net.deform_points(points, z)

    damped = judges.expression_ratios(Damped(ds), ds, ids, pts, model.n_expression)
    moving = judges.expression_amplitude(ds, ids, pts, model.n_expression) > 1.0
    assert (damped[moving] < 0.9).all() and (damped[moving] > 0.2).all()
    gaps = judges.lip_gaps(ds, ids, model.neutral, model)
    assert gaps[0] < gaps[1] < gaps[2]
