"""``mi-lego export | view``: glTF rigs of stylized faces, and an offline HTML viewer of results."""

from __future__ import annotations

#: The demo's clip (``mi_lego.lego.demo.run_lego_demo``).
DEMO_CLIP_SPEC = "jawOpen=0:1, mouthSmile_L=0:0.8"


def register(sub) -> None:
    from .lego import _add_encode

    p = sub.add_parser("export", help="a stylized face as .glb / .gltf: mesh, UVs, 53 ARKit morph targets, a clip")
    p.add_argument("--style", help="shipped style name, style run folder or D_T checkpoint (omitted: D_S, no style)")
    p.add_argument("--target", default="identity:0", help="identity:SEED (sampled face) or a target mesh (encoded)")
    p.add_argument("--template", default="head", help="head | narrow | loop1 | simplified | PATH (the style's topology)")
    p.add_argument("--albedo", help="albedo texture (PNG; other images are converted) on ICT-FaceKit's UVs")
    p.add_argument("--out", required=True, help="output file: .glb (binary) or .gltf (JSON + .bin)")
    p.add_argument("--clip", default=DEMO_CLIP_SPEC, help="animation: NAME=A:B, ... swept over --frames")
    p.add_argument("--no-clip", action="store_true", help="no animation")
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--fps", type=float, default=12.0)
    p.add_argument("--bake", action="store_true",
                   help="add in-between (corrective) targets so the clip matches D_T at every key frame")
    p.add_argument("--no-uv", action="store_true", help="leave out texture coordinates")
    p.add_argument("--no-detail", action="store_true",
                   help="rest pose D_T(c) only (the paper's output) instead of the target's own surface under the style")
    _add_encode(p)
    p.set_defaults(func=export)

    p = sub.add_parser("view", help="write an offline HTML viewer of a results folder (glb heads, EXR renders)")
    p.add_argument("folder", help="a run / demo output folder, or a Table 1 batch folder")
    p.add_argument("--out", help="page folder (default: FOLDER/view)")
    p.add_argument("--max-heads", type=int, default=12)
    p.set_defaults(func=view)


def export(args) -> int:
    from ..export import export_face, format_report
    from ..lego.stylize import parse_ranges

    clip = None if args.no_clip else parse_ranges(args.clip)
    r = export_face(args.out, args.style, args.target, args.template, args.albedo, clip, args.frames, args.fps,
                    args.bake, uv=not args.no_uv, encode=args.encode, mage=args.mage, detail=not args.no_detail)
    print(format_report(r))
    return 0


def view(args) -> int:
    from ..viewer import build_view

    r = build_view(args.folder, args.out, args.max_heads)
    styles = f"; styles {', '.join(r['styles'])}" if r["styles"] else ""
    print(f"view: wrote {r['index']} ({len(r['heads'])} heads, {len(r['exrs'])} EXR renders{styles}); "
          "open it in a browser (offline, no server needed)")
    return 0
