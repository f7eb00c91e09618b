"""Target fitting: face-model coefficients of a target surface of any topology.

:func:`fit_coefficients` is how the LeGO workflow encodes a target: by MAGE (one forward
pass of the mesh-agnostic encoder, :mod:`mi_lego.mage`, then a rigid refinement onto the
predicted face), by the optimisation fit :func:`fit_target`, or (the default while a MAGE
ships) by the fit started from MAGE's coefficients and alignment, ``mage+fit``: MAGE finds the
basin, the fit removes the 0.4-0.7 % of MAGE's error that is mostly sliding along the surface.
For the fit, a target (mesh of any topology, or a point cloud) is

1. brought into the normalised frame (as is when its extent already matches the model's,
   else by its bounding box, :func:`mi_lego.mesh.normalize_to_frame`);
2. rigidly aligned (similarity: rotation, translation, scale) to the model by ICP with
   Umeyama / Procrustes steps (:mod:`mi_lego.mesh.registration`);
3. fitted: identity (n_id) and expression (n_exp, bounded to [0, 1]) coefficients by an
   ICP-style alternation. The model is linear in its coefficients, so with the
   correspondences fixed each step is a bounded linear least-squares problem
   (``scipy.optimize.lsq_linear``) of the symmetric point-to-surface distance:
   target point -> closest point on the model surface (libigl AABB,
   ``point_mesh_squared_distance``, barycentric) and model vertex -> nearest target point
   (trimmed: pairs farther than ``trim`` are dropped, so partial targets work), plus
   ridge terms on the coefficients. The rigid transform is re-estimated every round.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..mesh import MeshError, knn, load_mesh, normalize_to_frame, pca_normals, surface_samples
from ..mesh.registration import Similarity, SurfaceTarget, closest_points, rotation, similarity_icp

#: Bumped when the fit's numbers change for the same input (2: one BLAS thread), so cached
#: encodings (Table 1's tasks) are recomputed.
FIT_VERSION = 2

#: Neighbours of a point-cloud target's PCA normals.
PCA_NEIGHBORS = 12


@dataclass
class FitConfig:
    """Settings of :func:`fit_target` (distances in normalised units)."""

    n_points: int = 4000        # target surface samples (or points of a point cloud)
    n_model_points: int = 4000  # model vertices per round in the model -> target term
    rounds: int = 12            # correspondence / solve alternations
    rigid_iters: int = 10       # ICP iterations of the initial alignment
    fit_expression: bool = True
    fit_scale: bool | None = None  # similarity alignment; None: only when the target is not in our frame
    lam_identity: float = 1e-8  # ridge weight per coefficient^2 (the data terms are mean squared distances)
    lam_expression: float = 1e-6  # stronger: eyeLook* etc. barely move the head surface (unidentifiable)
    trim: float = 0.05          # model->target pairs farther than this are ignored
    point_weight: float = 0.05  # point-to-point share next to point-to-plane
    normal_dot: float = 0.5     # pairs whose normals disagree more (cosine below) are ignored
    ridge_start: float = 1e-4   # ridge of the first round, decayed geometrically to lam_*: coarse to fine
    seed: int = 0


@dataclass
class FitResult:
    """``identity`` float32 (1, n_id), ``expression`` float32 (1, n_exp); ``transform``:
    ``(R (3, 3), t (3,), s)`` mapping the *input* target coordinates into the model frame,
    ``x_model = s * R @ x + t``; ``rms``: final RMS target->model distance (normalised
    units); ``history``: RMS per round."""

    identity: torch.Tensor
    expression: torch.Tensor
    transform: tuple[np.ndarray, np.ndarray, float]
    rms: float
    history: list[float] = field(default_factory=list)
    method: str = "fit"  # how the coefficients were found: "fit" (this module) or "mage"

    def to_model_frame(self, pts: np.ndarray) -> np.ndarray:
        """Target points (N, 3) in input coordinates -> model frame."""
        R, t, s = self.transform
        return (s * (np.asarray(pts, np.float64) @ R.T) + t).astype(np.float32)

    def from_model_frame(self, pts: np.ndarray) -> np.ndarray:
        """Model-frame points (N, 3) -> the target's input coordinates (inverse of :meth:`to_model_frame`)."""
        R, t, s = self.transform
        return (((np.asarray(pts, np.float64) - t) / s) @ R).astype(np.float32)


def target_points(verts: np.ndarray, faces: np.ndarray | None, n: int, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """The target as points: ``(points (N, 3), unit normals (N, 3) or None)``.

    A mesh gives ``n`` area-uniform surface samples with their face normals (the ``"torch"``
    stream of :func:`mi_lego.mesh.surface_samples`); a point cloud its points (subsampled to
    ``n``) with unoriented PCA normals of :data:`PCA_NEIGHBORS` neighbours (sign arbitrary)."""
    pts, _, normals = surface_samples(verts, faces, n, seed, "torch", normals=True)
    if faces is None:
        v = np.asarray(verts, np.float64)
        return pts, pca_normals(v, knn(v, PCA_NEIGHBORS, query=pts), solver="svd")
    return pts, normals


def initial_frame(verts: np.ndarray, model_verts: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre / scale bringing ``verts`` near the model: identity when its bounding box
    already matches the model's within 30% (a mesh in our frame), else the bounding-box
    normalisation. Returns ``(center (3,), scale)`` with ``x_frame = (x - center) / scale``."""
    from ..mesh.remesh import bbox_diagonal

    d_t, d_m = bbox_diagonal(verts), bbox_diagonal(model_verts)
    c_t = (verts.max(0) + verts.min(0)) / 2
    c_m = (model_verts.max(0) + model_verts.min(0)) / 2
    if 0.7 < d_t / d_m < 1.3 and np.linalg.norm(c_t - c_m) < 0.3 * d_m:
        return np.zeros(3), 1.0
    _, (center, scale) = normalize_to_frame(verts, target_diag=d_m)
    return center - c_m * scale, scale


def fit_target(verts: np.ndarray, faces: np.ndarray | None, model, config: FitConfig | None = None,
               init_identity: torch.Tensor | None = None, init_expression: torch.Tensor | None = None,
               init_transform: tuple[np.ndarray, np.ndarray, float] | None = None) -> FitResult:
    """Fit face-model coefficients to a target surface or point cloud.

    Args:
        verts: float (N, 3) target vertices (any units; y up, face toward +z).
        faces: int (F, 3), or None for a point cloud.
        model: a ``FaceModel`` (its region's surface is fitted).
        config: :class:`FitConfig`.
        init_identity / init_expression: float (1, n_id) / (1, n_exp) starting coefficients
            (e.g. MAGE's, :func:`fit_coefficients` ``method="mage+fit"``); default zeros.
        init_transform: ``(R, t, s)`` input -> model frame to start from (a :class:`FitResult`
            ``transform``); its scale is kept. Default: :func:`initial_frame` + similarity ICP.
    Returns :class:`FitResult` (coefficients, similarity transform, RMS distance).
    """
    from threadpoolctl import threadpool_limits

    # one BLAS thread: the correspondences of each round depend on the last digits of the
    # solves, which a multi-threaded BLAS changes with the thread count (1e-4 in the coefficients
    # between 1 and 2 threads), so the same target would encode differently on another machine
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_target(verts, faces, model, config, init_identity, init_expression, init_transform)


def _fit_target(verts, faces, model, config, init_identity, init_expression, init_transform) -> FitResult:
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    cfg = config or FitConfig()
    verts = np.asarray(verts, np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 10:
        raise MeshError(f"fit: target must be (N >= 10, 3) points, got shape {verts.shape}")
    mf = model.faces.numpy()
    neutral = model.neutral.double().numpy()
    Bid = model.identity_basis.double().numpy().reshape(model.n_identity, -1, 3)     # (n_id, V, 3)
    Bex = model.expression_basis.double().numpy().reshape(model.n_expression, -1, 3)  # (n_exp, V, 3)
    n_id, n_ex = Bid.shape[0], (Bex.shape[0] if cfg.fit_expression else 0)
    basis = np.concatenate([Bid, Bex[:n_ex]], 0)  # (K, V, 3)
    Bt = np.ascontiguousarray(np.transpose(basis, (1, 2, 0)))  # (V, 3, K)

    if init_transform is None:
        center, scale = initial_frame(verts, neutral)
        fit_scale = (scale != 1.0 or center.any()) if cfg.fit_scale is None else cfg.fit_scale
    else:  # the given similarity already brings the input to the model; keep its scale (as the
        # initial frame's, so the scale-free ICP below keeps it)
        center, scale, fit_scale = np.zeros(3), 1.0 / float(init_transform[2]), False
    P0, N0 = target_points(verts, faces, cfg.n_points, cfg.seed)
    P0 = (P0 - center) / scale
    coef = np.zeros(n_id + n_ex)
    if init_identity is not None:
        coef[:n_id] = init_identity.reshape(-1).double().numpy()
    if init_expression is not None and n_ex:
        coef[n_id:] = np.clip(init_expression.reshape(-1).double().numpy()[:n_ex], 0.0, 1.0)

    def posed(c):
        return neutral + np.tensordot(c, basis, 1)

    # Rigid (similarity) ICP of the target onto the current model surface.
    R, t, s = np.eye(3), np.zeros(3), 1.0
    if init_transform is not None:
        R, t = np.asarray(init_transform[0], np.float64), np.asarray(init_transform[1], np.float64)

    frozen_scale = False  # scale is fixed after the first alignment: identity modes hold size

    def align(cur, iters):
        nonlocal R, t, s
        R, t, s = similarity_icp(P0, SurfaceTarget(cur, mf), Similarity(s, R, t), iters,
                                 scale=fit_scale and not frozen_scale)

    align(posed(coef), cfg.rigid_iters)
    frozen_scale = True
    lo = np.concatenate([np.full(n_id, -np.inf), np.zeros(n_ex)])
    hi = np.concatenate([np.full(n_id, np.inf), np.ones(n_ex)])
    lam = np.sqrt(np.concatenate([np.full(n_id, cfg.lam_identity), np.full(n_ex, cfg.lam_expression)]))
    tv = None if faces is None else (verts - center) / scale  # target mesh vertices, initial frame
    K = len(coef)
    rng = np.random.default_rng(cfg.seed)
    history = []
    for it in range(cfg.rounds):
        cur = posed(coef)
        P = s * P0 @ R.T + t
        # coarse to fine: a strong ridge first (large modes only), then the configured one
        decay = min(1.0, it / max(1, cfg.rounds // 2))
        lam_it = lam * np.sqrt((cfg.ridge_start / max(cfg.lam_identity, 1e-30)) ** (1.0 - decay))
        # (1) target point -> closest model surface point: sum_k bary_k (neutral + basis c)[corner k],
        # as a sparse (N, V) barycentric matrix W, so the rows are W @ basis (linear in c).
        sqd, fi, bary = closest_points(P, cur, mf)
        history.append(float(np.sqrt(sqd.mean())))
        nm = _face_normals(cur, mf)[fi]
        # reject pairs across sheets (inner lips, eyelids): far apart or facing away
        ok = sqd <= cfg.trim ** 2
        if N0 is not None:
            dots = (nm * (N0 @ R.T)).sum(1)
            ok &= (np.abs(dots) if faces is None else dots) > cfg.normal_dot  # cloud normals are unoriented
        ok = ok if ok.sum() > 0.5 * len(ok) else np.ones_like(ok)
        Pk = P[ok]
        W = sp.csr_matrix((bary[ok].reshape(-1), (np.repeat(np.arange(len(Pk)), 3), mf[fi[ok]].reshape(-1))),
                          shape=(len(Pk), len(neutral)))
        rows = [_plane_rows(W @ neutral, _with_motion(np.stack([W @ Bt[:, d] for d in range(3)], 1), Pk), Pk,
                            nm[ok], cfg.point_weight)]
        # (2) model vertex -> closest target point (surface if it has faces), trimmed
        sub = rng.choice(len(cur), min(len(cur), cfg.n_model_points), replace=False)
        if tv is None:
            dist, j = cKDTree(P).query(cur[sub])
            q, nq = P[j], N0[j] @ R.T
        else:
            tvm = s * tv @ R.T + t
            sqd2, fj, bary2 = closest_points(cur[sub], tvm, faces)
            dist = np.sqrt(sqd2)
            q = np.einsum("nk,nkd->nd", bary2, tvm[faces[fj]])
            nq = _face_normals(tvm, faces)[fj]
        keep = dist <= cfg.trim
        if nq is not None:
            dots = (nq * _vertex_normals(cur, mf)[sub]).sum(1)
            keep &= (np.abs(dots) if tv is None else dots) > cfg.normal_dot
        if keep.any():
            rows.append(_plane_rows(neutral[sub][keep], _with_motion(Bt[sub][keep], q[keep]), q[keep],
                                    None if nq is None else nq[keep], cfg.point_weight))
        # unknowns: coefficients (K), then a small rotation w (3) and translation tau (3) of the target
        A = np.concatenate([r[0] for r in rows] + [np.diag(np.concatenate([lam_it, np.zeros(6)]))])
        b = np.concatenate([r[1] for r in rows] + [np.zeros(K + 6)])
        x = _bounded_lstsq(A, b, np.concatenate([lo, np.full(6, -np.inf)]), np.concatenate([hi, np.full(6, np.inf)]))
        coef, w, tau = x[:K], x[K:K + 3], x[K + 3:]
        dR = rotation(w, method="rodrigues")  # bit for bit with the fit's measured numbers (see rotation)
        R, t = dR @ R, dR @ t + tau
    sqd, _, _ = closest_points(s * P0 @ R.T + t, posed(coef), mf)
    rms = float(np.sqrt(sqd.mean()))
    history.append(rms)
    # compose the initial frame with the similarity: x_model = s R ((x - center) / scale) + t
    T = (R, t - (s / scale) * R @ center, s / scale)
    ident = torch.tensor(coef[:n_id], dtype=torch.float32)[None]
    expr = torch.zeros(1, model.n_expression)
    expr[0, :n_ex] = torch.tensor(coef[n_id:], dtype=torch.float32)
    return FitResult(ident, expr, T, rms, history)


def _face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Unit face normals float64 (F, 3) (:func:`mi_lego.mesh.face_normals` on numpy arrays)."""
    from ..mesh import face_normals

    return face_normals(torch.from_numpy(np.asarray(v, np.float64)), torch.from_numpy(np.asarray(f)))[0].numpy()


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals float64 (V, 3) (:func:`mi_lego.mesh.vertex_normals`)."""
    from ..mesh import vertex_normals

    return vertex_normals(torch.from_numpy(np.asarray(v, np.float64)), torch.from_numpy(np.asarray(f)))[0].numpy()


def _with_motion(A: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Append the columns of a small target motion to the model rows ``A`` (N, 3, K).

    The target point ``p`` moves to ``p + w x p + tau``; the residual ``model - target`` then
    gains ``[p]_x w - tau``. Returns (N, 3, K + 6)."""
    n = len(p)
    px = np.zeros((n, 3, 3))
    px[:, 0, 1], px[:, 0, 2] = -p[:, 2], p[:, 1]
    px[:, 1, 0], px[:, 1, 2] = p[:, 2], -p[:, 0]
    px[:, 2, 0], px[:, 2, 1] = -p[:, 1], p[:, 0]
    return np.concatenate([A, px, -np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)


def _plane_rows(a: np.ndarray, A: np.ndarray, p: np.ndarray, normals: np.ndarray | None, mu: float):
    """Least-squares rows of ``mean_i [ (n_i . (a_i + A_i c - p_i))^2 + mu |a_i + A_i c - p_i|^2 ]``.

    ``a`` (N, 3), ``A`` (N, 3, K), ``p`` (N, 3), ``normals`` (N, 3) or None (point-to-point only).
    Point-to-plane converges in a few rounds where point-to-point ICP slides slowly; the
    small point term keeps the tangential directions determined. Returns (rows (M, K), rhs (M,)).
    """
    w = 1.0 / np.sqrt(len(a))
    r = p - a
    if normals is None:
        return w * A.reshape(-1, A.shape[-1]), w * r.reshape(-1)
    An = np.einsum("nd,ndk->nk", normals, A)
    rn = (normals * r).sum(1)
    sm = np.sqrt(mu)
    return (np.concatenate([w * An, w * sm * A.reshape(-1, A.shape[-1])]),
            np.concatenate([w * rn, w * sm * r.reshape(-1)]))


def _bounded_lstsq(A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``argmin ||A x - b||`` with ``lo <= x <= hi`` through the (K, K) normal equations."""
    from scipy.linalg import solve_triangular
    from scipy.optimize import lsq_linear

    AtA, Atb = A.T @ A, A.T @ b
    AtA = AtA + 1e-12 * np.trace(AtA) / len(AtA) * np.eye(len(AtA))
    if np.isinf(lo).all() and np.isinf(hi).all():
        return np.linalg.solve(AtA, Atb)
    # ||A x - b||^2 = ||L^T x - L^-1 A^T b||^2 + const (A^T A = L L^T): the exact active-set
    # solver (BVLS) then runs on K rows instead of A's tens of thousands.
    L = np.linalg.cholesky(AtA)
    y = solve_triangular(L, Atb, lower=True)
    return lsq_linear(L.T, y, bounds=(lo, hi), method="bvls").x


#: Target encoders: ``mage`` (the shipped mesh-agnostic encoder), ``fit`` (optimisation),
#: ``mage+fit`` (MAGE's coefficients and alignment refined by the optimisation fit).
ENCODE_METHODS = ("auto", "mage", "fit", "mage+fit")


def default_encode_method() -> str:
    """``mage+fit`` when a trained MAGE ships (``mi_lego/assets/mage/mage.pt``), else ``fit``.

    MAGE alone leaves its vertices slid along the surface by 0.4-0.7 % of the diagonal; the fit
    started from it brings that to 0.03-0.22 % on held-out faces of the face model for 2-4 s more
    (``docs/lego.md`` section 4, ``results/encode_study.md``)."""
    from ..mage.model import DEFAULT_CHECKPOINT

    return "mage+fit" if DEFAULT_CHECKPOINT.is_file() else "fit"


#: Fewest vertices of a target mesh (the encoders' operators need 4).
MIN_TARGET_VERTS = 4


def _target_arrays(target) -> tuple[np.ndarray, np.ndarray | None]:
    from ..mesh import Mesh

    if isinstance(target, (str, os.PathLike)):
        target = load_mesh(target, allow_degenerate=True)
    if isinstance(target, Mesh):
        (v, f), name = (target.verts, target.faces), target.path
    else:
        (v, f), name = target, "target"
    v = v.detach().cpu().numpy() if torch.is_tensor(v) else np.asarray(v)
    f = None if f is None else (f.detach().cpu().numpy() if torch.is_tensor(f) else np.asarray(f))
    if v.ndim != 2 or v.shape[-1] != 3 or len(v) < MIN_TARGET_VERTS:
        raise MeshError(f"{name}: vertices of shape {v.shape}; a target face needs (V >= {MIN_TARGET_VERTS}, 3)")
    return v, f


def fit_coefficients(target, model, config=None, method: str = "fit", mage=None):
    """Target (path, ``Mesh`` or (verts, faces)) -> :class:`FitResult`.

    ``method``: ``fit`` (:func:`fit_target`), ``mage`` (a coefficients MAGE,
    ``mage`` = model, checkpoint path or None for the shipped one; ``rms`` is then the RMS
    distance of aligned target samples to the predicted face's surface, as for ``fit``),
    ``mage+fit`` (:func:`fit_target` started from MAGE's coefficients and alignment; the
    result's ``method`` says so) or ``auto`` (:func:`default_encode_method`)."""
    v, f = _target_arrays(target)
    method = default_encode_method() if method == "auto" else method
    if method == "fit":
        return fit_target(v, f, model, config)
    if method not in ("mage", "mage+fit"):
        from .stylize import StyleError

        raise StyleError(f"encode method {method!r}: choose one of {ENCODE_METHODS}")
    r = _mage_coefficients(v, f, model, mage)
    if method == "mage":
        return r
    out = fit_target(v, f, model, config, init_identity=r.identity, init_expression=r.expression,
                     init_transform=r.transform)
    out.method = "mage+fit"
    out.history = r.history + out.history
    return out


def _mage_coefficients(v: np.ndarray, f: np.ndarray | None, model, mage=None):
    from ..mage import MAGE, load_mage

    from .stylize import StyleError

    m = mage if isinstance(mage, MAGE) else load_mage(mage)
    if m.config.output != "coefficients":
        raise StyleError("this MAGE predicts latents, not face-model coefficients; stylize needs a "
                         "coefficients MAGE (train-mage with target = \"coefficients\")")
    m.eval()
    with torch.no_grad():
        prep = m.prepare(v, f)
        ops = m.operators(prep)
        ident, expr = m.coefficients(m.features(prep, ops), ops.to_torch())
        ident, expr = ident[None].float(), expr[None].clamp(0, 1).float()
        face = model(ident, expr)[0].numpy()
    # MAGE aligned the input to the *neutral* head; refine the transform onto the predicted
    # face (a few ICP steps), so frame="target" and the RMS refer to this face. A scale that
    # snapped to known units (cm, mm, ...) is exact and stays; otherwise it is refined too.
    T = prep.transform
    P0 = float(T.scale) * surface_samples(v, f, 4000)[0]  # at MAGE's scale: an ICP without scale keeps it
    mf = model.faces.numpy()
    R, t, s2 = similarity_icp(P0, SurfaceTarget(face, mf), Similarity(1.0, T.R, T.t), 8,
                              scale=prep.info.get("units") is None)
    sc = s2 * float(T.scale)
    history = [float(np.sqrt(np.mean(closest_points(P0 @ T.R.T + T.t, face, mf)[0]))),
               float(np.sqrt(np.mean(closest_points(s2 * P0 @ R.T + t, face, mf)[0])))]
    return FitResult(ident, expr, (R, t, sc), history[-1], history, method="mage")


def fit_file(path: str | os.PathLike, model, config: FitConfig | None = None) -> FitResult:
    """:func:`fit_target` on a mesh / point-cloud file (raises ``MeshError`` for unreadable files)."""
    m = load_mesh(Path(path), allow_degenerate=True)
    return fit_target(m.verts, m.faces, model, config)
