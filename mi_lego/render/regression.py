"""Render regression: reference renders with a per-pixel variance, and the folder-vs-folder Z-test.

A *reference* (``mi-lego render --reference``) is the mean of ``passes`` independent renders
(sampler seeds :func:`pass_seed`) of ``spp / passes`` samples each; its ``variance.R/G/B``
channels hold the variance **of the mean** (sample variance over the passes / passes) and its
header ``variance_of = mean``, ``passes`` and ``spp`` (total). References written by
``scripts/make_render_refs.py`` hold the per-sample variance instead (no ``variance_of``).

:func:`regression_test` compares a test folder with a reference folder: per pixel and channel
t = (test - ref) / sqrt(var_test + var_ref), where var_test is the test render's own variance
when it has one, else the reference's per-sample variance over the test's spp; two-sided
p-values from Student's t (degrees of freedom: passes - 1, Welch-Satterthwaite when both
have their own variance; normal for per-sample variances); one Sidak-corrected level over
all pixels, channels **and views**; the test passes when no value falls below it and the two
folders hold the same views.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from .errors import RenderError

#: Family-wise false-alarm level of one regression test (all views together).
SIGNIFICANCE = 0.01
#: Lower bound of the per-sample variance (rare-event pixels: see docs/render.md).
VARIANCE_FLOOR = 2e-3
#: Default number of independent passes of a reference render.
PASSES = 32


def pass_seed(seed: int, k: int) -> int:
    """Sampler seed of pass ``k`` of a reference rendered with ``seed`` (apart from plain renders' seeds)."""
    return 1_000_003 * (int(seed) + 1) + 7919 * (k + 1)


def sidak_alpha(significance: float, n: int) -> float:
    """Per-test level whose family-wise false-alarm rate over ``n`` independent tests is ``significance``."""
    return float(-np.expm1(np.log1p(-significance) / max(int(n), 1)))


def p_values(diff: np.ndarray, var: np.ndarray, dof=None) -> np.ndarray:
    """Two-sided p-values of ``diff / sqrt(var)``: normal for ``dof`` None / inf, else Student t."""
    from scipy.special import erfc, stdtr

    t = np.abs(diff) / np.sqrt(var)
    if dof is None or np.all(np.isinf(dof)):
        return erfc(t / math.sqrt(2.0))
    return 2.0 * stdtr(dof, -t)


def render_reference(renderer, verts, passes: int = PASSES, seed: int = 0,
                     jitter_seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of the mean, float32 (n_views, H, W, 3) each, of ``passes`` independent
    renders of ``verts`` (1, V, 3) at ``renderer.spp`` samples each."""
    import torch

    if passes < 2:
        raise RenderError(f"a reference needs at least 2 passes, got {passes}")
    total = total2 = 0.0
    with torch.no_grad():
        for k in range(passes):
            x = renderer(verts, seed=pass_seed(seed, k), jitter_seed=jitter_seed)[0].numpy().astype(np.float64)
            total, total2 = total + x, total2 + x * x
    mean = total / passes
    var = np.maximum(total2 / passes - mean * mean, 0.0) * passes / (passes - 1) / passes
    return mean.astype(np.float32), var.astype(np.float32)


def _estimate(path: Path, spp_override: int | None = None):
    """(mean, variance of the mean or None, samples, degrees of freedom) of one EXR."""
    from .exr import read_exr

    ch, hdr = read_exr(path)
    if "RGB" not in ch:
        raise RenderError(f"{path}: no R, G, B channels")
    spp = spp_override or (int(hdr["spp"]) if hdr.get("spp", "").isdigit() else None)
    var, dof = ch.get("variance"), math.inf
    if var is not None and hdr.get("variance_of") == "mean":
        dof = int(hdr.get("passes", "2")) - 1
    elif var is not None:  # per-sample variance (scripts/make_render_refs.py)
        if not spp:
            raise RenderError(f"{path}: per-sample variance but no spp in its header")
        var = var / spp
    if var is not None and var.shape != ch["RGB"].shape:
        raise RenderError(f"{path}: variance is {var.shape}, RGB {ch['RGB'].shape}")
    return ch["RGB"].astype(np.float64), None if var is None else var.astype(np.float64), spp, dof


def view_files(folder: Path) -> dict[str, Path]:
    """``{view: path}`` of the EXRs in ``folder``, or of the one EXR file ``folder``."""
    folder = Path(folder)
    if folder.is_file():
        return {folder.stem: folder}
    if not folder.is_dir():
        raise RenderError(f"{folder}: no such file or folder")
    return {p.stem: p for p in sorted(folder.glob("*.exr"))}


def pair_views(reference, test) -> tuple[dict[str, Path], dict[str, Path]]:
    """``({view: path}, {view: path})`` of two folders, or of two files (under the reference's name)."""
    ref, tst = view_files(reference), view_files(test)
    if Path(reference).is_file() != Path(test).is_file():
        raise RenderError("give two EXR files or two folders")
    if Path(reference).is_file():
        tst = {next(iter(ref)): Path(test)}
    if not ref:
        raise RenderError(f"{reference}: no EXR files")
    return ref, tst


def regression_test(reference: str | os.PathLike, test: str | os.PathLike, significance: float = SIGNIFICANCE,
                    variance_floor: float = VARIANCE_FLOOR, spp: int | None = None) -> dict:
    """Z-test (t-test) of the test render(s) against the reference render(s), see the module doc.

    ``reference`` / ``test``: two folders of ``<view>.exr`` or two EXR files. ``spp``: the test
    renders' spp when their headers lack it. Raises :class:`RenderError` for bad input (no
    views, no variance in the reference, shapes that differ).
    Returns dict(passed, alpha, n_tests, missing, extra, views={view: dict(failed_pixels,
    min_p, max_t, failed (H, W) bool, diff (H, W, 3))}).
    """
    ref, tst = pair_views(reference, test)
    pv, out = {}, {}
    for view in sorted(set(ref) & set(tst)):
        mb, vb, nb, db = _estimate(ref[view])
        ma, va, na, da = _estimate(tst[view], spp)
        if vb is None:
            raise RenderError(f"{ref[view]}: no variance.R/G/B channels; render references with "
                              "`mi-lego render --reference`")
        if ma.shape != mb.shape:
            raise RenderError(f"{tst[view]}: {ma.shape[1]}x{ma.shape[0]} px, reference {ref[view]} "
                              f"{mb.shape[1]}x{mb.shape[0]}")
        if va is None:
            if not na:
                raise RenderError(f"{tst[view]}: no spp in its header and no variance channels (give --spp)")
            va, dof = vb * nb / na, db  # the reference's per-sample variance, over the test's samples
        else:
            den = np.where(va > 0, va * va / da, 0.0) + np.where(vb > 0, vb * vb / db, 0.0)
            dof = np.where(den > 0, (va + vb) ** 2 / np.maximum(den, 1e-300), math.inf)
        floor = variance_floor * (1.0 / (na or nb) + 1.0 / nb)
        var = np.maximum(va + vb, floor)
        pv[view] = p_values(ma - mb, var, dof)
        out[view] = {"diff": (ma - mb).astype(np.float32), "t": np.abs(ma - mb) / np.sqrt(var)}
    n = sum(p.size for p in pv.values())
    alpha = sidak_alpha(significance, n)
    for view, p in pv.items():
        failed = (p <= alpha).any(-1)
        out[view].update(failed=failed, failed_pixels=int(failed.sum()), min_p=float(p.min()),
                         max_t=float(out[view].pop("t").max()))
    missing, extra = sorted(set(ref) - set(tst)), sorted(set(tst) - set(ref))
    passed = not missing and not extra and all(v["failed_pixels"] == 0 for v in out.values())
    return {"passed": passed, "alpha": alpha, "n_tests": n, "significance": significance,
            "missing": missing, "extra": extra, "views": out}


def summary(result: dict) -> str:
    """One line per failing view, missing / extra views, and the verdict."""
    lines = [f"{v}: {r['failed_pixels']} pixels differ (min p {r['min_p']:.2g}, max t {r['max_t']:.1f})"
             for v, r in result["views"].items() if r["failed_pixels"]]
    if result["missing"]:
        lines.append("missing views: " + ", ".join(result["missing"]))
    if result["extra"]:
        lines.append("extra views: " + ", ".join(result["extra"]))
    verdict = "PASS" if result["passed"] else "DIFFERS"
    lines.append(f"{verdict}: {len(result['views'])} views, {result['n_tests']} pixel-channels, Sidak alpha "
                 f"{result['alpha']:.2e} (significance {result['significance']})")
    return "\n".join(lines)
