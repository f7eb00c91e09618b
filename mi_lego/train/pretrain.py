"""SIMS pretraining of D_S, self-supervised against the face model.

Each step: sample coefficients (:func:`~mi_lego.train.sampling.sample_coefficients`), pose
the face model, sample query points on the neutral template (SIMS / hybrid / vertex) with
targets at the same barycentric points of the posed faces, and minimise
``loss_weight * MSE`` in the normalised frame.

Outputs in ``out_dir`` (the run scaffold :class:`mi_lego.train.run.TrainingRun`):
``config.resolved.toml`` (config, seed, versions, machine), ``ckpt_last.pt`` (weights +
optimizer + RNG, written atomically every ``ckpt_every`` steps), ``model.pt`` (weights +
config only, at the end), ``log.jsonl`` and ``metrics.json``. Data depend only on (seed, step) and the learning rate only on the step,
so ``resume=True`` continues bit-for-bit (same thread count assumed).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from ..config import ConfigError, to_dict, write_resolved
from ..errors import RESUME_HINT, checkpoint_content
from ..io import atomic_write_text
from ..nets import NetConfig, SurfaceDeformationNet, read_checkpoint, rng_state, set_rng_state
from .run import TrainingRun, check_same_trajectory, cosine_lr, read_jsonl
from .sampling import SAMPLING_MODES, query_points, sample_coefficients


@dataclass
class PretrainConfig:
    """Pretraining of D_S (``configs/pretrain.toml``)."""

    region: str = "head"
    seed: int = 0
    steps: int = 4000
    batch_size: int = 4
    lr: float = 5e-4
    lr_final: float = 2e-5           # cosine decay from lr to lr_final over `steps`
    warmup_steps: int = 0            # linear ramp of the lr over the first steps (after a linear_basis init)
    sampling: str = "sims"           # sims | hybrid | vertex
    points_factor: float = 4.0       # SIMS: surface points per step = points_factor * V
    hybrid_factor: float = 1.1       # hybrid: V vertices + (hybrid_factor - 1) * V surface points
    point_scale: float = 1.0         # < 1: every mode's budget times this (random vertex subsets)
    identity_sigma: float = 1.0
    expression_p_active: float = 0.15
    strong_fraction: float = 0.25    # share of samples with one strong expression (jawOpen, smiles, ...)
    loss_weight: float = 3e3
    data_cycle: int = 0              # > 0: reuse the data of steps 0..data_cycle-1 (overfitting checks)
    ckpt_every: int = 100
    log_every: int = 10
    n_eval: int = 16                 # held-out faces evaluated at the end (0: none)
    num_threads: int = 0             # torch threads (0: leave as is)
    progress: bool = True
    init: str = "zero"               # zero (identity deformation) | linear_basis (see linear_init.py)
    init_steps: int = 2000           # linear_basis: trunk-fit steps
    init_lr: float = 1e-4            # linear_basis: trunk-fit Adam learning rate (cosine to 5%)
    init_points: int = 4096          # linear_basis: points per trunk-fit step
    init_sampling: str = "sims"      # linear_basis: trunk-fit points: sims (area-uniform) | vertex
    net: NetConfig = field(default_factory=NetConfig)

    def validate(self) -> None:
        if self.sampling not in SAMPLING_MODES:
            raise ConfigError(f"sampling must be one of {SAMPLING_MODES}, got {self.sampling!r}")
        if self.init not in INITS:
            raise ConfigError(f"init must be one of {INITS}, got {self.init!r}")
        if self.steps < 0 or self.batch_size < 1 or self.ckpt_every < 1:
            raise ConfigError("steps >= 0, batch_size >= 1 and ckpt_every >= 1 are required")


INITS = ("zero", "linear_basis")

# Fields that may change on --resume without changing the trajectory of the finished steps.
_RESUME_FREE = {"steps", "ckpt_every", "log_every", "n_eval", "num_threads", "progress"}


def learning_rate(cfg: PretrainConfig, step: int) -> float:
    """Cosine decay from ``cfg.lr`` (step 0) to ``cfg.lr_final`` (step ``cfg.steps``).

    With ``warmup_steps > 0`` the first steps are scaled by ``(step + 1) / warmup_steps``: Adam's
    first updates move every weight by about ``lr`` whatever its gradient, which undoes a good
    initialisation (measured: loss 0.013 -> 1.6 in 10 steps at lr 2e-5 after ``linear_basis``).
    """
    return cosine_lr(cfg.lr, cfg.lr_final, step, cfg.steps, cfg.warmup_steps)


def train_step(net, opt, face, cfg: PretrainConfig, step: int) -> float:
    """One optimisation step; returns the loss (float)."""
    data_step = step % cfg.data_cycle if cfg.data_cycle > 0 else step
    ident, expr = sample_coefficients(face, cfg.batch_size, cfg.seed, data_step, cfg.identity_sigma,
                                      cfg.expression_p_active, cfg.strong_fraction)
    with torch.no_grad():
        posed = face(ident, expr)
        pts, tgt = query_points(cfg.sampling, face.neutral, posed, face.faces, cfg.seed, data_step,
                                cfg.points_factor, cfg.hybrid_factor, cfg.point_scale)
    for g in opt.param_groups:
        g["lr"] = learning_rate(cfg, step)
    pred = net(pts, ident, expr)
    loss = cfg.loss_weight * torch.mean((pred - tgt) ** 2)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())


def run_pretrain(cfg: PretrainConfig, out_dir: str | Path, resume: bool = False, face=None,
                 callback: Callable[[int, float], None] | None = None,
                 init_callback: Callable[[int, float], None] | None = None) -> dict:
    """Train D_S; returns a summary dict (also written to ``metrics.json``).

    Args:
        cfg: the resolved config.
        out_dir: run folder (created).
        resume: continue from ``out_dir/ckpt_last.pt`` (must exist, same trajectory config).
        face: a :class:`mi_lego.face.FaceModel` of ``cfg.region`` (loaded if None).
        callback: ``callback(step_done, loss)`` after every step (tests inject crashes here).
        init_callback: the same after every step of the ``linear_basis`` init.
    """
    from ..face import FaceModel

    cfg.validate()
    run = TrainingRun(out_dir, "ckpt_last.pt", "pretrain", cfg.progress)
    out = run.out
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    face = face if face is not None else FaceModel(cfg.region)
    if (face.n_identity, face.n_expression) != (cfg.net.n_identity, cfg.net.n_expression):
        raise ConfigError(f"net sizes ({cfg.net.n_identity}, {cfg.net.n_expression}) do not match the face model "
                          f"({face.n_identity}, {face.n_expression})")
    torch.manual_seed(cfg.seed)
    net = SurfaceDeformationNet(cfg.net)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    start, wall_before = 0, 0.0
    ckpt_path, init_ckpt = run.checkpoint_path, out / "init_ckpt.pt"
    # a run killed during the linear-basis init has no ckpt_last.pt yet: --resume continues the init
    init_resume = resume and not ckpt_path.is_file() and cfg.init == "linear_basis" and init_ckpt.is_file()
    if resume and not init_resume:
        ck = run.resume_checkpoint()
        with checkpoint_content(ckpt_path, RESUME_HINT):
            _check_same_trajectory(ck["meta"]["config"], cfg)
            net.load_state_dict(ck["state_dict"])
            opt.load_state_dict(ck["resume"]["optimizer"])
            set_rng_state(ck["resume"]["rng"])
            start, wall_before = int(ck["step"]), float(ck["meta"].get("wall_s", 0.0))
        run.keep_log(lambda r: r["step"] <= start)  # steps logged after the checkpoint are redone
    if init_resume:
        with checkpoint_content(init_ckpt, RESUME_HINT):
            _check_same_trajectory(read_checkpoint(init_ckpt, RESUME_HINT, resume=True)["meta"]["config"], cfg)
    write_resolved(cfg, out, seeds={"seed": cfg.seed},
                   extra={"resumed_from_step": start, "n_query_points": _n_points(cfg, face)})
    init_stats = None
    if cfg.init == "linear_basis" and (not resume or init_resume):
        from .linear_init import linear_basis_init

        init_stats = linear_basis_init(net, face, seed=cfg.seed, steps=cfg.init_steps, lr=cfg.init_lr,
                                       points=cfg.init_points, progress=cfg.progress,
                                       coefficient_sampling=_coefficient_sampling(cfg), checkpoint=init_ckpt,
                                       ckpt_every=cfg.ckpt_every, resume=init_resume,
                                       meta={"config": to_dict(cfg)}, callback=init_callback,
                                       fit_sampling=cfg.init_sampling)
        wall_before = init_stats["wall_s"]

    def save(step: int, wall: float, path: str | None = None, with_resume: bool = True):
        meta = {"config": to_dict(cfg), "wall_s": wall, "kind": "D_S", "region": cfg.region}
        res = {"optimizer": opt.state_dict(), "rng": rng_state()} if with_resume else None
        run.save(net, step, meta, res, path)

    if init_stats is not None:  # a killed run resumes after the init, not before it
        save(0, wall_before)
        save(0, wall_before, "init.pt", with_resume=False)  # stage 1 alone, for comparisons
        init_ckpt.unlink(missing_ok=True)  # superseded by ckpt_last.pt
        atomic_write_text(out / "init.json", json.dumps(init_stats, indent=2))

    t0 = time.perf_counter()
    loss = None  # no SGD step run (steps = 0, or a resume at the end)
    with run:
        run.start(cfg.steps, start)
        net.train()
        for step in range(start, cfg.steps):
            ts = time.perf_counter()
            loss = train_step(net, opt, face, cfg, step)
            dt = time.perf_counter() - ts
            done = step + 1
            run.tick(loss=loss, s_per_it=f"{dt:.2f}")
            if done % cfg.log_every == 0 or done == cfg.steps:
                run.log({"step": done, "loss": loss, "lr": learning_rate(cfg, step), "step_s": dt,
                         "wall_s": wall_before + time.perf_counter() - t0})
            if done % cfg.ckpt_every == 0 or done == cfg.steps:
                save(done, wall_before + time.perf_counter() - t0)
            if callback is not None:
                callback(done, loss)
    wall = wall_before + time.perf_counter() - t0
    save(cfg.steps, wall, "model.pt", with_resume=False)
    if loss is None:  # a resume of a finished run: keep its last logged loss
        loss = run.last_logged("loss")
    summary = {"steps": cfg.steps, "final_loss": loss, "wall_s": wall, "sampling": cfg.sampling,
               "n_query_points": _n_points(cfg, face), "resumed_from_step": start,
               "n_params": sum(p.numel() for p in net.parameters())}
    if (out / "init.json").is_file():
        summary["init"] = json.loads((out / "init.json").read_text())
    if cfg.n_eval > 0:
        summary["eval"] = evaluate_original(net, face, cfg.n_eval, cfg.seed)
    atomic_write_text(out / "metrics.json", json.dumps(summary, indent=2))
    return summary


def _check_same_trajectory(saved_config: dict, cfg: PretrainConfig) -> None:
    check_same_trajectory(saved_config, to_dict(cfg), _RESUME_FREE, defaults=to_dict(PretrainConfig()))


def _coefficient_sampling(cfg: PretrainConfig) -> dict:
    return {"identity_sigma": cfg.identity_sigma, "p_active": cfg.expression_p_active,
            "strong_fraction": cfg.strong_fraction}


#: The records of ``log.jsonl`` (a torn last line dropped): :func:`mi_lego.train.run.read_jsonl`.
read_log = read_jsonl


def _n_points(cfg: PretrainConfig, face) -> int:
    from .sampling import n_query_points

    return n_query_points(cfg.sampling, face.n_verts, cfg.points_factor, cfg.hybrid_factor, cfg.point_scale)


def evaluate_original(net, face, n: int, seed: int) -> dict:
    """Held-out error on the original template: random and expressive faces (see ``ds_eval``)."""
    from .ds_eval import evaluate, heldout_coefficients, make_template

    net.eval()
    tpl = make_template("original", face.neutral, face.faces)
    return {kind: evaluate(net, face, tpl, *heldout_coefficients(face, n, seed, kind))
            for kind in ("random", "expressive")}
