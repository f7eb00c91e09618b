"""Registration: Umeyama, rotations, closest points, the ICP family (mi_lego.mesh.registration)."""

import numpy as np
import pytest

from mi_lego.mesh.registration import (PointTarget, Similarity, SurfaceTarget, axis_rotation, closest_points,
                                       point_to_plane_icp, rotation, similarity_icp, umeyama)
from mi_lego.testing import icosphere


def test_umeyama_recovers_a_similarity_and_weights_matter():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(100, 3))
    T = Similarity(2.5, axis_rotation([1, 2, 3], 40), np.array([1.0, -2, 3]))
    est = umeyama(src, T.apply(src))
    assert est.scale == pytest.approx(2.5) and np.allclose(est.R, T.R) and np.allclose(est.t, T.t)
    R, t, s = est  # unpacks as (R, t, s)
    assert np.allclose(R, T.R) and s == pytest.approx(2.5)
    assert np.isclose(np.linalg.det(est.R), 1.0)
    rigid = umeyama(src, T.apply(src), scale=False)
    assert rigid.scale == 1.0 and np.allclose(rigid.R, T.R)
    # an outlier pulls the unweighted fit; weight 0 on it removes it exactly
    dst = T.apply(src)
    dst[0] += 10.0
    w = np.ones(len(src))
    w[0] = 0.0
    assert not np.allclose(umeyama(src, dst).R, T.R, atol=1e-3)
    assert np.allclose(umeyama(src, dst, w=w).R, T.R)
    # a reflection is never returned
    assert np.isclose(np.linalg.det(umeyama(src, src * [-1, 1, 1]).R), 1.0)


def test_similarity_algebra():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(20, 3))
    A = Similarity(1.7, axis_rotation(2, 30), np.array([0.5, 0, -1]))
    B = Similarity(0.4, rotation([0.1, -0.3, 0.2]), np.array([0, 2.0, 0]))
    assert np.allclose(A.then(B).apply(x), B.apply(A.apply(x)))
    assert np.allclose(A.inverse(A.apply(x)), x)
    assert np.allclose(A.apply_vectors(x), x @ A.R.T)
    assert np.allclose(Similarity.identity().apply(x), x)


def test_rotations_are_the_right_ones():
    assert np.allclose(axis_rotation(2, 90) @ [1, 0, 0], [0, 1, 0])  # z: x -> y
    assert np.allclose(axis_rotation(0, 90) @ [0, 1, 0], [0, 0, 1])  # x: y -> z
    assert np.allclose(axis_rotation([0, 0, 5], 90), axis_rotation(2, 90))  # the axis is normalised
    w = np.array([0.3, -0.2, 0.5])
    R = rotation(w)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
    assert np.allclose(R @ w, w)  # the axis is fixed
    assert np.allclose(np.degrees(np.arccos((np.trace(R) - 1) / 2)), np.degrees(np.linalg.norm(w)))
    assert np.array_equal(rotation(np.zeros(3)), np.eye(3))


def test_closest_points_on_a_sphere():
    v, f = icosphere(3, radius=1.0, center=(0, 0, 0))
    rng = np.random.default_rng(2)
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sqd, fi, bary = closest_points(1.5 * d, v, f)
    q = np.einsum("nk,nkd->nd", bary, v.astype(np.float64)[f[fi]])
    assert np.allclose(np.sqrt(sqd), np.linalg.norm(1.5 * d - q, axis=1))
    assert np.allclose(np.sqrt(sqd), 0.5, atol=0.01)  # the polyhedron lies within 1% of the unit sphere
    assert (bary >= -1e-9).all() and np.allclose(bary.sum(1), 1)


@pytest.mark.parametrize("incremental", [False, True])
def test_similarity_icp_recovers_a_placement(incremental):
    v, f = icosphere(4, radius=1.0, center=(0, 0, 0))
    v = (v * [1.0, 0.8, 0.6]).astype(np.float64)  # an ellipsoid: the rotation is determined
    rng = np.random.default_rng(3)
    src = v[rng.choice(len(v), 400, replace=False)]
    A = Similarity(1.05, axis_rotation([0.2, 1, 0.1], 2), np.array([0.01, -0.005, 0.005]))
    moved = A.apply(src)  # find the inverse placement: moved -> v
    if incremental:  # src are points of the target: the composed steps land on them exactly
        T = similarity_icp(moved, PointTarget(v, trim=1.0), Similarity.identity(), 60, incremental=True)
        assert np.abs(T.apply(moved) - src).max() < 1e-9 and T.scale == pytest.approx(1 / 1.05, rel=1e-9)
    else:  # closest surface points (src are vertices; the polyhedron's faces lie a little inside)
        T = similarity_icp(moved, SurfaceTarget(v, f, keep=1.0), Similarity.identity(), 60)
        assert np.abs(T.apply(moved) - src).max() < 0.005 and T.scale == pytest.approx(1 / 1.05, rel=1e-3)


def test_point_to_plane_icp_converges_tightly():
    v, f = icosphere(3, radius=1.0, center=(0, 0, 0))
    v = (v * [1.0, 0.8, 0.6]).astype(np.float64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for c in range(3):
        np.add.at(n, f[:, c], fn)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    A = Similarity(1.0, axis_rotation([1, 0.3, 0], 4), np.array([0.02, 0.01, -0.01]))
    T = point_to_plane_icp(A.apply(v), PointTarget(v, n, trim=1.0), Similarity.identity(), 40)
    assert np.abs(T.apply(A.apply(v)) - v).max() < 1e-4 and T.scale == 1.0


def test_the_two_rotation_evaluations_agree():
    rng = np.random.default_rng(5)
    for w in [*rng.normal(size=(5, 3)), np.array([1e-3, 0, 0]), np.zeros(3)]:
        assert np.allclose(rotation(w), rotation(w, method="rodrigues"), atol=1e-15)
    with pytest.raises(ValueError, match="method"):
        rotation(np.zeros(3), method="euler")
