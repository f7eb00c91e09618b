"""The initial fit: identity, expression, head pose and focal length to 68 2D landmarks.

Camera model (pinhole, one per photo, pixels of the full photo): a face-model point ``v``
(normalised frame, y up, face toward +z) goes to camera space ``x = R v + t`` (the camera sits
at the origin looking down -z, y up), and to pixel ``(cx + f x/(-z), cy - f y/(-z))`` with the
principal point ``(cx, cy)`` at the photo's centre. ``R`` is an axis-angle vector ``rvec``.

Loss: a robust (Charbonnier / pseudo-Huber) landmark distance in units of the detected eye
distance, the jaw contour (points 0-16: fixed vertices by default; ``slide_contour`` -- which
:func:`.pipeline.reconstruct` sets by default -- lets them slide along the outline) down-weighted,
plus Gaussian priors on identity (ICT's modes are unit-variance), an L1 prior on the (sparse,
[0, 1]-clamped) expression weights and a log-normal prior on the focal length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

#: Per-landmark weights: the contour 0-16 (chin 8 a little more) is down-weighted.
CONTOUR, CONTOUR_WEIGHT, CHIN_WEIGHT = list(range(17)), 0.3, 0.6
#: Weight of the L1 expression prior (landmark fit and photometric refinement). 2e-3 until the
#: evening of 22 December: the fits then spread dlib's noise over many expression shapes (tuning
#: faces, identity seed 8100: 'eyeLookUp_L' 0.94 on a neutral face; expression error 0.077 from one
#: photo); 0.03 takes that to 0.015, the landmark reprojection from 2.96 to 2.80 % of the eye
#: distance and, from three views, the vertex error from 0.53 to 0.45 % (docs/reconstruct.md).
EXPRESSION_PRIOR = 0.03
#: Expression shapes the fits hold at 0 by default: gaze, which neither the 68 landmarks nor the
#: photometric mask (the eyes are cut out of it) can see.
GAZE_PREFIX = "eyeLook"
#: Focal-length prior: f ~ FOCAL_PRIOR x max(W, H) (about a 37 deg horizontal field of view on
#: a square photo), log-sd FOCAL_LOG_SD.
FOCAL_PRIOR, FOCAL_LOG_SD = 1.5, 0.35


#: Sliding jaw contour: a contour landmark (0-16) may match the nearest vertex of the face's projected
#: occluding contour (within CONTOUR_RADIUS eye distances of ICT's contour line, neutral face)
#: instead of its fixed (offset) vertex, when that vertex is nearer to dlib's point; dlib marks the
#: visible outline, which moves over the jaw with pose and shape.
CONTOUR_RADIUS = 0.3


class ContourSlider:
    """Sliding correspondences for the 17 jaw-contour landmarks of ``model`` (a FaceModel).

    ``region``: int64 (R,) vertex ids near ICT's contour line; ``faces``: int64 (T, 3) the faces
    among them, indexed into ``region``."""

    def __init__(self, model, radius: float = CONTOUR_RADIUS):
        nb = model.neutral.double().numpy()
        lm = np.asarray(model.landmarks)
        P = nb[lm[:17]]
        d = np.full(len(nb), np.inf)
        for i in range(16):
            ab = P[i + 1] - P[i]
            t = np.clip(((nb - P[i]) @ ab) / (ab @ ab), 0.0, 1.0)
            d = np.minimum(d, np.linalg.norm(nb - (P[i] + t[:, None] * ab), axis=1))
        eye = np.linalg.norm(nb[lm[36:42]].mean(0) - nb[lm[42:48]].mean(0))
        self.region = np.where(d < radius * eye)[0]
        into = np.full(len(nb), -1)
        into[self.region] = np.arange(len(self.region))
        F = into[np.asarray(model.faces)]
        self.faces = torch.as_tensor(F[(F >= 0).all(1)])

    def outline(self, vc: torch.Tensor) -> torch.Tensor:
        """Bool (R,): region vertices on the occluding contour of camera-space ``vc`` (R, 3) (camera
        at the origin): incident to a face turned toward the camera and to one turned away."""
        with torch.no_grad():
            tri = vc[self.faces]
            n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            front = (n * tri.mean(1)).sum(-1) < 0
            fv = torch.zeros(len(vc), dtype=torch.bool)
            bv = torch.zeros(len(vc), dtype=torch.bool)
            fv[self.faces[front].reshape(-1)] = True
            bv[self.faces[~front].reshape(-1)] = True
            return fv & bv

    def points(self, uv_fixed: torch.Tensor, uv_region: torch.Tensor, vc_region: torch.Tensor,
               target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The 17 contour points (17, 2) px to compare with ``target`` (17, 2): each the fixed
        ``uv_fixed`` point or, where nearer to the target, the nearest projected outline vertex
        of ``uv_region`` (R, 2) (differentiable through it); and a bool (17,) of those that slid."""
        on = self.outline(vc_region)
        if not bool(on.any()):
            return uv_fixed, torch.zeros(17, dtype=torch.bool)
        cand = uv_region[on]
        with torch.no_grad():
            d = torch.cdist(target.to(cand.dtype), cand.detach())
            dmin, j = d.min(1)
            slid = dmin < torch.linalg.norm(uv_fixed.detach() - target, dim=-1)
        return torch.where(slid[:, None], cand[j], uv_fixed), slid

    def apply(self, uv: torch.Tensor, vc_region: torch.Tensor, project_px, target: torch.Tensor) -> torch.Tensor:
        """``uv`` (68, 2) px with its 17 contour points slid (:meth:`points`); ``vc_region`` (R, 3):
        the region vertices in camera space, ``project_px``: camera space (N, 3) -> px (N, 2), the
        projection ``uv`` was made with; ``target`` (68, 2) px, dlib's points."""
        c17, _ = self.points(uv[:17], project_px(vc_region), vc_region, target[:17])
        return torch.cat([c17, uv[17:]])


def landmark_weights() -> torch.Tensor:
    w = torch.ones(68)
    w[CONTOUR] = CONTOUR_WEIGHT
    w[8] = CHIN_WEIGHT
    return w


def gaze_indices(expression_names) -> tuple[int, ...]:
    """Indices of the gaze shapes (names starting with :data:`GAZE_PREFIX`) among ``expression_names``."""
    return tuple(i for i, n in enumerate(expression_names) if n.startswith(GAZE_PREFIX))


def rodrigues(rvec: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3), differentiable at 0."""
    theta2 = (rvec * rvec).sum(-1, keepdim=True)
    theta = torch.sqrt(theta2 + 1e-12)
    k = rvec / theta
    K = torch.zeros(rvec.shape[:-1] + (3, 3), dtype=rvec.dtype)
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=rvec.dtype).expand_as(K)
    return eye + s * K + (1 - c) * (K @ K)


def to_camera(verts: torch.Tensor, rvec: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Model-frame ``verts`` (N, 3) -> camera space (N, 3)."""
    return verts @ rodrigues(rvec).T + t


def project(xc: torch.Tensor, f, cx: float, cy: float) -> torch.Tensor:
    """Camera-space points (N, 3) -> pixels (N, 2) (x right, y down)."""
    z = (-xc[:, 2]).clamp_min(1e-4)
    return torch.stack([cx + f * xc[:, 0] / z, cy - f * xc[:, 1] / z], -1)


@dataclass
class Camera:
    """One photo's camera: ``rvec``, ``t`` float64 (3,); ``f`` pixels; ``cx``, ``cy``; ``size`` (W, H)."""

    rvec: np.ndarray
    t: np.ndarray
    f: float
    cx: float
    cy: float
    size: tuple[int, int]

    def to_dict(self) -> dict:
        W = self.size[0]
        return {"rvec": [float(x) for x in self.rvec], "t": [float(x) for x in self.t], "focal_px": float(self.f),
                "principal_point": [float(self.cx), float(self.cy)], "size": list(self.size),
                "fov_x_deg": math.degrees(2 * math.atan(W / 2 / self.f))}


@dataclass
class LandmarkFit:
    """Result: ``identity`` (n_id,), ``expression`` (P, n_exp), ``cameras`` (P), ``rms_px`` (P,)
    landmark RMS in pixels and ``rms_eye`` in units of the eye distance."""

    identity: np.ndarray
    expression: np.ndarray
    cameras: list[Camera]
    rms_px: np.ndarray
    rms_eye: np.ndarray


def fitted_landmarks(model, fit: LandmarkFit, offsets: np.ndarray | None = None) -> list[np.ndarray]:
    """Where ``fit`` puts ICT's landmark vertices (+ ``offsets`` (68, 3) model units; contour not slid)
    in each photo: P arrays float64 (68, 2) px."""
    with torch.no_grad():
        out = []
        for p, cam in enumerate(fit.cameras):
            v = model(torch.as_tensor(fit.identity, dtype=torch.float32)[None],
                      torch.as_tensor(fit.expression[p], dtype=torch.float32)[None])[0][model.landmarks].double()
            if offsets is not None:
                v = v + torch.as_tensor(offsets, dtype=torch.float64)
            xc = to_camera(v, torch.as_tensor(cam.rvec), torch.as_tensor(cam.t))
            out.append(project(xc, cam.f, cam.cx, cam.cy).numpy())
    return out


def _charbonnier(r2: torch.Tensor, eps: float = 0.02) -> torch.Tensor:
    return torch.sqrt(r2 + eps * eps) - eps


def fit_landmarks(model, landmarks: list[np.ndarray], sizes: list[tuple[int, int]], *, iters: int = 400,
                  w_id: float = 2e-3, w_exp: float | None = None, share_expression: bool = False,
                  focal: float | None = None, share_focal: bool = False, offsets: np.ndarray | None = None,
                  frozen_expr=(), slide_contour: bool = False, point_weights=None, progress=None) -> LandmarkFit:
    """Fit ``model`` (a :class:`mi_lego.face.FaceModel`) to 68-point ``landmarks`` (P arrays (68, 2),
    pixels) of P photos of one person (sizes (W, H)). One identity; expression, pose and focal
    length per photo (``share_expression``: one expression; ``focal``: fixed focal, pixels;
    ``share_focal``: one focal length for every photo, which needs photos of one size: one camera).
    ``offsets`` (68, 3) model units: added to the landmark vertices before projection (the dlib /
    ICT definition gap, :mod:`.landmark_offsets`); the reported RMS is against the offset points.
    ``w_exp``: the L1 expression prior's weight (None: :data:`EXPRESSION_PRIOR`); ``frozen_expr``:
    expression indices held at 0 (e.g. :func:`gaze_indices`, which 68 landmarks do not see).
    ``slide_contour``: the jaw contour slides along the face's outline (:class:`ContourSlider`).
    ``point_weights``: None, or P arrays (68,) multiplying :func:`landmark_weights` per photo (0 leaves
    a point out, e.g. one :func:`.detect.off_skin_contour` flags)."""
    if w_exp is None:
        w_exp = EXPRESSION_PRIOR
    P = len(landmarks)
    if share_focal and len(set(map(tuple, sizes))) > 1:
        raise ValueError(f"share_focal needs photos of one size (one camera); got sizes {sorted(set(map(tuple, sizes)))}")
    lm_idx = model.landmarks
    nb = model.neutral[lm_idx].double()  # (68, 3)
    if offsets is not None:
        nb = nb + torch.as_tensor(offsets, dtype=torch.float64)
    Bi = model.identity_basis.reshape(model.n_identity, -1, 3)[:, lm_idx].double()
    Be = model.expression_basis.reshape(model.n_expression, -1, 3)[:, lm_idx].double()
    tgt = [torch.as_tensor(l, dtype=torch.float64) for l in landmarks]
    slider = ContourSlider(model) if slide_contour else None
    if slider is not None:
        ridx = torch.as_tensor(slider.region)
        nr = model.neutral[ridx].double()
        Bir = model.identity_basis.reshape(model.n_identity, -1, 3)[:, ridx].double()
        Ber = model.expression_basis.reshape(model.n_expression, -1, 3)[:, ridx].double()
    eyes = torch.tensor([float(np.linalg.norm(l[36:42].mean(0) - l[42:48].mean(0))) for l in landmarks],
                        dtype=torch.float64)
    ws = [landmark_weights().double() * (1.0 if point_weights is None else torch.as_tensor(point_weights[p],
                                                                                         dtype=torch.float64))
          for p in range(P)]
    eye3 = float(torch.linalg.norm(nb[36:42].mean(0) - nb[42:48].mean(0)))
    f0 = [float(focal) if focal else FOCAL_PRIOR * max(W, H) for (W, H) in sizes]
    cxy = [(W / 2.0, H / 2.0) for (W, H) in sizes]
    t_init = []
    for p in range(P):
        z = f0[p] * eye3 / float(eyes[p])
        c = tgt[p][17:].mean(0)  # inner landmarks' centroid
        m3 = nb[17:].mean(0)
        t_init.append([float((c[0] - cxy[p][0]) * z / f0[p] - m3[0]), float(-(c[1] - cxy[p][1]) * z / f0[p] - m3[1]),
                       -z - float(m3[2])])
    ident = torch.zeros(model.n_identity, dtype=torch.float64, requires_grad=True)
    expr = torch.zeros(1 if share_expression else P, model.n_expression, dtype=torch.float64, requires_grad=True)
    rvec = torch.zeros(P, 3, dtype=torch.float64, requires_grad=True)
    t = torch.tensor(t_init, dtype=torch.float64, requires_grad=True)
    logf = torch.tensor([math.log(x) for x in f0[:1 if share_focal else P]], dtype=torch.float64,
                        requires_grad=focal is None)
    logf0 = torch.tensor([math.log(FOCAL_PRIOR * max(W, H)) for (W, H) in sizes], dtype=torch.float64)

    def loss_fn(stage: int):
        pts = nb + torch.einsum("k,kvc->vc", ident, Bi)
        total = 0.0
        per = []
        for p in range(P):
            e = expr[0 if share_expression else p]
            v = pts + torch.einsum("k,kvc->vc", e, Be)
            fp = torch.exp(logf[0 if share_focal else p])
            uv = project(to_camera(v, rvec[p], t[p]), fp, *cxy[p])
            if slider is not None:
                vcr = to_camera(nr + torch.einsum("k,kvc->vc", ident, Bir) + torch.einsum("k,kvc->vc", e, Ber),
                                rvec[p], t[p])
                uv = slider.apply(uv, vcr, lambda x: project(x, fp, *cxy[p]), tgt[p])
            r2 = ((uv - tgt[p]) ** 2).sum(-1) / eyes[p] ** 2
            per.append(r2.detach())
            total = total + (ws[p] * _charbonnier(r2)).sum() / ws[p].sum()
        total = total / P
        if focal is None:
            total = total + 1e-3 * (((logf - logf0[:len(logf)]) / FOCAL_LOG_SD) ** 2).mean()
        if stage:
            total = total + w_id * (ident ** 2).mean() + w_exp * expr.abs().mean()
        return total, per

    rigid = [rvec, t] + ([logf] if focal is None else [])
    opt = torch.optim.Adam(rigid, lr=0.02)
    n_rigid = max(iters // 4, 1)
    for i in range(iters):
        if i == n_rigid:
            opt = torch.optim.Adam([{"params": rigid, "lr": 0.01}, {"params": [ident, expr], "lr": 0.05}])
        opt.zero_grad()
        loss, _ = loss_fn(int(i >= n_rigid))
        loss.backward()
        opt.step()
        with torch.no_grad():
            expr.clamp_(0.0, 1.0)
            expr[:, list(frozen_expr)] = 0.0
            ident.clamp_(-4.0, 4.0)
        if progress is not None:
            progress(1)
    with torch.no_grad():
        _, per = loss_fn(1)
    rms_eye = np.array([float(torch.sqrt(r.mean())) for r in per])
    cams = [Camera(rvec[p].detach().numpy().copy(), t[p].detach().numpy().copy(),
                   float(torch.exp(logf[0 if share_focal else p].detach())), cxy[p][0], cxy[p][1], tuple(sizes[p]))
            for p in range(P)]
    ex = expr.detach().numpy()
    if share_expression:
        ex = np.repeat(ex, P, axis=0)
    return LandmarkFit(ident.detach().numpy().copy(), ex.copy(), cams, rms_eye * eyes.numpy(), rms_eye)
