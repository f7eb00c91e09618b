"""Judges of a stylization that the fine-tune never optimises (Table 1).

Every judge compares meshes of the face model's ``head`` topology (11,248 vertices, the
normalised frame of ``docs/conventions.md``) vertex for vertex: a method's output, the
same pipeline's unstylized output, and the ground truth ``GT(T) = sculpt(T, recipe)``.
Errors are given in % of the target's bounding-box diagonal (about 2.0 normalised units).

- :func:`gt_error`: mean and 95th-percentile per-vertex error over the face, the moved
  region and the named regions (:func:`region_masks`);
- :func:`surface_error`: mean distance of the output's vertices to the GT *surface* (a
  point sliding along the surface costs nothing: the judge of shape alone, for methods whose
  correspondence differs from the face model's);
- :func:`style_fraction`: ``1 - mean|d_method - d_GT| / mean|d_GT|`` (1 perfect, 0 nothing);
- :func:`normal_error`: mean angle between vertex normals (degrees), the Toonify3D metric;
- :func:`expression_ratios` / :func:`lip_gaps`: is the stylized face still animated like D_S?

None of them uses an image encoder; the encoder scores (SP / IP) and ID[dlib] live in
:mod:`mi_lego.eval.scores` and :mod:`mi_lego.eval.dlib_id`.
"""

from __future__ import annotations

import numpy as np
import torch

#: Region radii (normalised units) around the landmark groups; cranium: above the brows by 0.08.
REGION_RADIUS = {"eyes": 0.06, "nose": 0.05, "mouth": 0.045, "jaw": 0.06}
#: The face region: the vertices the ``narrow`` region keeps (a prefix of ``head``).
FACE_VERTS = 6706
#: A vertex is "moved" by the style when |d_GT| exceeds this share of max |d_GT|.
MOVED_REL = 0.05


def region_masks(model) -> dict[str, np.ndarray]:
    """Vertex masks of the ``head`` template: bool (V,) each.

    ``surface`` (the head's skin, no eyeballs or teeth), ``face`` (the narrow face), and
    ``eyes``, ``nose``, ``mouth``, ``jaw`` (within :data:`REGION_RADIUS` of their landmarks,
    on the surface; jaw without the mouth), ``cranium`` (surface above the brows by 0.08).
    Computed on the mean face, so the regions are the same vertices for every identity.
    """
    from ..face.model import FACE_SURFACE_VERTS
    from scipy.spatial import cKDTree

    v = model.neutral.numpy().astype(np.float64)
    lm = v[model.landmarks.numpy()]
    g = model.landmark_groups
    V = len(v)
    surface = np.arange(V) < FACE_SURFACE_VERTS
    out = {"surface": surface, "face": np.arange(V) < FACE_VERTS}
    groups = {"eyes": g["eye_left"] + g["eye_right"], "nose": g["nose"], "mouth": g["mouth"], "jaw": g["jaw"]}
    for name, idx in groups.items():
        d, _ = cKDTree(lm[idx]).query(v)
        out[name] = surface & (d <= REGION_RADIUS[name])
    out["jaw"] &= ~out["mouth"]
    brow_y = lm[g["brow_left"] + g["brow_right"], 1].max()
    out["cranium"] = surface & (v[:, 1] > brow_y + 0.08)
    return out


def _np(x) -> np.ndarray:
    return (x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)).astype(np.float64)


def diagonal(verts) -> float:
    """Bounding-box diagonal of ``verts`` (V, 3) (normalised units)."""
    v = _np(verts)
    return float(np.linalg.norm(v.max(0) - v.min(0)))


def moved_mask(d_gt, surface: np.ndarray | None = None, rel: float = MOVED_REL) -> np.ndarray:
    """bool (V,): vertices the ground-truth style moves by more than ``rel`` x its largest move."""
    n = np.linalg.norm(_np(d_gt), axis=1)
    m = n > rel * n.max() if n.max() > 0 else np.zeros(len(n), bool)
    return m if surface is None else m & surface


def gt_error(out, gt, masks: dict[str, np.ndarray], diag: float) -> dict[str, float]:
    """Per-vertex distance of ``out`` to ``gt`` (both float (V, 3)), in % of ``diag``.

    Returns ``{"<mask>_mean": ..., "<mask>_p95": ...}`` for every mask in ``masks``
    (empty masks give NaN).
    """
    e = np.linalg.norm(_np(out) - _np(gt), axis=1) * (100.0 / diag)
    res = {}
    for name, m in masks.items():
        res[f"{name}_mean"] = float(e[m].mean()) if m.any() else float("nan")
        res[f"{name}_p95"] = float(np.percentile(e[m], 95)) if m.any() else float("nan")
    return res


def surface_error(out, gt, faces, mask: np.ndarray, diag: float) -> dict[str, float]:
    """Distance of the vertices ``out[mask]`` (float (V, 3)) to the surface of ``gt`` (float
    (V, 3), triangles ``faces`` int (F, 3)), in % of ``diag``: ``{"mean", "p95"}``.

    Unlike :func:`gt_error` it does not charge a vertex for sliding along the surface, so it
    judges the shape alone (libigl's exact point-to-triangle distance)."""
    from ..mesh.registration import closest_points

    d2 = closest_points(_np(out)[mask], _np(gt), _np(faces))[0]
    e = np.sqrt(d2) * (100.0 / diag)
    return {"mean": float(e.mean()), "p95": float(np.percentile(e, 95))}


def style_fraction(d_method, d_gt, mask: np.ndarray | None = None) -> float:
    """``1 - mean_v |d_method - d_GT| / mean_v |d_GT|`` over ``mask`` (all vertices if None).

    ``d_method``: float (V, 3) the method's output minus the same pipeline's unstylized output
    for the same input (so encoding error cancels); ``d_GT = GT(T) - T``. 1 is the exact
    style, 0 is doing nothing, below 0 moves the face away from the style.
    """
    dm, dg = _np(d_method), _np(d_gt)
    if mask is not None:
        dm, dg = dm[mask], dg[mask]
    den = np.linalg.norm(dg, axis=1).mean()
    if not den > 0:
        raise ValueError("style_fraction: the ground-truth style moves nothing (a recipe that moves no vertex)")
    return float(1.0 - np.linalg.norm(dm - dg, axis=1).mean() / den)


def normal_error(out, gt, faces, mask: np.ndarray | None = None) -> float:
    """Mean angle (degrees) between the vertex normals of ``out`` and ``gt`` (float (V, 3),
    same ``faces`` int (F, 3)), over ``mask``."""
    from ..mesh.ops import vertex_normals

    f = torch.as_tensor(_np(faces).astype(np.int64))
    na = vertex_normals(torch.as_tensor(_np(out))[None], f)[0]
    nb = vertex_normals(torch.as_tensor(_np(gt))[None], f)[0]
    cos = (na * nb).sum(-1).clamp(-1, 1).numpy()
    ang = np.degrees(np.arccos(cos))
    return float(ang[mask].mean() if mask is not None else ang.mean())


@torch.no_grad()
def expression_amplitude(net, identity: torch.Tensor, points: torch.Tensor, n_expression: int) -> np.ndarray:
    """Per blend shape k: ``sum_{c, v} |net(points, c, e_k) - net(points, c, 0)|`` over the N
    identities (float32 (N, n_id)) and the template ``points`` (V, 3). float64 (n_expression,)."""
    from ..lego.stylize import stylize

    N = identity.shape[0]
    base = stylize(net, identity, torch.zeros(N, n_expression), points)               # (N, V, 3)
    moved = stylize(net, identity.repeat_interleave(n_expression, 0), torch.eye(n_expression).repeat(N, 1),
                    points).reshape(N, n_expression, -1, 3)
    return (moved - base[:, None]).norm(dim=-1).sum(dim=(0, 2)).double().numpy()


def expression_ratios(net, ref, identity: torch.Tensor, points: torch.Tensor, n_expression: int,
                      ref_amplitude: np.ndarray | None = None) -> np.ndarray:
    """Per blend shape k: :func:`expression_amplitude` of ``net`` (D_T) over that of ``ref`` (D_S).

    ``points``: the template vertices to judge (V, 3), e.g. the face region. ``ref_amplitude``:
    ``ref``'s amplitude when already computed (it is the same for every style). Returns float64
    (n_expression,): 1 = the style keeps the expression's amplitude, < 1 damps it.
    """
    if ref_amplitude is None:
        ref_amplitude = expression_amplitude(ref, identity, points, n_expression)
    return expression_amplitude(net, identity, points, n_expression) / np.maximum(ref_amplitude, 1e-12)


@torch.no_grad()
def lip_gaps(net, identity: torch.Tensor, points: torch.Tensor, model,
             weights: tuple[float, ...] = (0.3, 0.6, 1.0)) -> np.ndarray:
    """Mean inner-lip gap (normalised units) of ``net(identity, jawOpen = w)`` over the N
    identities, for each ``w`` in ``weights``: float64 (len(weights),)."""
    from ..lego.stylize import mouth_opening, stylize

    out = []
    for w in weights:
        e = model.expression_vector({"jawOpen": float(w)})[None].expand(identity.shape[0], -1)
        out.append(float(mouth_opening(stylize(net, identity, e, points), model).mean()))
    return np.asarray(out)


def spearman(x, y) -> float:
    """Spearman rank correlation of two equal-length sequences (NaN pairs dropped)."""
    from scipy.stats import spearmanr

    a, b = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    return float(spearmanr(a[ok], b[ok]).statistic)
