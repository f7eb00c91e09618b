"""Eyes and mouth interior of a reconstruction: ICT-FaceKit's eyeballs, teeth, gums and tongue,
and mouth socket, coloured from the photos.

The photometric fit works on the ``head`` region (face, head and neck), whose eyes and mouth are
holes; a render of it has black sockets where the person's eyes are, and the identity judge
(dlib) sees a mask. The full ICT model has the missing parts, posed by the same identity and
expression coefficients, so they need no fitting of their own: only an albedo.

:func:`estimate_albedo` inverts the direct-lighting model that :class:`.scene.PhotoScene` renders
(diffuse, constant ambient + one directional light) per vertex, in closed form::

    photo(x) = albedo * (ambient * AO(x) + sun / pi * max(0, n . l) * V_sun(x))

where ``x`` is the vertex's projection, AO the cosine-weighted ambient visibility and ``V_sun``
the sun's visibility, both traced by Mitsuba against the fitted head and the parts (the mouth's
inside is mostly lit by what the lips let in). Vertices hidden from the camera (ray test), outside
the crop or seen at a grazing angle are not estimated; they take their part's mean over the seen
vertices, else the mirror part's (left / right eye), else :data:`DEFAULT_ALBEDO`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: ICT-FaceKit geometry used (FaceXModel README, "Vertex indices"): name -> [start, stop) of the
#: full model's vertices. Left out: the eye sockets (behind the eyeballs), and the lacrimal fluid,
#: eye blend, eye occlusion and eyelash meshes (transparent overlays in the engines ICT targets).
PARTS = {
    "mouth_socket": (11248, 13294),
    "gums_tongue": (14062, 17039),
    "teeth": (17039, 21451),
    "sclera_left": (21451, 22221),
    "iris_left": (22221, 23021),
    "sclera_right": (23021, 23791),
    "iris_right": (23791, 24591),
}
PART_NAMES = tuple(PARTS)
#: The other eye's part, used when a part has too few seen vertices.
MIRROR = {"sclera_left": "sclera_right", "sclera_right": "sclera_left", "iris_left": "iris_right",
          "iris_right": "iris_left"}
#: Linear albedo of a part that no photo shows (closed mouth, eyes shut).
DEFAULT_ALBEDO = {"mouth_socket": (0.25, 0.06, 0.06), "gums_tongue": (0.45, 0.12, 0.12),
                  "teeth": (0.60, 0.52, 0.42), "sclera_left": (0.60, 0.55, 0.52), "iris_left": (0.10, 0.06, 0.04),
                  "sclera_right": (0.60, 0.55, 0.52), "iris_right": (0.10, 0.06, 0.04)}
#: Seen vertices a part needs for its mean to fill the rest.
MIN_SEEN = 8


@dataclass
class Interior:
    """The interior parts as one mesh.

    ``index``: int64 (N,) full-model vertex of each interior vertex; ``faces``: int64 (M, 3) into
    the N vertices; ``part``: int64 (N,) index into :data:`PART_NAMES`; ``albedo``: float32 (N, 3)
    linear RGB in [0, 1]; ``seen``: bool (N,) estimated from a photo (the rest is filled)."""

    index: np.ndarray
    faces: np.ndarray
    part: np.ndarray
    albedo: np.ndarray | None = None
    seen: np.ndarray | None = None

    @property
    def n_verts(self) -> int:
        return len(self.index)


def interior_topology(full_faces, n_full: int) -> Interior:
    """The parts of :data:`PARTS` cut out of the full model (``full_faces`` int (F, 3), ``n_full``
    vertices); faces that leave the parts are dropped."""
    faces = np.asarray(full_faces, dtype=np.int64)
    part_of = -np.ones(n_full, np.int64)
    for k, (a, b) in enumerate(PARTS.values()):
        if b > n_full:
            raise ValueError(f"interior: the face model has {n_full} vertices; ICT-FaceKit's full model "
                             f"(26,719) is needed for its eyes and mouth")
        part_of[a:b] = k
    index = np.nonzero(part_of >= 0)[0]
    remap = -np.ones(n_full, np.int64)
    remap[index] = np.arange(len(index))
    keep = (part_of[faces] >= 0).all(1)
    return Interior(index, remap[faces[keep]], part_of[index])


def _frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (N, 3) orthogonal to unit normals ``n`` (N, 3) (Duff et al. 2017)."""
    s = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (s + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1 + s * n[:, 0] ** 2 * a, s * b, -s * n[:, 0]], 1)
    u = np.stack([b, s + n[:, 1] ** 2 * a, -n[:, 1]], 1)
    return t, u


def _occluded(scene, o: np.ndarray, d: np.ndarray, maxt) -> np.ndarray:
    """bool (N,): Mitsuba ray tests from ``o`` along unit ``d`` (N, 3) up to ``maxt`` (N,) or a float."""
    import mitsuba as mi

    ray = mi.Ray3f(mi.Point3f(*(mi.Float(np.ascontiguousarray(o[:, k], np.float32)) for k in range(3))),
                   mi.Vector3f(*(mi.Float(np.ascontiguousarray(d[:, k], np.float32)) for k in range(3))))
    ray.maxt = mi.Float(np.broadcast_to(np.asarray(maxt, np.float32), (len(o),)).copy())
    return np.array(scene.ray_test(ray), dtype=bool)


def shading(scene, verts: np.ndarray, normals: np.ndarray, ambient, sun, sun_dir, ao_rays: int = 32,
            seed: int = 0) -> np.ndarray:
    """Diffuse shading float (N, 3) at camera-space ``verts`` (N, 3) with unit ``normals`` (N, 3)
    (oriented to the side that is lit and seen): ``ambient * AO + sun / pi * max(0, n . l) * V_sun``,
    AO the cosine-weighted fraction of ``ao_rays`` ambient rays that escape ``scene`` (a Mitsuba
    scene of the head and the parts), ``sun_dir`` (3,) the direction the light travels."""
    rng = np.random.default_rng(seed)
    eps = 1e-4
    o = verts + eps * normals
    t, u = _frame(normals)
    free = np.zeros(len(verts))
    for _ in range(ao_rays):
        r1, r2 = rng.random(len(verts)), rng.random(len(verts))
        rad, phi = np.sqrt(r1), 2 * np.pi * r2  # cosine-weighted hemisphere
        d = (rad * np.cos(phi))[:, None] * t + (rad * np.sin(phi))[:, None] * u + np.sqrt(1 - r1)[:, None] * normals
        free += ~_occluded(scene, o, d, 1e4)
    ao = free / ao_rays
    lvec = -np.asarray(sun_dir, np.float64)
    lvec = lvec / np.linalg.norm(lvec)
    cos = np.clip(normals @ lvec, 0.0, None)
    lit = ~_occluded(scene, o, np.broadcast_to(lvec, verts.shape), 1e4)
    return (np.asarray(ambient, np.float64)[None] * ao[:, None]
            + np.asarray(sun, np.float64)[None] / np.pi * (cos * lit)[:, None])


def ray_scene(head_verts, head_faces, verts, faces):
    """A Mitsuba scene (no emitters) of the head and the interior, for ray tests: float (V, 3) /
    int (F, 3) and float (N, 3) / int (M, 3), one coordinate frame."""
    import mitsuba as mi

    def mesh(name, v, f):
        m = mi.Mesh(name, len(v), len(f))
        p = mi.traverse(m)
        p["vertex_positions"] = mi.Float(np.asarray(v, np.float32).reshape(-1))
        p["faces"] = mi.UInt32(np.asarray(f, np.uint32).reshape(-1))
        p.update()
        return m

    return mi.load_dict({"type": "scene", "head": mesh("head", head_verts, head_faces),
                         "interior": mesh("interior", verts, faces)})


def estimate_albedo(interior: Interior, head_faces, head_verts_cam, verts_cam, images, cameras, lights,
                    min_cos: float = 0.25, ao_rays: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex linear albedo float32 (N, 3) of ``interior`` and the bool (N,) mask of the
    vertices a photo saw.

    Per photo ``p``: ``head_verts_cam[p]`` float (V, 3) the fitted head (faces ``head_faces``) and
    ``verts_cam[p]`` float (N, 3) the interior, camera space (camera at the origin looking down -z,
    y up; the face model's normalised units); ``images[p]`` float (H, W, 3) linear (the crop);
    ``cameras[p]`` its pinhole ``(f, cx, cy)`` in pixels; ``lights[p]`` ``(ambient (3,), sun
    irradiance (3,), sun direction (3,))`` as :class:`.scene.PhotoScene` renders them. Photos are
    combined by a weighted mean (weight: the view cosine times the shading). Needs a Mitsuba
    variant set (:func:`mi_lego.render.backend.use_variant`)."""
    from ..mesh import vertex_normals_np

    N = interior.n_verts
    acc, wsum = np.zeros((N, 3)), np.zeros(N)
    for hv, v, img, (f, cx, cy), (amb, sun, sdir) in zip(head_verts_cam, verts_cam, images, cameras, lights):
        v = np.asarray(v, np.float64)
        scene = ray_scene(hv, head_faces, v, interior.faces)
        n = vertex_normals_np(v, interior.faces, degenerate="up")
        dist = np.linalg.norm(v, axis=1)
        view = v / np.maximum(dist, 1e-12)[:, None]  # camera -> vertex
        cosv = -(n * view).sum(1)
        n = np.where(cosv[:, None] < 0, -n, n)  # two-sided: the side the camera sees
        cosv = np.abs(cosv)
        H, W = img.shape[:2]
        z = np.maximum(-v[:, 2], 1e-6)
        px, py = cx + f * v[:, 0] / z, cy - f * v[:, 1] / z
        ok = (v[:, 2] < 0) & (px >= 0) & (px <= W - 1) & (py >= 0) & (py <= H - 1) & (cosv > min_cos)
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            continue
        hidden = _occluded(scene, np.zeros((len(idx), 3)), view[idx], dist[idx] * (1 - 1e-4))
        idx = idx[~hidden]
        if len(idx) == 0:
            continue
        # bilinear sample of the photo at the projections
        x, y = px[idx], py[idx]
        x0, y0 = np.floor(x).astype(int).clip(0, W - 2), np.floor(y).astype(int).clip(0, H - 2)
        fx, fy = (x - x0)[:, None], (y - y0)[:, None]
        col = ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
               + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])
        sh = shading(scene, v[idx], n[idx], amb, sun, sdir, ao_rays=ao_rays)
        good = sh.mean(1) > 0.02  # too dark to say anything about the albedo
        idx, col, sh = idx[good], col[good], sh[good]
        w = cosv[idx] * sh.mean(1)
        acc[idx] += w[:, None] * np.clip(col / sh, 0.0, 1.0)
        wsum[idx] += w
    seen = wsum > 0
    albedo = np.zeros((N, 3))
    albedo[seen] = acc[seen] / wsum[seen, None]
    means = {}
    for k, name in enumerate(PART_NAMES):
        m = (interior.part == k) & seen
        if m.sum() >= MIN_SEEN:
            means[name] = albedo[m].mean(0)
    for k, name in enumerate(PART_NAMES):
        fill = means.get(name, means.get(MIRROR.get(name, ""), DEFAULT_ALBEDO[name]))
        albedo[(interior.part == k) & ~seen] = fill
    return albedo.astype(np.float32), seen


def write_interior_ply(path, verts, interior: Interior) -> None:
    """PLY of ``interior`` at ``verts`` float (N, 3) (model frame, template part order) with its
    albedo as sRGB vertex colours; written atomically."""
    import trimesh

    from ..io import atomic_path
    from .photometric import linear_to_srgb

    rgb = np.round(linear_to_srgb(interior.albedo) * 255).astype(np.uint8)
    mesh = trimesh.Trimesh(np.asarray(verts, np.float64), interior.faces, vertex_colors=rgb, process=False)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(mesh.export(file_type="ply"))


def read_interior_ply(path, interior: Interior) -> tuple[np.ndarray, np.ndarray]:
    """Vertices float32 (N, 3) and linear albedo float32 (N, 3) of an ``interior.ply`` written by
    ``reconstruct`` for ``interior``'s topology (raises ValueError for another one)."""
    import trimesh

    from .photometric import srgb_to_linear

    m = trimesh.load(str(path), process=False)  # ValueError for a file that is not a mesh
    if not isinstance(m, trimesh.Trimesh):
        raise ValueError(f"{path}: not a triangle mesh ({type(m).__name__}); rerun `mi-lego reconstruct`")
    if len(m.vertices) != interior.n_verts or not np.array_equal(np.asarray(m.faces), interior.faces):
        raise ValueError(f"{path}: not an interior mesh of this face model ({len(m.vertices)} vertices, "
                         f"expected {interior.n_verts})")
    rgb = np.asarray(m.visual.vertex_colors)[:, :3] / 255.0
    return np.asarray(m.vertices, np.float32), srgb_to_linear(rgb).astype(np.float32)


#: Parts that move together when the face around them is reshaped (:func:`carry`).
GROUPS = {"eye_left": ("sclera_left", "iris_left"), "eye_right": ("sclera_right", "iris_right"),
          "mouth": ("mouth_socket", "gums_tongue", "teeth")}


def carry(interior: Interior, verts, head_rest, head_new, reach: float = 1.6) -> np.ndarray:
    """The interior ``verts`` float (N, 3), placed for ``head_rest`` (V, 3), moved with the head
    when it becomes ``head_new`` (V, 3) (a stylization): each of :data:`GROUPS` takes the similarity
    transform (scale, rotation, translation) that best maps the head vertices around it -- within
    ``reach`` times the group's radius of its centre -- from rest to new. A similarity keeps an
    eyeball round while the eye region grows or moves. Returns float32 (N, 3)."""
    from ..mesh.registration import umeyama

    verts = np.asarray(verts, np.float64)
    hr, hn = np.asarray(head_rest, np.float64), np.asarray(head_new, np.float64)
    out = verts.copy()
    for parts in GROUPS.values():
        m = np.isin(interior.part, [PART_NAMES.index(p) for p in parts])
        c = verts[m].mean(0)
        radius = np.linalg.norm(verts[m] - c, axis=1).max()
        near = np.linalg.norm(hr - c, axis=1) < reach * radius
        if near.sum() < 10:
            raise ValueError(f"interior.carry: only {int(near.sum())} head vertices near the {parts[0]}")
        out[m] = umeyama(hr[near], hn[near]).apply(verts[m])
    return out.astype(np.float32)
