"""MAGE: the mesh-agnostic encoder, target surface -> latent ``[z_s; z_e]`` of D_S.

Pipeline for one input (mesh or point cloud, any topology / resolution / units / placement):

1. alignment (:mod:`mi_lego.mage.align`): similarity ICP onto the neutral template with
   units snapping -> positions in the normalised frame;
2. working resolution: meshes above ``max_verts`` vertices are quadric-simplified to
   about ``max_verts`` (in the normalised frame); larger point clouds get a seeded subset
   (DiffusionNet is robust to the discretisation; this bounds the eigensolve and the
   forward pass);
3. operators (:mod:`mi_lego.mage.operators`, cached by content hash);
4. features = positions (3) + normals (3) per vertex (point clouds: PCA normals, oriented
   away from the frame's origin), plus by default the signed distance to the neutral head
   (:func:`input_features`);
5. identity encoder (DiffusionNet, ``id_blocks`` blocks -> ``id_code``) and expression
   encoder (``exp_blocks`` -> ``exp_code``), both globally mean-pooled (mass-weighted;
   ``pooling = "mean"``, the reference) or pooled into the cells of a ``grid^3`` lattice over
   the normalised frame (``pooling = "grid"``: :class:`GridPool`, which keeps *where* on the
   face a feature occurs; still topology-free, since inputs are aligned first), or onto
   ``n_anchors`` fixed points of the neutral head's surface (``pooling = "anchors"``:
   :class:`AnchorPool`, the same idea with cells that follow the surface; docs/mage.md has
   the measurements behind the shipped ``configs/mage_readout.toml``);
6. ID2ID and exp2exp MLPs, then the latent mapper ``[h_id; h_exp] -> [z_s; z_e]``. Two
   variants (``output``): ``"latent"`` (the paper) predicts standardised latents directly;
   ``"coefficients"`` predicts standardised face-model coefficients and maps them with D_S's
   own frozen mapping networks, ``[M_shape(identity); M_exp(expression)]``, which then are
   part of the mapper. The second can be trained against the face model itself, before or
   without a given D_S, and stays exact for any D_S whose mapping networks it carries.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from ..mesh import MeshError
from ..mesh import surface_samples, vertex_normals_np
from ..resources import ASSETS
from .align import ReferenceAligner, Similarity
from .diffusion_net import DiffusionNet, MiniMLP
from .operators import Operators, OperatorError, get_operators

#: The shipped encoder, if one has been trained.
DEFAULT_CHECKPOINT = ASSETS / "mage" / "mage.pt"


@dataclass
class MageConfig:
    """Sizes of MAGE. Defaults: Neural Face Rigging's encoders (width 256, k_eig 128, 2 / 4 blocks)."""

    width: int = 256
    k_eig: int = 128
    id_blocks: int = 2
    exp_blocks: int = 4
    id_code: int = 100               # identity encoder output (NFR: 100)
    exp_code: int = 128              # expression encoder output (NFR: 128)
    hidden: int = 256                # ID2ID / exp2exp / mapper hidden width
    z_shape: int = 256
    z_exp: int = 64
    dropout: float = 0.0
    max_verts: int = 6000            # working resolution (see module docstring)
    n_ref: int = 8000                # template samples for the alignment
    snap_units: bool = True
    align_refine: int = 3            # coarse alignment starts refined (ReferenceAligner.align)
    align_passes: int = 2            # alignment passes (the second starts where the first landed)
    # "xyz_normals": positions + normals (the reference's inputs, 6 channels);
    # "xyz_normals_sdist": + signed distance to the neutral head (7 channels, see input_features)
    features: str = "xyz_normals_sdist"
    # "latent": the mapper predicts standardised [z_s; z_e] (the paper);
    # "coefficients": it predicts standardised face-model coefficients (identity, expression),
    # which D_S's own mapping networks (copied in by attach_mapping) turn into [z_s; z_e].
    output: str = "latent"
    n_identity: int = 100
    n_expression: int = 53
    shape_hidden: list = dataclasses.field(default_factory=lambda: [512, 256])
    exp_hidden: list = dataclasses.field(default_factory=lambda: [128, 64])
    has_mapping: bool = False
    pooling: str = "mean"            # "mean" (reference) | "grid" (GridPool) | "anchors" (AnchorPool)
    grid: int = 3                    # GridPool cells per axis
    grid_channels: int = 32          # per-vertex channels pooled per cell / anchor
    n_anchors: int = 256             # AnchorPool: anchors on the neutral head (farthest-point subset)
    # a frozen linear readout from the anchor-pooled signed-distance field, fitted in closed
    # form (ridge) before training (mi_lego.mage.train.fit_linear_readout); the networks
    # then learn the residual. Needs features = "xyz_normals_sdist".
    linear_readout: bool = False

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MageConfig":
        from ..config import from_dict

        return from_dict(cls, d)

    @property
    def latent_dim(self) -> int:
        return self.z_shape + self.z_exp

    @property
    def n_coefficients(self) -> int:
        return self.n_identity + self.n_expression


@dataclass
class PreparedInput:
    """One input ready for the network: aligned ``verts float32 (V, 3)`` (normalised frame),
    ``faces int64 (F, 3) | None``, ``transform`` (input frame -> normalised), ``info``."""

    verts: np.ndarray
    faces: np.ndarray | None
    transform: Similarity
    info: dict


def reduce_resolution(verts: np.ndarray, faces: np.ndarray | None, max_verts: int, seed: int = 0
                      ) -> tuple[np.ndarray, np.ndarray | None]:
    """At most about ``max_verts`` vertices: simplify a mesh, subsample a cloud (seeded)."""
    v = np.asarray(verts, np.float32)
    if len(v) <= max_verts:
        return v, faces
    if faces is None:
        idx = np.sort(np.random.default_rng(seed).choice(len(v), max_verts, replace=False))
        return v[idx], None
    from ..mesh import simplify

    return simplify(v, faces, max_verts / len(v))


#: signed distances to the neutral head (frame units, ~0.01-0.05) are scaled to O(1)
SDIST_SCALE = 20.0


def input_features(verts: np.ndarray, faces: np.ndarray | None, ops: Operators | None = None,
                   aligner: ReferenceAligner | None = None) -> np.ndarray:
    """Per-vertex input channels float32 (V, 6 or 7): positions (normalised frame), unit normals
    and, with ``aligner``, the signed distance to the neutral head times :data:`SDIST_SCALE`.

    Mesh normals follow the winding; point-cloud normals are PCA normals flipped to point away
    from the frame's origin (the head's centre), which also orients face-only clouds. The
    signed distance is point-to-plane against the nearest reference sample
    (``(p - r) . n_r``): a topology-free "height over the mean face" whose spread across
    faces is O(1) after scaling, where raw positions differ by only ~1-3 %; it lets the
    network leave the mean-predictor plateau far sooner.
    """
    v = np.asarray(verts, np.float64)
    n = ops.frames[:, 2].astype(np.float64) if ops is not None else vertex_normals_np(v, faces)
    if faces is None:
        n = n * np.where((n * v).sum(1) < 0, -1.0, 1.0)[:, None]
    chans = [v, n]
    if aligner is not None:
        _, idx = aligner.tree.query(v)
        chans.append((SDIST_SCALE * ((v - aligner.ref[idx]) * aligner.ref_n[idx]).sum(1))[:, None])
    return np.concatenate(chans, axis=1).astype(np.float32)


class GridPool(nn.Module):
    """Mass-weighted soft pooling of per-vertex features into a ``g^3`` lattice.

    ``h (V, C)``, ``pos (V, 3)`` normalised frame, ``mass (V,)`` -> ``(g^3 * (C + 1),)``: per
    cell the weighted mean feature and the cell's share of the surface (so a face-only mask
    reads as empty cells, not as zeros). Weights are trilinear (tent) over cell centres
    spanning [-extent, extent], so a vertex's weight changes smoothly with its position."""

    def __init__(self, g: int = 3, extent: float = 0.8):
        super().__init__()
        self.g, self.extent = int(g), float(extent)
        c = torch.linspace(-extent, extent, self.g) if self.g > 1 else torch.zeros(1)
        self.register_buffer("centres", c, persistent=False)

    def forward(self, h: torch.Tensor, pos: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
        step = (2 * self.extent / (self.g - 1)) if self.g > 1 else 1.0
        w1 = [(1 - (pos[:, k:k + 1] - self.centres[None]).abs() / step).clamp_min(0) for k in range(3)]  # (V, g)
        w = (w1[0][:, :, None, None] * w1[1][:, None, :, None] * w1[2][:, None, None, :]).reshape(len(pos), -1)
        w = w * mass[:, None]                                                    # (V, g^3)
        tot = w.sum(0)                                                           # (g^3,)
        feat = (w.T @ h) / tot.clamp_min(1e-8)[:, None]                          # (g^3, C)
        share = (tot / mass.sum())[:, None]
        return torch.cat([feat, share], dim=1).flatten()


class _Pooled(nn.Module):
    """A per-vertex DiffusionNet, a position-aware ``pool`` (``n_pooled`` outputs), then a
    linear map to ``c_out``."""

    def __init__(self, net: DiffusionNet, pool: nn.Module, n_pooled: int, c_out: int):
        super().__init__()
        self.net, self.pool = net, pool
        self.out = nn.Linear(n_pooled, c_out)

    def forward(self, x: torch.Tensor, ops) -> torch.Tensor:
        return self.out(self.pool(self.net(x, ops), x[:, :3], ops.mass))


class GridPooled(_Pooled):
    """A per-vertex DiffusionNet (``c`` channels), :class:`GridPool` (``g^3`` cells), linear to ``c_out``."""

    def __init__(self, net: DiffusionNet, c: int, g: int, c_out: int):
        super().__init__(net, GridPool(g), g ** 3 * (c + 1), c_out)


def farthest_points(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Indices int64 (k,) of a greedy farthest-point subset of ``points float (N, 3)``."""
    p = np.asarray(points, np.float64)
    k = min(int(k), len(p))
    idx = np.empty(k, np.int64)
    idx[0] = start
    d = np.linalg.norm(p - p[start], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(p - p[idx[i]], axis=1))
    return idx


class AnchorPool(nn.Module):
    """Mass-weighted Gaussian pooling of per-vertex features onto ``K`` anchors on the neutral head.

    ``h (V, C)``, ``pos (V, 3)`` normalised frame, ``mass (V,)`` -> ``(K * (C + 1),)``: per
    anchor the weighted mean feature of the input surface around it and its coverage (the
    pooled mass relative to the mean over anchors, so the missing back of a face-only mask
    reads as uncovered anchors, not as zeros). Like :class:`GridPool` it keeps *where* a
    feature occurs, which the global mean discards, and it is topology-free because inputs
    are aligned to the neutral head first; unlike a lattice its cells follow the surface, so
    none is wasted on empty space. ``anchors`` and ``sigma`` are buffers set by
    :meth:`set_anchors` (from the template samples, in :meth:`MAGE.set_reference`)."""

    def __init__(self, k: int = 256):
        super().__init__()
        self.register_buffer("anchors", torch.zeros(int(k), 3))
        self.register_buffer("sigma", torch.ones(()))

    def set_anchors(self, points: np.ndarray) -> None:
        """Anchors: a farthest-point subset of ``points float (N, 3)``; sigma: 0.75 x the mean
        distance from an anchor to its nearest other anchor (neighbouring kernels overlap)."""
        from scipy.spatial import cKDTree

        a = np.asarray(points, np.float64)[farthest_points(points, len(self.anchors))]
        nn_d = cKDTree(a).query(a, k=2)[0][:, 1]
        self.anchors.copy_(torch.as_tensor(a, dtype=torch.float32))
        self.sigma.fill_(float(0.75 * nn_d.mean()))

    def forward(self, h: torch.Tensor, pos: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
        d2 = torch.cdist(pos, self.anchors).square()                             # (V, K)
        w = torch.exp(-0.5 * d2 / self.sigma ** 2) * mass[:, None]
        tot = w.sum(0)                                                           # (K,)
        feat = (w.T @ h) / tot.clamp_min(1e-12)[:, None]                         # (K, C)
        cover = (tot / tot.mean().clamp_min(1e-12))[:, None]
        return torch.cat([feat, cover], dim=1).flatten()


class AnchorPooled(_Pooled):
    """A per-vertex DiffusionNet (``c`` channels), :class:`AnchorPool` (``k`` anchors), linear to ``c_out``."""

    def __init__(self, net: DiffusionNet, c: int, k: int, c_out: int):
        super().__init__(net, AnchorPool(k), k * (c + 1), c_out)


class MAGE(nn.Module):
    """Identity + expression DiffusionNets, ID2ID, exp2exp and the latent mapper.

    Buffers (saved with the weights): ``ref_points``, ``ref_normals`` float32 (n_ref, 3)
    (neutral template samples for the alignment), ``out_mean``, ``out_std`` (the mapper's
    output standardisation: latent_dim or n_identity + n_expression). A ``"coefficients"``
    MAGE also holds D_S's frozen mapping networks ``shape_map`` / ``exp_map``.
    """

    def __init__(self, config: MageConfig | Mapping[str, Any] | None = None):
        super().__init__()
        cfg = config if isinstance(config, MageConfig) else MageConfig.from_dict(dict(config or {}))
        self.config = cfg
        w, h = cfg.width, cfg.hidden
        if cfg.features not in ("xyz_normals", "xyz_normals_sdist"):
            raise ValueError(f"features must be 'xyz_normals' or 'xyz_normals_sdist', got {cfg.features!r}")
        c_in = 6 if cfg.features == "xyz_normals" else 7
        if cfg.pooling not in ("mean", "grid", "anchors"):
            raise ValueError(f"pooling must be 'mean', 'grid' or 'anchors', got {cfg.pooling!r}")
        if cfg.pooling == "mean":
            self.id_encoder = DiffusionNet(c_in, cfg.id_code, w, cfg.id_blocks, outputs_at="global_mean",
                                           dropout=cfg.dropout)
            self.exp_encoder = DiffusionNet(c_in, cfg.exp_code, w, cfg.exp_blocks, outputs_at="global_mean",
                                            dropout=cfg.dropout)
        elif cfg.pooling == "anchors":
            c = cfg.grid_channels
            self.id_encoder = AnchorPooled(DiffusionNet(c_in, c, w, cfg.id_blocks, outputs_at="vertices",
                                                        dropout=cfg.dropout), c, cfg.n_anchors, cfg.id_code)
            self.exp_encoder = AnchorPooled(DiffusionNet(c_in, c, w, cfg.exp_blocks, outputs_at="vertices",
                                                         dropout=cfg.dropout), c, cfg.n_anchors, cfg.exp_code)
        else:
            c = cfg.grid_channels
            self.id_encoder = GridPooled(DiffusionNet(c_in, c, w, cfg.id_blocks, outputs_at="vertices",
                                                      dropout=cfg.dropout), c, cfg.grid, cfg.id_code)
            self.exp_encoder = GridPooled(DiffusionNet(c_in, c, w, cfg.exp_blocks, outputs_at="vertices",
                                                       dropout=cfg.dropout), c, cfg.grid, cfg.exp_code)
        self.id2id = MiniMLP([cfg.id_code, h, h])
        self.exp2exp = MiniMLP([cfg.exp_code, h, h // 2])
        if cfg.output not in ("latent", "coefficients"):
            raise ValueError(f"output must be 'latent' or 'coefficients', got {cfg.output!r}")
        n_out = cfg.latent_dim if cfg.output == "latent" else cfg.n_coefficients
        self.mapper = MiniMLP([h + h // 2, 2 * h, n_out])
        self.readout_pool = self.readout = None
        if cfg.linear_readout:
            if cfg.features != "xyz_normals_sdist":
                raise ValueError("linear_readout needs features = 'xyz_normals_sdist'")
            self.readout_pool = AnchorPool(cfg.n_anchors)
            self.readout = nn.Linear(2 * cfg.n_anchors, n_out)
            for prm in self.readout.parameters():  # fitted in closed form, then frozen
                nn.init.zeros_(prm)
                prm.requires_grad_(False)
            nn.init.zeros_(self.mapper[-1].weight)  # start from the readout alone
            nn.init.zeros_(self.mapper[-1].bias)
        self.register_buffer("ref_points", torch.zeros(cfg.n_ref, 3))
        self.register_buffer("ref_normals", torch.zeros(cfg.n_ref, 3))
        self.register_buffer("out_mean", torch.zeros(n_out))
        self.register_buffer("out_std", torch.ones(n_out))
        self.shape_map = self.exp_map = None
        if cfg.output == "coefficients" and cfg.has_mapping:
            self._build_mapping()
        self._aligner: ReferenceAligner | None = None

    def _build_mapping(self) -> None:
        from ..nets import MappingNet

        c = self.config
        self.shape_map = MappingNet(c.n_identity, c.shape_hidden, c.z_shape)
        self.exp_map = MappingNet(c.n_expression, c.exp_hidden, c.z_exp)
        for p in [*self.shape_map.parameters(), *self.exp_map.parameters()]:
            p.requires_grad_(False)

    def attach_mapping(self, base) -> None:
        """Copy D_S's mapping networks (``base.shape_map``, ``base.exp_map``, frozen) into a
        ``"coefficients"`` MAGE, so that it outputs D_S latents; sizes come from ``base.config``."""
        if self.config.output != "coefficients":
            raise ValueError("attach_mapping is for output = 'coefficients'")
        bc = base.config
        if (bc.n_identity, bc.n_expression) != (self.config.n_identity, self.config.n_expression):
            raise ValueError("D_S's coefficient counts differ from MAGE's")
        self.config.shape_hidden, self.config.exp_hidden = list(bc.shape_hidden), list(bc.exp_hidden)
        self.config.z_shape, self.config.z_exp, self.config.has_mapping = bc.z_shape, bc.z_exp, True
        self._build_mapping()
        self.shape_map.load_state_dict(base.shape_map.state_dict())
        self.exp_map.load_state_dict(base.exp_map.state_dict())

    def to_config(self) -> dict[str, Any]:
        return dataclasses.asdict(self.config)

    # ------------------------------------------------------------------ setup

    def set_reference(self, verts: np.ndarray, faces: np.ndarray, seed: int = 123) -> None:
        """Store ``n_ref`` area-uniform samples (and normals) of the neutral template ``verts (V, 3)``."""
        pts, _, normals = surface_samples(verts, faces, self.config.n_ref, seed, "trimesh", normals=True)
        self.ref_points.copy_(torch.as_tensor(pts, dtype=torch.float32))
        self.ref_normals.copy_(torch.as_tensor(normals, dtype=torch.float32))
        for pool in (getattr(self.id_encoder, "pool", None), getattr(self.exp_encoder, "pool", None),
                     self.readout_pool):
            if isinstance(pool, AnchorPool):
                pool.set_anchors(self.ref_points.numpy())
        self._aligner = None

    def set_output_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Standardisation of the mapper's output (latents or coefficients); ``std`` floored at 1e-6."""
        self.out_mean.copy_(mean.detach().reshape(-1))
        self.out_std.copy_(std.detach().reshape(-1).clamp_min(1e-6))

    set_latent_stats = set_output_stats

    @property
    def aligner(self) -> ReferenceAligner:
        if self._aligner is None:
            if not bool(self.ref_points.abs().sum() > 0):
                raise RuntimeError("MAGE has no alignment reference; call set_reference(template verts, faces)")
            self._aligner = ReferenceAligner(self.ref_points.cpu().numpy(), self.ref_normals.cpu().numpy(),
                                             snap_units=self.config.snap_units)
        return self._aligner

    def _load_from_state_dict(self, *args, **kwargs):  # new buffers -> rebuild the aligner lazily
        self._aligner = None
        return super()._load_from_state_dict(*args, **kwargs)

    # ------------------------------------------------------------------ network

    def forward_normalized(self, feats: torch.Tensor, ops) -> torch.Tensor:
        """``feats float32 (V, 6)``, torch operators -> standardised latent ``(latent_dim,)``."""
        h_id = self.id2id(self.id_encoder(feats, ops))
        h_exp = self.exp2exp(self.exp_encoder(feats, ops))
        out = self.mapper(torch.cat([h_id, h_exp], dim=-1))
        if self.readout is not None:
            out = out + self.readout(self.readout_features(feats, ops.mass))
        return out

    def readout_features(self, feats: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
        """The linear readout's input: the signed-distance channel of ``feats (V, 7)`` pooled
        onto the anchors, with coverage: float32 ``(2 * n_anchors,)``."""
        return self.readout_pool(feats[:, 6:7], feats[:, :3], torch.as_tensor(mass, dtype=feats.dtype))

    def coefficients(self, feats: torch.Tensor, ops) -> tuple[torch.Tensor, torch.Tensor]:
        """``"coefficients"`` MAGE: ``identity (n_identity,)``, ``expression (n_expression,)``."""
        if self.config.output != "coefficients":
            raise ValueError("this MAGE predicts latents, not coefficients")
        c = self.out_mean + self.out_std * self.forward_normalized(feats, ops)
        return c[: self.config.n_identity], c[self.config.n_identity:]

    def forward(self, feats: torch.Tensor, ops) -> torch.Tensor:
        """``feats float32 (V, 6)``, torch operators -> latent ``[z_s; z_e]`` float32 ``(latent_dim,)``."""
        if self.config.output == "latent":
            return self.out_mean + self.out_std * self.forward_normalized(feats, ops)
        if self.shape_map is None:
            raise RuntimeError("this MAGE predicts coefficients and has no mapping networks; call attach_mapping(D_S)")
        ident, expr = self.coefficients(feats, ops)
        return torch.cat([self.shape_map(ident[None]), self.exp_map(expr[None])], dim=1)[0]

    # ------------------------------------------------------------------ inputs

    def prepare(self, verts, faces=None) -> PreparedInput:
        """Validate, reduce to the working resolution and align one input (see module docstring)."""
        v = np.asarray(verts, np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"verts must have shape (V, 3), got {v.shape}")
        if not np.isfinite(v).all():
            raise OperatorError(f"verts contain NaN/Inf ({int((~np.isfinite(v)).any(1).sum())} vertices)")
        f = None if faces is None else np.asarray(faces, np.int64)
        if f is not None and (f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v)):
            raise MeshError(f"faces must be (F, 3) indices into {len(v)} vertices")
        # align first (area-uniform samples do not depend on the resolution), then reduce in the
        # normalised frame: the simplifier's thresholds are absolute, so this keeps it unit-invariant
        T, info = self.aligner.align(surface_samples(v, f, 1000)[0], n_refine=self.config.align_refine,
                                     passes=self.config.align_passes)
        rv, rf = reduce_resolution(T.apply(v).astype(np.float32), f, self.config.max_verts)
        info.update({"n_verts_in": len(v), "n_verts_work": len(rv), "point_cloud": rf is None})
        return PreparedInput(rv, rf, T, info)

    def features(self, prep: PreparedInput, ops: Operators) -> torch.Tensor:
        """The network's input channels for a prepared input: float32 (V, 6 | 7)."""
        al = self.aligner if self.config.features == "xyz_normals_sdist" else None
        return torch.from_numpy(input_features(prep.verts, prep.faces, ops, al))

    def operators(self, prep: PreparedInput, cache_dir=None, use_cache: bool = True) -> Operators:
        return get_operators(prep.verts, prep.faces, self.config.k_eig, cache_dir=cache_dir, use_cache=use_cache)

    def inputs(self, verts, faces=None, cache_dir=None, use_cache: bool = True):
        """The network's inputs for one surface: ``(PreparedInput, features float32 (V, 6 | 7),
        torch operators)`` (steps 1-4 of the module docstring), e.g. to run several models
        that share this MAGE's reference and sizes on the same prepared input."""
        prep = self.prepare(verts, faces)
        ops = self.operators(prep, cache_dir, use_cache)
        return prep, self.features(prep, ops), ops.to_torch()

    @torch.no_grad()
    def encode(self, verts, faces=None, cache_dir=None, use_cache: bool = True, return_info: bool = False):
        """Encode one surface: ``verts float (V, 3)`` in any units / placement, ``faces int (F, 3)``
        or None (point cloud) -> latent float32 ``(1, latent_dim)`` (and an info dict)."""
        was_training = self.training
        self.eval()
        prep, feats, ops = self.inputs(verts, faces, cache_dir, use_cache)
        z = self(feats, ops)[None]
        self.train(was_training)
        if return_info:
            return z, {**prep.info, "transform": prep.transform.to_dict()}
        return z


def _register() -> None:
    from ..nets import register_network

    register_network("MAGE", lambda cfg: MAGE(cfg))


_register()


def load_mage(path: str | os.PathLike | None = None) -> MAGE:
    """Load a MAGE checkpoint (default: the shipped ``mi_lego/assets/mage/mage.pt``)."""
    from ..nets import CheckpointError, load_checkpoint

    p = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not p.is_file():
        raise CheckpointError(f"{p}: no MAGE checkpoint (train one with `mi-lego train-mage`)")
    model, meta = load_checkpoint(p)
    if not isinstance(model, MAGE):
        raise CheckpointError(f"{p}: is a {type(model).__name__} checkpoint, not MAGE")
    model.meta = meta
    return model


def encode_mesh(verts, faces=None, model: MAGE | str | os.PathLike | None = None, cache_dir=None) -> torch.Tensor:
    """The latent of a target surface: ``verts (V, 3)``, ``faces (F, 3) | None`` -> float32 ``(1, 320)``.

    ``model`` is a :class:`MAGE`, a checkpoint path, or None for the shipped encoder.
    ``verts`` / ``faces`` may be numpy arrays or tensors; any units, placement and rotation
    up to ~30 degrees (see :mod:`mi_lego.mage.align`).
    """
    m = model if isinstance(model, MAGE) else load_mage(model)
    v = verts.detach().cpu().numpy() if torch.is_tensor(verts) else np.asarray(verts)
    f = None if faces is None else (faces.detach().cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces))
    return m.encode(v, f, cache_dir=cache_dir)
