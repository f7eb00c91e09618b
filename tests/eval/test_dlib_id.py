"""ID[dlib] on real renders: faces are found, and the same face matches itself across views."""

import numpy as np
import pytest
import torch

pytest.importorskip("dlib", reason="ID[dlib] needs dlib-bin (a project dependency)")

from mi_lego.eval.dlib_id import DlibIdentity, retrieval_accuracy  # noqa: E402


def test_dlib_identity_on_renders(head_model):
    from mi_lego.render import Renderer

    r = Renderer("scenes/encoder.xml", head_model.faces, res=160, spp=2, threads=2)
    views = list(r.view_ids)
    verts = head_model(head_model.sample_identity(4, seed=7, sigma=1.5))
    with torch.no_grad():
        img = r(verts).numpy()
    d = DlibIdentity()
    front, found_f = d.descriptors(img[:, views.index("front")])
    side, found_s = d.descriptors(img[:, views.index("az_p25")])
    assert found_f.all() and found_s.all()
    assert retrieval_accuracy(side, front) == 1.0
    same = np.linalg.norm(side - front, axis=1)
    other = np.linalg.norm(side[:, None] - front[None], axis=-1)[~np.eye(4, dtype=bool)]
    assert same.max() < np.median(other)
    assert d.descriptor(np.ones((160, 160, 3))) is None  # a blank image has no face


def test_id_scores_of_outputs_against_targets(head_model):
    from mi_lego.eval.dlib_id import id_scores
    from mi_lego.render import Renderer

    r = Renderer("scenes/encoder.xml", head_model.faces, res=160, spp=2, threads=2)
    targets = head_model(head_model.sample_identity(3, seed=11, sigma=1.5))
    d = DlibIdentity()
    same = id_scores(d, r, targets, targets)
    assert same["ID[dlib]_dist"] == 0.0 and same["ID[dlib]_found"] == 1.0
    assert same["ID[dlib]_retrieval"] == 1.0  # distinct faces find themselves across views
    rolled = id_scores(d, r, targets.roll(1, dims=0), targets)
    assert rolled["ID[dlib]_retrieval"] == 0.0 and rolled["ID[dlib]_dist"] > 0.2
