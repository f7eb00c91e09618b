"""The remeshing variants of LeGO's evaluation, and shape-distance checks (numpy).

- Loop subdivision (trimesh), 1 or 2 levels: the original vertices keep their indices
  (Loop moves them; new edge vertices are appended).
- Quadric simplification (fast-simplification, Fast-Quadric-Mesh-Simplification) to a
  *vertex* ratio.
- A face-only "mask" crop.
- Isotropic remeshing (gpytoolbox's ``remesh_botsch``, Botsch & Kobbelt 2004): a new
  topology with near-uniform edges that shares no vertex with the input.
- A surface point cloud.
"""

from __future__ import annotations

import numpy as np

from .io import MeshError, validate_mesh
from .sampling import sample_points

REMESH_KINDS = ("loop1", "loop2", "simplify", "isotropic", "mask", "points")


def loop_subdivide(verts: np.ndarray, faces: np.ndarray, levels: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Loop subdivision, ``levels`` times: float32 (V', 3), int64 (4^levels F, 3)."""
    import trimesh.remesh

    validate_mesh(verts, faces)
    v, f = trimesh.remesh.subdivide_loop(np.asarray(verts, np.float64), np.asarray(faces), iterations=int(levels))
    return v.astype(np.float32), f.astype(np.int64)


def simplify(verts: np.ndarray, faces: np.ndarray, ratio: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Quadric-error simplification to about ``ratio`` of the vertices.

    fast-simplification targets a triangle count; for a manifold mesh V ~ F / 2, so asking
    for ``ratio * F`` triangles gives about ``ratio * V`` vertices (the result is
    compacted: no unreferenced vertices).
    """
    import fast_simplification

    if not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    validate_mesh(verts, faces)
    v, f = fast_simplification.simplify(np.asarray(verts, np.float32), np.asarray(faces, np.int32),
                                        target_reduction=1.0 - ratio)
    used = np.unique(f)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used].astype(np.float32), remap[f].astype(np.int64)


def isotropic_remesh(verts: np.ndarray, faces: np.ndarray, edge_scale: float = 1.3, iterations: int = 10
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remesh to edges of ``edge_scale`` x the input's mean edge length.

    Split / collapse / flip / tangential-relaxation iterations (gpytoolbox ``remesh_botsch``),
    boundaries kept. Deterministic. Returns float32 (V', 3), int64 (F', 3); at the default
    the head (11,248 vertices) becomes about 7,900.
    """
    import gpytoolbox

    validate_mesh(verts, faces)
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int32)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    h = float(edge_scale * np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1).mean())
    V, F = gpytoolbox.remesh_botsch(v, f, int(iterations), h, True)
    return np.asarray(V, np.float32), np.asarray(F, np.int64)


def mask_crop(verts: np.ndarray, faces: np.ndarray, depth: float = 0.55, keep_largest: bool = True
              ) -> tuple[np.ndarray, np.ndarray]:
    """The face-only "mask": triangles in front of a plane, in the normalised frame.

    Keeps faces whose three vertices have ``z >= z_max - depth * (z_max - z_min)`` (the face
    looks toward +z), then the largest connected piece. ``verts`` in any units; the cut is
    relative to the mesh's own extent. Returns compacted (verts, faces).
    """
    import trimesh

    validate_mesh(verts, faces)
    v = np.asarray(verts, np.float64)
    z = v[:, 2]
    cut = z.max() - depth * (z.max() - z.min())
    f = np.asarray(faces)[(z[np.asarray(faces)] >= cut).all(axis=1)]
    if len(f) == 0:
        raise MeshError("mask_crop: no face lies in front of the cut plane")
    m = trimesh.Trimesh(v, f, process=False)
    if keep_largest:
        parts = m.split(only_watertight=False)
        if len(parts):
            m = max(parts, key=lambda p: p.area)
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def remesh(verts: np.ndarray, faces: np.ndarray, kind: str, **kw) -> tuple[np.ndarray, np.ndarray | None]:
    """Dispatch by name: ``loop1``, ``loop2``, ``simplify`` (ratio=0.25), ``isotropic``
    (edge_scale=1.3), ``mask``, ``points`` (n=5000)."""
    if kind == "loop1":
        return loop_subdivide(verts, faces, 1)
    if kind == "loop2":
        return loop_subdivide(verts, faces, 2)
    if kind == "simplify":
        return simplify(verts, faces, kw.get("ratio", 0.25))
    if kind == "isotropic":
        return isotropic_remesh(verts, faces, kw.get("edge_scale", 1.3))
    if kind == "mask":
        return mask_crop(verts, faces)
    if kind == "points":
        return sample_points(verts, faces, kw.get("n", 5000), kw.get("seed", 0)), None
    raise ValueError(f"unknown remesh kind {kind!r}; choose one of {REMESH_KINDS}")


def _dense_points(verts, faces, n: int, seed: int) -> np.ndarray:
    if faces is None:
        return np.asarray(verts, np.float64)
    return np.concatenate([sample_points(verts, faces, n, seed).astype(np.float64), np.asarray(verts, np.float64)])


def hausdorff(a_verts, a_faces, b_verts, b_faces, n: int = 200_000, seed: int = 0) -> float:
    """Symmetric Hausdorff distance between two surfaces (or point clouds), in their units.

    Each surface is represented by its vertices plus ``n`` area-uniform samples, and
    distances are point-to-nearest-point (scipy cKDTree); the sampling spacing bounds the
    over-estimate (about ``sqrt(area / n)``).
    """
    from scipy.spatial import cKDTree

    pa, pb = _dense_points(a_verts, a_faces, n, seed), _dense_points(b_verts, b_faces, n, seed + 1)
    d_ab = cKDTree(pb).query(pa, workers=-1)[0].max()
    d_ba = cKDTree(pa).query(pb, workers=-1)[0].max()
    return float(max(d_ab, d_ba))


def bbox_diagonal(verts) -> float:
    v = np.asarray(verts, np.float64)
    return float(np.linalg.norm(v.max(0) - v.min(0)))


def normalize_to_frame(verts: np.ndarray, target_diag: float | None = None
                       ) -> tuple[np.ndarray, tuple[np.ndarray, float]]:
    """Bring a mesh from elsewhere into the normalised frame by its bounding box.

    Centres the bounding box at the origin and scales so its half-diagonal is 1 (the
    neutral ICT head's own normalisation; pass ``target_diag`` to match another diagonal).
    Orientation is assumed to be y up, face toward +z already. Returns the new verts and
    ``(center, scale)`` for :func:`denormalize`.
    """
    v = np.asarray(verts, np.float64)
    center = (v.max(0) + v.min(0)) / 2
    half_diag = bbox_diagonal(v) / 2
    if half_diag <= 0:
        raise MeshError("normalize_to_frame: the mesh has zero extent")
    scale = half_diag / (1.0 if target_diag is None else target_diag / 2)
    return ((v - center) / scale).astype(np.float32), (center, float(scale))


def denormalize(verts: np.ndarray, frame: tuple[np.ndarray, float]) -> np.ndarray:
    """Inverse of :func:`normalize_to_frame`."""
    center, scale = frame
    return (np.asarray(verts, np.float64) * scale + center).astype(np.float32)
