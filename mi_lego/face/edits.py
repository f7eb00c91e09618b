"""Smooth local edits of a face beyond the face model's span.

One definition, used by the encoder's training data (random exaggerations of eyes, nose,
mouth, jaw) and by its validation (the nose edit of check 3).
"""

from __future__ import annotations

import torch

#: The validation edit: vertices within 0.15 (normalised units) of the nose tip, pushed 30%
#: outward with a smooth falloff.
NOSE_EDIT = {"landmark": 30, "radius": 0.15, "amount": 0.3}


def falloff(d: torch.Tensor, radius: float) -> torch.Tensor:
    """Wendland-style weight ``(1 - (d / r)^2)^2`` for d < r, else 0: C1-smooth, 1 at the centre."""
    t = (1 - (d / radius) ** 2).clamp_min(0)
    return t * t


def local_exaggeration(verts: torch.Tensor, center: torch.Tensor, radius: float, amount: float) -> torch.Tensor:
    """Push the vertices near ``center`` outward from their own centroid.

    Args:
        verts: float32 (B, V, 3) or (V, 3), normalised frame.
        center: float32 (B, 3) or (3,): the edit's centre (e.g. the nose tip).
        radius: influence radius (normalised units); amount: 0.3 = 30% outward at the centre.
    Returns:
        Edited verts, same shape: ``v + amount * w(|v - center|) * (v - c)``, where ``c`` is the
        weighted centroid of the affected vertices (behind the surface for a convex feature,
        so the feature grows; ``amount < 0`` shrinks it).
    """
    single = verts.ndim == 2
    v = verts[None] if single else verts
    c0 = center.reshape(-1, 1, 3).to(v)
    w = falloff((v - c0).norm(dim=-1), radius)  # (B, V)
    wsum = w.sum(dim=1, keepdim=True).clamp_min(1e-12)
    centroid = (w[..., None] * v).sum(dim=1, keepdim=True) / wsum[..., None]
    out = v + amount * w[..., None] * (v - centroid)
    return out[0] if single else out


def nose_exaggeration(verts: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
    """The validation edit :data:`NOSE_EDIT` on ``verts`` (B, V, 3) / (V, 3) with the model's landmarks."""
    v = verts[None] if verts.ndim == 2 else verts
    tip = v[:, landmarks[NOSE_EDIT["landmark"]]]
    out = local_exaggeration(v, tip, NOSE_EDIT["radius"], NOSE_EDIT["amount"])
    return out[0] if verts.ndim == 2 else out


def random_exaggerations(verts: torch.Tensor, landmarks: torch.Tensor, groups: dict[str, list[int]],
                         generator: torch.Generator, n_edits: int = 2, max_amount: float = 0.5) -> torch.Tensor:
    """Random smooth local edits of eyes, nose, mouth, jaw, brows: the encoder's non-3DMM shapes.

    Each face of the batch gets ``n_edits`` edits at random anchors, with radius U(0.08, 0.2)
    and amount U(-max_amount, max_amount). ``groups``: ``FaceModel.landmark_groups``.
    Returns float32 (B, V, 3).
    """
    v = verts[None] if verts.ndim == 2 else verts.clone()
    lm = v[:, landmarks]  # (B, 68, 3)
    anchors = {"nose": [30], "eye_left": groups["eye_left"], "eye_right": groups["eye_right"],
               "mouth": groups["mouth"], "jaw": [8, 5, 11], "brow": groups["brow_left"] + groups["brow_right"]}
    names = list(anchors)
    out = []
    for b in range(v.shape[0]):
        vb = v[b]
        for _ in range(n_edits):
            name = names[int(torch.randint(len(names), (1,), generator=generator))]
            idx = anchors[name]
            centre = lm[b, idx].mean(0)
            radius = 0.08 + 0.12 * float(torch.rand(1, generator=generator))
            amount = max_amount * (2 * float(torch.rand(1, generator=generator)) - 1)
            vb = local_exaggeration(vb, centre, radius, amount)
        out.append(vb)
    return torch.stack(out)


def radial_warp(verts: torch.Tensor, center: torch.Tensor, radius: float, scale: float = 0.0,
                offset=(0.0, 0.0, 0.0)) -> torch.Tensor:
    """A smooth warp around one point, not a recipe edit: ``v + w(|v - c|) (scale (v - c) + offset)``.

    Args:
        verts: float32 (V, 3), normalised frame; center: float32 (3,) (e.g. a landmark's position).
        radius: influence radius (normalised units; :func:`falloff`); scale: radial push
            (0.1 = 10 % outward at the centre); offset: float (3,) translation at the centre.
    Returns float32 (V, 3). The hand-made exemplar check of Table 1's method issue
    (:data:`HAND_WARPS`) uses it: a mechanism other than :func:`mi_lego.lego.exemplars.sculpt`.
    """
    c = torch.as_tensor(center, dtype=verts.dtype)
    w = falloff((verts - c).norm(dim=-1), radius)[:, None]
    return verts + w * (scale * (verts - c) + torch.as_tensor(offset, dtype=verts.dtype))


#: A "hand-sculpted" style: cheekbones pushed out and up-and-out-lifted outer eye corners, as
#: (iBUG landmark, radius, scale, offset) radial warps (the x offsets point away from the midline).
HAND_WARPS = ((1, 0.14, 0.105, (-0.03, 0.0, 0.0)), (15, 0.14, 0.105, (0.03, 0.0, 0.0)),
              (36, 0.07, 0.0, (0.0, 0.015, 0.0)), (45, 0.07, 0.0, (0.0, 0.015, 0.0)))


def hand_style(verts: torch.Tensor, landmarks: torch.Tensor, warps=HAND_WARPS) -> torch.Tensor:
    """:data:`HAND_WARPS` applied to a face ``verts`` float32 (V, 3) with landmark vertex indices
    ``landmarks`` int (68,): each warp centred at its landmark's position on *this* face."""
    v = verts.clone()
    centres = verts[landmarks]
    for lm, r, s, off in warps:
        c = centres[lm]
        o = torch.tensor(off, dtype=verts.dtype)
        if o[0] != 0:  # away from the midline whichever side the landmark is on
            o[0] = abs(float(o[0])) * (1.0 if float(c[0]) > 0 else -1.0)
        v = radial_warp(v, c, r, s, o)
    return v
