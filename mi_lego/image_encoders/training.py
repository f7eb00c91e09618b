"""Training the embedded render encoder on Mitsuba renders rendered on the fly.

Objective, and why: the encoder's embedding of a render regresses the face's *vertex
offsets* from the mean face, expressed in an orthonormal basis (PCA of offsets of
training-distribution faces, 256 components, coordinates divided by sqrt(V)). In that
basis the Euclidean distance between two targets *is* (up to truncation) the RMS vertex
distance between the faces, so regressing it makes embedding distance track geometric
distance -- what the losses (L_in, L_across compare embedding differences) and the SP / IP
scores need. Every view and every light of one face share one target, so the same loss
also teaches view and light invariance; faces with random smooth local exaggerations
(eyes, nose, mouth, jaw, brows; :mod:`mi_lego.face.edits`) move the targets beyond the
face model's span, and each batch pairs faces with and without a small edit (hard pairs).
Coefficient regression was tried first and learned nothing useful: ICT's identity basis
is far from orthonormal, so coefficient distance is not geometric distance.

Three further terms (:func:`encoder_loss`): light consistency on faces re-rendered under a
second light (``light_pairs``, ``light_weight``), view consistency across a face's rig views
(``view_weight``), and an edit-displacement term on the hard pairs (``pair_weight``). The
regression gives every light and view of a face the same target, so it asks for both
invariances only implicitly; measured in ``results/encoder_light_study.md``, the explicit
light term buys light invariance (validation check 3) but, alone, trades away cross-view
identity (check 4); the view term wins that back. The shipped recipe (v3,
``configs/render_encoder.toml``) uses both (30 and 10) and passes checks 2, 3 and 4 at the
cost of some geometric rank fidelity (check 1); the edit-displacement term did not help.

Data depend only on ``(seed, step)``: a resumed run sees exactly the data it would have.
The run folder is a :class:`mi_lego.train.run.TrainingRun`; ``checkpoint.pt`` is a
:mod:`mi_lego.nets.checkpoint` file (network ``RenderEncoderNet``; its
``resume`` entry holds the optimizer, scheduler and offset-basis state as tensors and plain
values), read with ``weights_only=True`` like every checkpoint.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..config import PATH
from ..errors import RESUME_HINT, checkpoint_content, load_torch
from ..io import atomic_path, atomic_write_text
from .embedded import net_from_arch


@dataclass
class EncoderTrainConfig:
    rig: str = field(default="scenes/encoder.xml", metadata=PATH)  # a rig file or a shipped rig's name
    region: str = "head"
    res: int = 128
    spp: int = 4
    faces_per_step: int = 8        # each face rendered in every rig view (5): 40 images a step
    edit_prob: float = 0.5         # share of faces that get random local exaggerations
    hard_pair_share: float = 0.25  # share of a step's faces that are an edited copy of another
    expression_prob: float = 0.5   # share of faces with a random expression
    sigma: float = 1.0             # identity N(0, sigma^2)
    n_basis: int = 256
    basis_faces: int = 1500
    updates_per_step: int = 2      # optimiser updates per rendered batch (rendering is the cost)
    light_pairs: int = 0           # faces of a step rendered again under a second light draw
    light_weight: float = 0.0      # weight of the light-consistency term on those pairs
    pair_weight: float = 0.0       # weight of the hard pairs' difference term (edit displacement)
    pair_noise: str = "independent"  # "shared": hard-pair copies get their originals' sampler seeds
    view_weight: float = 0.0       # weight of the view-consistency term (spread of a face's views)
    init_from: str = field(default="", metadata=PATH)  # warm start from an encoder.pt ("" = random init)
    steps: int = 1500
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 1234
    checkpoint_every: int = 50
    torch_threads: int = 1
    drjit_threads: int = 1
    arch: dict = field(default_factory=lambda: {"dim": 256, "widths": [32, 64, 96, 128, 192, 256], "size": 128})


def n_hard_pairs(share: float, n: int) -> int:
    """How many of ``n`` faces are hard-pair copies (the last ones, copying the first ones)."""
    return int(round(share * n))


def sample_faces(model, n: int, generator: torch.Generator, cfg: EncoderTrainConfig) -> torch.Tensor:
    """Training faces: float32 (n, V, 3) = identity (+ expression) (+ random edits) (+ hard pairs)."""
    from ..face.edits import random_exaggerations

    seeds = torch.randint(0, 2 ** 31 - 1, (3,), generator=generator).tolist()
    ident = model.sample_identity(n, seeds[0], cfg.sigma)
    expr = model.sample_expression(n, seeds[1]) * (torch.rand(n, 1, generator=generator) < cfg.expression_prob)
    with torch.no_grad():
        v = model(ident, expr)
        edit = torch.rand(n, generator=generator) < cfg.edit_prob
        if edit.any():
            v[edit] = random_exaggerations(v[edit], model.landmarks, model.landmark_groups, generator)
        n_pairs = n_hard_pairs(cfg.hard_pair_share, n)
        if n_pairs:  # the last n_pairs faces become small-edit copies of the first ones
            small = random_exaggerations(v[:n_pairs], model.landmarks, model.landmark_groups, generator,
                                         n_edits=1, max_amount=0.3)
            v[n - n_pairs:] = small
    return v


class OffsetBasis(torch.nn.Module):
    """Orthonormal basis of vertex offsets: ``coords(verts (B,V,3)) -> (B, k)``, RMS-distance preserving."""

    def __init__(self, mean: torch.Tensor, basis: torch.Tensor, scale: float):
        super().__init__()
        self.register_buffer("mean", mean)    # (V*3,)
        self.register_buffer("basis", basis)  # (V*3, k), orthonormal columns
        self.scale = float(scale)             # targets are coords / scale (overall unit variance)

    @classmethod
    def fit(cls, verts: torch.Tensor, k: int) -> "OffsetBasis":
        """PCA of ``verts`` (N, V, 3): basis of the first ``k`` principal directions."""
        flat = verts.reshape(len(verts), -1).double()
        mean = flat.mean(0)
        _, _, vh = torch.linalg.svd(flat - mean, full_matrices=False)
        basis = vh[:k].T.contiguous()
        coords = (flat - mean) @ basis / math.sqrt(verts.shape[1])
        return cls(mean.float(), basis.float(), float(coords.std()))

    def coords(self, verts: torch.Tensor) -> torch.Tensor:
        """float32 (B, k): ``||coords_i - coords_j||`` ~ RMS vertex distance (normalised frame)."""
        V = verts.shape[1]
        return (verts.reshape(len(verts), -1) - self.mean) @ self.basis / math.sqrt(V)


def encoder_loss(e: torch.Tensor, t: torch.Tensor, n_views: int, n_faces: int, n_pairs: int,
                 cfg: EncoderTrainConfig) -> torch.Tensor:
    """The training loss for one rendered batch.

    ``e``, ``t``: float32 (M * n_views, k) embeddings and targets, face-major, where the first
    ``n_faces`` faces are the step's faces (the last ``n_pairs`` of them small-edit copies
    of the first ``n_pairs``) and the remaining ``cfg.light_pairs`` re-render the first faces
    under another light. Terms, each in target units (per-component variance 1):

    - regression: mean squared error per component over every image;
    - light consistency (``light_weight``): squared embedding distance between the same face
      and view under two lights, per component. Regression alone leaves light-dependent
      error that is common to no pair of images, and the light-jitter distance is what the
      edit sensitivity is measured against (validation check 3);
    - edit displacement (``pair_weight``): error of the embedding difference between a face
      and its small-edit copy (same view, same light) against the target difference,
      relative to the target difference's size: a small local edit barely moves the plain
      regression loss, so without this term its displacement is learned last;
    - view consistency (``view_weight``): squared distance of each image's embedding from the
      mean over its face's views (same light), per component. Every face is rendered in all
      rig views anyway, so it costs no render; it asks explicitly for the view invariance that
      cross-view retrieval (validation check 4) measures, which the light term alone trades
      away.
    """
    k = t.shape[1]
    loss = (e - t).square().sum(1).mean() / k
    ef = e.reshape(-1, n_views, k)
    if cfg.light_pairs and cfg.light_weight > 0:
        loss = loss + cfg.light_weight * (ef[n_faces:] - ef[:cfg.light_pairs]).square().sum(-1).mean() / k
    if n_pairs and cfg.pair_weight > 0:
        tf = t.reshape(-1, n_views, k)
        de = ef[n_faces - n_pairs:n_faces] - ef[:n_pairs]
        dt = tf[n_faces - n_pairs:n_faces] - tf[:n_pairs]
        loss = loss + cfg.pair_weight * (de - dt).square().sum() / dt.square().sum().clamp_min(1e-12)
    if cfg.view_weight > 0:
        loss = loss + cfg.view_weight * (ef - ef.mean(1, keepdim=True)).square().sum(-1).mean() / k
    return loss


def _step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step))


def train_render_encoder(cfg: EncoderTrainConfig, out: str | Path, resume: bool = False,
                         log=print, max_seconds: float | None = None) -> dict:
    """Train the encoder into ``out`` (``encoder.pt``, ``config.json``, ``checkpoint.pt``, ``log.jsonl``).

    Returns a summary dict (steps, wall time, final loss).
    """
    import drjit as dr

    from ..config import write_resolved
    from ..face import FaceModel
    from ..render import Renderer
    from ..train.run import TrainingRun
    from .colour import linear_to_srgb

    # bad settings fail before the face model and the scene load
    if not 0 <= cfg.light_pairs <= cfg.faces_per_step:
        raise ValueError(f"light_pairs must be in [0, faces_per_step={cfg.faces_per_step}], got {cfg.light_pairs}")
    if cfg.pair_noise not in ("independent", "shared"):
        raise ValueError(f"pair_noise must be 'independent' or 'shared', got {cfg.pair_noise!r}")
    run = TrainingRun(out, "checkpoint.pt", "render encoder")
    out = run.out
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    model = FaceModel(cfg.region)
    renderer = Renderer(cfg.rig, model.faces, res=cfg.res, spp=cfg.spp, groups=model.vertex_groups,
                        threads=cfg.drjit_threads)
    net = net_from_arch(cfg.arch)
    if cfg.init_from:
        state = load_torch(cfg.init_from)
        with checkpoint_content(cfg.init_from):
            net.load_state_dict(state)
    n_pairs = n_hard_pairs(cfg.hard_pair_share, cfg.faces_per_step)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.steps * cfg.updates_per_step,
                                                pct_start=0.05)
    ckpt_path = run.checkpoint_path
    step, elapsed, loss_val = 0, 0.0, float("nan")
    if resume and ckpt_path.is_file():
        ck = _read_resume(ckpt_path)
        with checkpoint_content(ckpt_path, RESUME_HINT):
            net.load_state_dict(ck["state_dict"])
            opt.load_state_dict(ck["resume"]["optimizer"])
            sched.load_state_dict(ck["resume"]["scheduler"])
            b = ck["resume"]["basis"]
            basis = OffsetBasis(b["mean"], b["basis"], b["scale"])
            step, elapsed, loss_val = int(ck["step"]), float(ck["meta"]["elapsed"]), ck["meta"].get("loss")
        if loss_val is None:  # checkpoints older than the ``loss`` entry
            loss_val = run.last_logged("loss", step, float("nan"))
        run.keep_log(lambda r, s=step: r["step"] <= s)  # steps logged after the checkpoint are redone
        log(f"resumed at step {step}")
    else:
        g = _step_generator(cfg.seed, -1)
        basis = OffsetBasis.fit(sample_faces(model, cfg.basis_faces, g, cfg), cfg.n_basis)
    write_resolved(cfg, out, seeds={"seed": cfg.seed})

    def save():
        run.save(net, step, {"elapsed": elapsed, "loss": loss_val},
                 {"optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                  "basis": {"mean": basis.mean, "basis": basis.basis, "scale": basis.scale}},
                 config=cfg.arch, network="RenderEncoderNet")
        with atomic_path(out / "encoder.pt") as tmp:
            torch.save(net.state_dict(), tmp)

    t_start = time.time() - elapsed
    with run:
        run.start(cfg.steps, step, unit="step")
        while step < cfg.steps:
            g = _step_generator(cfg.seed, step)
            verts = sample_faces(model, cfg.faces_per_step, g, cfg)
            with torch.no_grad():
                jit = cfg.seed * 7919 + step
                if cfg.pair_noise == "shared" and n_pairs:
                    # sampler seeds follow the batch index: rendering the edited copies in a call
                    # of their own gives them their originals' seeds (same noise, same light),
                    # so a pair differs by the edit only
                    n0 = cfg.faces_per_step - n_pairs
                    imgs = torch.cat([renderer(verts[:n0], seed=step, jitter_seed=jit),
                                      renderer(verts[n0:], seed=step, jitter_seed=jit)])
                else:
                    imgs = renderer(verts, seed=step, jitter_seed=jit)  # (B, views, H, W, 3)
                if cfg.light_pairs:
                    # the first faces again under another light draw, with the *same* sampler seeds
                    # (seeds depend on the batch index): the pair differs by the light only, not
                    # by Monte Carlo noise, so the term asks for light invariance and nothing else
                    imgs = torch.cat([imgs, renderer(verts[:cfg.light_pairs], seed=step,
                                                     jitter_seed=jit + 7_000_000)])
                    verts = torch.cat([verts, verts[:cfg.light_pairs]])
                x = linear_to_srgb(imgs).flatten(0, 1).permute(0, 3, 1, 2).contiguous()
                t = (basis.coords(verts) / basis.scale).repeat_interleave(imgs.shape[1], dim=0)
            net.train()
            for _ in range(cfg.updates_per_step):
                e = net(x)
                loss = encoder_loss(e, t, renderer.n_views, cfg.faces_per_step, n_pairs, cfg)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
            loss_val = loss.item()
            step += 1
            elapsed = time.time() - t_start
            run.log({"step": step, "loss": loss_val, "lr": sched.get_last_lr()[0], "elapsed": round(elapsed, 1)})
            run.tick(loss=f"{loss_val:.4f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save()
            if max_seconds is not None and elapsed > max_seconds:
                save()
                log(f"stopping at step {step}: time budget {max_seconds} s reached")
                break
            if step % 20 == 0:
                dr.flush_malloc_cache()
    summary = {"steps": step, "wall_seconds": round(elapsed, 1), "final_loss": loss_val,
               "images_seen": step * (cfg.faces_per_step + cfg.light_pairs) * renderer.n_views,
               "params": sum(p.numel() for p in net.parameters())}
    atomic_write_text(out / "config.json", json.dumps({"arch": cfg.arch, "train": _cfg_dict(cfg),
                                                       "summary": summary}, indent=2))
    return summary


def _read_resume(path: Path) -> dict:
    """``checkpoint.pt`` as a checkpoint dict; files of the format before it (keys ``net``, ``opt``,
    ``sched``, ``basis*``: tensors and plain values too, so they load safely) are converted."""
    from ..nets.checkpoint import FORMAT, check_checkpoint

    ck = load_torch(path, RESUME_HINT)
    if isinstance(ck, dict) and "net" in ck and "format" not in ck:
        with checkpoint_content(path, RESUME_HINT):
            ck = {"format": FORMAT, "state_dict": ck["net"], "step": ck["step"],
                  "meta": {"elapsed": ck["elapsed"], "loss": ck.get("loss")},
                  "resume": {"optimizer": ck["opt"], "scheduler": ck["sched"],
                             "basis": {"mean": ck["basis_mean"], "basis": ck["basis"], "scale": ck["basis_scale"]}}}
    return check_checkpoint(ck, path, RESUME_HINT, resume=True)


def _cfg_dict(cfg) -> dict:
    from dataclasses import asdict

    return asdict(cfg)
