"""Target fitting: coefficient recovery across topologies (the alignment: tests/mesh/test_registration.py)."""

import numpy as np
import torch

from mi_lego.lego.fit import FitConfig, fit_target


def test_fit_recovers_coefficients_from_loop_subdivided_sample(face):
    from mi_lego.mesh import loop_subdivide

    ident = face.sample_identity(1, seed=7, sigma=0.8)
    expr = face.expression_vector({"jawOpen": 0.5})[None]
    v = face(ident, expr)[0].numpy()
    lv, lf = loop_subdivide(v, face.faces.numpy(), 1)
    a = 0.06  # and a small rigid motion
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    lv = (lv @ R.T + [0.01, -0.01, 0.02]).astype(np.float32)
    r = fit_target(lv, lf, face, FitConfig(rounds=8, n_points=3000, n_model_points=3000))
    fitted = face(r.identity, r.expression)[0]
    rmse = float((fitted - torch.from_numpy(v)).norm(dim=1).pow(2).mean().sqrt())
    assert rmse < 0.006, rmse  # ~0.6% of the head's half diagonal
    assert r.history[-1] < 0.25 * r.history[0]
    top = face.expression_names[int(r.expression.argmax())]
    assert top == "jawOpen" and abs(float(r.expression.max()) - 0.5) < 0.15
    # identity: the large modes (which carry most of the shape) are recovered
    assert float((r.identity[0, :10] - ident[0, :10]).norm() / ident[0, :10].norm()) < 0.3
    # the transform maps the target back onto the model frame
    np.testing.assert_allclose(r.transform[0] @ R, np.eye(3), atol=0.01)


def test_mage_plus_fit_removes_the_sliding_and_follows_the_placement(face):
    """``mage+fit`` starts the fit from MAGE's coefficients and alignment: on a remeshed held-out
    face it lands far closer to the true vertices than MAGE alone (whose residual is mostly
    sliding along the surface), and a moved, rescaled copy of the input encodes the same."""
    from mi_lego.lego.fit import default_encode_method, fit_coefficients
    from mi_lego.mage.align import Similarity, unit_candidates
    from mi_lego.mesh import simplify
    from mi_lego.mesh.registration import axis_rotation

    ident = face.sample_identity(1, seed=7001, sigma=0.8)
    expr = face.expression_vector({"jawOpen": 0.3, "mouthSmile_L": 0.4})[None]
    with torch.no_grad():
        v = face(ident, expr)[0].numpy()
    sv, sf = simplify(v, face.faces.numpy(), 0.25)
    diag = float(np.linalg.norm(np.ptp(v, 0)))

    def err(r, inverse=None):
        with torch.no_grad():
            back = r.from_model_frame(face(r.identity, r.expression)[0].numpy())
        back = back if inverse is None else inverse(back)
        return float(np.linalg.norm(back - v, axis=1).mean() / diag)

    mage = fit_coefficients((sv, sf), face, method="mage")
    both = fit_coefficients((sv, sf), face, method="mage+fit")
    assert both.method == "mage+fit" and default_encode_method() == "mage+fit"
    assert err(both) < 0.35 * err(mage), (err(both), err(mage))
    assert err(both) < 1.5e-3, err(both)   # 0.15 % of the diagonal
    T = Similarity(unit_candidates()["cm (ICT OBJ)"], axis_rotation([0.3, 1.0, 0.2], 25.0), np.array([5.0, -3.0, 2.0]))
    moved = fit_coefficients((T.apply(sv), sf), face, method="mage+fit")
    assert abs(err(moved, T.inverse) - err(both)) < 2e-4
    assert float((moved.identity - both.identity).abs().max()) < 0.05
