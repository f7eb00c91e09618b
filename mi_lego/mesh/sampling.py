"""Surface samplers: the one place that draws random points on a mesh.

- :func:`sample_surface` (torch): area-uniform barycentric samples ``(face_idx, bary)`` of
  one mesh, to evaluate on any posed copy (:func:`mi_lego.mesh.ops.interpolate_barycentric`);
  the networks' training data.
- :func:`surface_samples` (numpy): points (and their faces, optionally the faces' normals)
  by one of three random streams, chosen explicitly per call site so that each keeps its
  numbers: ``"torch"`` (:func:`sample_surface` with ``torch.Generator(seed)``), ``"numpy"``
  (``numpy.random.default_rng(seed)``), ``"trimesh"`` (``trimesh.sample.sample_surface``).
  A point cloud (``faces=None``) gives a seeded subset of its points for every method.
- :func:`sample_points`: ``n`` points on a validated mesh (the ``points`` remeshing variant).

All three warp uniform pairs to a triangle by the square-root rule (Osada et al. 2002).
"""

from __future__ import annotations

import numpy as np
import torch

from .ops import face_areas

SAMPLE_METHODS = ("torch", "numpy", "trimesh")


def sample_surface(verts: torch.Tensor, faces: torch.Tensor, n: int,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-uniform random points on one mesh, as barycentric coordinates.

    Args:
        verts: float32 (V, 3) (the mesh whose areas weight the faces).
        faces: int64 (F, 3).
        n: number of points.
        generator: a seeded ``torch.Generator`` for reproducible samples.
    Returns:
        ``face_idx: int64 (n,)`` and ``bary: float32 (n, 3)`` (non-negative, rows sum to 1).
        Evaluate on any posed copy of the mesh with :func:`interpolate_barycentric`.
    """
    verts = torch.as_tensor(verts).detach()
    if verts.ndim == 3:
        verts = verts[0]
    areas = face_areas(verts, faces)[0].to(torch.float64)
    if not torch.isfinite(areas).all() or areas.sum() <= 0:
        raise ValueError("sample_surface: mesh has no area (empty, degenerate or NaN)")
    face_idx = torch.multinomial(areas, n, replacement=True, generator=generator)
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64)
    # Square-root warp: uniform on the triangle (Osada et al. 2002).
    su = u[:, 0].sqrt()
    bary = torch.stack([1 - su, su * (1 - u[:, 1]), su * u[:, 1]], dim=1)
    return face_idx, bary.to(torch.float32)


def _subset(v: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return v if len(v) <= n else v[rng.choice(len(v), n, replace=False)]


def surface_samples(verts, faces, n: int, seed: int = 0, method: str = "numpy", normals: bool = False):
    """``n`` area-uniform random points on a mesh, or a seeded subset of a point cloud.

    Args:
        verts: float (V, 3); faces: int (F, 3), or None for a point cloud (then at most ``n``
            of its points, drawn without replacement by ``numpy.random.default_rng(seed)``).
        method: the random stream (:data:`SAMPLE_METHODS`, see the module docstring).
        normals: also return the unit normals of the sampled faces (``"trimesh"``: trimesh's
            face normals; ``"torch"`` / ``"numpy"``: :func:`mi_lego.mesh.ops.face_normals` in
            float64).
    Returns ``(points float64 (n, 3), face_idx int64 (n,) | None)``, plus ``normals float64
    (n, 3) | None`` with ``normals=True``. A mesh without area falls back to the subset of its
    vertices for ``"numpy"`` and raises ``ValueError`` for the others.
    """
    if method not in SAMPLE_METHODS:
        raise ValueError(f"method must be one of {SAMPLE_METHODS}, got {method!r}")
    v = np.asarray(verts, np.float64)
    rng = np.random.default_rng(seed)
    if faces is None:
        return (_subset(v, n, rng), None, None) if normals else (_subset(v, n, rng), None)
    nrm = None
    if method == "trimesh":
        import trimesh

        m = trimesh.Trimesh(v, np.asarray(faces), process=False)
        pts, fi = trimesh.sample.sample_surface(m, int(n), seed=int(seed))
        pts, fi = np.asarray(pts), np.asarray(fi, np.int64)
        if normals:
            nrm = np.asarray(m.face_normals[fi])
    elif method == "torch":
        f = np.asarray(faces)
        g = torch.Generator().manual_seed(int(seed))
        fi, bary = sample_surface(torch.from_numpy(v).float(), torch.from_numpy(f), int(n), generator=g)
        fi, bary = fi.numpy(), bary.double().numpy()
        pts = np.einsum("nk,nkd->nd", bary, v[f[fi]])
    else:
        f = np.asarray(faces)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        if not area.sum() > 0:
            return (_subset(v, n, rng), None, None) if normals else (_subset(v, n, rng), None)
        fi = rng.choice(len(f), n, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        pts = (1 - r1)[:, None] * a[fi] + (r1 * (1 - r2))[:, None] * b[fi] + (r1 * r2)[:, None] * c[fi]
    if normals and nrm is None:
        from .ops import face_normals

        nrm = face_normals(torch.from_numpy(v), torch.from_numpy(np.asarray(faces)))[0].numpy()[fi]
    return (pts, fi, nrm) if normals else (pts, fi)


def sample_points(verts: np.ndarray, faces: np.ndarray, n: int = 5000, seed: int = 0) -> np.ndarray:
    """``n`` area-uniform points on the surface: float32 (n, 3). Seeded (``"trimesh"`` stream)."""
    from .io import validate_mesh

    validate_mesh(verts, faces)
    return surface_samples(verts, faces, n, seed, "trimesh")[0].astype(np.float32)
