"""The ground-truth style benchmark: eight styles outside the identity span, forms, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from mi_lego.eval import benchmark as B
from mi_lego.lego.exemplars import ExemplarError
from tests.conftest import face_model


@pytest.fixture(scope="module")
def model():
    return face_model("head")


def test_eight_styles_each_move_the_face_outside_the_identity_span(model):
    from mi_lego.lego.exemplars import ensure_style

    assert len(B.STYLES) == 8 and len(set(B.STYLES)) == 8
    for s in B.STYLES:
        ex = ensure_style(s, model)
        r = B.span_residual(ex.mt, model, ex.expression)
        assert r["max_pct"] >= 0.5, (s, r)  # the benchmark's bar: 0.5 % of the diagonal


def test_ground_truth_on_a_held_out_face_moves_the_right_region(model):
    import torch

    from mi_lego.eval.judges import region_masks

    faces = B.benchmark_faces(model, n=len(B.EXPRESSIONS))  # every expression of the list is valid
    assert len(faces) == 2 * len(B.EXPRESSIONS) and all(f["expression"].sum() > 0 for f in faces[1::2])
    f = faces[0]
    v = model(f["identity"][None], f["expression"][None])[0].numpy()
    gt = B.ground_truth("big_eyes", v, model)
    d = np.linalg.norm(gt - v, axis=1)
    m = region_masks(model)
    assert d[m["eyes"]].mean() > 10 * d[m["jaw"]].mean()
    again = B.benchmark_faces(model, n=len(B.EXPRESSIONS))[0]
    assert torch.equal(again["identity"], f["identity"])  # seeded


def test_forms(model):
    v, f = model.neutral.numpy(), model.faces.numpy()
    sizes = {}
    for form in B.FORMS:
        fv, ff = B.make_form(v, f, form, seed=1)
        assert np.isfinite(fv).all()
        sizes[form] = len(fv)
        assert (ff is None) == (form == "points")
    assert sizes["original"] == len(v) and sizes["points"] == B.POINTS
    assert sizes["loop1"] > 3 * len(v) and sizes["simplified"] < 0.3 * len(v)
    assert 0.5 * len(v) < sizes["isotropic"] < 1.0 * len(v)
    with pytest.raises(ValueError, match="unknown form"):
        B.make_form(v, f, "voxels")


def test_unknown_style_and_a_recipe_that_moves_nothing(model, tmp_path):
    with pytest.raises(ExemplarError, match="unknown style 'no_such_style'"):
        B.ground_truth("no_such_style", model.neutral, model)
    (tmp_path / "recipe.toml").write_text('name = "still"\nidentity_seed = 1\n[[edit]]\nregion = "nose"\n'
                                          'op = "translate"\noffset = [0.0, 0.0, 0.0]\n')
    with pytest.raises(ExemplarError, match="moves no vertex"):
        B.ground_truth(str(tmp_path), model.neutral, model)
