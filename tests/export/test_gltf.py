"""glTF export: conformance (Khronos glTF-Validator), round trip through pygltflib, the
linearisation report, ``mi-lego export`` / ``mi-lego animate --out *.glb``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from .conftest import validator_or_skip


def _load(path):
    pygltflib = pytest.importorskip("pygltflib", reason="pygltflib is not installed (pip install -e '.[test]')")
    g = pygltflib.GLTF2().load(str(path))
    data = g.binary_blob() if str(path).endswith(".glb") else (path.parent / g.buffers[0].uri).read_bytes()

    def arr(i):
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        dt = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}[a.componentType]
        w = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[a.type]
        x = np.frombuffer(data, dt, a.count * w, (v.byteOffset or 0) + (a.byteOffset or 0))
        return x.reshape(a.count, w) if w > 1 else x

    return g, arr


def _ict_uv(n):
    from mi_lego.export.uv import UV_MESH, read_obj_uv
    from mi_lego.face import data_dir

    vt, tris, ttris = read_obj_uv(data_dir() / UV_MESH)
    keep = (tris < n).all(1)
    return vt, tris[keep], ttris[keep]


def test_validator_reports_no_errors_or_warnings(exports):
    validator_or_skip()
    from mi_lego.export.validate import validate

    reps = validate(exports["glb"], exports["gltf"])
    for r in reps:
        i = r["issues"]
        assert (i["numErrors"], i["numWarnings"]) == (0, 0), (r["file"], i["messages"])
    assert reps[0]["info"]["hasMorphTargets"] is True and reps[0]["info"]["animationCount"] == 1
    assert reps[0]["info"]["totalTriangleCount"] == 22288 and reps[0]["info"]["maxUVs"] == 1
    assert reps[1]["info"]["hasTextures"] is True


def test_round_trip_vertices_faces_uvs_targets(exports, model):
    from mi_lego.face.model import FaceModel  # noqa: F401
    from mi_lego.lego.stylize import stylize

    g, arr = _load(exports["glb"])
    prim = g.meshes[0].primitives[0]
    pos, faces = arr(prim.attributes.POSITION), arr(prim.indices).reshape(-1, 3).astype(np.int64)
    src = np.concatenate([np.arange(model.n_verts), g.meshes[0].extras["mi_lego"]["seam_vertices"]])
    assert len(pos) == len(src) > model.n_verts  # seam vertices appended
    # faces: the template's triangles, seam copies mapped back to their template vertex
    assert np.array_equal(src[faces], model.faces.numpy())
    # UVs: ICT-FaceKit's per corner (glTF v = 1 - OBJ v)
    vt, tris, ttris = _ict_uv(model.n_verts)
    uv = arr(prim.attributes.TEXCOORD_0)
    np.testing.assert_allclose(uv[faces.ravel()], (vt[ttris.ravel()] * [1, -1] + [0, 1]), atol=1e-6)
    # positions / targets: D_T at the rest pose and D_T(e_k) - D_T(0)
    style = exports["style"]
    ident = model.sample_identity(1, 0, 0.8)
    names = g.meshes[0].extras["targetNames"]
    assert names[:53] == list(model.expression_names)
    ks = [names.index(n) for n in ("jawOpen", "mouthSmile_L", "eyeBlink_R")]
    E = torch.zeros(4, 53)
    E[torch.arange(1, 4), torch.tensor(ks)] = 1.0
    ref = stylize(style.net, ident.expand(4, -1), E, model.neutral)
    np.testing.assert_allclose(pos, ref[0].numpy()[src], atol=1e-6)
    for j, k in enumerate(ks):
        t = arr(prim.targets[k]["POSITION"])
        np.testing.assert_allclose(t, (ref[j + 1] - ref[0]).numpy()[src], atol=2e-6)
    nrm = arr(prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-5)
    assert len(g.meshes[0].weights) == len(names) == len(prim.targets)


def test_round_trip_gltf_with_texture_and_bake_animation(exports, model):
    g, arr = _load(exports["gltf"])
    assert exports["gltf"].with_suffix(".bin").is_file() and g.buffers[0].uri == "plain.bin"
    assert g.images[0].mimeType == "image/png"
    assert g.materials[0].pbrMetallicRoughness.baseColorTexture.index == 0
    img = g.bufferViews[g.images[0].bufferView]
    blob = (exports["gltf"].with_suffix(".bin")).read_bytes()[img.byteOffset:img.byteOffset + img.byteLength]
    assert blob == exports["albedo"].read_bytes()
    assert not g.animations and len(g.meshes[0].extras["targetNames"]) == 53
    # the baked clip: ARKit weight curves + one hat-shaped corrective per key
    g, arr = _load(exports["glb"])
    a = g.animations[0]
    times, w = arr(a.samplers[0].input), arr(a.samplers[0].output)
    T = len(g.meshes[0].primitives[0].targets)
    w = w.reshape(len(times), T)
    names = g.meshes[0].extras["targetNames"]
    ja, sm = names.index("jawOpen"), names.index("mouthSmile_L")
    np.testing.assert_allclose(w[:, ja], np.linspace(0, 1, 12), atol=1e-6)
    np.testing.assert_allclose(w[:, sm], np.linspace(0, 0.8, 12), atol=1e-6)
    corr = [i for i, n in enumerate(names) if n.startswith("bake_")]
    assert corr and np.allclose(w[:, corr].sum(0), 1) and set(np.unique(w[:, corr])) <= {0.0, 1.0}
    np.testing.assert_allclose(times, np.arange(12) / 12.0, atol=1e-6)
    assert a.channels[0].target.path == "weights"


def test_linearisation_report(exports):
    r = json.loads((exports["dir"] / "big_eyes.glb.linearisation.json").read_text())
    s = r["summary"]
    assert set(s) == {"shapes@0.5", "shapes@1", "pairs@0.5", "pairs@1"}
    assert s["shapes@1"]["max"] < 1e-5  # the targets are D_T at weight 1: exact up to float rounding
    assert 0 < s["shapes@0.5"]["max"] < 0.05 and 0 < s["pairs@1"]["max"] < 0.05
    assert "jawOpen+mouthSmile_L" in r["pairs"] and "jawOpen+mouthSmile_R" in r["pairs"]
    assert abs(r["threshold"] - 0.002 * r["diagonal"]) < 1e-9 and 1.5 < r["diagonal"] < 3
    c = r["clip"]
    assert c["frames"] == 12 and c["baked"]["max"] < 1e-5 and c["linear"]["max"] > c["baked"]["max"]
    assert c["baked_between_keys"]["max"] <= c["linear_between_keys"]["max"] + 1e-6
    # D_S (the linear-basis init) is linear in the expression: no linearisation error
    assert exports["report_gltf"]["summary"]["shapes@0.5"]["max"] < 1e-5


def test_over_threshold_offers_bake():
    from mi_lego.export.face import format_report, summarise

    shapes = {"jawOpen": {"0.5": {"max": 0.01, "mean": 0.001}, "1": {"max": 0.0, "mean": 0.0}}}
    pairs = {"jawOpen+mouthSmile_L": {"0.5": {"max": 0.002, "mean": 0.0001}, "1": {"max": 0.006, "mean": 0.001}}}
    s = summarise(shapes, pairs, 0.004)
    assert s["shapes@0.5"]["over_threshold"] == ["jawOpen"] and s["pairs@1"]["over_threshold"]
    r = {"file": "x.glb", "gltf_vertices": 1, "faces": 1, "blendshapes": 53, "uv": True, "albedo": None, "style": "s",
         "target": "identity:0", "template": "head", "threshold": 0.004, "summary": s, "clip": None,
         "exceeds": {k: v["over_threshold"] for k, v in s.items() if v["over_threshold"]}, "bake": False}
    assert "add --bake" in format_report(r)


def test_cli_animate_writes_glb(tmp_path, capsys, model):
    from mi_lego.cli import main

    out = tmp_path / "anim.glb"
    rc = main(["animate", "--style", "big_eyes", "--target", "identity:3", "--expressions", "jawOpen=0:1",
               "--frames", "4", "--template", "simplified", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and out.is_file() and "linearisation error" in text and "clip jawOpen (4 frames)" in text
    assert not list(tmp_path.glob("*.obj"))
    r = json.loads((tmp_path / "anim.glb.linearisation.json").read_text())
    assert r["uv"] is False and r["template"] == "simplified" and r["clip"]["frames"] == 4
    validator_or_skip()
    from mi_lego.export.validate import validate

    i = validate(out)[0]["issues"]
    assert (i["numErrors"], i["numWarnings"]) == (0, 0), i["messages"]


def test_mesh_target_rest_pose_is_the_stylized_target(tmp_path, model):
    """A mesh target: the rest pose is what ``mi-lego stylize`` writes (the target's own surface
    under the style), the morph targets D_T's; ``detail=False``: D_T(c), the paper's output."""
    from mi_lego.export import export_face, format_report
    from mi_lego.lego.stylize import load_style, stylize, stylize_target
    from mi_lego.mesh import loop_subdivide, save_mesh

    with torch.no_grad():
        v = model(model.sample_identity(1, 23, 0.8))[0].numpy()
    tv, tf = loop_subdivide(v, model.faces.numpy(), 1)
    path = tmp_path / "target.obj"
    save_mesh(path, torch.from_numpy(tv), torch.from_numpy(tf))
    style = load_style("big_eyes")
    r = export_face(tmp_path / "t.glb", style, str(path), clip=None, model=model, uv=False)
    assert r["surface"] == "target" and r["detail_coverage"] > 0.9
    assert "the target's own surface" in format_report(r)
    g, arr = _load(tmp_path / "t.glb")
    prim = g.meshes[0].primitives[0]
    pos = arr(prim.attributes.POSITION)
    ident = torch.tensor(g.asset.extras["mi_lego"]["identity"], dtype=torch.float32)[None]
    from mi_lego.lego.fit import fit_coefficients

    fit = fit_coefficients(str(path), model, method="auto")
    assert torch.allclose(fit.identity, ident, atol=1e-6)     # the same encoding as stylize
    want = stylize_target(str(path), style, "head", model, expression=torch.zeros(1, 53), fit=fit)["verts"]
    np.testing.assert_allclose(pos, want.numpy(), atol=2e-5)
    k = list(model.expression_names).index("jawOpen")
    E = torch.zeros(2, 53)
    E[1, k] = 1.0
    ref = stylize(style.net, ident.expand(2, -1), E, model.neutral)
    np.testing.assert_allclose(arr(prim.targets[k]["POSITION"]), (ref[1] - ref[0]).numpy(), atol=2e-6)
    r2 = export_face(tmp_path / "p.glb", style, str(path), clip=None, model=model, uv=False, detail=False)
    assert r2["surface"] == "D_T(c)"
    g2, arr2 = _load(tmp_path / "p.glb")
    np.testing.assert_allclose(arr2(g2.meshes[0].primitives[0].attributes.POSITION), ref[0].numpy(), atol=1e-6)
