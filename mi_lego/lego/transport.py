"""Carrying a target's own surface detail onto its stylized face.

MAGE (or the fit) encodes a target into face-model coefficients ``c``, and ``D_T(c)`` is the
stylized face in the template's topology. What the coefficients cannot express (0.6-0.8 % of
the diagonal on the Table 1 benchmark with MAGE alone, 0.03-0.22 % with ``mage+fit``) is lost:
the output is the style applied to the target's *projection* onto the model, not to the target.
:func:`carry_detail` puts it back:

    out = S(c) + (D_T(c) - D_S(c)),    S(c) = the encoded face moved onto the target's surface,

the encoded face being the face model's ``face(c)`` on its own topology, else ``D_S(c)``
(:func:`mi_lego.lego.stylize.encoded_face`). ``S(c)`` moves each template vertex along its
normal by the target's own offset from the encoded face, read from the target's *vertices* (or a
cloud's points), which lie on the true surface whatever the triangles between them do: each gives
its signed distance to the encoded face at its closest point there, and a Gaussian of the targets'
spacing spreads those offsets onto the template. Reading the target's *triangles* instead
(``source="facets"``: a ray along the normal onto them) follows a coarse remesh's chords, which
cut the true surface by up to 0.57 % of the diagonal around the eyes and nose (docs/lego.md
section 7). The style displacement ``D_T(c) - D_S(c)`` is unchanged (so
Table 1's style fraction is too); the identity is the target's own surface wherever the target
has one near the encoded face, fading back to it where it has none (a cropped scan, holes).
Vertices behind the skin (eyeballs, teeth, mouth socket) follow the skin vertex nearest to them,
so they keep their place under the lids and lips.

Units: everything in the face model's normalised frame (the fit's ``to_model_frame``), whose
head diagonal is about 2.0; distances given as fractions of the template's diagonal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

#: Full detail where the target's surface lies within NEAR of the fitted face, none beyond
#: FAR (fractions of the template's bounding-box diagonal; MAGE's mean encoding error on the
#: benchmark is about 0.007).
NEAR, FAR = 0.015, 0.04
#: Neighbours of the local surface fit for point-cloud targets (chosen on validation faces, seed
#: 5000, 5k-point clouds: GT surface error 0.183 % at 12 against 0.214 % at 24 and worse beyond).
PLANE_K = 12
#: Reach of the vertex carry, in target spacings h (Gaussian of width h; chosen on validation
#: faces, seed 5000).
VERTEX_REACH = 2.0
#: At most this many target vertices per template vertex (a 2 h disc holds about 13).
VERTEX_K = 32


@dataclass
class Detail:
    """What :func:`carry_detail` did: ``weight`` float32 (N,) in [0, 1] per template vertex
    (1: the target's surface, 0: the fitted face), ``distance`` float32 (N,) normalised units from
    the fitted face to the target's surface (the interpolated offset's size with the vertex carry;
    along the normal or to the closest point with the facet carry; inf: none), ``skin`` bool (N,)."""

    weight: np.ndarray
    distance: np.ndarray
    skin: np.ndarray

    @property
    def coverage(self) -> float:
        """Share of skin vertices that took (some) detail from the target."""
        return float((self.weight[self.skin] > 0).mean()) if self.skin.any() else 0.0


def _ray_distance(origins: np.ndarray, dirs: np.ndarray, verts: np.ndarray, faces: np.ndarray,
                  max_dist: float) -> np.ndarray:
    """Signed distance (N,) along ``dirs`` from ``origins`` to the nearest hit of the mesh in either
    direction within ``max_dist`` (inf: none). Mitsuba's ``ray_intersect`` on the CPU variant."""
    import drjit as dr

    from ..render.backend import use_variant

    mi = use_variant()
    mesh = mi.Mesh("target", vertex_count=len(verts), face_count=len(faces), has_vertex_normals=False,
                   has_vertex_texcoords=False)
    params = mi.traverse(mesh)
    params["vertex_positions"] = dr.ravel(mi.Point3f(*[np.ascontiguousarray(verts[:, k], np.float32) for k in range(3)]))
    params["faces"] = mi.UInt32(np.ascontiguousarray(faces, np.uint32).ravel())
    params.update()
    scene = mi.load_dict({"type": "scene", "target": mesh})
    # each ray starts a little behind its origin, so a surface through the origin itself (t = 0,
    # which a ray starting on it can miss) is found in both directions
    eps = 1e-3 * max_dist
    best = np.full(len(origins), np.inf)
    for sign in (1.0, -1.0):
        start = origins - sign * eps * dirs
        o = mi.Point3f(*[np.ascontiguousarray(start[:, k], np.float32) for k in range(3)])
        d = mi.Vector3f(*[np.ascontiguousarray(sign * dirs[:, k], np.float32) for k in range(3)])
        ray = mi.Ray3f(o, d)
        ray.maxt = float(max_dist + eps)
        t = np.asarray(scene.ray_intersect_preliminary(ray).t, np.float64) - eps
        hit = np.isfinite(t) & (np.abs(t) <= max_dist)
        better = hit & (np.abs(t) < np.abs(best))
        best[better] = sign * t[better]
    return best


def _cloud_distance(origins: np.ndarray, dirs: np.ndarray, points: np.ndarray, max_dist: float) -> np.ndarray:
    """Signed distance (N,) along ``dirs`` to a moving-least-squares surface of a point cloud: a
    quadratic height field over the plane of the :data:`PLANE_K` points nearest each origin
    (a plane alone misses the curvature between sparse points). inf where the cloud is farther
    than ``max_dist`` or the surface is parallel to the ray."""
    from scipy.spatial import cKDTree

    k = min(PLANE_K, len(points))
    d, idx = cKDTree(points).query(origins, k=k)
    nb = points[idx] - origins[:, None]                 # (N, K, 3), origin-centred
    c = nb.mean(axis=1)
    cov = np.einsum("nki,nkj->nij", nb - c[:, None], nb - c[:, None])
    frame = np.linalg.eigh(cov)[1][:, :, ::-1]         # columns: tangent u, tangent v, normal (smallest)
    loc = np.einsum("nki,nij->nkj", nb, frame)          # (N, K, 3) in (u, v, h)
    u, v, h = loc[..., 0], loc[..., 1], loc[..., 2]
    A = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=-1)  # (N, K, 6)
    ata = np.einsum("nki,nkj->nij", A, A) + 1e-10 * np.eye(6)
    coef = np.linalg.solve(ata, np.einsum("nki,nk->ni", A, h)[..., None])[..., 0]
    # the ray o + t d in the local frame: (t du, t dv, t dh); solve h(t du, t dv) = t dh by Newton
    dl = np.einsum("ni,nij->nj", dirs, frame)
    t = np.zeros(len(origins))
    for _ in range(4):
        uu, vv = t * dl[:, 0], t * dl[:, 1]
        f = coef[:, 0] + coef[:, 1] * uu + coef[:, 2] * vv + coef[:, 3] * uu * uu + coef[:, 4] * uu * vv \
            + coef[:, 5] * vv * vv - t * dl[:, 2]
        df = (coef[:, 1] + 2 * coef[:, 3] * uu + coef[:, 4] * vv) * dl[:, 0] \
            + (coef[:, 2] + coef[:, 4] * uu + 2 * coef[:, 5] * vv) * dl[:, 1] - dl[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = t - np.where(np.abs(df) > 0.3, f / df, np.nan)
    ok = np.isfinite(t) & (np.abs(dl[:, 2]) > 0.3) & (d[:, 0] <= max_dist) & (np.abs(t) <= max_dist)
    return np.where(ok, t, np.inf)


def skin_mask(points: torch.Tensor, model) -> np.ndarray:
    """bool (N,): template points whose nearest face-model vertex is on the skin (not an eyeball,
    tooth or socket). ``points`` float32 (N, 3), the template at the neutral face."""
    from scipy.spatial import cKDTree

    from ..face.model import FACE_SURFACE_VERTS

    _, i = cKDTree(model.neutral.numpy()).query(np.asarray(points, np.float64))
    return i < FACE_SURFACE_VERTS


def _vertex_offsets(p: np.ndarray, nv: np.ndarray, base: np.ndarray, faces: np.ndarray, skin_faces: np.ndarray,
                    target_verts: np.ndarray, max_dist: float) -> np.ndarray:
    """Signed offset (N,) along the normals ``nv`` of the template points ``p`` (the valid vertices
    of ``base``), interpolated from the target's *vertices* (inf where no target vertex is near).

    Each target vertex, which lies on the true surface whatever its triangles do, gives its signed
    distance to ``base`` (the sign of its closest ``base`` triangle's normal); those offsets, kept
    where the closest point is on a skin triangle, within ``max_dist`` and not past ``base``'s
    border, are spread onto the template points with Gaussian weights of width h (the targets'
    median spacing) within :data:`VERTEX_REACH` h, from points whose triangle faces the same way
    (so the two lips, or a lid and its eyeball, do not mix)."""
    from scipy.spatial import cKDTree

    from ..mesh.ops import face_normals
    from ..mesh.registration import closest_points

    d2, fi, bary = closest_points(target_verts, base, faces)
    cp = np.einsum("nk,nkd->nd", bary, base[faces[fi]])
    fn = face_normals(torch.from_numpy(base)[None], torch.from_numpy(faces))[0].numpy()[fi]
    r = np.sqrt(d2)
    along = ((target_verts - cp) * fn).sum(1)
    # the distance itself, signed: over a convex edge or corner (the nose tip) the closest point is
    # on it and the offset leaves it between the triangles' normals; past base's border it leaves
    # tangentially (|along| << r), and that vertex is not over the face
    off = np.where(along < 0, -r, r)
    keep = skin_faces[fi] & (r <= max_dist) & (np.abs(along) >= 0.5 * r - 1e-3 * max_dist)
    out = np.full(len(p), np.inf)
    if keep.sum() < 2:
        return out
    cp, fn, off = cp[keep], fn[keep], off[keep]
    tree = cKDTree(cp)
    h = float(np.median(tree.query(cp, 2)[0][:, 1]))
    h = max(h, 1e-6 * max_dist)
    dd, j = tree.query(p, k=min(VERTEX_K, len(cp)), distance_upper_bound=VERTEX_REACH * h)
    dd, j = dd.reshape(len(p), -1), j.reshape(len(p), -1)
    near = np.isfinite(dd)
    j = np.where(near, j, 0)
    w = np.where(near & ((fn[j] * nv[:, None]).sum(-1) > 0.5), np.exp(-(dd * dd) / (2 * h * h)), 0.0)
    wsum = w.sum(1)
    num = (w * off[j]).sum(1)
    has = wsum > 1e-12
    out[has] = num[has] / wsum[has]
    return out


def carry_detail(stylized: torch.Tensor, base: torch.Tensor, faces: torch.Tensor | np.ndarray,
                 target_verts: np.ndarray, target_faces: np.ndarray | None, skin: np.ndarray,
                 near: float = NEAR, far: float = FAR, source: str = "vertices") -> tuple[torch.Tensor, Detail]:
    """``S(c) + (stylized - base)``: the stylized face with the target's own surface.

    Args:
        stylized: float32 (N, 3) the stylized face on the template; base: float32 (N, 3) the
            unstylized face it differs from by the style (the encoded face, or ``D_S(c)``).
        faces: int (F, 3) the template's triangles (for the normals of ``base``).
        target_verts: float (M, 3) the target in the same (normalised model) frame;
            target_faces: int (F', 3), or None for a point cloud.
        skin: bool (N,) from :func:`skin_mask`.
        near, far: full detail within ``near``, none beyond ``far`` (fractions of the diagonal
            of ``base``), smooth in between.
        source: ``"vertices"`` (default): the detail is read from the target's vertices or points
            (:func:`_vertex_offsets`); ``"facets"``: from its surface, shooting each template
            vertex along its normal onto the target's triangles (Mitsuba's ray tracer; a local
            quadratic fit for a cloud). The facets follow a coarse remesh's chords, which cut the
            true surface (docs/lego.md section 7).
    Returns the float32 (N, 3) stylized face with detail and a :class:`Detail` record.
    """
    from ..mesh.ops import vertex_normals

    if source not in ("vertices", "facets"):
        raise ValueError(f"carry_detail: source must be 'vertices' or 'facets', not {source!r}")
    b = base.detach().double().numpy()
    s = stylized.detach().double().numpy()
    tv = np.asarray(target_verts, np.float64)
    if not (np.isfinite(tv).all() and len(tv) >= 3):
        raise ValueError("carry_detail: the target needs >= 3 finite vertices")
    diag = float(np.linalg.norm(b.max(0) - b.min(0)))
    lo, hi = near * diag, far * diag
    tri = np.asarray(faces, np.int64)
    n = vertex_normals(torch.from_numpy(b).float()[None], torch.as_tensor(tri, dtype=torch.long))[0]
    n = n.double().numpy()
    valid = skin & (np.linalg.norm(n, axis=1) > 0.5)
    dist = np.full(len(b), np.inf)
    move = np.zeros_like(b)                              # onto the target's surface, before fading
    if valid.any():
        p, nv = b[valid], n[valid]
        if source == "vertices":
            used = tv
            if target_faces is not None and len(target_faces):   # a crop's unreferenced vertices are no surface
                used = tv[np.unique(np.asarray(target_faces, np.int64))]
            t = _vertex_offsets(p, nv, b, tri, np.asarray(skin, bool)[tri].all(1), used, hi)
            dist[valid] = np.abs(t)
            move[valid] = np.where(np.isfinite(t), t, 0.0)[:, None] * nv
        elif target_faces is not None and len(target_faces):
            from ..mesh.registration import closest_points

            tf = np.asarray(target_faces, np.int64)
            t = _ray_distance(p, nv, tv, tf, hi)
            d2, fi, bary = closest_points(p, tv, tf)
            closest = np.einsum("nk,nkd->nd", bary, tv[tf[fi]])
            dc = np.sqrt(d2)
            # along the normal unless that hit is far beyond the closest point (a ray grazing a
            # seam such as the lip line finds the other lip): then the closest point
            ray = np.isfinite(t) & (np.abs(t) <= 1.5 * dc + 2e-3 * diag)
            dist[valid] = np.where(ray, np.abs(t), dc)
            move[valid] = np.where(ray[:, None], np.where(np.isfinite(t), t, 0.0)[:, None] * nv, closest - p)
        else:
            t = _cloud_distance(p, nv, tv, hi)
            dist[valid] = np.abs(t)
            move[valid] = np.where(np.isfinite(t), t, 0.0)[:, None] * nv
    a = dist
    t = np.clip((hi - a) / max(hi - lo, 1e-12), 0.0, 1.0)
    w = np.where(np.isfinite(a), t * t * (3 - 2 * t), 0.0)   # smoothstep: C1 fade between near and far
    off = w[:, None] * move
    rest = ~valid
    if rest.any() and valid.any():  # eyeballs, teeth, sockets: follow the nearest skin vertex
        from scipy.spatial import cKDTree

        _, j = cKDTree(b[valid]).query(b[rest])
        off[rest] = off[valid][j]
    out = torch.from_numpy((b + off + (s - b)).astype(np.float32))
    return out, Detail(w.astype(np.float32), dist.astype(np.float32), np.asarray(skin, bool))


def same_topology(target_verts: np.ndarray, target_faces: np.ndarray | None, faces, n_verts: int) -> bool:
    """True when the target is a mesh of the template's own topology (``n_verts`` vertices and the
    same triangle list ``faces``), so its vertices *are* the correspondence: no projection."""
    f = np.asarray(faces)
    return (target_faces is not None and len(target_verts) == n_verts
            and np.shape(target_faces) == f.shape and np.array_equal(np.asarray(target_faces), f))


def with_detail(stylized: torch.Tensor, base: torch.Tensor, faces, target_verts: np.ndarray,
                target_faces: np.ndarray | None, skin: np.ndarray, near: float = NEAR,
                far: float = FAR) -> tuple[torch.Tensor, Detail]:
    """:func:`carry_detail` (from the target's vertices or points), or for a target of the
    template's own topology (:func:`same_topology`) exactly ``target + (stylized - base)``.
    Arguments as for :func:`carry_detail`; the target is in the normalised model frame."""
    if same_topology(target_verts, target_faces, faces, len(base)):
        tv = torch.as_tensor(np.asarray(target_verts, np.float32))
        n = len(tv)
        return (tv + (stylized - base).detach().float(),
                Detail(np.ones(n, np.float32), np.zeros(n, np.float32), np.asarray(skin, bool)))
    return carry_detail(stylized, base, faces, target_verts, target_faces, skin, near, far)
