"""Exemplars: recipes, sculpting (local, smooth, order-preserving), pair checks, residuals."""

import json

import numpy as np
import pytest
import torch

from mi_lego.lego.exemplars import (STYLE_ROOT, ExemplarError, identity_residual, init_exemplar, list_styles,
                            load_exemplar, read_recipe, sculpt)


def test_shipped_recipes_parse_and_meshes_are_ignored():
    names = list_styles()
    assert len(names) >= 4
    for n in names:
        r = read_recipe(STYLE_ROOT / n / "recipe.toml")
        assert r["name"] == n and r["edit"]
        gi = (STYLE_ROOT / n / ".gitignore").read_text()
        assert "*.obj" in gi  # ICT-derived meshes never committed


def test_sculpt_moves_only_the_handle_region_smoothly(face, exemplar):
    ms, mt, f = exemplar.ms.numpy(), exemplar.mt.numpy(), exemplar.faces.numpy()
    assert mt.shape == ms.shape and np.array_equal(f, face.faces.numpy())
    d = np.linalg.norm(mt - ms, axis=1)
    lm = face.landmarks.numpy()
    eyes = lm[face.landmark_groups["eye_left"] + face.landmark_groups["eye_right"]]
    dist_eye = np.min(np.linalg.norm(ms[:, None] - ms[eyes][None], axis=2), axis=1)
    r = read_recipe(STYLE_ROOT / "big_eyes" / "recipe.toml")["edit"][0]
    far = dist_eye > r["core"] + r["falloff"] + 1e-6
    assert far.sum() > 0.8 * len(ms)
    assert d[far].max() == 0.0  # everything outside handle + band is exactly unchanged
    # the eye opening (corner to corner) grew by the recipe's factor 1.4
    g = face.landmark_groups["eye_left"]
    w_s = np.linalg.norm(ms[lm[g[0]]] - ms[lm[g[3]]])
    w_t = np.linalg.norm(mt[lm[g[0]]] - mt[lm[g[3]]])
    assert w_t / w_s == pytest.approx(1.4, rel=0.02)
    # smooth: the displacement changes little along any edge compared with a hard cut-off edit
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    jump = np.linalg.norm((mt - ms)[e[:, 0]] - (mt - ms)[e[:, 1]], axis=1)
    assert jump.max() < 0.35 * d.max()


def test_sculpt_rejects_bad_region(face):
    with pytest.raises(ExemplarError, match="unknown edit region"):
        sculpt(face.neutral, face.faces, [{"region": "ear", "op": "scale", "factor": 2.0}], face)


def test_pair_checks_give_clear_errors(face, tmp_path):
    ex = init_exemplar(tmp_path / "ex", identity_seed=3, model=face)
    c = json.loads((tmp_path / "ex" / "coefficients.json").read_text())
    assert len(c["identity"]) == 100 and c["identity_seed"] == 3
    with pytest.raises(ExemplarError, match="M_T.obj is missing"):
        load_exemplar(tmp_path / "ex")
    from mi_lego.mesh import save_mesh

    save_mesh(tmp_path / "ex" / "M_T.obj", ex.ms[:-1], None)
    with pytest.raises(ExemplarError, match="11247 vertices, M_S has 11248"):
        load_exemplar(tmp_path / "ex")
    f = ex.faces.clone()
    f[5] = f[5].flip(0)
    save_mesh(tmp_path / "ex" / "M_T.obj", ex.ms, f)
    with pytest.raises(ExemplarError, match="triangle 5"):
        load_exemplar(tmp_path / "ex")
    save_mesh(tmp_path / "ex" / "M_T.obj", ex.ms * 1.01, ex.faces)
    assert load_exemplar(tmp_path / "ex").mt.shape == ex.ms.shape


def test_identity_residual(face, exemplar):
    r_s = identity_residual(exemplar.ms, face)
    r_t = identity_residual(exemplar.mt, face)
    assert r_s["rms"] < 1e-5  # M_S is in the identity span
    assert r_t["rms"] > 1e-3  # the sculpt is not


def test_shipped_styles_were_made_with_the_default_config():
    """Every shipped D_T was fine-tuned with the default config (configs/finetune.toml: geometric
    terms only, so no image encoder took part and none is recorded); a D_T that rendered must
    record the embedded encoder that ships now (a retrained encoder needs re-fine-tuned styles)."""
    import tomllib
    from pathlib import Path

    from mi_lego.image_encoders.embedded import EmbeddedEncoder
    from mi_lego.resources import config

    default = tomllib.loads(config("finetune").read_text())
    styles = sorted((Path(__file__).resolve().parents[2] / "mi_lego" / "assets" / "styles").glob("*/metrics.json"))
    assert len(styles) == 8
    fp = None
    for m in styles:
        rec = json.loads(m.read_text())
        used = tomllib.loads((m.parent / "config.resolved.toml").read_text())["config"]
        for key in ("transfer_loss", "w_transfer", "extra_width", "extra_only", "skip_renders", "iterations", "lr",
                    "w_vert", "w_clip", "seed"):
            assert used[key] == default[key], (m.parent.name, key)
        if used["skip_renders"]:
            assert rec["encoder_weights"] is None, m.parent.name
        else:
            fp = fp or EmbeddedEncoder.load().fingerprint
            assert rec["encoder"] == "embedded" and rec["encoder_weights"] == fp, m.parent.name


def test_shipped_styles_move_every_blend_shape_as_d_s(face):
    """The shipped method's D_T(z) - D_S(z) is one field for every identity and expression, so each
    blend shape displaces the stylized face exactly as it displaces D_S's (Table 1's ratio 1.00)."""
    from mi_lego.lego.stylize import load_style, style_ds, stylize

    st = load_style("toon")
    ds = style_ds(st)
    ident = face.sample_identity(2, 3, 0.8).repeat_interleave(3, 0)
    E = torch.zeros(6, face.n_expression)
    for j, name in enumerate(("jawOpen", "mouthSmile_L")):
        E[[1 + j, 4 + j], face.expression_names.index(name)] = 1.0
    with torch.no_grad():
        a, b = stylize(st.net, ident, E, face.neutral), stylize(ds, ident, E, face.neutral)
    moved = (b[1] - b[0]).norm(dim=-1).max()
    assert moved > 0.02
    for i in (1, 2, 4, 5):
        base = 0 if i < 3 else 3
        assert ((a[i] - a[base]) - (b[i] - b[base])).abs().max() < 1e-4 * float(moved) + 1e-6
    assert (a[0] - b[0]).norm(dim=-1).max() > 0.01  # and the style is there
