"""Input normalisation for MAGE: a landmark-free similarity alignment onto the neutral head.

DiffusionNet's inputs (positions + normals) are not invariant to placement, units or
rotation, so every input (mesh or point cloud, whole head or a face-only mask) is first
mapped into the normalised frame by a similarity ``x' = s R x + t`` found by ICP against
dense samples of the neutral template surface (the ICP family of
:mod:`mi_lego.mesh.registration`):

1. ~1,000 area-uniform samples of the input (mesh) or a seeded subset (point cloud);
2. 26 initial guesses: centroids matched, scale ``s0 = rms(reference) / rms(input)`` times
   {1, 0.7} (partial inputs such as masks have a smaller spread than a head), and
   rotations {none, +-20, +-40 deg about each axis};
3. every start runs a few trimmed point-to-point ICP iterations with scale (nearest
   reference point, the worst 10 % of pairs dropped, Umeyama closed form per iteration) on
   400 points; the 3 best are each refined on all points, their scale snapped to a unit,
   then point-to-plane rigid ICP; the lowest trimmed residual wins;
4. a second pass repeats 2-3 from where the first landed (its starts then sit around the
   frame's own pose) and is kept if its residual is lower.

Measured on 10 held-out heads x {mesh, mask, 5k-point cloud} x 2 random 30-degree
rotations in cm (`tests/mage/test_mage.py` checks the mesh case): the single refined
start of the first version landed a rotated full mesh up to 0.16 frame units (8 % of the
diagonal) away from the unrotated one in 3 of 4 faces; this version keeps full meshes
within 0.006, but 3 of the 40 mask / point-cloud cases still differ: a mask by 0.04, and
one cloud by 0.20 under both rotations (there the *unrotated* cloud lands in the other
basin). About 0.3 s per pass.

One-sided pairs (input -> reference) let partial inputs fit the part of the head they
cover. Because the result depends only on the input's shape, ``align(A x)`` equals
``align(x)`` composed with ``A^-1`` for any similarity ``A`` in the basin (tested up to
30 deg, any scale, any translation), so the encoder sees the same normalised input.
Training applies the same alignment to its inputs, so the encoder is trained on exactly
what it sees at inference (the shape's absolute size is normalised away with the units;
what that costs is measured in results/mage_validation.md).
"""

from __future__ import annotations

import numpy as np

from ..mesh.registration import (PointTarget, Similarity, axis_rotation, point_to_plane_icp,  # noqa: F401
                                 similarity_icp, umeyama)


#: Units an input may come in, as "input units per normalised unit" (FRAME_SCALE ~ 23.7 OBJ
#: units of ICT-FaceKit, i.e. centimetres). The estimated scale snaps to one of these.
def unit_candidates() -> dict[str, float]:
    from ..face import FRAME_SCALE

    F = float(FRAME_SCALE)
    return {"frame": 1.0, "cm (ICT OBJ)": F, "mm": 10.0 * F, "m": F / 100.0, "inch": F / 2.54}


class ReferenceAligner:
    """ICP onto fixed reference points ``ref float (M, 3)`` with normals ``ref_normals (M, 3)``.

    Args:
        ref, ref_normals: dense samples of the neutral template surface (normalised frame).
        trim: share of closest pairs kept per iteration.
        snap_units: snap the estimated scale to :func:`unit_candidates` when within
            ``snap_tol`` (a factor): inputs in the frame's own units keep their absolute size
            (an identity trait: about 4 % std over ICT identities), inputs in cm / mm / m /
            inches are rescaled exactly. Otherwise the similarity estimate is kept.
    """

    def __init__(self, ref: np.ndarray, ref_normals: np.ndarray, trim: float = 0.9, snap_units: bool = True,
                 snap_tol: float = 1.3):
        self.target = PointTarget(ref, ref_normals, trim)
        self.ref, self.ref_n, self.tree = self.target.ref, self.target.normals, self.target.tree
        self.trim, self.snap_units, self.snap_tol = float(trim), bool(snap_units), float(snap_tol)
        self.ref_center = self.ref.mean(0)
        self.ref_rms = float(np.sqrt(((self.ref - self.ref_center) ** 2).sum(1).mean()))

    def _residual(self, src: np.ndarray, T: Similarity) -> float:
        """Trimmed mean distance of ``T(src)`` to the reference (frame units)."""
        m = self.target.match(T.apply(src))
        return float(m.distance[m.keep].mean())

    def _similarity_icp(self, src: np.ndarray, T: Similarity, n_iter: int) -> tuple[Similarity, float]:
        """Point-to-point ICP with scale (coarse stage: robust from far away)."""
        T = similarity_icp(src, self.target, T, n_iter, scale=True, incremental=True)
        return T, self._residual(src, T)

    def _rigid_icp(self, src: np.ndarray, T: Similarity, n_iter: int, tol: float = 1e-9) -> tuple[Similarity, float]:
        """Point-to-plane rigid ICP at fixed scale (fine stage: converges tightly)."""
        T = point_to_plane_icp(src, self.target, T, n_iter, tol)
        return T, self._residual(src, T)

    def snap_scale(self, scale: float) -> tuple[float, str | None]:
        """The unit candidate within ``snap_tol`` of ``scale`` (as ``1 / units``), else ``scale``."""
        if self.snap_units:
            for name, units in unit_candidates().items():
                if abs(np.log(scale * units)) < np.log(self.snap_tol):
                    return 1.0 / units, name
        return float(scale), None

    def align(self, points: np.ndarray, coarse_iter: int = 6, fine_iter: int = 40, n_coarse: int = 400,
              n_refine: int = 3, refine_iter: int = 12, passes: int = 2) -> tuple[Similarity, dict]:
        """Similarity mapping ``points`` float (N, 3) onto the reference.

        Coarse: 26 starts (centroids matched; scale ``s0`` and ``0.7 s0``; no rotation or
        +-20 / +-40 degrees about each axis) run ``coarse_iter`` similarity-ICP iterations on
        ``n_coarse`` points; the ``n_refine`` best are each refined on all points (similarity,
        then the unit snap, then point-to-plane rigid ICP) and the lowest final residual wins.
        Why several are refined: from a start 30 degrees off, a few coarse iterations do not
        rank the basins reliably, and a single refined start landed a rotated copy of the same
        face up to 8 % of the diagonal away from the unrotated one (3 of 4 faces tested).

        Returns the transform and ``{"residual": trimmed mean distance (frame units),
        "units": snapped unit name or None, "scale_estimate": ICP scale}``.
        """
        src = np.asarray(points, np.float64)
        c = src.mean(0)
        rms = float(np.sqrt(((src - c) ** 2).sum(1).mean()))
        if not rms > 0:
            raise ValueError("cannot align: the input has zero extent")
        coarse = src[np.random.default_rng(1).choice(len(src), min(n_coarse, len(src)), replace=False)]
        s0 = self.ref_rms / rms
        rots = [np.eye(3)] + [axis_rotation(axis, deg) for axis in (0, 1, 2) for deg in (-40, -20, 20, 40)]
        starts = []
        for s in (s0, 0.7 * s0):
            for R in rots:
                T, e = self._similarity_icp(coarse, Similarity(s, R, self.ref_center - s * R @ c), coarse_iter)
                starts.append((e, len(starts), T))
        starts.sort(key=lambda x: (x[0], x[1]))
        best = None
        for _, _, T0 in starts[:max(1, n_refine)]:
            T, _ = self._similarity_icp(src, T0, refine_iter)
            scale, units = self.snap_scale(T.scale)
            # re-centre at the snapped scale, keep the rotation, then refine rigidly
            T1 = Similarity(scale, T.R, T.t + (T.scale - scale) * T.R @ c)
            T1, err = self._rigid_icp(src, T1, fine_iter)
            if best is None or err < best[1] - 1e-9:
                best = (T1, err, units, float(T0.scale))
        T, err, units, s_est = best
        if passes > 1:  # again from where this pass landed: the starts now sit around the frame's own pose
            T2, info2 = self.align(T.apply(src), coarse_iter, fine_iter, n_coarse, n_refine, refine_iter, passes - 1)
            if info2["residual"] < err - 1e-9:
                T = T.then(T2)
                err = info2["residual"]
        return T, {"residual": err, "units": units, "scale_estimate": s_est}
