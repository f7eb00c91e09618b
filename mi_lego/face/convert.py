"""Convert ICT-FaceKit's upstream ``FaceXModel/`` folder into the compact npz form.

Layout written (the same as ``../shared/ict_facekit/PROVENANCE.txt`` documents):

- ``neutral``          float32 (V, 3)    ``generic_neutral_mesh.obj`` positions, OBJ order, OBJ units
- ``faces``            int32 (F, 3)      polygons fan-triangulated as (0, k, k+1), 0-based, only
                                         triangles whose three vertices are all < V
- ``identity``         (100, V, 3)       ``identityNNN.obj - generic_neutral_mesh.obj``
- ``expression``       (53, V, 3)        ``<name>.obj - generic_neutral_mesh.obj`` in the order of
                                         ``vertex_indices.json["expressions"]``
- ``expression_names`` (53,) str

into ``ict_face_model_full_f32.npz`` (V = 26,719), ``ict_face_model_head11248_f32.npz``
(V = 11,248) and ``ict_face_model_narrow6706_f16.npz`` (V = 6,706, float16 deltas), plus
``vertex_indices.json`` and the licence.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from ..io import atomic_path
from ..mesh.io import fan_triangulate, read_obj  # noqa: F401  (read_obj: re-exported by mi_lego.face)

N_IDENTITY = 100
REGION_SIZES = {"full": 26719, "head": 11248, "narrow": 6706}


def _region_faces(faces: np.ndarray, n_verts: int) -> np.ndarray:
    return faces[(faces < n_verts).all(axis=1)]


def convert_facexmodel(src: str | os.PathLike, out: str | os.PathLike, partial: bool = False,
                       regions: tuple[str, ...] = ("full", "head", "narrow")) -> dict[str, Path]:
    """Convert an upstream FaceXModel folder ``src`` into npz files in ``out``.

    ``partial=True`` converts whatever morph-target OBJs are present (for tests and
    inspection): rows of missing targets are zero and the boolean arrays
    ``identity_present`` / ``expression_present`` say which rows are real; such a file is
    refused by :class:`~mi_lego.face.FaceModel`. Without it, a missing OBJ is an error.
    Returns ``{region: written path}``.
    """
    from .data import MODEL_FILES, DataNotFoundError

    src, out = Path(src), Path(out)
    neutral_path = src / "generic_neutral_mesh.obj"
    index_path = src / "vertex_indices.json"
    for p in (neutral_path, index_path):
        if not p.is_file():
            raise DataNotFoundError(f"{p} is missing: {src} is not an ICT-FaceKit FaceXModel folder")
    names = json.loads(index_path.read_text())["expressions"]
    neutral, polys = read_obj(neutral_path)
    faces = fan_triangulate(polys)
    V = neutral.shape[0]

    def deltas(files: list[str]) -> tuple[np.ndarray, np.ndarray]:
        arr = np.zeros((len(files), V, 3), dtype=np.float32)
        present = np.zeros(len(files), dtype=bool)
        for i, name in enumerate(files):
            p = src / name
            if not p.is_file():
                if partial:
                    continue
                raise DataNotFoundError(f"{p} is missing (pass partial=True / --partial to convert anyway)")
            v, _ = read_obj(p)
            if v.shape != neutral.shape:
                raise DataNotFoundError(f"{p} has {v.shape[0]} vertices, the neutral mesh {V}")
            # Subtract in float64, store float32: matches the OBJs to ~1e-6.
            arr[i] = (v - neutral).astype(np.float32)
            present[i] = True
        return arr, present

    identity, id_present = deltas([f"identity{i:03d}.obj" for i in range(N_IDENTITY)])
    expression, exp_present = deltas([f"{n}.obj" for n in names])

    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for region in regions:
        n = min(REGION_SIZES[region], V) if region != "full" else V
        dtype = np.float16 if region == "narrow" else np.float32
        arrays = dict(neutral=neutral[:n].astype(np.float32), faces=_region_faces(faces, n).astype(np.int32),
                      identity=identity[:, :n].astype(dtype), expression=expression[:, :n].astype(dtype),
                      expression_names=np.asarray(names))
        if partial:
            arrays.update(identity_present=id_present, expression_present=exp_present)
        path = out / MODEL_FILES[region]
        with atomic_path(path) as tmp:
            np.savez_compressed(tmp, **arrays)
        written[region] = path
    for extra in ("vertex_indices.json", "LICENSE", "README.md"):
        if (src / extra).is_file() and (src / extra).resolve() != (out / extra).resolve():
            shutil.copyfile(src / extra, out / extra)
    return written
