"""Photometric refinement through Mitsuba: shape and expression coefficients, head pose, a UV
albedo texture and constant + directional lighting, fitted to the photo(s) on the face mask.

The face-model mesh is rendered in camera space by :class:`mi_lego.reconstruct.scene.PhotoScene`
(``direct_projective``: the gradients include visibility / silhouette terms). The focal length
comes from the landmark fit and stays fixed here. The light's direction is found per photo by a
search over directions of the best shading fit ``a + s max(0, n . l)`` (:func:`estimate_light`).
The light's colour / strength and the ambient term are optimised by gradient. The light-first
schedule (:data:`LIGHT_FIRST`, ``reconstruct``'s default; :func:`refine`'s own defaults are the
one-stage schedule) adds a warm-up: for the first ``warm_frac`` of the
iterations the albedo's smoothness weight is ``warm_smooth`` times larger, so the light, not a
texture that bakes the shading in, explains the photo's shading first; and, at ``dir_search_at``
of the iterations, a pattern search of the direction on the rendered photo loss
(:func:`search_direction`: cast shadows and ambient occlusion included). ``relight_at``
re-estimates the direction once mid-way by a non-linear shading fit against the current albedo
(off by default). The landmark term can use the learned dlib -> ICT offsets (:mod:`.landmark_offsets`).
Regularisers: Gaussian identity prior, L1 expression prior, the landmark term of the initial fit,
albedo smoothness (squared texel differences), left-right albedo symmetry (ICT's face UV tile is
mirror-symmetric in u) and a pull of the texture toward its mean colour where the photo does not
constrain it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .landmark_fit import Camera, LandmarkFit, landmark_weights, project, to_camera

#: Albedo texture (H, W): ICT's two UDIM tiles side by side (u in [0, 2] -> [0, 1]).
TEX_SHAPE = (128, 256)
#: :func:`refine` settings of the light-first schedule (``mi-lego reconstruct``'s default since 22
#: December; ``--no-light-first`` leaves them out): the first third of the iterations fits the light
#: against a heavily smoothed albedo at a 4x larger step, then the texture's optimiser restarts and
#: the light direction is refined on the rendered loss halfway. Against the one-stage schedule on
#: the validation faces: light closer to the truth, vertex error, landmarks and relit PSNR better;
#: ID[dlib] of the astronaut's avatar 0.464-0.465 -> 0.449-0.460 (Grace Hopper: within the run-to-run
#: spread); 1.5x the time (docs/reconstruct.md). Since 23 December, with 180 iterations, the albedo /
#: light scale is held from just after the warm-up (``gauge`` 0.34) where the warm-up left it: the
#: longer fit otherwise drifts the albedo darker and the light brighter (held-out relit PSNR 27.5 ->
#: 26.9 dB at 180 iterations; 27.8 with the gauge; docs/reconstruct.md, "Longer fits").
#: Since 25 December the fit ends with 20 steps of the albedo alone (shape, pose and light held) at the
#: old, weak symmetry 0.5: the fit's strong symmetry (:data:`ALBEDO_SYMMETRY`) cannot hold what is
#: one-sided in a real photo (astronaut: photo PSNR on the skin mask 28.9 dB without the polish, 30.5
#: with it; ID[dlib] 0.485 -> 0.475-0.478; Grace Hopper 0.373 -> 0.347-0.355), and the tuning faces' relit PSNR
#: did not move beyond noise (29.71 -> 29.66 dB after one gain).
#: Since 25 December (second session) the gauge holds the light's peak irradiance factor at 1 (a white
#: surface facing the sun reads 1, so the albedo has units) instead of the ambient where the warm-up
#: left it, and raises that peak when more than 1 % of the face would need an albedo over 0.95 (a
#: bright photo): held-out relit PSNR 28.8 -> 30.1 dB raw; Grace Hopper's ID[dlib] 0.355 -> 0.329
#: (peak 1 without the cap: 0.39, her albedo clipped); docs/reconstruct.md, "The albedo cap".
#: Since 25 December (third session) each photo's ambient and sun share one colour
#: (``shared_light_colour``): with six free channels their split drifted to opposite casts on the
#: portraits (Grace Hopper: ambient (0.51, 0.27, 0.89), sun (4.1, 5.2, 3.3); purple background, tinted
#: albedo; now channel ratios 1.09 / 1.02 for the astronaut); tuning faces relit PSNR +0.11 / +0.15 dB
#: raw, landmarks +0.02 % (docs/reconstruct.md, "One light colour").
LIGHT_FIRST = {"warm_frac": 1 / 3, "lr_light": 0.08, "lr_light_after": 0.02, "dir_search_at": 0.5, "gauge": 0.34,
               "gauge_peak": 1.0, "albedo_cap": 0.95, "polish_iters": 20, "polish_sym": 0.5,
               "shared_light_colour": True}
#: ``reconstruct(smooth_fit=True)`` / ``--smooth-fit`` (22 December; opt-in): on top of the light-first
#: schedule, the albedo / light gauge, albedo smoothness 80 (20) during the fit and 20 polish steps of
#: the albedo alone at smoothness 20 after it, with 256 px fitting renders (:data:`SMOOTH_FIT_RES`).
#: Tuning faces (identity seed 8100): relit PSNR after one gain 28.3 -> 29.8 dB. Held out, mixed:
#: validation faces 28.4 -> 29.0 dB after one gain but 27.3 -> 26.3 dB raw; Grace Hopper's ID[dlib]
#: 0.391 -> 0.410 (0.373-0.395 over the default's runs); so not the default (docs/reconstruct.md).
#: ``refine(albedo_cap=...)``: the share of the face tile's texels allowed above the cap.
ALBEDO_CAP_SHARE = 0.01
#: Its gauge holds the ambient at ``ambient0`` from the first step, so it switches the peak and the cap of
#: :data:`LIGHT_FIRST`, which need a fractional gauge, off.
SMOOTH_FIT = {"gauge": True, "gauge_peak": None, "albedo_cap": None, "w_smooth": 80.0, "polish_iters": 20,
              "polish_smooth": 20.0}
SMOOTH_FIT_RES = 256
#: Weight of the landmark term in the photometric fit (0.15 from 17 to 22 December). With the
#: stronger expression prior (:data:`.landmark_fit.EXPRESSION_PRIOR`) the photo can be trusted more
#: than dlib: on the tuning faces (identity seed 8100) 0.15 -> 0.05 took the landmark reprojection
#: from 2.80 to 2.53 % of the eye distance (dlib's own points on tuning face 0 are rolled 2.4 deg
#: against the truth; the photo pulls the fit back) and, from three views, the vertex error from
#: 0.41 to 0.39 %; 0.02 was as good on the synthetic faces but a little worse on both portraits.
LANDMARK_WEIGHT = 0.05
#: Photometric iterations when none are given: the one-stage schedule, the light-first one (a third
#: of them warm up) for one photo and for several (two thirds: the 5-minute budget of three photos).
#: 90 / 60 until 23 December; 180 / 120 lowered the held-out landmark, vertex and scale-free relit
#: errors at 2x the fit's time (docs/reconstruct.md, "Longer fits"); 360 / 240 since 24 December
#: (tuning faces: landmarks 2.25 -> 1.86 % of the eye distance, vertex 0.377 -> 0.350 %, relit
#: after one gain 29.3 -> 29.4 dB but raw 27.2 -> 26.4 dB; docs/reconstruct.md, "360 iterations").
DEFAULT_ITERS, LIGHT_FIRST_ITERS, LIGHT_FIRST_ITERS_MULTI = 60, 360, 240
#: Weight of the albedo's left-right symmetry in the fit (the face tile is mirror-symmetric in u).
#: 0.5 until 25 December; 100 pins the albedo's brows and lips to both sides of the mesh at once,
#: which one photo otherwise leaves free to follow the fitted shape: tuning faces (identity seed
#: 8100) landmarks 1.80 -> 1.56 % of the eye distance, vertex error 0.36 -> 0.35 % (docs/reconstruct.md,
#: "The albedo's symmetry").
ALBEDO_SYMMETRY = 100.0


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float64), 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted smooth normals (V, 3) of ``verts`` (V, 3), differentiable
    (:func:`mi_lego.mesh.vertex_normals` of one mesh)."""
    from ..mesh import vertex_normals as batched

    return batched(verts, faces)[0]


@dataclass
class Crop:
    """A square crop of a photo resampled to ``res``: ``x0, y0`` (photo pixels of the crop's corner),
    ``scale`` (crop pixels per photo pixel), the crop's ``image`` float (res, res, 3) linear,
    ``srgb`` uint8, ``valid`` (res, res) inside the photo, ``mask`` (res, res) the face mask."""

    x0: float
    y0: float
    scale: float
    image: np.ndarray
    srgb: np.ndarray
    valid: np.ndarray
    mask: np.ndarray

    def camera_in_crop(self, cam: Camera, res: int) -> tuple[float, tuple[float, float], float, float, float]:
        """(fov_x deg, Mitsuba principal-point offsets, f, cx, cy) of ``cam`` seen through the crop."""
        f = cam.f * self.scale
        cx, cy = (cam.cx - self.x0) * self.scale, (cam.cy - self.y0) * self.scale
        fov = math.degrees(2 * math.atan(res / 2 / f))
        # measured convention of Mitsuba 3.9's perspective sensor (tests/reconstruct/test_scene.py)
        return fov, ((res / 2 - cx) / res, (res / 2 - cy) / res), f, cx, cy


def face_mask(lm_crop: np.ndarray, res: int) -> np.ndarray:
    """Skin mask (res, res) bool: the hull of jaw + brows, minus the eyes and the inner mouth."""
    from skimage.draw import polygon

    m = np.zeros((res, res), bool)
    outline = np.concatenate([lm_crop[0:17], lm_crop[26:16:-1]])
    rr, cc = polygon(outline[:, 1], outline[:, 0], (res, res))
    m[rr, cc] = True
    for idx, grow in ((list(range(36, 42)), 1.6), (list(range(42, 48)), 1.6), (list(range(60, 68)), 1.3)):
        p = lm_crop[idx]
        c = p.mean(0)
        p = c + (p - c) * grow
        rr, cc = polygon(p[:, 1], p[:, 0], (res, res))
        m[rr, cc] = False
    return m


#: :func:`skin_mask`: a mask pixel near the outline is not skin when its chromaticity lies further than
#: this (Mahalanobis units) from the skin's around the nose tip.
SKIN_MAHALANOBIS = 3.5


def chromaticity(linear: np.ndarray) -> np.ndarray:
    """float64 (..., 2): r and g over r + g + b of ``linear`` (..., 3) linear RGB (1e-4 added to
    each channel, so that black has one)."""
    x = np.asarray(linear, np.float64) + 1e-4
    return x[..., :2] / x.sum(-1, keepdims=True)


def skin_distance2(chroma: np.ndarray, ref: np.ndarray) -> np.ndarray | None:
    """Squared Mahalanobis distance (...,) of ``chroma`` (..., 2) from the pixels ``ref`` (N, 2)
    (a skin sample); None when ``ref`` has fewer than 20 pixels (too few to say what skin is)."""
    if len(ref) < 20:
        return None
    d = chroma - ref.mean(0)
    return np.einsum("...i,ij,...j->...", d, np.linalg.inv(np.cov(ref.T) + 1e-6 * np.eye(2)), d)


def skin_mask(linear: np.ndarray, mask: np.ndarray, lm_crop: np.ndarray, near: np.ndarray,
              threshold: float = SKIN_MAHALANOBIS) -> np.ndarray:
    """``mask`` bool (res, res) without the pixels within 0.25 eye distances of its edge and 0.5 of a
    point of ``near`` (K, 2) crop px whose chromaticity (of ``linear`` float (res, res, 3)) is more
    than ``threshold`` Mahalanobis units from the skin's, measured in the mask within 0.8 eye
    distances of the nose tip (``lm_crop`` (68, 2) crop px, point 30)."""
    from scipy import ndimage

    from .detect import eye_distance

    chroma = chromaticity(linear)
    eye = eye_distance(lm_crop)
    yy, xx = np.mgrid[:mask.shape[0], :mask.shape[1]]
    m2 = skin_distance2(chroma, chroma[mask & ((xx - lm_crop[30, 0]) ** 2 + (yy - lm_crop[30, 1]) ** 2 < (0.8 * eye) ** 2)])
    if m2 is None:
        return mask
    near = np.asarray(near, np.float64).reshape(-1, 2)
    close = ((xx[..., None] - near[:, 0]) ** 2 + (yy[..., None] - near[:, 1]) ** 2 < (0.5 * eye) ** 2).any(-1)
    band = ndimage.distance_transform_edt(mask) < 0.25 * eye
    return mask & ~(band & close & (m2 >= threshold ** 2))


def make_crop(rgb: np.ndarray, lm: np.ndarray, res: int, margin: float = 1.7,
              mask_lm: np.ndarray | None = None, skin_near: np.ndarray | None = None) -> tuple[Crop, np.ndarray]:
    """Square crop around the landmarks ``lm`` (68, 2) px (side = ``margin`` x their larger extent);
    returns the crop and the landmarks in crop pixels. ``mask_lm`` (68, 2) px: the skin mask's
    landmarks when they differ from ``lm`` (None: ``lm``); ``skin_near`` (K, 2) px: drop the mask's
    non-skin pixels near its edge around these points (:func:`skin_mask`; None: none)."""
    from PIL import Image

    lo, hi = lm.min(0), lm.max(0)
    c = (lo + hi) / 2
    side = float(margin * max(hi - lo))
    x0, y0 = float(c[0] - side / 2), float(c[1] - side / 2)
    scale = res / side
    box = (x0, y0, x0 + side, y0 + side)
    im = Image.fromarray(rgb).transform((res, res), Image.Transform.EXTENT, box, Image.Resampling.BILINEAR)
    ones = Image.fromarray(np.full(rgb.shape[:2], 255, np.uint8)).transform((res, res), Image.Transform.EXTENT, box,
                                                                              Image.Resampling.BILINEAR)
    srgb = np.asarray(im, dtype=np.uint8)
    valid = np.asarray(ones) > 250
    lmc = (lm - [x0, y0]) * scale
    mask = face_mask(lmc if mask_lm is None else (np.asarray(mask_lm) - [x0, y0]) * scale, res) & valid
    lin = srgb_to_linear(srgb / 255.0).astype(np.float32)
    if skin_near is not None and len(skin_near):
        mask = skin_mask(lin, mask, lmc, (np.asarray(skin_near) - [x0, y0]) * scale)
    return Crop(x0, y0, scale, lin, srgb, valid, mask), lmc


def _visible_in_mask(verts_cam: np.ndarray, normals_cam: np.ndarray, crop: Crop, f: float, cx: float, cy: float):
    """Pixel columns / rows int (N,) of the vertices (camera space (N, 3)) and a bool (N,) mask of
    those that project into the crop's face mask and face the camera (cos > 0.2)."""
    res = crop.mask.shape[0]
    z = np.maximum(-verts_cam[:, 2], 1e-4)
    u, v = cx + f * verts_cam[:, 0] / z, cy - f * verts_cam[:, 1] / z
    iu, iv = np.floor(u).astype(int), np.floor(v).astype(int)
    ok = (iu >= 0) & (iu < res) & (iv >= 0) & (iv < res)
    ok[ok] &= crop.mask[iv[ok], iu[ok]]
    view = -verts_cam / np.linalg.norm(verts_cam, axis=1, keepdims=True)
    ok &= (normals_cam * view).sum(1) > 0.2
    return iu, iv, ok


def estimate_light(verts_cam: np.ndarray, normals_cam: np.ndarray, crop: Crop, f: float, cx: float, cy: float,
                   search: bool = True):
    """Direction the light travels (camera space, unit) from the photo's luminance at the vertices
    that project into the face mask, against their normals.

    ``search`` (default): the direction whose shading ``a + s max(0, n . l)`` (a, s >= 0; a robust
    least-squares fit per direction) explains the luminance best, over a sphere of directions
    (:func:`_search_light`). Else a first-order SH fit, ``lum ~ c0 + c . n``: linear, but a face's
    normals point mostly at the camera, so ``c0`` and ``c_z`` trade off and attached shadows bias it
    (on the tuning faces, identity seed 8100: 9-13 deg from the true light with the search against
    13-23 deg, docs/reconstruct.md)."""
    iu, iv, ok = _visible_in_mask(verts_cam, normals_cam, crop, f, cx, cy)
    if ok.sum() < 50:
        return np.array([0.3, -0.4, -1.0]) / np.linalg.norm([0.3, -0.4, -1.0])
    lum = crop.image[iv[ok], iu[ok]] @ np.array([0.2126, 0.7152, 0.0722])
    if search:
        return -_search_light(normals_cam[ok], lum)
    A = np.concatenate([np.ones((ok.sum(), 1)), normals_cam[ok]], 1)
    coef, *_ = np.linalg.lstsq(A, lum, rcond=None)
    d = coef[1:]
    if np.linalg.norm(d) < 1e-6:
        d = np.array([0.0, 0.0, 1.0])
    d = d / np.linalg.norm(d)
    return -d  # travel direction: from the light toward the face


def _shading_fit_error(n: np.ndarray, lum: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Robust residual (D,) of the best ``a + s max(0, n . l)`` (a >= 0, s > 0; three weighted
    least-squares rounds, the last two reweighted towards L1) for each unit direction toward the light ``L`` (D, 3); inf where the
    fit needs a < 0 or s <= 0."""
    S = np.clip(n @ L.T, 0.0, None)                                      # (N, D)
    w = np.ones_like(S)
    for _ in range(3):
        sw, sx, sy = w.sum(0), (w * S).sum(0), (w * lum[:, None]).sum(0)
        sxx, sxy = (w * S * S).sum(0), (w * S * lum[:, None]).sum(0)
        det = np.maximum(sw * sxx - sx * sx, 1e-12)
        s_ = (sw * sxy - sx * sy) / det
        a = (sy - s_ * sx) / np.maximum(sw, 1e-12)
        r = np.abs(a + s_ * S - lum[:, None])
        w = 1.0 / np.sqrt(r + 1e-3)                                      # ~ L1: cast shadows, brows
    return np.where((a >= 0) & (s_ > 0), r.sum(0), np.inf)


def _search_light(n: np.ndarray, lum: np.ndarray, count: int = 1000) -> np.ndarray:
    """Unit direction toward the light (3,) minimising :func:`_shading_fit_error`: a Fibonacci
    sphere of ``count`` directions on the camera's side, then a finer one within 8 deg of the best."""
    def fib(m):
        k = np.arange(m) + 0.5
        phi, th = np.arccos(1 - 2 * k / m), np.pi * (1 + 5 ** 0.5) * k
        return np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)

    L = fib(count)
    L = L[L[:, 2] > -0.2]                                                # lit from the camera's side (or grazing)
    e = _shading_fit_error(n, lum, L)
    if not np.isfinite(e).any():
        return np.array([-0.3, 0.4, 1.0]) / np.linalg.norm([-0.3, 0.4, 1.0])
    best = L[int(np.argmin(e))]
    fine = fib(20000)
    fine = fine[fine @ best > np.cos(np.radians(8.0))]
    if len(fine):
        ef = _shading_fit_error(n, lum, fine)
        if np.isfinite(ef).any() and ef.min() < e.min():
            best = fine[int(np.argmin(ef))]
    return best


def reestimate_light(verts_cam: np.ndarray, normals_cam: np.ndarray, albedo_v: np.ndarray, crop: Crop, f: float,
                     cx: float, cy: float, d0: np.ndarray, iters: int = 300) -> np.ndarray:
    """Refined light travel direction (3,) camera space: a non-linear least-squares fit of the photo's
    shading (luminance / the current albedo's luminance at the vertices, ``albedo_v`` (N, 3) linear)
    to ``a + s max(0, n . -d)`` over the visible vertices in the face mask, from ``d0``. The linear
    first-order fit of :func:`estimate_light` is biased by the clamp and by the albedo; this is not."""
    iu, iv, ok = _visible_in_mask(verts_cam, normals_cam, crop, f, cx, cy)
    Y = np.array([0.2126, 0.7152, 0.0722])
    alum = albedo_v[ok] @ Y
    ok[ok] &= alum > 0.02
    if ok.sum() < 50:
        return d0
    shade = torch.as_tensor((crop.image[iv[ok], iu[ok]] @ Y) / (albedo_v[ok] @ Y), dtype=torch.float64)
    n = torch.as_tensor(normals_cam[ok], dtype=torch.float64)
    d = torch.tensor(-np.asarray(d0, dtype=np.float64), requires_grad=True)  # toward the light
    a = torch.tensor(float(shade.min()), dtype=torch.float64, requires_grad=True)
    s_ = torch.tensor(float(shade.max() - shade.min()), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([d, a, s_], lr=0.01)
    with torch.enable_grad():  # callers may be inside torch.no_grad()
        for _ in range(iters):
            opt.zero_grad()
            dn = d / d.norm()
            pred = a + s_ * (n @ dn).clamp_min(0)
            loss = torch.sqrt((pred - shade) ** 2 + 1e-4).mean()  # robust: cast shadows, eyebrows
            loss.backward()
            opt.step()
    out = (d / d.norm()).detach().numpy()
    return -out


def _ring(d: np.ndarray, angle_deg: float, count: int = 6) -> np.ndarray:
    """``count`` unit directions (count, 3) ``angle_deg`` from unit ``d`` (3,), evenly around it."""
    a = np.cross(d, [0.0, 1.0, 0.0] if abs(d[1]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    t = np.radians(angle_deg)
    phi = 2 * np.pi * np.arange(count) / count
    return np.cos(t) * d + np.sin(t) * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)


def search_direction(loss, d0: np.ndarray, step_deg: float = 8.0, rounds: int = 4) -> tuple[np.ndarray, float]:
    """Pattern search of a light travel direction (3,) unit: from ``d0``, try 6 directions
    ``step_deg`` around the best so far, move to the best improvement or halve the step; ``loss``
    maps a direction to a float (here: the rendered photo loss, cast shadows and ambient occlusion
    included, which the shading fit of :func:`estimate_light` leaves out). Returns (direction, loss)."""
    best = np.asarray(d0, np.float64) / np.linalg.norm(d0)
    f_best, step = loss(best), step_deg
    for _ in range(rounds):
        cands = _ring(best, step)
        fs = [loss(c) for c in cands]
        i = int(np.argmin(fs))
        if fs[i] < f_best:
            best, f_best = cands[i], fs[i]
        else:
            step /= 2
    return best, f_best


@dataclass
class PhotoFit:
    identity: np.ndarray
    expression: np.ndarray  # (P, n_exp)
    cameras: list[Camera]
    albedo: np.ndarray  # (H, W, 3) linear
    ambient: np.ndarray  # (P, 3)
    sun: np.ndarray  # (P, 3)
    sun_dir_cam: np.ndarray  # (P, 3)
    renders: list[np.ndarray]  # linear (res, res, 3) per photo
    history: list[float]
    metrics: list[dict]


def fill_unseen(tex: np.ndarray, seen: np.ndarray, reach: float = 6.0) -> np.ndarray:
    """``tex`` float (H, W, 3) with its texels outside ``seen`` bool (H, W) filled: the seen texels'
    median colour, blended toward the nearest seen texel's colour with weight ``exp(-d / reach)``
    (``d``: distance to it in texels), so the fill meets the seen albedo without a step. No photo
    constrains those texels (scalp, neck, the back of the head); left alone they keep whatever the
    start and the gauge's per-channel steps made of them. Without a seen texel: ``tex`` unchanged."""
    from scipy.ndimage import distance_transform_edt

    tex = np.asarray(tex, dtype=np.float32)
    seen = np.asarray(seen, dtype=bool)
    if not seen.any() or seen.all():
        return tex.copy()
    d, (iy, ix) = distance_transform_edt(~seen, return_indices=True)
    med = np.median(tex[seen], axis=0)
    w = np.exp(-d / reach)[..., None]
    out = np.where(seen[..., None], tex, med + w * (tex[iy, ix] - med))
    return out.astype(np.float32)


def refine(model, uvsplit, crops: list[Crop], lm_full: list[np.ndarray], init: LandmarkFit, *, res: int = 160,
           iters: int = DEFAULT_ITERS, spp: int = 8, w_lm: float = LANDMARK_WEIGHT, w_id: float = 2e-3, w_exp: float | None = None,
           w_smooth: float = 20.0, w_sym: float = ALBEDO_SYMMETRY, w_mean: float = 0.02, lr_tex: float = 0.03,
           fit_shape: bool = True, offsets: np.ndarray | None = None, relight_at: float = 0.0,
           share_expression: bool = False, light_search: bool = True, lr_light: float = 0.02, ambient0: float = 0.45,
           sun0: float = 1.6, warm_frac: float = 0.0, warm_smooth: float = 200.0, lr_light_after: float | None = None,
           dir_search_at: float | tuple = 0.0, gauge: bool | float = False, gauge_peak: float | None = None,
           albedo_cap: float | None = None, polish_iters: int = 0, polish_smooth: float = 20.0, polish_sym: float | None = None,
           shared_light_colour: bool = False, fill: bool = False, frozen_expr=(), slide_contour: bool = False, point_weights=None,
           albedo0: np.ndarray | None = None, progress=None, seed: int = 0) -> PhotoFit:
    """Photometric refinement of ``init`` against ``crops`` (see the module docstring); ``offsets``
    (68, 3) model units are added to the landmark vertices in the landmark term (as in the landmark fit);
    ``relight_at`` in (0, 1): at that fraction of the iterations, re-estimate each photo's light direction
    against the current albedo (:func:`reestimate_light`); 0: keep the first estimate.
    ``share_expression``: one expression for every photo (photo 1's initial one), as for a face that
    holds still while the photos are taken. ``light_search``: the initial light direction by a search
    over directions (default) or by the first-order SH fit (:func:`estimate_light`).
    Lighting: ``ambient0`` / ``sun0`` start the ambient and directional strengths (the albedo / light
    scale, which a photo does not determine, starts from them; without a gauge Adam's first steps,
    each about ``lr_light`` long, move it: 0.45 -> 0.53 ambient after one step of the light-first
    schedule), ``lr_light`` their Adam step;
    ``warm_frac`` / ``warm_smooth``: the first fraction of the iterations with the albedo smoothness
    weight multiplied (the light settles before the texture can take up the shading), after which
    the texture's Adam state is reset and the light's step becomes ``lr_light_after`` (None: unchanged);
    ``dir_search_at`` in (0, 1) (or a tuple of them): at that fraction, refine each light direction by
    :func:`search_direction` on the rendered loss (0: never). ``gauge``: hold the mean ambient at
    ``ambient0`` after every step (albedo x k under lights / k renders the same photo, so the scale is
    not the photo's to decide; without the gauge the regularisers, which grow with the albedo squared,
    drift it darker); a fraction in (0, 1): from that fraction of the iterations on, hold each colour
    channel's mean ambient at the value it has then (the scale and colour balance that the
    light-first warm-up found; each channel has its own albedo / light scale). ``gauge_peak`` (with a
    fractional ``gauge``): hold instead each channel's peak irradiance factor ``ambient + sun / pi`` (what a
    white surface facing the sun would read), with the colour balance the warm-up found and its mean over the
    channels at ``gauge_peak`` (1.0: the albedo in units of that white surface; None: the ambient where the
    warm-up left it). ``albedo_cap`` (with ``gauge_peak``): whenever, after a gauge step, more than
    :data:`ALBEDO_CAP_SHARE` of the face tile's texels have a channel above ``albedo_cap``, raise the held
    peak until they do not (the light x s, the albedo / s; never lowered): a photo brighter than the
    peak assumes then gets a brighter light instead of a clipped albedo. ``polish_iters``: after the fit,
    that many steps of the albedo alone (shape, pose and light held) with smoothness ``polish_smooth``
    (the cap does not act there): the fit runs against a smooth albedo, which
    suits the light and the shape, and the polish gives back the photo's detail (0: none);
    ``polish_sym``: the polish's symmetry weight (None: ``w_sym``). ``shared_light_colour``: each
    photo's ambient and sun share one colour (ambient = a c, sun = s c; c (3,) with mean 1, a and s
    scalars) instead of six free channels, whose split between the two drifts to opposite colour casts
    on real photos (an ambient / sun split per channel is all the photo's shading constrains).
    ``fill``: at the end, the texels no photo's face mask sees take the seen albedo's colour
    (:func:`fill_unseen`; the seen ones: where the photo term's gradient reaches, two texels dilated).
    ``w_exp``: the L1 expression prior (None: :data:`.landmark_fit.EXPRESSION_PRIOR`), ``frozen_expr``:
    expression indices held at 0 (``reconstruct`` passes the gaze shapes); ``slide_contour``: the
    landmark term's jaw contour slides along the face's outline (:class:`.landmark_fit.ContourSlider`);
    ``point_weights``: None, or P arrays (68,) multiplying the landmark term's weights per photo (as in
    :func:`.landmark_fit.fit_landmarks`). ``albedo0``: float (*TEX_SHAPE, 3) linear albedo to start from
    (None: the photos' mean skin colour); with ``lr_tex=0`` it is held (the validation's oracle).
    :data:`LIGHT_FIRST` (``mi-lego reconstruct``'s default) switches the warm-up, the direction
    search, the gauge with the peak at 1, the albedo cap and one light colour on, :data:`SMOOTH_FIT` (``--smooth-fit``)
    the gauge and the polish; measured on the tuning and validation faces and the portraits in
    docs/reconstruct.md."""
    from .landmark_fit import EXPRESSION_PRIOR, ContourSlider
    from .scene import PhotoScene

    if w_exp is None:
        w_exp = EXPRESSION_PRIOR
    if albedo0 is not None:  # checked before any scene is built
        albedo0 = np.asarray(albedo0, dtype=np.float32)
        if albedo0.shape != TEX_SHAPE + (3,) or not np.isfinite(albedo0).all():
            raise ValueError(f"refine: albedo0 must be a finite {TEX_SHAPE + (3,)} array, got shape {albedo0.shape}")
    P = len(crops)
    src = torch.as_tensor(uvsplit.source)
    faces_t = model.faces
    uv = uvsplit.uv.copy()
    uv[:, 0] /= 2.0
    uv[:, 1] = 1.0 - uv[:, 1]
    scenes, cam_info = [], []
    for p in range(P):
        fov, ppo, f, cx, cy = crops[p].camera_in_crop(init.cameras[p], res)
        scenes.append(PhotoScene(uvsplit.faces, uv, TEX_SHAPE, res=res, fov_x=fov, ppo=ppo, spp=spp))
        cam_info.append((f, cx, cy))

    ident = torch.tensor(init.identity, dtype=torch.float32, requires_grad=fit_shape)
    expr = torch.tensor(init.expression[:1] if share_expression else init.expression, dtype=torch.float32,
                        requires_grad=fit_shape)
    rvec = torch.tensor(np.stack([c.rvec for c in init.cameras]), dtype=torch.float32, requires_grad=True)
    tvec = torch.tensor(np.stack([c.t for c in init.cameras]), dtype=torch.float32, requires_grad=True)

    def posed(v: torch.Tensor, p: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Photo ``p``'s camera-space positions and vertex normals (V, 3) of model-frame ``v`` (V, 3)."""
        vc = to_camera(v, rvec[p], tvec[p])
        return vc, vertex_normals(vc, faces_t)

    with torch.no_grad():
        v0 = model(ident[None], expr).expand(P, -1, -1)
        sun_dirs, base = [], []
        for p in range(P):
            vc, n = posed(v0[p], p)
            sun_dirs.append(estimate_light(vc.numpy(), n.numpy(), crops[p], *cam_info[p], search=light_search))
            base.append(crops[p].image[crops[p].mask].mean(0))
            scenes[p].set_sun(sun_dirs[p])
    mean_col = np.mean(base, 0)
    # the mean skin colour of the photos under a unit-ish shading guess, unless an albedo is given
    tex0 = np.broadcast_to(np.clip(mean_col / 0.9, 0.02, 0.98), TEX_SHAPE + (3,)) if albedo0 is None else albedo0
    tex = torch.tensor(np.array(tex0, dtype=np.float32), dtype=torch.float32, requires_grad=True)
    # the light: strengths times a colour; free channels: (P, 3) strengths and a fixed white colour
    # (x 1.0 is exact, so this is the six-channel light as it was); shared: (P, 1) strengths and a
    # fitted colour (its mean over the channels held at 1 after every step)
    n_ch = 1 if shared_light_colour else 3
    amb_s = torch.full((P, n_ch), float(ambient0), requires_grad=True)
    sun_s = torch.full((P, n_ch), float(sun0), requires_grad=True)
    col = torch.ones((P, 3), requires_grad=shared_light_colour)

    def lights() -> tuple[torch.Tensor, torch.Tensor]:
        """Ambient and sun irradiance (P, 3) linear, before the clamp at 0."""
        return amb_s * col, sun_s * col

    def scale_lights_(k, divide: bool = False) -> None:
        """Multiply (``divide``: divide) both lights by ``k`` (a scalar or (3,) per channel), in place."""
        for t in ((col,) if shared_light_colour else (amb_s, sun_s)):
            t.div_(k) if divide else t.mul_(k)

    targets = [torch.from_numpy(c.image) for c in crops]
    gam = [((t.clamp_min(0) + 1e-3) ** (1 / 2.2)) for t in targets]
    masks = [torch.from_numpy(c.mask.astype(np.float32))[..., None] for c in crops]

    def photo_term(img: torch.Tensor, p: int) -> torch.Tensor:
        """Robust error of render ``img`` float (res, res, 3) linear against photo ``p``: gamma space, face mask."""
        r = ((img.clamp_min(0) + 1e-3) ** (1 / 2.2) - gam[p]) * masks[p]
        return torch.sqrt(r * r + 1e-4).sum() / masks[p].sum().clamp_min(1) / 3

    lmt = [torch.as_tensor(l, dtype=torch.float32) for l in lm_full]
    eyes = [float(np.linalg.norm(l[36:42].mean(0) - l[42:48].mean(0))) for l in lm_full]
    lws = [landmark_weights() * (1.0 if point_weights is None else torch.as_tensor(point_weights[p], dtype=torch.float32))
           for p in range(P)]
    slider = ContourSlider(model) if slide_contour else None
    d_lm = torch.zeros(68, 3) if offsets is None else torch.as_tensor(offsets, dtype=torch.float32)

    def lm_cam(v: torch.Tensor, p: int) -> torch.Tensor:
        """Photo ``p``'s (offset) landmark points (68, 3) in camera space, from model-frame ``v`` (V, 3)."""
        return to_camera(v[model.landmarks] + d_lm, rvec[p], tvec[p])

    groups = [{"params": [tex], "lr": lr_tex}, {"params": [amb_s, sun_s] + ([col] if shared_light_colour else []), "lr": lr_light},
              {"params": [rvec], "lr": 0.002}, {"params": [tvec], "lr": 0.004}]
    if fit_shape:
        groups.append({"params": [ident], "lr": 0.02})
        groups.append({"params": [expr], "lr": 0.01})
    opt = torch.optim.Adam(groups)
    light_group = opt.param_groups[1]  # its step changes after the warm-up
    W2 = TEX_SHAPE[1] // 2

    def albedo_reg(ws: float, wsym: float = w_sym) -> torch.Tensor:
        """Smoothness (weight ``ws``), left-right symmetry (``wsym``) and pull to the mean colour of ``tex``."""
        dx = tex[:, 1:] - tex[:, :-1]
        dy = tex[1:] - tex[:-1]
        face_tile = tex[:, :W2]
        return (ws * ((dx ** 2).mean() + (dy ** 2).mean()) + wsym * ((face_tile - face_tile.flip(1)) ** 2).mean()
                + w_mean * ((tex - tex.mean((0, 1))) ** 2).mean())

    search_its = {int(a * iters) for a in np.atleast_1d(dir_search_at) if a > 0}
    if isinstance(gauge, bool):
        gauge_from = 0 if gauge else None
    elif 0.0 < gauge < 1.0:
        gauge_from = int(gauge * iters)
    else:
        raise ValueError(f"gauge: True, False or a fraction of the iterations in (0, 1), not {gauge!r}")
    if gauge_peak is not None and (isinstance(gauge, bool) or not (math.isfinite(gauge_peak) and gauge_peak > 0)):
        raise ValueError(f"gauge_peak: a positive number with a fractional gauge, not {gauge_peak!r} "
                         f"with gauge={gauge!r}")
    if albedo_cap is not None and (gauge_peak is None or not (math.isfinite(albedo_cap) and 0 < albedo_cap <= 1)):
        raise ValueError(f"albedo_cap: a number in (0, 1] with gauge_peak, not {albedo_cap!r} "
                         f"with gauge_peak={gauge_peak!r}")
    gauge_ref = float(ambient0)
    history = []
    uv_px = np.clip(np.floor(uv * np.array([TEX_SHAPE[1], TEX_SHAPE[0]])).astype(int), 0,
                    [TEX_SHAPE[1] - 1, TEX_SHAPE[0] - 1])  # split vertex -> texel (x, y)
    for it in range(iters):
        if relight_at > 0 and it == int(relight_at * iters):
            with torch.no_grad():
                v_now = model(ident[None], expr).expand(P, -1, -1)
                alb_v = tex.detach().numpy()[uv_px[:, 1], uv_px[:, 0]]
                for p in range(P):
                    vc, n = posed(v_now[p], p)
                    sun_dirs[p] = reestimate_light(vc[src].numpy(), n[src].numpy(), alb_v, crops[p], *cam_info[p],
                                                   sun_dirs[p])
                    scenes[p].set_sun(sun_dirs[p])
        if it in search_its:
            with torch.no_grad():
                v_now = model(ident[None], expr).expand(P, -1, -1)
                for p in range(P):
                    vc, n = posed(v_now[p], p)
                    amb, sun = lights()

                    def photo_loss(d, p=p, vc=vc, n=n, amb=amb, sun=sun):
                        scenes[p].set_sun(d)
                        img = torch.from_numpy(scenes[p].render_np(vc[src], n[src], tex.clamp(0.0, 1.0),
                                                                   amb[p].clamp_min(0), sun[p].clamp_min(0), seed=5))
                        return float(photo_term(img, p))

                    sun_dirs[p], _ = search_direction(photo_loss, sun_dirs[p])
                    scenes[p].set_sun(sun_dirs[p])
        opt.zero_grad()
        warm = it < warm_frac * iters
        light_group["lr"] = lr_light if warm or lr_light_after is None else lr_light_after
        if it == math.ceil(warm_frac * iters) and it > 0:
            # the texture's Adam moments were shaped by the heavy smoothness: without this reset the
            # albedo stays too smooth (astronaut photo PSNR 26.7 against 31.0 dB, docs/reconstruct.md)
            opt.state.pop(tex, None)
        verts = model(ident[None], expr).expand(P, -1, -1)  # (P, V, 3)
        amb, sun = lights()
        total = 0.0
        for p in range(P):
            vc, n = posed(verts[p], p)
            img = scenes[p].render(vc[src], n[src], tex.clamp(0.0, 1.0), amb[p].clamp_min(0), sun[p].clamp_min(0),
                                   seed=seed * 100003 + it * 31 + p)
            photo = photo_term(img, p)
            f = torch.tensor(init.cameras[p].f)
            uvl = project(lm_cam(verts[p], p), f, init.cameras[p].cx, init.cameras[p].cy)
            if slider is not None:
                cam = init.cameras[p]
                uvl = slider.apply(uvl, to_camera(verts[p][slider.region], rvec[p], tvec[p]),
                                   lambda x: project(x, f, cam.cx, cam.cy), lmt[p])
            r2 = ((uvl - lmt[p]) ** 2).sum(-1) / eyes[p] ** 2
            lm_loss = (lws[p] * torch.sqrt(r2 + 4e-4)).sum() / lws[p].sum()
            total = total + (photo + w_lm * lm_loss) / P
        ws = w_smooth * (warm_smooth if warm else 1.0)  # light first, against a smooth albedo
        reg = albedo_reg(ws)
        if fit_shape:
            reg = reg + w_id * (ident ** 2).mean() + w_exp * expr.abs().mean()
        total = total + reg
        total.backward()
        opt.step()
        with torch.no_grad():
            expr.clamp_(0.0, 1.0)
            expr[:, list(frozen_expr)] = 0.0
            ident.clamp_(-4.0, 4.0)
            if shared_light_colour:  # the colour's scale into the strengths (the lights unchanged)
                c_mean = col.mean(1, keepdim=True).clamp_min(1e-6)
                col.div_(c_mean)
                amb_s.mul_(c_mean)
                sun_s.mul_(c_mean)
            if gauge_from is not None and it >= gauge_from:
                # albedo x k with the lights / k renders the same photo, in each colour channel: hold
                # the ambient (its mean at ambient0 for gauge=True; each channel's mean over the
                # photos where it was when a fractional gauge begins), so the regularisers (which
                # scale with the albedo squared) cannot lower themselves by darkening the albedo and
                # brightening the light, nor, with only the mean held, by trading one channel's light
                # against another's (Grace Hopper's photo: green ambient 0.40 -> 0.05)
                amb, sun = lights()
                held = amb if gauge_peak is None else amb + sun / math.pi  # (P, 3)
                if it == gauge_from and not isinstance(gauge, bool):
                    gauge_ref = held.mean(0).clamp_min(1e-4)
                    if gauge_peak is not None:
                        gauge_ref = gauge_ref * (gauge_peak / gauge_ref.mean())
                k = (amb.mean() / gauge_ref) if isinstance(gauge, bool) else held.mean(0) / gauge_ref
                if bool((k > 0).all()):
                    scale_lights_(k, divide=True)
                    tex.mul_(k)
                if albedo_cap is not None:
                    # a bright photo: the fixed peak would need an albedo over 1, which the clamp cuts
                    # (Grace Hopper at peak 1: 6 % of the face tile at the limit); raise the peak instead.
                    # Before the clamp, so the gauge's first step can move straight to the needed peak
                    q = float(torch.quantile(tex[:, :W2].amax(-1).flatten(), 1.0 - ALBEDO_CAP_SHARE))
                    if q > albedo_cap:
                        s_up = q / albedo_cap
                        scale_lights_(s_up)
                        tex.div_(s_up)
                        gauge_ref = gauge_ref * s_up
            tex.clamp_(0.0, 1.0)
        history.append(float(total.detach()))
        if progress is not None:
            progress(1)

    # shape, pose and light are final from here on: the polish, the fill and the last renders share them
    with torch.no_grad():
        verts = model(ident[None], expr).expand(P, -1, -1)
        fixed = [posed(verts[p], p) for p in range(P)]
        amb, sun = lights()
        light = [(amb[p].clamp_min(0), sun[p].clamp_min(0)) for p in range(P)]
    if polish_iters > 0:
        opt_tex = torch.optim.Adam([tex], lr=lr_tex)
        for it in range(polish_iters):
            opt_tex.zero_grad()
            total = albedo_reg(polish_smooth, w_sym if polish_sym is None else polish_sym)
            for p in range(P):
                vc, n = fixed[p]
                img = scenes[p].render(vc[src], n[src], tex.clamp(0.0, 1.0), *light[p],
                                       seed=seed * 100003 + (iters + it) * 31 + p)
                total = total + photo_term(img, p) / P
            total.backward()
            opt_tex.step()
            with torch.no_grad():
                tex.clamp_(0.0, 1.0)
            history.append(float(total.detach()))
            if progress is not None:
                progress(1)

    if fill:
        # which texels the photos see: where the photo term's gradient reaches (one more render each)
        from scipy.ndimage import binary_dilation

        probe = tex.detach().clone().requires_grad_(True)
        for p in range(P):
            vc, n = fixed[p]
            img = scenes[p].render(vc[src], n[src], probe, *light[p], seed=seed * 100003 + 7919 + p)
            photo_term(img, p).backward()
        seen = binary_dilation(probe.grad.abs().amax(-1).numpy() > 0, iterations=2)
        with torch.no_grad():
            tex.copy_(torch.from_numpy(fill_unseen(tex.detach().numpy(), seen)))
    renders, metrics = [], []
    with torch.no_grad():
        for p in range(P):
            vc, n = fixed[p]
            img = scenes[p].render_np(vc[src], n[src], tex, *light[p], spp=32, seed=7)
            renders.append(img)
            m = crops[p].mask
            e = linear_to_srgb(img)[m] - crops[p].srgb[m] / 255.0
            mse = float((e ** 2).mean())
            uvl = project(lm_cam(verts[p], p), torch.tensor(init.cameras[p].f), init.cameras[p].cx,
                          init.cameras[p].cy).numpy()
            # over the points the fit used (the contour check's left-out points are off the face:
            # measured against them the fit would read as worse the better it ignores them)
            used = np.ones(68, bool) if point_weights is None else np.asarray(point_weights[p]) > 0
            lm_rms = float(np.sqrt(((uvl - lm_full[p]) ** 2).sum(1)[used].mean()))
            metrics.append({"psnr_mask_db": float(10 * np.log10(1.0 / max(mse, 1e-12))),
                            "mae_mask_srgb": float(np.abs(e).mean()), "landmark_rms_px": lm_rms,
                            "landmark_rms_pct_eye": 100 * lm_rms / eyes[p], "landmark_points": int(used.sum()),
                            "mask_pixels": int(m.sum())})
    cams = [Camera(rvec[p].detach().double().numpy(), tvec[p].detach().double().numpy(), init.cameras[p].f,
                   init.cameras[p].cx, init.cameras[p].cy, init.cameras[p].size) for p in range(P)]
    return PhotoFit(ident.detach().numpy().copy(), expr.detach().expand(P, -1).numpy().copy(), cams,
                    tex.detach().numpy().copy(),
                    amb.detach().clamp_min(0).numpy().copy(), sun.detach().clamp_min(0).numpy().copy(),
                    np.stack(sun_dirs), renders, history, metrics)
