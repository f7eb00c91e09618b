"""``mi-lego score``: SP / IP of generated meshes with a chosen image encoder;
``mi-lego evaluate``: Table 1 on the ground-truth style benchmark (a Dask task graph)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("score", help="style (SP) and identity (IP) preservation scores of generated meshes")
    p.add_argument("outputs", nargs="+", help="generated (stylized) meshes")
    p.add_argument("--exemplar", required=True, help="the style exemplar M_T")
    p.add_argument("--targets", nargs="+", required=True, help="deformation targets, one per output")
    p.add_argument("--encoder", default="embedded", help="embedded | clip:MODEL | clip:MODEL:WEIGHTS")
    p.add_argument("--rig", default="scenes/eval.xml")
    p.add_argument("--res", type=int, default=224)
    p.add_argument("--spp", type=int, default=8)
    p.add_argument("--json", help="also write the scores here")
    p.add_argument("--dlib", action="store_true",
                   help="also ID[dlib]: dlib descriptor distance to the target and cross-view retrieval "
                        "(needs dlib-bin + face_recognition_models)")
    p.set_defaults(func=score)

    e = sub.add_parser("evaluate", help="Table 1: every method on the ground-truth style benchmark (Dask batch)",
                       description="Runs the (style x target x form x method) grid as resumable tasks and writes "
                                   "table1.json / table1.md / figures. Rerun the same command to resume.")
    e.add_argument("--out", default="runs/table1", help="task files and cached fine-tunes (default: %(default)s)")
    e.add_argument("--results", default=None, help="where table1.* go (default: --out)")
    e.add_argument("--quick", action="store_true", help="2 styles, 3 identities, 2 forms, no fine-tunes (a minute)")
    e.add_argument("--styles", nargs="+", help="benchmark styles (default: all eight)")
    e.add_argument("--methods", nargs="+", help="rows (default: all; see mi_lego.eval.table1.METHODS)")
    e.add_argument("--forms", nargs="+", help="input forms (default: original loop1 simplified isotropic points)")
    e.add_argument("--n-identities", type=int, help="held-out identities (default: 10)")
    e.add_argument("--seed", type=int, help="held-out identities' seed (default: 7000)")
    e.add_argument("--encode", choices=("mage", "fit", "mage+fit"), default=None,
                   help="how every row encodes its targets (default: mage+fit, as mi-lego stylize does)")
    e.add_argument("--no-dlib", action="store_true", help="skip ID[dlib]")
    e.add_argument("--no-encoder-scores", action="store_true", help="skip SP / IP")
    e.add_argument("--clip", default="", help="also SP / IP with this CLIP spec (clip:MODEL:WEIGHTS, a local checkpoint)")
    e.add_argument("--lego-dir", default="", help="take the full method's D_T of each style from LEGO_DIR/<style> "
                                                  "(default: the shipped styles)")
    e.add_argument("--cached-only", action="store_true",
                   help="leave out LeGO variants whose fine-tune is not cached instead of fine-tuning them")
    e.add_argument("--carry", default=None, metavar="TABLE1.json",
                   help="with --cached-only: fill the cells left out from an earlier table1.json of the same "
                        "benchmark (the page lists them and the run they come from)")
    e.add_argument("--scheduler", default=None,
                   help="a running dask scheduler (tcp://HOST:PORT), or 'sync' (in-process); default: a local cluster")
    e.add_argument("--workers", type=int, default=None, help="local cluster workers (default: the CPU count)")
    e.add_argument("--no-figures", action="store_true", help="skip table1_grid.png / table1_errors.png")
    e.set_defaults(func=evaluate)


def evaluate(args) -> int:
    import shlex
    import sys

    from ..eval.table1 import Table1Config, run_table1

    cfg = Table1Config.quick() if args.quick else Table1Config()
    for name in ("styles", "methods", "forms", "n_identities", "seed", "encode"):
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    cfg.dlib = cfg.dlib and not args.no_dlib
    cfg.encoder_scores = cfg.encoder_scores and not args.no_encoder_scores
    cfg.clip = args.clip
    cfg.lego_dir = args.lego_dir
    res = run_table1(cfg, args.out, args.results, scheduler=args.scheduler, workers=args.workers,
                     cached_only=args.cached_only, figures=not args.no_figures, carry=args.carry,
                     command="mi-lego " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    where = args.results or args.out
    for m, s in res["summary"].items():
        print(f"{m:20s} style fraction {s['all']['style_fraction']:+.3f}   GT error {s['all']['face_mean']:.3f} % diag")
    for k, e in res["failed"].items():
        print(f"failed: {k}: {e}")
    print(f"wrote {where}/table1.md, table1.json" + ("" if args.no_figures else ", table1_grid.png, table1_errors.png"))
    return 1 if res["failed"] else 0


def score(args) -> int:
    import json

    import torch

    from ..image_encoders import get_encoder
    from ..eval.scores import cosine_scores, embed_views, score_name
    from ..io import atomic_write_text
    from ..mesh import MeshError, load_mesh
    from ..render import Renderer
    from . import CLIError

    if len(args.targets) != len(args.outputs):
        raise CLIError(f"{len(args.outputs)} outputs but {len(args.targets)} targets: give one target per output")
    enc = get_encoder(args.encoder)
    renderers: dict = {}
    meshes: dict = {}

    def mesh(path):
        if path not in meshes:
            m = load_mesh(path)
            if m.is_point_cloud:
                raise MeshError(f"{path}: a point cloud cannot be rendered for scoring")
            meshes[path] = m
        return meshes[path]

    def renderer(m, rig, res):
        key = (rig, res, len(m.verts), hash(m.faces.tobytes()))
        if key not in renderers:  # one renderer (one scene load) per rig and topology
            renderers[key] = Renderer(rig, m.faces, res=res, spp=args.spp)
        return renderers[key]

    def emb(path):
        m = mesh(path)
        return embed_views(enc, renderer(m, args.rig, args.res), torch.from_numpy(m.verts)[None])[0]

    e_ex = emb(args.exemplar)
    rows = []
    for out, tgt in zip(args.outputs, args.targets):
        e_out, e_tg = emb(out), emb(tgt)
        sp, ip = cosine_scores(e_out[None], e_ex)[0], cosine_scores(e_out[None], e_tg)[0]
        rows.append({"output": out, "target": tgt, "SP": float(sp.mean()), "IP": float(ip.mean()),
                     "SP_per_view": sp.tolist(), "IP_per_view": ip.tolist()})
        print(f"{out}: {score_name('SP', enc.name)} = {rows[-1]['SP']:.4f}  "
              f"{score_name('IP', enc.name)} = {rows[-1]['IP']:.4f}")
    summary = {"encoder": enc.name, "rig": args.rig, "res": args.res, "spp": args.spp, "rows": rows,
               score_name("SP", enc.name): sum(r["SP"] for r in rows) / len(rows),
               score_name("IP", enc.name): sum(r["IP"] for r in rows) / len(rows)}
    print(f"mean: {score_name('SP', enc.name)} = {summary[score_name('SP', enc.name)]:.4f}  "
          f"{score_name('IP', enc.name)} = {summary[score_name('IP', enc.name)]:.4f}")
    if args.dlib:
        summary.update(_dlib_scores(rows, mesh, renderer))
    if args.json:
        atomic_write_text(args.json, json.dumps(summary, indent=2))
    return 0


def _dlib_scores(rows, mesh, renderer) -> dict:
    """ID[dlib] of the rows (output front view vs target front / +25 degree views, 160 px)."""
    import numpy as np
    import torch

    from ..eval.dlib_id import ID_VIEWS, DlibIdentity, DlibUnavailable, id_scores_from, view_descriptors
    from . import CLIError

    try:
        finder = DlibIdentity()
    except DlibUnavailable as e:
        raise CLIError(str(e)) from None

    def desc(path, views):  # (len(views), 128)
        m = mesh(path)
        return view_descriptors(finder, renderer(m, "scenes/encoder.xml", 160), torch.from_numpy(m.verts)[None],
                                views)[0][:, 0]

    out = np.stack([desc(r["output"], ID_VIEWS[:1])[0] for r in rows])
    tg = np.stack([desc(r["target"], ID_VIEWS) for r in rows], axis=1)  # (2, N, 128)
    ids = id_scores_from(out, tg[0], tg[1])
    for r, d in zip(rows, ids["ID[dlib]_dist_per_mesh"]):
        r["ID[dlib]_dist"] = d  # NaN: dlib found no face in one of the two renders
    res = {"ID[dlib]_dist": ids["ID[dlib]_dist"], "ID[dlib]_found": ids["ID[dlib]_found"],
           "ID[dlib]_retrieval": ids["ID[dlib]_retrieval"] if len(rows) > 1 else None}
    print(f"ID[dlib]: mean descriptor distance to the target {res['ID[dlib]_dist']:.3f} (same person < 0.6)"
          + ("" if res["ID[dlib]_retrieval"] is None else f", cross-view retrieval {res['ID[dlib]_retrieval']:.2f}"))
    return res
