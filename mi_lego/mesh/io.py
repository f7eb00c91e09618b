"""Mesh files in and out, with one clear :class:`MeshError` for every bad input.

OBJ is read and written by our own code (:func:`read_obj_file`, :func:`write_obj`): trimesh
splits vertices at UV seams even with ``process=False`` (the ICT head's 26,719 vertices come
back as 28,911), which would break vertex correspondence. PLY, OFF, STL and the rest go
through trimesh with ``process=False`` (vertex order kept).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MiLegoError
from ..io import atomic_path

#: Largest coordinate magnitude accepted (beyond it squared distances overflow float32 work arrays).
MAX_COORD = 1e9
#: File types :func:`save_mesh` writes.
MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")
#: A face whose area is below this fraction of the squared bounding-box diagonal is degenerate.
ZERO_AREA_REL = 1e-14


class MeshError(MiLegoError, ValueError):
    """A mesh file or array that cannot be used; the message names the file and the problem."""


# -- OBJ ---------------------------------------------------------------------------------------
@dataclass
class ObjFile:
    """The geometry of an OBJ file, in file order.

    ``verts`` float64 (V, 3) (file units); ``polygons``: 0-based vertex index lists;
    ``uvs`` float64 (T, 2) (``vt``) and ``normals`` float64 (N, 3) (``vn``), empty when absent;
    ``polygon_uvs`` / ``polygon_normals``: per-corner 0-based ``vt`` / ``vn`` indices of every
    polygon, -1 where a corner has none.
    """

    verts: np.ndarray
    polygons: list[list[int]]
    uvs: np.ndarray
    normals: np.ndarray
    polygon_uvs: list[list[int]]
    polygon_normals: list[list[int]]


def _obj_index(tok: str, n: int, lineno: int, what: str) -> int:
    """A 1-based (or negative, relative) OBJ index -> 0-based; ``n`` items read so far."""
    i = int(tok)
    if i == 0:
        raise ValueError(f"line {lineno}: {what} index 0; OBJ {what} indices start at 1")
    return i - 1 if i > 0 else n + i


def read_obj_file(path: str | os.PathLike) -> ObjFile:
    """Parse an OBJ file without any reordering: ``v``, ``vt``, ``vn`` and ``f`` records.

    Tokens may be separated by any whitespace (spaces or tabs). Face corners are ``v``,
    ``v/vt``, ``v//vn`` or ``v/vt/vn``; negative indices count back from the records read so
    far. Raises ``ValueError`` (index 0) or ``OSError`` / ``UnicodeDecodeError``.
    """
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    normals: list[list[float]] = []
    polys: list[list[int]] = []
    puv: list[list[int]] = []
    pn: list[list[int]] = []
    with open(path, "r") as f:
        for lineno, line in enumerate(f, 1):
            tok = line.split()
            if not tok:
                continue
            key = tok[0]
            if key == "v":
                verts.append([float(x) for x in tok[1:4]])
            elif key == "vt":
                uvs.append([float(x) for x in tok[1:3]])
            elif key == "vn":
                normals.append([float(x) for x in tok[1:4]])
            elif key == "f":
                corners = [c.split("/") for c in tok[1:]]
                polys.append([_obj_index(c[0], len(verts), lineno, "vertex") for c in corners])
                puv.append([_obj_index(c[1], len(uvs), lineno, "texture") if len(c) > 1 and c[1] else -1
                            for c in corners])
                pn.append([_obj_index(c[2], len(normals), lineno, "normal") if len(c) > 2 and c[2] else -1
                           for c in corners])
    return ObjFile(np.asarray(verts, dtype=np.float64).reshape(-1, 3), polys,
                   np.asarray(uvs, dtype=np.float64).reshape(-1, 2), np.asarray(normals, dtype=np.float64).reshape(-1, 3),
                   puv, pn)


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, list[list[int]]]:
    """Vertex positions and polygons of an OBJ file, without any reordering.

    Returns ``verts: float64 (V, 3)`` (OBJ units) and ``polygons``: a list of 0-based
    vertex index lists (texture / normal indices dropped; :func:`read_obj_file` keeps them).
    """
    obj = read_obj_file(path)
    return obj.verts, obj.polygons


def fan_triangulate(polys: list[list[int]]) -> np.ndarray:
    """Triangles ``(p0, pk, pk+1)`` of every polygon: int64 (F, 3)."""
    tris = [(p[0], p[k], p[k + 1]) for p in polys for k in range(1, len(p) - 1)]
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def write_obj(path: str | os.PathLike, verts, faces=None, *, uvs=None, face_uvs=None, normals=None,
              fmt: str = "%.7g", header: str = "# written by mi-lego", preamble: tuple[str, ...] = ()) -> Path:
    """Write an OBJ file atomically, vertices in the given order.

    Args:
        verts: float (V, 3); faces: int (F, 3) 0-based, or None (a point cloud).
        uvs: float (T, 2) texture coordinates (``vt``), or None. Per vertex (T = V) unless
            ``face_uvs`` int (F, 3) gives each corner's 0-based ``vt`` index.
        normals: float (V, 3) per-vertex normals (``vn``, corner ``v//n`` / ``v/t/n``), or None.
        fmt: printf format of every coordinate (default ``%.7g``).
        header: first line; ``preamble``: lines after it (``mtllib``, ``usemtl``).
    """
    verts = _np(verts).astype(np.float64)
    lines = [header, *preamble] if header else list(preamble)
    uvs = None if uvs is None else _np(uvs).astype(np.float64).reshape(-1, 2)
    normals = None if normals is None else _np(normals).astype(np.float64).reshape(-1, 3)
    if normals is not None and len(normals) != len(verts):
        raise MeshError(f"{path}: {len(normals)} normals for {len(verts)} vertices")
    if uvs is not None and face_uvs is None and len(uvs) != len(verts):
        raise MeshError(f"{path}: {len(uvs)} texture coordinates for {len(verts)} vertices (pass face_uvs)")
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            if lines:
                f.write("\n".join(lines) + "\n")
            np.savetxt(f, verts, fmt=f"v {fmt} {fmt} {fmt}")
            if uvs is not None:
                np.savetxt(f, uvs, fmt=f"vt {fmt} {fmt}")
            if normals is not None:
                np.savetxt(f, normals, fmt=f"vn {fmt} {fmt} {fmt}")
            if faces is not None:
                fv = _np(faces).astype(np.int64).reshape(-1, 3) + 1
                if uvs is None and normals is None:
                    np.savetxt(f, fv, fmt="f %d %d %d")
                else:
                    ft = fv if face_uvs is None else _np(face_uvs).astype(np.int64).reshape(-1, 3) + 1
                    cols = [fv] + ([ft] if uvs is not None else []) + ([fv] if normals is not None else [])
                    corner = "%d/%d" if normals is None else ("%d/%d/%d" if uvs is not None else "%d//%d")
                    rows = np.stack(cols, axis=2).reshape(len(fv), -1)
                    np.savetxt(f, rows, fmt="f " + " ".join([corner] * 3))
    return Path(path)


@dataclass
class Mesh:
    """A triangle mesh or a point cloud.

    ``verts``: float32 (V, 3), file units; ``faces``: int64 (F, 3) or None for a point cloud;
    ``notes``: repairs applied on load (e.g. triangulated quads).
    """

    verts: np.ndarray
    faces: np.ndarray | None
    path: str = "<array>"
    notes: list[str] = field(default_factory=list)

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None

    def __repr__(self) -> str:
        kind = "points" if self.is_point_cloud else f"faces={len(self.faces)}"
        return f"Mesh({self.path!r}, verts={len(self.verts)}, {kind})"


def validate_mesh(verts, faces, name: str = "<array>", allow_degenerate: bool = False) -> None:
    """Raise :class:`MeshError` if ``verts`` (V, 3) / ``faces`` (F, 3) cannot be used.

    Checks: at least one vertex, shape (V, 3), finite coordinates within +-MAX_COORD, integer faces of three
    in-range distinct indices, no zero-area triangles (unless ``allow_degenerate``).
    """
    verts = np.asarray(verts)
    if verts.ndim != 2 or verts.shape[-1] != 3:
        raise MeshError(f"{name}: vertices must have shape (V, 3), got {verts.shape}")
    if verts.shape[0] == 0:
        raise MeshError(f"{name}: the mesh is empty (no vertices)")
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise MeshError(f"{name}: {int(bad.sum())} vertices have NaN or inf coordinates "
                        f"(first: vertex {int(np.argmax(bad))}); fix or drop them before use")
    big = np.abs(verts).max(axis=1) > MAX_COORD
    if big.any():
        raise MeshError(f"{name}: {int(big.sum())} vertices have coordinates beyond {MAX_COORD:g} in magnitude "
                        f"(first: vertex {int(np.argmax(big))}); rescale the mesh")
    if faces is None:
        return
    faces = np.asarray(faces)
    if faces.size == 0:
        raise MeshError(f"{name}: the mesh has vertices but no faces; load it as a point cloud instead")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{name}: faces must be triangles (F, 3), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise MeshError(f"{name}: face indices must be integers, got {faces.dtype}")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= verts.shape[0]:
        raise MeshError(f"{name}: face indices out of range [{lo}, {hi}] for {verts.shape[0]} vertices")
    v = verts.astype(np.float64)
    if not allow_degenerate:
        diag2 = float(np.sum((v.max(0) - v.min(0)) ** 2)) or 1.0
        area2 = np.sum(np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]]) ** 2, axis=1)
        zero = area2 <= (2 * ZERO_AREA_REL * diag2) ** 2
        if zero.any():
            raise MeshError(f"{name}: {int(zero.sum())} zero-area faces (first: face {int(np.argmax(zero))}); "
                            "remove them (e.g. trimesh's update_faces(nondegenerate_faces())) or pass "
                            "allow_degenerate=True / --allow-degenerate")


def _triangulate(polys: list[list[int]], notes: list[str]) -> np.ndarray:
    n_poly = sum(len(p) > 3 for p in polys)
    if any(len(p) < 3 for p in polys):
        raise MeshError("a face has fewer than 3 vertices")
    if n_poly:
        notes.append(f"fan-triangulated {n_poly} polygons with more than 3 vertices")
    return fan_triangulate(polys)


def load_mesh(path: str | os.PathLike, allow_degenerate: bool = False) -> Mesh:
    """Load an OBJ / PLY / OFF / STL file, keeping the vertex order.

    Polygons are fan-triangulated (noted in ``Mesh.notes``); a file with vertices and no
    faces is a point cloud (``faces=None``). Returns float32 verts in file units.
    Raises :class:`MeshError` (file unreadable, empty, NaN/inf, bad indices, zero-area faces).
    """
    path = Path(path)
    name = str(path)
    if not path.is_file():
        raise MeshError(f"{name}: no such file")
    notes: list[str] = []
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            verts, polys = read_obj(path)
            faces = _triangulate(polys, notes) if polys else None
        else:
            verts, faces = _load_trimesh(path, notes)
    except MeshError as e:
        raise MeshError(f"{name}: {e}") from None
    except (OSError, ValueError, IndexError, KeyError, UnicodeDecodeError) as e:
        raise MeshError(f"{name}: cannot be read as a mesh ({type(e).__name__}: {e})") from None
    validate_mesh(verts, faces, name, allow_degenerate=allow_degenerate)
    return Mesh(np.asarray(verts, dtype=np.float32), None if faces is None else np.asarray(faces, np.int64),
                name, notes)


def _load_trimesh(path: Path, notes: list[str]):
    import trimesh

    try:
        geom = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as e:  # trimesh raises a zoo of types for broken files
        raise MeshError(f"cannot be read as a mesh ({type(e).__name__}: {e})") from None
    if isinstance(geom, trimesh.Scene):
        geoms = list(geom.geometry.values())
        if len(geoms) != 1:
            raise MeshError(f"holds {len(geoms)} geometries; export one mesh per file")
        geom = geoms[0]
    if isinstance(geom, trimesh.PointCloud):
        return np.asarray(geom.vertices), None
    if not isinstance(geom, trimesh.Trimesh):
        raise MeshError(f"is a {type(geom).__name__}, not a triangle mesh or point cloud")
    faces = np.asarray(geom.faces)
    return np.asarray(geom.vertices), (faces if len(faces) else None)


def save_mesh(path: str | os.PathLike, verts, faces=None, uvs=None, normals=None) -> Path:
    """Write ``verts`` (V, 3) and ``faces`` (F, 3) (or a point cloud) atomically.

    OBJ is written by :func:`write_obj` (``%.7g``, no reordering; per-vertex ``uvs`` float
    (V, 2) and ``normals`` float (V, 3) when given); other formats by trimesh (``uvs`` and
    ``normals`` are OBJ only). Accepts numpy arrays or torch tensors.
    """
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"{path}: cannot write {path.suffix or 'files without a suffix'}; "
                        f"use one of {', '.join(MESH_SUFFIXES)}")
    if path.is_dir():
        raise MeshError(f"{path}: is a folder; give a mesh file name")
    verts = _np(verts).astype(np.float64)
    faces = None if faces is None else _np(faces).astype(np.int64)
    validate_mesh(verts, faces, str(path), allow_degenerate=True)
    if path.suffix.lower() == ".obj":
        return write_obj(path, verts, faces, uvs=uvs, normals=normals)
    if uvs is not None or normals is not None:
        raise MeshError(f"{path}: texture coordinates and normals are written to .obj files only")
    import trimesh

    geom = trimesh.PointCloud(verts) if faces is None else trimesh.Trimesh(verts, faces, process=False)
    with atomic_path(path) as tmp:
        geom.export(str(tmp), file_type=path.suffix.lower().lstrip("."))
    return path


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)
