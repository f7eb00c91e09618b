"""``mi-lego render`` (one EXR per view + contact sheet) and ``mi-lego compare`` (image metrics)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from . import CLIError

#: mi_lego.render.regression's defaults (not imported here: it imports torch; a test checks they agree)
PASSES, SIGNIFICANCE, VARIANCE_FLOOR = 32, 0.01, 2e-3
ICT_COUNTS = {6706: "narrow", 11248: "head", 26719: "full"}


def register(sub) -> None:
    p = sub.add_parser("render", help="render a mesh through a camera rig: one EXR per view + a PNG contact sheet")
    p.add_argument("mesh", help="mesh file (.obj, .ply, .off, .stl)")
    p.add_argument("--rig", default="scenes/lego_hierarchical.xml", help="rig scene (default: %(default)s)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--res", type=int, default=224, help="image width = height (default 224)")
    p.add_argument("--spp", type=int, default=None,
                   help="samples per pixel (default 64; 4096 in all with --reference)")
    p.add_argument("--seed", type=int, default=0, help="sampler seed; same seed, bit-identical EXRs (default 0)")
    p.add_argument("--reference", action="store_true",
                   help="write a regression reference: the mean of --passes independent renders of "
                        "spp/passes samples and its per-pixel variance (variance.R/G/B); see `mi-lego compare`")
    p.add_argument("--passes", type=int, default=PASSES, help="independent passes of --reference (default %(default)s)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace a render already in --out (its EXRs of other views are removed)")
    p.add_argument("--jitter-seed", type=int, default=None,
                   help="draw the rig's training jitter with this seed (default: none)")
    p.add_argument("--integrator", default=None, help="integrator plugin (default: the rig's)")
    p.add_argument("--frame", default="auto", choices=("auto", "as-is", "ict", "bbox"),
                   help="how to bring the mesh into the normalised frame: ict = ICT OBJ units, "
                        "bbox = normalise by bounding box, auto = guess (default)")
    p.set_defaults(func=render_cmd)

    c = sub.add_parser(
        "compare", help="regression test of renders: Z-test of a test render against a reference",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Compare TEST (folder of <view>.exr, or one .exr) with REFERENCE (written by "
                    "`mi-lego render --reference`): per-pixel t-test of the difference against the "
                    "reference's variance (plus the test's own variance when it has one), one "
                    "Sidak-corrected level over all pixels and views; missing or extra views fail.",
        epilog="exit status:\n  0  the test matches the reference\n  1  it differs (some pixel fails the "
               "test, or views are missing / extra)\n  2  bad input (unreadable EXR, no variance in the "
               "reference, other image size, ...)")
    c.add_argument("reference", help="reference image(s): .exr file or folder with variance.R/G/B channels")
    c.add_argument("test", help="test image(s): .exr file or folder")
    c.add_argument("--out", default=None, help="folder for error maps and metrics.json (default: none)")
    c.add_argument("--spp", type=int, default=None, help="spp of the test renders (default: their header)")
    c.add_argument("--significance", type=float, default=SIGNIFICANCE,
                   help="false-alarm probability of the whole comparison (default %(default)s)")
    c.add_argument("--variance-floor", type=float, default=VARIANCE_FLOOR,
                   help="lower bound of the per-sample variance (default %(default)s)")
    c.add_argument("--metrics-only", action="store_true",
                   help="print image metrics only (no Z-test; exit 0 unless the input is bad)")
    c.set_defaults(func=compare_cmd)


def _to_frame(verts, mode: str):
    """verts float32 (V, 3) from the file -> (normalised verts, how, ICT region or None)."""
    import numpy as np

    from ..face import to_frame
    from ..mesh import normalize_to_frame

    region = ICT_COUNTS.get(len(verts))
    half_diag = float(np.linalg.norm(verts.max(0) - verts.min(0))) / 2
    if mode == "auto":
        mode = "as-is" if half_diag <= 3 else ("ict" if region else "bbox")
    if mode == "ict":
        return np.asarray(to_frame(verts.astype(np.float64)), np.float32), "ict", region
    if mode == "bbox":
        return normalize_to_frame(verts)[0], "bbox", region
    return verts.astype(np.float32), "as-is", region


def _groups(region):
    if region is None:
        return None
    try:
        from ..face import FaceModel

        return FaceModel(region).vertex_groups
    except Exception:  # noqa: BLE001 - no data: place close-ups from the bounding box
        return None


def _prepare_out(out: Path, overwrite: bool) -> list[Path]:
    """Refuse an --out that is a file, or that holds a render (unless ``overwrite``): its old files."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out}: is a file; give a folder")
    old = sorted(out.glob("*.exr")) + ([out / "contact_sheet.png"] if (out / "contact_sheet.png").is_file() else [])
    if old and not overwrite:
        raise CLIError(f"--out {out} already holds a render ({len(old)} files); pass --overwrite to replace it")
    return old


def render_cmd(args) -> int:
    import drjit as dr
    import mitsuba as mi
    import torch

    from ..mesh import load_mesh
    from ..render import RenderError, Renderer, write_exr
    from ..render.compare import to_display
    from ..render.regression import render_reference

    rig = Path(args.rig)
    if not rig.is_file() and not rig.is_absolute():  # default / relative: also look among the shipped rigs
        from ..resources import scene

        rig = scene(rig) if scene(rig).is_file() else rig
    args.rig = str(rig)
    out = Path(args.out)
    old = _prepare_out(out, args.overwrite)
    spp = args.spp or (4096 if args.reference else 64)
    if args.reference and (args.passes < 2 or spp < args.passes):
        raise CLIError(f"--reference needs --passes >= 2 and --spp >= --passes, got {args.passes} and {spp}")
    mesh = load_mesh(args.mesh)
    if mesh.faces is None:
        raise CLIError(f"{args.mesh}: a point cloud cannot be rendered (no faces)")
    verts, frame, region = _to_frame(mesh.verts, args.frame)
    groups = _groups(region) if len(verts) in ICT_COUNTS else None
    passes = args.passes if args.reference else 1
    try:
        r = Renderer(args.rig, mesh.faces, res=args.res, spp=spp // passes, integrator=args.integrator,
                     groups=groups, threads=None)
        v = torch.from_numpy(verts)[None]
        var = None
        if args.reference:
            img, var = render_reference(r, v, passes, args.seed, args.jitter_seed)
            spp = r.spp * passes
        else:
            with torch.no_grad():
                img = r(v, seed=args.seed, jitter_seed=args.jitter_seed)[0].numpy()
        aov = r.render_aovs(v, seed=args.seed, jitter_seed=args.jitter_seed, spp=min(spp, 64))[0].numpy()
        plan = r.plan(v, args.seed, args.jitter_seed)[0]
    except RenderError as e:
        raise CLIError(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    for i, view in enumerate(r.view_ids):
        o, t, u = plan.cams[i]
        header = {
            "rig": Path(args.rig).name, "view": view, "mesh": Path(args.mesh).name, "frame": frame,
            "camera.origin": " ".join(f"{x:.9g}" for x in o), "camera.target": " ".join(f"{x:.9g}" for x in t),
            "camera.up": " ".join(f"{x:.9g}" for x in u), "camera.fov_deg": f"{r.rig.views[i].fov:.9g}",
            "spp": spp, "seed": args.seed, "sampler_seed": plan.seeds[i],
            "jitter_seed": "none" if args.jitter_seed is None else args.jitter_seed,
            "integrator": r.integrator_name, "variant": r.variant, "res": args.res,
            "mitsuba": mi.__version__, "drjit": dr.__version__,
        }
        a = aov[i]
        chans = {"RGB": img[i], "mask": a[..., 0], "depth": a[..., 1],
                 "normal.X": a[..., 2], "normal.Y": a[..., 3], "normal.Z": a[..., 4]}
        if var is not None:
            chans["variance"] = var[i]
            header.update(variance_of="mean", passes=passes, sampler_seed=f"passes of seed {args.seed}")
        write_exr(out / f"{view}.exr", chans, header)
    _contact_sheet(out / "contact_sheet.png", [to_display(x) for x in img], r.view_ids)
    for p in old:  # --overwrite: views of another rig must not stay behind
        if p.suffix == ".exr" and p.stem not in r.view_ids:
            p.unlink()
    what = f"reference ({passes} passes, variance of the mean)" if args.reference else "EXRs"
    print(f"wrote {len(r.view_ids)} {what} and contact_sheet.png to {out} ({r.n_views} views, {args.res} px, "
          f"{spp} spp, seed {args.seed}, frame {frame})")
    return 0


def _contact_sheet(path: Path, images, names, cols: int = 5) -> None:
    """Tile display-sRGB images (H, W, 3) in [0, 1] into one PNG (labelled by order in ``names``)."""
    import numpy as np
    from PIL import Image

    from ..io import atomic_path

    h, w = images[0].shape[:2]
    cols = min(cols, len(images))
    rows = (len(images) + cols - 1) // cols
    sheet = np.ones((rows * h, cols * w, 3))
    for k, im in enumerate(images):
        y, x = divmod(k, cols)
        sheet[y * h:(y + 1) * h, x * w:(x + 1) * w] = im
    with atomic_path(path) as tmp:
        Image.fromarray(np.round(np.clip(sheet, 0, 1) * 255).astype(np.uint8)).save(tmp, format="PNG")


def compare_cmd(args) -> int:
    import numpy as np

    from ..io import atomic_write_text
    from ..render import RenderError, compare_images, read_exr, write_exr
    from ..render.regression import pair_views, regression_test, summary

    out = Path(args.out) if args.out else None
    try:
        ref, tst = pair_views(args.reference, args.test)
        if not (set(ref) & set(tst)):
            raise CLIError(f"compare: no views in common between {args.reference} and {args.test}")
        reg = None if args.metrics_only else regression_test(args.reference, args.test, args.significance,
                                                             args.variance_floor, args.spp)
        results = {}
        for name in sorted(set(ref) & set(tst)):
            ca, cb = read_exr(tst[name])[0], read_exr(ref[name])[0]
            if "RGB" not in ca or "RGB" not in cb:
                raise CLIError(f"compare: {tst[name] if 'RGB' not in ca else ref[name]} has no R, G, B channels")
            metrics, maps = compare_images(ca["RGB"], cb["RGB"])
            if reg is not None:
                z = reg["views"][name]
                metrics.update(z_failed_pixels=z["failed_pixels"], z_min_p=z["min_p"], z_max_t=z["max_t"])
                maps["z_failed"] = z["failed"].astype(np.float32)
            results[name] = metrics
            if out is not None:
                write_exr(out / f"{name}_error.exr", {"RGB": maps["abs_error"], "ciede2000": maps["ciede2000"],
                                                      **({"z_failed": maps["z_failed"]} if "z_failed" in maps else {})})
                _heatmap(out / f"{name}_ciede2000.png", maps["ciede2000"])
    except RenderError as e:
        raise CLIError(str(e)) from None
    for name, m in results.items():
        z = f"  Z-test: {m['z_failed_pixels']} px fail" if "z_failed_pixels" in m else ""
        print(f"{name}: RMSE {m['rmse']:.4g}  relMSE {m['relmse']:.4g}  PSNR {m['psnr']:.2f} dB  "
              f"SSIM {m['ssim']:.4f}  dE2000 mean {m['ciede2000_mean']:.3f} max {m['ciede2000_max']:.3f}{z}")
    if reg is not None:
        print(summary(reg))
    if out is not None:
        record = {"views": results, **({k: reg[k] for k in ("passed", "alpha", "n_tests", "significance",
                                                          "missing", "extra")} if reg else {})}
        atomic_write_text(out / "metrics.json", json.dumps(record, indent=1, default=float) + "\n")
        print(f"wrote error maps and metrics.json to {out}")
    return 0 if reg is None or reg["passed"] else 1


def _heatmap(path: Path, de, vmax: float = 10.0) -> None:
    """CIEDE2000 map (H, W) -> viridis PNG, 0..vmax."""
    import numpy as np
    from matplotlib import colormaps
    from PIL import Image

    from ..io import atomic_path

    rgb = colormaps["viridis"](np.clip(np.asarray(de) / vmax, 0, 1))[..., :3]
    with atomic_path(path) as tmp:
        Image.fromarray(np.round(rgb * 255).astype(np.uint8)).save(tmp, format="PNG")
