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
