"""``mi-lego remesh``: the evaluation's remeshing variants."""

from __future__ import annotations

from . import CLIError


def register(sub) -> None:
    p = sub.add_parser("remesh", help="Loop-subdivide, simplify, isotropically remesh, mask-crop or point-sample a mesh")
    p.add_argument("input", help="input mesh (.obj, .ply, .off, .stl)")
    p.add_argument("output", help="output mesh (.obj, .ply, .off, .stl); not the input")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--loop", type=int, metavar="N", help="Loop subdivision levels (1 or 2)")
    g.add_argument("--simplify", type=float, metavar="RATIO", help="quadric simplification to this vertex ratio")
    g.add_argument("--isotropic", type=float, metavar="EDGE_SCALE",
                   help="isotropic remesh, edges EDGE_SCALE x the mean edge (1.3: the evaluation's variant)")
    g.add_argument("--mask", action="store_true", help="face-only crop (the face looks toward +z)")
    g.add_argument("--points", type=int, metavar="N", help="N surface points (point cloud)")
    p.add_argument("--seed", type=int, default=0, help="seed for --points")
    p.set_defaults(func=remesh)


def remesh(args) -> int:
    from ..mesh import (MeshError, isotropic_remesh, load_mesh, loop_subdivide, mask_crop, sample_points, save_mesh,
                        simplify)

    from pathlib import Path

    if Path(args.output).resolve() == Path(args.input).resolve():
        raise CLIError(f"{args.output}: is the input; remesh would overwrite it (give another output file)")
    m = load_mesh(args.input)
    if m.is_point_cloud:
        raise MeshError(f"{args.input}: is a point cloud; remeshing needs faces")
    faces = None
    if args.loop is not None:
        if args.loop < 1:
            raise CLIError("--loop needs N >= 1")
        verts, faces = loop_subdivide(m.verts, m.faces, args.loop)
    elif args.simplify is not None:
        if not 0 < args.simplify <= 1:
            raise CLIError("--simplify needs a ratio in (0, 1]")
        verts, faces = simplify(m.verts, m.faces, args.simplify)
    elif args.isotropic is not None:
        if not args.isotropic > 0:
            raise CLIError("--isotropic needs an edge scale > 0")
        verts, faces = isotropic_remesh(m.verts, m.faces, args.isotropic)
    elif args.mask:
        verts, faces = mask_crop(m.verts, m.faces)
    else:
        verts = sample_points(m.verts, m.faces, args.points, args.seed)
    save_mesh(args.output, verts, faces)
    kind = "points" if faces is None else f"{len(faces)} triangles"
    print(f"wrote {args.output}: {len(verts)} vertices, {kind}")
    return 0
