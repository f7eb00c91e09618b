"""dlib's 68 points (red) against the true projections of ICT's landmark vertices (green) on the
single-photo validation cases of one face set: what the fit starts from, at a glance. Contour
points that :func:`mi_lego.reconstruct.detect.off_skin_contour` flags (left out of the fit by
default) are ringed in yellow.

    python scripts/reconstruct_dlib_figure.py --photo-cache DIR --seed-identity 8200 \
        --out docs/reconstruct_seed8200_dlib.png

``DIR`` is the ``--photo-cache`` folder of a ``scripts/reconstruct_validation.py`` run with the
same identity seed (the photos and their truth are read from it; nothing is rendered here).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def main() -> int:
    from PIL import Image, ImageDraw

    from mi_lego.reconstruct.detect import LandmarkDetector, off_skin_contour
    from reconstruct_validation import SIZE, cases, load_cached_photos, photo_cache_path

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--photo-cache", required=True)
    ap.add_argument("--seed-identity", type=int, required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    det = LandmarkDetector()
    tiles = []
    for c in [c for c in cases(False) if len(c["views"]) == 1]:
        f = photo_cache_path(args.photo_cache, c["name"], args.seed_identity)
        if not f.is_file():
            sys.exit(f"{f}: not found (run scripts/reconstruct_validation.py --seed-identity "
                     f"{args.seed_identity} --photo-cache {args.photo_cache} first)")
        truth = load_cached_photos(f)[0]
        rgb = truth.rgb
        found = det.faces(rgb)
        if not found:
            sys.exit(f"{f}: dlib finds no face in this photo")
        box = found[0][0]
        lm = det.landmarks(rgb, box)
        im = Image.fromarray(rgb)
        draw = ImageDraw.Draw(im)
        for pts, col in ((truth.landmarks, (0, 255, 0)), (lm, (255, 0, 0))):
            for x, y in pts:
                draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=col)
        for x, y in lm[off_skin_contour(rgb, lm)]:
            draw.ellipse([x - 7, y - 7, x + 7, y + 7], outline=(255, 230, 0), width=2)
        draw.rectangle(box, outline=(0, 0, 255), width=2)
        s = SIZE
        tiles.append(np.asarray(im)[s * 5 // 32: s * 27 // 32, s * 5 // 32: s * 27 // 32])
    strip = Image.fromarray(np.concatenate(tiles, 1))
    strip = strip.resize((strip.width * 3 // 4, strip.height * 3 // 4))
    strip.save(args.out, optimize=True)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
