"""``mi-lego data {info,convert,fetch}``."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("data", help="the ICT-FaceKit data: info, convert, fetch")
    dsub = p.add_subparsers(dest="data_command", metavar="<data command>", required=True)

    q = dsub.add_parser("info", help="print the face model's facts (counts per region, data path, licence)")
    q.add_argument("--data", help="data folder (default: MI_LEGO_DATA, config, cache)")
    q.add_argument("--verify", action="store_true",
                   help="check every file against the folder's SHA256SUMS.txt first (exit 2 on a mismatch)")
    q.set_defaults(func=info)

    q = dsub.add_parser("convert", help="convert an upstream FaceXModel/ folder into the compact npz form")
    q.add_argument("src", help="ICT-FaceKit FaceXModel/ folder (OBJs + vertex_indices.json)")
    q.add_argument("out", help="output folder (point MI_LEGO_DATA at it)")
    q.add_argument("--partial", action="store_true", help="convert whatever morph targets are present")
    q.set_defaults(func=convert)

    q = dsub.add_parser("fetch", help="download ICT-FaceKit (needs internet) into the user cache and convert it")
    q.add_argument("--dest", help="output folder (default: the user cache)")
    q.add_argument("--from", dest="source", help="convert this local FaceXModel folder / repository instead")
    q.add_argument("--if-missing", action="store_true",
                   help="do nothing when a data folder is already configured and holds the model")
    q.set_defaults(func=fetch)


def info(args) -> int:
    from ..face import REGIONS, FaceModel, data_dir

    folder = data_dir(args.data)
    print(f"data folder: {folder}")
    if args.verify:
        _verify(folder)
    for region in REGIONS:
        m = FaceModel(region, folder)
        print(f"  region {region:7s}: {m.n_verts:6d} vertices, {m.faces.shape[0]:6d} triangles "
              f"(from {m.data_path.name})")
    print(f"identity coefficients: {m.n_identity} (PCA modes), expression coefficients: {m.n_expression}")
    print(f"expressions: {', '.join(m.expression_names)}")
    print(f"landmarks: {len(m.landmarks)} (Multi-PIE 68); vertex groups: "
          + ", ".join(f"{k} ({len(v)})" for k, v in m.vertex_groups.items()))
    lic = folder / "LICENSE"
    head = lic.read_text().strip().splitlines()[0] if lic.is_file() else "LICENSE file missing"
    print(f"licence: ICT-FaceKit, {head} (see {lic})")
    return 0


def _verify(folder) -> None:
    from ..face.data import REFETCH, SUMS_FILE, DataNotFoundError, verify

    status = verify(folder)
    if not status:
        raise DataNotFoundError(f"{folder / SUMS_FILE}: missing or empty, nothing to verify")
    bad = {k: v for k, v in status.items() if v != "ok"}
    print(f"{SUMS_FILE}: {len(status) - len(bad)} of {len(status)} files ok")
    if bad:
        raise DataNotFoundError(", ".join(f"{folder / k} {v}" for k, v in bad.items())
                                + f" ({SUMS_FILE}); {REFETCH}")


def convert(args) -> int:
    from ..face import convert_facexmodel

    for region, path in convert_facexmodel(args.src, args.out, partial=args.partial).items():
        print(f"wrote {region}: {path}")
    print(f"set MI_LEGO_DATA={args.out} to use it")
    return 0


def fetch(args) -> int:
    from ..face import DataNotFoundError, data_dir
    from ..face import fetch as _fetch

    if args.if_missing:
        try:
            print(f"ICT-FaceKit data present: {data_dir()}")
            return 0
        except DataNotFoundError:
            pass
    dest = _fetch(args.dest, source_dir=args.source)
    print(f"ICT-FaceKit converted into {dest}")
    return 0
