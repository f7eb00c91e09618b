"""Bad photos: one clear line each (MiLegoError via the CLI: exit 2), nothing written."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("dlib", reason="the [dlib] extra is not installed")
skimage_data = pytest.importorskip("skimage.data")
from PIL import Image  # noqa: E402

from mi_lego.cli import main  # noqa: E402
from mi_lego.reconstruct import ReconstructError, load_photo  # noqa: E402
from mi_lego.reconstruct.detect import LandmarkDetector  # noqa: E402


@pytest.fixture(scope="module")
def astronaut():
    return skimage_data.astronaut()


@pytest.fixture(scope="module")
def detector():
    return LandmarkDetector()


def _cli_fails(tmp_path, capsys, photo, *extra):
    out = tmp_path / "out"
    rc = main(["reconstruct", str(photo), "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert not out.exists(), "a failed reconstruction must write nothing"
    return err


def test_no_face(tmp_path, capsys):
    p = tmp_path / "sky.png"
    Image.fromarray(np.full((240, 320, 3), (90, 140, 220), np.uint8)).save(p)
    assert "no face found" in _cli_fails(tmp_path, capsys, p)


def test_unreadable_and_non_image(tmp_path, capsys, astronaut):
    good = tmp_path / "a.png"
    Image.fromarray(astronaut).save(good)
    cut = tmp_path / "cut.png"
    cut.write_bytes(good.read_bytes()[:300])
    assert "unreadable image" in _cli_fails(tmp_path, capsys, cut)
    txt = tmp_path / "notes.jpg"
    txt.write_text("not a picture\n")
    assert "not an image" in _cli_fails(tmp_path, capsys, txt)
    assert "no such file" in _cli_fails(tmp_path, capsys, tmp_path / "missing.png")
    assert "a folder" in _cli_fails(tmp_path, capsys, tmp_path)


def test_tiny_face(tmp_path, capsys, astronaut):
    p = tmp_path / "small.png"
    Image.fromarray(astronaut).resize((300, 300)).save(p)
    err = _cli_fails(tmp_path, capsys, p, "--min-eye-px", "80")
    assert "too small" in err and "between the eyes" in err


def test_several_faces_largest_and_choice(tmp_path, capsys, astronaut, detector):
    big = np.asarray(Image.fromarray(astronaut).resize((1024, 1024)))
    pair = np.concatenate([big, astronaut[:, :, :][np.r_[0:512, 0:512]][:1024]], 1)
    ph = load_photo(_save(tmp_path / "pair.png", pair))
    d = detector.detect(ph, min_eye_px=40)
    assert d.n_faces >= 2 and d.index == 0
    assert d.eye_px > 70  # the big face, not the small one
    assert any("faces found" in n and "--face" in n for n in ph.notes)
    err = _cli_fails(tmp_path, capsys, tmp_path / "pair.png", "--face", "9")
    assert "--face 9" in err


def _save(p, a, **kw):
    Image.fromarray(a).save(p, **kw)
    return p


def test_greyscale_and_16bit_are_converted(tmp_path, astronaut):
    grey = np.asarray(Image.fromarray(astronaut).convert("L"))
    ph = load_photo(_save(tmp_path / "g.png", grey))
    assert ph.rgb.shape == astronaut.shape and ph.rgb.dtype == np.uint8
    assert any("greyscale" in n for n in ph.notes)
    p16 = tmp_path / "g16.png"
    Image.fromarray(grey.astype(np.uint16) * 257).save(p16)
    ph16 = load_photo(p16)
    assert ph16.rgb.dtype == np.uint8 and any("16-bit" in n for n in ph16.notes)
    assert np.abs(ph16.rgb[..., 0].astype(int) - grey).max() <= 1


def test_exif_rotation_is_applied(tmp_path, astronaut, detector):
    rot = np.ascontiguousarray(np.rot90(astronaut, 1))  # stored sideways ...
    im = Image.fromarray(rot)
    exif = im.getexif()
    exif[0x0112] = 6  # ... and tagged "rotate 90 CW to display"
    p = tmp_path / "r.jpg"
    im.save(p, exif=exif, quality=95)
    ph = load_photo(p)
    assert any("EXIF orientation 6" in n for n in ph.notes)
    assert np.abs(ph.rgb.astype(int) - astronaut).mean() < 6  # upright again
    assert detector.detect(ph, min_eye_px=40).eye_px > 35


def test_unsupported_mode_refused(tmp_path):
    p = tmp_path / "f.tif"
    Image.fromarray(np.zeros((32, 32, 3), np.float32)[..., 0] + np.nan, mode="F").save(p)
    with pytest.raises(ReconstructError, match="NaN"):
        load_photo(p)


def test_same_camera_needs_one_photo_size(tmp_path, capsys, astronaut):
    """``--same-camera`` with photos of two sizes: one line, nothing written."""
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    Image.fromarray(astronaut).save(a)
    Image.fromarray(astronaut).resize((480, 480)).save(b)
    out = tmp_path / "out"
    rc = main(["reconstruct", str(a), str(b), "--out", str(out), "--quiet", "--same-camera", "--min-eye-px", "20"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "different sizes" in err and "512x512" in err
    assert not out.exists()


@pytest.mark.parametrize("extra,what", [(["--light-peak", "0"], "a positive number"),
                                        (["--light-peak", "nan"], "a positive number"),
                                        (["--light-peak", "1", "--no-light-first"], "one-stage schedule"),
                                        (["--light-peak", "1", "--smooth-fit"], "--smooth-fit"),
                                        (["--light-peak", "warmup", "--no-light-first"], "one-stage schedule")])
def test_light_peak_refused_where_it_cannot_hold(tmp_path, capsys, astronaut, extra, what):
    """``--light-peak`` sets the light-first schedule's fractional gauge: a non-positive value, or a
    schedule without that gauge, is one line before any work, nothing written."""
    p = tmp_path / "a.png"
    Image.fromarray(astronaut).save(p)
    assert what in _cli_fails(tmp_path, capsys, p, "--min-eye-px", "40", *extra)


def test_unstable_landmarks_are_flagged_and_left_out(tmp_path, astronaut, detector):
    """dlib's points on the astronaut's face barely move when the box moves a little; on the second,
    false 'face' the detector finds on her suit they jump (``spread`` above ``UNSTABLE_SPREAD``). With
    several photos such a photo is left out of the fit, with why; alone, or with every photo
    unstable, it is kept (``reconstruct`` notes it)."""
    from mi_lego.reconstruct.detect import UNSTABLE_SPREAD
    from mi_lego.reconstruct.pipeline import drop_unstable

    found = detector.faces(astronaut)
    assert len(found) >= 2
    real, false = detector.spread(astronaut, found[0][0]), detector.spread(astronaut, found[1][0])
    assert real < 0.03 < UNSTABLE_SPREAD < false, (real, false)
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    Image.fromarray(astronaut).save(a)
    Image.fromarray(astronaut).save(b)
    pa, pb = load_photo(a), load_photo(b)
    good, bad = detector.detect(pa, min_eye_px=20), detector.detect(pb, face=1, min_eye_px=20)
    assert not good.unstable and bad.unstable and bad.spread == pytest.approx(false)
    photos, dets, left = drop_unstable([pa, pb], [good, bad])
    assert photos == [pa] and dets == [good]
    assert [lo["photo"] for lo in left] == [str(b)] and "left out of the fit" in left[0]["note"]
    assert left[0]["landmark_spread_pct_eye"] == pytest.approx(100 * false)
    for ps, ds in (([pb], [bad]), ([pb, pb], [bad, bad])):
        assert drop_unstable(ps, ds) == (ps, ds, [])
