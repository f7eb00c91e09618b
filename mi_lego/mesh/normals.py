"""Normals of meshes and point clouds in numpy (the batched, differentiable torch versions are
:func:`mi_lego.mesh.ops.face_normals` / :func:`mi_lego.mesh.ops.vertex_normals`).

- :func:`vertex_normals_np`: area-weighted vertex normals of a mesh (what to do where they
  vanish is an explicit choice), or oriented PCA normals of a point cloud;
- :func:`pca_normals`: unoriented normals of point neighbourhoods (least-variance direction);
- :func:`knn`: the neighbourhoods.

Shapes: points / vertices float (N, 3), faces int (F, 3), normals float64 (N, 3), unit length.
"""

from __future__ import annotations

import numpy as np

#: Neighbours of a point-cloud normal (DiffusionNet's ``n_neighbors_cloud``).
N_NEIGHBORS = 30
#: What :func:`vertex_normals_np` does where a mesh vertex's summed face normals vanish.
DEGENERATE = ("pca", "up")


def knn(points: np.ndarray, k: int, query: np.ndarray | None = None) -> np.ndarray:
    """Indices int64 (N, k') of the nearest ``points`` (M, 3) (scipy KD tree).

    ``query`` (N, 3) given: its ``k' = min(k, M)`` nearest points (a query point that is one
    of ``points`` finds itself first). ``query`` None: each point's ``k' = min(k, M - 1)``
    nearest *other* points."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    if query is not None:
        return tree.query(query, k=min(k, len(points)))[1]
    k = min(k, len(points) - 1)
    return tree.query(points, k=k + 1)[1][:, 1:]


def pca_normals(points: np.ndarray, neighbours: np.ndarray, solver: str = "eigh") -> np.ndarray:
    """Unoriented unit normals float64 (N, 3): the least-variance direction of each row of
    ``neighbours`` (N, k) (indices into ``points`` (M, 3), e.g. from :func:`knn`).

    ``solver``: ``"eigh"`` (eigenvector of the neighbourhood covariance; DiffusionNet's
    operators) or ``"svd"`` (last right singular vector of the centred neighbourhood; the
    optimisation fit). Both give the same direction up to sign and rounding; each call site
    keeps the one its numbers were measured with."""
    nb = points[neighbours] - points[neighbours].mean(1, keepdims=True)
    if solver == "svd":
        return np.linalg.svd(nb, full_matrices=False)[2][:, -1]
    if solver != "eigh":
        raise ValueError(f"solver must be 'eigh' or 'svd', got {solver!r}")
    return np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]


def vertex_normals_np(verts, faces=None, degenerate: str = "pca", k: int = N_NEIGHBORS) -> np.ndarray:
    """Unit vertex normals float64 (V, 3) of a mesh (``faces`` int (F, 3)) or a point cloud (None).

    Meshes: the sum of the incident faces' unnormalised normals (area weighting, orientation
    from the winding). Where that sum vanishes, ``degenerate`` decides: ``"pca"`` -> PCA over
    the vertex's ``k`` nearest vertices (below ``1e-12`` of the largest sum; DiffusionNet's
    inputs), ``"up"`` -> (0, 0, 1) (at or below a length of ``1e-20``; glTF export).
    Point clouds: PCA normals of ``k`` neighbours oriented away from the cloud's centroid (a
    head / face is star-shaped enough around its centre; the normalised frame puts it at the
    origin).
    """
    if degenerate not in DEGENERATE:
        raise ValueError(f"degenerate must be one of {DEGENERATE}, got {degenerate!r}")
    v = np.asarray(verts, np.float64)
    if faces is None:
        n = pca_normals(v, knn(v, k))
        outward = v - v.mean(0)
        n *= np.where((n * outward).sum(1) < 0, -1.0, 1.0)[:, None]
        return n / np.linalg.norm(n, axis=1, keepdims=True)
    f = np.asarray(faces, np.int64)
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for c in range(3):
        np.add.at(n, f[:, c], fn)
    if degenerate == "up":
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return np.where(ln > 1e-20, n / np.maximum(ln, 1e-30), np.array([0.0, 0.0, 1.0]))
    norm = np.linalg.norm(n, axis=1)
    bad = norm < 1e-12 * max(norm.max(), 1e-30)
    if bad.any():
        n[bad] = pca_normals(v, knn(v, k)[bad])
        norm = np.linalg.norm(n, axis=1)
    return n / norm[:, None]
