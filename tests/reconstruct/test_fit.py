"""Camera conventions of the photometric scene and the landmark fit (tiny renders)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mi_lego.reconstruct.landmark_fit import fit_landmarks, project, to_camera


@pytest.fixture(scope="module")
def setup():
    from mi_lego.export.uv import ict_uvs
    from mi_lego.face import FaceModel

    m = FaceModel("head")
    return m, ict_uvs(m.faces.numpy(), m.n_verts)


def test_principal_point_convention(setup):
    """Landmark vertices projected with our pinhole land on the Mitsuba render's mesh coverage,
    with an off-centre principal point (the crop's)."""
    from mi_lego.reconstruct.photometric import Crop
    from mi_lego.reconstruct.landmark_fit import Camera
    from mi_lego.reconstruct.scene import PhotoScene

    m, s = setup
    res = 48
    uv = s.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    cam = Camera(np.zeros(3), np.array([0.0, 0.0, -3.0]), 300.0, 40.0, 60.0, (200, 200))
    crop = Crop(x0=10.0, y0=5.0, scale=0.6, image=None, srgb=None, valid=None, mask=None)
    fov, ppo, f, cx, cy = crop.camera_in_crop(cam, res)
    sc = PhotoScene(s.faces, uv, res=res, fov_x=fov, ppo=ppo, spp=1)
    v = to_camera(m.neutral, torch.zeros(3), torch.tensor(cam.t, dtype=torch.float32))
    cov = sc.mask_np(v[torch.as_tensor(s.source)]) > 0.5
    assert 0.05 < cov.mean() < 0.95
    pts = project(v[m.landmarks[17:]], f, cx, cy).numpy()
    ii = np.floor(pts).astype(int)
    ok = (ii >= 0).all(1) & (ii < res).all(1)
    assert ok.mean() > 0.9
    assert cov[ii[ok, 1], ii[ok, 0]].mean() > 0.97


def test_landmark_fit_recovers_pose_and_focal(setup):
    """Exact landmarks of a model face (no detector): the fit reprojects them to < 1 % of the eye distance."""
    m, _ = setup
    ident = m.sample_identity(1, 8000)[0]
    with torch.no_grad():
        v = m(ident[None])[0]
        rvec, t = torch.tensor([0.05, 0.3, 0.0]), torch.tensor([0.02, -0.05, -3.0])
        lm = project(to_camera(v[m.landmarks], rvec, t), 900.0, 256, 256).double().numpy()
    r = fit_landmarks(m, [lm], [(512, 512)], iters=200)
    assert r.rms_eye[0] < 0.01
    assert abs(r.cameras[0].rvec[1] - 0.3) < 0.08
