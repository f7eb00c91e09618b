"""`mi-lego reconstruct` end to end on a real photo (tiny settings): the outputs exist and the JSON
records the schedule that ran."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("dlib", reason="the [dlib] extra is not installed")
skimage_data = pytest.importorskip("skimage.data")


@pytest.mark.parametrize("flag,light_first,slide,check", [([], True, True, True), (["--no-light-first"], False, True, True),
                                                          (["--light-first", "--no-slide-contour"], True, False, True),
                                                          (["--slide-contour", "--no-contour-check"], True, True, False)])
def test_cli_reconstruct_records_the_schedule(tmp_path, capsys, flag, light_first, slide, check):
    """The light-first schedule is the default; --no-light-first switches it off; the sliding jaw
    contour is the default too (both fits), --no-slide-contour fixes it to its offset vertices; the
    off-skin contour check is on by default (nothing flagged on this photo), --no-contour-check off."""
    from PIL import Image

    from mi_lego.cli import main
    from mi_lego.reconstruct.photometric import LIGHT_FIRST

    photo = tmp_path / "astronaut.png"
    Image.fromarray(skimage_data.astronaut()).save(photo)
    out = tmp_path / "out"
    args = ["reconstruct", str(photo), "--out", str(out), "--quiet", "--min-eye-px", "40", "--iters", "4",
            "--lm-iters", "20", "--res", "32", "--spp", "1"] + flag
    assert main(args) == 0, capsys.readouterr().err
    rec = json.loads((out / "reconstruction.json").read_text())
    assert rec["settings"]["light_first"] is light_first and rec["settings"]["iters"] == 4
    assert rec["settings"]["refine"] == (LIGHT_FIRST if light_first else {})
    assert rec["settings"]["slide_contour"] is slide
    assert rec["settings"]["check_contour"] is check and rec["metrics"]["contour_left_out"] == [[]]
    assert all((out / f).is_file() for f in rec["files"])


def test_cli_reconstruct_writes_the_interior(tmp_path, capsys):
    """The eyes and mouth interior comes with the reconstruction: two PLYs of ICT's parts with
    colours, and the JSON's per-part record; the astronaut's open smile and eyes are seen."""
    from PIL import Image

    from mi_lego.cli import main
    from mi_lego.face import FaceModel
    from mi_lego.reconstruct.interior import PART_NAMES, interior_topology, read_interior_ply

    photo = tmp_path / "astronaut.png"
    Image.fromarray(skimage_data.astronaut()).save(photo)
    out = tmp_path / "out"
    args = ["reconstruct", str(photo), "--out", str(out), "--quiet", "--min-eye-px", "40", "--iters", "2",
            "--lm-iters", "20", "--res", "64", "--spp", "1"]
    assert main(args) == 0, capsys.readouterr().err
    rec = json.loads((out / "reconstruction.json").read_text())
    assert {"interior.ply", "interior_neutral.ply"} <= set(rec["files"])
    parts = rec["interior"]["parts"]
    assert set(parts) == set(PART_NAMES)
    assert parts["sclera_left"]["seen"] > 0 and parts["sclera_right"]["seen"] > 0 and parts["teeth"]["seen"] > 0
    full = FaceModel("full")
    it = interior_topology(full.faces.numpy(), full.n_verts)
    v_fit, alb = read_interior_ply(out / "interior.ply", it)
    v_neu, _ = read_interior_ply(out / "interior_neutral.ply", it)
    assert np.isfinite(v_fit).all() and 0 <= alb.min() and alb.max() <= 1
    assert np.abs(v_fit - v_neu).max() > 1e-3  # the smile moves the jaw and teeth
    # render_avatar: the written reconstruction as the photo saw it; the interior fills the eyes
    from skimage.draw import polygon

    from mi_lego.reconstruct.pipeline import render_avatar

    crop, lmc, img = render_avatar(out, rec, skimage_data.astronaut(), res=96, spp=4)
    _, _, head_only = render_avatar(out, rec, skimage_data.astronaut(), res=96, spp=4, interior=False)
    assert img.shape == (96, 96, 3) and np.isfinite(img).all() and crop.srgb.shape == (96, 96, 3)
    eyes = np.zeros((96, 96), bool)
    for idx in (range(36, 42), range(42, 48)):
        rr, cc = polygon(lmc[list(idx), 1], lmc[list(idx), 0], eyes.shape)
        eyes[rr, cc] = True
    assert img[eyes].mean() > 2 * head_only[eyes].mean(), (img[eyes].mean(), head_only[eyes].mean())
    assert np.abs(img - head_only)[~eyes].mean() < np.abs(img - head_only)[eyes].mean()


def test_interior_is_skipped_without_the_full_model(tmp_path):
    """A data folder with the head model only: no interior, one note, the fit's own renders."""
    from types import SimpleNamespace

    from mi_lego.face import FaceModel
    from mi_lego.reconstruct.pipeline import fit_interior

    head = FaceModel("head")
    for f in (head.data_path, head.data_path.parent / "vertex_indices.json"):
        (tmp_path / f.name).symlink_to(f)
    only_head = FaceModel("head", data_dir=tmp_path)
    renders = [np.zeros((4, 4, 3), np.float32)]
    inner, record, out = fit_interior(only_head, None, SimpleNamespace(renders=renders), [None], 4)
    assert inner is None and out is renders
    assert "interior left out" in record["skipped"]


def test_avatar_glb_is_the_face_model(tmp_path):
    """avatar.glb's linear blend of morph targets is ICT-FaceKit at the identity, head and interior
    alike, for any weights; the texture and vertex colours are carried."""
    import torch

    from mi_lego.export.avatar import avatar_export
    from mi_lego.export.gltf import accessor_array, read_gltf, write_gltf
    from mi_lego.export.uv import ict_uvs
    from mi_lego.face import FaceModel
    from mi_lego.reconstruct.interior import interior_topology

    head, full = FaceModel("head"), FaceModel("full")
    uvs = ict_uvs(head.faces.numpy(), head.n_verts)
    it = interior_topology(full.faces.numpy(), full.n_verts)
    rng = np.random.default_rng(3)
    it.albedo = rng.uniform(0, 1, (it.n_verts, 3)).astype(np.float32)
    ident = head.sample_identity(1, 5, 0.8)[0].numpy()
    e_fit = rng.uniform(0, 0.6, head.n_expression).astype(np.float32)
    png = (tmp_path / "a.png")
    from PIL import Image

    Image.fromarray(np.full((8, 16, 3), 200, np.uint8)).save(png)
    write_gltf(tmp_path / "avatar.glb", avatar_export(head, uvs, ident, e_fit, png.read_bytes(), full, it))
    doc, data = read_gltf(tmp_path / "avatar.glb")
    face, inner = doc["meshes"][0]["primitives"]
    assert doc["meshes"][0]["extras"]["targetNames"] == list(head.expression_names)
    w = rng.uniform(0, 1, head.n_expression).astype(np.float32)
    with torch.no_grad():
        want_full = full(torch.as_tensor(ident)[None], torch.as_tensor(w)[None])[0].numpy()
    for prim, want in ((face, want_full[:head.n_verts][uvs.source]), (inner, want_full[it.index])):
        got = accessor_array(doc, data, prim["attributes"]["POSITION"]).astype(np.float64)
        for k, t in enumerate(prim["targets"]):
            got = got + w[k] * accessor_array(doc, data, t["POSITION"])
        assert np.abs(got - want).max() < 1e-4
    colors = accessor_array(doc, data, inner["attributes"]["COLOR_0"])
    assert np.abs(colors - it.albedo).max() < 1e-6
    assert doc["materials"][face["material"]]["pbrMetallicRoughness"]["baseColorTexture"]["index"] == 0
    assert doc["materials"][inner["material"]]["doubleSided"] is True
    clip = accessor_array(doc, data, doc["animations"][0]["samplers"][0]["output"]).reshape(3, -1)
    np.testing.assert_allclose(clip[1], e_fit, atol=1e-7)


def test_cli_reconstruct_deterministic_gives_the_same_bytes(tmp_path, capsys):
    """--deterministic: two runs give byte-identical meshes, albedo, interior and avatar (one Dr.Jit
    and one torch thread; by default the adjoint's float atomics on 2+ threads make runs differ),
    the record says so, and both thread counts are back where they were afterwards."""
    import hashlib

    import drjit as dr
    import torch
    from PIL import Image

    from mi_lego.cli import main

    photo = tmp_path / "astronaut.png"
    Image.fromarray(skimage_data.astronaut()).save(photo)
    before = (dr.thread_count(), torch.get_num_threads())
    digests = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        args = ["reconstruct", str(photo), "--out", str(out), "--quiet", "--min-eye-px", "40", "--iters", "12",
                "--lm-iters", "30", "--res", "48", "--spp", "2", "--deterministic"]
        assert main(args) == 0, capsys.readouterr().err
        rec = json.loads((out / "reconstruction.json").read_text())
        assert rec["settings"]["deterministic"] is True
        assert (dr.thread_count(), torch.get_num_threads()) == before
        digests.append({f: hashlib.sha256((out / f).read_bytes()).hexdigest()
                        for f in ("mesh.obj", "neutral.obj", "albedo.png", "interior.ply", "avatar.glb", "figure.png")})
    assert digests[0] == digests[1]



def test_albedo_at_limit_counts_the_face_tile():
    from mi_lego.reconstruct.pipeline import albedo_at_limit

    a = np.full((8, 16, 3), 0.5, np.float32)
    a[:2, :8, 1] = 1.0  # a quarter of the face tile, one channel clipped
    a[:, 8:] = 1.0  # the other tile does not count
    assert albedo_at_limit(a) == 0.25
    assert albedo_at_limit(np.zeros((8, 16, 3))) == 0.0


def test_cli_reconstruct_light_peak_holds_the_peak_irradiance(tmp_path, capsys):
    """--light-peak E: the record's refine settings carry ``gauge_peak`` E and the albedo cap. Far too
    low an E for the photo (0.3) would clip the albedo: the cap raises the light's peak irradiance factor
    ambient + sun / pi instead, and nothing clips. Without the cap (a library caller's ``albedo_cap``
    None) the peak ends at E, the albedo clips, and the record says so. ``warmup``: no peak held."""
    from PIL import Image

    from mi_lego.cli import main
    from mi_lego.reconstruct.pipeline import reconstruct

    photo = tmp_path / "astronaut.png"
    Image.fromarray(skimage_data.astronaut()).save(photo)
    small = ["--quiet", "--min-eye-px", "40", "--iters", "6", "--lm-iters", "20", "--res", "32", "--spp", "1"]

    def peak_of(rec):
        light = rec["lighting"][0]
        return float((np.asarray(light["ambient_rgb"]) + np.asarray(light["sun_irradiance_rgb"]) / np.pi).mean())

    assert main(["reconstruct", str(photo), "--out", str(tmp_path / "capped"), *small, "--light-peak", "0.3"]) == 0, \
        capsys.readouterr().err
    capsys.readouterr()
    rec = json.loads((tmp_path / "capped" / "reconstruction.json").read_text())
    assert rec["settings"]["refine"]["gauge_peak"] == 0.3 and rec["settings"]["refine"]["albedo_cap"] == 0.95
    assert peak_of(rec) > 0.45, peak_of(rec)  # raised
    capped = rec["metrics"]["albedo_at_limit"]

    rec = reconstruct([photo], tmp_path / "clipped", min_eye_px=40, iters=6, lm_iters=20, res=32, spp=1,
                      progress=False, light_peak=0.3, refine_kw={"albedo_cap": None})
    assert abs(peak_of(rec) - 0.3) < 1e-4, peak_of(rec)
    # (the albedo-only polish after the fit, light held, is not capped: at this tiny size its 20
    # steps still push a few texels to the limit; the portraits' full fits end at 0-0.01 %)
    assert rec["metrics"]["albedo_at_limit"] > max(0.02, 3 * capped), (rec["metrics"]["albedo_at_limit"], capped)
    note = [n for n in rec["notes"][str(photo)] if "upper limit" in n]
    assert len(note) == 1 and "the default --light-peak raises the light" in note[0], note

    assert main(["reconstruct", str(photo), "--out", str(tmp_path / "warm"), *small, "--light-peak", "warmup"]) == 0
    rec = json.loads((tmp_path / "warm" / "reconstruction.json").read_text())
    assert "gauge_peak" not in rec["settings"]["refine"] and "albedo_cap" not in rec["settings"]["refine"]
    assert rec["settings"]["refine"]["gauge"] == 0.34


def test_smooth_fit_keeps_its_own_gauge(tmp_path):
    """``smooth_fit`` overrides the default schedule's peak and cap (they need a fractional gauge):
    the fit runs, and its gauge holds the mean ambient at ``ambient0`` (0.45) from the first step."""
    from PIL import Image

    from mi_lego.reconstruct.pipeline import reconstruct

    photo = tmp_path / "astronaut.png"
    Image.fromarray(skimage_data.astronaut()).save(photo)
    rec = reconstruct([photo], tmp_path / "out", min_eye_px=40, iters=6, lm_iters=20, res=32, spp=1,
                      progress=False, smooth_fit=True)
    refine = rec["settings"]["refine"]
    assert refine["gauge"] is True and refine["gauge_peak"] is None and refine["albedo_cap"] is None
    assert abs(float(np.mean(rec["lighting"][0]["ambient_rgb"])) - 0.45) < 1e-4


def test_cli_reconstruct_light_colour(tmp_path, capsys):
    """The default light-first schedule fits one colour for each photo's ambient and sun (the record
    says so, and the two come out with one chromaticity); --light-colour free gives back six free
    channels. The record carries dlib's landmark spread (this photo: a sound detection, nothing left
    out). A bad value from a library caller: one clear error, nothing written."""
    from PIL import Image

    from mi_lego.cli import main
    from mi_lego.reconstruct import ReconstructError
    from mi_lego.reconstruct.detect import UNSTABLE_SPREAD
    from mi_lego.reconstruct.pipeline import reconstruct

    photo = tmp_path / "astronaut.png"
    Image.fromarray(skimage_data.astronaut()).save(photo)
    small = ["--quiet", "--min-eye-px", "40", "--iters", "6", "--lm-iters", "20", "--res", "32", "--spp", "1"]

    def chroma_gap(rec):
        light = rec["lighting"][0]
        a, s = np.asarray(light["ambient_rgb"]), np.asarray(light["sun_irradiance_rgb"])
        return float(np.abs(a / a.mean() - s / s.mean()).max())

    assert main(["reconstruct", str(photo), "--out", str(tmp_path / "shared"), *small]) == 0, capsys.readouterr().err
    rec = json.loads((tmp_path / "shared" / "reconstruction.json").read_text())
    assert rec["settings"]["refine"]["shared_light_colour"] is True and chroma_gap(rec) < 1e-5
    assert rec["left_out"] == [] and 0 <= rec["detections"][0]["landmark_spread_pct_eye"] < 100 * UNSTABLE_SPREAD
    assert main(["reconstruct", str(photo), "--out", str(tmp_path / "free"), *small, "--light-colour", "free"]) == 0
    rec = json.loads((tmp_path / "free" / "reconstruction.json").read_text())
    assert rec["settings"]["refine"]["shared_light_colour"] is False and chroma_gap(rec) > 1e-4
    with pytest.raises(ReconstructError, match="light colour"):
        reconstruct([photo], tmp_path / "bad", light_colour="pink", progress=False)
    assert not (tmp_path / "bad").exists()
