"""A learned, fixed correction for the definition gap between dlib's 68 points and ICT-FaceKit's
68 landmark vertices.

dlib's predictor (iBUG 300-W markup) and ICT's landmark vertices mark slightly different places
(the jaw contour, the brows, the eye corners): on synthetic photos with known truth dlib sits a
systematic 5-8 % of the eye distance off the true projections of ICT's vertices. The fit then
inherits that offset. The correction is one 3D offset per landmark in the face model's normalised
frame, ``d`` (68, 3): the fit matches dlib's point ``k`` against the projection of
``v[landmarks[k]] + d[k]`` instead of ``v[landmarks[k]]``.

``d`` is learned by least squares on synthetic photos of *training* faces (identity seed
:data:`TRAIN_ID_SEED`, expression seed :data:`TRAIN_EXPR_SEED`, albedo / clutter / light seeds
derived from them), never the validation faces (seeds 8000 / 8001): render, run dlib, and fit
``d`` so that dlib's points are the projections of ``v_true[landmarks] + d`` through the true
cameras. The photos have ICT's eyes and mouth interior (:func:`.synth.interior_truth`; since 22
December -- before, they had holes there, and dlib placed the eye points 1-2 % of the eye distance
worse). Photos where dlib failed outright (:data:`MAX_DLIB_PCT`) are left out. Regenerate with
``python -m mi_lego.reconstruct.landmark_offsets`` (3-10 minutes);
the result is the generated module :data:`OFFSETS_FILE` (a ``.py`` file, so that it ships with the
package without package-data rules).
"""

from __future__ import annotations

import json
import math
import pprint
import time
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

OFFSETS_FILE = Path(__file__).with_name("dlib_ict_offsets.py")
TRAIN_ID_SEED, TRAIN_EXPR_SEED = 9100, 9101
TRAIN_YAWS = (-25.0, -12.0, 0.0, 12.0, 25.0)
#: A training photo whose dlib points are this far (RMS, % of the eye distance) from the truth before
#: any correction is a detector failure (points on the wrong part of the face), not the definition
#: gap the offsets model: it is left out (one of 40 photos on 22 December, at 78 %; the rest 5-17 %).
MAX_DLIB_PCT = 30.0


@lru_cache(maxsize=1)
def landmark_offsets() -> np.ndarray:
    """The learned offsets ``d`` float64 (68, 3), normalised model units; zeros without the file."""
    try:
        from .dlib_ict_offsets import OFFSETS
    except ImportError:
        return np.zeros((68, 3))
    return np.asarray(OFFSETS, dtype=np.float64).reshape(68, 3)


def collect(model, uvs, n_faces: int = 8, yaws=TRAIN_YAWS, size: int = 640, fov: float = 30.0, detector=None,
            log=print, interior: bool = True) -> list[dict]:
    """Render training photos (face k, every yaw; random light, clutter on every other photo, JPEG q88;
    with ``interior`` the eyes and mouth interior of :func:`.synth.interior_truth`, else holes there), run
    dlib; per photo a dict with ``dlib`` (68, 2) px, ``lm_model`` (68, 3) true landmark vertices
    (model frame), ``rvec``, ``t`` (3,), ``f``, ``c`` (principal point), ``eye`` (true eye distance px)."""
    from .detect import LandmarkDetector, eye_distance
    from .image import Photo, ReconstructError
    from .synth import clutter, interior_truth, procedural_albedo, render_photo

    det = detector or LandmarkDetector()
    ids = model.sample_identity(n_faces, TRAIN_ID_SEED)
    exprs = model.sample_expression(n_faces, TRAIN_EXPR_SEED, p_active=0.08, max_weight=0.6)
    rng = np.random.default_rng(TRAIN_ID_SEED)
    cache: dict = {}
    out = []
    full = None
    for k in range(n_faces):
        alb = procedural_albedo(model, uvs, TRAIN_ID_SEED + k)
        inner = None
        if interior:
            inner = interior_truth(TRAIN_ID_SEED + k, full)
            full = inner[0]
        ex = (exprs[k] * float(rng.uniform(0, 1))).numpy()
        for j, yaw in enumerate(yaws):
            sd = np.array([rng.uniform(-0.7, 0.7), rng.uniform(-0.8, -0.1), -1.0])
            bg = clutter(size, TRAIN_ID_SEED + 100 * k + j) if (k + j) % 2 else None
            ph = render_photo(cache, model, uvs, alb, ids[k].numpy(), ex, yaw_deg=yaw + rng.normal(0, 3),
                              pitch_deg=rng.normal(0, 4), size=size, fov=fov, background=bg,
                              sun_dir=tuple(sd / np.linalg.norm(sd)), sun=rng.uniform(1.6, 2.4),
                              ambient=rng.uniform(0.35, 0.55), seed=int(rng.integers(1 << 20)), interior=inner)
            photo = Photo(path=Path(f"train_{k}_{j}"), rgb=ph.rgb)
            try:
                d = det.detect(photo, min_eye_px=1.0)
            except ReconstructError as e:
                log(f"skip face {k} yaw {yaw}: {e}")
                continue
            with torch.no_grad():
                lm3 = torch.as_tensor(ph.verts)[model.landmarks].double().numpy()
            out.append({"dlib": d.landmarks, "lm_model": lm3, "rvec": ph.rvec.astype(np.float64),
                        "t": ph.t.astype(np.float64), "f": float(ph.f), "c": (size / 2, size / 2),
                        "eye": eye_distance(ph.landmarks), "truth_uv": ph.landmarks})
        log(f"face {k}: {len(out)} photos so far")
    return out


def _stack(samples) -> dict:
    """Samples as batched float64 tensors: ``lm`` (S, 68, 3), ``R`` (S, 3, 3), ``t`` (S, 3), ``f`` (S,),
    ``c`` (S, 2), ``dlib`` (S, 68, 2) px, ``eye`` (S,) px."""
    from .landmark_fit import rodrigues

    T = lambda k: torch.as_tensor(np.stack([np.asarray(s[k], dtype=np.float64) for s in samples]))  # noqa: E731
    return {"lm": T("lm_model"), "R": rodrigues(T("rvec")), "t": T("t"), "f": T("f"), "c": T("c"),
            "dlib": T("dlib"), "eye": T("eye")}


def _project(b: dict, d: torch.Tensor) -> torch.Tensor:
    """Pixels (S, 68, 2) of ``lm + d`` through each sample's true camera (the pinhole of :mod:`.landmark_fit`)."""
    xc = torch.einsum("sij,svj->svi", b["R"], b["lm"] + d) + b["t"][:, None]
    z = (-xc[..., 2]).clamp_min(1e-4)
    f = b["f"][:, None]
    return torch.stack([b["c"][:, None, 0] + f * xc[..., 0] / z, b["c"][:, None, 1] - f * xc[..., 1] / z], -1)


def rms_pct(samples, d: np.ndarray) -> float:
    """Mean over photos of the RMS (68 points) dlib-vs-projection distance, % of the eye distance."""
    b = _stack(samples)
    with torch.no_grad():
        e2 = ((_project(b, torch.as_tensor(d, dtype=torch.float64)) - b["dlib"]) ** 2).sum(-1).mean(-1)
    return float((100 * torch.sqrt(e2) / b["eye"]).mean())


def fit_offsets(samples, ridge: float = 1e-3, iters: int = 600) -> np.ndarray:
    """Least-squares ``d`` (68, 3): dlib points vs projections of ``lm_model + d`` (residuals in
    units of the eye distance), with a small ridge on ``d`` (units: normalised model frame)."""
    b = _stack(samples)
    d = torch.zeros(68, 3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([d], lr=0.003)
    for _ in range(iters):
        opt.zero_grad()
        r2 = ((_project(b, d) - b["dlib"]) ** 2).sum(-1) / b["eye"][:, None] ** 2
        loss = r2.mean() + ridge * (d ** 2).sum(-1).mean()
        loss.backward()
        opt.step()
    return d.detach().numpy()


def _save_samples(path: Path, samples: list[dict]) -> None:
    """The rendered samples (list of dicts of arrays) as one .npz (no pickle: house rule)."""
    flat = {f"{i}/{k}": np.asarray(v) for i, s in enumerate(samples) for k, v in s.items()}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **flat)
    tmp.replace(path)


def _load_samples(path: Path) -> list[dict]:
    with np.load(path, allow_pickle=False) as z:
        out: dict[int, dict] = {}
        for key in z.files:
            i, _, k = key.partition("/")
            out.setdefault(int(i), {})[k] = z[key]
    return [out[i] for i in sorted(out)]


def main() -> int:
    """Collect training photos, fit ``d``, write :data:`OFFSETS_FILE` (with a held-out split's RMS)."""
    import argparse

    from ..export.uv import ict_uvs
    from ..face import FaceModel
    from ..io import atomic_write_text

    ap = argparse.ArgumentParser()
    ap.add_argument("--faces", type=int, default=8)
    ap.add_argument("--samples", default="runs/landmark_offsets/samples_interior.npz",
                    help="cache of the rendered samples")
    ap.add_argument("--no-interior", action="store_true",
                    help="photos with holes at the eyes and mouth (the offsets shipped before 22 December)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    model = FaceModel("head")
    uvs = ict_uvs(model.faces.numpy(), model.n_verts)
    cache = Path(args.samples)
    if cache.is_file():
        samples = _load_samples(cache)
    else:
        samples = collect(model, uvs, n_faces=args.faces, interior=not args.no_interior)
        cache.parent.mkdir(parents=True, exist_ok=True)
        _save_samples(cache, samples)
    n_all = len(samples)
    samples = [s for s in samples if rms_pct([s], np.zeros((68, 3))) <= MAX_DLIB_PCT]
    n_tr = int(math.ceil(0.75 * len(samples)))
    tr, te = samples[:n_tr], samples[n_tr:]
    d_tr = fit_offsets(tr)
    stats = {"train_photos": len(tr), "heldout_photos": len(te), "detector_failures_left_out": n_all - len(samples),
             "heldout_rms_pct_eye_before": rms_pct(te, np.zeros((68, 3))), "heldout_rms_pct_eye_after": rms_pct(te, d_tr)}
    d = fit_offsets(samples)  # final: all photos
    stats.update(all_rms_pct_eye_before=rms_pct(samples, np.zeros((68, 3))), all_rms_pct_eye_after=rms_pct(samples, d))
    rec = {"offsets": np.round(d, 5).tolist(), "units": "normalised face-model frame (bbox diagonal 2.0)",
           "seeds": {"identity": TRAIN_ID_SEED, "expression": TRAIN_EXPR_SEED, "albedo": f"{TRAIN_ID_SEED}+k"},
           "photos": "640 px, fov 30 deg, 64 spp, JPEG q88, yaw " + str(list(TRAIN_YAWS)) + " +- 3 deg, pitch +- 4 deg, "
           "clutter on every other photo, " + ("holes at the eyes and mouth" if args.no_interior else
                                               "eyes and mouth interior (synth.interior_truth)"),
           "stats": stats, "time_s": time.perf_counter() - t0}
    body = {k: v for k, v in rec.items() if k != "offsets"}
    atomic_write_text(OFFSETS_FILE, '"""Generated by ``python -m mi_lego.reconstruct.landmark_offsets``: the learned dlib -> ICT '
                      'landmark offsets (68, 3), see :mod:`.landmark_offsets`."""\n\n'
                      f"META = {pprint.pformat(body, sort_dicts=False)}\n\nOFFSETS = {json.dumps(rec['offsets'])}\n")
    print(json.dumps(stats, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
