"""dlib's jaw contour checked against the photo: :func:`.detect.off_skin_contour`, the fits' point
weights, :func:`.photometric.skin_mask` and ``reconstruct(check_contour=...)``. Synthetic photos
with known landmarks; no dlib needed."""

from __future__ import annotations

import numpy as np
import pytest
import torch


@pytest.fixture(scope="module")
def photo():
    """A 256 px synthetic photo of a model face on a purple background, and its true landmarks."""
    from mi_lego.export.uv import ict_uvs
    from mi_lego.face import FaceModel
    from mi_lego.reconstruct.synth import procedural_albedo, render_photo

    m = FaceModel("head")
    s = ict_uvs(m.faces.numpy(), m.n_verts)
    bg = np.broadcast_to(np.array([0.35, 0.08, 0.45]), (256, 256, 3)).copy()
    shot = render_photo({}, m, s, procedural_albedo(m, s, 4), m.sample_identity(1, 8004)[0].numpy(),
                        np.zeros(m.n_expression, np.float32), size=256, spp=4, background=bg)
    return m, shot


def _pushed_out(lm: np.ndarray, idx, frac: float) -> np.ndarray:
    """``lm`` with points ``idx`` moved ``frac`` eye distances away from the nose (as dlib does when
    it follows a background edge)."""
    from mi_lego.reconstruct.detect import eye_distance

    out = lm.copy()
    centre = lm[27:36].mean(0)
    for i in idx:
        d = lm[i] - centre
        out[i] = lm[i] + frac * eye_distance(lm) * d / np.linalg.norm(d)
    return out


def test_off_skin_contour_flags_points_on_the_background(photo):
    """The true points have skin inside them: nothing flagged. Five contour points pushed 0.3 eye
    distances out onto the background are flagged, and only they; so are two neighbours, but not
    one point alone."""
    from mi_lego.reconstruct.detect import off_skin_contour

    _, shot = photo
    lm = shot.landmarks.astype(np.float64)
    assert not off_skin_contour(shot.rgb, lm).any()
    moved = _pushed_out(lm, range(11, 16), 0.3)
    np.testing.assert_array_equal(np.flatnonzero(off_skin_contour(shot.rgb, moved)), np.arange(11, 16))
    # one point alone on the background is not flagged: only runs of neighbours count
    assert not off_skin_contour(shot.rgb, _pushed_out(lm, [13], 0.3)).any()
    np.testing.assert_array_equal(np.flatnonzero(off_skin_contour(shot.rgb, _pushed_out(lm, [12, 13], 0.3))), [12, 13])
    # a greyscale photo: no chromaticity to tell skin from background, and nothing is flagged
    grey = np.repeat(shot.rgb.mean(-1, keepdims=True).astype(np.uint8), 3, -1)
    assert not off_skin_contour(grey, moved).any()


def test_point_weights_leave_the_flagged_points_out(photo):
    """Landmark fit on true points with five contour points pushed out: with those points' weights
    at 0 the fit's jaw (``fitted_landmarks``) lands nearer the truth than with them in, and the fit
    is the same as with the points removed from the photo (their targets moved anywhere); weights
    of 1 give the unweighted fit exactly."""
    from mi_lego.reconstruct.detect import eye_distance
    from mi_lego.reconstruct.landmark_fit import fit_landmarks, fitted_landmarks

    m, shot = photo
    lm = shot.landmarks.astype(np.float64)
    moved = _pushed_out(lm, range(11, 16), 0.25)
    w = np.ones(68)
    w[11:16] = 0.0

    def jaw_err(weights):
        fit = fit_landmarks(m, [moved], [(256, 256)], iters=150, point_weights=weights)
        return fit, np.linalg.norm(fitted_landmarks(m, fit)[0][11:16] - lm[11:16], axis=1).mean() / eye_distance(lm)

    torch.manual_seed(0)
    fit_none, e_in = jaw_err(None)
    # weights of 1 everywhere are the fit without weights, to the bit: nothing flagged, nothing changed
    np.testing.assert_array_equal(jaw_err([np.ones(68)])[0].identity, fit_none.identity)
    fit_out, e_out = jaw_err([w])
    print(f"jaw error: points in {e_in:.3f}, left out {e_out:.3f} eye distances")
    assert e_out < 0.5 * e_in, (e_out, e_in)
    elsewhere = moved.copy()
    elsewhere[11:16] += 40.0
    fit_else = fit_landmarks(m, [elsewhere], [(256, 256)], iters=150, point_weights=[w])
    np.testing.assert_allclose(fit_else.identity, fit_out.identity, atol=1e-9)


def test_skin_mask_drops_the_background_near_the_flagged_points(photo):
    """The hull of the pushed-out points takes in purple background by the jaw; ``skin_mask`` near
    those points takes it out again, and leaves the rest of the mask (and the skin) alone."""
    from mi_lego.reconstruct.photometric import make_crop

    _, shot = photo
    moved = _pushed_out(shot.landmarks.astype(np.float64), range(11, 16), 0.3)
    plain, lmc = make_crop(shot.rgb, moved, 96)
    checked, _ = make_crop(shot.rgb, moved, 96, skin_near=moved[11:16])
    # the photo's own coverage mask, in the crop: what is face and what is background
    face, _ = make_crop(np.repeat((shot.mask * 255).astype(np.uint8)[..., None], 3, -1), moved, 96)
    on_face = face.srgb[..., 0] > 127
    bg_plain, bg_checked = int((plain.mask & ~on_face).sum()), int((checked.mask & ~on_face).sum())
    print(f"background pixels in the mask: {bg_plain} -> {bg_checked}")
    assert bg_plain > 40 and bg_checked < 0.2 * bg_plain
    assert not (checked.mask & ~plain.mask).any()
    assert (plain.mask & on_face & ~checked.mask).sum() < 0.02 * (plain.mask & on_face).sum()
    left = np.zeros_like(plain.mask)
    left[:, : int(lmc[30, 0])] = True  # the side away from points 11-15 (the photo's left half)
    np.testing.assert_array_equal(checked.mask & left, plain.mask & left)


@pytest.mark.parametrize("check", [True, False])
def test_reconstruct_leaves_off_skin_points_out(photo, tmp_path, check):
    """``reconstruct`` on a photo whose points 11-15 lie on the background: with the check (the
    default) the record and the notes name them; without it nothing is left out."""
    from PIL import Image

    from mi_lego.reconstruct.detect import Detection, eye_distance
    from mi_lego.reconstruct.image import Photo
    from mi_lego.reconstruct.pipeline import reconstruct

    m, shot = photo
    moved = _pushed_out(shot.landmarks.astype(np.float64), range(11, 16), 0.3)
    path = tmp_path / "face.png"
    Image.fromarray(shot.rgb).save(path)
    ph = Photo(path, shot.rgb.copy())
    det = Detection(moved, (0, 0, 256, 256), 1, 0, eye_distance(moved), 1.0)
    kw = {} if check else {"check_contour": False}
    rec = reconstruct([path], tmp_path / "out", photos_dets=([ph], [det]), model=m, progress=False, min_eye_px=10,
                      res=32, iters=2, lm_iters=10, spp=1, **kw)
    assert rec["metrics"]["contour_left_out"] == ([[11, 12, 13, 14, 15]] if check else [[]])
    assert rec["settings"]["check_contour"] is check
    # the fit's landmark RMS is over the points it used
    assert rec["metrics"]["photometric"][0]["landmark_points"] == (63 if check else 68)
    assert any("11, 12, 13, 14, 15" in n for n in rec["notes"][str(path)]) is check
    assert ph.notes == []  # the record has the note; the caller's photo is left as it was
