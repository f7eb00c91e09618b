"""Synthetic photos with known truth (validation, tests): face-model faces with procedural UV
albedo textures, rendered by Mitsuba (:class:`.scene.PhotoScene`) under a chosen pose, light and
camera, optionally over background clutter, JPEG-compressed; optionally with the eyes and mouth
interior (ICT's full-model eyeballs, teeth, gums / tongue, mouth socket; :func:`interior_truth`),
without which the photos have holes where the eyes and the inner mouth are."""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
import torch

from .landmark_fit import project, rodrigues, to_camera
from .photometric import TEX_SHAPE, linear_to_srgb, vertex_normals


def procedural_albedo(model, uvsplit, seed: int) -> np.ndarray:
    """Linear albedo (H, W, 3): a random skin tone, smooth mottling, darker brows, redder lips
    (blobs around ICT's brow / mouth landmark vertices in UV space), mirror-symmetric face tile."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    H, W = TEX_SHAPE
    tone = np.array([0.62, 0.42, 0.33]) * rng.uniform(0.55, 1.15) + rng.normal(0, 0.03, 3)
    noise = gaussian_filter(rng.normal(0, 1, (H, W, 3)), (6, 6, 0))
    noise = noise / (noise.std() + 1e-9) * 0.04
    tex = np.clip(tone + noise, 0.03, 0.95)
    uv = uvsplit.uv[:model.n_verts].astype(np.float64)
    yy, xx = np.mgrid[0:H, 0:W]

    def blob(lms, colour, sigma, strength):
        nonlocal tex
        for i in lms:
            u, v = uv[int(model.landmarks[i])]
            cx, cy = u / 2 * W, (1 - v) * H
            g = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma ** 2))[..., None]
            tex = tex * (1 - strength * g) + np.asarray(colour) * strength * g

    blob(range(17, 27), [0.12, 0.08, 0.06], 2.2, 0.7)
    blob(range(48, 60), [0.55, 0.18, 0.18], 2.0, 0.6)
    half = W // 2
    face = tex[:, :half]
    tex[:, :half] = 0.5 * (face + face[:, ::-1])
    return np.clip(tex, 0.02, 0.95).astype(np.float32)


@dataclass
class SynthPhoto:
    """A rendered photo (``jpeg`` bytes, ``rgb`` uint8 after compression) with its truth:
    ``verts`` (V, 3) model frame, ``identity``, ``expression``, ``rvec``, ``t``, ``f``, ``landmarks``
    (68, 2) projected truth, ``mask`` (H, W) mesh coverage."""

    jpeg: bytes
    rgb: np.ndarray
    verts: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    rvec: np.ndarray
    t: np.ndarray
    f: float
    landmarks: np.ndarray
    mask: np.ndarray
    linear: np.ndarray


def interior_truth(seed: int, full=None):
    """(full FaceModel, :class:`.interior.Interior` with a true ``albedo``) for :func:`render_photo`:
    per-part base colours (:data:`.interior.DEFAULT_ALBEDO`) with a random iris colour (brown to
    blue-grey, both eyes alike), a random sclera / teeth tint and per-vertex mottling. ``full``:
    the ``full`` FaceModel, if already loaded."""
    from ..face import FaceModel
    from .interior import DEFAULT_ALBEDO, PART_NAMES, interior_topology

    full = full if full is not None else FaceModel("full")
    it = interior_topology(full.faces.numpy(), full.n_verts)
    rng = np.random.default_rng(seed)
    base = {n: np.asarray(DEFAULT_ALBEDO[n], np.float64) for n in PART_NAMES}
    iris = np.array([0.10, 0.06, 0.04]) + rng.uniform(0, 1) * np.array([0.10, 0.14, 0.18])
    base["iris_left"] = base["iris_right"] = iris
    for n in ("sclera_left", "sclera_right", "teeth"):
        base[n] = base[n] * rng.uniform(0.9, 1.1)
    alb = np.stack([base[PART_NAMES[k]] for k in it.part])
    # ICT's eyeballs are two nested spheres (sclera, iris) whose textures (transparent cornea, iris
    # disc) engines read from UVs; here, by the angle from the eye's forward axis (+z: the neutral
    # face looks down +z): iris within 30 deg (an iris of about 6 mm on a 12 mm eyeball), pupil 10
    with torch.no_grad():
        v = full(torch.zeros(1, full.n_identity))[0].numpy()[it.index].astype(np.float64)
    for side in ("left", "right"):
        eye = np.isin(it.part, [PART_NAMES.index(f"sclera_{side}"), PART_NAMES.index(f"iris_{side}")])
        d = v - v[it.part == PART_NAMES.index(f"sclera_{side}")].mean(0)
        a = np.degrees(np.arccos(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1)))
        alb[eye & (a < 30)] = iris
        alb[eye & (a < 10)] = (0.02, 0.02, 0.02)
    alb *= 1 + rng.normal(0, 0.04, alb.shape)
    it.albedo = np.clip(alb, 0.02, 0.95).astype(np.float32)
    return full, it


def clutter(size: int, seed: int) -> np.ndarray:
    """A busy background (size, size, 3) linear: random rectangles, discs and noise."""
    rng = np.random.default_rng(seed)
    img = np.broadcast_to(rng.uniform(0.1, 0.7, 3), (size, size, 3)).copy()
    yy, xx = np.mgrid[0:size, 0:size]
    for _ in range(40):
        c = rng.uniform(0.02, 0.9, 3)
        x0, y0 = rng.integers(0, size, 2)
        if rng.random() < 0.5:
            w, h = rng.integers(size // 20, size // 3, 2)
            img[y0:y0 + h, x0:x0 + w] = c
        else:
            r = rng.integers(size // 30, size // 6)
            img[(xx - x0) ** 2 + (yy - y0) ** 2 < r * r] = c
    img += rng.normal(0, 0.02, img.shape)
    return np.clip(img, 0, 1)


def render_photo(scene_cache: dict, model, uvsplit, albedo, identity, expression, *, yaw_deg=0.0, pitch_deg=0.0,
                 dist=3.0, fov=30.0, size=512, sun_dir=(0.4, -0.4, -1.0), sun=2.0, ambient=0.45,
                 background=None, jpeg_quality=88, spp=64, seed=0, verts_override=None,
                 t_override=None, interior=None) -> SynthPhoto:
    """Render one synthetic photo (camera at the origin looking down -z, principal point centred).
    ``interior``: :func:`interior_truth`'s (full model, Interior), posed by the same identity and
    expression and rendered with the face (not with ``verts_override``), or None (holes)."""
    from PIL import Image

    from .scene import PhotoScene

    key = (size, fov, interior is not None)
    if key not in scene_cache:
        uv = uvsplit.uv.copy()
        uv[:, 0] /= 2.0
        uv[:, 1] = 1.0 - uv[:, 1]
        scene_cache[key] = PhotoScene(uvsplit.faces, uv, TEX_SHAPE, res=size, fov_x=fov, spp=spp,
                                      interior=None if interior is None else interior[1])
    sc = scene_cache[key]
    sc.set_sun(sun_dir)
    ident = torch.as_tensor(identity, dtype=torch.float32)
    expr = torch.as_tensor(expression, dtype=torch.float32)
    rvec = torch.tensor([math.radians(pitch_deg), math.radians(yaw_deg), 0.0])
    with torch.no_grad():
        v = model(ident[None], expr[None])[0] if verts_override is None else torch.as_tensor(
            verts_override, dtype=torch.float32)
        # centre the head on the optical axis at distance ``dist`` (eye level)
        t = torch.tensor([0.0, -0.1, -dist]) - (rodrigues(rvec) @ v[model.landmarks].mean(0)) * torch.tensor([1, 1, 0])
        if t_override is not None:
            t = torch.as_tensor(t_override, dtype=torch.float32)
        vc = to_camera(v, rvec, t)
        if interior is not None:
            full, it = interior
            if verts_override is not None:
                raise ValueError("render_photo: an interior is posed from identity / expression, not verts_override")
            v_in = full(ident[None], expr[None])[0][torch.as_tensor(it.index)]
            sc.set_interior(to_camera(v_in, rvec, t).numpy(), it.albedo)
        n = vertex_normals(vc, model.faces)
        src = torch.as_tensor(uvsplit.source)
        amb = np.full(3, ambient, np.float32)
        img = sc.render_np(vc[src], n[src], torch.as_tensor(albedo), amb, np.full(3, sun, np.float32),
                           seed=seed, spp=spp)
        mask = sc.mask_np(vc[src]) > 0.5
        f = size / 2 / math.tan(math.radians(fov / 2))
        lm = project(vc[model.landmarks], f, size / 2, size / 2).numpy().astype(np.float64)
    if background is not None:
        from scipy.ndimage import gaussian_filter

        soft = gaussian_filter(mask.astype(np.float64), 0.7)[..., None]
        img = img * soft + background * (1 - soft)
    srgb = np.round(linear_to_srgb(img) * 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(srgb).save(buf, format="JPEG", quality=int(jpeg_quality))
    rgb = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    return SynthPhoto(buf.getvalue(), rgb, v.numpy(), np.asarray(identity), np.asarray(expression),
                      rvec.numpy(), t.numpy(), f, lm, mask, img)
