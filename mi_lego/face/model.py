"""The ICT-FaceKit linear face model in torch, batched and differentiable.

``verts = neutral + identity @ B_id + expression @ B_exp`` in the normalised frame
(``docs/conventions.md``): y up, face toward +z, OBJ coordinates shifted by
:data:`FRAME_CENTER` and divided by :data:`FRAME_SCALE`, so the neutral head fits in the
unit sphere.
"""

from __future__ import annotations

import difflib
import json
import os
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from ..errors import MiLegoError
from .data import REFETCH, DataNotFoundError, check_file, data_dir as _data_dir, find_model_file

#: Centre of the neutral head region's bounding box (vertices 0..11247), OBJ units.
FRAME_CENTER = np.array([0.0, -2.40184975, 1.92802], dtype=np.float64)
#: Half the diagonal of that bounding box, OBJ units per normalised unit.
FRAME_SCALE = 23.760114437174714

#: Region name -> number of vertices (vertex indices 0..n-1 of the full model).
REGIONS = {"narrow": 6706, "head": 11248, "full": 26719}

# Multi-PIE 68-point landmark groups (indices into the 68). Which eye is the subject's
# left is decided from the data (x > 0 is the subject's left in our frame).
_LANDMARK_GROUPS_PIE = {
    "jaw": list(range(0, 17)), "brow_a": list(range(17, 22)), "brow_b": list(range(22, 27)),
    "nose": list(range(27, 36)), "eye_a": list(range(36, 42)), "eye_b": list(range(42, 48)),
    "mouth": list(range(48, 68)),
}
#: Radius (normalised units) around a group's landmarks that makes its vertex group.
GROUP_RADIUS = {"eye_left": 0.035, "eye_right": 0.035, "nose": 0.035, "mouth": 0.03}
#: Vertex groups are taken from the face surface only (ICT geometry #0, vertices 0..9408),
#: never from eyeballs, teeth or sockets that lie behind it.
FACE_SURFACE_VERTS = 9409


class FaceModelError(MiLegoError, ValueError):
    """Bad coefficients or an unusable model file."""


def to_frame(verts_obj: np.ndarray | torch.Tensor):
    """OBJ units -> normalised frame. ``verts_obj: (..., 3)``; same type out."""
    if isinstance(verts_obj, torch.Tensor):
        c = torch.as_tensor(FRAME_CENTER, dtype=verts_obj.dtype, device=verts_obj.device)
        return (verts_obj - c) / FRAME_SCALE
    return (np.asarray(verts_obj) - FRAME_CENTER) / FRAME_SCALE


def from_frame(verts: np.ndarray | torch.Tensor):
    """Normalised frame -> OBJ units. ``verts: (..., 3)``; same type out."""
    if isinstance(verts, torch.Tensor):
        c = torch.as_tensor(FRAME_CENTER, dtype=verts.dtype, device=verts.device)
        return verts * FRAME_SCALE + c
    return np.asarray(verts) * FRAME_SCALE + FRAME_CENTER


class FaceModel(torch.nn.Module):
    """ICT-FaceKit: 100 identity PCA modes + 53 ARKit-named expression blend shapes.

    Args:
        region: ``"narrow"`` (6,706 vertices), ``"head"`` (11,248: face, head and neck) or
            ``"full"`` (26,719: with eyes, mouth socket, teeth, ...).
        data_dir: the ICT-FaceKit folder; default: :func:`mi_lego.face.data_dir`.

    Buffers (move with ``.to()``): ``neutral`` float32 (V, 3), ``faces`` int64 (F, 3),
    ``landmarks`` int64 (68,), and the flattened bases.
    """

    def __init__(self, region: str = "head", data_dir: str | os.PathLike | None = None):
        super().__init__()
        if region not in REGIONS:
            raise FaceModelError(f"unknown region {region!r}; choose one of {sorted(REGIONS)}")
        folder = _data_dir(data_dir)
        path, slice_it = find_model_file(region, folder)
        n = REGIONS[region]
        check_file(path)
        try:
            with np.load(path) as z:
                if "identity_present" in z.files and not (z["identity_present"].all()
                                                          and z["expression_present"].all()):
                    raise FaceModelError(f"{path} is a partial conversion (some morph targets missing)")
                neutral, faces = z["neutral"][:n], z["faces"]
                identity = z["identity"][:, :n].astype(np.float32)
                expression = z["expression"][:, :n].astype(np.float32)
                names = tuple(str(s) for s in z["expression_names"])
        except FaceModelError:
            raise
        except Exception as e:  # noqa: BLE001 - numpy / zipfile raise many types for damaged files
            raise DataNotFoundError(f"{path}: not a readable ICT-FaceKit npz ({type(e).__name__}: {e}); "
                                    f"{REFETCH}") from None
        if slice_it:
            faces = faces[(faces < n).all(axis=1)]
        V = neutral.shape[0]
        expect = {"neutral": (neutral, (n, 3)), "faces": (faces, (None, 3)), "identity": (identity, (None, V, 3)),
                  "expression": (expression, (len(names), V, 3))}
        for key, (a, shape) in expect.items():
            if a.ndim != len(shape) or any(w is not None and w != d for w, d in zip(shape, a.shape)):
                want = "(" + ", ".join("N" if w is None else str(w) for w in shape) + ")"
                raise FaceModelError(f"{path}: array {key!r} has shape {a.shape}, expected {want} "
                                     f"(region {region!r}); {REFETCH}")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise FaceModelError(f"{path}: array {key!r} holds NaN or inf values; {REFETCH}")
        if faces.size and (faces.min() < 0 or faces.max() >= V):
            raise FaceModelError(f"{path}: face indices outside 0..{V - 1}; {REFETCH}")
        self.region, self.data_path = region, path
        self.expression_names: tuple[str, ...] = names
        self.n_identity, self.n_expression = identity.shape[0], expression.shape[0]
        self.register_buffer("neutral", torch.from_numpy(to_frame(neutral.astype(np.float64)).astype(np.float32)))
        self.register_buffer("faces", torch.from_numpy(faces.astype(np.int64)))
        self.register_buffer("identity_basis", torch.from_numpy(identity.reshape(self.n_identity, V * 3) / FRAME_SCALE))
        self.register_buffer("expression_basis",
                             torch.from_numpy(expression.reshape(self.n_expression, V * 3) / FRAME_SCALE))
        self.register_buffer("landmarks", torch.as_tensor(self._read_landmarks(folder, V), dtype=torch.int64))
        self.landmark_groups = self._landmark_groups()
        self.vertex_groups = {k: self._vertex_group(v, GROUP_RADIUS[k]) for k, v in self.landmark_groups.items()
                              if k in GROUP_RADIUS}

    # -- construction helpers ------------------------------------------------------
    @staticmethod
    def _read_landmarks(folder: Path, n_verts: int) -> list[int]:
        p = folder / "vertex_indices.json"
        if not p.is_file():
            raise DataNotFoundError(f"{p} is missing (it holds the 68 landmark vertices); "
                                    "copy it from ICT-FaceKit's FaceXModel folder")
        check_file(p)
        try:
            lm = json.loads(p.read_text())["idx_to_landmark_verts"]
            lm = [int(i) for i in lm]
        except (ValueError, KeyError, TypeError, UnicodeDecodeError) as e:
            what = f"no key {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {e}"
            raise FaceModelError(f"{p}: not ICT-FaceKit's landmark file ({what}); {REFETCH}") from None
        if len(lm) != 68:
            raise FaceModelError(f"{p}: expected 68 landmark vertices, found {len(lm)}")
        bad = [i for i in lm if not 0 <= i < n_verts]
        if bad:
            raise FaceModelError(f"{p}: landmark vertex indices {bad[:5]} outside 0..{n_verts - 1}; {REFETCH}")
        return lm

    def _landmark_groups(self) -> dict[str, list[int]]:
        g = dict(_LANDMARK_GROUPS_PIE)
        x = self.neutral[self.landmarks][:, 0]
        # x > 0 is the subject's left (face toward +z, y up, right-handed).
        a_left = bool(x[g["eye_a"]].mean() > 0)
        out = {"jaw": g["jaw"], "nose": g["nose"], "mouth": g["mouth"]}
        out["eye_left"], out["eye_right"] = (g["eye_a"], g["eye_b"]) if a_left else (g["eye_b"], g["eye_a"])
        out["brow_left"], out["brow_right"] = (g["brow_a"], g["brow_b"]) if a_left else (g["brow_b"], g["brow_a"])
        return out

    def _vertex_group(self, lm_idx: list[int], radius: float) -> torch.Tensor:
        pts = self.neutral[self.landmarks[lm_idx]]
        surf = self.neutral[:FACE_SURFACE_VERTS]
        d = torch.cdist(surf, pts).min(dim=1).values
        return torch.nonzero(d <= radius).flatten()

    # -- coefficients ----------------------------------------------------------------
    def expression_vector(self, weights: Mapping[str, float]) -> torch.Tensor:
        """``{"jawOpen": 0.8, ...}`` -> float32 (n_expression,); unknown names raise."""
        vec = torch.zeros(self.n_expression)
        for name, w in weights.items():
            if name not in self.expression_names:
                close = difflib.get_close_matches(name, self.expression_names, n=3)
                hint = f"; did you mean {', '.join(close)}?" if close else ""
                raise FaceModelError(f"unknown expression {name!r}{hint} (see FaceModel.expression_names)")
            vec[self.expression_names.index(name)] = float(w)
        return vec

    def sample_identity(self, n: int, seed: int, sigma: float = 1.0) -> torch.Tensor:
        """Random identities: float32 (n, n_identity), i.i.d. N(0, sigma^2) per coefficient.

        ICT's identity modes are PCA modes scaled by their standard deviations (their norms
        fall from ~50 to ~5 OBJ units), so sigma = 1 samples the population. Seeded with a
        private ``torch.Generator``: the same seed gives the same faces everywhere.
        """
        g = torch.Generator().manual_seed(int(seed))
        return torch.randn(n, self.n_identity, generator=g) * sigma

    def sample_expression(self, n: int, seed: int, p_active: float = 0.15, max_weight: float = 1.0) -> torch.Tensor:
        """Random expressions: float32 (n, n_expression) in [0, max_weight].

        Each blend shape is active with probability ``p_active`` with a weight
        U(0, max_weight), else 0: sparse, as real ARKit-style expressions are.
        """
        g = torch.Generator().manual_seed(int(seed))
        active = torch.rand(n, self.n_expression, generator=g) < p_active
        return torch.rand(n, self.n_expression, generator=g) * max_weight * active

    def _coeffs(self, c, n: int, name: str, batch: int | None) -> torch.Tensor | None:
        if c is None:
            return None
        if isinstance(c, Mapping):
            c = self.expression_vector(c) if name == "expression" else None
            if c is None:
                raise FaceModelError("identity must be a tensor, not a dict")
        c = torch.as_tensor(c, dtype=torch.float32, device=self.neutral.device)
        if c.ndim == 1:
            c = c[None]
        if c.ndim != 2 or c.shape[1] != n:
            raise FaceModelError(f"{name} must have shape (B, {n}), got {tuple(c.shape)}")
        if not torch.isfinite(c).all():
            raise FaceModelError(f"{name} coefficients contain NaN or inf")
        return c

    def forward(self, identity=None, expression=None) -> torch.Tensor:
        """Posed faces.

        Args:
            identity: float32 (B, n_identity) or (n_identity,), or None for the mean identity.
            expression: float32 (B, n_expression), a dict ``{name: weight}``, or None (neutral).
        Returns:
            verts: float32 (B, V, 3), normalised frame (B = 1 when both are None / 1-D).
        """
        ident = self._coeffs(identity, self.n_identity, "identity", None)
        expr = self._coeffs(expression, self.n_expression, "expression", None)
        B = max(x.shape[0] for x in (ident, expr) if x is not None) if (ident is not None or expr is not None) else 1
        for x, nm in ((ident, "identity"), (expr, "expression")):
            if x is not None and x.shape[0] not in (1, B):
                raise FaceModelError(f"{nm} batch {x.shape[0]} does not match batch {B}")
        flat = self.neutral.reshape(1, -1).expand(B, -1)
        if ident is not None:
            flat = flat + ident @ self.identity_basis
        if expr is not None:
            flat = flat + expr @ self.expression_basis
        return flat.reshape(B, -1, 3)

    @property
    def n_verts(self) -> int:
        return self.neutral.shape[0]

    def extra_repr(self) -> str:
        return (f"region={self.region!r}, verts={self.n_verts}, faces={self.faces.shape[0]}, "
                f"identity={self.n_identity}, expression={self.n_expression}")
