"""Eyes and mouth interior (mi_lego/reconstruct/interior.py): topology cut from the full model, the
closed-form albedo estimate against a Mitsuba render of known albedos, the hidden interior leaving
the face render unchanged, the PLY round trip, carrying, and the synthetic photos' eyes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mi_lego.reconstruct.landmark_fit import to_camera

#: linear albedo per part painted into the test render
TRUTH = {"mouth_socket": (0.35, 0.12, 0.10), "gums_tongue": (0.60, 0.22, 0.20), "teeth": (0.80, 0.75, 0.62),
         "sclera_left": (0.72, 0.66, 0.62), "iris_left": (0.15, 0.28, 0.45), "sclera_right": (0.72, 0.66, 0.62),
         "iris_right": (0.15, 0.28, 0.45)}


@pytest.fixture(scope="module")
def setup():
    from mi_lego.export.uv import ict_uvs
    from mi_lego.face import FaceModel
    from mi_lego.reconstruct.interior import interior_topology

    full = FaceModel("full")
    head = FaceModel("head")
    uvs = ict_uvs(head.faces.numpy(), head.n_verts)
    return full, head, uvs, interior_topology(full.faces.numpy(), full.n_verts)


def _scene(head, uvs, interior, res, fov):
    from mi_lego.reconstruct.scene import PhotoScene

    uv = uvs.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    return PhotoScene(uvs.faces, uv, res=res, fov_x=fov, spp=8, interior=interior)


def _posed(full, head, interior, jaw_open: float):
    """Camera-space head (V, 3) and interior (N, 3): the mean face, jaw open by ``jaw_open``, 3 units
    in front of the camera at eye level."""
    ex = torch.zeros(1, full.n_expression)
    ex[0, full.expression_names.index("jawOpen")] = jaw_open
    with torch.no_grad():
        v = full(torch.zeros(1, full.n_identity), ex)[0]
        c = v[head.landmarks[27:68]].mean(0)  # nose, eyes, mouth
        vc = to_camera(v, torch.zeros(3), torch.tensor([-c[0], -c[1], -3.0]))
    return vc[:head.n_verts], vc[torch.as_tensor(interior.index)].numpy()


def test_topology_is_cut_from_the_full_model(setup):
    from mi_lego.reconstruct.interior import PART_NAMES, PARTS, interior_topology

    full, _, _, it = setup
    assert it.n_verts == sum(b - a for a, b in PARTS.values())
    assert np.array_equal(np.bincount(it.part, minlength=len(PARTS)), [b - a for a, b in PARTS.values()])
    # every face stays inside one part and every part has faces
    part_of_face = it.part[it.faces]
    assert (part_of_face == part_of_face[:, :1]).all()
    assert set(np.unique(part_of_face[:, 0])) == set(range(len(PART_NAMES)))
    assert it.faces.min() >= 0 and it.faces.max() < it.n_verts
    with pytest.raises(ValueError, match="full model"):
        interior_topology(full.faces.numpy()[:10], 11248)


def test_albedo_estimate_recovers_painted_albedo(setup):
    """Render the face with the jaw open and every interior part painted a known albedo, under an
    ambient + sun light. From that render, the estimate's per-channel median over a part's seen
    vertices is within 0.04 of the paint for the scleras and within 0.08 for the teeth and the
    tongue, and the scleras' vertices are within 0.05 one by one (median). Teeth are a few pixels
    wide: their vertices' pixels mix in the lips, lit more brightly than the mouth's inside, which
    biases the estimate up (0.06 in the blue channel here). (ICT's irises sit
    behind the sclera mesh's corneal bulge: the camera never sees them, and a photo's iris colour
    lands on the cornea.)"""
    from mi_lego.reconstruct.interior import PART_NAMES, estimate_albedo
    from mi_lego.reconstruct.photometric import vertex_normals

    full, head, uvs, it = setup
    res, fov = 160, 14.0
    sc = _scene(head, uvs, it, res, fov)
    hv, iv = _posed(full, head, it, 0.6)
    paint = np.array([TRUTH[PART_NAMES[k]] for k in it.part], np.float32)
    sun_dir, amb, sun = np.array([0.1, -0.2, -1.0]), np.full(3, 0.45, np.float32), np.full(3, 2.0, np.float32)
    sc.set_sun(sun_dir)
    sc.set_interior(iv, paint)
    src = torch.as_tensor(uvs.source)
    n = vertex_normals(hv, head.faces)
    img = sc.render_np(hv[src], n[src], torch.full((128, 256, 3), 0.5), amb, sun, spp=256, seed=3)
    f = res / 2 / math.tan(math.radians(fov / 2))
    albedo, seen = estimate_albedo(it, head.faces.numpy(), [hv.numpy()], [iv], [img], [(f, res / 2, res / 2)],
                                   [(amb, sun, sun_dir)])
    assert albedo.shape == (it.n_verts, 3) and albedo.dtype == np.float32
    assert not seen[np.isin(it.part, [PART_NAMES.index("iris_left"), PART_NAMES.index("iris_right")])].any()
    for name in ("sclera_left", "sclera_right", "teeth", "gums_tongue"):
        m = (it.part == PART_NAMES.index(name)) & seen
        assert m.sum() >= 20, (name, int(m.sum()))
        err = np.abs(np.median(albedo[m], 0) - np.asarray(TRUTH[name])).max()
        assert err < (0.04 if name.startswith("sclera") else 0.08), (name, float(err))
        if name.startswith("sclera"):
            assert np.median(np.abs(albedo[m] - np.asarray(TRUTH[name])).max(1)) < 0.05, name


def test_unseen_parts_are_filled(setup):
    """Mouth closed: the camera sees no tooth, so the teeth take the default albedo; a part that is
    seen keeps its estimate for the unseen rest (the part's mean)."""
    from mi_lego.reconstruct.interior import DEFAULT_ALBEDO, PART_NAMES, estimate_albedo
    from mi_lego.reconstruct.photometric import vertex_normals

    full, head, uvs, it = setup
    res, fov = 96, 14.0
    sc = _scene(head, uvs, it, res, fov)
    hv, iv = _posed(full, head, it, 0.0)
    paint = np.array([TRUTH[PART_NAMES[k]] for k in it.part], np.float32)
    sc.set_interior(iv, paint)
    src = torch.as_tensor(uvs.source)
    n = vertex_normals(hv, head.faces)
    amb, sun, sd = np.full(3, 0.5, np.float32), np.full(3, 2.0, np.float32), np.array([0.0, 0.0, -1.0])
    sc.set_sun(sd)
    img = sc.render_np(hv[src], n[src], torch.full((128, 256, 3), 0.5), amb, sun, spp=32, seed=1)
    f = res / 2 / math.tan(math.radians(fov / 2))
    albedo, seen = estimate_albedo(it, head.faces.numpy(), [hv.numpy()], [iv], [img], [(f, res / 2, res / 2)],
                                   [(amb, sun, sd)])
    teeth = it.part == PART_NAMES.index("teeth")
    assert seen[teeth].sum() < 8
    assert np.allclose(albedo[teeth & ~seen], DEFAULT_ALBEDO["teeth"])
    sclera = it.part == PART_NAMES.index("sclera_left")
    assert seen[sclera].sum() >= 8 and (~seen[sclera]).any()
    assert np.allclose(albedo[sclera & ~seen], albedo[sclera & seen].mean(0), atol=1e-6)


def test_hidden_interior_leaves_the_face_render_unchanged(setup):
    """A PhotoScene with its interior hidden (the default) renders the face as one without it."""
    from mi_lego.reconstruct.photometric import vertex_normals
    from mi_lego.reconstruct.scene import PhotoScene

    full, head, uvs, it = setup
    hv, iv = _posed(full, head, it, 0.3)
    uv = uvs.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    src = torch.as_tensor(uvs.source)
    n = vertex_normals(hv, head.faces)
    args = (hv[src], n[src], torch.full((128, 256, 3), 0.5), np.full(3, 0.4, np.float32), np.full(3, 2.0, np.float32))
    plain = PhotoScene(uvs.faces, uv, res=48, fov_x=20.0, spp=4)
    # the first render of a process draws other random numbers than later ones with the same seed
    # (noise-level, Mitsuba 3.9.1 / Dr.Jit 1.5): compare renders after it
    plain.render_np(*args, seed=2)
    a = plain.render_np(*args, seed=2)
    with_it = PhotoScene(uvs.faces, uv, res=48, fov_x=20.0, spp=4, interior=it)
    b = with_it.render_np(*args, seed=2)
    assert np.abs(a - b).max() < 1e-6
    with_it.set_interior(iv, np.full((it.n_verts, 3), 0.9, np.float32))
    c = with_it.render_np(*args, seed=2)
    assert np.abs(c - a).max() > 0.1  # placed, the eyes fill the holes
    with_it.set_interior(None)
    assert np.abs(with_it.render_np(*args, seed=2) - a).max() < 1e-6


def test_ply_round_trip(setup, tmp_path):
    from mi_lego.reconstruct.interior import interior_topology, read_interior_ply, write_interior_ply

    full, head, _, it = setup
    _, iv = _posed(full, head, it, 0.2)
    rng = np.random.default_rng(0)
    it.albedo = rng.uniform(0, 1, (it.n_verts, 3)).astype(np.float32)
    write_interior_ply(tmp_path / "interior.ply", iv, it)
    v, alb = read_interior_ply(tmp_path / "interior.ply", it)
    assert np.abs(v - iv).max() < 1e-5
    assert np.abs(alb - it.albedo).max() < 0.01  # 8-bit sRGB
    other = interior_topology(full.faces.numpy(), full.n_verts)
    other.faces = other.faces[:-1]
    with pytest.raises(ValueError, match="not an interior mesh"):
        read_interior_ply(tmp_path / "interior.ply", other)
    import trimesh

    (tmp_path / "garbage.ply").write_bytes(b"\x00garbage")
    trimesh.PointCloud(iv).export(str(tmp_path / "points.ply"))
    for bad in ("garbage.ply", "points.ply"):  # corrupt, or no faces: one ValueError, no AttributeError
        with pytest.raises(ValueError):
            read_interior_ply(tmp_path / bad, it)


def test_carry_follows_a_similarity_of_the_head(setup):
    """A head scaled, turned and shifted as a whole moves each interior group the same way."""
    from mi_lego.reconstruct.interior import carry
    from mi_lego.reconstruct.landmark_fit import rodrigues

    full, head, _, it = setup
    hv, iv = _posed(full, head, it, 0.2)
    R = rodrigues(torch.tensor([0.1, -0.2, 0.05], dtype=torch.float64)).numpy()
    t = np.array([0.3, -0.1, 0.2])
    moved = 1.25 * hv.numpy().astype(np.float64) @ R.T + t
    got = carry(it, iv, hv.numpy(), moved)
    np.testing.assert_allclose(got, 1.25 * iv @ R.T + t, atol=1e-4)


def test_stylized_reconstruction_carries_the_interior(tmp_path, setup):
    """A reconstruction with an interior, stylized with bigger eyes: the eyeballs grow with the eye
    region and stay in their sockets; the file is written next to the stylized mesh."""
    import json

    from PIL import Image

    from mi_lego.lego.stylize import load_style
    from mi_lego.reconstruct.interior import PART_NAMES, read_interior_ply, write_interior_ply
    from mi_lego.reconstruct.photometric import TEX_SHAPE
    from mi_lego.reconstruct.stylize_photo import stylize_photo

    full, head, _, it = setup
    ident = head.sample_identity(1, 4, 0.8)
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "reconstruction.json").write_text(json.dumps({"identity": ident[0].tolist(), "expression": [{}]}))
    Image.fromarray(np.full((*TEX_SHAPE, 3), 180, np.uint8)).save(rec / "albedo.png")
    with torch.no_grad():
        v_full = full(ident)[0].numpy()
    it.albedo = np.full((it.n_verts, 3), 0.5, np.float32)
    write_interior_ply(rec / "interior.ply", v_full[it.index], it)
    r = stylize_photo(rec, load_style("big_eyes"), tmp_path / "out", res=32, spp=1)
    v_sty, _ = read_interior_ply(tmp_path / "out" / "stylized_interior.ply", it)
    from mi_lego.mesh import load_mesh

    head_sty = load_mesh(r["mesh"]).verts
    for side, lms in (("left", range(42, 48)), ("right", range(36, 42))):
        m = it.part == PART_NAMES.index(f"sclera_{side}")
        rest, new = v_full[it.index][m], v_sty[m]
        size = lambda x: np.linalg.norm(x - x.mean(0), axis=1).mean()  # noqa: E731
        grow_eye = size(head_sty[head.landmarks[list(lms)].numpy()]) / size(v_full[head.landmarks[list(lms)].numpy()])
        # big_eyes opens the lids by about 40 %; the eyeball takes the similarity of the wider eye
        # region around it, so it grows, by less than the opening
        assert grow_eye > 1.2 and 1.1 < size(new) / size(rest) <= grow_eye, side
        # the eyeball's centre follows the eye's landmarks
        shift = np.linalg.norm(new.mean(0) - rest.mean(0))
        lm_shift = np.linalg.norm(head_sty[head.landmarks[list(lms)].numpy()].mean(0)
                                  - v_full[head.landmarks[list(lms)].numpy()].mean(0))
        assert abs(shift - lm_shift) < 0.5 * lm_shift + 0.01, side


def test_synthetic_photo_has_eyes(setup):
    """Validation photos with ``synth.interior_truth``: the eye openings show a dark iris / pupil
    and a brighter sclera; without it they are holes onto the inside of the head, dark throughout."""
    from skimage.draw import polygon

    from mi_lego.reconstruct.synth import interior_truth, procedural_albedo, render_photo

    full, head, uvs, _ = setup
    inner = interior_truth(3, full)
    alb = procedural_albedo(head, uvs, 3)
    zero_id, zero_ex = np.zeros(head.n_identity, np.float32), np.zeros(head.n_expression, np.float32)
    shots = [render_photo({}, head, uvs, alb, zero_id, zero_ex, size=256, spp=4, seed=0, interior=it)
             for it in (None, inner)]
    for lms in (range(36, 42), range(42, 48)):
        p = shots[0].landmarks[list(lms)]
        rr, cc = polygon(p[:, 1], p[:, 0], shots[0].mask.shape)
        hole, eye = (np.percentile(sh.linear[rr, cc].mean(-1), [5, 90]) for sh in shots)
        assert eye[0] < 0.05 and eye[1] > 0.2 and hole[1] < 0.5 * eye[1], (hole, eye)
    with pytest.raises(ValueError, match="verts_override"):
        render_photo({}, head, uvs, alb, zero_id, zero_ex, size=64, spp=1, verts_override=shots[0].verts, interior=inner)
