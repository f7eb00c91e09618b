"""Deformation Transfer (Sumner & Popovic 2004), the classical baseline of Table 1.

The exemplar's deformation ``M_S -> M_T`` is copied onto a target triangle by triangle:

1. the target is aligned into the source frame by a similarity (:func:`mi_lego.mesh.registration.umeyama`)
   on paired marker vertices (:func:`dt_markers`: the 68 landmarks + 9 forehead points);
2. every target triangle takes the deformation gradient (:func:`mi_lego.mesh.deformation.deformation_gradients`) of
   its source triangle: the same index for the same topology, else the source triangle
   closest to its centroid (:func:`triangle_correspondence`);
3. the deformed target minimises ``sum_j area_j ||T_j(x) - S_c(j)||_F^2`` with the markers
   at their deformed positions: one sparse Poisson system, factored once (``splu``);
4. the result is mapped back into the target's frame.

S&P's per-triangle fourth vertices are free unknowns of that energy; minimising them out
exactly leaves the in-plane part ``||grad_j x - S_c(j)||^2`` (the normal column of ``T_j``
can always match ``S_c(j)``'s), so the vertex positions solve ``G^T A G x = G^T A s`` with
``G`` the per-triangle gradient operator, the same solution with V instead of V + F unknowns.
The source's normal behaviour still enters: ``S_c(j)`` is the full 3x3 gradient and ``G^T``
projects it onto the *target* triangle's plane.

All positions are float (V, 3) in one consistent unit (normalised units for the face model).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..mesh import MeshError, validate_mesh
from ..mesh.deformation import (_arr, deformation_gradients, factor_spd, gradient_operator,  # noqa: F401
                               triangle_frames, vertex_mass)
from ..mesh.registration import closest_points, umeyama

#: Forehead marker grid: rows at these fractions of the brow-top to nose-base height above
#: the brow top, columns at these fractions of the brows' half-width about their centre.
FOREHEAD_ROWS = (0.25, 0.5, 0.75)
FOREHEAD_COLS = (-0.5, 0.0, 0.5)
#: Weight of the null-space regularisation, relative to the Poisson matrix's mean diagonal.
NULL_SPACE_WEIGHT = 1e-9
MIN_MARKERS = 4


def dt_markers(model) -> np.ndarray:
    """S&P's marker correspondences on the face-model topology: int64 (77,) vertex indices.

    The 68 landmark vertices (iBUG-68 order), then 9 forehead points, row by row from the
    brows up, columns from -x to +x: grid points ``(cx + c * hw, y0 + r * h)`` in the x-y
    plane for ``r`` in :data:`FOREHEAD_ROWS`, ``c`` in :data:`FOREHEAD_COLS`, where ``y0``
    is the highest brow landmark, ``h`` its height above the nose base (landmark 33),
    ``cx`` / ``hw`` the brow landmarks' mean x / largest |x|; each point picks the face-surface
    vertex (index < ``FACE_SURFACE_VERTS``) of ``model.neutral`` nearest in x-y among those in
    front (z > 0; the face looks toward +z), i.e. where a ray along -z meets the forehead.
    """
    from ..face.model import FACE_SURFACE_VERTS

    v, lm = _arr(model.neutral), _arr(model.landmarks, np.int64)
    g = model.landmark_groups
    brows = v[lm[g["brow_left"] + g["brow_right"]]]
    y0 = brows[:, 1].max()
    h, cx, hw = y0 - v[lm[33], 1], brows[:, 0].mean(), np.abs(brows[:, 0]).max()
    front = np.nonzero(v[:FACE_SURFACE_VERTS, 2] > 0)[0]
    grid = np.array([(cx + c * hw, y0 + r * h) for r in FOREHEAD_ROWS for c in FOREHEAD_COLS])
    d2 = ((v[front, None, :2] - grid[None]) ** 2).sum(-1)
    return np.concatenate([lm, front[d2.argmin(0)]]).astype(np.int64)


def triangle_correspondence(tgt_verts, tgt_faces, src_verts, src_faces) -> np.ndarray:
    """For each target triangle the source triangle it takes its deformation from: int64 (F_tgt,).

    The source surface must already be registered onto the target (same frame, e.g. a
    face-model fit of the target). Each target triangle gets the source triangle holding the
    closest source-surface point to its centroid (libigl AABB, :func:`mi_lego.mesh.registration.closest_points`).
    Nothing is rejected: unlike S&P's search there is no distance or normal-compatibility
    test, so a target part the source lacks still takes its nearest source triangle's
    gradient (check the registration, not this function, when that matters).
    """
    tv, tf = _arr(tgt_verts), _arr(tgt_faces, np.int64)
    sv, sf = _arr(src_verts), _arr(src_faces, np.int64)
    validate_mesh(tv, tf, "target")
    validate_mesh(sv, sf, "registered source", allow_degenerate=True)
    _, fi, _ = closest_points(tv[tf].mean(1), sv, sf)
    return fi


def _check(src, src_faces, src_def, tgt, tgt_faces, sm, tm, corr, registered, weight) -> None:
    """Raise :class:`MeshError` for unusable inputs."""
    validate_mesh(src, src_faces, "source")
    validate_mesh(tgt, tgt_faces, "target")
    if src_def.shape != src.shape:
        raise MeshError(f"src_deformed has shape {src_def.shape}, src_verts {src.shape}")
    validate_mesh(src_def, src_faces, "deformed source", allow_degenerate=True)
    if registered is not None and registered.shape != src.shape:
        raise MeshError(f"registered_src has shape {registered.shape}, src_verts {src.shape}")
    if registered is not None:
        validate_mesh(registered, src_faces, "registered source", allow_degenerate=True)
    if sm.ndim != 1 or sm.shape != tm.shape:
        raise MeshError(f"src_markers {sm.shape} and tgt_markers {tm.shape} must be paired 1-D index arrays")
    for m, n, name in ((sm, len(src), "src_markers"), (tm, len(tgt), "tgt_markers")):
        if len(m) and (m.min() < 0 or m.max() >= n):
            raise MeshError(f"{name} out of range [0, {n}): [{m.min()}, {m.max()}]")
    pts = tgt[np.unique(tm)]
    sv = np.linalg.svd(pts - pts.mean(0), compute_uv=False) if len(pts) >= MIN_MARKERS else np.zeros(3)
    if sv[1] <= 1e-6 * max(sv[0], 1e-300):
        raise MeshError(f"deformation transfer needs at least {MIN_MARKERS} distinct, non-collinear target "
                        f"markers; got {len(pts)} distinct")
    if corr is not None and (corr.shape != (len(tgt_faces),) or corr.min() < 0 or corr.max() >= len(src_faces)):
        raise MeshError(f"correspondence must be {len(tgt_faces)} source triangle indices in "
                        f"[0, {len(src_faces)}), got shape {corr.shape}")
    if weight is not None and not (np.isfinite(weight) and weight > 0):
        raise MeshError(f"marker_weight must be None (hard markers) or a positive number, got {weight}")


def deformation_transfer(src_verts, src_faces, src_deformed, tgt_verts, tgt_faces, src_markers, tgt_markers,
                         correspondence=None, marker_weight: float | None = None, registered_src=None
                         ) -> np.ndarray:
    """Transfer the deformation ``src_verts -> src_deformed`` onto a target mesh: float32 (V_tgt, 3).

    Args:
        src_verts, src_deformed: float (V_src, 3) the exemplar pair (M_S, M_T); src_faces:
            int (F_src, 3). tgt_verts: float (V_tgt, 3) in any frame (any rotation,
            translation, scale); tgt_faces: int (F_tgt, 3).
        src_markers, tgt_markers: int (K,) paired vertex indices, K >= 4 distinct and not
            collinear (:func:`dt_markers` for the face-model topology). They give the
            similarity into the source frame and the positional constraints: target marker
            + source marker displacement, in the source frame.
        correspondence: int (F_tgt,) source triangle of each target triangle. None: the
            identity when the two meshes have the same faces, else
            :func:`triangle_correspondence` against ``registered_src`` (then in the target's
            frame, the source's topology, e.g. a face-model fit of the target) or, without
            it, against the source with the target aligned onto it.
        marker_weight: None: hard marker constraints, eliminated from the system (S&P).
            A float: soft constraints, ``marker_weight`` times the Poisson matrix's mean
            diagonal per marker vertex.
    Returns the deformed target, the target's vertex order and frame.

    The Poisson energy fixes each connected piece up to a translation; a piece without a
    marker (e.g. eyeballs and teeth of the "full" region's 56 pieces; "head" is one
    connected piece) takes it from a tiny mass-weighted pull
    (:data:`NULL_SPACE_WEIGHT`) of every vertex toward its undeformed position plus the
    source displacement at its corresponding source point (same vertex, or closest point on
    the registered / aligned source): the piece keeps its transferred shape and moves by the
    source's mean displacement there. On marked pieces the pull changes the result by less
    than 1e-7 units (measured on the head).
    Raises :class:`MeshError` (a ``ValueError``) for non-finite or mismatched inputs,
    degenerate triangles, fewer than 4 usable markers, a bad correspondence.
    """
    src, src_def, tgt = _arr(src_verts), _arr(src_deformed), _arr(tgt_verts)
    sf, tf = _arr(src_faces, np.int64), _arr(tgt_faces, np.int64)
    sm, tm = _arr(src_markers, np.int64), _arr(tgt_markers, np.int64)
    corr = None if correspondence is None else _arr(correspondence, np.int64)
    reg = None if registered_src is None else _arr(registered_src)
    _check(src, sf, src_def, tgt, tf, sm, tm, corr, reg, marker_weight)

    R, t, s = umeyama(tgt[tm], src[sm])  # source frame: s R x + t
    x0 = s * tgt @ R.T + t
    disp = src_def - src
    same = corr is None and sf.shape == tf.shape and np.array_equal(sf, tf) and len(src) == len(tgt)
    if same:
        corr, vdisp = np.arange(len(tf)), disp
    else:
        ref_src, ref_tgt = (reg, tgt) if reg is not None else (src, x0)
        if corr is None:
            corr = triangle_correspondence(ref_tgt, tf, ref_src, sf)
        _, fi, bary = closest_points(ref_tgt, ref_src, sf)  # for the null-space pull only
        vdisp = np.einsum("nk,nkd->nd", bary, disp[sf[fi]])

    S = deformation_gradients(src, sf, src_def)[corr]
    G, area = gradient_operator(x0, tf)
    aw = np.repeat(area, 3)
    K = (G.T @ sp.diags(aw) @ G).tocsr()
    rhs = G.T @ (aw[:, None] * S.transpose(0, 2, 1).reshape(-1, 3))  # row 3j+k, column r: S_j[r, k]
    mass = vertex_mass(x0, tf, area)
    scale = K.diagonal().mean()
    lam = NULL_SPACE_WEIGHT * scale / mass.mean()
    K = K + sp.diags(lam * mass)
    rhs = rhs + (lam * mass)[:, None] * (x0 + vdisp)

    tm_u, first = np.unique(tm, return_index=True)
    goal = x0[tm_u] + disp[sm[first]]
    x = _solve(K.tocsc(), rhs, tm_u, goal, marker_weight, scale)
    return (((x - t) / s) @ R).astype(np.float32)


def _solve(K: sp.csc_matrix, rhs: np.ndarray, fixed: np.ndarray, goal: np.ndarray, weight: float | None,
           scale: float) -> np.ndarray:
    """``K x = rhs`` (V, 3 right-hand sides, one factorisation) with ``x[fixed] = goal``: hard by
    elimination (``weight`` None) or soft with ``weight * scale`` per fixed vertex."""
    if weight is not None:
        w = np.zeros(K.shape[0])
        w[fixed] = float(weight) * scale
        rhs = rhs.copy()
        rhs[fixed] += w[fixed, None] * goal
        return factor_spd(K + sp.diags(w)).solve(rhs)
    free = np.setdiff1d(np.arange(K.shape[0]), fixed)
    x = np.empty_like(rhs)
    x[fixed] = goal
    Kf = K[free][:, free]
    x[free] = factor_spd(Kf).solve(rhs[free] - K[free][:, fixed] @ goal)
    return x
