"""The ground-truth style benchmark of Table 1: held-out faces, their input forms, and
``GT(T) = sculpt(T, recipe)`` for each of the eight styles.

Every shipped style is a recipe (``styles/<name>/recipe.toml``), and a recipe can sculpt any
face of the ``head`` topology, so every target has an exact stylization to judge against.
The targets are face-model faces of a seed that no weight of the project was chosen on
(:data:`HELD_OUT_SEED`; the style weights were chosen on seed 5000, and seed 6000 was
used to check them), each neutral and with one expression, and each given to a method in
five forms (:data:`FORMS`): the original topology, Loop-subdivided once, simplified to
1/4, isotropically remeshed, and a noisy 5k-point cloud.
"""

from __future__ import annotations

import numpy as np
import torch

#: The eight styles: the five shipped recipes and three of other kinds.
STYLES = ("big_eyes", "short_nose", "wide_jaw", "big_cranium", "caricature", "long_face", "pointed_chin", "toon")
#: Input forms of a target and the paper's column groups.
FORMS = ("original", "loop1", "simplified", "isotropic", "points")
FORM_GROUPS = {"original": ("original",), "loop": ("loop1",), "simplified": ("simplified",),
               "other": ("isotropic", "points")}
#: Identities never used to choose a weight (the style weights: 5000; their check: 6000).
HELD_OUT_SEED = 7000
IDENTITY_SIGMA = 0.8
#: One expression per identity (cycled): the expressive copy of each target.
EXPRESSIONS = (
    {"jawOpen": 0.5},
    {"mouthSmile_L": 0.7, "mouthSmile_R": 0.7},
    {"browInnerUp_L": 0.6, "browInnerUp_R": 0.6, "eyeWide_L": 0.5, "eyeWide_R": 0.5},
    {"mouthPucker": 0.6, "jawOpen": 0.15},
    {"jawOpen": 0.3, "mouthSmile_L": 0.4, "mouthSmile_R": 0.4},
)
#: The point-cloud form: 5000 surface points with Gaussian noise of this sigma (normalised
#: units; 0.05 % of the head's 2.0 diagonal).
POINTS, POINT_NOISE = 5000, 0.001


def benchmark_faces(model, n: int = 10, seed: int = HELD_OUT_SEED, expressive: bool = True) -> list[dict]:
    """The target faces: ``n`` identities, each neutral and (``expressive``) with one expression.

    Returns dicts ``{"name": "id03_neutral" | "id03_expr", "identity": float32 (n_id,),
    "expression": float32 (n_exp,), "expression_weights": {name: w}}``.
    """
    ids = model.sample_identity(n, seed, IDENTITY_SIGMA)
    out = []
    for i in range(n):
        out.append({"name": f"id{i:02d}_neutral", "identity": ids[i], "expression": torch.zeros(model.n_expression),
                    "expression_weights": {}})
        if expressive:
            w = EXPRESSIONS[i % len(EXPRESSIONS)]
            out.append({"name": f"id{i:02d}_expr", "identity": ids[i], "expression": model.expression_vector(w),
                        "expression_weights": dict(w)})
    return out


def make_form(verts: np.ndarray, faces: np.ndarray, form: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """One input form of a target: float32 (V', 3) and int64 (F', 3) (None for the point cloud).

    ``verts`` (V, 3) / ``faces`` (F, 3): the target in the face model's topology, normalised
    frame. ``seed``: the point cloud's sampling and noise.
    """
    from ..mesh import isotropic_remesh, loop_subdivide, sample_points, simplify

    v, f = np.asarray(verts, np.float32), np.asarray(faces, np.int64)
    if form == "original":
        return v.copy(), f.copy()
    if form == "loop1":
        return loop_subdivide(v, f, 1)
    if form == "simplified":
        return simplify(v, f, 0.25)
    if form == "isotropic":
        return isotropic_remesh(v, f)
    if form == "points":
        p = sample_points(v, f, POINTS, seed)
        rng = np.random.default_rng(seed)
        return (p + rng.normal(0.0, POINT_NOISE, p.shape)).astype(np.float32), None
    raise ValueError(f"unknown form {form!r}; choose one of {FORMS}")


def style_recipe(style: str) -> dict:
    """The recipe of a style: a shipped name (``styles/<style>/recipe.toml``), a recipe file or
    a folder holding ``recipe.toml``."""
    from pathlib import Path

    from ..lego.exemplars import STYLE_ROOT, ExemplarError, read_recipe

    p = Path(style)
    for path in (STYLE_ROOT / style / "recipe.toml", p / "recipe.toml", p):
        if path.is_file():
            return read_recipe(path)
    raise ExemplarError(f"unknown style {style!r}: no recipe; the benchmark's styles are {', '.join(STYLES)}")


def ground_truth(style: str, verts, model) -> np.ndarray:
    """``GT(T)``: the style's recipe applied to the face ``verts`` (V, 3) of ``model``'s topology.

    Returns float32 (V, 3). Raises ``ExemplarError`` for a recipe that moves no vertex."""
    from ..lego.exemplars import ExemplarError, sculpt

    v = np.asarray(verts.numpy() if torch.is_tensor(verts) else verts, np.float32)
    gt = sculpt(v, model.faces, style_recipe(style)["edit"], model)
    if not np.abs(gt - v).max() > 1e-6:
        raise ExemplarError(f"style {style!r}: its recipe moves no vertex of this face")
    return gt


def span_residual(mt, model, expression=None) -> dict[str, float]:
    """How far an exemplar M_T lies outside the identity span, in % of its diagonal:
    ``{"rms_pct", "max_pct"}`` (:func:`mi_lego.lego.exemplars.identity_residual`, RMS over all vertices
    and the largest vertex residual). The benchmark asks ``max_pct >= 0.5``."""
    from ..lego.exemplars import identity_residual

    mt = torch.as_tensor(np.asarray(mt, np.float32))
    r = identity_residual(mt, model, expression)
    diag = float((mt.max(0).values - mt.min(0).values).norm())
    return {"rms_pct": 100 * r["rms"] / diag, "max_pct": 100 * r["max"] / diag}
