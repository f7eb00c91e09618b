"""Registration: similarity transforms, Umeyama's closed form, rotations, closest points and
the ICP family. Every alignment in the package (the optimisation fit, MAGE's input
normalisation, Deformation Transfer's marker frame, Table 1's distances) uses these.

- :class:`Similarity` ``x' = s R x + t``; :func:`umeyama` (Umeyama 1991, weighted);
- :func:`rotation` / :func:`axis_rotation`: rotation matrices through scipy's ``Rotation``;
- :func:`closest_points`: closest surface points of a triangle mesh (libigl AABB);
- targets an ICP matches against: :class:`SurfaceTarget` (closest points on a mesh) and
  :class:`PointTarget` (nearest of fixed points with normals, scipy KD tree);
- :func:`similarity_icp` (point-to-point, with scale) and :func:`point_to_plane_icp` (rigid,
  linearised point-to-plane steps).

Points: float (N, 3); transforms act on row vectors (``x @ R.T``); distances in the units of
the points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Similarity:
    """``x' = scale * x @ R.T + t``: ``scale`` float, ``R`` float64 (3, 3), ``t`` float64 (3,).

    Unpacks as ``R, t, s = T`` (the order of :attr:`mi_lego.lego.fit.FitResult.transform`)."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Map points float (N, 3): float64 (N, 3)."""
        return self.scale * np.asarray(x, np.float64) @ self.R.T + self.t

    def apply_vectors(self, n: np.ndarray) -> np.ndarray:
        """Rotate direction vectors (normals) float (N, 3)."""
        return np.asarray(n, np.float64) @ self.R.T

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """Map points back: the inverse of :meth:`apply`."""
        return ((np.asarray(y, np.float64) - self.t) @ self.R) / self.scale

    def then(self, other: "Similarity") -> "Similarity":
        """``other`` after ``self``: ``x -> other.apply(self.apply(x))``."""
        return Similarity(other.scale * self.scale, other.R @ self.R, other.scale * other.R @ self.t + other.t)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist()}

    def __iter__(self):
        return iter((self.R, self.t, self.scale))

    @classmethod
    def identity(cls) -> "Similarity":
        return cls(1.0, np.eye(3), np.zeros(3))


def umeyama(src: np.ndarray, dst: np.ndarray, scale: bool = True, w: np.ndarray | None = None) -> Similarity:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991) of paired points
    ``src``, ``dst`` float (N, 3), optionally weighted by ``w`` (N,). ``R`` is a proper
    rotation; ``scale=False`` fixes ``s = 1``."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    w = np.ones(len(src)) if w is None else np.asarray(w, np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    C = (b * w[:, None]).T @ a
    U, S, Vt = np.linalg.svd(C)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (w @ (a * a).sum(1))) if scale else 1.0
    return Similarity(s, R, mu_d - s * R @ mu_s)


# -- rotations -----------------------------------------------------------------------------------
#: :func:`rotation`'s two evaluations of the same matrix (they differ in the last bit).
ROTATION_METHODS = ("scipy", "rodrigues")


def rotation(rotvec: np.ndarray, method: str = "scipy") -> np.ndarray:
    """Rotation matrix float64 (3, 3) of a rotation vector (3,) (axis times angle in radians).

    ``method``: ``"scipy"`` (``Rotation.from_rotvec``, via a quaternion) or ``"rodrigues"``
    (``I + sin(t) K + (1 - cos(t)) K^2``, the identity below 1e-12 rad). They agree to about
    1e-16; the optimisation fit (:func:`mi_lego.lego.fit.fit_target`) keeps ``"rodrigues"``
    because on partial targets its coefficients are ill-conditioned enough that this last bit
    moves weakly determined identity modes (measured: up to 0.7 on a narrow-region face, RMS
    +0.6 %), and its results are kept bit for bit."""
    w = np.asarray(rotvec, np.float64)
    if method == "scipy":
        from scipy.spatial.transform import Rotation

        return Rotation.from_rotvec(w).as_matrix()
    if method != "rodrigues":
        raise ValueError(f"method must be one of {ROTATION_METHODS}, got {method!r}")
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def axis_rotation(axis, deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about ``axis``: a vector (3,) (normalised here) or 0 / 1 / 2
    for x / y / z. float64 (3, 3) (scipy's ``Rotation``)."""
    from scipy.spatial.transform import Rotation

    if np.ndim(axis) == 0:
        return Rotation.from_euler("xyz"[int(axis)], float(deg), degrees=True).as_matrix()
    a = np.asarray(axis, np.float64)
    return Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(deg)).as_matrix()


# -- correspondences -------------------------------------------------------------------------------
def closest_points(pts: np.ndarray, verts: np.ndarray, faces: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points of ``pts`` float (N, 3) on the mesh ``verts`` (V, 3), ``faces`` (F, 3)
    (libigl AABB): ``(squared distance float64 (N,), face index int64 (N,), barycentric
    float64 (N, 3))``."""
    import igl

    v = np.ascontiguousarray(verts, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    sqd, fi, c = igl.point_mesh_squared_distance(np.ascontiguousarray(pts, np.float64), v, f)
    fi = np.asarray(fi, np.int64).reshape(-1)
    a, b, cc = (v[f[fi, k]] for k in range(3))
    bary = igl.barycentric_coordinates(np.ascontiguousarray(c, np.float64), a, b, cc)
    return np.asarray(sqd).reshape(-1), fi, np.nan_to_num(np.asarray(bary, np.float64))


@dataclass
class Match:
    """What a target returns for query points x (N, 3): matched ``points`` float64 (N, 3),
    their ``normals`` (N, 3) or None, the Euclidean ``distance`` (N,) and ``keep`` (N,) bool,
    the pairs an ICP step uses (the trimmed set)."""

    points: np.ndarray
    normals: np.ndarray | None
    distance: np.ndarray
    keep: np.ndarray


class SurfaceTarget:
    """Closest points on the mesh ``verts`` (V, 3), ``faces`` (F, 3); each match keeps the pairs
    whose squared distance is at most its ``keep`` quantile (floored at 1e-12)."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray, keep: float = 0.9):
        self.verts, self.faces, self.keep = np.asarray(verts, np.float64), faces, float(keep)

    def match(self, x: np.ndarray) -> Match:
        sqd, fi, bary = closest_points(x, self.verts, self.faces)
        q = np.einsum("nk,nkd->nd", bary, self.verts[self.faces[fi]])
        return Match(q, None, np.sqrt(sqd), sqd <= max(np.quantile(sqd, self.keep), 1e-12))


class PointTarget:
    """Nearest of the fixed points ``ref`` (M, 3) with unit ``normals`` (M, 3) (scipy KD tree);
    each match keeps the pairs whose distance is at most its ``trim`` quantile."""

    def __init__(self, ref: np.ndarray, normals: np.ndarray | None = None, trim: float = 0.9):
        from scipy.spatial import cKDTree

        self.ref = np.asarray(ref, np.float64)
        self.normals = None if normals is None else np.asarray(normals, np.float64)
        self.tree = cKDTree(self.ref)
        self.trim = float(trim)

    def match(self, x: np.ndarray) -> Match:
        d, idx = self.tree.query(x)
        return Match(self.ref[idx], None if self.normals is None else self.normals[idx], d,
                     d <= np.quantile(d, self.trim))


# -- ICP ---------------------------------------------------------------------------------------
def similarity_icp(src: np.ndarray, target, T: Similarity, iters: int, scale: bool = True,
                   incremental: bool = False) -> Similarity:
    """Point-to-point ICP of ``src`` float (N, 3) onto ``target`` (:class:`SurfaceTarget` or
    :class:`PointTarget`) from ``T``: ``iters`` rounds of matching and an :func:`umeyama` solve on
    the kept pairs. ``incremental=False`` solves from ``src`` directly (the fit's form);
    ``incremental=True`` solves a step from the current points and composes it onto ``T``
    (MAGE's alignment). With ``scale=False`` the result has ``T``'s scale (incremental) or 1."""
    src = np.asarray(src, np.float64)
    for _ in range(iters):
        x = T.apply(src)
        m = target.match(x)
        if incremental:
            T = T.then(umeyama(x[m.keep], m.points[m.keep], scale))
        else:
            T = umeyama(src[m.keep], m.points[m.keep], scale)
    return T


def point_to_plane_icp(src: np.ndarray, target, T: Similarity, iters: int, tol: float = 1e-9) -> Similarity:
    """Rigid ICP at fixed scale minimising ``sum ((x - q) . n_q)^2`` over the kept pairs, by
    linearised steps (small rotation ``w``, translation ``dt``: a 6 x 6 solve each); stops
    early when a step moves less than ``tol``. ``target`` must match with normals."""
    src = np.asarray(src, np.float64)
    for _ in range(iters):
        x = T.apply(src)
        m = target.match(x)
        p, q, n = x[m.keep], m.points[m.keep], m.normals[m.keep]
        J = np.concatenate([np.cross(p, n), n], axis=1)  # (N, 6): d residual / d (omega, t)
        r = ((p - q) * n).sum(1)
        sol = np.linalg.solve(J.T @ J + 1e-12 * np.eye(6), -J.T @ r)
        w, dt = sol[:3], sol[3:]
        ang = np.linalg.norm(w)
        dR = rotation(w)
        T = Similarity(T.scale, dR @ T.R, dR @ T.t + dt)
        if ang < tol and np.linalg.norm(dt) < tol:
            break
    return T
