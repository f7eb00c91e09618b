"""Paired style exemplars (M_S, M_T): made from the face model, sculpted by recipe or by hand.

An exemplar folder holds

- ``M_S.obj``: the identity mesh ``FaceModel(identity)``, normalised frame
  (``docs/conventions.md``), the face model's vertex order;
- ``coefficients.json``: the identity / expression coefficients of M_S, its region, seed;
- ``M_T.obj``: its stylized copy, same vertex count and order (a user's sculpt, or made by
  :func:`sculpt_recipe` from ``recipe.toml``).

M_S and M_T are derived from ICT-FaceKit, so they are never committed: every
``styles/<name>/`` holds only its ``recipe.toml`` (and a ``.gitignore``); the pair is
regenerated on demand by :func:`ensure_style`, into the recipe's folder in a source checkout
and into the user cache (:func:`exemplar_dir`) when the recipes are package data of an
installed wheel.

Sculpting: each edit of a recipe is a *handle* (the vertices near a landmark region) moved
by an affine map (scale about a pivot, per-axis scale, translation), a band around it that
follows smoothly, and everything farther away fixed. The band's displacement minimises the
discrete bi-Laplacian energy ``d^T L^T M^-1 L d`` (libigl cotangent Laplacian ``L`` and
Voronoi mass ``M``, :func:`mi_lego.mesh.laplacian`), i.e. biharmonic interpolation of the handle displacement, the
deformation of libigl's ``harmonic(..., k=2)``; solved with scipy for robustness on the
head's several open pieces.
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from ..io import atomic_write_text
from ..mesh import MeshError, laplacian, load_mesh, save_mesh
from ..resources import cache_dir, is_installed_copy, styles_dir

#: The shipped styles: ``<STYLE_ROOT>/<name>/recipe.toml`` (:func:`mi_lego.resources.styles_dir`).
STYLE_ROOT = styles_dir()
#: Sampled identities of exemplars: N(0, sigma^2) per coefficient (LeGO samples with 0.8).
DEFAULT_SIGMA = 0.8
EDIT_OPS = ("scale", "scale_axis", "translate")
_AXES = {"x": 0, "y": 1, "z": 2}
_GITIGNORE = "# ICT-FaceKit-derived meshes: regenerated from recipe.toml, never committed\n*.obj\n*.json\n!recipe.toml\n"


class ExemplarError(MeshError):
    """An exemplar folder or recipe that cannot be used; the message says what to fix."""


@dataclass
class Exemplar:
    """A paired exemplar.

    ``ms``, ``mt``: float32 (V, 3) normalised frame; ``faces``: int64 (F, 3);
    ``identity``: float32 (1, n_id); ``expression``: float32 (1, n_exp); ``region``: the
    face-model region of the topology; ``path``: its folder.
    """

    ms: torch.Tensor
    mt: torch.Tensor | None
    faces: torch.Tensor
    identity: torch.Tensor
    expression: torch.Tensor
    region: str
    path: Path | None = None
    name: str = ""


# -- init / load ---------------------------------------------------------------------------
def init_exemplar(out: str | os.PathLike, identity_seed: int, sigma: float = DEFAULT_SIGMA, region: str = "head",
                  model=None, expression: Mapping[str, float] | None = None) -> Exemplar:
    """Write ``out/M_S.obj`` + ``out/coefficients.json`` for a sampled identity.

    Args:
        identity_seed: seed of ``FaceModel.sample_identity``; sigma: its standard deviation.
        expression: optional blend-shape weights of M_S (LeGO's exemplars are neutral).
        model: a ``FaceModel`` of ``region`` (loaded if None).
    Returns the exemplar (``mt`` None until ``M_T.obj`` exists).
    """
    from ..face import FaceModel

    model = model or FaceModel(region)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ident = model.sample_identity(1, identity_seed, sigma)
    expr = (model.expression_vector(expression) if expression else torch.zeros(model.n_expression))[None]
    with torch.no_grad():
        ms = model(ident, expr)[0]
    save_mesh(out / "M_S.obj", ms, model.faces)
    coeffs = {"region": model.region, "identity_seed": int(identity_seed), "sigma": float(sigma), "units": "frame",
              "identity": ident[0].tolist(), "expression": expr[0].tolist(),
              "expression_names": list(model.expression_names)}
    atomic_write_text(out / "coefficients.json", json.dumps(coeffs, indent=1))
    return Exemplar(ms, None, model.faces.clone(), ident, expr, model.region, out, out.name)


def load_exemplar(folder: str | os.PathLike, require_target: bool = True) -> Exemplar:
    """Read an exemplar folder and check that M_T matches M_S vertex for vertex.

    Raises :class:`ExemplarError` for a missing file, a vertex-count or face-list mismatch.
    """
    folder = Path(folder)
    cpath, spath, tpath = folder / "coefficients.json", folder / "M_S.obj", folder / "M_T.obj"
    for p in (cpath, spath):
        if not p.is_file():
            raise ExemplarError(f"{folder}: {p.name} is missing; create the pair with "
                                f"`mi-lego exemplar init --identity-seed N --out {folder}`")
    try:
        c = json.loads(cpath.read_text())
        ident = torch.tensor(c["identity"], dtype=torch.float32)[None]
        expr = torch.tensor(c["expression"], dtype=torch.float32)[None]
        region = str(c.get("region", "head"))
    except (ValueError, KeyError, TypeError) as e:
        raise ExemplarError(f"{cpath}: not a coefficients file ({type(e).__name__}: {e})") from None
    ms = load_mesh(spath)
    mt_t = None
    if tpath.is_file():
        mt = load_mesh(tpath, allow_degenerate=True)
        check_pair(ms.verts, ms.faces, mt.verts, mt.faces, str(tpath))
        mt_t = torch.from_numpy(mt.verts.astype(np.float32))
    elif require_target:
        raise ExemplarError(f"{tpath} is missing: save your stylized copy of {spath.name} there "
                            "(same vertices in the same order; only positions may change)")
    return Exemplar(torch.from_numpy(ms.verts.astype(np.float32)), mt_t, torch.from_numpy(ms.faces), ident, expr,
                    region, folder, folder.name)


def check_pair(ms_verts: np.ndarray, ms_faces: np.ndarray, mt_verts: np.ndarray, mt_faces: np.ndarray | None,
               name: str = "M_T") -> None:
    """M_T must have M_S's vertex count and (if it has faces) the same triangles in the same order."""
    if len(mt_verts) != len(ms_verts):
        raise ExemplarError(f"{name}: {len(mt_verts)} vertices, M_S has {len(ms_verts)}; M_T must be an edit of "
                            "M_S with the same vertices in the same order (export without re-triangulating, "
                            "merging or reordering vertices)")
    if mt_faces is not None and (mt_faces.shape != ms_faces.shape or not np.array_equal(mt_faces, ms_faces)):
        if mt_faces.shape == ms_faces.shape:
            i = int(np.nonzero((mt_faces != ms_faces).any(1))[0][0])
            what = f"triangle {i} is {mt_faces[i].tolist()}, M_S has {ms_faces[i].tolist()}"
        else:
            what = f"{len(mt_faces)} triangles, M_S has {len(ms_faces)}"
        raise ExemplarError(f"{name}: topology differs from M_S ({what}); keep M_S's faces and vertex order")


# -- sculpting -----------------------------------------------------------------------------
def read_recipe(path: str | os.PathLike) -> dict[str, Any]:
    """A style recipe (TOML) -> dict with ``name``, ``identity_seed``, ``sigma``, ``region``, ``edit`` list.

    Each ``[[edit]]``: ``region`` (a landmark group of ``FaceModel.landmark_groups``, e.g.
    ``eye_left``, ``nose``, ``jaw``, or ``cranium``), ``op`` (:data:`EDIT_OPS`), ``factor``
    (scale; float, or [fx, fy, fz] for ``scale_axis``), ``axis`` (``scale_axis``: x|y|z),
    ``landmarks`` (optional explicit landmark indices for the handle, e.g. ``[6, 7, 8, 9, 10]``
    for the chin; ``region`` is then a label), ``offset`` ([dx, dy, dz], ``translate``), ``pivot`` (``centroid`` | ``min`` | ``max``
    along ``axis`` | [x, y, z]), ``core`` (handle radius, normalised units), ``falloff``
    (band width beyond the handle).
    """
    path = Path(path)
    if not path.is_file():
        raise ExemplarError(f"{path}: no such recipe")
    try:
        r = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ExemplarError(f"{path}: not valid TOML ({e})") from None
    r.setdefault("name", path.parent.name)
    r.setdefault("sigma", DEFAULT_SIGMA)
    r.setdefault("region", "head")
    if "identity_seed" not in r:
        raise ExemplarError(f"{path}: needs identity_seed = N")
    edits = r.get("edit", [])
    if not edits:
        raise ExemplarError(f"{path}: no [[edit]] entries")
    for i, e in enumerate(edits):
        if e.get("op") not in EDIT_OPS:
            raise ExemplarError(f"{path}: edit {i}: op must be one of {EDIT_OPS}, got {e.get('op')!r}")
        if "region" not in e:
            raise ExemplarError(f"{path}: edit {i}: needs region")
        if e["op"] == "scale_axis" and e.get("axis") not in _AXES and not isinstance(e.get("factor"), list):
            raise ExemplarError(f"{path}: edit {i}: scale_axis needs axis = x|y|z (or factor = [fx, fy, fz])")
        if e["op"] == "translate" and len(e.get("offset", [])) != 3:
            raise ExemplarError(f"{path}: edit {i}: translate needs offset = [dx, dy, dz]")
    return r


def _operators(verts: np.ndarray, faces: np.ndarray):
    """Bi-Laplacian ``Q = L^T M^-1 L`` (scipy CSR) and the mass diagonal (V,), from the libigl
    cotangent Laplacian and Voronoi mass (:func:`mi_lego.mesh.laplacian`, kind ``"cotan"``)."""
    import scipy.sparse as sp

    L, m = laplacian(verts, faces, "cotan")
    m = np.maximum(np.nan_to_num(m), 1e-12)
    return (L.T @ sp.diags(1.0 / m) @ L).tocsr(), m


def handle_vertices(verts: np.ndarray, region: str, core: float, model,
                    landmarks: list[int] | None = None) -> np.ndarray:
    """Indices (int64) of the handle of an edit: vertices within ``core`` of the region's landmarks.

    ``cranium``: vertices above the brows by more than ``core`` (y up). ``landmarks``: explicit
    iBUG-68 landmark indices (0..67) instead of the region's group (e.g. the chin, 6..10);
    ``region`` is then only a label."""
    lm = model.landmarks.numpy()
    if landmarks is not None:
        idx = np.asarray(landmarks, np.int64)
        if idx.ndim != 1 or len(idx) == 0 or idx.min() < 0 or idx.max() >= len(lm):
            raise ExemplarError(f"edit landmarks {landmarks!r}: give a non-empty list of indices 0..{len(lm) - 1}")
        from scipy.spatial import cKDTree

        d, _ = cKDTree(verts[lm[idx]]).query(verts)
        return np.nonzero(d <= core)[0]
    if region == "cranium":
        brow_y = verts[lm[model.landmark_groups["brow_left"] + model.landmark_groups["brow_right"]], 1].max()
        return np.nonzero(verts[:, 1] > brow_y + core)[0]
    if region not in model.landmark_groups:
        raise ExemplarError(f"unknown edit region {region!r}; choose cranium or one of "
                            f"{sorted(model.landmark_groups)}")
    from scipy.spatial import cKDTree

    pts = verts[lm[model.landmark_groups[region]]]
    d, _ = cKDTree(pts).query(verts)
    return np.nonzero(d <= core)[0]


def _affine(p: np.ndarray, edit: Mapping[str, Any], handle_pts: np.ndarray) -> np.ndarray:
    """Target positions of the handle points ``p`` (n, 3) under the edit's affine map."""
    op = edit["op"]
    if op == "translate":
        return p + np.asarray(edit["offset"], np.float64)
    if op == "scale":
        s = np.full(3, float(edit["factor"]))
    elif isinstance(edit.get("factor"), list):
        s = np.asarray(edit["factor"], np.float64)
    else:
        s = np.ones(3)
        s[_AXES[edit["axis"]]] = float(edit["factor"])
    pivot = edit.get("pivot", "centroid")
    if isinstance(pivot, list):
        c = np.asarray(pivot, np.float64)
    else:
        c = handle_pts.mean(0)
        if pivot in ("min", "max"):
            a = _AXES[edit.get("axis", "z")]
            c[a] = handle_pts[:, a].min() if pivot == "min" else handle_pts[:, a].max()
        elif pivot != "centroid":
            raise ExemplarError(f"pivot must be centroid, min, max or [x, y, z], got {pivot!r}")
    return c + (p - c) * s


def sculpt(verts: np.ndarray | torch.Tensor, faces: np.ndarray | torch.Tensor, edits: list[Mapping[str, Any]],
           model) -> np.ndarray:
    """Apply recipe edits one after another: float32 (V, 3) out, same vertex order.

    Args:
        verts: float (V, 3) normalised frame (M_S); faces: int (F, 3).
        edits: ``[[edit]]`` dicts of a recipe (see :func:`read_recipe`).
        model: the ``FaceModel`` of this topology (landmarks and groups).
    Each edit: handle -> exact affine image; band (within ``falloff`` of the handle) ->
    biharmonic interpolation of the displacement; the rest -> unchanged (exactly).
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    from scipy.spatial import cKDTree

    v0 = np.asarray(verts.detach().numpy() if isinstance(verts, torch.Tensor) else verts, np.float64)
    f = np.asarray(faces.numpy() if isinstance(faces, torch.Tensor) else faces, np.int64)
    Q, mass = _operators(v0, f)
    v = v0.copy()
    for e in edits:
        core, fall = float(e.get("core", 0.04)), float(e.get("falloff", 0.12))
        h = handle_vertices(v, e["region"], core, model, e.get("landmarks"))
        if len(h) == 0:
            raise ExemplarError(f"edit {e}: its handle holds no vertex (increase core)")
        dist, _ = cKDTree(v[h]).query(v)
        band = np.nonzero((dist > 0) & (dist <= fall))[0]
        band = np.setdiff1d(band, h)
        d = np.zeros_like(v)
        d[h] = _affine(v[h], e, v[h]) - v[h]
        if len(band):
            # min d^T Q d over the band, handle and far vertices fixed; the tiny mass term
            # keeps pieces of the band with no fixed neighbour well-posed (they stay put).
            Qbb = Q[band][:, band] + 1e-8 * np.mean(mass) * sp.diags(mass[band])
            rhs = -(Q[band][:, h] @ d[h])
            d[band] = sla.spsolve(Qbb.tocsc(), rhs).reshape(-1, 3)
        v = v + d
    return v.astype(np.float32)


def identity_residual(mt: torch.Tensor | np.ndarray, model, expression: torch.Tensor | None = None
                      ) -> dict[str, float]:
    """How far M_T lies outside the face model's identity space.

    Least squares ``min_c ||neutral + expression @ B_exp + c @ B_id - M_T||^2`` on the
    identity basis. Returns RMS / max vertex residual in normalised units and in ICT OBJ
    units (``*_obj``, about cm), and the best ``c``'s norm.
    """
    from ..face import FRAME_SCALE

    mt = torch.as_tensor(np.asarray(mt, np.float32) if not isinstance(mt, torch.Tensor) else mt).double()
    base = model.neutral.double().reshape(-1)
    if expression is not None:
        base = base + (expression.double().reshape(1, -1) @ model.expression_basis.double())[0]
    A = model.identity_basis.double().T  # (3V, n_id)
    c = torch.linalg.lstsq(A, (mt.reshape(-1) - base)[:, None]).solution[:, 0]
    r = (A @ c + base - mt.reshape(-1)).reshape(-1, 3).norm(dim=1)
    rms, mx = float(r.pow(2).mean().sqrt()), float(r.max())
    return {"rms": rms, "max": mx, "rms_obj": rms * FRAME_SCALE, "max_obj": mx * FRAME_SCALE,
            "coef_norm": float(c.norm())}


def sculpt_recipe(recipe: str | os.PathLike, out: str | os.PathLike | None = None, model=None) -> Exemplar:
    """Make a style's pair from its recipe: ``out/M_S.obj``, ``M_T.obj``, ``coefficients.json``,
    ``sculpt.json`` (edit sizes and the identity-space residual of M_T). ``out`` defaults to
    the recipe's folder. Returns the exemplar."""
    from ..face import FaceModel

    r = read_recipe(recipe)
    out = Path(out) if out is not None else Path(recipe).parent
    model = model if (model is not None and model.region == r["region"]) else FaceModel(r["region"])
    ex = init_exemplar(out, int(r["identity_seed"]), float(r["sigma"]), r["region"], model,
                       r.get("expression"))
    mt = sculpt(ex.ms, ex.faces, r["edit"], model)
    save_mesh(out / "M_T.obj", mt, ex.faces)
    ex.mt = torch.from_numpy(mt)
    disp = np.linalg.norm(mt - ex.ms.numpy(), axis=1)
    stats = {"name": r["name"], "recipe": str(Path(recipe)), "n_moved": int((disp > 1e-7).sum()),
             "max_displacement": float(disp.max()), "mean_displacement": float(disp.mean()),
             "identity_residual": identity_residual(mt, model, ex.expression)}
    atomic_write_text(out / "sculpt.json", json.dumps(stats, indent=1))
    if out.resolve().parent == STYLE_ROOT.resolve() and not (out / ".gitignore").is_file():
        atomic_write_text(out / ".gitignore", _GITIGNORE)
    ex.name = r["name"]
    return ex


def list_styles() -> list[str]:
    """Names of the shipped styles (folders of :data:`STYLE_ROOT` holding a ``recipe.toml``)."""
    return sorted(p.parent.name for p in STYLE_ROOT.glob("*/recipe.toml"))


def exemplar_dir(name: str) -> Path:
    """Where a shipped style's exemplar pair lives: its recipe folder in a source checkout, else
    ``<cache>/styles/<name>`` (:func:`mi_lego.resources.cache_dir`; the package stays read-only)."""
    return cache_dir() / "styles" / name if is_installed_copy() else STYLE_ROOT / name


def ensure_style(name_or_dir: str | os.PathLike, model=None) -> Exemplar:
    """The exemplar of a shipped style name or a folder, regenerated from ``recipe.toml`` when
    M_S / M_T are missing (they are never committed) or were made from another recipe."""
    p = Path(name_or_dir)
    recipe = p / "recipe.toml"
    if not p.is_dir() and (STYLE_ROOT / str(name_or_dir) / "recipe.toml").is_file():
        recipe, p = STYLE_ROOT / str(name_or_dir) / "recipe.toml", exemplar_dir(str(name_or_dir))
    if not p.is_dir() and not recipe.is_file():
        raise ExemplarError(f"{name_or_dir}: neither an exemplar folder nor a style of {STYLE_ROOT} "
                            f"({', '.join(list_styles())})")
    if recipe.is_file():
        stale = recipe.parent != p and (not (p / "recipe.toml").is_file()
                                        or (p / "recipe.toml").read_text() != recipe.read_text())
        if stale or not ((p / "M_S.obj").is_file() and (p / "M_T.obj").is_file()):
            ex = sculpt_recipe(recipe, p, model)
            if recipe.parent != p:  # a cached pair remembers its recipe
                atomic_write_text(p / "recipe.toml", recipe.read_text())
            return ex
    ex = load_exemplar(p)
    if recipe.is_file():
        ex.name = read_recipe(recipe)["name"]
    return ex
