"""Where on the exemplar each point of a target reads the style: a landmark-attached warp.

D_T's style is a field on the template, ``s(x) = D_T(x, z) - D_S(x, z)``. Reading it at the
template point ``x`` that a target vertex corresponds to by index (the naive transfer) gives
every face the exemplar's displacement *of the same vertex*, wherever that vertex sits on the
target. A style is sculpted in space, though: a bigger eye is a bigger eye where this face's eye
is. :class:`LandmarkWarp` reads the field where the target's surface lands on the exemplar once the
two are aligned by their 68 landmarks:

1. ``p = v + sum_l w_l(v) (L_S[l] - L_T[l])``: every skin point ``v`` of the target surface moves
   by the landmark offsets between exemplar (``L_S``) and target (``L_T``), Gaussian weights of
   width :data:`SIGMA` over the distance to each landmark, normalised (the nearest landmarks
   dominate; far from every landmark the nearest one still carries the point);
2. both that point and the exemplar's source face ``M_S = D_S(z_ref)`` are opened at the jaw by
   :data:`JAW` of D_S's jawOpen displacement (so the touching lips are apart, and a point of the
   upper lip does not read the lower lip's style);
3. ``x* =`` the template point under the closest point of the opened ``M_S``'s skin (barycentric);
   the style is ``s(x*)``. Vertices off the skin (eyeballs, teeth, mouth socket) keep ``s(x)``.

Validation (``results/transfer_rules.md``, seed 5000, never Table 1's faces): reading the
exemplar's offset this way gives style fraction 0.801 against the vertex offset's 0.792 (7 of 8
styles above it). Units: the face model's normalised frame throughout.
"""

from __future__ import annotations

import numpy as np
import torch

#: Width of the landmark weights (normalised units; 0.04 / 0.05 / 0.06 / 0.08 gave 0.801 / 0.801 /
#: 0.801 / 0.798 on the validation faces).
SIGMA = 0.05
#: How far the jaw is opened (of D_S's jawOpen = 1 displacement) for the closest-point query.
JAW = 0.3


def _jaw_field(ds, points: torch.Tensor, model) -> torch.Tensor:
    """D_S's jawOpen displacement at ``points`` (N, 3) for the mean identity: float32 (N, 3)."""
    from .finetune import jaw_latent

    with torch.no_grad():
        z0 = ds.latent(torch.zeros(1, model.n_identity), torch.zeros(1, model.n_expression))
        d = ds.deform_points(points, torch.cat([z0 + jaw_latent(ds, model)[None], z0]))
    return d[0] - d[1]


class LandmarkWarp:
    """The landmark-attached correspondence of one style on one output template.

    Args:
        ds: the D_S the style was fine-tuned from (eval). model: ``FaceModel("head")``.
        identity_ref, expression_ref: the exemplar's coefficients (float32 (1, n_id), (1, n_exp)).
        points, faces: the output template (float32 (N, 3) on the mean face, int64 (F, 3)).
        skin: bool (N,) the template's skin vertices (:func:`mi_lego.lego.transport.skin_mask`).
    Built once per style and template; :meth:`__call__` maps a target surface to template points.
    """

    def __init__(self, ds, model, identity_ref: torch.Tensor, expression_ref: torch.Tensor, points: torch.Tensor,
                 faces, skin: np.ndarray, sigma: float = SIGMA, jaw: float = JAW):
        from .transport import skin_mask

        self.sigma, self.jaw = float(sigma), float(jaw)
        self.points = points.detach().float()
        self.skin = np.asarray(skin, bool)
        head = model.neutral.float()
        with torch.no_grad():
            ms = ds.deform_points(head, ds.latent(identity_ref.float(), expression_ref.float()))[0]
        hskin = skin_mask(head, model)
        F = model.faces.numpy()
        self.head = head.numpy().astype(np.float64)
        self.src_faces = F[hskin[F].all(1)].astype(np.int64)
        self.src = (ms + self.jaw * _jaw_field(ds, head, model)).numpy().astype(np.float64)  # opened M_S
        self.lm_s = ms.numpy()[model.landmarks.numpy()].astype(np.float64)
        self.jaw_t = (self.jaw * _jaw_field(ds, self.points, model)).numpy().astype(np.float64)
        self.lm_bary = _locate(head[model.landmarks].numpy(), self.points.numpy(), faces)

    def landmarks(self, surface: np.ndarray) -> np.ndarray:
        """The 68 landmarks of a target surface on this template: float64 (68, 3)."""
        idx, w = self.lm_bary
        return np.einsum("nk,nkd->nd", w, np.asarray(surface, np.float64)[idx])

    def __call__(self, surface: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Template points ``x*`` float32 (N, 3) at which each vertex of ``surface`` (N, 3), the
        target's surface on this template, reads the style (``x`` itself off the skin)."""
        from ..mesh.registration import closest_points

        s = np.asarray(surface.detach().numpy() if torch.is_tensor(surface) else surface, np.float64)
        if s.shape != (len(self.points), 3) or not np.isfinite(s).all():
            raise ValueError(f"surface must be finite, shape ({len(self.points)}, 3), got {s.shape}")
        v = np.nonzero(self.skin)[0]
        lm_t = self.landmarks(s)
        d2 = ((s[v][:, None, :] - lm_t[None]) ** 2).sum(-1)
        w = np.exp(-(d2 - d2.min(1, keepdims=True)) / (2 * self.sigma ** 2))
        p = s[v] + (w / w.sum(1, keepdims=True)) @ (self.lm_s - lm_t) + self.jaw_t[v]
        _, tri, bc = closest_points(p, self.src, self.src_faces)
        out = self.points.numpy().astype(np.float64).copy()
        out[v] = np.einsum("nk,nkd->nd", bc, self.head[self.src_faces[tri]])
        return torch.from_numpy(out.astype(np.float32))


def _locate(q: np.ndarray, points: np.ndarray, faces) -> tuple[np.ndarray, np.ndarray]:
    """Where template points ``q`` (K, 3) lie on a template: (corner indices int64 (K, 3),
    barycentric weights float64 (K, 3)); the nearest vertex for a point template."""
    from ..mesh.registration import closest_points

    f = np.asarray(faces.numpy() if torch.is_tensor(faces) else faces, np.int64)
    pts = np.asarray(points, np.float64)
    q = np.asarray(q, np.float64)
    if len(f) == 0:
        from scipy.spatial import cKDTree

        i = cKDTree(pts).query(q)[1]
        return np.repeat(i[:, None], 3, 1), np.full((len(q), 3), 1 / 3)
    _, tri, bc = closest_points(q, pts, f)
    return f[tri], bc


def style_field(net, ds, identity: torch.Tensor, expression: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``s(x) = D_T(x, z) - D_S(x, z)`` float32 (B, N, 3) at points (N, 3) for coefficients (B, n_id), (B, n_exp)."""
    from .stylize import stylize

    return stylize(net, identity, expression, points) - stylize(ds, identity, expression, points)

