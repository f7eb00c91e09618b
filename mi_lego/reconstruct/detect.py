"""dlib face detection and the 68-point landmarks (iBUG 300-W markup).

dlib's HOG frontal-face detector (CC0) finds the faces; ``shape_predictor_68_face_landmarks.dat``
(in ``face_recognition_models``) places the 68 points. That model was trained on the iBUG 300-W
data set, whose licence allows research use only: it is part of the optional ``[dlib]`` extra and
reconstruction says so (docs/reconstruct.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .image import Photo, ReconstructError

#: Smallest distance between the eye centres (pixels) a photo's face may have (default).
MIN_EYE_PX = 80.0
LANDMARK_FILE = "shape_predictor_68_face_landmarks.dat"
#: :func:`off_skin_contour`: a jaw-contour point is taken as off the face when the photo just inside
#: it lies further than this (Mahalanobis units, chromaticity) from the skin around the nose tip.
#: Chosen on the tuning faces (identity seeds 8100 and 8200, docs/reconstruct.md): dlib's points on
#: the face measured at most 5.1 there, the five it put on a background bar 19-26 (and 9.9 for the
#: one beside them); the portraits at most 3.1. Only runs of two or more neighbouring points count.
OFF_SKIN = 8.0
#: :meth:`LandmarkDetector.spread` (fraction of the eye distance) above which dlib's 68 points are
#: taken as a failed fit of its shape model rather than a face (25 December, third session): on the
#: 33 synthetic validation photos of identity seeds 8000-8400 the sound detections measured 0.8-5.3 %,
#: the one failure (seed 8400, face 2 turned 25 degrees: its points collapsed around the nose, 42 % of
#: the eye distance off) 9.6 %, and the astronaut's second, false face 28.6 %. Chosen after seeing
#: that failure: no photo was held out for it.
UNSTABLE_SPREAD = 0.07


@dataclass
class Detection:
    """One face in a photo: ``landmarks`` float64 (68, 2) pixel (x, y); ``box`` (x0, y0, x1, y1);
    ``n_faces`` found in the photo, ``index`` of the one taken (0 = largest), ``eye_px``; ``spread``:
    :meth:`LandmarkDetector.spread` (fraction of the eye distance; the default 0.0: not measured)."""

    landmarks: np.ndarray
    box: tuple[int, int, int, int]
    n_faces: int
    index: int
    eye_px: float
    score: float
    spread: float = 0.0

    @property
    def unstable(self) -> bool:
        """dlib's points move more than :data:`UNSTABLE_SPREAD` when the box moves a little."""
        return self.spread > UNSTABLE_SPREAD


def eye_distance(lm: np.ndarray) -> float:
    """Distance (pixels) between the eye centres (mean of points 36-41 and 42-47)."""
    return float(np.linalg.norm(lm[36:42].mean(0) - lm[42:48].mean(0)))


def contour_samples(lm: np.ndarray) -> np.ndarray:
    """Where :func:`off_skin_contour` looks: float64 (17, 6, 2) px, six points 0.04-0.14 eye distances
    from each jaw-contour point of ``lm`` (68, 2) px toward the centroid of the nose (27-35)."""
    d = lm[27:36].mean(0) - lm[:17]
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return lm[:17, None] + np.linspace(0.04, 0.14, 6)[None, :, None] * eye_distance(lm) * d[:, None]


def off_skin_contour(rgb: np.ndarray, lm: np.ndarray, threshold: float = OFF_SKIN) -> np.ndarray:
    """Bool (68,): the jaw-contour points (0-16) of ``lm`` float (68, 2) px on ``rgb`` uint8 (H, W, 3)
    sRGB whose inside is not skin: the median chromaticity distance of six samples 0.04-0.14 eye
    distances from the point toward the nose (points 27-35) exceeds ``threshold`` Mahalanobis units
    of the chromaticity within 0.5 eye distances of the nose tip (point 30), and so does a
    neighbour (0-16 in order). A point dlib put on a background edge has background inside it; one
    on the face's outline has skin."""
    from .photometric import chromaticity, skin_distance2, srgb_to_linear

    def chroma(px: np.ndarray) -> np.ndarray:  # sRGB uint8 (..., 3+) -> chromaticity
        return chromaticity(srgb_to_linear(np.asarray(px[..., :3], np.float64) / 255.0))

    H, W = rgb.shape[:2]
    eye = eye_distance(lm)
    # the skin sample: the pixels within 0.5 eye distances of the nose tip, from a window around it
    # (a large photo is not converted whole)
    r = 0.5 * eye
    x0, x1 = max(int(np.floor(lm[30, 0] - r)), 0), min(int(np.ceil(lm[30, 0] + r)) + 1, W)
    y0, y1 = max(int(np.floor(lm[30, 1] - r)), 0), min(int(np.ceil(lm[30, 1] + r)) + 1, H)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    disc = (xx - lm[30, 0]) ** 2 + (yy - lm[30, 1]) ** 2 < r ** 2
    ref = chroma(rgb[y0:y1, x0:x1])[disc]
    pts = contour_samples(lm)
    x = np.clip(np.rint(pts[..., 0]).astype(int), 0, W - 1)
    y = np.clip(np.rint(pts[..., 1]).astype(int), 0, H - 1)
    m2 = skin_distance2(chroma(rgb[y, x]), ref)
    out = np.zeros(68, bool)
    if m2 is None:
        return out
    hit = np.median(np.sqrt(m2), axis=1) > threshold
    # only runs of neighbours: a background edge takes several points along; a lone point scoring
    # high is more often a coloured patch of the face itself (training faces, docs/reconstruct.md)
    out[:17] = hit & (np.r_[False, hit[:-1]] | np.r_[hit[1:], False])
    return out


class LandmarkDetector:
    """dlib HOG detector + 68-point shape predictor (loaded once)."""

    def __init__(self, upsample: int = 1):
        from ..errors import import_extra
        from ..eval.dlib_id import models_dir

        dlib = import_extra("dlib", "dlib")
        path = models_dir() / LANDMARK_FILE
        if not path.is_file():
            raise ReconstructError(f"{path}: dlib's 68-point landmark model is missing "
                                   "(pip install face_recognition_models)")
        self._dlib = dlib
        self.detector = dlib.get_frontal_face_detector()
        self.predictor = dlib.shape_predictor(str(path))
        self.upsample = int(upsample)

    def faces(self, rgb: np.ndarray) -> list[tuple[tuple[int, int, int, int], float]]:
        """Boxes ``(x0, y0, x1, y1)`` and scores of every face, largest first."""
        img = np.ascontiguousarray(rgb, dtype=np.uint8)
        rects, scores, _ = self.detector.run(img, self.upsample, 0.0)
        if not len(rects) and max(img.shape[:2]) < 1200:  # small photo: one more pyramid level
            rects, scores, _ = self.detector.run(img, self.upsample + 1, 0.0)
        out = [((r.left(), r.top(), r.right(), r.bottom()), float(s)) for r, s in zip(rects, scores)]
        return sorted(out, key=lambda b: (-(b[0][2] - b[0][0]) * (b[0][3] - b[0][1]), -b[1]))

    def landmarks(self, rgb: np.ndarray, box) -> np.ndarray:
        """dlib's 68 points float64 (68, 2) px in ``rgb`` uint8 (H, W, 3) for the face ``box`` (x0, y0, x1, y1)."""
        r = self._dlib.rectangle(*[int(round(v)) for v in box])
        s = self.predictor(np.ascontiguousarray(rgb, dtype=np.uint8), r)
        return np.array([[p.x, p.y] for p in s.parts()], dtype=np.float64)

    def spread(self, rgb: np.ndarray, box, shift: float = 0.08, scale: float = 0.08) -> float:
        """How far dlib's points move when the face box moves a little (fraction of the eye distance):
        the points predicted from 27 boxes (the centre moved by 0 and +-``shift`` box widths in x and
        y, the width times 1 and 1 +- ``scale``), each point's median distance to the 27 predictions'
        per-point median, the median over the 68 points, over the median shape's eye distance. A
        sound detection moves little; where the shape model's fit failed (points collapsed or on
        something that is not a face) the answer jumps with the box (:data:`UNSTABLE_SPREAD`).
        About 0.1 s."""
        import itertools

        x0, y0, x1, y1 = (float(v) for v in box)
        cx, cy, w = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0
        preds = []
        for dx, dy, s in itertools.product((-shift, 0.0, shift), (-shift, 0.0, shift), (1 - scale, 1.0, 1 + scale)):
            h = w * s / 2
            preds.append(self.landmarks(rgb, (cx + dx * w - h, cy + dy * w - h, cx + dx * w + h, cy + dy * w + h)))
        preds = np.stack(preds)
        med = np.median(preds, 0)
        d = np.median(np.linalg.norm(preds - med, axis=2), 0)
        return float(np.median(d) / max(eye_distance(med), 1e-9))

    def detect(self, photo: Photo, face: int | None = None, min_eye_px: float = MIN_EYE_PX) -> Detection:
        """The face to reconstruct: ``face`` (0 = largest) or the largest one (``photo.notes`` says
        when there were several). Raises :class:`ReconstructError` for no face, a ``face`` index
        out of range, or a face smaller than ``min_eye_px`` between the eyes."""
        found = self.faces(photo.rgb)
        name = photo.path
        if not found:
            raise ReconstructError(f"{name}: no face found (dlib's frontal detector needs a roughly "
                                   "frontal, unoccluded face)")
        if face is not None and not 0 <= int(face) < len(found):
            raise ReconstructError(f"{name}: --face {face} but the photo has {len(found)} face(s) "
                                   f"(0 .. {len(found) - 1}, largest first)")
        k = 0 if face is None else int(face)
        box, score = found[k]
        lm = self.landmarks(photo.rgb, box)
        eye = eye_distance(lm)
        if len(found) > 1:
            photo.notes.append(f"{len(found)} faces found; took #{k} ({'the largest' if face is None else '--face'}, "
                               f"box {box[2] - box[0]} px wide; choose another with --face K, 0 = largest)")
        if eye < float(min_eye_px):
            raise ReconstructError(f"{name}: the face is too small: {eye:.0f} px between the eyes "
                                   f"(< {min_eye_px:g}); use a larger photo, or --min-eye-px {max(int(eye) - 1, 1)} "
                                   "to accept it")
        return Detection(lm, tuple(int(v) for v in box), len(found), k, eye, score, self.spread(photo.rgb, box))
