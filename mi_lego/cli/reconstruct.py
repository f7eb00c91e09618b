"""``mi-lego reconstruct``: photo(s) of one person -> textured ICT-FaceKit face (docs/reconstruct.md)."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    from ..reconstruct.detect import MIN_EYE_PX
    from ..reconstruct.pipeline import light_peak

    p = sub.add_parser("reconstruct", help="photo(s) of one person -> mesh with UV albedo, lighting, fit report")
    p.add_argument("photos", nargs="+", metavar="PHOTO", help="PNG / JPEG photos of one person")
    p.add_argument("--out", required=True, help="output folder (mesh.obj, albedo.png, figure.png, reconstruction.json)")
    p.add_argument("--face", type=int, help="which face when a photo holds several (0 = largest; default: largest)")
    p.add_argument("--min-eye-px", type=float, default=MIN_EYE_PX,
                   help="refuse faces with fewer pixels between the eye centres")
    p.add_argument("--res", type=int, help="render / crop size of the photometric fit (pixels; default 160, 256 with --smooth-fit)")
    p.add_argument("--iters", type=int, help="photometric iterations (default 360 for one photo, 240 for several; 60 with --no-light-first)")
    p.add_argument("--light-first", action=argparse.BooleanOptionalAction, default=True,
                   help="fit the light against a smooth albedo first; --no-light-first: the earlier one-stage "
                        "schedule (1.5x faster, worse light, shape and landmarks; docs/reconstruct.md)")
    p.add_argument("--smooth-fit", action="store_true",
                   help="albedo / light gauge, a smoother albedo during the fit, then an albedo-only polish, 256 px "
                        "(opt-in: better relighting up to the unknown scale on synthetic faces, mixed on real ones; "
                        "docs/reconstruct.md)")
    p.add_argument("--light-peak", type=light_peak, metavar="E|warmup",
                   help="after the light-first warm-up, hold the light's peak irradiance (ambient + sun / pi: what a "
                        "white surface facing the sun reads) at E, raised where the face would need an albedo over "
                        "0.95, so that the albedo is in units of that surface (default 1; 'warmup': the scale where "
                        "the warm-up left the light, the default until 25 December; docs/reconstruct.md)")
    p.add_argument("--light-colour", choices=("shared", "free"),
                   help="'shared': each photo's ambient and sun light are one colour (the light-first default since "
                        "25 December); 'free': a colour each, six free channels (the default before, and the "
                        "one-stage schedule's; its ambient / sun split drifts to opposite colour casts on real photos)")
    p.add_argument("--lm-iters", type=int, default=300, help="landmark-fit iterations")
    p.add_argument("--spp", type=int, default=8, help="samples per pixel of the fitting renders")
    p.add_argument("--same-camera", action="store_true",
                   help="several photos from one camera at one zoom: fit one focal length (photos of one size)")
    p.add_argument("--same-expression", action="store_true",
                   help="several photos of a face held still: fit one expression (default: one per photo)")
    p.add_argument("--no-landmark-offsets", action="store_true",
                   help="use dlib's points as they are (default: correct their learned gap to ICT's landmark vertices)")
    p.add_argument("--slide-contour", action=argparse.BooleanOptionalAction, default=True,
                   help="the jaw-contour landmarks slide along the face's projected outline (the default since 24 "
                        "December); --no-slide-contour: fixed vertices with the learned offset (docs/reconstruct.md)")
    p.add_argument("--contour-check", action=argparse.BooleanOptionalAction, default=True,
                   help="leave out dlib's jaw-contour points whose inside is not skin-coloured (on a background "
                        "edge) and keep the background there out of the skin mask (the default since 24 December); "
                        "--no-contour-check: use every point")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--deterministic", action="store_true",
                   help="one Dr.Jit and one torch thread: the same photos and flags give the same output bytes "
                        "on every run (each fitting step about 1.3x slower on 2 cores; by default two runs differ within the "
                        "run-to-run spread)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..reconstruct import reconstruct

    if (args.res is not None and args.res < 32) or (args.iters is not None and args.iters < 0) or args.lm_iters < 1 or args.spp < 1:
        from . import CLIError

        raise CLIError("--res must be >= 32, --iters >= 0, --lm-iters >= 1, --spp >= 1")
    r = reconstruct(args.photos, args.out, face=args.face, min_eye_px=args.min_eye_px, res=args.res,
                    iters=args.iters, lm_iters=args.lm_iters, spp=args.spp, seed=args.seed, progress=not args.quiet,
                    lm_offsets=not args.no_landmark_offsets, same_camera=args.same_camera,
                    same_expression=args.same_expression, light_first=args.light_first,
                    smooth_fit=args.smooth_fit, slide_contour=args.slide_contour,
                    check_contour=args.contour_check, deterministic=args.deterministic, light_peak=args.light_peak,
                    light_colour=args.light_colour)
    for lo in r["left_out"]:
        print(f"note: {lo['photo']}: {lo['note']}")
    for path, notes in r["notes"].items():
        for n in notes:
            print(f"note: {path}: {n}")
    m = r["metrics"]["photometric"]
    lm = ", ".join(f"{x['landmark_rms_pct_eye']:.1f}" for x in m)
    ps = ", ".join(f"{x['psnr_mask_db']:.1f}" for x in m)
    print(f"reconstruct: {len(r['photos'])} photo(s) in {r['timings_s']['total']:.0f} s; landmark RMS {lm} % of the "
          f"eye distance; photo PSNR on the face mask {ps} dB; wrote {args.out}/ ({', '.join(r['files'])})")
    print(f"note: {r['licence']}")
    return 0
