"""A small glTF 2.0 writer for one triangle mesh with morph targets, a texture and animations
(and, optionally, more primitives of that mesh with vertex colours and the same morph targets).

Written by hand (numpy + json) so the layout is ours to check: one buffer, 4-byte aligned
buffer views, ``min`` / ``max`` on every POSITION accessor (morph targets included), unit
NORMALs, ``mesh.extras.targetNames`` (the names Blender gives the shape keys, three.js the
``morphTargetDictionary``). ``.glb``: one binary file; ``.gltf``: JSON plus ``<stem>.bin``
beside it. Both written atomically.
"""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import MiLegoError
from ..io import atomic_path

#: Output file types.
GLTF_SUFFIXES = (".glb", ".gltf")
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
FLOAT, UNSIGNED_SHORT, UNSIGNED_INT = 5126, 5123, 5125
GLB_MAGIC, GLB_JSON, GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942


class ExportError(MiLegoError):
    """An export that cannot be written as asked; the message says what to change."""


def check_output_path(path: str | os.PathLike) -> Path:
    """``path`` if it ends in .glb / .gltf, else :class:`ExportError`."""
    p = Path(path)
    if p.suffix.lower() not in GLTF_SUFFIXES:
        raise ExportError(f"{p}: the output must end in .glb (binary) or .gltf (JSON + .bin), "
                          f"not {p.suffix or 'no extension'!r}")
    if p.is_dir():
        raise ExportError(f"{p}: is a folder; give a file name ending in .glb or .gltf")
    return p


@dataclass
class Animation:
    """Morph-weight animation: ``times`` (K,) seconds, ``weights`` (K, T) for the T targets."""

    name: str
    times: np.ndarray
    weights: np.ndarray


@dataclass
class Primitive:
    """A further primitive of the mesh (e.g. eyes and teeth): ``positions`` float32 (V, 3),
    ``faces`` (F, 3), ``colors`` float (V, 3) linear RGB in [0, 1] (glTF's COLOR_0) or None,
    ``normals`` (V, 3) or None, ``targets`` float32 (T, V, 3): one per morph target of the mesh (glTF
    shares the weights between a mesh's primitives). Drawn double-sided, material ``name``."""

    positions: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    targets: np.ndarray | None = None
    name: str = "part"


@dataclass
class MeshExport:
    """What :func:`write_gltf` writes. Arrays: ``positions`` float32 (V, 3), ``faces`` (F, 3),
    ``normals`` (V, 3) or None, ``uv`` (V, 2) (OBJ convention, v up; flipped on write) or None,
    ``targets`` float32 (T, V, 3) displacements, ``target_names`` (T,); ``extra``: further
    :class:`Primitive` s of the same mesh."""

    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    uv: np.ndarray | None = None
    targets: np.ndarray | None = None
    target_names: Sequence[str] = ()
    albedo_png: bytes | None = None
    name: str = "face"
    animations: list[Animation] = field(default_factory=list)
    mesh_extras: dict[str, Any] = field(default_factory=dict)
    asset_extras: dict[str, Any] = field(default_factory=dict)
    base_color: tuple[float, float, float, float] = (0.8, 0.64, 0.55, 1.0)
    extra: list[Primitive] = field(default_factory=list)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, float32 (V, 3); (0, 0, 1) where undefined
    (:func:`mi_lego.mesh.vertex_normals_np`, ``degenerate="up"``, renormalised in float32)."""
    from ..mesh import vertex_normals_np

    n = vertex_normals_np(verts, faces, degenerate="up").astype(np.float32)
    return n / np.linalg.norm(n, axis=1, keepdims=True)  # renormalise in float32 (validator: |n| = 1 +- 5e-4)


class _Buffer:
    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, raw: bytes, target: int | None = None) -> int:
        self.data.extend(b"\0" * (-len(self.data) % 4))
        v = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(raw)}
        if target is not None:
            v["target"] = target
        self.data.extend(raw)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, a: np.ndarray, kind: str, target: int | None = None, minmax: bool = False) -> int:
        ctype = {np.dtype(np.float32): FLOAT, np.dtype(np.uint16): UNSIGNED_SHORT,
                 np.dtype(np.uint32): UNSIGNED_INT}[a.dtype]
        acc = {"bufferView": self.view(np.ascontiguousarray(a).tobytes(), target), "componentType": ctype,
               "count": int(a.shape[0]), "type": kind}
        if minmax:
            flat = a.reshape(a.shape[0], -1)
            conv = float if ctype == FLOAT else int
            acc["min"] = [conv(x) for x in flat.min(axis=0)]
            acc["max"] = [conv(x) for x in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def build_gltf(m: MeshExport) -> tuple[dict, bytes]:
    """The glTF JSON document and its binary buffer."""
    from .. import __version__

    V = len(m.positions)
    buf = _Buffer()
    pos = np.asarray(m.positions, dtype=np.float32)
    attrs = {"POSITION": buf.accessor(pos, "VEC3", ARRAY_BUFFER, minmax=True)}
    if m.normals is not None:
        attrs["NORMAL"] = buf.accessor(np.asarray(m.normals, dtype=np.float32), "VEC3", ARRAY_BUFFER)
    if m.uv is not None:
        uv = np.asarray(m.uv, dtype=np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # glTF: origin top-left
        attrs["TEXCOORD_0"] = buf.accessor(uv, "VEC2", ARRAY_BUFFER)
    idx_type = np.uint16 if V < 65535 else np.uint32
    faces = np.asarray(m.faces)
    prim: dict[str, Any] = {"attributes": attrs, "mode": 4, "material": 0,
                            "indices": buf.accessor(faces.reshape(-1).astype(idx_type), "SCALAR", ELEMENT_ARRAY_BUFFER,
                                                    minmax=False)}
    mesh: dict[str, Any] = {"name": m.name, "primitives": [prim]}
    T = 0 if m.targets is None else len(m.targets)
    if T:
        if len(m.target_names) != T:
            raise ExportError(f"{T} morph targets but {len(m.target_names)} names")
        prim["targets"] = [{"POSITION": buf.accessor(np.asarray(t, dtype=np.float32), "VEC3", ARRAY_BUFFER, minmax=True)}
                           for t in m.targets]
        mesh["weights"] = [0.0] * T
    extras = dict(m.mesh_extras)
    if T:
        extras["targetNames"] = list(m.target_names)
    if extras:
        mesh["extras"] = extras
    pbr: dict[str, Any] = {"metallicFactor": 0.0, "roughnessFactor": 0.6}
    doc: dict[str, Any] = {"asset": {"version": "2.0", "generator": f"mi-lego {__version__}"},
                           "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": m.name}],
                           "meshes": [mesh], "materials": [{"name": "skin", "pbrMetallicRoughness": pbr}]}
    if m.asset_extras:
        doc["asset"]["extras"] = m.asset_extras
    for k, part in enumerate(m.extra):
        doc["materials"].append({"name": part.name, "doubleSided": True,
                                 "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 0.5,
                                                          "baseColorFactor": [1.0, 1.0, 1.0, 1.0]}})
        pp = np.asarray(part.positions, dtype=np.float32)
        pa = {"POSITION": buf.accessor(pp, "VEC3", ARRAY_BUFFER, minmax=True)}
        if part.normals is not None:
            pa["NORMAL"] = buf.accessor(np.asarray(part.normals, dtype=np.float32), "VEC3", ARRAY_BUFFER)
        if part.colors is not None:
            pa["COLOR_0"] = buf.accessor(np.clip(np.asarray(part.colors, dtype=np.float32), 0, 1), "VEC3", ARRAY_BUFFER)
        pt = 0 if part.targets is None else len(part.targets)
        if pt != T:
            raise ExportError(f"primitive {part.name!r} has {pt} morph targets, the mesh {T}: glTF needs one "
                              "per target in every primitive")
        pf = np.asarray(part.faces)
        pr: dict[str, Any] = {"attributes": pa, "mode": 4, "material": k + 1, "indices": buf.accessor(
            pf.reshape(-1).astype(np.uint16 if len(pp) < 65535 else np.uint32), "SCALAR", ELEMENT_ARRAY_BUFFER)}
        if T:
            pr["targets"] = [{"POSITION": buf.accessor(np.asarray(t, dtype=np.float32), "VEC3", ARRAY_BUFFER,
                                                       minmax=True)} for t in part.targets]
        mesh["primitives"].append(pr)
    if m.albedo_png is not None:
        if m.uv is None:
            raise ExportError("an albedo texture needs UVs; this template has none (use --template head or narrow)")
        doc["images"] = [{"bufferView": buf.view(m.albedo_png), "mimeType": "image/png", "name": "albedo"}]
        doc["samplers"] = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]
        doc["textures"] = [{"sampler": 0, "source": 0}]
        pbr["baseColorTexture"] = {"index": 0, "texCoord": 0}
    else:
        pbr["baseColorFactor"] = [float(x) for x in m.base_color]
    anims = []
    for a in m.animations:
        times = np.asarray(a.times, dtype=np.float32)
        w = np.asarray(a.weights, dtype=np.float32)
        if w.shape != (len(times), T) or T == 0:
            raise ExportError(f"animation {a.name!r}: weights of shape {w.shape}, expected ({len(times)}, {T})")
        if len(times) < 1 or np.any(np.diff(times) <= 0):
            raise ExportError(f"animation {a.name!r}: key times must increase strictly")
        t_acc = buf.accessor(times, "SCALAR", minmax=True)
        w_acc = buf.accessor(w.reshape(-1), "SCALAR")
        anims.append({"name": a.name, "samplers": [{"input": t_acc, "output": w_acc, "interpolation": "LINEAR"}],
                      "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]})
    if anims:
        doc["animations"] = anims
    doc["bufferViews"], doc["accessors"] = buf.views, buf.accessors
    data = bytes(buf.data) + b"\0" * (-len(buf.data) % 4)
    doc["buffers"] = [{"byteLength": len(data)}]
    return doc, data


def glb_bytes(doc: dict, data: bytes) -> bytes:
    """Pack a document (its one buffer without ``uri``) and the buffer as GLB."""
    doc = json.loads(json.dumps(doc))
    doc["buffers"][0].pop("uri", None)
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    data = data + b"\0" * (-len(data) % 4)
    total = 12 + 8 + len(js) + 8 + len(data)
    return (struct.pack("<III", GLB_MAGIC, 2, total) + struct.pack("<II", len(js), GLB_JSON) + js
            + struct.pack("<II", len(data), GLB_BIN) + data)


def write_gltf(path: str | os.PathLike, m: MeshExport) -> list[Path]:
    """Write ``m`` to ``path`` (.glb or .gltf + .bin). Returns the files written."""
    path = check_output_path(path)
    doc, data = build_gltf(m)
    if path.suffix.lower() == ".glb":
        with atomic_path(path) as tmp:
            tmp.write_bytes(glb_bytes(doc, data))
        return [path]
    bin_path = path.with_suffix(".bin")
    doc["buffers"][0]["uri"] = bin_path.name
    with atomic_path(bin_path) as tmp:
        tmp.write_bytes(data)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=1))
    return [path, bin_path]


def read_gltf(path: str | os.PathLike) -> tuple[dict, bytes]:
    """``(document, buffer 0)`` of a .glb or a .gltf whose buffer is a file beside it or a data URI."""
    import base64

    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    raw = path.read_bytes()
    try:
        if raw[:4] == b"glTF":
            magic, _ver, _total = struct.unpack_from("<III", raw, 0)
            jlen, _ = struct.unpack_from("<II", raw, 12)
            doc = json.loads(raw[20:20 + jlen])
            off = 20 + jlen
            data = b""
            if off + 8 <= len(raw):
                blen, kind = struct.unpack_from("<II", raw, off)
                data = raw[off + 8:off + 8 + blen] if kind == GLB_BIN else b""
            return doc, data
        doc = json.loads(raw)
        uri = (doc.get("buffers") or [{}])[0].get("uri")
        if uri is None:
            return doc, b""
        if uri.startswith("data:"):
            return doc, base64.b64decode(uri.split(",", 1)[1])
        return doc, (path.parent / uri).read_bytes()
    except (ValueError, KeyError, IndexError, OSError, struct.error) as e:
        raise ExportError(f"{path}: not a readable glTF file ({type(e).__name__}: {e})") from None


def to_glb(path: str | os.PathLike) -> bytes:
    """A .glb or .gltf file as GLB bytes (for embedding in the viewer)."""
    p = Path(path)
    if p.suffix.lower() == ".glb":
        return p.read_bytes()
    doc, data = read_gltf(p)
    return glb_bytes(doc, data)


def accessor_array(doc: dict, data: bytes, index: int) -> np.ndarray:
    """An accessor of our own files (tightly packed, not sparse) as a numpy array."""
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dt = {FLOAT: np.float32, UNSIGNED_SHORT: np.uint16, UNSIGNED_INT: np.uint32, 5121: np.uint8}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    a = np.frombuffer(data, dtype=dt, count=acc["count"] * width, offset=start)
    return a.reshape(acc["count"], width) if width > 1 else a
