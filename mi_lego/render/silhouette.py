"""Primary-silhouette precomputation with an *opaque* viewpoint (no recompiles when cameras move).

Mitsuba's projective integrators call ``Mesh.precompute_silhouette(ScalarPoint3f)`` once
per view in every backward pass. The scalar viewpoint becomes a literal in the two
kernels it launches, so every new camera position (training jitter, close-ups following
a deforming face) compiles two new kernels per view: about 1 s per LeGO iteration and an
unbounded kernel cache. :func:`patch_integrator` swaps in the same computation with the
viewpoint as a Dr.Jit variable.

What it reproduces (checked against Mitsuba 3.9's C++ result by
``tests/render/test_silhouette.py``): directed edge ``i`` is edge ``i % 3`` of triangle
``i // 3`` (vertices ``f[k] -> f[(k+1) % 3]``); an edge is on the silhouette when it is a
boundary edge, or when its two faces' normals have opposite signs against the view
vector (each interior edge once, as the directed edge with the smaller index); its
weight is the angle it subtends at the viewpoint.
"""

from __future__ import annotations

import types

import numpy as np


def opposite_dedges(faces: np.ndarray) -> np.ndarray:
    """Opposite directed edge of each directed edge, uint32 (3F,); 0xFFFFFFFF on boundaries.

    ``faces``: int (F, 3). Directed edge ``3 f + k`` runs ``faces[f, k] -> faces[f, (k+1) % 3]``;
    its opposite runs the other way in the neighbouring triangle (for non-manifold edges one
    of the candidates is taken).
    """
    f = np.asarray(faces, dtype=np.int64)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    n = int(f.max()) + 1
    key = a * n + b
    rev = b * n + a
    order = np.argsort(key, kind="stable")
    pos = np.searchsorted(key[order], rev)
    pos = np.minimum(pos, len(key) - 1)
    found = key[order][pos] == rev
    out = np.full(len(key), 0xFFFFFFFF, dtype=np.uint64)
    out[found] = order[pos[found]]
    return out.astype(np.uint32)


def face_normals(pos, faces_flat):
    """Unnormalised face normals ``(p1 - p0) x (p2 - p0)``, flat (mi.Float 3F, xyz per face), of
    the mesh with positions ``pos`` (mi.Float 3V, detached) and faces ``faces_flat`` (mi.UInt32 3F)."""
    import drjit as dr
    import mitsuba as mi

    f = dr.arange(mi.UInt32, dr.width(faces_flat) // 3) * 3
    a, b, c = (dr.gather(mi.Point3f, pos, dr.gather(mi.UInt32, faces_flat, f + k)) for k in range(3))
    return dr.ravel(dr.cross(b - a, c - a))


def precompute_mesh_silhouette(mesh, faces_flat, opposite, viewpoint, normals=None):
    """(indices UInt32, weights Float) of ``mesh``'s silhouette edges seen from ``viewpoint``.

    ``faces_flat``: mi.UInt32 (3F,), ``opposite``: mi.UInt32 (3F,) from
    :func:`opposite_dedges`, ``viewpoint``: opaque mi.Point3f; ``normals``: the mesh's
    :func:`face_normals` when the caller has them (the same for every view of one geometry),
    else computed here. Same result as ``mesh.precompute_silhouette`` without baking the
    viewpoint into the kernels; the weights are computed for the silhouette edges only.
    """
    import drjit as dr
    import mitsuba as mi

    pos = dr.detach(mesh.vertex_positions_buffer())
    if normals is None:
        normals = face_normals(pos, faces_flat)
    n_dedge = dr.width(faces_flat)
    de = dr.arange(mi.UInt32, n_dedge)
    face = de // 3
    opp = opposite
    boundary = opp == 0xFFFFFFFF
    d0 = dr.gather(mi.Point3f, pos, dr.gather(mi.UInt32, faces_flat, de)) - viewpoint
    s1 = dr.dot(dr.gather(mi.Vector3f, normals, face), d0)
    s2 = dr.dot(dr.gather(mi.Vector3f, normals, dr.select(boundary, face, opp // 3)), d0)
    sil = boundary | ((s1 * s2 <= 0) & (de < opp))
    idx = dr.compress(sil)
    # the subtended angle of each silhouette edge (accurate when small)
    face = idx // 3
    k = idx - face * 3
    k1 = dr.select(k == 2, 0, k + 1)
    d0 = dr.gather(mi.Point3f, pos, dr.gather(mi.UInt32, faces_flat, idx)) - viewpoint
    d1 = dr.gather(mi.Point3f, pos, dr.gather(mi.UInt32, faces_flat, 3 * face + k1)) - viewpoint
    return idx, dr.atan2(dr.norm(dr.cross(d0, d1)), dr.dot(d0, d1))


def patch_integrator(integrator, mesh, faces: np.ndarray) -> bool:
    """Make a projective ``integrator`` precompute ``mesh``'s primary silhouette with an
    opaque viewpoint. Returns False (and changes nothing) when the integrator is not projective.
    Call again after a topology change."""
    import drjit as dr
    import mitsuba as mi

    detail = getattr(integrator, "proj_detail", None)
    if detail is None or not hasattr(detail, "init_primarily_visible_silhouette"):
        return False
    from .backend import owned

    faces_flat = owned(mi.UInt32, np.asarray(faces, dtype=np.uint32).reshape(-1))
    opposite = owned(mi.UInt32, opposite_dedges(faces))
    dr.eval(faces_flat, opposite)
    mesh_id = mesh.id()
    # face normals of the geometry the scene holds, shared by the views of one backward pass;
    # the positions buffer is kept with them, so that its variable index cannot be reused
    cache = {"pos": None, "normals": None}

    def normals_of(shape):
        pos = dr.detach(shape.vertex_positions_buffer())
        if cache["pos"] is None or cache["pos"].index != pos.index:
            cache["pos"], cache["normals"] = pos, face_normals(pos, faces_flat)
            dr.eval(cache["normals"])
        return cache["normals"]

    def init_primarily_visible_silhouette(self, scene, sensor):
        self.primary_indices = []
        self.primary_distributions = []
        vp = sensor.world_transform() @ mi.Point3f(0)
        vp = mi.Point3f(dr.opaque(mi.Float, dr.slice(vp.x)), dr.opaque(mi.Float, dr.slice(vp.y)),
                        dr.opaque(mi.Float, dr.slice(vp.z)))
        weights_per_shape = []
        for shape in scene.silhouette_shapes():
            if shape.id() == mesh_id:
                indices, weights = precompute_mesh_silhouette(shape, faces_flat, opposite, vp, normals_of(shape))
            else:
                indices, weights = shape.precompute_silhouette(mi.ScalarPoint3f(dr.slice(vp)))
            self.primary_indices.append(indices)
            weights_per_shape.append(shape.silhouette_sampling_weight())
            self.primary_distributions.append(mi.DiscreteDistribution(weights))
        self.primary_shape_distribution = mi.DiscreteDistribution(mi.Float(weights_per_shape))

    detail.init_primarily_visible_silhouette = types.MethodType(init_primarily_visible_silhouette, detail)
    return True
