"""``reconstruct``: photo(s) of one person -> a textured, animatable ICT-FaceKit face.

Steps: read the photos (:mod:`.image`), find the face and its 68 landmarks (:mod:`.detect`), fit
identity / expression / pose / focal length to the landmarks (:mod:`.landmark_fit`), refine shape,
expression, pose, a UV albedo texture and the lighting photometrically through Mitsuba
(:mod:`.photometric`), and write

- ``mesh.obj`` (+ ``mesh.mtl``): the fitted face (identity + expression of photo 1), ICT's UVs
  (``vt`` u halved: both UDIM tiles in one texture), template vertex order (head region);
- ``neutral.obj``: the same identity with a neutral expression (the avatar's rest shape);
- ``albedo.png``: the albedo texture (sRGB);
- ``interior.ply`` / ``interior_neutral.ply``: ICT's eyeballs, teeth, gums / tongue and mouth
  socket at the fitted / neutral expression, with per-vertex colours (sRGB) estimated from the
  photos (:mod:`.interior`; left out, with a note, when the data folder lacks the full model);
- ``avatar.glb``: the neutral head (UVs, albedo texture) and the interior (vertex colours), with
  ICT's 53 ARKit-named blend shapes as morph targets and a clip to the fitted expression
  (:mod:`mi_lego.export.avatar`);
- ``figure.png``: per photo, crop / render (with the interior) / error map;
- ``reconstruction.json``: coefficients, cameras, lighting, fit metrics, timings, notes.

Every photo is read and its face found before anything is written: a bad input writes nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np

from ..io import atomic_path, atomic_write_text
from ..render.backend import single_threaded
from .detect import MIN_EYE_PX, UNSTABLE_SPREAD, Detection, LandmarkDetector, off_skin_contour
from .image import Photo, ReconstructError, load_photo

LICENCE_NOTE = ("dlib's 68-point landmark model (face_recognition_models) was trained on iBUG 300-W, "
                "licensed for research use only")
RESULT_JSON = "reconstruction.json"


def prepare(paths, face: int | None = None, min_eye_px: float = MIN_EYE_PX, detector=None):
    """Read every photo and find its face; raises :class:`ReconstructError` before any output."""
    if not paths:
        raise ReconstructError("no photo given")
    photos = [load_photo(p) for p in paths]
    det = detector or LandmarkDetector()
    dets = [det.detect(ph, face=face, min_eye_px=min_eye_px) for ph in photos]
    return photos, dets


def unstable_note(d: Detection) -> str:
    """Why detection ``d`` (:attr:`.detect.Detection.unstable`) is not trusted."""
    return (f"dlib's landmarks are unstable on this photo: they move by {100 * d.spread:.1f} % of the eye distance "
            f"when the face box moves by 8 % (sound detections: up to about 5 %; threshold {100 * UNSTABLE_SPREAD:g} %), "
            "so its shape model's fit probably failed")


def drop_unstable(photos: list[Photo], dets: list[Detection]):
    """The photos whose landmarks to fit: with several photos, those where dlib's points are
    unstable (:attr:`.detect.Detection.unstable`) are left out, as long as one stable photo is left;
    a single photo, or all photos unstable, are kept (``reconstruct`` notes that the fit may be
    wrong). Returns ``(photos, dets, left_out)``, ``left_out``: one record dict per photo left out."""
    stable = [not d.unstable for d in dets]
    if len(photos) > 1 and any(stable) and not all(stable):
        left_out = [{"photo": str(ph.path), "landmark_spread_pct_eye": 100 * d.spread,
                     "note": unstable_note(d) + ": left out of the fit"}
                    for ph, d, ok in zip(photos, dets, stable) if not ok]
        return ([ph for ph, ok in zip(photos, stable) if ok], [d for d, ok in zip(dets, stable) if ok], left_out)
    return photos, dets, []


#: Render / crop size of the photometric fit (pixels); ``smooth_fit`` uses
#: :data:`.photometric.SMOOTH_FIT_RES` unless ``res`` is given.
DEFAULT_RES = 160
#: share of the face tile at the albedo's upper limit above which the record notes it (the
#: portraits: at most 0.02 % by default and with --light-peak warmup; astronaut 0.3 % and Grace
#: Hopper 6 % at peak 1 without the albedo cap)
ALBEDO_LIMIT_NOTE = 0.02


def light_peak(text: str) -> float | str:
    """``--light-peak``'s value (an argparse type): a number, checked by :func:`reconstruct`, or ``warmup``."""
    return "warmup" if text.strip().lower() == "warmup" else float(text)


def albedo_at_limit(albedo: np.ndarray, limit: float = 0.995) -> float:
    """Share (0..1) of the face tile's texels (the left half of ``albedo``: float (H, W, 3), linear,
    0..1) with any channel at or above ``limit``."""
    albedo = np.asarray(albedo)
    return float((albedo[:, : albedo.shape[1] // 2] >= limit).any(-1).mean())


def reconstruct(paths, out: str | os.PathLike, *, face: int | None = None, min_eye_px: float = MIN_EYE_PX,
                res: int | None = None, iters: int | None = None, lm_iters: int = 300, spp: int = 8, seed: int = 0,
                progress: bool = True, photos_dets=None, model=None, lm_offsets: bool = True, refine_kw: dict | None = None,
                same_camera: bool = False, same_expression: bool = False, light_first: bool = True,
                smooth_fit: bool = False, freeze_gaze: bool = True, slide_contour: bool = True,
                lm_kw: dict | None = None, check_contour: bool = True, deterministic: bool = False,
                light_peak: float | str | None = None, light_colour: str | None = None) -> dict:
    """Reconstruct from ``paths`` (one person) into folder ``out``; returns the JSON record.
    ``lm_offsets``: correct dlib's points for their definition gap to ICT's landmark vertices
    (:mod:`.landmark_offsets`, learned on synthetic training faces); ``refine_kw``: extra keyword
    arguments of :func:`.photometric.refine` (regulariser weights, learning rates).
    Several photos: ``same_camera`` fits one focal length for all of them (one camera, one zoom;
    the photos must have one size), ``same_expression`` one expression (a face held still while it
    is photographed from several sides); by default each photo has its own of both.
    ``light_first``: the light-first schedule (:data:`.photometric.LIGHT_FIRST`, the default since
    22 December; ``refine_kw`` still overrides it); False: the one-stage schedule. ``iters``:
    photometric iterations (default :data:`.photometric.LIGHT_FIRST_ITERS`, 360, for one photo and
    ``LIGHT_FIRST_ITERS_MULTI``, 240, for several; 60 without ``light_first``). ``smooth_fit``: add
    :data:`.photometric.SMOOTH_FIT` (gauge, smoother albedo during the fit, albedo polish; 256 px unless
    ``res`` is given); opt-in, measured in docs/reconstruct.md. ``res``: None for :data:`DEFAULT_RES`.
    ``freeze_gaze``: hold the gaze shapes at 0 in both fits (neither the landmarks nor the masked
    photo see the irises); ``slide_contour``: in both fits the jaw-contour landmarks slide along the
    face's projected outline (:class:`.landmark_fit.ContourSlider`; the default since 24 December,
    chosen on the tuning faces, docs/reconstruct.md; False: fixed, offset vertices); ``lm_kw``: extra keyword arguments of :func:`.landmark_fit.fit_landmarks`
    (e.g. ``w_exp``; the photometric one takes its own from ``refine_kw``). ``check_contour``: leave
    out of both fits the jaw-contour points whose inside is not skin-coloured
    (:func:`.detect.off_skin_contour`: dlib put them on a background edge); the skin mask is then
    drawn through where the landmark fit puts those points, less its non-skin pixels near them
    (:func:`.photometric.skin_mask`; the photo's notes and ``metrics.contour_left_out`` name the
    points). The default since 24 December (measured in docs/reconstruct.md); it changes nothing on
    a photo where no point is flagged. ``deterministic``: fit with one Dr.Jit and one torch thread
    (:func:`mi_lego.render.backend.single_threaded`), so that the same photos and settings give
    the same output bytes on every run (bit-reproducible; each step about 1.3x slower on 2 cores); by
    default the fit uses every thread and two runs differ within the run-to-run spread.
    ``light_peak``: after the light-first warm-up, the fitted light's peak irradiance factor
    ``ambient + sun / pi`` (what a white surface facing the sun reads) is held at this value, mean over
    the colour channels (``refine(gauge_peak=...)``), and raised where more than 1 % of the face would
    need an albedo over 0.95 (``albedo_cap``): the albedo in units of that white surface. None: the
    default, 1.0 (:data:`.photometric.LIGHT_FIRST`); ``"warmup"``: the scale where the warm-up left the
    ambient (the default until 25 December). An explicit value needs the light-first schedule's gauge,
    so not with ``light_first=False`` or ``smooth_fit`` (which have gauges of their own).
    ``light_colour``: ``"shared"``: each photo's ambient and sun are one colour times two strengths
    (``refine(shared_light_colour=True)``; the light-first schedule's default since 25 December, third
    session); ``"free"``: six free channels (the default before); None: the schedule's."""
    import math

    import torch
    from tqdm import tqdm

    from ..export.uv import ict_uvs
    from ..face import FaceModel
    from .landmark_fit import EXPRESSION_PRIOR, fit_landmarks, fitted_landmarks, gaze_indices
    from .landmark_offsets import landmark_offsets
    from .photometric import (DEFAULT_ITERS, LANDMARK_WEIGHT, LIGHT_FIRST, LIGHT_FIRST_ITERS, LIGHT_FIRST_ITERS_MULTI,
                              SMOOTH_FIT, SMOOTH_FIT_RES, make_crop, refine)

    if res is None:
        res = SMOOTH_FIT_RES if smooth_fit else DEFAULT_RES
    refine_kw = {**(LIGHT_FIRST if light_first else {}), **(SMOOTH_FIT if smooth_fit else {}), **(refine_kw or {})}
    if light_colour is not None:
        if light_colour not in ("shared", "free"):
            raise ReconstructError(f"light colour: 'shared' or 'free', not {light_colour!r}")
        refine_kw["shared_light_colour"] = light_colour == "shared"
    if light_peak is not None:
        g = refine_kw.get("gauge", False)
        if not (light_peak == "warmup" or (isinstance(light_peak, (int, float)) and not isinstance(light_peak, bool)
                                           and math.isfinite(light_peak) and light_peak > 0)):
            raise ReconstructError(f"light peak: a positive number or 'warmup', not {light_peak!r}")
        if isinstance(g, bool) or not 0.0 < g < 1.0:
            raise ReconstructError("light peak: it is the light-first schedule's gauge, so it cannot be set "
                                   "with the one-stage schedule (--no-light-first) or with --smooth-fit")
        if light_peak == "warmup":
            refine_kw.pop("gauge_peak", None)
            refine_kw.pop("albedo_cap", None)
        else:
            refine_kw["gauge_peak"] = float(light_peak)
    t0 = time.perf_counter()
    photos, dets = photos_dets or prepare(paths, face, min_eye_px)
    photos, dets, left_out = drop_unstable(photos, dets)
    t_detect = time.perf_counter() - t0
    sizes = sorted({ph.size for ph in photos})
    if same_camera and len(sizes) > 1:
        raise ReconstructError(f"same camera: the photos have different sizes ({', '.join(f'{w}x{h}' for w, h in sizes)}); "
                               "drop --same-camera or give photos of one size")
    torch.manual_seed(seed)
    model = model or FaceModel("head")
    uvs = ict_uvs(model.faces.numpy(), model.n_verts)
    P = len(photos)
    if iters is None:
        iters = (LIGHT_FIRST_ITERS if P == 1 else LIGHT_FIRST_ITERS_MULTI) if light_first else DEFAULT_ITERS
    offsets = landmark_offsets() if lm_offsets else None
    off = [off_skin_contour(ph.rgb, d.landmarks) if check_contour else np.zeros(68, bool) for ph, d in zip(photos, dets)]
    point_weights = [(~o).astype(np.float64) for o in off] if any(o.any() for o in off) else None
    bar = tqdm(total=lm_iters + iters + int(refine_kw.get("polish_iters", 0)), desc="reconstruct", unit="it", disable=not progress, leave=False)
    # the thread counts are restored (``deterministic``) before anything is written
    with bar, (single_threaded() if deterministic else contextlib.nullcontext()):
        t1 = time.perf_counter()
        frozen = gaze_indices(model.expression_names) if freeze_gaze else ()
        init = fit_landmarks(model, [d.landmarks for d in dets], [ph.size for ph in photos], iters=lm_iters,
                             offsets=offsets, progress=bar.update, share_focal=same_camera and P > 1,
                             share_expression=same_expression and P > 1, frozen_expr=frozen,
                             point_weights=point_weights, **{"slide_contour": slide_contour, **(lm_kw or {})})
        t_lm = time.perf_counter() - t1
        fitted = fitted_landmarks(model, init, offsets) if point_weights is not None else [None] * P
        crops = [make_crop(ph.rgb, d.landmarks, res, mask_lm=np.where(o[:, None], q, d.landmarks),
                           skin_near=q[o])[0] if o.any() else make_crop(ph.rgb, d.landmarks, res)[0]
                 for ph, d, o, q in zip(photos, dets, off, fitted)]
        t2 = time.perf_counter()
        fit = refine(model, uvs, crops, [d.landmarks for d in dets], init, res=res, iters=iters, spp=spp,
                     offsets=offsets, progress=bar.update, seed=seed, share_expression=same_expression and P > 1,
                     frozen_expr=frozen, point_weights=point_weights,
                     **{"slide_contour": slide_contour, **(refine_kw or {})})
        t_ph = time.perf_counter() - t2
        with torch.no_grad():
            v_fit = model(torch.as_tensor(fit.identity)[None], torch.as_tensor(fit.expression[:1]))[0].numpy()
            v_neu = model(torch.as_tensor(fit.identity)[None])[0].numpy()
        t3 = time.perf_counter()
        inner, inner_record, renders = fit_interior(model, uvs, fit, crops, res, spp=32)
        t_in = time.perf_counter() - t3
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # the caller's Photo objects stay as they were (photos_dets may be reused)
    notes = {str(ph.path): list(ph.notes) + ([f"dlib's jaw-contour points {', '.join(map(str, np.flatnonzero(o)))} "
                                              "lie off the skin (a background edge?): left out of the fit"]
                                             if o.any() else [])
             + ([unstable_note(d) + ": the fit may be wrong (try another photo, or --face K)"] if d.unstable else [])
             for ph, o, d in zip(photos, off, dets)}
    # the albedo is clamped to [0, 1]: where a photo is brighter than the fitted light allows, it
    # clips (Grace Hopper's bright photo under --light-peak 1: 6 % of the face tile)
    at_limit = albedo_at_limit(fit.albedo)
    if at_limit > ALBEDO_LIMIT_NOTE:
        notes[str(photos[0].path)].append(
            f"the albedo is at its upper limit (1.0) on {100 * at_limit:.1f} % of the face: the photo is brighter "
            "than the fitted light allows" + (" (the default --light-peak raises the light instead)"
                                             if refine_kw.get("gauge_peak") is not None
                                             and refine_kw.get("albedo_cap") is None else ""))
    write_obj(out / "mesh.obj", v_fit, uvs, "albedo.png")
    write_obj(out / "neutral.obj", v_neu, uvs, "albedo.png")
    write_albedo(out / "albedo.png", fit.albedo)
    if inner is not None:
        from .interior import write_interior_ply

        interior, v_in_fit, v_in_neu, full = inner
        write_interior_ply(out / "interior.ply", v_in_fit, interior)
        write_interior_ply(out / "interior_neutral.ply", v_in_neu, interior)
    else:
        interior = full = None
        for n in notes.values():
            n.append(inner_record["skipped"])
    from ..export.avatar import avatar_export
    from ..export.gltf import write_gltf

    write_gltf(out / "avatar.glb", avatar_export(model, uvs, fit.identity, fit.expression[0],
                                                 (out / "albedo.png").read_bytes(), full, interior))
    write_figure(out / "figure.png", crops, renders)
    files = ["mesh.obj", "mesh.mtl", "neutral.obj", "neutral.mtl", "albedo.png",
             *(["interior.ply", "interior_neutral.ply"] if interior is not None else []),
             "avatar.glb", "figure.png", RESULT_JSON]
    from ..io import machine_info, package_versions

    rec = {
        "photos": [str(ph.path) for ph in photos],
        "left_out": left_out,  # photos given but not fitted (drop_unstable), with why
        "notes": notes,
        "detections": [{"box": list(d.box), "n_faces": d.n_faces, "face_index": d.index, "eye_px": d.eye_px,
                        "landmark_spread_pct_eye": 100 * d.spread,
                        "landmarks": np.round(d.landmarks, 2).tolist()} for d in dets],
        "model": {"region": model.region, "n_verts": model.n_verts, "uv": "ICT-FaceKit generic_neutral_mesh.obj, "
                  "u halved (tile 1 -> [0, 0.5], tile 2 -> [0.5, 1])"},
        "identity": fit.identity.tolist(),
        "interior": inner_record,
        "expression": [dict(zip(model.expression_names, map(float, e))) for e in fit.expression],
        "cameras": [c.to_dict() for c in fit.cameras],
        "lighting": [{"ambient_rgb": fit.ambient[p].tolist(), "sun_irradiance_rgb": fit.sun[p].tolist(),
                      "sun_direction_camera": fit.sun_dir_cam[p].tolist(),
                      "sun_direction_face": sun_in_face(fit.cameras[p], fit.sun_dir_cam[p]).tolist()}
                     for p in range(P)],
        "metrics": {"landmark_fit": {"rms_px": init.rms_px.tolist(), "rms_pct_eye": (100 * init.rms_eye).tolist()},
                    "photometric": fit.metrics, "loss_first_last": [fit.history[0], fit.history[-1]]
                    if fit.history else [],
                    # per photo: dlib's jaw-contour points left out as off the skin (check_contour)
                    "contour_left_out": [np.flatnonzero(o).tolist() for o in off],
                    # share of the face tile's texels with a channel at the albedo's upper limit
                    "albedo_at_limit": at_limit},
        "settings": {"res": res, "iters": iters, "lm_iters": lm_iters, "spp": spp, "seed": seed,
                     "min_eye_px": min_eye_px, "face": face,
                     "landmark_offsets": bool(lm_offsets and offsets is not None and np.abs(offsets).max() > 0),
                     "refine": {k: (f"array {v.shape}" if isinstance(v, np.ndarray) else v) for k, v in (refine_kw or {}).items()}, "same_camera": bool(same_camera),
                     "same_expression": bool(same_expression), "light_first": bool(light_first),
                     "smooth_fit": bool(smooth_fit), "freeze_gaze": bool(freeze_gaze),
                     "slide_contour": bool(slide_contour), "check_contour": bool(check_contour),
                     "deterministic": bool(deterministic),
                     "landmark_fit": {"w_exp": EXPRESSION_PRIOR, **(lm_kw or {})},
                     "refine_defaults": {"w_lm": LANDMARK_WEIGHT, "w_exp": EXPRESSION_PRIOR}},
        "timings_s": {"read_detect": t_detect, "landmark_fit": t_lm, "photometric": t_ph, "interior": t_in,
                      "total": time.perf_counter() - t0},
        "licence": LICENCE_NOTE,
        "versions": package_versions(), "machine": machine_info(),
        "files": files,
    }
    atomic_write_text(out / RESULT_JSON, json.dumps(rec, indent=1))
    return rec


def fit_interior(model, uvs, fit, crops, res: int, spp: int = 32):
    """Eyes and mouth interior of ``fit`` (:mod:`.interior`) and renders of the face with them.

    Returns ``((Interior, verts at photo 1's expression, neutral verts, the full FaceModel), record,
    renders)``; the verts float (N, 3) in the model frame; ``renders`` linear (res, res, 3) per photo. Without the
    full ICT model in the data folder: ``(None, {"skipped": reason}, fit.renders)``."""
    import torch

    from ..face import DataNotFoundError, FaceModel, FaceModelError
    from .interior import PART_NAMES, estimate_albedo, interior_topology
    from .landmark_fit import to_camera
    from .photometric import TEX_SHAPE, vertex_normals
    from .scene import PhotoScene

    try:
        full = FaceModel("full", data_dir=Path(model.data_path).parent)
    except (DataNotFoundError, FaceModelError) as e:
        return None, {"skipped": f"eyes and mouth interior left out: no full ICT-FaceKit model ({e})"}, fit.renders
    interior = interior_topology(full.faces.numpy(), full.n_verts)
    idx = torch.as_tensor(interior.index)
    P = len(crops)
    head_cam, in_cam, cams, lights = [], [], [], []
    with torch.no_grad():
        ident = torch.as_tensor(fit.identity, dtype=torch.float32)[None]
        for p in range(P):
            c = fit.cameras[p]
            vf = to_camera(full(ident, torch.as_tensor(fit.expression[p:p + 1], dtype=torch.float32))[0],
                           torch.as_tensor(c.rvec, dtype=torch.float32), torch.as_tensor(c.t, dtype=torch.float32))
            head_cam.append(vf[:model.n_verts])
            in_cam.append(vf[idx].numpy())
            cams.append(crops[p].camera_in_crop(c, res)[2:])
            lights.append((fit.ambient[p], fit.sun[p], fit.sun_dir_cam[p]))
        v_fit = full(ident, torch.as_tensor(fit.expression[:1], dtype=torch.float32))[0][idx].numpy()
        v_neu = full(ident)[0][idx].numpy()
    albedo, seen = estimate_albedo(interior, model.faces.numpy(), [h.numpy() for h in head_cam], in_cam,
                                   [c.image for c in crops], cams, lights)
    interior.albedo, interior.seen = albedo, seen
    uv = uvs.uv.copy()
    uv[:, 0] /= 2.0
    uv[:, 1] = 1.0 - uv[:, 1]
    src = torch.as_tensor(uvs.source)
    renders = []
    for p in range(P):
        fov, ppo, *_ = crops[p].camera_in_crop(fit.cameras[p], res)
        sc = PhotoScene(uvs.faces, uv, TEX_SHAPE, res=res, fov_x=fov, ppo=ppo, spp=spp, interior=interior)
        sc.set_sun(fit.sun_dir_cam[p])
        sc.set_interior(in_cam[p], albedo)
        n = vertex_normals(head_cam[p], model.faces)
        renders.append(sc.render_np(head_cam[p][src], n[src], torch.as_tensor(fit.albedo), fit.ambient[p], fit.sun[p],
                                    spp=spp, seed=7))
    record = {"parts": {name: {"vertices": int((interior.part == k).sum()),
                               "seen": int(((interior.part == k) & seen).sum()),
                               "albedo_mean_linear": np.round(albedo[interior.part == k].mean(0), 4).tolist()}
                        for k, name in enumerate(PART_NAMES)},
              "method": "ICT-FaceKit full-model parts posed by the fitted coefficients; per-vertex albedo = photo / "
                        "(ambient * AO + sun / pi * max(0, n.l) * V_sun), Mitsuba ray tests; unseen vertices: the "
                        "part's mean (mi_lego/reconstruct/interior.py)"}
    return (interior, v_fit, v_neu, full), record, renders


def render_avatar(folder, rec: dict, photo_rgb: np.ndarray, photo: int = 0, res: int = 320, spp: int = 64,
                  interior: bool = True, seed: int = 1):
    """Render the reconstruction written to ``folder`` (``rec``: its ``reconstruction.json``) as
    photo ``photo`` saw it -- fitted shape, expression, camera, light and albedo -- in that photo's
    landmark crop (:func:`.photometric.make_crop` of ``photo_rgb`` uint8 (H, W, 3)) at ``res`` px.
    ``interior``: with the eyes and mouth interior (``interior.ply``; skipped when the folder has
    none). Returns (Crop, its landmarks float (68, 2) crop px, the render float32 (res, res, 3) linear)."""
    import torch
    from PIL import Image

    from ..export.uv import ict_uvs
    from ..face import FaceModel
    from .interior import interior_topology, read_interior_ply
    from .landmark_fit import Camera, to_camera
    from .photometric import TEX_SHAPE, make_crop, srgb_to_linear, vertex_normals
    from .scene import PhotoScene

    folder = Path(folder)
    model = FaceModel("head")
    uvs = ict_uvs(model.faces.numpy(), model.n_verts)
    crop, lmc = make_crop(photo_rgb, np.asarray(rec["detections"][photo]["landmarks"]), res)
    c = rec["cameras"][photo]
    cam = Camera(np.array(c["rvec"]), np.array(c["t"]), c["focal_px"], *c["principal_point"], tuple(c["size"]))
    fov, ppo, *_ = crop.camera_in_crop(cam, res)
    uv = uvs.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    inner = full = None
    if interior and (folder / "interior.ply").is_file():
        full = FaceModel("full")
        inner = interior_topology(full.faces.numpy(), full.n_verts)
        _, inner.albedo = read_interior_ply(folder / "interior.ply", inner)
    sc = PhotoScene(uvs.faces, uv, TEX_SHAPE, res=res, fov_x=fov, ppo=ppo, spp=spp, interior=inner)
    light = rec["lighting"][photo]
    sc.set_sun(light["sun_direction_camera"])
    rv, tv = (torch.tensor(c[k], dtype=torch.float32) for k in ("rvec", "t"))
    alb = srgb_to_linear(np.asarray(Image.open(folder / "albedo.png").convert("RGB")) / 255.0).astype(np.float32)
    ident = torch.tensor(rec["identity"], dtype=torch.float32)
    ex = torch.tensor([[rec["expression"][photo][n] for n in model.expression_names]], dtype=torch.float32)
    with torch.no_grad():
        vc = to_camera(model(ident[None], ex)[0], rv, tv)
        n = vertex_normals(vc, model.faces)
        src = torch.as_tensor(uvs.source)
        if inner is not None:  # posed by this photo's expression (interior.ply holds photo 1's)
            v_in = full(ident[None], ex)[0][torch.as_tensor(inner.index)]
            sc.set_interior(to_camera(v_in, rv, tv).numpy(), inner.albedo)
        img = sc.render_np(vc[src], n[src], torch.as_tensor(alb), np.array(light["ambient_rgb"], np.float32),
                           np.array(light["sun_irradiance_rgb"], np.float32), spp=spp, seed=seed)
    return crop, lmc, img


def sun_in_face(cam, d_cam: np.ndarray) -> np.ndarray:
    """A camera-space direction in the face's own frame (undo the head rotation)."""
    import torch

    from .landmark_fit import rodrigues

    R = rodrigues(torch.as_tensor(np.asarray(cam.rvec), dtype=torch.float64)).numpy()
    return R.T @ np.asarray(d_cam, dtype=np.float64)


def write_obj(path: Path, verts: np.ndarray, uvs, texture: str | None) -> None:
    """OBJ with ``v`` in template order, ``vt`` per UV-split vertex (u halved), ``f v/vt``."""
    from ..mesh.io import write_obj

    uv = uvs.uv.astype(np.float64).copy()
    uv[:, 0] /= 2.0
    preamble: tuple[str, ...] = ()
    if texture:
        mtl = path.with_suffix(".mtl")
        atomic_write_text(mtl, f"newmtl face\nKd 1 1 1\nmap_Kd {texture}\n")
        preamble = (f"mtllib {mtl.name}", "usemtl face")
    write_obj(path, verts, uvs.source[uvs.faces], uvs=uv, face_uvs=uvs.faces, fmt="%.6f",
              header=f"# mi-lego reconstruct: ICT-FaceKit head, {len(verts)} vertices, normalised frame",
              preamble=preamble)


def write_albedo(path: Path, albedo_linear: np.ndarray) -> None:
    from PIL import Image

    from .photometric import linear_to_srgb

    with atomic_path(path) as tmp:
        Image.fromarray(np.round(linear_to_srgb(albedo_linear) * 255).astype(np.uint8)).save(tmp, format="PNG")


def error_map(a_srgb: np.ndarray, b_srgb: np.ndarray, mask: np.ndarray, vmax: float = 0.25) -> np.ndarray:
    """|a - b| (mean over RGB, sRGB units) as a uint8 RGB heat map (magma), 0 off the mask."""
    from matplotlib import colormaps

    e = np.abs(a_srgb.astype(np.float64) - b_srgb.astype(np.float64)).mean(-1) / 255.0
    rgb = colormaps["magma"](np.clip(e / vmax, 0, 1))[..., :3]
    rgb[~mask] *= 0.25
    return np.round(rgb * 255).astype(np.uint8)


def write_figure(path: Path, crops, renders) -> None:
    """Rows of [photo crop | render | error map] (the error on the face mask, magma, 0..0.25)."""
    from PIL import Image

    from .photometric import linear_to_srgb

    rows = []
    for c, r in zip(crops, renders):
        rs = np.round(linear_to_srgb(r) * 255).astype(np.uint8)
        rows.append(np.concatenate([c.srgb, rs, error_map(rs, c.srgb, c.mask)], 1))
    with atomic_path(path) as tmp:
        Image.fromarray(np.concatenate(rows, 0)).save(tmp, format="PNG")
