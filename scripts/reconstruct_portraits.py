"""Real-photo check: reconstruct public-domain portraits that registry packages ship and measure
ID[dlib] between each photo and a render of its reconstruction (dlib's same-person threshold 0.6;
target <= 0.5).

Portraits (:data:`PORTRAITS`): ``astronaut`` -- ``skimage.data.astronaut()`` (Eileen Collins, NASA,
public domain), her eyes 43 px apart, under the default --min-eye-px 80, so the run lowers it to 40
(and says so); ``grace_hopper`` -- ``matplotlib``'s sample ``grace_hopper.jpg`` (Commodore Grace M.
Hopper, US Navy photograph, 1984: a work of the US federal government, public domain), with the
default limit.

Per portrait NAME: results/reconstruct_NAME/ (the reconstruction; its face-model-derived meshes --
OBJ, PLY and the 16 MB avatar.glb -- are git-ignored), results/reconstruct_NAME.json and
docs/reconstruct_NAME.png (photo crop | render | error map); with ``--no-light-first`` (the one-stage
schedule, the default before 22 December) only results/reconstruct_NAME_plain.json.

Run: `MI_LEGO_DATA=../shared/ict_facekit .venv/bin/python scripts/reconstruct_portraits.py`
(`--photo astronaut` for one; about a minute each on 2 cores).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _astronaut() -> np.ndarray:
    import skimage.data

    return skimage.data.astronaut()


def _grace_hopper() -> np.ndarray:
    import matplotlib.cbook
    from PIL import Image

    with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as f:
        return np.asarray(Image.open(f).convert("RGB"))


#: name -> (loader: uint8 (H, W, 3) sRGB, --min-eye-px or None for the default, source and licence)
PORTRAITS = {
    "astronaut": (_astronaut, 40.0, "skimage.data.astronaut(): Eileen Collins, NASA photograph, public domain"),
    "grace_hopper": (_grace_hopper, None, "matplotlib sample data grace_hopper.jpg: Commodore Grace M. Hopper, "
                                          "US Navy photograph (1984), public domain (US federal government work)"),
}


def main() -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photo", choices=[*PORTRAITS, "all"], default="all")
    ap.add_argument("--smooth-fit", action="store_true",
                    help="reconstruct(smooth_fit=True); writes results/reconstruct_NAME_smooth.json only")
    ap.add_argument("--light-first", action=argparse.BooleanOptionalAction, default=True,
                    help="the light-first schedule (the default); --no-light-first: the one-stage schedule, "
                         "writes results/reconstruct_NAME_plain.json only")
    args = ap.parse_args()
    names = list(PORTRAITS) if args.photo == "all" else [args.photo]
    for name in names:
        r = portrait(name, args.light_first, args.smooth_fit)
        print(json.dumps({k: v for k, v in r.items() if k != "reconstruction"}, indent=1))
    return 0


def portrait(name: str, light_first: bool = True, smooth_fit: bool = False) -> dict:
    """Reconstruct portrait ``name`` and measure ID[dlib]; writes the files the docstring lists and
    returns the JSON record."""
    from PIL import Image

    from mi_lego.eval.dlib_id import DlibIdentity
    from mi_lego.io import atomic_write_text
    from mi_lego.reconstruct.detect import MIN_EYE_PX
    from mi_lego.reconstruct.pipeline import reconstruct, render_avatar, write_figure

    load, min_eye, source = PORTRAITS[name]
    tag = ("" if light_first else "_plain") + ("_smooth" if smooth_fit else "")
    photo = load()
    tmp = Path(tempfile.mkdtemp()) / f"{name}.png"
    Image.fromarray(photo).save(tmp)
    # the --no-light-first run keeps its number only (its meshes and textures would add 3 MB to results/)
    out = (Path(tempfile.mkdtemp()) if tag else REPO / "results") / f"reconstruct_{name}{tag}"
    min_eye = MIN_EYE_PX if min_eye is None else min_eye
    rec = reconstruct([tmp], out, min_eye_px=min_eye, progress=False, light_first=light_first, smooth_fit=smooth_fit)
    # the glTF avatar (about 16 MB: 53 morph targets of head and interior) is not kept in results/
    (out / "avatar.glb").unlink(missing_ok=True)
    # the avatar as written (head + eyes and mouth interior), and the head alone (the mask that the
    # photometric fit works on) for comparison
    crop, _, img = render_avatar(out, rec, photo, res=320, spp=64)
    _, _, img_head = render_avatar(out, rec, photo, res=320, spp=64, interior=False)
    ident_dlib = DlibIdentity()
    d_photo = ident_dlib.descriptor(photo, linear=False)
    d_crop = ident_dlib.descriptor(crop.srgb, linear=False)
    d_render = ident_dlib.descriptor(img)
    d_head = ident_dlib.descriptor(img_head)

    def dist_to(a, b):
        return float(np.linalg.norm(a - b)) if (a is not None and b is not None) else None

    dist, dist_crop = dist_to(d_photo, d_render), dist_to(d_crop, d_render)
    if not tag:
        write_figure(REPO / "docs" / f"reconstruct_{name}.png", [crop], [img])
    r = {"photo": name, "source": source, "ID[dlib]_dist_photo_vs_render": dist, "ID[dlib]_dist_crop_vs_render": dist_crop,
         "ID[dlib]_dist_photo_vs_render_head_only": dist_to(d_photo, d_head),
         "render": "head + eyes and mouth interior (interior.ply), 320 px, 64 spp, the fitted light; "
                   "'head_only': the same without the interior (eye and mouth holes)",
         "render_face_found": d_render is not None, "threshold_same_person": 0.6, "target": 0.5,
         "pass": dist is not None and dist <= 0.5, "min_eye_px": min_eye, "eye_px": rec["detections"][0]["eye_px"],
         "light_first": bool(light_first), "smooth_fit": bool(smooth_fit),
         "script": f"scripts/reconstruct_portraits.py --photo {name}" + (" --no-light-first" if not light_first else "")
                   + (" --smooth-fit" if smooth_fit else ""),
         "reconstruction": {k: rec[k] for k in ("metrics", "timings_s", "notes", "settings", "versions", "machine")}}
    atomic_write_text(REPO / "results" / f"reconstruct_{name}{tag}.json", json.dumps(r, indent=1))
    return r


if __name__ == "__main__":
    sys.exit(main())
