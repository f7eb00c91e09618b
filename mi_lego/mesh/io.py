"""Mesh files in and out, with one clear :class:`MeshError` for every bad input.

OBJ is read by our own parser (:func:`mi_lego.face.convert.read_obj`): trimesh splits
vertices at UV seams even with ``process=False`` (the ICT head's 26,719 vertices come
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
    from ..face.convert import fan_triangulate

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
            from ..face.convert import read_obj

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


def save_mesh(path: str | os.PathLike, verts, faces=None) -> Path:
    """Write ``verts`` (V, 3) and ``faces`` (F, 3) (or a point cloud) atomically.

    OBJ is written by hand (``%.7g``, no reordering, no normals); other formats by trimesh.
    Accepts numpy arrays or torch tensors.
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
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".obj":
            with open(tmp, "w") as f:
                f.write("# written by mi-lego\n")
                np.savetxt(f, verts, fmt="v %.7g %.7g %.7g")
                if faces is not None:
                    np.savetxt(f, faces + 1, fmt="f %d %d %d")
        else:
            import trimesh

            geom = (trimesh.PointCloud(verts) if faces is None
                    else trimesh.Trimesh(verts, faces, process=False))
            geom.export(str(tmp), file_type=path.suffix.lower().lstrip("."))
    return path


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)
