"""Deformation Transfer (Sumner & Popovic 2004) on the head topology: exactness, invariance,
style transfer onto a new identity, a remeshed target, bad input."""

import time

import numpy as np
import pytest
import torch

from mi_lego.eval.deformation_transfer import (deformation_gradients, deformation_transfer, dt_markers,
                                               triangle_correspondence)
from mi_lego.face.model import FACE_SURFACE_VERTS
from mi_lego.mesh.registration import closest_points
from mi_lego.mesh import MeshError, loop_subdivide
from mi_lego.lego.exemplars import STYLE_ROOT, ensure_style, read_recipe, sculpt


@pytest.fixture(scope="module")
def markers(head_model):
    return dt_markers(head_model)


def _pair(name):
    ex = ensure_style(name)
    return ex.ms.numpy(), ex.mt.numpy(), ex.faces.numpy()


def _rotation(deg, axis):
    a = np.radians(deg)
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


def test_markers_are_landmarks_plus_a_forehead_grid(head_model, markers):
    lm, v = head_model.landmarks.numpy(), head_model.neutral.numpy()
    assert markers.dtype == np.int64 and markers.shape == (77,)
    assert (markers[:68] == lm).all() and len(np.unique(markers)) == 77
    fh = v[markers[68:]]
    assert (markers[68:] < FACE_SURFACE_VERTS).all() and (fh[:, 2] > 0).all()
    assert fh[:, 1].min() > v[lm[17:27], 1].max()  # above the brows
    assert (np.diff(fh[:, 1].reshape(3, 3).mean(1)) > 0).all()  # rows go up


def test_gradients_of_a_similarity_are_that_similarity(head_model):
    # S&P's normal scaled by 1/sqrt(|n|) makes the gradient exact for rotation + uniform scale
    v, f = head_model.neutral.numpy().astype(np.float64), head_model.faces.numpy()
    A = 1.3 * _rotation(35, [1, 2, 0.5])
    T = deformation_gradients(v, f, v @ A.T + 0.2)
    assert T.shape == (len(f), 3, 3)
    assert np.abs(T - A).max() < 1e-6


def test_same_topology_reproduces_the_exemplar(markers):
    ms, mt, f = _pair("big_eyes")
    assert (triangle_correspondence(ms, f, ms, f) == np.arange(len(f))).all()
    t0 = time.perf_counter()
    out = deformation_transfer(ms, f, mt, ms, f, markers, markers)
    dt = time.perf_counter() - t0
    err = float(np.abs(out - mt).max())
    print(f"same topology ({len(ms)} verts): max error {err:.2e}, {dt:.2f} s")
    assert out.dtype == np.float32 and out.shape == ms.shape
    assert err < 1e-4


def test_invariant_to_a_rigid_motion_of_the_target(head_model, markers):
    ms, mt, f = _pair("big_eyes")
    T = head_model(head_model.sample_identity(1, 777, 0.8))[0].numpy()
    R, t = _rotation(20, [0.3, 1, 0.2]), np.array([0.4, -0.2, 1.5])
    moved = (T.astype(np.float64) @ R.T + t).astype(np.float32)
    a = deformation_transfer(ms, f, mt, T, f, markers, markers)
    b = deformation_transfer(ms, f, mt, moved, f, markers, markers)
    assert np.abs(b - (a.astype(np.float64) @ R.T + t)).max() < 1e-4


@pytest.mark.parametrize("style", ["big_eyes", "short_nose"])
def test_transfers_the_style_onto_a_new_identity(head_model, markers, style):
    ms, mt, f = _pair(style)
    with torch.no_grad():
        T = head_model(head_model.sample_identity(1, 777, 0.8))[0].numpy()
    gt = sculpt(T, f, read_recipe(STYLE_ROOT / style / "recipe.toml")["edit"], head_model)
    out = deformation_transfer(ms, f, mt, T, f, markers, markers)
    d_dt, d_gt = (out - T)[:FACE_SURFACE_VERTS], (gt - T)[:FACE_SURFACE_VERTS]
    frac = 1 - np.linalg.norm(d_dt - d_gt, axis=1).mean() / np.linalg.norm(d_gt, axis=1).mean()
    print(f"{style}: style fraction {frac:.3f}")  # measured 0.806 big_eyes, 0.824 short_nose
    assert frac > 0.5


def test_loop_subdivided_target(markers):
    ms, mt, f = _pair("big_eyes")
    v2, f2 = loop_subdivide(ms, f, 1)  # the original vertices keep their indices: same markers
    t0 = time.perf_counter()
    out = deformation_transfer(ms, f, mt, v2, f2, markers, markers, registered_src=ms)
    dt = time.perf_counter() - t0
    _, fi, bary = closest_points(ms, v2, f2)  # M_S's vertices on the subdivided surface

    def at(x):
        return np.einsum("nk,nkd->nd", bary, np.asarray(x, np.float64)[f2[fi]])

    pos = np.linalg.norm(at(out) - mt, axis=1)
    disp = np.linalg.norm((at(out) - at(v2)) - (mt - ms), axis=1)
    print(f"loop-1 ({len(v2)} verts): vs M_T max {pos.max():.2e} mean {pos.mean():.2e}; "
          f"displacement error max {disp.max():.2e}; {dt:.2f} s")
    # measured: position max 5.3e-3 (Loop's own smoothing of the surface), mean 3.5e-4;
    # displacement max 5.3e-4 (of |M_T - M_S| up to 0.038)
    assert pos.mean() < 1e-3 and pos.max() < 1e-2
    assert disp.max() < 2e-3


def test_a_piece_without_markers_follows_the_source(markers):
    # a tetrahedron next to the head, no marker on it: moved by the source, it must follow
    ms, mt, f = _pair("big_eyes")
    tet = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]], np.float32) + [0.8, 0, 0]
    tf = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]) + len(ms)
    v, faces = np.concatenate([ms, tet]), np.concatenate([f, tf])
    deformed = np.concatenate([mt, tet + [0.01, -0.02, 0.03]])
    out = deformation_transfer(v, faces, deformed, v, faces, markers, markers)
    assert np.isfinite(out).all() and np.abs(out - deformed).max() < 1e-4


def test_bad_input_raises_one_clear_error(markers):
    ms, mt, f = _pair("big_eyes")
    nan = ms.copy()
    nan[5] = np.nan
    with pytest.raises(MeshError, match="NaN or inf"):
        deformation_transfer(ms, f, mt, nan, f, markers, markers)
    with pytest.raises(MeshError, match="src_deformed has shape"):
        deformation_transfer(ms, f, mt[:-1], ms, f, markers, markers)
    with pytest.raises(MeshError, match="at least 4 distinct"):
        deformation_transfer(ms, f, mt, ms, f, markers[:3], markers[:3])
    flat = ms.copy()
    flat[f[0, 2]] = flat[f[0, 0]]  # triangle 0 collapses
    with pytest.raises(MeshError, match="zero-area"):
        deformation_transfer(ms, f, mt, flat, f, markers, markers)
