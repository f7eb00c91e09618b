"""``mi-lego exemplar | fit | finetune | stylize | animate | interpolate``: the LeGO workflow."""

from __future__ import annotations

import json
from pathlib import Path

from . import CLIError


def _add_encode(p) -> None:
    p.add_argument("--encode", default="auto", choices=("auto", "mage", "fit", "mage+fit"),
                   help="target encoder: mage (the shipped mesh-agnostic encoder), fit (optimisation), "
                        "mage+fit (the fit started from MAGE's answer), auto (mage+fit when a trained "
                        "MAGE ships, else fit)")
    p.add_argument("--mage", help="MAGE checkpoint for --encode mage (default: mi_lego/assets/mage/mage.pt)")


def register(sub) -> None:
    p = sub.add_parser("exemplar", help="make or check a paired style exemplar (M_S, M_T)")
    es = p.add_subparsers(dest="exemplar_cmd", metavar="<init|sculpt|check>")
    q = es.add_parser("init", help="write M_S.obj + coefficients.json for a sampled identity")
    q.add_argument("--identity-seed", type=int, required=True)
    q.add_argument("--sigma", type=float, default=0.8, help="identity standard deviation (default 0.8)")
    q.add_argument("--region", default="head", choices=("narrow", "head", "full"))
    q.add_argument("--out", required=True, help="exemplar folder (then save your sculpt as OUT/M_T.obj)")
    q.set_defaults(func=exemplar_init)
    q = es.add_parser("sculpt", help="make M_S + M_T from a recipe (styles/<name>/recipe.toml)")
    q.add_argument("recipe", help="recipe TOML, or a shipped style name")
    q.add_argument("--out", help="exemplar folder (default: the recipe's folder)")
    q.set_defaults(func=exemplar_sculpt)
    q = es.add_parser("check", help="check an exemplar folder (M_T topology, identity-space residual)")
    q.add_argument("folder")
    q.set_defaults(func=exemplar_check)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    p = sub.add_parser("fit", help="fit face-model coefficients to a target mesh / point cloud")
    p.add_argument("target", help="mesh or point cloud (OBJ / PLY / OFF / STL), y up, face toward +z")
    p.add_argument("--out", help="write the coefficients + transform as JSON here")
    p.add_argument("--mesh-out", help="write the fitted face-model mesh here")
    p.add_argument("--rounds", type=int, default=12)
    p.add_argument("--no-expression", action="store_true", help="fit identity only")
    _add_encode(p)
    p.set_defaults(func=fit)

    p = sub.add_parser("finetune", help="fine-tune D_T for one style (LeGO)")
    p.add_argument("--config", default="configs/finetune.toml")
    p.add_argument("--style", help="shipped style name or exemplar folder")
    p.add_argument("--out", required=True, help="run folder (runs/<name>)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true", help="start over in an OUT that holds a run (removes its files)")
    p.add_argument("--iterations", type=int)
    p.add_argument("--res", type=int)
    p.add_argument("--encoder")
    p.add_argument("--ds", help="D_S checkpoint (file or folder)")
    p.add_argument("--ablation", choices=("none", "no-style", "direct-style", "single-view"), default="none")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--force", action="store_true",
                   help="go on when the divergence guard fires (L_vert up 10x, or D_T(z_ref) farther from M_T than D_S)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[], help="override a config key")
    p.set_defaults(func=finetune)

    p = sub.add_parser("stylize", help="stylize a target mesh (or a `mi-lego reconstruct` folder) with a fine-tuned style")
    p.add_argument("target", help="target mesh, or a reconstruct output folder (keeps the albedo)")
    p.add_argument("--style", required=True, help="style run folder (runs/<name>) or D_T checkpoint")
    p.add_argument("--out", required=True, help="output mesh (.obj)")
    p.add_argument("--template", default="head", help="head | narrow | loop1 | simplified | PATH.obj")
    p.add_argument("--frame", default="model", choices=("model", "target"),
                   help="output in the normalised frame (default) or the target's coordinates")
    p.add_argument("--neutral", action="store_true", help="drop the fitted expression")
    p.add_argument("--no-detail", action="store_true",
                   help="output D_T(c) only (the paper's output) instead of the target's own surface under the style")
    p.add_argument("--transfer", default="warp", choices=("warp", "vertex", "auto"),
                   help="where the target reads the style: where its surface lands on the exemplar once aligned "
                        "by the landmarks (warp, default), or at each vertex's own template point (vertex); auto: "
                        "warp for a target of the template's topology, else vertex (--no-detail: neither, the "
                        "paper's D_T(c))")
    _add_encode(p)
    p.set_defaults(func=stylize)

    p = sub.add_parser("animate", help="animate a stylized target: OBJ sequence, frames, GIF")
    p.add_argument("--style", required=True)
    p.add_argument("--target", required=True, help="target mesh (fitted) or identity:SEED")
    p.add_argument("--expressions", required=True, help='e.g. "jawOpen=0:1, mouthSmile_L=0:0.8"')
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--template", default="head")
    p.add_argument("--res", type=int, default=192)
    p.add_argument("--no-render", action="store_true")
    p.add_argument("--out", required=True, help="folder (OBJ sequence, frames, GIF) or FILE.glb / .gltf (a rig + the clip)")
    p.add_argument("--bake", action="store_true", help="with --out *.glb: in-between targets match D_T at every frame")
    p.add_argument("--no-detail", action="store_true",
                   help="animate D_T(c) only (the paper's output) instead of the target's own surface under the style")
    _add_encode(p)
    p.set_defaults(func=animate)

    p = sub.add_parser("interpolate", help="blend two styles' weights (LeGO eq. 10)")
    p.add_argument("--styles", nargs=2, required=True, metavar=("A", "B"))
    p.add_argument("--alpha", type=float, default=0.5, help="W = alpha W_A + (1 - alpha) W_B")
    p.add_argument("--steps", type=int, default=5, help="strip figure: alphas 0..1 in this many steps")
    p.add_argument("--target", default="identity:0", help="target mesh or identity:SEED")
    p.add_argument("--template", default="head")
    p.add_argument("--out", required=True)
    _add_encode(p)
    p.set_defaults(func=interpolate)


def exemplar_init(args) -> int:
    from ..lego.exemplars import init_exemplar

    ex = init_exemplar(args.out, args.identity_seed, args.sigma, args.region)
    print(f"wrote {args.out}/M_S.obj ({ex.ms.shape[0]} vertices) and coefficients.json; "
          f"save the stylized copy as {args.out}/M_T.obj (same vertices, same order)")
    return 0


def exemplar_sculpt(args) -> int:
    from pathlib import Path

    from ..lego.exemplars import STYLE_ROOT, exemplar_dir, sculpt_recipe

    r, out = Path(args.recipe), args.out
    if not r.is_file() and (STYLE_ROOT / args.recipe / "recipe.toml").is_file():
        r, out = STYLE_ROOT / args.recipe / "recipe.toml", out or exemplar_dir(args.recipe)
    ex = sculpt_recipe(r, out)
    stats = json.loads((ex.path / "sculpt.json").read_text())
    res = stats["identity_residual"]
    print(f"{ex.name}: wrote {ex.path}/M_S.obj, M_T.obj; {stats['n_moved']} vertices moved (max "
          f"{stats['max_displacement']:.4f}); identity-space residual RMS {res['rms']:.5f} "
          f"(max {res['max']:.5f}) normalised units")
    return 0


def exemplar_check(args) -> int:
    from ..face import FaceModel
    from ..lego.exemplars import identity_residual, load_exemplar

    ex = load_exemplar(args.folder)
    res = identity_residual(ex.mt, FaceModel(ex.region), ex.expression)
    disp = (ex.mt - ex.ms).norm(dim=1)
    print(f"{args.folder}: OK, {ex.ms.shape[0]} vertices; edit max {float(disp.max()):.4f}; identity-space "
          f"residual RMS {res['rms']:.5f} (max {res['max']:.5f})")
    return 0


def fit(args) -> int:
    from ..face import FaceModel
    from ..lego.fit import FitConfig
    from ..io import atomic_write_text
    from ..mesh import save_mesh
    from ..lego.fit import fit_coefficients

    model = FaceModel("head")
    r = fit_coefficients(args.target, model, FitConfig(rounds=args.rounds, fit_expression=not args.no_expression),
                         args.encode, args.mage)
    if args.no_expression:
        r.expression.zero_()
    doc = {"target": args.target, "method": r.method, "rms": r.rms, "history": r.history, "identity": r.identity[0].tolist(),
           "expression": r.expression[0].tolist(), "expression_names": list(model.expression_names),
           "rotation": r.transform[0].tolist(), "translation": r.transform[1].tolist(), "scale": r.transform[2]}
    if args.out:
        atomic_write_text(args.out, json.dumps(doc, indent=1))
    if args.mesh_out:
        import torch

        with torch.no_grad():
            save_mesh(args.mesh_out, model(r.identity, r.expression)[0], model.faces)
    top = sorted(zip(model.expression_names, r.expression[0].tolist()), key=lambda x: -x[1])[:3]
    print(f"fit {args.target} ({r.method}): RMS distance {r.rms:.5f} (normalised units), |identity| "
          f"{float(r.identity.norm()):.2f}, top expressions " + ", ".join(f"{n}={w:.2f}" for n, w in top))
    return 0


def _overrides(args) -> dict:
    from . import parse_set

    ov = {"style": args.style, "iterations": args.iterations, "res": args.res, "encoder": args.encoder,
          "ds": args.ds, "progress": False if args.no_progress else None, "force": True if args.force else None}
    ov.update({"no-style": {"style_loss": "none"}, "direct-style": {"style_loss": "direct"},
               "single-view": {"single_view": True}, "none": {}}[args.ablation])
    ov.update(parse_set(args.set))
    return {k: v for k, v in ov.items() if v is not None}


#: What a finetune run writes into its folder.
RUN_FILES = ("checkpoint.pt", "D_T.pt", "log.jsonl", "metrics.json", "losses.png", "config.resolved.toml", "sheet_*.png")


def _prepare_run(out: Path, args) -> None:
    """Refuse to mix a new run into an old one: --resume needs a checkpoint, a fresh start an
    empty folder (or --overwrite, which removes the old run's files)."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out}: is a file; give a run folder")
    old = sorted({p for pat in RUN_FILES for p in out.glob(pat)})
    if args.resume:
        if not (out / "checkpoint.pt").is_file():
            raise CLIError(f"--resume: {out / 'checkpoint.pt'} not found; run without --resume to start a new run")
        return
    if old and not args.overwrite:
        raise CLIError(f"--out {out} holds a finetune run ({len(old)} files); --resume continues it, "
                       "--overwrite starts over")
    for p in old:
        p.unlink()


def _finished(out: Path, iterations: int, args) -> bool:
    """``--resume`` of a run that already reached ``iterations``: keep its results and metrics."""
    try:
        done = json.loads((out / "metrics.json").read_text()).get("iterations") if args.resume else None
    except (OSError, ValueError):
        return False
    if done == iterations and (out / "D_T.pt").is_file():
        print(f"finetune: {out} already finished {iterations} iterations (D_T.pt, metrics.json kept)")
        return True
    return False


def finetune(args) -> int:
    from ..config import load_config
    from ..lego.finetune import FinetuneConfig, finetune as run

    cfg = load_config(FinetuneConfig, args.config, _overrides(args))
    out = Path(args.out)
    if _finished(out, cfg.iterations, args):
        return 0
    _prepare_run(out, args)
    m = run(cfg, args.out, resume=args.resume)
    print(f"finetune {m['style']}: {m['iterations']} iterations, {m['wall_s']:.0f} s "
          f"({m['s_per_iteration'] or 0:.2f} s/it) -> {args.out}/D_T.pt")
    return 0


def _identity_of(target: str, model, args=None):
    """``identity:SEED`` -> a sampled identity; else fit the mesh. Returns (identity, expression)."""
    import torch

    if target.startswith("identity:"):
        try:
            seed = int(target.split(":", 1)[1])
        except ValueError:
            raise CLIError(f"--target {target!r}: expected identity:SEED") from None
        return model.sample_identity(1, seed, 0.8), torch.zeros(1, model.n_expression)
    from ..lego.fit import fit_coefficients

    r = fit_coefficients(target, model, method=getattr(args, "encode", "auto"), mage=getattr(args, "mage", None))
    return r.identity, r.expression


def stylize(args) -> int:
    import torch

    from ..face import FaceModel
    from ..mesh import save_mesh
    from ..reconstruct.stylize_photo import is_reconstruction, stylize_photo
    from ..lego.stylize import load_style, stylize_target

    if is_reconstruction(args.target):  # a `mi-lego reconstruct` folder: keeps the person's albedo (UVs)
        r = stylize_photo(args.target, load_style(args.style), args.out, neutral=args.neutral)
        extra = " + stylized_interior.ply (eyes and mouth)" if r.get("interior") else ""
        print(f"stylize {args.target} with {r['style']}: wrote {r['mesh']} (+ albedo.png{extra}) and {r['render']} "
              "(reconstruction | stylized, eval rig front camera, new light)")
        return 0
    model = FaceModel("head")
    style = load_style(args.style)
    expr = torch.zeros(1, model.n_expression) if args.neutral else None
    r = stylize_target(args.target, style, args.template, model, expression=expr, frame=args.frame,
                       encode=args.encode, mage=args.mage, detail=not args.no_detail,
                       transfer=args.transfer)
    save_mesh(args.out, r["verts"], r["faces"] if len(r["faces"]) else None)
    det = (f"; the target's surface on {100 * r['detail'].coverage:.0f} % of the skin" if r.get("detail") else "")
    print(f"stylize {args.target} with {style.name}: {r['fit'].method} RMS {r['fit'].rms:.5f}{det}; wrote {args.out} "
          f"({r['verts'].shape[0]} vertices, template {args.template})")
    return 0


def animate(args) -> int:
    from ..face import FaceModel
    from ..lego.stylize import animate as run, load_style, parse_ranges

    model = FaceModel("head")
    style, ranges = load_style(args.style), parse_ranges(args.expressions)
    if Path(args.out).suffix.lower() in (".glb", ".gltf"):  # a glTF rig with the sweep as its clip
        from ..export import export_face, format_report

        print(format_report(export_face(args.out, style, args.target, args.template, clip=ranges, frames=args.frames,
                                        bake=args.bake, model=model, encode=args.encode, mage=args.mage,
                                        detail=not args.no_detail)))
        return 0
    offset, surface = None, "D_T(c)"
    if args.target.startswith("identity:") or args.no_detail:
        ident, _ = _identity_of(args.target, model, args)
    else:  # the frames are what `mi-lego stylize` writes, under each frame's expression
        from ..lego.stylize import surface_offset

        so = surface_offset(args.target, style, args.template, model, args.encode, args.mage)
        ident, offset = so["fit"].identity, so["offset"]
        surface = f"the target's surface ({100 * so['detail'].coverage:.0f} % of the skin)"
    run(style, ident, ranges, args.frames, args.out, args.template, model, render=not args.no_render,
        res=args.res, offset=offset)
    print(f"animate: {args.frames} frames of {surface} -> {args.out}" + ("" if args.no_render else " (animation.gif)"))
    return 0


def interpolate(args) -> int:
    import numpy as np

    from ..face import FaceModel
    from ..lego.stylize import interpolate as run, load_style

    model = FaceModel("head")
    ident, _ = _identity_of(args.target, model, args)
    alphas = sorted(set(np.linspace(0, 1, max(2, args.steps)).round(4).tolist()) | {round(args.alpha, 4)})
    a, b = load_style(args.styles[0]), load_style(args.styles[1])
    run(a, b, alphas, ident, args.out, args.template, model)
    print(f"interpolate {a.name} / {b.name}: alphas {alphas} -> {args.out} (alpha_{args.alpha:.2f}.obj, strip.png)")
    return 0
