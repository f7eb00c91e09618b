"""ICT-FaceKit's texture coordinates for the head / narrow templates.

The converted npz (``mi-lego data convert``) keeps positions only; the UVs are read at export
time from ICT-FaceKit's ``generic_neutral_mesh.obj`` in the data folder (never shipped with the
package). The head (11,248) and narrow (6,706) regions are vertex prefixes of the full model and
their triangles are the full model's fan-triangulated polygons whose corners all lie in the
region, in file order -- the same rule :class:`mi_lego.face.FaceModel` uses -- so the triangles
read here are checked against ``FaceModel.faces``.

UVs live on face corners (28,911 ``vt`` for 26,719 vertices): a vertex on a UV seam has several.
:func:`split_seams` gives the glTF layout: vertex i < V is template vertex i (with the UV of its
first corner), then one extra vertex per further (vertex, uv) pair, appended in order of first use.
The head's UVs span two UDIM tiles (u in [0, 1]: the face, u in [1, 2]: the back of the head).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MiLegoError

#: ICT-FaceKit's neutral OBJ (with ``vt`` and ``f v/vt``), in the data folder.
UV_MESH = "generic_neutral_mesh.obj"


class UVError(MiLegoError):
    """UVs that cannot be read for a template."""


@dataclass
class SeamSplit:
    """A mesh with per-vertex UVs: ``uv`` float32 (V', 2) (OBJ convention, v up),
    ``faces`` int64 (F, 3) into the V' vertices, ``source`` int64 (V',): the template vertex
    each one copies (``source[:V] == arange(V)``)."""

    uv: np.ndarray
    faces: np.ndarray
    source: np.ndarray

    @property
    def n_extra(self) -> int:
        return len(self.source) - int(np.sum(self.source == np.arange(len(self.source))))


def read_obj_uv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(vt float64 (T, 2), faces int64 (F, 3), face_uv int64 (F, 3))`` of an OBJ
    (:func:`mi_lego.mesh.read_obj_file`), fan-triangulated like :func:`mi_lego.mesh.fan_triangulate`.
    Raises :class:`UVError` without UVs."""
    from ..mesh.io import fan_triangulate, read_obj_file

    try:
        obj = read_obj_file(path)
    except (OSError, ValueError, IndexError, UnicodeDecodeError) as e:
        raise UVError(f"{path}: cannot read UVs ({type(e).__name__}: {e})") from None
    if any(-1 in c for c in obj.polygon_uvs):
        raise UVError(f"{path}: a face without texture indices (f v/vt ...); no UVs to export")
    if not len(obj.uvs):
        raise UVError(f"{path}: no texture coordinates (vt)")
    return obj.uvs, fan_triangulate(obj.polygons), fan_triangulate(obj.polygon_uvs)


def split_seams(faces: np.ndarray, face_uv: np.ndarray, vt: np.ndarray, n_verts: int) -> SeamSplit:
    """Per-corner UVs -> per-vertex UVs, duplicating seam vertices (see the module docstring)."""
    faces = np.asarray(faces, dtype=np.int64)
    corners = np.stack([faces.ravel(), np.asarray(face_uv, dtype=np.int64).ravel()], 1)
    first_uv = np.full(n_verts, -1, dtype=np.int64)
    key_to_new: dict[tuple[int, int], int] = {}
    source = list(range(n_verts))
    uv_idx: list[int] = [0] * n_verts
    out = np.empty(len(corners), dtype=np.int64)
    for c, (v, t) in enumerate(corners.tolist()):
        if first_uv[v] < 0:
            first_uv[v] = t
            uv_idx[v] = t
            key_to_new[(v, t)] = v
        k = key_to_new.get((v, t))
        if k is None:
            k = len(source)
            key_to_new[(v, t)] = k
            source.append(v)
            uv_idx.append(t)
        out[c] = k
    unused = np.nonzero(first_uv < 0)[0]
    if len(unused):
        raise UVError(f"{len(unused)} template vertices lie on no triangle (first: {int(unused[0])}); no UVs for them")
    return SeamSplit(vt[np.asarray(uv_idx)].astype(np.float32), out.reshape(-1, 3), np.asarray(source, dtype=np.int64))


def ict_uvs(faces: np.ndarray, n_verts: int, data_dir: str | os.PathLike | None = None) -> SeamSplit:
    """UVs of a head / narrow template (``faces`` = ``FaceModel(region).faces``) from the data
    folder's ``generic_neutral_mesh.obj``. Raises :class:`UVError` when the OBJ is missing or
    its triangles are not the template's."""
    from ..face import data_dir as _data_dir

    path = Path(_data_dir(data_dir)) / UV_MESH
    if not path.is_file():
        raise UVError(f"{path}: not found (ICT-FaceKit's neutral OBJ holds the UVs); copy it from "
                      "ICT-FaceKit's FaceXModel folder, or export with --no-uv")
    vt, tris, ttris = read_obj_uv(path)
    keep = (tris < n_verts).all(axis=1)
    faces = np.asarray(faces, dtype=np.int64)
    if keep.sum() != len(faces) or not np.array_equal(tris[keep], faces):
        raise UVError(f"{path}: its triangles do not match the template's ({int(keep.sum())} vs {len(faces)} "
                      "in the region); export with --no-uv")
    return split_seams(tris[keep], ttris[keep], vt, n_verts)
