"""``ID[dlib]``: an external identity metric from dlib's face-recognition ResNet.

dlib's 128-d face descriptors (the ResNet in the ``face_recognition_models`` package, CC0)
recognise our plain grey renders. It is an identity recogniser, not a geometry encoder:
use it to ask "is the stylized output still recognisably its target?", never as a loss
target for fine geometry. Faces are found by dlib's HOG detector and aligned with the
5-point landmark model (CC0). The 68-point landmark model in the same package was trained
on data restricted to non-commercial use; it is not used here.

Weights are read from the installed package at run time (``pip install dlib-bin
face_recognition_models``), never committed.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from ..errors import MiLegoError


class DlibUnavailable(MiLegoError, RuntimeError):
    """dlib or its model files are not installed."""


def models_dir() -> Path:
    """The folder of ``face_recognition_models``' .dat files (found without importing the package,
    whose ``__init__`` needs ``pkg_resources``)."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or spec.origin is None:
        raise DlibUnavailable("ID[dlib] needs `pip install dlib-bin face_recognition_models`")
    return Path(spec.origin).parent / "models"


def to_uint8_srgb(image_linear: np.ndarray) -> np.ndarray:
    """Linear radiance (H, W, 3) float -> display sRGB uint8 (colour-science's encoding)."""
    import colour

    x = np.clip(np.asarray(image_linear, dtype=np.float64), 0, 1)
    return np.ascontiguousarray(np.round(colour.cctf_encoding(x, function="sRGB") * 255).astype(np.uint8))


#: dlib's face-recognition ResNet in ``face_recognition_models`` (CC0)
RESNET_FILE = "dlib_face_recognition_resnet_model_v1.dat"


class DlibIdentity:
    """Face descriptors of renders: ``descriptor(image) -> float64 (128,)`` or None (no face found)."""

    name = "dlib"

    def __init__(self, upsample: int = 1):
        try:
            import dlib
        except ImportError:
            raise DlibUnavailable("ID[dlib] needs `pip install dlib-bin face_recognition_models`") from None
        self._dlib = dlib
        self._dir = models_dir()
        self.detector = dlib.get_frontal_face_detector()
        self.shape = dlib.shape_predictor(str(self._dir / "shape_predictor_5_face_landmarks.dat"))
        self.upsample = upsample
        self._net = None

    @property
    def net(self):
        """dlib's C++ ResNet, loaded on first use (alignment alone does not need it)."""
        if self._net is None:
            self._net = self._dlib.face_recognition_model_v1(str(self._dir / RESNET_FILE))
        return self._net

    def landmarks(self, img: np.ndarray):
        """dlib 5-point landmarks (``full_object_detection``) of the largest face in uint8 ``img``; None if none."""
        dets = self.detector(img, self.upsample)
        if len(dets) == 0:
            return None
        return self.shape(img, max(dets, key=lambda r: r.width() * r.height()))

    def descriptor(self, image: np.ndarray, linear: bool = True) -> np.ndarray | None:
        """128-d descriptor of the largest face in ``image`` (H, W, 3); None if none is found."""
        img = to_uint8_srgb(image) if linear else np.ascontiguousarray(image, dtype=np.uint8)
        shape = self.landmarks(img)
        if shape is None:
            return None
        chip = self._dlib.get_face_chip(img, shape, size=150, padding=0.25)
        return np.asarray(self.net.compute_face_descriptor(chip), dtype=np.float64)

    def descriptors(self, images) -> tuple[np.ndarray, np.ndarray]:
        """Descriptors of a batch (N, H, W, 3): ``(desc float64 (N, 128) NaN where no face, found bool (N,))``."""
        out = np.full((len(images), 128), np.nan)
        found = np.zeros(len(images), dtype=bool)
        for i, im in enumerate(images):
            d = self.descriptor(np.asarray(im))
            if d is not None:
                out[i], found[i] = d, True
        return out, found


def retrieval_accuracy(query: np.ndarray, gallery: np.ndarray) -> float:
    """Share of queries whose nearest gallery entry (Euclidean) has the same index.

    ``query``, ``gallery``: (N, D), row i of both is the same identity; rows with NaN count as misses.
    """
    q, g = np.asarray(query, np.float64), np.asarray(gallery, np.float64)
    d = np.linalg.norm(q[:, None] - g[None], axis=-1)
    d = np.where(np.isnan(d), np.inf, d)
    ok = (np.argmin(d, axis=1) == np.arange(len(q))) & np.isfinite(d.min(axis=1))
    return float(ok.mean())


#: Views of ``scenes/encoder.xml`` that ``id_scores`` compares (cross-view: query front, gallery +25 deg).
ID_VIEWS = ("front", "az_p25")


def view_descriptors(finder: DlibIdentity, renderer, verts, views: tuple[str, ...] = ID_VIEWS):
    """dlib descriptors of ``verts`` (N, V, 3) rendered by ``renderer`` in each of ``views``.

    Returns ``(desc float64 (len(views), N, 128) NaN where no face, found bool (len(views), N))``.
    """
    import torch

    ids = list(renderer.view_ids)
    with torch.no_grad():
        img = renderer(verts)
    per_view = [finder.descriptors(img[:, ids.index(v)].numpy()) for v in views]
    return np.stack([d for d, _ in per_view]), np.stack([f for _, f in per_view])


def id_scores_from(out_front: np.ndarray, tgt_front: np.ndarray, tgt_side: np.ndarray) -> dict:
    """``ID[dlib]`` from descriptors (N, 128) (NaN rows: no face): see :func:`id_scores`."""
    dist = np.linalg.norm(out_front - tgt_front, axis=1)
    ok = np.isfinite(dist)
    found = float(np.isfinite(np.concatenate([out_front, tgt_front, tgt_side])[:, 0]).mean())
    return {"ID[dlib]_dist": float(dist[ok].mean()) if ok.any() else float("nan"),
            "ID[dlib]_retrieval": retrieval_accuracy(out_front, tgt_side), "ID[dlib]_found": found,
            "ID[dlib]_dist_per_mesh": dist.tolist()}


def id_scores(finder: DlibIdentity, renderer, outputs, targets, views: tuple[str, str] = ID_VIEWS,
              target_desc: np.ndarray | None = None) -> dict:
    """``ID[dlib]`` of generated meshes against their deformation targets.

    ``renderer``: a :class:`mi_lego.render.Renderer` of a rig holding both ``views`` (default
    ``scenes/encoder.xml``; >= 128 px so dlib finds the faces); ``outputs``, ``targets``:
    float32 (N, V, 3), row i of both belongs together (``target_desc``: the targets'
    :func:`view_descriptors`, to reuse across calls). Returns

    - ``ID[dlib]_dist``: mean descriptor distance, output i vs target i, same view (``views[0]``;
      dlib's own same-person threshold is 0.6), and ``ID[dlib]_dist_per_mesh``;
    - ``ID[dlib]_retrieval``: share of outputs whose ``views[0]`` descriptor finds target i's
      ``views[1]`` descriptor as its nearest among all targets (cross-view identity retrieval);
    - ``ID[dlib]_found``: share of the 3N renders in which dlib found a face (misses count as
      retrieval failures and are left out of the distance).
    """
    if target_desc is None:
        target_desc = view_descriptors(finder, renderer, targets, views)[0]
    out = view_descriptors(finder, renderer, outputs, views[:1])[0][0]
    return id_scores_from(out, target_desc[0], target_desc[1])
