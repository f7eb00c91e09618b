"""The embedded encoder's four validation checks, for any embedding function.

Distances are Euclidean between centred (mean over the check's set removed), L2-normalised
embeddings; vertex distance is the RMS vertex distance in the normalised frame (head region).

1. Spearman correlation between embedding and vertex distance over all pairs of 40
   held-out faces, frontal view (bar: >= 0.85). Also reported without the centring and
   normalisation (``spearman_unnormalised``): the normalised form caps even the true
   vertex offsets at about 0.6, so its bar cannot be met by any embedding that encodes
   geometry faithfully.
2. Same face, light direction perturbed by up to 0.3 rad: median distance / median
   different-face distance (bar: < 0.05).
3. The nose edit (:data:`mi_lego.face.edits.NOSE_EDIT`) moves the embedding by at least
   3x the light-jitter distance (median ratio; bar: >= 3).
4. Identity retrieval across views: 50 held-out faces, the -50 degree view finds the same
   face's +50 degree view as nearest neighbour (bar: >= 0.9).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

BARS = {"spearman": (">=", 0.85), "light_ratio": ("<", 0.05), "edit_over_light": (">=", 3.0),
        "cross_view_retrieval": (">=", 0.9)}

#: Held-out identities use seeds far from the training stream's (which draws from (seed, step)).
HELDOUT_SEED = 990_001


@dataclass
class ValidationSet:
    """Renders (linear, (N, H, W, 3)) and meshes ((N, V, 3)) of the checks."""

    front: torch.Tensor          # 50 faces, frontal, no jitter
    front_light: torch.Tensor    # the same 50 faces, frontal, light jittered (two draws: (2, 50, ...))
    front_nose: torch.Tensor     # the 50 faces with the nose edit, frontal, no jitter
    left: torch.Tensor           # -50 degrees
    right: torch.Tensor          # +50 degrees
    verts: torch.Tensor          # (50, V, 3)
    verts_nose: torch.Tensor     # (50, V, 3)


def make_validation_set(model, rig: str = "scenes/encoder.xml", res: int = 128, spp: int = 4,
                        n_faces: int = 50, threads: int | None = None) -> ValidationSet:
    """Render the held-out faces of the checks with the encoder rig (views front, az_m50, az_p50)."""
    from ..face.edits import nose_exaggeration
    from ..render import Renderer

    r = Renderer(rig, model.faces, res=res, spp=spp, groups=model.vertex_groups, threads=threads)
    ids = list(r.view_ids)
    iv = {k: ids.index(k) for k in ("front", "az_m50", "az_p50")}
    with torch.no_grad():
        verts = model(model.sample_identity(n_faces, HELDOUT_SEED))
        nose = nose_exaggeration(verts, model.landmarks)
        plain = r(verts, seed=1)
        lights = torch.stack([r(verts, seed=1, jitter_seed=HELDOUT_SEED + k)[:, iv["front"]] for k in (1, 2)])
        nosed = r(nose, seed=1)[:, iv["front"]]
    return ValidationSet(plain[:, iv["front"]], lights, nosed, plain[:, iv["az_m50"]], plain[:, iv["az_p50"]],
                         verts, nose)


def embed_fn(encoder, chunk: int = 25) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """``encoder.embed`` in chunks of ``chunk`` images, in the ``(images, verts) -> (N, D)`` form of :func:`run_checks`."""
    return lambda images, verts: torch.cat([encoder.embed(images[i:i + chunk]) for i in range(0, len(images), chunk)])


def _normed(e: np.ndarray, centre: np.ndarray) -> np.ndarray:
    e = e - centre
    return e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-12)


def run_checks(embed: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], vs: ValidationSet,
               n_spearman: int = 40) -> dict:
    """Compute the four checks. ``embed(images (N,H,W,3) linear, verts (N,V,3)) -> (N, D)``."""
    from scipy.stats import spearmanr

    def E(images, verts):
        with torch.no_grad():
            return embed(images, verts).double().numpy()

    front, light_a, light_b = E(vs.front, vs.verts), E(vs.front_light[0], vs.verts), E(vs.front_light[1], vs.verts)
    nose = E(vs.front_nose, vs.verts_nose)
    # one centre for the frontal checks: every frontal embedding involved
    centre = np.concatenate([front, light_a, light_b, nose]).mean(0)
    f, la, lb, nz = (_normed(x, centre) for x in (front, light_a, light_b, nose))

    n = min(n_spearman, len(f))
    iu = np.triu_indices(n, 1)
    d_emb = np.linalg.norm(f[:n, None] - f[None, :n], axis=-1)[iu]
    v = vs.verts[:n].double()
    d_vert = torch.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).mean(-1)).numpy()[iu]
    spearman = float(spearmanr(d_emb, d_vert).statistic)
    # The same without centring / L2 normalisation: normalising makes distances angular,
    # which caps even the true vertex offsets (the ceiling) far below 1 (see the results table).
    d_raw = np.linalg.norm(front[:n, None] - front[None, :n], axis=-1)[iu]
    spearman_raw = float(spearmanr(d_raw, d_vert).statistic)

    d_light = np.linalg.norm(la - lb, axis=-1)
    d_diff = np.linalg.norm(f[:, None] - f[None], axis=-1)[np.triu_indices(len(f), 1)]
    d_nose = np.linalg.norm(nz - f, axis=-1)
    light_ratio = float(np.median(d_light) / max(np.median(d_diff), 1e-12))
    edit_over_light = float(np.median(d_nose) / np.median(d_light)) if np.median(d_light) > 0 else float("inf")

    left, right = E(vs.left, vs.verts), E(vs.right, vs.verts)
    c2 = np.concatenate([left, right]).mean(0)
    le, ri = _normed(left, c2), _normed(right, c2)
    nn = np.argmin(np.linalg.norm(le[:, None] - ri[None], axis=-1), axis=1)
    retrieval = float((nn == np.arange(len(le))).mean())
    return {"spearman": spearman, "spearman_unnormalised": spearman_raw, "light_ratio": light_ratio, "edit_over_light": edit_over_light,
            "cross_view_retrieval": retrieval, "median_light_distance": float(np.median(d_light)),
            "median_face_distance": float(np.median(d_diff)), "median_nose_distance": float(np.median(d_nose))}


def passes(results: dict) -> dict[str, bool]:
    """Which bars a result dict meets."""
    out = {}
    for k, (op, bar) in BARS.items():
        out[k] = results[k] >= bar if op == ">=" else results[k] < bar
    return out
