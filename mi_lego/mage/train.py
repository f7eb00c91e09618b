"""Self-supervised MAGE training (``mi-lego train-mage``).

Each training sample (deterministic in ``(seed, index)``):

1. random coefficients ``(identity, expression)``
   (:func:`mi_lego.train.sampling.sample_coefficients`);
2. a randomly resampled template of the neutral face, one of :data:`TRAIN_KINDS`:
   ``original``, ``loop1`` (Loop subdivision), ``simplify`` (vertex ratio U(0.08, 0.5)),
   ``mask`` (face-only crop, depth U(0.35, 0.7)), ``points`` (U(2k, 8k) surface points) and
   ``remesh`` (simplify to U(0.1, 0.35), then Loop-subdivide: a cheap near-isotropic remesh);
3. the training surface in that topology, by ``target``:
   - ``"latent"`` (the paper): ``z = [M_shape(identity); M_exp(expression)]`` through the
     frozen D_S, surface ``D_S(template points, z)``, regression target ``z``;
   - ``"coefficients"``: the face model posed with the coefficients, carried to the
     resampled topology (Loop subdivision of the posed mesh, or the neutral-surface
     barycentric coordinates of the template's vertices), regression target the
     coefficients; D_S's mapping networks are attached at the end so the model outputs
     ``[z_s; z_e]``. Needs no D_S while training; adds a vertex loss
     ``geom_weight * mean |face(c_hat) - face(c)|^2``, i.e. the reconstruction itself.
4. a random similarity (rotation up to ``augment_rotation_deg``, a random unit, an offset),
   so the encoder trains on the alignment's real residuals; then MAGE's input pipeline.

Loss: ``coef_weight`` * MSE of the standardised prediction (``(y - mean) / std`` over
``n_stats`` training draws: balances the dimensions) + the vertex loss above. Eigensolves
dominate a sample's cost, so samples live in a pool of ``pool_size`` refreshed by
``refresh_per_step`` new samples per step; at step ``s`` the pool holds samples
``[s r, s r + pool_size)``, so ``--resume`` rebuilds it exactly.

Outputs in ``out_dir`` (the run scaffold :class:`mi_lego.train.run.TrainingRun`):
``config.resolved.toml``, ``ckpt_last.pt`` (weights + optimiser + RNG, atomic, every
``ckpt_every`` steps), ``model.pt`` (weights + config), ``log.jsonl``, ``metrics.json``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..config import PATH, ConfigError, to_dict, write_resolved
from ..errors import RESUME_HINT, checkpoint_content
from ..io import atomic_write_text
from .model import MAGE, MageConfig

TRAIN_KINDS = ("original", "loop1", "simplify", "mask", "points", "remesh")
SAMPLE_TAG = 0x3A6E  # keeps MAGE's sample seeds apart from D_S's training seeds
VAL_TAG = 0x7A11
READOUT_TAG = 0x7EAD


@dataclass
class TrainMageConfig:
    """MAGE training (``configs/mage.toml``)."""

    base: str = field(default="", metadata=PATH)  # D_S checkpoint (frozen); required for target = "latent"
    region: str = "head"             # face-model region of D_S's template
    target: str = "coefficients"     # "latent" (paper) | "coefficients" (see module docstring)
    coef_weight: float = 1.0
    geom_weight: float = 1000.0      # vertex loss weight (target = "coefficients")
    seed: int = 0
    steps: int = 3000
    batch_size: int = 4              # meshes per step (loss averaged)
    lr: float = 1e-3
    lr_final: float = 1e-5           # cosine decay over `steps`
    weight_decay: float = 0.0
    kinds: tuple = TRAIN_KINDS
    identity_sigma: float = 1.0
    expression_p_active: float = 0.15
    strong_fraction: float = 0.25
    augment_rotation_deg: float = 30.0
    augment_units: bool = True       # random unit (frame / cm / mm / m / inch) per sample
    pool_size: int = 64
    refresh_per_step: int = 1
    n_stats: int = 1024              # coefficient draws for the latent statistics
    n_val: int = 12                  # held-out validation samples (spread over the kinds)
    n_readout: int = 800             # samples for the closed-form linear readout (mage.linear_readout)
    readout_holdout: float = 0.2     # their share that picks the ridge weight
    val_every: int = 200
    ckpt_every: int = 100
    log_every: int = 10
    num_threads: int = 1
    progress: bool = True
    mage: MageConfig = field(default_factory=MageConfig)

    def validate(self) -> None:
        if self.target not in ("latent", "coefficients"):
            raise ConfigError(f"target must be 'latent' or 'coefficients', got {self.target!r}")
        if self.target == "latent" and not self.base:
            raise ConfigError("train-mage needs a D_S checkpoint (--base PATH or `base` in the config)")
        bad = set(self.kinds) - set(TRAIN_KINDS)
        if bad or not self.kinds:
            raise ConfigError(f"kinds must be a non-empty subset of {TRAIN_KINDS}, got {list(self.kinds)}")
        if self.steps < 0 or self.batch_size < 1 or self.pool_size < 1 or self.ckpt_every < 1:
            raise ConfigError("steps >= 0, batch_size >= 1, pool_size >= 1 and ckpt_every >= 1 are required")
        if not 0 <= self.refresh_per_step <= self.pool_size:
            raise ConfigError("refresh_per_step must be in [0, pool_size]")


_RESUME_FREE = {"steps", "ckpt_every", "log_every", "num_threads", "progress", "val_every", "n_val"}


def learning_rate(cfg: TrainMageConfig, step: int) -> float:
    """Cosine decay from ``cfg.lr`` (step 0) to ``cfg.lr_final`` (step ``cfg.steps``)."""
    from ..train.run import cosine_lr

    return cosine_lr(cfg.lr, cfg.lr_final, step, cfg.steps)


def load_base(path: str | Path):
    """The frozen D_S from a checkpoint (``mi_lego.nets.load_checkpoint``), requires_grad off."""
    from ..nets import load_checkpoint

    net, meta = load_checkpoint(path)
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval(), meta


# ----------------------------------------------------------------------------- samples


def template_variant(kind: str, neutral: np.ndarray, faces: np.ndarray, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray | None]:
    """A resampled copy of the neutral template: ``points float32 (N, 3)``, ``faces (F', 3) | None``."""
    from ..mesh import loop_subdivide, mask_crop, sample_points, simplify

    if kind == "original":
        return neutral, faces
    if kind == "loop1":
        return loop_subdivide(neutral, faces, 1)
    if kind == "simplify":
        return simplify(neutral, faces, float(rng.uniform(0.08, 0.5)))
    if kind == "mask":
        return mask_crop(neutral, faces, depth=float(rng.uniform(0.35, 0.7)))
    if kind == "points":
        return sample_points(neutral, faces, int(rng.integers(2000, 8001)), int(rng.integers(1 << 30))), None
    if kind == "remesh":
        v, f = simplify(neutral, faces, float(rng.uniform(0.1, 0.35)))
        return loop_subdivide(v, f, 1)
    raise ValueError(f"unknown kind {kind!r}; choose one of {TRAIN_KINDS}")


def random_similarity(rng: np.random.Generator, max_deg: float, units: bool):
    """A random input placement: rotation about a random axis by U(0, max_deg), a unit, an offset."""
    from ..mesh.registration import axis_rotation
    from .align import Similarity, unit_candidates

    R = axis_rotation(rng.normal(size=3), float(rng.uniform(0, max_deg))) if max_deg > 0 else np.eye(3)
    scale = float(rng.choice(list(unit_candidates().values()))) if units else 1.0
    return Similarity(scale, R, rng.normal(size=3) * 0.3 * scale)


_NEUTRAL_MESH: dict = {}


def _neutral_trimesh(neutral: np.ndarray, faces: np.ndarray):
    import trimesh

    key = (neutral.shape, faces.shape, float(neutral.sum()))
    if key not in _NEUTRAL_MESH:
        _NEUTRAL_MESH.clear()
        _NEUTRAL_MESH[key] = trimesh.Trimesh(neutral.astype(np.float64), faces, process=False)
    return _NEUTRAL_MESH[key]


def carry_to_posed(points: np.ndarray, neutral: np.ndarray, faces: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """Points near the neutral surface -> the same barycentric points of ``posed`` (+ residual)."""
    import trimesh

    m = _neutral_trimesh(neutral, faces)
    closest, _, tri = trimesh.proximity.closest_point(m, np.asarray(points, np.float64))
    bary = trimesh.triangles.points_to_barycentric(m.triangles[tri], closest)
    out = np.einsum("nk,nkd->nd", bary, posed[faces[tri]].astype(np.float64))
    return (out + (points - closest)).astype(np.float32)


def posed_variant(kind: str, neutral: np.ndarray, faces: np.ndarray, posed: np.ndarray, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """The posed face ``posed (V, 3)`` in a resampled topology: ``verts (N, 3)``, ``faces | None``."""
    from scipy.spatial import cKDTree

    from ..mesh import interpolate_barycentric, loop_subdivide, mask_crop, sample_surface, simplify

    if kind == "original":
        return posed, faces
    if kind == "loop1":
        return loop_subdivide(posed, faces, 1)
    if kind == "mask":
        mv, mf = mask_crop(neutral, faces, depth=float(rng.uniform(0.35, 0.7)))
        return posed[cKDTree(neutral).query(mv)[1]], mf  # the crop keeps original vertices
    if kind == "points":
        g = torch.Generator().manual_seed(int(rng.integers(1 << 30)))
        fi, bary = sample_surface(torch.from_numpy(neutral), torch.from_numpy(faces), int(rng.integers(2000, 8001)),
                                  generator=g)
        return interpolate_barycentric(torch.from_numpy(posed), torch.from_numpy(faces), fi, bary)[0].numpy(), None
    if kind == "simplify":
        sv, sf = simplify(neutral, faces, float(rng.uniform(0.08, 0.5)))
        return carry_to_posed(sv, neutral, faces, posed), sf
    if kind == "remesh":
        sv, sf = simplify(neutral, faces, float(rng.uniform(0.1, 0.35)))
        return loop_subdivide(carry_to_posed(sv, neutral, faces, posed), sf, 1)
    raise ValueError(f"unknown kind {kind!r}; choose one of {TRAIN_KINDS}")


@dataclass
class Sample:
    """A prepared sample: features (V, 6), torch operators, standardised target, raw coefficients."""

    feats: torch.Tensor
    ops: object
    target: torch.Tensor
    kind: str
    n_verts: int
    identity: torch.Tensor
    expression: torch.Tensor


def _coefficients(index: int, cfg: TrainMageConfig, face, tag: int):
    from ..train.sampling import sample_coefficients

    ss = np.random.SeedSequence([int(cfg.seed), int(tag), int(index)])
    step = int(ss.generate_state(1)[0] & 0x7FFFFFFF)
    ident, expr = sample_coefficients(face, 1, cfg.seed + tag, step, cfg.identity_sigma,
                                      cfg.expression_p_active, cfg.strong_fraction)
    return np.random.default_rng(ss), ident, expr


def _placed_input(index: int, cfg: TrainMageConfig, base, face, mage: MAGE, tag: int, kind: str | None):
    """Steps 1-4 of the module docstring for sample ``index``: ``(prepared input, raw target y,
    kind, identity, expression)``, deterministic in ``(cfg.seed, tag, index)``."""
    rng, ident, expr = _coefficients(index, cfg, face, tag)
    kind = kind or str(rng.choice(list(cfg.kinds)))
    neutral, faces = face.neutral.numpy(), face.faces.numpy()
    with torch.no_grad():
        if cfg.target == "latent":
            tv, tf = template_variant(kind, neutral, faces, rng)
            y = base.latent(ident, expr)[0]
            verts = base.deform_points(torch.as_tensor(tv, dtype=torch.float32), y[None])[0].numpy()
        else:
            verts, tf = posed_variant(kind, neutral, faces, face(ident, expr)[0].numpy(), rng)
            y = torch.cat([ident[0], expr[0]])
    A = random_similarity(rng, cfg.augment_rotation_deg, cfg.augment_units)
    return mage.prepare(A.apply(verts), tf), y, kind, ident, expr


def make_sample(index: int, cfg: TrainMageConfig, base, face, mage: MAGE, tag: int = SAMPLE_TAG,
                kind: str | None = None) -> Sample:
    """Sample ``index`` (deterministic in ``(cfg.seed, tag, index)``); see the module docstring."""
    prep, y, kind, ident, expr = _placed_input(index, cfg, base, face, mage, tag, kind)
    ops = mage.operators(prep, use_cache=False)
    feats = mage.features(prep, ops)
    target = ((y - mage.out_mean) / mage.out_std).detach()
    return Sample(feats, ops.to_torch(), target, kind, len(prep.verts), ident, expr)


@torch.no_grad()
def readout_sample(index: int, cfg: TrainMageConfig, face, mage: MAGE) -> tuple[torch.Tensor, torch.Tensor, str]:
    """Sample ``index`` for the linear readout: ``(readout features, standardised target, kind)``.

    The same data as :func:`make_sample` (coefficients, resampled topology, random
    placement, MAGE's alignment), minus the eigensolve the readout does not need."""
    from .model import input_features
    from .operators import laplacian_and_mass

    prep, y, kind, _, _ = _placed_input(index, cfg, None, face, mage, READOUT_TAG, None)
    mass = laplacian_and_mass(prep.verts, prep.faces)[1]
    feats = torch.from_numpy(input_features(prep.verts, prep.faces, None, mage.aligner))
    return mage.readout_features(feats, torch.from_numpy(mass).float()), (y - mage.out_mean) / mage.out_std, kind


@torch.no_grad()
def fit_linear_readout(mage: MAGE, cfg: TrainMageConfig, face, progress: bool = False) -> dict:
    """Fit ``mage.readout`` (ridge, closed form) on ``cfg.n_readout`` samples; returns a report.

    Why: a linear map from the anchor-pooled signed-distance field to the coefficients is
    most of the answer (face-model surfaces are linear in the coefficients; the alignment
    and the resampling make it only approximately so), and least squares finds it from a few
    hundred samples, where SGD through the networks needed thousands (docs/mage.md). The
    ridge weight is chosen on a held-out share by the mean vertex error of the face model's
    prediction, in % of the bounding-box diagonal; the final fit uses all samples."""
    from tqdm import tqdm

    if mage.readout is None or mage.config.output != "coefficients":
        raise ConfigError("fit_linear_readout needs mage.linear_readout = true and target = 'coefficients'")
    t0 = time.perf_counter()
    rows = [readout_sample(i, cfg, face, mage) for i in tqdm(range(cfg.n_readout), disable=not progress,
                                                            desc="linear readout", dynamic_ncols=True)]
    X = torch.stack([r[0] for r in rows]).double()
    Y = torch.stack([r[1] for r in rows]).double()
    n_ho = max(1, int(round(cfg.readout_holdout * len(rows))))
    n_id = mage.config.n_identity

    def solve(Xa, Ya, lam):
        mu, ymu = Xa.mean(0), Ya.mean(0)
        Xc = Xa - mu
        A = Xc.T @ Xc
        A += lam * float(A.diagonal().mean()) * torch.eye(len(A), dtype=A.dtype)
        W = torch.linalg.solve(A, Xc.T @ (Ya - ymu))
        return W, ymu - mu @ W

    def vertex_err(P, Yt):
        c_hat = (mage.out_mean + mage.out_std * P.float())
        c = (mage.out_mean + mage.out_std * Yt.float())
        d = face(c_hat[:, :n_id], c_hat[:, n_id:]) - face(c[:, :n_id], c[:, n_id:])
        return float(100 * d.norm(dim=-1).mean() / 2.0)

    lams = [1e-4, 1e-3, 1e-2, 1e-1, 1.0]
    scores = {}
    for lam in lams:
        W, b = solve(X[:-n_ho], Y[:-n_ho], lam)
        scores[lam] = vertex_err(X[-n_ho:] @ W + b, Y[-n_ho:])
    best = min(scores, key=scores.get)
    W, b = solve(X, Y, best)
    mage.readout.weight.copy_(W.T.float())
    mage.readout.bias.copy_(b.float())
    return {"n": len(rows), "holdout": n_ho, "lambda": best, "holdout_err_pct": scores,
            "mean_predictor_err_pct": vertex_err(torch.zeros_like(Y[-n_ho:]), Y[-n_ho:]),
            "wall_s": time.perf_counter() - t0}


@torch.no_grad()
def output_stats(base, face, cfg: TrainMageConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of the regression target over ``cfg.n_stats`` training coefficient draws."""
    from ..train.sampling import sample_coefficients

    ident, expr = sample_coefficients(face, cfg.n_stats, cfg.seed + SAMPLE_TAG, 0x5EED, cfg.identity_sigma,
                                      cfg.expression_p_active, cfg.strong_fraction)
    y = base.latent(ident, expr) if cfg.target == "latent" else torch.cat([ident, expr], 1)
    return y.mean(0), y.std(0)


def sample_loss(mage: MAGE, batch: list[Sample], face=None, cfg: TrainMageConfig | None = None) -> torch.Tensor:
    """Mean over samples of ``coef_weight * MSE(standardised)`` (+ the vertex loss, coefficients)."""
    cw = 1.0 if cfg is None else cfg.coef_weight
    gw = 0.0 if cfg is None or cfg.target != "coefficients" or face is None else cfg.geom_weight
    out = []
    for s in batch:
        pred = mage.forward_normalized(s.feats, s.ops)
        loss = cw * torch.mean((pred - s.target) ** 2)
        if gw > 0:
            c = mage.out_mean + mage.out_std * pred
            n = mage.config.n_identity
            with torch.no_grad():
                true = face(s.identity, s.expression)
            loss = loss + gw * torch.mean((face(c[None, :n], c[None, n:]) - true) ** 2)
        out.append(loss)
    return torch.stack(out).mean()


@torch.no_grad()
def validate(mage: MAGE, val: list[Sample], face=None) -> dict:
    """Per kind and overall: standardised MSE (``mse``) and, for a coefficients MAGE with a face
    model, the mean vertex error of ``face(c_hat)`` in % of the bbox diagonal (``err_pct``)."""
    was = mage.training
    mage.eval()
    per: dict[str, dict[str, list[float]]] = {}
    for s in val:
        pred = mage.forward_normalized(s.feats, s.ops)
        rec = per.setdefault(s.kind, {"mse": [], "err_pct": []})
        rec["mse"].append(float(torch.mean((pred - s.target) ** 2)))
        if face is not None and mage.config.output == "coefficients":
            c = mage.out_mean + mage.out_std * pred
            n = mage.config.n_identity
            d = face(c[None, :n], c[None, n:]) - face(s.identity, s.expression)
            rec["err_pct"].append(float(100 * d.norm(dim=-1).mean() / 2.0))
    mage.train(was)
    out = {k: {m: float(np.mean(v)) for m, v in r.items() if v} for k, r in per.items()}
    allv = {m: [x for r in per.values() for x in r[m]] for m in ("mse", "err_pct")}
    out["all"] = {m: float(np.mean(v)) for m, v in allv.items() if v}
    return out


def attach_base_to_checkpoint(mage_path: str | Path, base_path: str | Path, out_path: str | Path | None = None
                              ) -> Path:
    """Copy a D_S checkpoint's mapping networks into a ``"coefficients"`` MAGE checkpoint."""
    from ..nets import read_checkpoint, save_checkpoint
    from .model import load_mage

    mage = load_mage(mage_path)
    base, _ = load_base(base_path)
    mage.attach_mapping(base)
    ck = read_checkpoint(mage_path)
    meta = {**ck["meta"], "base": str(base_path)}
    return save_checkpoint(out_path or mage_path, mage, step=ck["step"], meta=meta)


# ----------------------------------------------------------------------------- loop


def run_train_mage(cfg: TrainMageConfig, out_dir: str | Path, resume: bool = False, face=None, base=None,
                   callback: Callable[[int, float], None] | None = None) -> dict:
    """Train MAGE; returns a summary (also written to ``metrics.json``).

    Args:
        cfg: resolved config (``cfg.base`` names the D_S checkpoint unless ``base`` is given).
        out_dir: run folder (created; the scaffold :class:`mi_lego.train.run.TrainingRun`).
        resume: continue from ``out_dir/ckpt_last.pt`` (same trajectory config required).
        face: a :class:`mi_lego.face.FaceModel` of ``cfg.region`` (loaded if None).
        base: a D_S module (tests pass a tiny random one); loaded from ``cfg.base`` if None.
        callback: ``callback(step_done, loss)`` after every step.
    """
    import copy

    from ..face import FaceModel
    from ..nets import rng_state, set_rng_state
    from ..train.run import TrainingRun, check_same_trajectory

    if base is None:
        cfg.validate()
        base = load_base(cfg.base)[0] if cfg.base else None
    else:
        cfg.base = cfg.base or "<in-memory>"
        cfg.validate()
    run = TrainingRun(out_dir, "ckpt_last.pt", "train-mage", cfg.progress)
    out, ckpt_path = run.out, run.checkpoint_path
    ck = run.resume_checkpoint() if resume else None  # fails before the set-up
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    face = face if face is not None else FaceModel(cfg.region)
    if cfg.target == "latent" and base.latent_dim != cfg.mage.latent_dim:
        raise ConfigError(f"MAGE latent size {cfg.mage.z_shape} + {cfg.mage.z_exp} does not match D_S's "
                          f"{base.latent_dim}; set mage.z_shape / mage.z_exp")
    torch.manual_seed(cfg.seed)
    mcfg = copy.deepcopy(cfg.mage)
    mcfg.output, mcfg.has_mapping = ("latent" if cfg.target == "latent" else "coefficients"), False
    mcfg.n_identity, mcfg.n_expression = face.n_identity, face.n_expression
    mage = MAGE(mcfg)
    mage.set_reference(face.neutral.numpy(), face.faces.numpy())
    mage.set_output_stats(*output_stats(base, face, cfg))
    opt = torch.optim.Adam(mage.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, wall_before = 0, 0.0
    if resume:
        with checkpoint_content(ckpt_path, RESUME_HINT):
            check_same_trajectory(ck["meta"]["config"], to_dict(cfg), _RESUME_FREE)
            mage.load_state_dict(ck["state_dict"])
            opt.load_state_dict(ck["resume"]["optimizer"])
            set_rng_state(ck["resume"]["rng"])
            start, wall_before = int(ck["step"]), float(ck["meta"].get("wall_s", 0.0))
        run.keep_log(lambda r: r["step"] <= start)  # steps logged after the checkpoint are redone
    readout_report = None
    if mage.readout is not None and not resume:
        readout_report = fit_linear_readout(mage, cfg, face, progress=cfg.progress)
        atomic_write_text(out / "readout.json", json.dumps(readout_report, indent=2, default=str))
    write_resolved(cfg, out, seeds={"seed": cfg.seed}, extra={"resumed_from_step": start})

    def save(step: int, wall: float, path: str | None = None, with_resume: bool = True, extra: dict | None = None):
        meta = {"config": to_dict(cfg), "wall_s": wall, "kind": "MAGE", "region": cfg.region, "base": str(cfg.base),
                **(extra or {})}
        res = {"optimizer": opt.state_dict(), "rng": rng_state()} if with_resume else None
        run.save(mage, step, meta, res, path, config=mage.to_config())

    if readout_report is not None:  # a run killed before its first checkpoint keeps the fit
        save(start, wall_before)

    t0 = time.perf_counter()
    r, P = cfg.refresh_per_step, cfg.pool_size
    loss, val_metrics = float("nan"), {}
    with run:
        bar = run.start(cfg.steps, start)
        bar.set_description("train-mage (building pool)")
        pool = {i: make_sample(i, cfg, base, face, mage) for i in range(start * r, start * r + P)}
        kinds = list(cfg.kinds)
        val = [make_sample(i, cfg, base, face, mage, tag=VAL_TAG, kind=kinds[i % len(kinds)])
               for i in range(cfg.n_val)]
        bar.set_description("train-mage")
        mage.train()
        for step in range(start, cfg.steps):
            ts = time.perf_counter()
            for i in range(step * r, step * r + r):  # refresh: drop the oldest, add the newest
                pool.pop(i, None)
                pool[i + P] = make_sample(i + P, cfg, base, face, mage)
            keys = sorted(pool)
            g = np.random.default_rng(np.random.SeedSequence([cfg.seed, SAMPLE_TAG, 1 << 20, step]))
            batch = [pool[keys[j]] for j in g.choice(len(keys), min(cfg.batch_size, len(keys)), replace=False)]
            for grp in opt.param_groups:
                grp["lr"] = learning_rate(cfg, step)
            l = sample_loss(mage, batch, face, cfg)
            opt.zero_grad(set_to_none=True)
            l.backward()
            opt.step()
            loss = float(l.detach())
            dt = time.perf_counter() - ts
            done = step + 1
            run.tick(loss=loss, s_per_it=f"{dt:.2f}")
            rec = None
            if done % cfg.log_every == 0 or done == cfg.steps:
                rec = {"step": done, "loss": loss, "lr": learning_rate(cfg, step), "step_s": dt,
                       "wall_s": wall_before + time.perf_counter() - t0}
            if val and (done % cfg.val_every == 0 or done == cfg.steps):
                val_metrics = validate(mage, val, face)
                rec = {**(rec or {"step": done}), "val": val_metrics}
            if rec is not None:
                run.log(rec)
            if done % cfg.ckpt_every == 0 or done == cfg.steps:
                save(done, wall_before + time.perf_counter() - t0)
            if callback is not None:
                callback(done, loss)
    wall = wall_before + time.perf_counter() - t0
    if val and not val_metrics:
        val_metrics = validate(mage, val, face)
    if readout_report is None and (out / "readout.json").is_file():
        readout_report = json.loads((out / "readout.json").read_text())
    summary = {"steps": cfg.steps, "final_loss": loss, "wall_s": wall, "resumed_from_step": start,
               "linear_readout": readout_report,
               "val": val_metrics, "has_mapping": mage.config.has_mapping, "n_params": sum(p.numel() for p in mage.parameters())}
    if cfg.target == "coefficients" and base is not None:
        mage.attach_mapping(base)  # the shipped model then outputs D_S latents
    save(cfg.steps, wall, "model.pt", with_resume=False, extra={"val": val_metrics})
    atomic_write_text(out / "metrics.json", json.dumps(summary, indent=2))
    return summary
