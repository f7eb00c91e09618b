"""Mesh I/O: vertex order kept, every bad input one clear MeshError naming the file."""

import numpy as np
import pytest

from mi_lego.mesh import MeshError, load_mesh, save_mesh, validate_mesh

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n"


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_ict_obj_keeps_vertex_order(data_folder):
    m = load_mesh(data_folder / "generic_neutral_mesh.obj")
    z = np.load(data_folder / "ict_face_model_full_f32.npz")
    np.testing.assert_array_equal(m.verts, z["neutral"])
    np.testing.assert_array_equal(m.faces, z["faces"])
    assert any("fan-triangulated" in n for n in m.notes)


@pytest.mark.parametrize("fmt", ["obj", "ply", "off"])
def test_roundtrip_formats(tmp_path, head_model, fmt):
    v, f = head_model.neutral.numpy(), head_model.faces.numpy()
    p = save_mesh(tmp_path / f"m.{fmt}", v, f)
    m = load_mesh(p)
    np.testing.assert_allclose(m.verts, v, atol=1e-6)
    np.testing.assert_array_equal(m.faces, f)


def test_quads_are_triangulated(tmp_path):
    m = load_mesh(_write(tmp_path, "q.obj", TRI + "f 1 2 4 3\n"))
    np.testing.assert_array_equal(m.faces, [[0, 1, 3], [0, 3, 2]])


def test_negative_obj_indices(tmp_path):
    m = load_mesh(_write(tmp_path, "n.obj", TRI + "f -4 -3 -2\n"))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2]])


def test_point_cloud_loads_as_points(tmp_path):
    m = load_mesh(_write(tmp_path, "p.obj", TRI))
    assert m.is_point_cloud and m.verts.shape == (4, 3)
    pts = np.random.default_rng(0).normal(size=(50, 3))
    m2 = load_mesh(save_mesh(tmp_path / "p.ply", pts))
    assert m2.is_point_cloud and m2.verts.shape == (50, 3)


@pytest.mark.parametrize("name,text,match", [
    ("empty.obj", "", "empty"),
    ("comments.obj", "# nothing here\n", "empty"),
    ("nan.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "NaN or inf"),
    ("inf.obj", "v 0 0 0\nv inf 0 0\nv 0 1 0\nf 1 2 3\n", "NaN or inf"),
    ("range.obj", TRI + "f 1 2 9\n", "out of range"),
    ("zero.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "zero-area"),
    ("repeat.obj", TRI + "f 1 1 2\n", "zero-area"),
    ("garbage.obj", "v 0 0 zero\n", "cannot be read"),
    ("garbage.ply", "ply\nthis is not a ply file\n", "cannot be read"),
])
def test_bad_files(tmp_path, name, text, match):
    p = _write(tmp_path, name, text)
    with pytest.raises(MeshError, match=match) as e:
        load_mesh(p)
    assert name in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        load_mesh(tmp_path / "nope.obj")


def test_degenerate_faces_can_be_allowed(tmp_path):
    m = load_mesh(_write(tmp_path, "zero.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"), allow_degenerate=True)
    assert m.faces.shape == (1, 3)


def test_validate_arrays():
    with pytest.raises(MeshError, match="shape"):
        validate_mesh(np.zeros((3, 2)), None)
    with pytest.raises(MeshError, match="triangles"):
        validate_mesh(np.eye(3), np.array([[0, 1, 2, 0]]))
    with pytest.raises(MeshError, match="integers"):
        validate_mesh(np.eye(3), np.array([[0.0, 1.0, 2.0]]))


def test_save_is_atomic_and_validates(tmp_path):
    p = tmp_path / "x.obj"
    p.write_text("old")
    with pytest.raises(MeshError):
        save_mesh(p, np.full((3, 3), np.nan), np.array([[0, 1, 2]]))
    assert p.read_text() == "old"  # nothing half-written
    assert not [q for q in tmp_path.iterdir() if q.name != "x.obj"]


def test_obj_with_tabs_and_all_record_kinds(tmp_path):
    p = _write(tmp_path, "t.obj", "# made by hand\nv\t0 0 0\nv 1\t0 0\nv\t0\t1\t0\nvt\t0.5 0.25\nvt 1 1\n"
                                  "vn 0 0\t1\n\nf\t1/1/1 2/2/1\t3/1/1\n")
    from mi_lego.mesh import read_obj_file

    obj = read_obj_file(p)
    assert obj.verts.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0]] and obj.polygons == [[0, 1, 2]]
    assert obj.uvs.tolist() == [[0.5, 0.25], [1, 1]] and obj.normals.tolist() == [[0, 0, 1]]
    assert obj.polygon_uvs == [[0, 1, 0]] and obj.polygon_normals == [[0, 0, 0]]
    m = load_mesh(p)
    assert m.faces.tolist() == [[0, 1, 2]] and m.verts.shape == (3, 3)


def test_obj_uvs_and_normals_round_trip(tmp_path, head_model):
    from mi_lego.mesh import read_obj_file, vertex_normals_np, write_obj

    v, f = head_model.neutral.numpy(), head_model.faces.numpy()
    uv = np.stack([v[:, 0], v[:, 1]], 1) * 0.5 + 0.5
    n = vertex_normals_np(v, f)
    for kw, corner in [({"uvs": uv}, "/"), ({"normals": n}, "//"), ({"uvs": uv, "normals": n}, "/")]:
        p = save_mesh(tmp_path / "m.obj", v, f, **kw)
        obj = read_obj_file(p)
        np.testing.assert_allclose(obj.verts, v, atol=1e-6)
        assert np.array_equal(np.asarray(obj.polygons), f)
        if "uvs" in kw:
            np.testing.assert_allclose(obj.uvs, uv, atol=1e-6)
            assert np.array_equal(np.asarray(obj.polygon_uvs), f)  # per-vertex: corner t = corner v
        else:
            assert len(obj.uvs) == 0 and all(i == -1 for c in obj.polygon_uvs for i in c)
        if "normals" in kw:
            np.testing.assert_allclose(obj.normals, n, atol=1e-6)
            assert np.array_equal(np.asarray(obj.polygon_normals), f)
        assert corner in p.read_text().splitlines()[-1]
        assert load_mesh(p).verts.shape == v.shape  # still one vertex per position (no seam split)
    # per-corner UVs (a seam): face_uvs index their own vt list
    p = write_obj(tmp_path / "seam.obj", v[:3], [[0, 1, 2]], uvs=[[0, 0], [1, 0], [0, 1], [1, 1]], face_uvs=[[3, 1, 2]])
    assert read_obj_file(p).polygon_uvs == [[3, 1, 2]] and p.read_text().splitlines()[-1] == "f 1/4 2/2 3/3"
    # no attributes: exactly the plain format
    p = save_mesh(tmp_path / "plain.obj", v[:3], [[0, 1, 2]])
    assert p.read_text().splitlines()[-1] == "f 1 2 3" and "vt" not in p.read_text()
    with pytest.raises(MeshError, match="normals for"):
        save_mesh(tmp_path / "bad.obj", v, f, normals=n[:10])
    with pytest.raises(MeshError, match="written to .obj files only"):
        save_mesh(tmp_path / "m.ply", v, f, uvs=uv)


def test_obj_index_zero_names_the_rule(tmp_path):
    p = _write(tmp_path, "z.obj", TRI + "f 0 1 2\n")
    with pytest.raises(MeshError, match="OBJ vertex indices start at 1"):
        load_mesh(p)
    p = _write(tmp_path, "zt.obj", TRI + "vt 0 0\nf 1/0 2/1 3/1\n")
    with pytest.raises(MeshError, match="OBJ texture indices start at 1"):
        load_mesh(p)
