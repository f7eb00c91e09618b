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


def _front_scene(setup, res: int, spp: int):
    """A PhotoScene of ICT's neutral head 3 units in front of the camera, lit from the upper left:
    (scene, camera-space vertices (V, 3), the UV split's source indices)."""
    from mi_lego.reconstruct.scene import PhotoScene

    m, s = setup
    uv = s.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    sc = PhotoScene(s.faces, uv, res=res, fov_x=22.0, spp=spp)
    sc.set_sun(np.array([0.3, -0.6, -0.75]))
    return sc, to_camera(m.neutral, torch.zeros(3), torch.tensor([0.0, 0.0, -3.0])), torch.as_tensor(s.source)


@pytest.fixture(scope="module")
def small_shot(setup):
    """A 192 px synthetic photo of a sampled face, its 40 px crop, its true landmarks and a landmark
    fit: ``(crop, landmarks float64 (68, 2) px, LandmarkFit)`` (for tiny ``refine`` runs)."""
    from mi_lego.reconstruct.photometric import make_crop
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m, s = setup
    ident = m.sample_identity(1, 8004)[0].numpy()
    shot = render_photo({}, m, s, procedural_albedo(m, s, 5), ident, np.zeros(m.n_expression, np.float32),
                        size=192, spp=4, seed=0, sun=2.2, ambient=0.4)
    lm = shot.landmarks.astype(np.float64)
    init = fit_landmarks(m, [lm], [(192, 192)], iters=60)
    return make_crop(shot.rgb, lm, 40)[0], lm, init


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


def test_expression_prior_keeps_detector_noise_out_of_a_neutral_face(setup):
    """Landmarks of a neutral face with detector-like noise (2 % of the eye distance): the default
    expression prior (:data:`EXPRESSION_PRIOR`) explains far less of the noise with expressions
    than the old weight 2e-3, and the gaze shapes, when frozen, stay exactly 0."""
    from mi_lego.reconstruct.landmark_fit import EXPRESSION_PRIOR, gaze_indices

    m, _ = setup
    gaze = gaze_indices(m.expression_names)
    assert len(gaze) == 8 and all(m.expression_names[i].startswith("eyeLook") for i in gaze)
    with torch.no_grad():
        v = m(m.sample_identity(1, 8002)[0][None])[0]
        lm = project(to_camera(v[m.landmarks], torch.zeros(3), torch.tensor([0.0, 0.0, -3.0])), 1000.0, 256, 256).double().numpy()
    eye = float(np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0)))
    lm = lm + np.random.default_rng(3).normal(0, 0.02 * eye / math.sqrt(2), lm.shape)
    old = fit_landmarks(m, [lm], [(512, 512)], iters=200, w_exp=2e-3)
    new = fit_landmarks(m, [lm], [(512, 512)], iters=200, frozen_expr=gaze)
    assert EXPRESSION_PRIOR > 2e-3
    assert new.expression.sum() < 0.4 * old.expression.sum(), (new.expression.sum(), old.expression.sum())
    assert np.all(new.expression[:, list(gaze)] == 0)
    assert old.expression[:, list(gaze)].max() > 0  # without freezing, the noise reaches the gaze shapes


def _outline_landmarks(m, ident, rvec, t, f=1000.0, c=256.0):
    """68 landmark pixels of the model face ``ident`` posed by ``rvec``, ``t``: the inner 51 at
    ICT's vertices, the jaw contour where an outline detector puts it: at the projected occluding
    contour vertex nearest to each contour vertex's projection (the fixed vertex where none is
    within 10 px). Returns (landmarks (68, 2), the fixed-vertex truth (68, 2))."""
    from mi_lego.reconstruct.landmark_fit import ContourSlider

    s = ContourSlider(m)
    with torch.no_grad():
        v = m(ident[None])[0].double()
        fixed = project(to_camera(v[m.landmarks], rvec, t), f, c, c)
        vcr = to_camera(v[s.region], rvec, t)
        on = project(vcr, f, c, c)[s.outline(vcr)]
        d, j = torch.cdist(fixed[:17], on).min(1)
        lm = fixed.clone()
        lm[:17] = torch.where((d < 10)[:, None], on[j], fixed[:17])
    return lm.numpy(), fixed.numpy()


def test_contour_slider_follows_the_outline(setup):
    """The outline of a frontal face lies in the slider's region; targets at the fixed points do
    not slide; targets on the outline slide onto it exactly, with gradients through the vertices."""
    from mi_lego.reconstruct.landmark_fit import ContourSlider

    m, _ = setup
    s = ContourSlider(m)
    assert 200 < len(s.region) < 3000 and int(s.faces.max()) < len(s.region)
    rvec, t = torch.zeros(3, dtype=torch.float64), torch.tensor([0.0, -0.1, -3.0], dtype=torch.float64)
    v = m.neutral.double()
    vcr = to_camera(v[s.region], rvec, t).requires_grad_(True)
    uvr = project(vcr, 1000.0, 256, 256)
    fixed = project(to_camera(v[m.landmarks[:17]], rvec, t), 1000.0, 256, 256)
    on = s.outline(vcr)
    assert 20 < int(on.sum()) < len(s.region) // 2
    pts, slid = s.points(fixed, uvr, vcr, fixed)
    assert not slid.any() and torch.equal(pts, fixed)
    tgt = uvr.detach()[on][torch.cdist(fixed.detach(), uvr.detach()[on]).argmin(1)] + 0.25
    pts, slid = s.points(fixed + 5.0, uvr, vcr, tgt)  # fixed points 5 px off: the outline is nearer
    assert slid.all()
    # each on the outline vertex nearest its target: the one it was put beside or a nearer one
    assert float(torch.linalg.norm(pts.detach() - tgt, dim=1).max()) <= 0.25 * math.sqrt(2) + 1e-9
    pts.sum().backward()
    assert vcr.grad.abs().sum() > 0


def test_sliding_contour_fit_recovers_the_jaw(setup):
    """Contour landmarks on the face's outline (as a detector marks it), the face turned 14 deg:
    the fit with the sliding contour reprojects the true jaw-contour vertices better than the
    fixed-vertex fit, and the inner points as well."""
    m, _ = setup
    ident = m.sample_identity(1, 8003)[0]
    rvec, t = torch.tensor([0.05, 0.25, 0.0], dtype=torch.float64), torch.tensor([0.0, -0.1, -3.0], dtype=torch.float64)
    lm, truth = _outline_landmarks(m, ident, rvec, t)
    eye = float(np.linalg.norm(truth[36:42].mean(0) - truth[42:48].mean(0)))
    assert np.sqrt(((lm[:17] - truth[:17]) ** 2).sum(1).mean()) / eye > 0.02  # the outline is not the vertices

    def contour_err(r):
        with torch.no_grad():
            c = r.cameras[0]
            v = m(torch.tensor(r.identity, dtype=torch.float32)[None],
                  torch.tensor(r.expression, dtype=torch.float32))[0].double()
            uv = project(to_camera(v[m.landmarks], torch.tensor(c.rvec), torch.tensor(c.t)), c.f, c.cx, c.cy).numpy()
        e = ((uv - truth) ** 2).sum(1)
        return np.sqrt(e[:17].mean()) / eye, np.sqrt(e[17:].mean()) / eye

    fixed = contour_err(fit_landmarks(m, [lm], [(512, 512)], iters=300))
    slide = contour_err(fit_landmarks(m, [lm], [(512, 512)], iters=300, slide_contour=True))
    assert slide[0] < 0.7 * fixed[0], (slide, fixed)
    assert slide[1] < fixed[1] + 0.002, (slide, fixed)


def test_offsets_recovered_and_used_by_the_fit(setup):
    """A known per-landmark offset is recovered by ``fit_offsets`` from exact projections through
    several poses, and a landmark fit given that offset reprojects the offset points exactly."""
    from mi_lego.reconstruct.landmark_offsets import fit_offsets, rms_pct

    m, _ = setup
    rng = np.random.default_rng(0)
    d_true = rng.normal(0, 0.01, (68, 3))
    ids = m.sample_identity(4, 9300)
    samples = []
    for k, yaw in enumerate((-0.4, -0.15, 0.15, 0.4)):
        with torch.no_grad():
            lm3 = m(ids[k][None])[0][m.landmarks].double()
        rvec, t = torch.tensor([0.05, yaw, 0.0], dtype=torch.float64), torch.tensor([0.0, -0.1, -3.0], dtype=torch.float64)
        uv = project(to_camera(lm3 + torch.as_tensor(d_true), rvec, t), 950.0, 320, 320).numpy()
        e = float(np.linalg.norm(uv[36:42].mean(0) - uv[42:48].mean(0)))
        samples.append({"dlib": uv, "lm_model": lm3.numpy(), "rvec": rvec.numpy(), "t": t.numpy(), "f": 950.0,
                        "c": (320, 320), "eye": e})
    assert rms_pct(samples, np.zeros((68, 3))) > 3.0  # the offset is several % of the eye distance
    d = fit_offsets(samples, ridge=0.0, iters=800)
    assert rms_pct(samples, d) < 0.3
    r = fit_landmarks(m, [samples[1]["dlib"]], [(640, 640)], iters=200, offsets=d_true)
    assert r.rms_eye[0] < 0.01


def test_shipped_offsets_shape():
    """The shipped correction is (68, 3), finite, nonzero and small (< 0.1 model units per point)."""
    from mi_lego.reconstruct.landmark_offsets import OFFSETS_FILE, landmark_offsets

    d = landmark_offsets()
    assert OFFSETS_FILE.is_file() and d.shape == (68, 3) and np.isfinite(d).all()
    assert 0 < np.abs(d).max() < 0.1


F_PX = 80.0


def _painted(seed: int, to_light, albedo, sun: float):
    """A 56 x 56 grid of camera-space points 3 units away, random normals facing the camera, painted
    ``albedo(iu) * (0.4 + sun max(0, n . l))``: ``(verts, normals, albedo (N, 3), Crop, unit l)``."""
    from mi_lego.reconstruct.photometric import Crop

    rng = np.random.default_rng(seed)
    res = 64
    iv, iu = np.mgrid[4:60, 4:60].reshape(2, -1)
    z = 3.0
    verts = np.stack([(iu + 0.5 - 32) * z / F_PX, -(iv + 0.5 - 32) * z / F_PX, np.full(iu.shape, -z)], 1)
    n = rng.normal(0, 1, verts.shape)
    n[:, 2] = np.abs(n[:, 2]) + 0.5
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    to_light = np.asarray(to_light, float) / np.linalg.norm(to_light)
    alb = albedo(iu)
    img = np.zeros((res, res, 3))
    img[iv, iu] = alb * (0.4 + sun * np.clip(n @ to_light, 0, None))[:, None]
    crop = Crop(0.0, 0.0, 1.0, img.astype(np.float32), None, np.ones((res, res), bool), np.ones((res, res), bool))
    return verts, n, alb, crop, to_light


def test_reestimate_light_recovers_direction():
    """Shading a + s max(0, n . l) painted under a known light and a two-tone albedo: the re-estimate
    from a start 25 deg off lands within 3 deg of the true direction."""
    from mi_lego.reconstruct.photometric import reestimate_light

    verts, n, alb, crop, to_light = _painted(1, [0.5, 0.4, 0.77],
                                             lambda iu: np.where((iu < 32)[:, None], [0.6, 0.4, 0.3], [0.3, 0.2, 0.15]), 1.5)
    start = np.array([0.1, 0.2, 0.97])
    start /= np.linalg.norm(start)
    assert math.degrees(math.acos(start @ to_light)) > 20
    with torch.no_grad():  # as refine calls it
        d = reestimate_light(verts, n, alb, crop, F_PX, 32.0, 32.0, -start)
    assert math.degrees(math.acos(np.clip(-d @ to_light, -1, 1))) < 3.0


def test_estimate_light_search_beats_the_linear_fit():
    """Normals facing the camera (as a face's do) under a light from above with ambient, 16 % of them
    in attached shadow, a two-tone albedo: the direction search lands within 4 deg of the light
    (the albedo's two tones are what keep it off); the first-order SH fit, biased by the clamp, is
    farther off."""
    from mi_lego.reconstruct.photometric import estimate_light

    verts, n, _, crop, to_light = _painted(2, [-0.1, 0.8, 0.7],
                                           lambda iu: np.where((iu < 32)[:, None], 0.5, 0.4) * np.ones(3), 2.2)
    angle = lambda d: math.degrees(math.acos(np.clip(-d @ to_light, -1, 1)))  # noqa: E731  (d: travel direction)
    searched = angle(estimate_light(verts, n, crop, F_PX, 32.0, 32.0))
    linear = angle(estimate_light(verts, n, crop, F_PX, 32.0, 32.0, search=False))
    assert (n @ to_light < 0).mean() > 0.1
    assert searched < 4.0 and linear > searched + 1.5, (searched, linear)


def test_shared_focal_and_expression_across_views(setup):
    """Two views of one held expression from one camera: one focal length and one expression are
    fitted (the same in every camera / row), the landmarks still reproject to < 1 % of the eye
    distance, and photos of different sizes cannot share a focal length."""
    m, _ = setup
    ident = m.sample_identity(1, 8001)[0]
    expr = torch.zeros(m.n_expression)
    expr[m.expression_names.index("jawOpen")] = 0.4
    with torch.no_grad():
        v = m(ident[None], expr[None])[0]
        lms = [project(to_camera(v[m.landmarks], torch.tensor([0.0, yaw, 0.0]), torch.tensor([0.0, 0.0, -3.0])),
                       900.0, 256, 256).double().numpy() for yaw in (-0.4, 0.4)]
    r = fit_landmarks(m, lms, [(512, 512)] * 2, iters=200, share_focal=True, share_expression=True)
    assert r.cameras[0].f == r.cameras[1].f
    np.testing.assert_array_equal(r.expression[0], r.expression[1])
    assert r.rms_eye.max() < 0.01
    with pytest.raises(ValueError, match="one size"):
        fit_landmarks(m, lms, [(512, 512), (640, 480)], iters=2, share_focal=True)


def test_refine_shares_one_expression_across_views(setup):
    """The photometric refinement with ``share_expression``: every photo's fitted expression is the
    same row; without it the rows move apart (tiny renders, true landmarks, a few steps)."""
    from mi_lego.reconstruct.photometric import make_crop, refine
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m, s = setup
    ident = m.sample_identity(1, 8002)[0].numpy()
    expr = np.zeros(m.n_expression, np.float32)
    expr[m.expression_names.index("mouthSmile_L")] = 0.5
    alb = procedural_albedo(m, s, 3)
    cache: dict = {}
    shots = [render_photo(cache, m, s, alb, ident, expr, yaw_deg=yaw, size=192, spp=4, seed=j)
             for j, yaw in enumerate((-20.0, 20.0))]
    lms = [p.landmarks.astype(np.float64) for p in shots]
    init = fit_landmarks(m, lms, [(192, 192)] * 2, iters=60, share_focal=True, share_expression=True)
    crops = [make_crop(p.rgb, lm, 40)[0] for p, lm in zip(shots, lms)]
    shared = refine(m, s, crops, lms, init, res=40, iters=3, spp=1, share_expression=True)
    np.testing.assert_array_equal(shared.expression[0], shared.expression[1])
    assert shared.expression.shape == (2, m.n_expression) and np.isfinite(shared.history).all()
    apart = refine(m, s, crops, lms, init, res=40, iters=3, spp=1)
    assert np.abs(apart.expression[0] - apart.expression[1]).max() > 0


def test_search_direction_recovers_light_from_render(setup):
    """A face rendered under a known light (cast shadows, ambient occlusion): the pattern search on
    the rendered photo loss, started 15 deg off, ends within 4 deg of the light, at a lower loss."""
    from mi_lego.reconstruct.photometric import search_direction, vertex_normals
    from mi_lego.reconstruct.scene import PhotoScene

    m, s = setup
    uv = s.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    src = torch.as_tensor(s.source)
    sc = PhotoScene(s.faces, uv, res=48, fov_x=22.0, spp=4)
    v = to_camera(m.neutral, torch.zeros(3), torch.tensor([0.0, 0.0, -3.0]))
    n = vertex_normals(v, m.faces)
    tex = torch.full((128, 256, 3), 0.5)
    amb, sun = torch.full((3,), 0.4), torch.full((3,), 2.0)
    truth = np.array([0.3, -0.7, -0.65])
    truth /= np.linalg.norm(truth)
    sc.set_sun(truth)
    target = sc.render_np(v[src], n[src], tex, amb, sun, seed=1, spp=16)

    def loss(d):
        sc.set_sun(d)
        return float(np.abs(sc.render_np(v[src], n[src], tex, amb, sun, seed=5) - target).mean())

    axis = np.cross(truth, [1.0, 0.0, 0.0])
    axis /= np.linalg.norm(axis)
    t = math.radians(15.0)
    start = math.cos(t) * truth + math.sin(t) * axis
    best, f_best = search_direction(loss, start)
    assert f_best < loss(start)
    assert math.degrees(math.acos(np.clip(best @ truth, -1, 1))) < 4.0


def test_direction_search_runs_at_every_fraction_given(setup, monkeypatch):
    """``dir_search_at`` as a tuple: one direction search per photo at each fraction given, none for 0."""
    from mi_lego.reconstruct import photometric
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m, s = setup
    shot = render_photo({}, m, s, procedural_albedo(m, s, 4), m.sample_identity(1, 8003)[0].numpy(),
                        np.zeros(m.n_expression, np.float32), size=96, spp=1, seed=0)
    lm = shot.landmarks.astype(np.float64)
    init = fit_landmarks(m, [lm], [(96, 96)], iters=10)
    crop = photometric.make_crop(shot.rgb, lm, 24)[0]
    calls = []
    real = photometric.search_direction
    monkeypatch.setattr(photometric, "search_direction",
                        lambda loss, d0, **kw: calls.append(d0) or real(loss, d0, rounds=1, **kw))
    for at, n in (((0.25, 0.75), 2), ((0.0, 0.5), 1)):
        calls.clear()
        photometric.refine(m, s, [crop], [lm], init, res=24, iters=4, spp=1, dir_search_at=at)
        assert len(calls) == n, (at, len(calls))


def test_light_first_schedule_moves_the_light_toward_the_truth(setup):
    """One synthetic photo lit steeply from above (sun 2.2, ambient 0.4): the light-first schedule
    (``photometric.LIGHT_FIRST``) ends with the sun / ambient ratio and the sun's direction closer to
    the truth than the default schedule with the same number of steps (tiny renders, true landmarks).
    The ratio, not the sun's strength: one photo does not fix the albedo / light scale, and the
    light-first schedule's gauge holds it where its warm-up left it."""
    from mi_lego.reconstruct.photometric import LIGHT_FIRST, make_crop, refine
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m, s = setup
    ident = m.sample_identity(1, 8003)[0].numpy()
    alb = procedural_albedo(m, s, 4)
    sun_dir = np.array([0.1, -0.8, -0.7])
    shot = render_photo({}, m, s, alb, ident, np.zeros(m.n_expression, np.float32), size=256, spp=8, seed=0,
                        sun_dir=tuple(sun_dir), sun=2.2, ambient=0.4)
    lm = shot.landmarks.astype(np.float64)
    init = fit_landmarks(m, [lm], [(256, 256)], iters=80)
    crop = make_crop(shot.rgb, lm, 64)[0]
    fits = {name: refine(m, s, [crop], [lm], init, res=64, iters=24, spp=2, **kw)
            for name, kw in (("default", {}), ("light_first", LIGHT_FIRST))}
    err = {k: abs(float(f.sun[0].mean() / f.ambient[0].mean()) / 5.5 - 1) for k, f in fits.items()}
    ang = {k: math.degrees(math.acos(np.clip(f.sun_dir_cam[0] @ sun_dir / np.linalg.norm(sun_dir), -1, 1)))
           for k, f in fits.items()}
    assert err["light_first"] < err["default"], (err, ang)
    assert ang["light_first"] <= ang["default"] + 0.5, (err, ang)
    assert all(np.isfinite(f.history).all() for f in fits.values())


def test_albedo_light_scale_is_unobservable_and_gauge_holds_it(setup, small_shot):
    """What ``refine(gauge=True)`` relies on: albedo x k under lights / k renders the same image
    (up to float rounding); and with the gauge on, the fit ends with the mean ambient at its start
    (``gauge=True``) or where it was when the gauge began (``gauge=0.5``); ``gauge_peak`` holds the
    peak irradiance factor instead."""
    from mi_lego.reconstruct.photometric import refine, vertex_normals

    m, s = setup
    sc, v, src = _front_scene(setup, 40, 4)
    n = vertex_normals(v, m.faces)
    tex = torch.rand(128, 256, 3, generator=torch.Generator().manual_seed(0)) * 0.5 + 0.2
    amb, sun = torch.tensor([0.4, 0.45, 0.5]), torch.full((3,), 2.0)
    a = sc.render_np(v[src], n[src], tex, amb, sun, seed=3)
    b = sc.render_np(v[src], n[src], tex * 1.6, amb / 1.6, sun / 1.6, seed=3)
    from scipy.ndimage import binary_erosion

    # off the face (background, the eye holes) a pixel sees the ambient light itself, not albedo x light
    face = binary_erosion(sc.mask_np(v[src], spp=16) == 1, iterations=2)
    assert face.sum() > 100 and a[face].max() > 0.1
    np.testing.assert_allclose(b[face], a[face], rtol=1e-4, atol=1e-6)

    crop, lm, init = small_shot
    fit = refine(m, s, [crop], [lm], init, res=40, iters=6, spp=1, gauge=True, ambient0=0.45, lr_light=0.08)
    assert abs(float(fit.ambient.mean()) - 0.45) < 1e-5
    assert np.isfinite(fit.history).all() and fit.sun.min() > 0
    # a fraction: free for the first steps, then held where it was -- the mean ambient after step 4
    # of 6 (gauge from int(0.5 * 6) = 3, zero-based), which a free 4-step fit also ends with
    kw = dict(res=40, spp=1, ambient0=0.45, lr_light=0.08)
    held = refine(m, s, [crop], [lm], init, iters=6, gauge=0.5, **kw)
    free4 = refine(m, s, [crop], [lm], init, iters=4, **kw)
    moved = float(free4.ambient.mean())
    assert abs(moved - 0.45) > 1e-3, moved
    assert abs(float(held.ambient.mean()) - moved) < 1e-5, (float(held.ambient.mean()), moved)
    with pytest.raises(ValueError, match="gauge"):
        refine(m, s, [crop], [lm], init, iters=2, gauge=1.5, **kw)
    # gauge_peak: from the same step on, each channel's peak irradiance factor ambient + sun / pi is
    # held instead, with the free fit's colour balance at that step and its channel mean at 1.0
    peak = refine(m, s, [crop], [lm], init, iters=6, gauge=0.5, gauge_peak=1.0, **kw)
    got = peak.ambient[0] + peak.sun[0] / math.pi
    balance = free4.ambient[0] + free4.sun[0] / math.pi
    np.testing.assert_allclose(got, balance / balance.mean(), rtol=1e-5)
    assert abs(float(balance.mean()) - 1.0) > 1e-3, balance  # the gauge did move it
    for bad in (dict(gauge=True, gauge_peak=1.0), dict(gauge=0.5, gauge_peak=0.0), dict(gauge=0.5, gauge_peak=float("nan"))):
        with pytest.raises(ValueError, match="gauge_peak"):
            refine(m, s, [crop], [lm], init, iters=2, **kw, **bad)
    # albedo_cap: a peak of 0.3 asks for an albedo over 1 (the photo's skin reads about 0.4-0.6); the cap
    # raises the peak instead, until at most ALBEDO_CAP_SHARE of the face tile is above it
    from mi_lego.reconstruct.photometric import ALBEDO_CAP_SHARE

    low = refine(m, s, [crop], [lm], init, iters=6, gauge=0.5, gauge_peak=0.3, **kw)
    capped = refine(m, s, [crop], [lm], init, iters=6, gauge=0.5, gauge_peak=0.3, albedo_cap=0.95, **kw)
    np.testing.assert_allclose(float((low.ambient[0] + low.sun[0] / math.pi).mean()), 0.3, rtol=1e-5)
    face_low = low.albedo[:, :low.albedo.shape[1] // 2].max(-1)
    assert (face_low >= 0.995).mean() > 0.05  # clipped without the cap
    capped_peak = float((capped.ambient[0] + capped.sun[0] / math.pi).mean())
    assert capped_peak > 0.45, capped_peak
    face = capped.albedo[:, :capped.albedo.shape[1] // 2].max(-1)
    assert np.quantile(face, 1 - ALBEDO_CAP_SHARE) <= 0.95 + 0.02, np.quantile(face, 1 - ALBEDO_CAP_SHARE)
    # a cap that no texel reaches changes nothing
    same = refine(m, s, [crop], [lm], init, iters=6, gauge=0.5, gauge_peak=1.0, albedo_cap=1.0, **kw)
    assert np.quantile(peak.albedo[:, :peak.albedo.shape[1] // 2].max(-1), 1 - ALBEDO_CAP_SHARE) < 1.0
    np.testing.assert_allclose(same.albedo, peak.albedo, atol=1e-4)  # two runs: float reordering only
    np.testing.assert_allclose(same.ambient, peak.ambient, rtol=1e-4)
    for bad in (dict(gauge=0.5, albedo_cap=0.9), dict(gauge=0.5, gauge_peak=1.0, albedo_cap=0.0),
                dict(gauge=0.5, gauge_peak=1.0, albedo_cap=float("nan"))):
        with pytest.raises(ValueError, match="albedo_cap"):
            refine(m, s, [crop], [lm], init, iters=2, **kw, **bad)


def test_shared_light_colour_gives_ambient_and_sun_one_colour(setup, small_shot):
    """``refine(shared_light_colour=True)``: the fitted ambient and sun are one colour times two
    strengths (the six free channels' ambient / sun split drifts apart on real photos), and the
    light-first gauge still holds the peak with it."""
    from mi_lego.reconstruct.photometric import LIGHT_FIRST, refine

    m, s = setup
    crop, lm, init = small_shot
    kw = dict(res=40, spp=1, iters=9, lr_light=0.08)

    def chroma(x):
        return x / x.mean(-1, keepdims=True)

    free = refine(m, s, [crop], [lm], init, **kw)
    shared = refine(m, s, [crop], [lm], init, shared_light_colour=True, **kw)
    # free: the two colours come apart; shared: they are one, and the light did move from white
    assert np.abs(chroma(free.ambient) - chroma(free.sun)).max() > 1e-3
    np.testing.assert_allclose(chroma(shared.ambient), chroma(shared.sun), rtol=1e-5)
    assert np.abs(chroma(shared.sun) - 1).max() > 1e-4
    assert np.isfinite(shared.history).all() and shared.sun.min() > 0 and shared.ambient.min() > 0
    # with the light-first schedule's gauge (peak 1 from a third of the way, the albedo cap, the polish)
    sched = {**LIGHT_FIRST, "shared_light_colour": True}
    lf = refine(m, s, [crop], [lm], init, **{**kw, **sched, "lr_light": LIGHT_FIRST["lr_light"]})
    np.testing.assert_allclose(chroma(lf.ambient), chroma(lf.sun), rtol=1e-5)
    peak = float((lf.ambient[0] + lf.sun[0] / math.pi).mean())
    assert peak >= 1.0 - 1e-5, peak  # held at 1, or raised by the cap, never lowered


def test_scene_backward_only_for_the_inputs_asked(setup):
    """PhotoScene's torch op differentiates only what needs a gradient (the albedo polish holds the
    geometry): the texture's gradient equals the one of a pass that differentiates everything, and
    with the geometry held the backward samples no silhouettes (their term is zero then)."""
    from mi_lego.reconstruct.photometric import vertex_normals

    m, _ = setup
    sc, v, src = _front_scene(setup, 32, 2)
    n = vertex_normals(v, m.faces)
    amb, sun = torch.full((3,), 0.4), torch.full((3,), 2.0)
    w = torch.rand(32, 32, 3, generator=torch.Generator().manual_seed(1))
    detail = sc.integrator.proj_detail
    sample, calls = detail.sample_primarily_visible_silhouette, []

    def counted(*a, **k):
        calls.append(1)
        return sample(*a, **k)

    detail.sample_primarily_visible_silhouette = counted
    grads, sampled = [], []
    try:
        for geometry in (True, False):
            tex = torch.full((128, 256, 3), 0.5, requires_grad=True)
            pos, nrm = v[src].clone().requires_grad_(geometry), n[src].clone().requires_grad_(geometry)
            calls.clear()
            (sc.render(pos, nrm, tex, amb, sun, seed=4) * w).sum().backward()
            assert (pos.grad is not None) == geometry
            grads.append(tex.grad)
            sampled.append(len(calls))
    finally:
        del detail.sample_primarily_visible_silhouette
    assert sampled[0] > 0 and sampled[1] == 0, sampled
    assert grads[0].abs().max() > 0
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-6)


def test_albedo_polish_runs_after_the_fit(setup):
    """``refine(polish_iters=k)``: k more steps of the albedo alone after a fit against a very smooth
    albedo; they bring the render closer to the photo (photo PSNR on the face mask)."""
    from mi_lego.reconstruct.photometric import make_crop, refine
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m, s = setup
    ident = m.sample_identity(1, 8005)[0].numpy()
    shot = render_photo({}, m, s, procedural_albedo(m, s, 6), ident, np.zeros(m.n_expression, np.float32),
                        size=192, spp=4, seed=0)
    lm = shot.landmarks.astype(np.float64)
    init = fit_landmarks(m, [lm], [(192, 192)], iters=60)
    crop = make_crop(shot.rgb, lm, 48)[0]
    kw = dict(res=48, iters=3, spp=2, w_smooth=2000.0, polish_smooth=2.0)
    plain = refine(m, s, [crop], [lm], init, **kw)
    fit = refine(m, s, [crop], [lm], init, polish_iters=10, **kw)
    assert len(fit.history) == 13 and np.isfinite(fit.history).all()
    gain = fit.metrics[0]["psnr_mask_db"] - plain.metrics[0]["psnr_mask_db"]
    assert gain > 1.0, gain


def test_refine_starts_from_a_given_albedo_and_can_hold_it(setup):
    """``refine(albedo0=A, lr_tex=0)`` (the validation's albedo oracle) keeps A bit for bit while
    the shape, pose and light move; a free fit starts there; a wrong shape or NaN is one clear error."""
    from mi_lego.reconstruct.photometric import TEX_SHAPE, make_crop, refine
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m, s = setup
    alb = procedural_albedo(m, s, 6)
    ident = m.sample_identity(1, 8005)[0].numpy()
    shot = render_photo({}, m, s, alb, ident, np.zeros(m.n_expression, np.float32), size=160, spp=2, seed=0)
    lm = shot.landmarks.astype(np.float64)
    init = fit_landmarks(m, [lm], [(160, 160)], iters=40)
    crop = make_crop(shot.rgb, lm, 32)[0]
    kw = dict(res=32, iters=3, spp=1)
    held = refine(m, s, [crop], [lm], init, albedo0=alb, lr_tex=0.0, **kw)
    np.testing.assert_array_equal(held.albedo, alb)
    assert not np.allclose(held.identity, init.identity)  # the shape still moved
    free = refine(m, s, [crop], [lm], init, albedo0=alb, **kw)
    step = np.abs(free.albedo - alb).max()
    assert 0 < step < 0.2, step  # three Adam steps of 0.03 from A, not from the mean skin colour
    for bad in (alb[:64], np.full(TEX_SHAPE + (3,), np.nan, np.float32)):
        with pytest.raises(ValueError, match="albedo0"):
            refine(m, s, [crop], [lm], init, albedo0=bad, **kw)


def test_default_albedo_symmetry_keeps_the_face_tile_mirror_symmetric(setup):
    """The default symmetry weight (:data:`.photometric.ALBEDO_SYMMETRY`) keeps the face tile's
    albedo far nearer its mirror image than the old 0.5 under a light from one side (whose shading
    a free albedo takes up on one side only)."""
    from mi_lego.reconstruct.photometric import ALBEDO_SYMMETRY, TEX_SHAPE, make_crop, refine
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m, s = setup
    ident = m.sample_identity(1, 8005)[0].numpy()
    shot = render_photo({}, m, s, procedural_albedo(m, s, 6), ident, np.zeros(m.n_expression, np.float32),
                        size=160, spp=2, seed=0, sun_dir=(0.9, -0.2, -0.4))
    lm = shot.landmarks.astype(np.float64)
    init = fit_landmarks(m, [lm], [(160, 160)], iters=40)
    crop = make_crop(shot.rgb, lm, 40)[0]
    kw = dict(res=40, iters=12, spp=1, lr_tex=0.05)

    def asymmetry(fit):
        face = fit.albedo[:, : TEX_SHAPE[1] // 2]
        return float(np.abs(face - face[:, ::-1]).mean())

    fit = refine(m, s, [crop], [lm], init, **kw)
    strong, weak = asymmetry(fit), asymmetry(refine(m, s, [crop], [lm], init, w_sym=0.5, **kw))
    print(f"face-tile asymmetry: symmetry {ALBEDO_SYMMETRY:g} {strong:.4f}, 0.5 {weak:.4f}")
    assert ALBEDO_SYMMETRY >= 50 and strong < 0.5 * weak, (strong, weak)
    # the light-first schedule's polish (weak symmetry, shape held) gives the one-sided part back
    polished = refine(m, s, [crop], [lm], init, polish_iters=8, polish_sym=0.5, **kw)
    gain = polished.metrics[0]["psnr_mask_db"] - fit.metrics[0]["psnr_mask_db"]
    print(f"polish: asymmetry {asymmetry(polished):.4f}, photo PSNR +{gain:.2f} dB")
    assert asymmetry(polished) > 1.2 * strong and gain > 0.1, (asymmetry(polished), gain)


def test_scene_fused_backward_matches_mitsubas(setup, monkeypatch):
    """PhotoScene's backward goes through the renderer's fused adjoint: texture, ambient and sun
    gradients equal those of Mitsuba's own ``render_backward`` (same continuous samples); the
    vertex gradient (its silhouette term shades other random samples) points the same way."""
    import mi_lego.reconstruct.scene as scene_mod
    from mi_lego.reconstruct.photometric import vertex_normals

    m, _ = setup
    sc, v0, src = _front_scene(setup, 48, 4)
    w = torch.rand(48, 48, 3, generator=torch.Generator().manual_seed(2))
    out = {}
    for fused in (False, True):
        monkeypatch.setattr(scene_mod, "USE_FUSED", fused)
        v = v0.clone().requires_grad_(True)
        tex = torch.full((128, 256, 3), 0.5, requires_grad=True)
        amb, sun = torch.full((3,), 0.4, requires_grad=True), torch.full((3,), 2.0, requires_grad=True)
        (sc.render(v[src], vertex_normals(v, m.faces)[src], tex, amb, sun, seed=9) * w).sum().backward()
        out[fused] = (v.grad.flatten(), tex.grad, amb.grad, sun.grad)
    for a, b in zip(out[False][1:], out[True][1:]):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5)
    cos = torch.nn.functional.cosine_similarity(out[False][0], out[True][0], dim=0)
    assert cos > 0.9, cos


def test_scene_backward_reuses_the_forwards_positions(setup):
    """A differentiable forward leaves its positions in the scene, gradient-enabled, and its backward
    uses them: one position write (one acceleration-structure rebuild) per forward + backward instead
    of two. The image is the same as a backward that writes them again (the fallback when another
    render came in between, which the second case forces). The gradients are the same estimator but
    not the same samples: with the positions gradient-enabled at the forward's write, Mitsuba 3.9.1
    draws a few samples differently (cause not found; on 48 seeds both paths' mean vertex gradient
    is as close to an independent 96-seed reference, cosine 0.792 / 0.794)."""
    from mi_lego.reconstruct.photometric import vertex_normals

    m, _ = setup
    sc, v0, src = _front_scene(setup, 40, 4)
    w = torch.rand(40, 40, 3, generator=torch.Generator().manual_seed(3))
    write, writes = sc._write, []

    def counted(pos, *rest):
        writes.append(pos is not None)
        return write(pos, *rest)

    sc._write = counted
    sc.render_np(v0[src], vertex_normals(v0, m.faces)[src], torch.full((128, 256, 3), 0.5),
                 torch.full((3,), 0.4), torch.full((3,), 2.0))  # the first-render quirk (docs/reconstruct.md, Limits)
    out = []
    for rewrite in (False, True):
        v = v0.clone().requires_grad_(True)
        tex = torch.full((128, 256, 3), 0.5, requires_grad=True)
        amb, sun = torch.full((3,), 0.4, requires_grad=True), torch.full((3,), 2.0, requires_grad=True)
        writes.clear()
        img = sc.render(v[src], vertex_normals(v, m.faces)[src], tex, amb, sun, seed=5)
        if rewrite:
            sc._resident = None  # as if another render had overwritten the positions
        (img * w).sum().backward()
        out.append((img, v.grad.flatten(), tex.grad.flatten(), torch.cat([amb.grad, sun.grad]), sum(writes)))
    (img0, gv0, gt0, gl0, n0), (img1, gv1, gt1, gl1, n1) = out
    assert (n0, n1) == (1, 2), (n0, n1)
    torch.testing.assert_close(img0, img1, rtol=0, atol=0)
    cos = torch.nn.functional.cosine_similarity
    assert gv0.abs().max() > 0
    assert cos(gt0, gt1, dim=0) > 0.99, cos(gt0, gt1, dim=0)
    assert cos(gv0, gv1, dim=0) > 0.9, cos(gv0, gv1, dim=0)  # two independent seeds: about 0.08
    torch.testing.assert_close(gl0, gl1, rtol=0.02, atol=0.0)


def test_fill_unseen_takes_the_seen_colour():
    """``fill_unseen``: seen texels as they were; unseen ones the seen texels' median colour far from
    them, the nearest seen colour next to them; nothing seen: nothing changed."""
    from mi_lego.reconstruct.photometric import fill_unseen

    rng = np.random.default_rng(0)
    tex = np.full((40, 80, 3), (0.2, 0.4, 0.9), np.float32)  # the unseen start: blue
    seen = np.zeros((40, 80), bool)
    seen[10:30, 5:25] = True
    tex[seen] = rng.uniform(0.5, 0.7, (int(seen.sum()), 3)) * (1.0, 0.7, 0.5)  # skin-like, noisy
    out = fill_unseen(tex, seen, reach=3.0)
    np.testing.assert_array_equal(out[seen], tex[seen])
    med = np.median(tex[seen], 0)
    np.testing.assert_allclose(out[20, 79], med, atol=1e-4)  # 55 texels away
    np.testing.assert_allclose(out[20, 25], med + np.exp(-1 / 3.0) * (tex[20, 24] - med), atol=1e-5)
    np.testing.assert_array_equal(fill_unseen(tex, np.zeros_like(seen)), tex)


def test_refine_fill_paints_the_unseen_texels(setup, small_shot):
    """``refine(fill=True)``: the texels no photo's face mask sees (the head tile's far corner) end at
    the seen albedo's median colour instead of where the start and the gauge left them; the seen
    texels are those of the fit without the fill (two runs: float reordering only)."""
    from mi_lego.reconstruct.photometric import TEX_SHAPE, refine

    m, s = setup
    crop, lm, init = small_shot
    blue = np.broadcast_to(np.float32([0.2, 0.4, 0.9]), TEX_SHAPE + (3,))
    kw = dict(res=40, spp=1, iters=6, lr_light=0.08, gauge=0.5, albedo0=blue)
    plain = refine(m, s, [crop], [lm], init, **kw).albedo
    filled = refine(m, s, [crop], [lm], init, fill=True, **kw).albedo
    same = (np.abs(filled - plain) < 1e-3).all(-1)
    moved = (np.abs(plain - blue) > 1e-2).any(-1)  # texels the fit changed: the seen ones, mostly
    assert 0.02 < (same & moved).mean() < 0.5 and not same[:16, -16:].any()
    med = np.median(filled[same & moved], 0)
    corner = filled[:16, -16:].reshape(-1, 3)
    np.testing.assert_allclose(corner, np.broadcast_to(med, corner.shape), atol=0.03)
    assert np.abs(plain[:16, -16:] - filled[:16, -16:]).max() > 0.03  # the fill moved them
