"""LeGO fine-tuning: a copy D_T of the pretrained D_S learns one style from one exemplar pair.

Each iteration (paper section 3.2, eq. 3-8):

1. sample coefficients ``Phi_samp`` (identity ~ N(0, sigma^2), sparse expressions);
   ``z_samp = D_S.latent(Phi_samp)`` (D_T's mapping networks are frozen copies: same latent);
2. ``M_S^samp = D_S(z_samp)`` (frozen), ``M_T^samp = D_T(z_samp)``, ``M_T* = D_T(z_ref)``;
3. render ``M_T*``, ``M_T^samp`` (gradients) and ``M_S^samp`` (none) with the hierarchical rig
   and embed every view; the embeddings of the fixed M_S and M_T are computed once
   (re-rendered per step only with ``jitter = true``, under the same jitter);
4. ``L = w_vert L_vert + w_clip L_CLIP + w_in L_in + w_across L_across + w_style L_style``
   (:mod:`mi_lego.lego.losses`), Adam on D_T's deformation network (LeGO trains only its
   hypernetwork; here the FiLM generator + SIREN).

Ablations (config): ``style_loss = "none" | "direct"``, ``single_view = true`` (the one-view
rig ``scenes/single_front.xml`` instead of the 10-view hierarchy).

Optional, not in LeGO: ``w_id > 0`` adds ``w_id L_id``, the squared distance between dlib
face descriptors (the torch port :mod:`mi_lego.image_encoders.dlib_resnet`) of ``M_T^samp`` and
``M_S^samp`` in one front view at ``id_res`` px: a differentiable identity term next to the
embedded encoder's (measured in ``docs/encoders.md``; off by default).

Not in LeGO (project issue 16): ``w_transfer > 0`` adds ``w_transfer L_transfer`` so that D_T
carries the style to faces it was not fitted on. The dataclass defaults are the paper's losses
(``configs/finetune_paper.toml``); the shipped method, the default config file
``configs/finetune.toml``, is ``linear`` below with ``extra_width = 64``, ``extra_only`` and
``skip_renders`` (docs/lego.md section 7):

- ``transfer_loss = "energy" | "solve" | "offset"`` (:class:`mi_lego.lego.losses.TransferLoss`): the
  exemplar's deformation ``M_S -> M_T`` transferred onto every sampled ``M_S^samp`` (Deformation
  Transfer's energy, its solved face as an L2 target, or the naive offset), on ``D_T(z_samp)``;
- ``transfer_loss = "linear"`` (:class:`mi_lego.lego.losses.LinearTransfer`): the offset target in exact
  expectation over the sampler, for a D_S linear in ``z``: only the SIREN trunk is trained and the
  output layers are re-solved by least squares after every step. With ``extra_width > 0``
  (:func:`widen_net`) and ``extra_only = true`` the old trunk is frozen and D_T(z) - D_S(z) is one
  field for every identity and expression (``configs/finetune.toml``).

``skip_renders = true`` drops the renders and embeddings altogether (geometric-only fine-tunes).

The divergence guard (:func:`check_divergence`): after ``guard_warmup`` iterations a run whose
L_vert rose ``guard_rise`` (10) times, or whose D_T(z_ref) is farther from M_T than D_S(z_ref),
stops with :class:`FinetuneDiverged` (one line; the checkpoint is kept); ``force = true``
(``mi-lego finetune --force``) warns once and goes on.

Outputs in ``out``: ``config.resolved.toml``, ``log.jsonl`` (every loss term per iteration),
``losses.png`` (curves), ``sheet_XXXXX.png`` (contact sheets), ``checkpoint.pt`` (atomic,
weights + optimizer + RNG, for ``resume``), ``D_T.pt`` (final weights + style meta),
``metrics.json`` (wall time, s/iteration, last losses); the folder is a
:class:`mi_lego.train.run.TrainingRun`.

:func:`finetune` is :func:`setup` (everything up to the first iteration), :func:`step` per
iteration and :func:`finish` (the final files), so a test or a notebook can run one step.
"""

from __future__ import annotations

import copy
import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import PATH, ConfigError, to_dict, write_resolved
from ..errors import RESUME_HINT, MiLegoError, checkpoint_content
from ..io import atomic_path, atomic_write_text
from ..nets import load_checkpoint, rng_state, set_rng_state
from ..resources import ASSETS, scene
from ..train.run import TrainingRun
from . import losses as L

#: The shipped, pretrained D_S.
DS_ASSET = ASSETS / "ds_ict_head"


@dataclass
class FinetuneConfig:
    """Fine-tuning of D_T for one style. Field defaults: the paper's losses and reference values
    (``configs/finetune_paper.toml``); the shipped method is ``configs/finetune.toml``."""

    style: str = field(default="big_eyes", metadata=PATH)  # a shipped style name or an exemplar folder
    ds: str = field(default=str(DS_ASSET), metadata=PATH)  # D_S checkpoint file or folder, or a shipped one's name
    encoder: str = "embedded"              # image encoder spec (mi_lego.image_encoders)
    rig: str = field(default="scenes/lego_hierarchical.xml", metadata=PATH)  # a rig file or a shipped rig's name
    single_view: bool = False              # ablation: one front view (scenes/single_front.xml)
    res: int = 64                          # render size (LeGO: 224)
    spp: int = 4                           # primal samples per pixel (render noise vs the style signal)
    spp_grad: int = 4                      # continuous-gradient spp (sppc): sppc=1 has ~4x the gradient
                                           # error of 2-4 (docs/render.md, integrator study)
    spp_grad_visibility: int = 1           # primary-visibility spp (sppp): 1 is the measured optimum
    fixed_seed: bool = True                # one sampler seed for every render: noise correlates and cancels
    jitter: bool = False                   # rig camera / light jitter per step (re-renders M_S, M_T)
    iterations: int = 100                  # LeGO: 100 to 1000
    batch_size: int = 1                    # sampled faces per step
    lr: float = 3e-5                       # Adam (LeGO)
    identity_sigma: float = 0.8            # sampled coefficients ~ N(0, 0.8) (LeGO)
    expression_p_active: float = 0.15
    w_vert: float = 80.0
    w_clip: float = 0.002
    w_in: float = 0.006
    w_across: float = 0.006
    w_style: float = 0.004
    w_id: float = 0.0                      # > 0: dlib identity term L_id (torch port; D_T vs D_S, front view)
    id_res: int = 160                      # render size of L_id's front view (dlib needs >= ~128 px faces)
    style_loss: str = "pseudo"             # pseudo | direct | none
    embedding_loss: str = "l2"             # l2 (reference; L_in == L_across then) | direction (cosine)
    embedding_norm: float = 0.0            # > 0: rescale every embedding to this norm (see _Embedder)
    grad_smoothing: float = 0.0            # > 0: Laplacian pre-conditioning of render gradients (GradientSmoother)
    trainable: str = "deform"              # deform (LeGO: hypernetwork only) | all
    ref_fit_steps: int = 0                 # > 0: refine the exemplar coefficients so D_S(z_ref) ~ M_S
    seed: int = 0
    ckpt_every: int = 25
    sheet_every: int = 50                  # contact sheet period (0: only at the end)
    sheet_res: int = 128
    num_threads: int = 1                   # torch threads (0: leave); shared CPUs
    render_threads: int = 0                # Dr.Jit threads (0: leave)
    progress: bool = True
    # -- geometric style transfer over sampled identities (issue 16; off by default) --------------
    w_transfer: float = 0.0                # > 0: add L_transfer (mi_lego.lego.losses.TransferLoss / LinearTransfer)
    transfer_loss: str = "energy"          # energy: S&P's DT energy + offset pull (dimensionless) |
                                           # solve: MSE to its exact minimiser (one sparse solve per sample) |
                                           # offset: MSE of D_T(z) - D_S(z) to M_T - M_S (normalised units^2) |
                                           # linear: that offset MSE in exact expectation over the sampler, for a
                                           # D_S linear in z (mi_lego.lego.losses.LinearTransfer): trains the SIREN trunk
                                           # only, output layers re-solved by least squares every step
    transfer_mu: float = 0.1               # pull of every vertex toward D_S(z) + (M_T - M_S), relative to the
                                           # DT energy (0.1: best measured mix; large: the offset itself)
    transfer_anchor: float = 0.0           # extra pull of the vertices M_T == M_S toward D_S(z) (large, mu = 0:
                                           # DT with hard anchors where the style moves nothing)
    transfer_samples: int = 20000          # linear: latent draws of the sampler for its mean / covariance
    transfer_style_weight: float = 1.0     # linear: weight of the style field against the (covariance-weighted)
                                           # morph fields that the trunk must keep spanning (1: the exact expectation)
    extra_width: int = 0                   # > 0: D_T = D_S widened by this many SIREN neurons per layer (widen_net:
                                           # same outputs at start; the old features stay readable, so the style
                                           # does not have to displace the morph basis)
    extra_only: bool = False               # with extra_width: the old SIREN neurons get no updates (D_S's trunk features
                                           # stay exact; under transfer_loss = "linear", which also fixes FiLM and re-solves
                                           # the read-outs, D_T(z) - D_S(z) is then one field for every z)
    style_jaw: float = 0.0                 # with extra_width: > 0 makes the new neurons read the template with the
                                           # jaw opened by this much of D_S's jawOpen field (x + k J(x)), so the
                                           # style can differ between the touching lips (docs/lego.md section 7)
    skip_renders: bool = False             # true: no renders / embeddings (needs w_clip = w_in = w_across = w_id = 0)
    # -- the divergence guard (check_divergence) ---------------------------------------------------
    guard_warmup: int = 5                  # iterations before the guard looks (Adam's first steps may wobble)
    guard_rise: float = 10.0               # stop when L_vert exceeds this multiple of its first value ...
    force: bool = False                    # ... or D_T(z_ref) is farther from M_T than D_S(z_ref); true: warn, go on

    def validate(self) -> None:
        if self.style_loss not in ("pseudo", "direct", "none"):
            raise ConfigError(f"style_loss must be pseudo, direct or none, got {self.style_loss!r}")
        if self.embedding_loss not in ("l2", "direction"):
            raise ConfigError(f"embedding_loss must be l2 or direction, got {self.embedding_loss!r}")
        if self.trainable not in ("deform", "all"):
            raise ConfigError(f"trainable must be deform or all, got {self.trainable!r}")
        if self.iterations < 0 or self.batch_size < 1 or self.res < 8 or self.spp < 1:
            raise ConfigError("iterations >= 0, batch_size >= 1, res >= 8 and spp >= 1 are required")
        if self.w_id < 0 or (self.w_id > 0 and self.id_res < 96):
            raise ConfigError("w_id must be >= 0, and id_res >= 96 when it is used (dlib finds no smaller faces)")
        if self.w_transfer < 0:
            raise ConfigError(f"w_transfer must be >= 0, got {self.w_transfer}")
        if self.transfer_loss not in L.TRANSFER_KINDS:
            raise ConfigError(f"transfer_loss must be one of {', '.join(L.TRANSFER_KINDS)}, got {self.transfer_loss!r}")
        if self.transfer_mu < 0 or self.transfer_anchor < 0 or (
                self.w_transfer > 0 and self.transfer_loss in ("energy", "solve")
                and not self.transfer_mu + self.transfer_anchor > 0):
            raise ConfigError("transfer_mu and transfer_anchor must be >= 0, and transfer_mu + transfer_anchor > 0 "
                              "for the energy / solve transfer losses (the DT energy has a translation null space)")
        if not self.transfer_style_weight > 0:
            raise ConfigError(f"transfer_style_weight must be > 0, got {self.transfer_style_weight}")
        if self.extra_width < 0 or (self.extra_only and self.extra_width == 0):
            raise ConfigError(f"extra_width must be >= 0 (and > 0 with extra_only), got {self.extra_width}")
        if self.style_jaw < 0 or (self.style_jaw > 0 and self.extra_width == 0):
            raise ConfigError(f"style_jaw must be >= 0, and needs extra_width > 0, got {self.style_jaw}")
        if self.transfer_loss == "linear" and self.transfer_samples < 2:
            raise ConfigError("transfer_samples must be >= 2 for transfer_loss = 'linear'")
        if self.guard_warmup < 0 or not self.guard_rise > 1:
            raise ConfigError("guard_warmup must be >= 0 and guard_rise > 1")
        if self.skip_renders and max(self.w_clip, self.w_in, self.w_across, self.w_id) > 0:
            raise ConfigError("skip_renders = true needs w_clip = w_in = w_across = w_id = 0 (those terms render)")

    @property
    def weights(self) -> dict[str, float]:
        return {"vert": self.w_vert, "clip": self.w_clip, "in": self.w_in, "across": self.w_across,
                "style": self.w_style, "id": self.w_id, "transfer": self.w_transfer}


def resolve_ds_path(path: str | Path) -> Path:
    """A D_S checkpoint file from a file or a folder (``model.pt``, ``D_S.pt`` or the one ``*.pt``),
    or the name of a shipped one (``ds_ict_head``: ``mi_lego/assets/ds_ict_head``)."""
    p = Path(path)
    if not p.exists() and not p.is_absolute() and len(p.parts) == 1 and (ASSETS / p).is_dir():
        p = ASSETS / p
    if p.is_dir():
        for name in ("model.pt", "D_S.pt", "ds.pt"):
            if (p / name).is_file():
                return p / name
        pts = sorted(p.glob("*.pt"))
        if len(pts) == 1:
            return pts[0]
        raise ConfigError(f"{p}: no D_S checkpoint (model.pt) in this folder; pretrain one with "
                          "`mi-lego pretrain` or pass ds = PATH")
    if not p.is_file():
        raise ConfigError(f"D_S checkpoint {p} not found (the pretrained one is mi_lego/assets/ds_ict_head/)")
    return p


def make_dt(ds: torch.nn.Module, trainable: str = "deform") -> tuple[torch.nn.Module, list[torch.nn.Parameter]]:
    """D_T = a deep copy of D_S; returns (D_T, its trainable parameters). D_S gets frozen."""
    for p in ds.parameters():
        p.requires_grad_(False)
    dt = copy.deepcopy(ds)
    for name, p in dt.named_parameters():
        p.requires_grad_(trainable == "all" or name.startswith("deform."))
    return dt, [p for p in dt.parameters() if p.requires_grad]


def widen_net(ds: torch.nn.Module, extra: int, seed: int = 0, style_jaw: float = 0.0,
              jaw_latent: torch.Tensor | None = None) -> torch.nn.Module:
    """A copy of D_S whose SIREN has ``extra`` more neurons per layer and the same outputs.

    ``style_jaw > 0``: the new neurons read ``x + style_jaw J(x)``, J D_S's displacement along the
    latent direction ``jaw_latent`` float32 (latent_dim,) (the jawOpen blend shape's:
    :func:`jaw_latent`); needs a D_S linear in z (``film_out``, FiLM off).

    The old neurons keep their weights and read no new neuron (those weights are zero at the
    start), so the old trunk features ``h(x)`` are unchanged; the new neurons get the SIREN
    initialisation (seed ``seed``) and are read by nothing yet (zero output / hypernetwork /
    FiLM rows). ``film`` and ``film_out`` conditionings only. Returns the new network (train mode)."""
    import dataclasses

    from ..nets import SurfaceDeformationNet

    old = ds.deform
    if old.conditioning not in ("film", "film_out"):
        raise ConfigError(f"extra_width needs a FiLM-conditioned D_S, not {old.conditioning!r}")
    W0, W1, n_l = old.width, old.width + int(extra), len(old.layers)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        dt = SurfaceDeformationNet(dataclasses.replace(ds.config, width=W1, style_jaw=float(style_jaw),
                                                       style_from=W0 if style_jaw else 0))
    dt.shape_map.load_state_dict(ds.shape_map.state_dict())
    dt.exp_map.load_state_dict(ds.exp_map.state_dict())
    new = dt.deform
    with torch.no_grad():
        for i, (a, b) in enumerate(zip(old.layers, new.layers)):
            if i == 0:
                b.weight[:W0] = a.weight
            else:
                b.weight[:W0, :W0] = a.weight
                b.weight[:W0, W0:] = 0
            b.bias[:W0] = a.bias
        new.out.weight.zero_()
        new.out.weight[:, :W0] = old.out.weight
        new.out.bias.copy_(old.out.bias)
        if old.out_hyper is not None:
            rows = torch.cat([c * W1 + torch.arange(W0) for c in range(3)] + [3 * W1 + torch.arange(3)])
            for name in ("weight", "bias"):
                t = getattr(new.out_hyper, name)
                t.zero_()
                t[rows] = getattr(old.out_hyper, name)
        fa = old.film[-1] if isinstance(old.film, torch.nn.Sequential) else old.film
        fb = new.film[-1] if isinstance(new.film, torch.nn.Sequential) else new.film
        if isinstance(old.film, torch.nn.Sequential):
            for la, lb in zip(old.film[:-1], new.film[:-1]):
                lb.load_state_dict(la.state_dict())
        rows = torch.cat([k * 2 * W1 + j * W1 + torch.arange(W0) for k in range(n_l) for j in range(2)])
        for name in ("weight", "bias"):
            t = getattr(fb, name)
            t.zero_()
            t[rows] = getattr(fa, name)
        if style_jaw:
            if old.out_hyper is None or jaw_latent is None:
                raise ConfigError("style_jaw needs a D_S linear in z (film_out) and the jawOpen latent direction")
            hw, dz = old.out_hyper.weight.double(), jaw_latent.double().reshape(-1)
            new.jaw_field.copy_(torch.cat([(hw[:3 * W0].view(3, W0, -1) @ dz).T,
                                           (hw[3 * W0:] @ dz)[None]]).float())
    return dt.train()


def jaw_latent(ds: torch.nn.Module, model) -> torch.Tensor:
    """D_S's latent direction of the jawOpen blend shape: ``z(0, jawOpen = 1) - z(0, 0)`` float32 (latent_dim,)."""
    e = torch.zeros(2, model.n_expression)
    e[0, model.expression_names.index("jawOpen")] = 1.0
    with torch.no_grad():
        z = ds.latent(torch.zeros(2, model.n_identity), e)
    return z[0] - z[1]


def _freeze_old_neurons(dt: torch.nn.Module, width: int) -> None:
    """Zero the gradients of the first ``width`` neurons of every SIREN layer of ``dt`` (weights and
    bias rows), so that Adam leaves them (and D_S's trunk features) exactly as they are."""
    def mask(g: torch.Tensor) -> torch.Tensor:
        g = g.clone()
        g[:width] = 0
        return g

    for layer in dt.deform.layers:
        layer.weight.register_hook(mask)
        layer.bias.register_hook(mask)


def fit_reference(ds, points: torch.Tensor, ms: torch.Tensor, identity: torch.Tensor, expression: torch.Tensor,
                  steps: int = 200, lr: float = 3e-3) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Refine the exemplar's coefficients so ``D_S(points, coeffs) ~ M_S`` (LeGO's reference fit:
    Adam lr 3e-3, ``2e4 MSE + 0.1 mean(beta^2) + 0.5 mean(psi^2)``).

    ``points`` (V, 3), ``ms`` (V, 3), ``identity`` (1, n_id), ``expression`` (1, n_exp).
    Returns refined (identity, expression, final MSE)."""
    beta = identity.clone().requires_grad_(True)
    psi = expression.clone().requires_grad_(True)
    opt = torch.optim.Adam([beta, psi], lr=lr)
    mse = float("nan")
    for _ in range(int(steps)):
        opt.zero_grad()
        err = (ds(points, beta, psi)[0] - ms).pow(2).mean()
        loss = 2e4 * err + 0.1 * beta.pow(2).mean() + 0.5 * psi.pow(2).mean()
        loss.backward()
        opt.step()
        mse = float(err)
    return beta.detach(), psi.detach(), mse


class GradientSmoother:
    """Identity in the forward pass; the backward pass returns ``(I + lam L)^-1 g`` for the
    vertex gradient ``g`` (V, 3), ``L`` the combinatorial Laplacian of ``faces``
    (:func:`mi_lego.mesh.laplacian`, kind ``"uniform"``).

    Why: gradients of image losses through the renderer are noisy, high-frequency
    per-vertex fields (one sample per pixel in the gradient pass); followed by Adam through
    D_T they roughen every output and L_vert, L_CLIP grow (measured). Pre-conditioning with
    the Laplacian keeps the low frequencies (Nicolet et al. 2021, "Large Steps in Inverse
    Rendering of Geometry"). The factorisation is computed once (scipy ``splu``).
    """

    def __init__(self, faces: torch.Tensor, n_verts: int, lam: float):
        import scipy.sparse as sp
        from scipy.sparse.linalg import splu

        from ..mesh import laplacian

        Lap, _ = laplacian(n_verts, faces.cpu().numpy(), "uniform")
        self.lam = float(lam)
        self.lu = splu((sp.identity(n_verts) + self.lam * Lap).tocsc())

    def __call__(self, verts: torch.Tensor) -> torch.Tensor:
        """``verts`` (B, V, 3) -> the same values, with smoothed gradients."""
        return _SmoothGrad.apply(verts, self)


class _SmoothGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, verts, smoother):
        ctx.smoother = smoother
        return verts.view_as(verts)

    @staticmethod
    def backward(ctx, g):
        gn = g.detach().cpu().double().numpy()
        out = np.stack([ctx.smoother.lu.solve(gb) for gb in gn])
        return torch.from_numpy(out).to(g.dtype).to(g.device), None


class _Embedder:
    """Render (hierarchical rig) + embed: verts (B, V, 3) -> (B, n_views, D).

    ``norm > 0`` rescales each embedding to that norm. LeGO's loss weights were tuned on raw
    CLIP ViT-B/32 embeddings (norm ~10); another encoder's scale would otherwise reweight the
    embedding losses against L_vert (measured: the embedded encoder's raw differences are
    ~30x CLIP-sized and L_vert then grows during fine-tuning)."""

    def __init__(self, renderer, encoder, norm: float = 0.0):
        self.renderer, self.encoder, self.norm = renderer, encoder, float(norm)

    def __call__(self, verts: torch.Tensor, seed: int, jitter_seed: int | None) -> torch.Tensor:
        img = self.renderer(verts, seed=seed, jitter_seed=jitter_seed)
        B, n = img.shape[:2]
        e = self.encoder.embed(img.flatten(0, 1)).reshape(B, n, -1)
        return self.norm * torch.nn.functional.normalize(e, dim=-1) if self.norm > 0 else e


class _IdentityTerm:
    """``L_id``: squared distance of dlib descriptors (:class:`mi_lego.image_encoders.dlib_resnet.
    DifferentiableDlibID`) between D_T(z_samp) and D_S(z_samp) in one front view at ``id_res``.

    The chip alignment is found on the D_S render (no gradients) and reused for the D_T render,
    so the term compares the two faces under one alignment. When dlib finds no face in the D_S
    render, the alignment of the exemplar M_S is used (same camera; counted in ``fallbacks``).
    """

    def __init__(self, faces, model, cfg: FinetuneConfig, ms: torch.Tensor):
        from ..image_encoders.dlib_resnet import DifferentiableDlibID
        from ..render import Renderer

        self.renderer = Renderer(scene("single_front"), faces, res=cfg.id_res, spp=cfg.spp,
                                 sppc=cfg.spp_grad, sppp=cfg.spp_grad_visibility, groups=model.vertex_groups,
                                 threads=cfg.render_threads or None)
        self.dlib = DifferentiableDlibID()
        with torch.no_grad():
            self.grid_ms = self.dlib.align(self.renderer(ms[None], seed=cfg.seed)[:, 0])[0]
        self.fallbacks = 0

    def __call__(self, ms_samp: torch.Tensor, mt_samp: torch.Tensor, seed: int) -> torch.Tensor:
        with torch.no_grad():
            img_s = self.renderer(ms_samp, seed=seed)[:, 0]
            found = self.dlib.find_grids(img_s)
            self.fallbacks += sum(g is None for g in found)
            grids = torch.stack([self.grid_ms if g is None else g for g in found])
            d_s = self.dlib(img_s, grids)
        d_t = self.dlib(self.renderer(mt_samp, seed=seed)[:, 0], grids)
        return (d_t - d_s).square().sum(-1).mean()


#: The loss terms of ``log.jsonl`` that ``losses.png`` plots (those present).
LOSS_KEYS = ("total", "vert", "clip", "in", "across", "style", "id", "transfer")


def plot_losses(log_path: Path, out_png: Path) -> None:
    """Loss curves (one panel per term, log y) from ``log.jsonl`` -> PNG."""
    from ..train.run import plot_losses as plot

    plot(log_path, out_png, LOSS_KEYS)


def contact_sheet(path: Path, rows: list[tuple[str, torch.Tensor]], faces: torch.Tensor, res: int = 128,
                  rig: str | Path | None = None) -> Path:
    """Front renders of labelled meshes in a grid PNG: ``rows`` = [(label, verts (N, V, 3))]."""
    from PIL import Image, ImageDraw

    from ..image_encoders import linear_to_srgb
    from ..render import Renderer

    r = Renderer(rig or scene("single_front"), faces, res=res, spp=4, sppc=1)
    n_cols = max(v.shape[0] for _, v in rows)
    label_w = 90
    sheet = Image.new("RGB", (label_w + n_cols * res, len(rows) * res), "white")
    draw = ImageDraw.Draw(sheet)
    for i, (label, verts) in enumerate(rows):
        with torch.no_grad():
            img = r(verts.detach().float(), seed=0)[:, 0]
        img = (linear_to_srgb(img.clamp(0, 1)).numpy() * 255).astype(np.uint8)
        for j in range(img.shape[0]):
            sheet.paste(Image.fromarray(img[j]), (label_w + j * res, i * res))
        draw.text((4, i * res + res // 2 - 6), label, fill=(0, 0, 0))
    with atomic_path(path) as tmp:
        sheet.save(tmp, format="PNG")
    return path


class FinetuneDiverged(MiLegoError, RuntimeError):
    """A fine-tune stopped by :func:`check_divergence` (its checkpoint is kept); one line."""


@dataclass
class FinetuneRun:
    """A fine-tune in progress: what :func:`setup` builds, :func:`step` advances and
    :func:`finish` writes out. Meshes float32 (V, 3) / (1, V, 3), normalised frame; latents
    float32 (1, Z)."""

    cfg: FinetuneConfig
    run: TrainingRun
    ds: torch.nn.Module                   # frozen D_S (eval)
    dt: torch.nn.Module                   # D_T being trained
    opt: torch.optim.Optimizer
    model: Any                            # the FaceModel of the exemplar's region
    exemplar: Any                         # mi_lego.lego.exemplars.Exemplar
    points: torch.Tensor                  # template (the neutral face) (V, 3)
    faces: torch.Tensor                   # int64 (F, 3)
    ms: torch.Tensor                      # M_S (V, 3)
    mt: torch.Tensor                      # M_T (V, 3)
    z_ref: torch.Tensor                   # the exemplar's latent (1, Z)
    ds_ref: torch.Tensor                  # D_S(z_ref) (V, 3)
    ident_ref: torch.Tensor               # (1, n_id)
    expr_ref: torch.Tensor                # (1, n_exp)
    ref_mse: float | None
    renderer: Any = None                  # None with skip_renders
    embed: Any = None                     # _Embedder
    smoother: Any = None                  # GradientSmoother
    id_term: Any = None                   # _IdentityTerm
    transfer: Any = None                  # losses.TransferLoss
    linear: Any = None                    # losses.LinearTransfer
    e_s: torch.Tensor | None = None       # embeddings of M_S, M_T (1, n_views, D)
    e_t: torch.Tensor | None = None
    sheet_ids: torch.Tensor | None = None  # held-out identities of the contact sheets (3, n_id)
    ds_path: Path | None = None
    enc_name: str = ""
    enc_fp: str | None = None
    step0: int = 0                        # first iteration to run (a resumed run's checkpoint step)
    t0: float = 0.0
    t_iter: list = field(default_factory=list)  # seconds per iteration run
    terms: dict = field(default_factory=dict)   # the last iteration's loss terms (floats)
    vert_first: float | None = None       # L_vert at the first iteration run (the guard's reference)

    @functools.cached_property
    def ds_rmse(self) -> float:
        """RMSE of D_S(z_ref) to M_T: the exemplar error before fine-tuning (the guard's bound)."""
        return float((self.ds_ref - self.mt).pow(2).mean().sqrt())
    warned: bool = False                  # the guard warned once (force = true)


def setup(cfg: FinetuneConfig, out: str | Path, *, resume: bool = False, ds=None, encoder=None, model=None,
          exemplar=None) -> FinetuneRun:
    """Build everything a fine-tune needs (seeds, D_S, D_T, optimiser, renderer, fixed embeddings,
    resume state) and write ``config.resolved.toml``; no iteration runs. See :func:`finetune`."""
    from ..face import FaceModel
    from ..image_encoders import get_encoder
    from ..render import Renderer
    from .exemplars import ensure_style

    cfg.validate()
    run = TrainingRun(out, "checkpoint.pt", "finetune", cfg.progress)
    out = run.out
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    ck = run.resume_checkpoint(required=False) if resume else None  # a bad checkpoint fails before the set-up
    ds_path = None
    if ds is None:
        ds_path = resolve_ds_path(cfg.ds)
        ds, _ = load_checkpoint(ds_path)
    ds.eval()
    if encoder is None and not cfg.skip_renders:
        encoder = get_encoder(cfg.encoder)
    ex = exemplar if exemplar is not None else ensure_style(cfg.style)
    if ex.mt is None:
        raise ConfigError(f"style {cfg.style}: M_T is missing")
    model = model if model is not None else FaceModel(ex.region)
    if model.n_verts != ex.ms.shape[0]:
        raise ConfigError(f"exemplar has {ex.ms.shape[0]} vertices, face model region {model.region!r} "
                          f"has {model.n_verts}")
    points, faces = model.neutral, model.faces
    ms, mt = ex.ms.float(), ex.mt.float()

    ident_ref, expr_ref, ref_mse = ex.identity, ex.expression, None
    if cfg.ref_fit_steps > 0:
        ident_ref, expr_ref, ref_mse = fit_reference(ds, points, ms, ident_ref, expr_ref, cfg.ref_fit_steps)
    with torch.no_grad():
        z_ref = ds.latent(ident_ref, expr_ref)
        ds_ref = ds.deform_points(points, z_ref)[0]
    dt, params = make_dt(ds, cfg.trainable)
    if cfg.extra_width > 0:
        dt = widen_net(ds, cfg.extra_width, seed=cfg.seed, style_jaw=cfg.style_jaw,
                       jaw_latent=jaw_latent(ds, model) if cfg.style_jaw else None)
        for name, p in dt.named_parameters():
            p.requires_grad_(cfg.trainable == "all" or name.startswith("deform."))
        params = [p for p in dt.parameters() if p.requires_grad]
    linear = None
    if cfg.w_transfer > 0 and cfg.transfer_loss == "linear":
        try:
            linear = L.LinearTransfer(ds, points, ms, mt, _latent_samples(ds, model, cfg), cfg.transfer_style_weight)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        for name, p in dt.named_parameters():  # the trunk only: FiLM stays off, the read-outs are least squares
            p.requires_grad_(name.startswith("deform.layers."))
        params = [p for p in dt.parameters() if p.requires_grad]
        linear.write(dt.deform)
    if cfg.extra_only:
        _freeze_old_neurons(dt, ds.deform.width)
    ft = FinetuneRun(cfg, run, ds, dt, torch.optim.Adam(params, lr=cfg.lr), model, ex, points, faces, ms, mt, z_ref,
                     ds_ref, ident_ref, expr_ref, ref_mse, linear=linear, ds_path=ds_path,
                     enc_name=encoder.name if encoder is not None else cfg.encoder,
                     enc_fp=encoder.fingerprint if encoder is not None else None)
    if not cfg.skip_renders:
        rig = scene("single_front") if cfg.single_view else cfg.rig
        ft.renderer = Renderer(rig, faces, res=cfg.res, spp=cfg.spp, sppc=cfg.spp_grad, sppp=cfg.spp_grad_visibility,
                               groups=model.vertex_groups, threads=cfg.render_threads or None)
        ft.embed = _Embedder(ft.renderer, encoder, cfg.embedding_norm)
        ft.smoother = GradientSmoother(faces, model.n_verts, cfg.grad_smoothing) if cfg.grad_smoothing > 0 else None
    ft.id_term = _IdentityTerm(faces, model, cfg, ms) if cfg.w_id > 0 else None
    ft.transfer = (L.TransferLoss(ms, mt, faces, cfg.transfer_loss, cfg.transfer_mu, cfg.transfer_anchor)
                   if cfg.w_transfer > 0 and linear is None else None)
    if ft.embed is not None:
        with torch.no_grad():
            e_fixed = ft.embed(torch.stack([ms, mt]), seed=cfg.seed, jitter_seed=None)
        ft.e_s, ft.e_t = e_fixed[0:1], e_fixed[1:2]

    if ck is not None:
        with checkpoint_content(run.checkpoint_path, RESUME_HINT):
            dt.load_state_dict(ck["state_dict"])
            ft.opt.load_state_dict(ck["resume"]["optimizer"])
            set_rng_state(ck["resume"]["rng"])
            ft.step0 = int(ck["step"])
        run.keep_log(lambda r: r["step"] < ft.step0)  # drop log lines written after the checkpoint
    else:
        run.clear_log()
    write_resolved(cfg, out, seeds={"seed": cfg.seed},
                   extra={"ds": str(ds_path) if ds_path else "<in memory>", "encoder": ft.enc_name,
                          "encoder_weights": ft.enc_fp, "style": ex.name, "renderer": repr(ft.renderer),
                          "ref_fit_mse": ref_mse})
    # held-out identities for the contact sheets (fixed, not trained on)
    ft.sheet_ids = model.sample_identity(3, seed=10_000 + cfg.seed, sigma=cfg.identity_sigma)
    run.start(cfg.iterations, ft.step0, open_log=False)
    ft.t0 = time.perf_counter()
    dt.train()
    return ft


def step(ft: FinetuneRun, step: int, callback=None) -> dict[str, float]:
    """Iteration ``step`` of a fine-tune: sample faces, render and embed, the loss terms, one
    Adam step on D_T; log the row; checkpoint and contact sheet when due. ``callback(step,
    terms)`` runs after the log row, before the checkpoint. Returns the loss terms (floats)."""
    cfg, ds, dt, model, points = ft.cfg, ft.ds, ft.dt, ft.model, ft.points
    ts = time.perf_counter()
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
    ident = torch.randn(cfg.batch_size, model.n_identity, generator=g) * cfg.identity_sigma
    expr = model.sample_expression(cfg.batch_size, seed=int(torch.randint(0, 2**31 - 1, (1,), generator=g)),
                                   p_active=cfg.expression_p_active)
    jit = (cfg.seed * 7919 + step) if cfg.jitter else None
    # Why a fixed seed: at 64 px / 4 spp the Monte Carlo noise between two seeds of the same
    # mesh is comparable to the style signal in embedding space; with one seed it is shared
    # by all renders of a step (and by the once-embedded M_S, M_T) and cancels in the
    # differences that L_CLIP / L_in / L_across take.
    rseed = cfg.seed if cfg.fixed_seed else cfg.seed * 100_003 + step
    with torch.no_grad():
        z_samp = ds.latent(ident, expr)
        ms_samp = ds.deform_points(points, z_samp)
    mt_star = dt.deform_points(points, ft.z_ref)          # (1, V, 3)
    # (geometric-only runs skip D_T(z_samp) when no term reads it; the default computes it)
    need_samp = ft.embed is not None or ft.transfer is not None or cfg.style_loss == "direct"
    mt_samp = dt.deform_points(points, z_samp) if need_samp else None  # (B, V, 3)
    terms = {"vert": L.l_vert(mt_star, ft.mt)}
    if ft.embed is not None:
        to_render = torch.cat([mt_star, mt_samp])
        if ft.smoother is not None:
            to_render = ft.smoother(to_render)
        emb = ft.embed(to_render, seed=rseed, jitter_seed=jit)
        e_star, e_t_samp = emb[:1], emb[1:]
        with torch.no_grad():
            e_s_samp = ft.embed(ms_samp, seed=rseed, jitter_seed=jit)
            if cfg.jitter:
                ef = ft.embed(torch.stack([ft.ms, ft.mt]), seed=rseed, jitter_seed=jit)
                ft.e_s, ft.e_t = ef[0:1], ef[1:2]
        terms["clip"] = L.l_clip(e_star, ft.e_t)
        terms["in"] = L.l_in(e_s_samp, ft.e_s, e_t_samp, ft.e_t, cfg.embedding_loss)
        terms["across"] = L.l_across(ft.e_t, ft.e_s, e_t_samp, e_s_samp, cfg.embedding_loss)
        if ft.id_term is not None:
            terms["id"] = ft.id_term(ms_samp, to_render[1:], rseed)
    if ft.transfer is not None:
        terms["transfer"] = ft.transfer(mt_samp, ms_samp)
    if ft.linear is not None:
        terms["transfer"] = ft.linear(dt.deform)
    if cfg.style_loss != "none":
        z_sty = L.style_latent(z_samp, ft.z_ref, ds.config.z_shape, cfg.style_loss)
        v_sty = mt_samp if cfg.style_loss == "direct" else dt.deform_points(points, z_sty)
        terms["style"] = L.l_style(v_sty, ft.mt, ft.faces)
    loss = L.total(terms, cfg.weights)
    ft.opt.zero_grad(set_to_none=True)
    loss.backward()
    ft.opt.step()
    if ft.linear is not None:
        ft.linear.write(dt.deform)
    ft.t_iter.append(time.perf_counter() - ts)
    ft.terms = {k: float(v.detach()) for k, v in terms.items()}
    ft.run.log({"step": step, "total": float(loss.detach()), **ft.terms, "s_per_it": ft.t_iter[-1],
                "wall": time.perf_counter() - ft.t0})
    ft.run.tick(**{k: f"{v:.3g}" for k, v in {"tot": float(loss.detach()), **ft.terms}.items()})
    if callback is not None:
        callback(step, ft.terms)
    done = step + 1
    problem = check_divergence(ft, step)
    if cfg.ckpt_every > 0 and (done % cfg.ckpt_every == 0 or done == cfg.iterations):
        ft.run.save(dt, done, {"style": ft.exemplar.name}, {"optimizer": ft.opt.state_dict(), "rng": rng_state()})
        plot_losses(ft.run.log_path, ft.run.out / "losses.png")
    if problem is not None and not cfg.force:
        ft.run.save(dt, done, {"style": ft.exemplar.name}, {"optimizer": ft.opt.state_dict(), "rng": rng_state()})
        plot_losses(ft.run.log_path, ft.run.out / "losses.png")
        raise FinetuneDiverged(f"fine-tune of {ft.exemplar.name} stopped at iteration {done}: {problem}; D_T is "
                               f"being wrecked (lower lr, or use the shipped recipe configs/finetune.toml); the "
                               f"checkpoint is kept: --resume --force goes on anyway")
    if problem is not None and not ft.warned:
        import warnings

        ft.warned = True
        warnings.warn(f"fine-tune of {ft.exemplar.name}, iteration {done}: {problem} (force = true: going on)",
                      RuntimeWarning, stacklevel=2)
    if cfg.sheet_every > 0 and done % cfg.sheet_every == 0 and done < cfg.iterations:
        _sheet(ft.run.out / f"sheet_{done:05d}.png", ft, dt)
    return ft.terms


def check_divergence(ft: FinetuneRun, step: int) -> str | None:
    """Why this fine-tune is wrecking D_T, or None: after ``guard_warmup`` iterations, L_vert
    above ``guard_rise`` times its first value, or D_T(z_ref) farther from M_T (RMSE) than D_S(z_ref)
    is, i.e. the exemplar is reproduced worse than before fine-tuning. Uses the step's own
    L_vert (an MSE of D_T(z_ref) - M_T), so it costs nothing."""
    cfg, v = ft.cfg, ft.terms.get("vert")
    if v is None:
        return None
    if ft.vert_first is None:
        ft.vert_first = v
    if step + 1 - ft.step0 <= cfg.guard_warmup:
        return None
    if not np.isfinite(v):
        return f"L_vert is {v}"
    if ft.vert_first > 0 and v > cfg.guard_rise * ft.vert_first:
        return f"L_vert rose {v / ft.vert_first:.0f}x ({ft.vert_first:.3g} -> {v:.3g})"
    if np.sqrt(v) > ft.ds_rmse:
        return f"D_T(z_ref) is {np.sqrt(v):.4f} from M_T (RMSE), farther than D_S(z_ref)'s {ft.ds_rmse:.4f}"
    return None


def finish(ft: FinetuneRun) -> dict[str, Any]:
    """End a fine-tune: ``D_T.pt`` (weights + style meta), ``losses.png``, the last contact sheet,
    ``metrics.json``; returns the metrics."""
    cfg, ds, dt, ex, out = ft.cfg, ft.ds, ft.dt, ft.exemplar, ft.run.out
    ft.run.close()
    dt.eval()
    with torch.no_grad():
        mt_star = dt.deform_points(ft.points, ft.z_ref)[0]
    style_meta = {"style": ex.name, "exemplar": str(ex.path) if ex.path else None, "region": ex.region,
                  "identity_ref": ft.ident_ref[0].tolist(), "expression_ref": ft.expr_ref[0].tolist(),
                  "ds": str(ft.ds_path) if ft.ds_path else None, "encoder": ft.enc_name,
                  "encoder_weights": ft.enc_fp, "iterations": cfg.iterations,
                  "config": to_dict(cfg)}
    ft.run.save(dt, cfg.iterations, style_meta, None, "D_T.pt")
    if cfg.iterations > 0 or not (out / "losses.png").exists():
        if ft.run.log_path.is_file():
            plot_losses(ft.run.log_path, out / "losses.png")
    _sheet(out / f"sheet_{cfg.iterations:05d}.png", ft, dt)
    t_iter = ft.t_iter
    metrics = {"style": ex.name, "iterations": cfg.iterations, "resumed_from": ft.step0,
               "wall_s": time.perf_counter() - ft.t0,
               "s_per_iteration": float(np.mean(t_iter)) if t_iter else None,
               "s_per_iteration_median": float(np.median(t_iter)) if t_iter else None,
               "last": ft.terms, "ref_fit_mse": ft.ref_mse,
               "ds_ref_rmse_ms": float((ft.ds_ref - ft.ms).pow(2).mean().sqrt()),   # D_S(z_ref) vs M_S: D_S's own error
               "vert_rmse_ds": ft.ds_rmse,                                          # before fine-tuning, vs M_T
               "vert_rmse_dt": float((mt_star - ft.mt).pow(2).mean().sqrt()),      # after, vs M_T
               "renderer": repr(ft.renderer), "encoder": ft.enc_name, "encoder_weights": ft.enc_fp}
    if ft.id_term is not None:
        metrics["id_alignment_fallbacks"] = ft.id_term.fallbacks
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1))
    return metrics


def finetune(cfg: FinetuneConfig, out: str | Path, *, resume: bool = False, ds=None, encoder=None, model=None,
             exemplar=None, callback=None) -> dict[str, Any]:
    """Fine-tune D_T for ``cfg.style``; write the outputs listed in the module docstring.

    :func:`setup`, then :func:`step` for every iteration left, then :func:`finish`.
    ``ds``, ``encoder``, ``model`` (``FaceModel``), ``exemplar``
    (:class:`mi_lego.lego.exemplars.Exemplar`) may be passed in (tests, benchmarks); otherwise
    they are built from ``cfg``. ``callback(step, terms)`` is called after every iteration.
    Returns the metrics dict.
    """
    ft = setup(cfg, out, resume=resume, ds=ds, encoder=encoder, model=model, exemplar=exemplar)
    try:
        for i in range(ft.step0, cfg.iterations):
            step(ft, i, callback)
    finally:
        ft.run.close()
    return finish(ft)


def _latent_samples(ds, model, cfg: FinetuneConfig) -> torch.Tensor:
    """``cfg.transfer_samples`` latents of the fine-tune's sampler (identity ~ N(0, sigma^2), sparse
    expressions), from their own generator (the training draws are unchanged): float32 (N, Z)."""
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + 977)
    out = []
    with torch.no_grad():
        for i in range(0, cfg.transfer_samples, 1000):
            n = min(1000, cfg.transfer_samples - i)
            ident = torch.randn(n, model.n_identity, generator=g) * cfg.identity_sigma
            expr = model.sample_expression(n, seed=int(torch.randint(0, 2**31 - 1, (1,), generator=g)),
                                           p_active=cfg.expression_p_active)
            out.append(ds.latent(ident, expr))
    return torch.cat(out)


def _sheet(path, ft: FinetuneRun, dt) -> None:
    """Rows: exemplar (M_S, M_T, D_T(z_ref)); held-out identities by D_S and by D_T."""
    ds, points, ids = ft.ds, ft.points, ft.sheet_ids
    zero = torch.zeros(ids.shape[0], ds.config.n_expression)
    with torch.no_grad():
        z = ds.latent(ids, zero)
        a, b = ds.deform_points(points, z), dt.deform_points(points, z)
        star = dt.deform_points(points, ft.z_ref)
    contact_sheet(Path(path), [("M_S M_T D_T(ref)", torch.cat([ft.ms[None], ft.mt[None], star])),
                               ("D_S(held-out)", a), ("D_T(held-out)", b)], ft.faces, res=ft.cfg.sheet_res)
