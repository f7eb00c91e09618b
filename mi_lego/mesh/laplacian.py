"""Laplacians of a mesh or point cloud: the one place that builds them.

:func:`laplacian` returns ``(L, mass)``: ``L`` scipy sparse (V, V) (CSR; CSC for ``cotan``), symmetric positive
semi-definite (rows sum to 0, so ``L @ constant = 0``; units 1 / units^2 of the vertices
times area for the cotangent kinds, unitless for ``uniform``), and the lumped vertex
``mass`` float64 (V,) (area, squared units; ones for ``uniform``). Three kinds, each kept for
the call site whose numbers were measured with it:

- ``"robust"``: robust-laplacian's intrinsic-Delaunay ("tufted") cotangent Laplacian and
  Voronoi mass; point clouds too (local Delaunay triangulations of ``n_neighbors`` points).
  Robust to bad triangles; DiffusionNet's operators (:mod:`mi_lego.mage.operators`).
- ``"cotan"``: libigl's cotangent Laplacian (sign flipped to PSD; non-finite cotangents of
  degenerate triangles set to 0) and Voronoi mass; the sculpting of style recipes.
- ``"uniform"``: the graph (combinatorial) Laplacian ``D - A`` of the mesh's edges, mass 1;
  the fine-tune's gradient smoothing (only the connectivity matters).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

LAPLACIAN_KINDS = ("robust", "cotan", "uniform")


def laplacian(verts, faces=None, kind: str = "robust", mollify_factor: float = 1e-5,
              n_neighbors: int = 30) -> tuple[sp.csr_matrix, np.ndarray]:
    """``(L, mass)`` of ``verts`` float (V, 3) and ``faces`` int (F, 3) (see the module docstring).

    ``faces=None`` (a point cloud) needs ``kind="robust"``; ``kind="uniform"`` reads only the
    faces, and ``verts`` may then be the vertex count V. ``mollify_factor`` (robust): intrinsic
    mollification relative to the mean edge length, so nearly degenerate triangles give no
    huge weights."""
    if kind not in LAPLACIAN_KINDS:
        raise ValueError(f"kind must be one of {LAPLACIAN_KINDS}, got {kind!r}")
    if faces is None and kind != "robust":
        raise ValueError(f"a point cloud has only the 'robust' Laplacian, not {kind!r}")
    if kind == "uniform":
        n = int(verts) if np.ndim(verts) == 0 else len(verts)
        f = np.asarray(faces)
        i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
        j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
        A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
        A.data[:] = 1.0
        return sp.diags(np.asarray(A.sum(1)).ravel()) - A, np.ones(n)
    v = np.asarray(verts, np.float64)
    if kind == "cotan":
        import igl

        f = np.asarray(faces, np.int64)
        L = igl.cotmatrix(v, f)
        L.data = np.nan_to_num(L.data)  # degenerate triangles give inf cotangents
        M = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)
        return -L, np.asarray(M.diagonal(), np.float64)  # libigl's CSC kept: products keep their rounding
    import robust_laplacian

    if faces is None:
        L, M = robust_laplacian.point_cloud_laplacian(v, mollify_factor=mollify_factor, n_neighbors=n_neighbors)
    else:
        L, M = robust_laplacian.mesh_laplacian(v, np.asarray(faces), mollify_factor=mollify_factor)
    return L.tocsr(), np.asarray(M.diagonal(), np.float64)
