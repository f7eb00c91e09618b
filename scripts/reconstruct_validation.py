"""Validation of `mi-lego reconstruct` against known truth -> results/reconstruct_validation.{md,json}.

Synthetic photos: held-out face-model identities (FaceModel.sample_identity(seed=8000)), sparse
expressions (seed 8001), procedural UV albedo textures, Mitsuba renders (640 px, fov 30 deg,
64 spp, the head 3.0 units from the camera: 95-111 px between the eyes, above the pipeline's
80 px bad-input limit in every view) under several lights and head poses, with and without
background clutter, JPEG q88; with ICT's eyes and mouth interior (`synth.interior_truth`: iris,
pupil, sclera, teeth, tongue; since 22 December -- before, the photos had holes there, which
made dlib's eye points 1-2 % of the eye distance worse; `--no-interior` renders those).
Each case is reconstructed by the same pipeline as the CLI (dlib landmarks included) and scored:

- vertex error on the face region (ICT 'narrow', 6,706 vertices), mean distance in % of the 2.0
  bounding-box diagonal of the normalised frame: after a rigid (rotation + translation) alignment
  (the headline; the pose is the camera's), and after a similarity alignment (adds scale: what
  the monocular depth / size ambiguity costs is the difference);
- expression error: mean |w_fit - w_true| over the 53 ARKit weights (photo 1);
- albedo error: mean CIEDE2000 over the face-region texels (colour-science), raw and after one
  global gain (the albedo / light-intensity scale ambiguity);
- relighting under a novel light and camera (front, light from the lower right): PSNR and SSIM
  on the face mask, fitted mesh (rigidly aligned) + fitted albedo vs truth mesh + truth albedo;
  and, as diagnostics, with the true albedo, with the true mesh, and with the fitted mesh
  similarity-aligned (at the true size: what one photo's size ambiguity costs in relighting);
- landmark reprojection: the fitted model's 68 landmark vertices through the fitted camera vs
  the true projections, RMS in % of the true inter-ocular (eye-centre) distance; and vs dlib's;
  also split into the jaw contour and the inner 51 points, and into five groups
  (:data:`LANDMARK_GROUPS`), each next to dlib's own error in that group;
- eyes and mouth (photos with the interior): photo PSNR inside the true eye and inner-mouth
  outlines, the avatar (head + interior) against the head alone (:func:`eyes_mouth_scores`).

The three views are reconstructed twice: with the CLI's defaults (a focal length and an expression
per photo) and with ``--same-camera --same-expression``, which is how they were taken (one camera,
one held expression); the 3-view target is judged on the second.

Run: `MI_LEGO_DATA=../shared/ict_facekit .venv/bin/python scripts/reconstruct_validation.py`
(about 10 minutes on 2 cores; `--no-light-first` for the one-stage schedule, which writes
results/reconstruct_validation_plain.{md,json}; `--quick` for a 2-case smoke run, `--cases a,b` for a subset,
`--no-offsets` to switch off the learned dlib -> ICT landmark correction, `--photo-cache DIR` to
reuse the rendered photos between runs, `--light-peak E` for another peak of the scale convention of
`reconstruct(light_peak=...)`, which writes results/reconstruct_validation_peak.{md,json}, and
`--light-peak warmup` for the scale where the warm-up left the light, the default until 25 December,
which writes results/reconstruct_validation_warmup.{md,json}; `--light-colour free` for six free light
channels instead of one colour for the ambient and the sun, the default until 25 December, which adds
`_free` to the file names). A photo whose dlib points reconstruct leaves out (unstable: the landmark
check of 25 December) is shown in the views column; the case is scored on the photos it fitted.

`--oracle-albedo true|blur|tone` is a diagnostic, not a method: the photometric fit starts from the
case's true albedo (or that albedo blurred by 6 texels, or its median skin tone everywhere) and
holds it (``refine(albedo0=..., lr_tex=0)``), which says how much of the landmark and vertex error
the albedo / geometry ambiguity of one photo costs (docs/reconstruct.md, "What limits the landmarks").
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mi_lego.export.uv import ict_uvs  # noqa: E402
from mi_lego.face import FaceModel  # noqa: E402
from mi_lego.io import atomic_write_text, machine_info, package_versions  # noqa: E402
from mi_lego.reconstruct.detect import LandmarkDetector, eye_distance  # noqa: E402
from mi_lego.reconstruct.landmark_fit import EXPRESSION_PRIOR, project, rodrigues, to_camera  # noqa: E402
from mi_lego.reconstruct.photometric import (ALBEDO_SYMMETRY, DEFAULT_ITERS, LANDMARK_WEIGHT, LIGHT_FIRST, LIGHT_FIRST_ITERS, face_mask,  # noqa: E402
                                              linear_to_srgb, srgb_to_linear)
from mi_lego.reconstruct.pipeline import light_peak, reconstruct  # noqa: E402
from mi_lego.reconstruct.synth import clutter, interior_truth, procedural_albedo, render_photo  # noqa: E402

NARROW = 6706
#: iBUG 300-W landmark groups (index ranges) for the per-group reprojection error
LANDMARK_GROUPS = {"contour": (0, 17), "brows": (17, 27), "nose": (27, 36), "eyes": (36, 48), "mouth": (48, 68)}
TARGETS = {"vertex_pct_1view": 1.0, "vertex_pct_3views": 0.7, "relit_psnr_db": 30.0, "landmark_pct_eye": 2.0}
#: Photo size (px), horizontal field of view (deg) and head distance (normalised units): at +-25 deg
#: yaw the eyes are about 95 px apart, comfortably above the pipeline's 80 px limit.
SIZE, FOV, DIST = 640, 30.0, 3.0
NOVEL_LIGHT = dict(sun_dir=(-0.55, 0.35, -0.75), sun=2.4, ambient=0.35)

LIGHTS = [dict(sun_dir=(0.45, -0.45, -1.0), sun=2.0, ambient=0.45),
          dict(sun_dir=(-0.6, -0.3, -0.9), sun=1.8, ambient=0.5),
          dict(sun_dir=(0.1, -0.8, -0.7), sun=2.2, ambient=0.4)]


def cases(quick: bool):
    c = [dict(name="face0_front_plain", face=0, views=[0], light=0, clutter=False, expr_scale=0.0),
         dict(name="face1_front_clutter_expr", face=1, views=[8], light=1, clutter=True, expr_scale=1.0),
         dict(name="face2_front_clutter", face=2, views=[0], light=2, clutter=True, expr_scale=0.5),
         dict(name="face2_3views_plain", face=2, views=[-25, 0, 25], light=2, clutter=False, expr_scale=0.5),
         # the same photos as the capture was made (one camera, one held expression): the target's case
         dict(name="face2_3views_same", face=2, views=[-25, 0, 25], light=2, clutter=False, expr_scale=0.5,
              same=True)]
    return c[:2] if quick else c


def align(src: np.ndarray, dst: np.ndarray, scale: bool) -> np.ndarray:
    """``src`` (N, 3) aligned to ``dst`` by rotation + translation (+ scale)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.diag([1, 1, d])
    R = (U @ D @ Vt).T
    s = (S * np.diag(D)).sum() / (a ** 2).sum() if scale else 1.0
    return (s * (R @ a.T)).T + md, (s, R, md - s * (R @ ms))


def texel_mask(model, uvs, shape) -> np.ndarray:
    from skimage.draw import polygon

    H, W = shape
    m = np.zeros(shape, bool)
    faces = uvs.faces[(uvs.source[uvs.faces] < NARROW).all(1)]
    uv = uvs.uv
    for tri in faces:
        p = uv[tri]
        rr, cc = polygon((1 - p[:, 1]) * H, p[:, 0] / 2 * W, shape)
        m[rr, cc] = True
    return m


def ciede(a_lin: np.ndarray, b_lin: np.ndarray) -> np.ndarray:
    import colour

    def lab(x):
        return colour.XYZ_to_Lab(colour.RGB_to_XYZ(np.clip(x, 1e-6, 1), "sRGB", apply_cctf_decoding=False))

    return colour.delta_E(lab(a_lin), lab(b_lin), method="CIE 2000")


def relight_scores(cache, model, uvs, truth_v, truth_alb, fit_v, fit_alb, size=256, truth=None, scale=False):
    """Relit PSNR / SSIM of ``fit_v`` + ``fit_alb`` against the truth under NOVEL_LIGHT; ``truth``: the
    truth's relit render from an earlier call (it is the same for every fit of one case). ``fit_v`` is
    placed by a rigid alignment to ``truth_v`` on the face region (``scale``: a similarity alignment,
    which takes out the size that one photo cannot decide)."""
    from skimage.metrics import structural_similarity

    _, (s, R, t) = align(fit_v[:NARROW], truth_v[:NARROW], scale=scale)
    fit_all = s * (R @ fit_v.T).T + t

    def relit(v, alb, t_ref=None):
        return render_photo(cache, model, uvs, alb, np.zeros(model.n_identity), np.zeros(model.n_expression),
                            size=size, jpeg_quality=100, spp=128, seed=3, verts_override=v, t_override=t_ref,
                            **NOVEL_LIGHT)

    tr = truth if truth is not None else relit(truth_v, truth_alb)
    ft = relit(fit_all, fit_alb, tr.t)
    mask = face_mask(tr.landmarks, size) & tr.mask
    a, b = tr.linear, ft.linear
    sa, sb = linear_to_srgb(a), linear_to_srgb(b)
    mse = ((sa - sb)[mask] ** 2).mean()
    gain = float((a[mask] * b[mask]).sum() / max((b[mask] ** 2).sum(), 1e-12))
    sbg = linear_to_srgb(b * gain)
    mse_g = ((sa - sbg)[mask] ** 2).mean()
    _, S = structural_similarity(sa, sb, channel_axis=-1, data_range=1.0, full=True)
    return {"psnr_db": float(10 * np.log10(1 / mse)), "psnr_gain_db": float(10 * np.log10(1 / mse_g)),
            "gain": gain, "ssim": float(S.mean(-1)[mask].mean()), "mask_px": int(mask.sum())}, (sa, sb, mask), tr


def eyes_mouth_scores(folder: Path, rec: dict, truth, res: int = 320) -> dict:
    """The eyes and mouth interior (pipeline step 5) against photo 1: PSNR (sRGB) inside the true
    eye and inner-mouth outlines (landmarks 36-47, 60-67) of the photo's landmark crop, the avatar
    (head + interior) and the head alone (holes there) rendered as the photo saw them."""
    from skimage.draw import polygon

    from mi_lego.reconstruct.pipeline import render_avatar

    crop, _, img = render_avatar(folder, rec, truth.rgb, res=res, spp=32)
    _, _, img_head = render_avatar(folder, rec, truth.rgb, res=res, spp=32, interior=False)
    lm = (truth.landmarks - [crop.x0, crop.y0]) * crop.scale
    m = np.zeros((res, res), bool)
    for idx in (range(36, 42), range(42, 48), range(60, 68)):
        p = lm[list(idx)]
        rr, cc = polygon(p[:, 1], p[:, 0], (res, res))
        m[rr, cc] = True
    m &= crop.valid
    ref = crop.srgb[m] / 255.0

    def psnr(x):
        return float(10 * np.log10(1 / max(((linear_to_srgb(x)[m] - ref) ** 2).mean(), 1e-12)))

    return {"eyes_mouth_psnr_db": psnr(img), "eyes_mouth_psnr_db_head_only": psnr(img_head),
            "eyes_mouth_px": int(m.sum())}


def _save_photos(path: Path, truths) -> None:
    """SynthPhoto list as one .npz (JPEG bytes as uint8; no pickle: house rule)."""
    from dataclasses import fields

    flat = {}
    for i, ph in enumerate(truths):
        for fl in fields(ph):
            v = getattr(ph, fl.name)
            flat[f"{i}/{fl.name}"] = np.frombuffer(v, np.uint8) if isinstance(v, bytes) else np.asarray(v)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **flat)
    tmp.replace(path)


def oracle_albedo(alb: np.ndarray, kind: str) -> np.ndarray:
    """The albedo (H, W, 3) linear that ``--oracle-albedo kind`` gives the fit: the truth ``alb``,
    it blurred by 6 texels, or its face tile's median colour everywhere."""
    from scipy.ndimage import gaussian_filter

    if kind == "true":
        return alb.copy()
    if kind == "blur":
        return gaussian_filter(alb, (6, 6, 0)).astype(np.float32)
    if kind == "tone":
        return np.broadcast_to(np.median(alb[:, : alb.shape[1] // 2].reshape(-1, 3), 0), alb.shape).astype(np.float32)
    raise ValueError(f"oracle albedo: true, blur or tone, not {kind!r}")


def load_cached_photos(path: Path):
    """The SynthPhoto truths of one case, from a ``--photo-cache`` file (:func:`photo_cache_path`)."""
    from mi_lego.reconstruct.synth import SynthPhoto

    with np.load(path, allow_pickle=False) as z:
        n = 1 + max(int(k.partition("/")[0]) for k in z.files)
        out = []
        for i in range(n):
            d = {k.partition("/")[2]: z[k] for k in z.files if k.startswith(f"{i}/")}
            d["jpeg"] = d["jpeg"].tobytes()
            d["f"] = float(d["f"])
            out.append(SynthPhoto(**d))
    return out


def photo_cache_path(photo_cache: str, name: str, seed: int, interior: bool = True) -> Path:
    """Where ``--photo-cache`` keeps case ``name``'s photos for identity seed ``seed``."""
    return Path(photo_cache) / f"{name}_{SIZE}_{seed}{'_interior' if interior else ''}.npz"


def photos(c, cache, model, uvs, alb, ident, ex, work: Path, photo_cache: str, seed: int, interior=None):
    """Render (or load from ``photo_cache``) case ``c``'s photos: JPEG paths and SynthPhoto truths.
    ``interior``: :func:`interior_truth`'s pair, or None (holes at the eyes and mouth)."""
    pc = photo_cache_path(photo_cache, c["name"], seed, interior is not None) if photo_cache else None
    if pc is not None and pc.is_file():
        truths = load_cached_photos(pc)
    else:
        truths = []
        for j, yaw in enumerate(c["views"]):
            bg = clutter(SIZE, 100 * c["face"] + j) if c["clutter"] else None
            truths.append(render_photo(cache, model, uvs, alb, ident, ex, yaw_deg=yaw, background=bg, dist=DIST,
                                       size=SIZE, fov=FOV, seed=11 + j, interior=interior, **LIGHTS[c["light"]]))
        if pc is not None:
            pc.parent.mkdir(parents=True, exist_ok=True)
            _save_photos(pc, truths)
    paths = []
    for j, ph in enumerate(truths):
        p = work / f"{c['name']}_{j}.jpg"
        p.write_bytes(ph.jpeg)
        paths.append(p)
    return paths, truths


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", help="output stem (default results/reconstruct_validation; "
                                  "results/reconstruct_validation_plain with --no-light-first)")
    ap.add_argument("--iters", type=int, help="photometric iterations, one photo (default 360; 60 with --no-light-first)")
    ap.add_argument("--iters-multi", type=int, help="photometric iterations, three photos (default: two thirds of --iters, 240 / 40)")
    ap.add_argument("--light-first", action=argparse.BooleanOptionalAction, default=True,
                    help="the light-first schedule (photometric.LIGHT_FIRST; reconstruct's default); "
                         "--no-light-first: the one-stage schedule")
    ap.add_argument("--smooth-fit", action="store_true",
                    help="reconstruct(smooth_fit=True): gauge, smoother fit, albedo polish, 256 px "
                         "(writes results/reconstruct_validation_smooth.{md,json})")
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    ap.add_argument("--no-offsets", action="store_true", help="no learned dlib -> ICT landmark correction")
    ap.add_argument("--photo-cache", default="", help="folder to keep / reuse the rendered photos")
    ap.add_argument("--no-interior", action="store_true",
                    help="photos with holes at the eyes and mouth (the validation photos before 22 December)")
    ap.add_argument("--seed-identity", type=int, default=8000,
                    help="faces (identity seed; expressions seed + 1, albedo seed + k): 8000 is the validation "
                         "set, 8300 a second one (first run 25 December), 8100 and 8200 tuning sets")
    ap.add_argument("--oracle-albedo", choices=("true", "blur", "tone"),
                    help="diagnostic: the fit starts from the true albedo (true), it blurred by 6 texels (blur) or "
                         "its median tone (tone), and holds it")
    ap.add_argument("--deterministic", action="store_true",
                    help="reconstruct(deterministic=True): one Dr.Jit and one torch thread, so that a rerun "
                         "gives the same numbers (times aside)")
    ap.add_argument("--light-peak", type=light_peak, metavar="E|warmup",
                    help="reconstruct(light_peak=E): the light's peak irradiance held at E after the warm-up "
                         "(default 1, with the albedo cap; writes results/reconstruct_validation_peak.{md,json}); "
                         "'warmup': the scale where the warm-up left it, the default until 25 December "
                         "(results/reconstruct_validation_warmup.{md,json})")
    ap.add_argument("--light-colour", choices=("shared", "free"),
                    help="reconstruct(light_colour=...): 'free' for six free light channels, the default until 25 "
                         "December (writes results/reconstruct_validation_free.{md,json}); default: the schedule's "
                         "(one colour for the ambient and the sun)")
    ap.add_argument("--refine-kw", default="{}",
                    help="JSON keyword arguments for photometric.refine (tuning); keys 'lm_X' go to "
                         "landmark_fit.fit_landmarks as X (e.g. lm_w_exp), 'spp', 'lm_iters', 'freeze_gaze', "
                         "'slide_contour', 'check_contour' and "
                         "'res' to reconstruct")
    args = ap.parse_args()
    if args.out is None:
        args.out = str(REPO / "results" / ("reconstruct_validation" + ("" if args.light_first else "_plain")
                                           + ("_smooth" if args.smooth_fit else "")
                                           + ("" if args.light_peak is None else
                                              "_warmup" if args.light_peak == "warmup" else "_peak")
                                           + ("_free" if args.light_colour == "free" else "")))
    if args.iters is None:
        args.iters = LIGHT_FIRST_ITERS if args.light_first else DEFAULT_ITERS
    if args.iters_multi is None:  # two thirds for three photos (the 5-minute budget)
        args.iters_multi = args.iters * 2 // 3
    t_all = time.perf_counter()
    model = FaceModel("head")
    uvs = ict_uvs(model.faces.numpy(), model.n_verts)
    S = args.seed_identity
    ids = model.sample_identity(3, S)
    exprs = model.sample_expression(3, S + 1, p_active=0.08, max_weight=0.6)
    tmask = texel_mask(model, uvs, (128, 256))
    det = LandmarkDetector()
    cache: dict = {}
    rows, figs = [], []
    full = None  # the full face model, loaded once for the photos' interiors
    work = Path(tempfile.mkdtemp(prefix="recon_val_"))
    chosen = [c for c in cases(args.quick) if not args.cases or c["name"] in args.cases.split(",")]
    for c in chosen:
        k = c["face"]
        alb = procedural_albedo(model, uvs, S + k)
        ex = (exprs[k] * c["expr_scale"]).numpy()
        inner = None
        if not args.no_interior:
            inner = interior_truth(S + k, full)
            full = inner[0]
        paths, truths = photos(c, cache, model, uvs, alb, ids[k].numpy(), ex, work, args.photo_cache, S, inner)
        t0 = time.perf_counter()
        out = work / c["name"]
        row = {"case": c["name"], "views": c["views"], "clutter": c["clutter"], "light": LIGHTS[c["light"]],
               "same": bool(c.get("same", False))}
        try:
            kw = json.loads(args.refine_kw)
            # reconstruct's own arguments among the tuning keys
            own = {k: kw.pop(k) for k in ("spp", "lm_iters", "freeze_gaze", "slide_contour", "check_contour") if k in kw}
            lm_kw = {k[3:]: kw.pop(k) for k in list(kw) if k.startswith("lm_")}  # fit_landmarks' own
            if args.oracle_albedo:
                kw.update(albedo0=oracle_albedo(alb, args.oracle_albedo), lr_tex=0.0)
            rec = reconstruct(paths, out, iters=args.iters if len(paths) == 1 else args.iters_multi,
                              res=kw.pop("res", None), progress=False, **own, smooth_fit=args.smooth_fit, model=model, lm_offsets=not args.no_offsets,
                              refine_kw=kw, lm_kw=lm_kw, same_camera=c.get("same", False),
                              same_expression=c.get("same", False), light_first=args.light_first,
                              deterministic=args.deterministic, light_peak=args.light_peak,
                              light_colour=args.light_colour)
        except Exception as e:  # report a failed case plainly, keep going
            row.update(error=f"{type(e).__name__}: {e}")
            rows.append(row)
            print(c["name"], "FAILED", e, flush=True)
            continue
        row["time_s"] = time.perf_counter() - t0
        row["res"] = rec["settings"]["res"]
        # photos reconstruct left out (dlib's points unstable): the truths of the fitted ones, in order
        row["left_out"] = [Path(lo["photo"]).name for lo in rec["left_out"]]
        truths = [tr for p_, tr in zip(paths, truths) if str(p_) in rec["photos"]]
        ident = torch.tensor(rec["identity"], dtype=torch.float32)
        exf = torch.tensor([[e[n] for n in model.expression_names] for e in rec["expression"]], dtype=torch.float32)
        with torch.no_grad():
            v_fit = model(ident[None], exf[:1])[0].numpy()
        v_true = truths[0].verts
        raw = np.linalg.norm(v_fit[:NARROW] - v_true[:NARROW], axis=1).mean()
        rig, _ = align(v_fit[:NARROW], v_true[:NARROW], scale=False)
        sim, (s, _, _) = align(v_fit[:NARROW], v_true[:NARROW], scale=True)
        row["vertex_pct_raw"] = float(100 * raw / 2.0)
        row["vertex_pct"] = float(100 * np.linalg.norm(rig - v_true[:NARROW], axis=1).mean() / 2.0)
        row["vertex_pct_with_scale"] = float(100 * np.linalg.norm(sim - v_true[:NARROW], axis=1).mean() / 2.0)
        row["fitted_scale"] = float(s)
        row["expression_mae"] = float(np.abs(exf[0].numpy() - ex).mean())
        row["expression_mae_active"] = float(np.abs(exf[0].numpy() - ex)[ex > 0].mean()) if (ex > 0).any() else 0.0
        from PIL import Image

        alb_fit = srgb_to_linear(np.asarray(Image.open(out / "albedo.png").convert("RGB")) / 255.0)
        de = ciede(alb_fit, alb)[tmask]
        g = float((alb[tmask] * alb_fit[tmask]).sum() / (alb_fit[tmask] ** 2).sum())
        row["albedo_de2000"] = float(de.mean())
        row["albedo_de2000_gain"] = float(ciede(np.clip(alb_fit * g, 0, 1), alb)[tmask].mean())
        row["albedo_gain"] = g
        lm_pct, lm_dlib, lm_inner = [], [], []
        lm_groups = {name: [] for name in LANDMARK_GROUPS}
        dlib_groups = {name: [] for name in LANDMARK_GROUPS}
        for j, (tr, cam) in enumerate(zip(truths, rec["cameras"])):
            with torch.no_grad():
                vj = model(ident[None], exf[j:j + 1])[0]
                vc = to_camera(vj, torch.tensor(cam["rvec"], dtype=torch.float32),
                               torch.tensor(cam["t"], dtype=torch.float32))
                uv = project(vc[model.landmarks], cam["focal_px"], *cam["principal_point"]).numpy()
            e_true = eye_distance(tr.landmarks)
            e2 = ((uv - tr.landmarks) ** 2).sum(1)
            lm_pct.append(float(100 * np.sqrt(e2.mean()) / e_true))
            lm_inner.append(float(100 * np.sqrt(e2[17:].mean()) / e_true))
            dl = np.asarray(rec["detections"][j]["landmarks"])
            d2 = ((dl - tr.landmarks) ** 2).sum(1)
            for name, (a, b) in LANDMARK_GROUPS.items():
                lm_groups[name].append(float(100 * np.sqrt(e2[a:b].mean()) / e_true))
                dlib_groups[name].append(float(100 * np.sqrt(d2[a:b].mean()) / e_true))
            lm_dlib.append(float(100 * np.sqrt(d2.mean()) / e_true))
        row["landmark_pct_eye"] = float(np.mean(lm_pct))
        row["landmark_pct_eye_contour"], row["landmark_pct_eye_inner"] = float(np.mean(lm_groups["contour"])), float(np.mean(lm_inner))
        row["landmark_pct_eye_groups"] = {name: float(np.mean(v)) for name, v in lm_groups.items()}
        row["dlib_vs_truth_pct_eye_groups"] = {name: float(np.mean(v)) for name, v in dlib_groups.items()}
        row["dlib_vs_truth_pct_eye"] = float(np.mean(lm_dlib))
        row["focal_fit_px"], row["focal_true_px"] = rec["cameras"][0]["focal_px"], truths[0].f
        # the fitted light against the photo's (camera space; photo 1): direction error and intensities
        lt, lf = LIGHTS[c["light"]], rec["lighting"][0]
        d_true = np.asarray(lt["sun_dir"], float) / np.linalg.norm(lt["sun_dir"])
        d_fit = np.asarray(lf["sun_direction_camera"], float) / np.linalg.norm(lf["sun_direction_camera"])
        row["sun_angle_deg"] = float(np.degrees(np.arccos(np.clip(d_true @ d_fit, -1.0, 1.0))))
        row["sun_fit_rgb"], row["ambient_fit_rgb"] = lf["sun_irradiance_rgb"], lf["ambient_rgb"]
        row["sun_true"], row["ambient_true"] = lt["sun"], lt["ambient"]
        if inner is not None:
            row.update(eyes_mouth_scores(out, rec, truths[0]))
        rl, (sa, sb, m), truth_relit = relight_scores(cache, model, uvs, v_true, alb, v_fit, alb_fit)
        row["relit"] = rl
        # what limits relighting: the fitted mesh with the true albedo, the true mesh with the fitted one
        # and the fitted mesh at the true size (a similarity alignment): what the size / distance
        # ambiguity of one photo costs in relighting
        for key, (v_, a_, sc_) in (("relit_true_albedo_psnr_db", (v_fit, alb, False)),
                                   ("relit_true_mesh_psnr_db", (v_true, alb_fit, False)),
                                   ("relit_scaled_psnr_db", (v_fit, alb_fit, True))):
            sc = relight_scores(cache, model, uvs, v_true, alb, v_, a_, truth=truth_relit, scale=sc_)[0]
            row[key], row[key.replace("_db", "_gain_db")] = sc["psnr_db"], sc["psnr_gain_db"]
        row["photo_psnr_mask_db"] = [m_["psnr_mask_db"] for m_ in rec["metrics"]["photometric"]]
        rows.append(row)
        figs.append((c["name"], sa, sb))
        print(json.dumps(row), flush=True)
    summary = summarise(rows)
    out = Path(args.out)
    rec = {"cases": rows, "summary": summary, "targets": TARGETS, "novel_light": NOVEL_LIGHT,
           "time_s": time.perf_counter() - t_all, "versions": package_versions(), "machine": machine_info(),
           "settings": {"iters": args.iters, "res": rows_res(rows), "smooth_fit": bool(args.smooth_fit), "iters_multi": args.iters_multi, "seed_identity": S,
                        "seed_expression": S + 1, "refine_kw": json.loads(args.refine_kw),
                        "oracle_albedo": args.oracle_albedo, "deterministic": bool(args.deterministic),
                        "light_peak": args.light_peak, "light_colour": args.light_colour,
                        "photo": f"{SIZE} px, fov {FOV:g} deg, distance {DIST:g}, 64 spp, JPEG q88",
                        "landmark_offsets": not args.no_offsets, "photo_cache": bool(args.photo_cache),
                        "photo_interior": not args.no_interior,
                        "light_first": bool(args.light_first),
                        "light_first_schedule": dict(LIGHT_FIRST) if args.light_first else None,
                        # the library defaults these runs used (refine_kw overrides them)
                        "defaults": {"expression_prior": EXPRESSION_PRIOR, "landmark_weight": LANDMARK_WEIGHT,
                                     "albedo_symmetry": ALBEDO_SYMMETRY,
                                     **{k: inspect.signature(reconstruct).parameters[k].default
                                        for k in ("freeze_gaze", "slide_contour", "check_contour")}}}}
    atomic_write_text(out.with_suffix(".json"), json.dumps(rec, indent=1))
    atomic_write_text(out.with_suffix(".md"), markdown(rec))
    if figs:
        from PIL import Image

        strip = np.concatenate([np.concatenate([a, b], 0) for _, a, b in figs], 1)
        Image.fromarray(np.round(strip * 255).astype(np.uint8)).save(out.with_name(out.name + "_relit.png"))
    print(markdown(rec))
    return 0


def rows_res(rows) -> int | None:
    """The photometric fit's render size the cases ran at (from their reconstruction records)."""
    r = {x.get("res") for x in rows if "res" in x}
    return r.pop() if len(r) == 1 else None


def summarise(rows):
    ok = [r for r in rows if "error" not in r]
    one = [r for r in ok if len(r["views"]) == 1]
    three = [r for r in ok if len(r["views"]) == 3 and r.get("same")]
    three_default = [r for r in ok if len(r["views"]) == 3 and not r.get("same")]
    s = {"failed_cases": [r["case"] for r in rows if "error" in r]}
    if one:
        s["vertex_pct_1view_mean"] = float(np.mean([r["vertex_pct"] for r in one]))
    if three:
        s["vertex_pct_3views_mean"] = float(np.mean([r["vertex_pct"] for r in three]))
    if three_default:
        s["vertex_pct_3views_defaults_mean"] = float(np.mean([r["vertex_pct"] for r in three_default]))
    if ok:
        s["relit_psnr_db_mean"] = float(np.mean([r["relit"]["psnr_db"] for r in ok]))
        s["relit_psnr_gain_db_mean"] = float(np.mean([r["relit"]["psnr_gain_db"] for r in ok]))
        s["landmark_pct_eye_mean"] = float(np.mean([r["landmark_pct_eye"] for r in ok]))
        if all("relit_scaled_psnr_db" in r for r in ok):  # a diagnostic, not a target
            s["relit_scaled_psnr_db_mean"] = float(np.mean([r["relit_scaled_psnr_db"] for r in ok]))
    s["pass"] = {"vertex_1view": s.get("vertex_pct_1view_mean", 1e9) <= TARGETS["vertex_pct_1view"],
                 "vertex_3views": s.get("vertex_pct_3views_mean", 1e9) <= TARGETS["vertex_pct_3views"],
                 "relit_psnr": s.get("relit_psnr_db_mean", -1) >= TARGETS["relit_psnr_db"],
                 "relit_psnr_gain": s.get("relit_psnr_gain_db_mean", -1) >= TARGETS["relit_psnr_db"],
                 "landmarks": s.get("landmark_pct_eye_mean", 1e9) <= TARGETS["landmark_pct_eye"]}
    return s


def markdown(rec) -> str:
    L = ["# Reconstruction validation (synthetic photos, known truth)", "",
         "Written by `scripts/reconstruct_validation.py`; method and definitions in its docstring and in "
         "docs/reconstruct.md. Faces: identity seed " + str(rec["settings"].get("seed_identity", "?"))
         + ", expression seed " + str(rec["settings"].get("seed_expression", "?")) + ". Photos: " + rec["settings"]["photo"]
         + (", with the eyes and mouth interior" if rec["settings"].get("photo_interior") else ", holes at the eyes and mouth")
         + f"; iterations {rec['settings']['iters']} "
         f"(1 view) / {rec['settings']['iters_multi']} (3 views); learned dlib -> ICT landmark correction "
         f"{'on' if rec['settings'].get('landmark_offsets') else 'off'}; light-first schedule "
         f"{'on (the default)' if rec['settings'].get('light_first') else 'off (`--no-light-first`)'}"
         f"{'; smooth fit on (`--smooth-fit`: gauge, smoother albedo, polish)' if rec['settings'].get('smooth_fit') else ''}"
         + (f"; **oracle: the fit given the {rec['settings']['oracle_albedo']} albedo, held** (a diagnostic, not a method)"
            if rec["settings"].get("oracle_albedo") else "")
         + (f"; `--refine-kw {json.dumps(rec['settings']['refine_kw'])}`" if rec["settings"].get("refine_kw") else "")
         + (f"; **`--light-colour {rec['settings']['light_colour']}`**" if rec["settings"].get("light_colour") else "")
         + (f"; **`--light-peak {rec['settings']['light_peak']}`** ("
            + ("the scale where the warm-up left the light, the default until 25 December"
               if rec["settings"]["light_peak"] == "warmup" else "the light's peak irradiance held at that value "
               "after the warm-up") + ")" if rec["settings"].get("light_peak") is not None else "")
         + ("; `--deterministic` (one Dr.Jit and one torch thread: a rerun gives the same numbers)"
            if rec["settings"].get("deterministic") else "")
         + (f"; expression prior {d['expression_prior']:g}, photometric landmark weight {d['landmark_weight']:g}, "
            + (f"albedo symmetry {d['albedo_symmetry']:g}, " if "albedo_symmetry" in d else "") + "gaze "
            f"{'held at 0' if d['freeze_gaze'] else 'fitted'}"
            + (f", jaw contour {'sliding' if d['slide_contour'] else 'on fixed vertices'}" if "slide_contour" in d else "")
            + (f", off-skin contour points {'left out' if d['check_contour'] else 'kept'}" if "check_contour" in d else "")
            if (d := rec["settings"].get("defaults")) else "")
         + f"; fitting renders {rec['settings'].get('res') or 160} px; total run {rec['time_s']:.0f} s on "
         f"{rec['machine']['cpu_count']} cores.", "",
         "| case | views | clutter | vertex % (rigid) | vertex % (+scale) | raw % | expr MAE | albedo dE00 (gain) "
         "| relit PSNR dB (gain) | SSIM | landmarks % IOD | dlib vs truth % | f fit / true px | time s |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rec["cases"]:
        if "error" in r:
            L.append(f"| {r['case']} | {r['views']} | {r['clutter']} | FAILED: {r['error']} |||||||||||")
            continue
        nv = f"{len(r['views'])}" + (f" ({len(r['left_out'])} left out)" if r.get("left_out") else "")
        L.append(f"| {r['case']} | {nv} | {'yes' if r['clutter'] else 'no'} | {r['vertex_pct']:.2f} | "
                 f"{r['vertex_pct_with_scale']:.2f} | {r['vertex_pct_raw']:.2f} | {r['expression_mae']:.3f} | "
                 f"{r['albedo_de2000']:.1f} ({r['albedo_de2000_gain']:.1f}) | {r['relit']['psnr_db']:.1f} "
                 f"({r['relit']['psnr_gain_db']:.1f}) | {r['relit']['ssim']:.3f} | {r['landmark_pct_eye']:.2f} | "
                 f"{r['dlib_vs_truth_pct_eye']:.2f} | {r['focal_fit_px']:.0f} / {r['focal_true_px']:.0f} | "
                 f"{r['time_s']:.0f} |")
    L += ["", "What limits relighting and the landmarks: the relit PSNR with one of the two fitted parts replaced "
          "by the truth, or with the fitted mesh scaled to the true size (a similarity alignment instead of the "
          "rigid one: what one photo's size / distance ambiguity costs), and the landmark reprojection split "
          "into the jaw contour (0-16) and the inner 51 points.", "",
          "| case | relit PSNR dB (gain) | with the true albedo | with the true mesh | at the true size | landmarks % IOD "
          "| contour | inner | sun direction error deg | sun / ambient, fit (true) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    lum = lambda x: float(np.mean(x))  # noqa: E731
    for r in rec["cases"]:
        if "error" not in r and "relit_true_albedo_psnr_db" in r:
            g = lambda k: f" ({r[k]:.1f})" if k in r else ""  # noqa: E731
            L.append(f"| {r['case']} | {r['relit']['psnr_db']:.1f} ({r['relit']['psnr_gain_db']:.1f}) | "
                     f"{r['relit_true_albedo_psnr_db']:.1f}{g('relit_true_albedo_psnr_gain_db')} | "
                     f"{r['relit_true_mesh_psnr_db']:.1f}{g('relit_true_mesh_psnr_gain_db')} | "
                     + (f"{r['relit_scaled_psnr_db']:.1f}{g('relit_scaled_psnr_gain_db')}" if "relit_scaled_psnr_db" in r
                        else "-") + f" | {r['landmark_pct_eye']:.2f} | "
                     f"{r['landmark_pct_eye_contour']:.2f} | {r['landmark_pct_eye_inner']:.2f} | "
                     f"{r['sun_angle_deg']:.1f} | {lum(r['sun_fit_rgb']):.2f} / {lum(r['ambient_fit_rgb']):.2f} "
                     f"({r['sun_true']:.2f} / {r['ambient_true']:.2f}) |")
    grouped = [r for r in rec["cases"] if "landmark_pct_eye_groups" in r]
    if grouped:
        names = list(LANDMARK_GROUPS)
        L += ["", "Landmark reprojection by group (RMS over the group's points, % of the true eye distance; photo "
              "mean): the fit's, and in brackets dlib's own points against the truth (what the fit starts from).",
              "", "| case | " + " | ".join(f"{n} {LANDMARK_GROUPS[n][0]}-{LANDMARK_GROUPS[n][1] - 1}" for n in names)
              + " |", "|---" * (len(names) + 1) + "|"]
        for r in grouped:
            L.append(f"| {r['case']} | " + " | ".join(
                f"{r['landmark_pct_eye_groups'][n]:.2f} ({r['dlib_vs_truth_pct_eye_groups'][n]:.1f})" for n in names)
                + " |")
        L.append("| **mean** | " + " | ".join(
            f"**{np.mean([r['landmark_pct_eye_groups'][n] for r in grouped]):.2f}** "
            f"({np.mean([r['dlib_vs_truth_pct_eye_groups'][n] for r in grouped]):.1f})" for n in names) + " |")
    if any("eyes_mouth_psnr_db" in r for r in rec["cases"]):
        L += ["", "The eyes and mouth interior (reconstruct's step 5, coloured from the photo): photo PSNR (sRGB) "
              "inside the true eye and inner-mouth outlines of photo 1, the avatar as written against the head "
              "alone (holes there).", "", "| case | avatar dB | head alone dB | pixels |", "|---|---|---|---|"]
        for r in rec["cases"]:
            if "eyes_mouth_psnr_db" in r:
                L.append(f"| {r['case']} | {r['eyes_mouth_psnr_db']:.1f} | {r['eyes_mouth_psnr_db_head_only']:.1f} | "
                         f"{r['eyes_mouth_px']} |")
    s, t = rec["summary"], rec["targets"]
    yn = {True: "PASS", False: "FAIL"}
    L += ["", "## Against the targets", "",
          "| target | measured | result |", "|---|---|---|",
          f"| face-region vertex error, 1 frontal photo <= {t['vertex_pct_1view']} % | "
          f"{s.get('vertex_pct_1view_mean', float('nan')):.2f} % | {yn[s['pass']['vertex_1view']]} |",
          f"| face-region vertex error, 3 views <= {t['vertex_pct_3views']} % (`--same-camera --same-expression`, "
          f"as the photos were taken; with the defaults {s.get('vertex_pct_3views_defaults_mean', float('nan')):.2f} %) | "
          f"{s.get('vertex_pct_3views_mean', float('nan')):.2f} % | {yn[s['pass']['vertex_3views']]} |",
          f"| relit PSNR >= {t['relit_psnr_db']} dB (mean of every case) | {s.get('relit_psnr_db_mean', float('nan')):.1f} dB | "
          f"{yn[s['pass']['relit_psnr']]} |",
          f"| the same after one global gain (scale-invariant: one photo does not fix the albedo / light scale) | "
          f"{s.get('relit_psnr_gain_db_mean', float('nan')):.1f} dB | {yn[s['pass'].get('relit_psnr_gain', False)]} |",
          f"| landmark reprojection <= {t['landmark_pct_eye']} % IOD (mean of every case) | {s.get('landmark_pct_eye_mean', float('nan')):.2f} % "
          f"| {yn[s['pass']['landmarks']]} |", ""]
    if "relit_scaled_psnr_db_mean" in s:
        L += [f"Not a target: the relit PSNR with the fitted mesh at the true size (similarity-aligned; the size "
              f"one photo cannot decide taken out) is {s['relit_scaled_psnr_db_mean']:.1f} dB (mean of every case), "
              f"against {s.get('relit_psnr_db_mean', float('nan')):.1f} dB rigidly aligned.", ""]
    if s["failed_cases"]:
        L.append(f"Failed cases: {', '.join(s['failed_cases'])}.")
    L += ["Vertex % = mean vertex distance / 2.0 (the normalised frame's bounding-box diagonal) x 100 on ICT's "
          "'narrow' face region, after a rigid alignment. '+scale' also fits a global scale: from one photo with "
          "an unknown focal length, size and distance trade against each other, and the gap between the two "
          "columns is what that depth ambiguity costs. 'raw' is without any alignment. Albedo and relighting "
          "numbers in parentheses are after one global gain (the albedo / light-intensity ambiguity). "
          "'dlib vs truth' is the detector's own error against the true projections of ICT's landmark vertices "
          "(a systematic definition gap the fit inherits).", ""]
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())
