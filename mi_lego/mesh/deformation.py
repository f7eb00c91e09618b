"""Deformation gradients and the Poisson system of Sumner & Popovic's Deformation Transfer
(2004): mesh geometry shared by the Deformation Transfer baseline
(:mod:`mi_lego.eval.deformation_transfer`) and the fine-tune's transfer loss
(:class:`mi_lego.lego.losses.TransferLoss`).

Positions float (V, 3) in one consistent unit, faces int (F, 3).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .io import MeshError, validate_mesh


def _arr(x, dtype=np.float64) -> np.ndarray:
    """numpy copy of an array or a (cpu / cuda, grad or not) torch tensor."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype)


def triangle_frames(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """S&P's per-triangle frames (F, 3, 3), columns ``v2 - v1, v3 - v1, n / sqrt(|n|)``
    (``n`` the edge cross product): the fourth vertex along the scaled normal."""
    a, b, c = (verts[faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    n = np.cross(e1, e2)
    n = n / np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))
    return np.stack([e1, e2, n], axis=-1)


def deformation_gradients(verts, faces, deformed) -> np.ndarray:
    """Per-triangle deformation gradients ``T_j = V~_j V_j^-1``: float64 (F, 3, 3).

    Args:
        verts: float (V, 3) undeformed; deformed: float (V, 3) the same vertices moved;
            faces: int (F, 3). ``V_j`` / ``V~_j``: :func:`triangle_frames` (S&P's fourth vertex).
    ``T_j`` maps undeformed edge (and scaled normal) vectors to deformed ones, so
    ``T_j @ (p - v1) + v1'`` moves the triangle's points; it is dimensionless.
    Raises :class:`MeshError` for a degenerate undeformed triangle (``V_j`` singular).
    """
    v, d, f = _arr(verts), _arr(deformed), _arr(faces, np.int64)
    validate_mesh(v, f, "undeformed mesh")
    validate_mesh(d, f, "deformed mesh", allow_degenerate=True)
    if d.shape != v.shape:
        raise MeshError(f"deformed vertices have shape {d.shape}, the undeformed {v.shape}")
    return triangle_frames(d, f) @ np.linalg.inv(triangle_frames(v, f))


def gradient_operator(verts: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """``G`` (3F, V): row ``3j + k`` gives component k of the in-plane gradient of a scalar
    vertex function on triangle j; and the triangle areas (F,)."""
    W = np.linalg.inv(triangle_frames(verts, faces))
    w1, w2 = W[:, 0], W[:, 1]  # the rows of V^-1 that act on the two edges: in-plane
    vals = np.stack([-(w1 + w2), w1, w2], axis=-1)  # (F, 3 components, 3 corners)
    F = len(faces)
    rows = np.broadcast_to((3 * np.arange(F)[:, None] + np.arange(3))[..., None], vals.shape)
    cols = np.broadcast_to(faces[:, None, :], vals.shape)
    G = sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * F, len(verts)))
    area = 0.5 * np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]],
                                         verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1)
    return G, area


def vertex_mass(verts: np.ndarray, faces: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Barycentric vertex areas (V,): a third of each incident triangle's area."""
    return np.bincount(faces.ravel(), np.repeat(area / 3, 3), minlength=len(verts))


def factor_spd(K: sp.spmatrix):
    """Sparse LU of a symmetric positive definite matrix: symmetric ordering, no pivoting
    (30x faster than SuperLU's default on these systems; SPD needs no pivots)."""
    return sla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                    options={"SymmetricMode": True})
