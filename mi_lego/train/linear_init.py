"""Linear-basis initialisation of D_S: start SGD from the face model's own structure.

The face model is linear in its coefficients, ``offset(x, c) = sum_k c_k B_k(x)`` with
``B_k(x)`` the k-th morph target at template point ``x``. D_S with ``film_out`` conditioning
contains that form as a special case: with FiLM switched off (gamma = beta = 0) the SIREN
trunk gives point features ``h(x)`` (W of them) and the output hypernetwork, linear in
``z``, gives ``offset = W_out(z) h(x) + b_out(z)``; if the mapping networks pass the
coefficients through (``z = [c_id, 0; c_exp, 0]``), D_S is exactly ``sum_k c_k (P_k h(x) +
q_k)``. So the initialisation is:

1. mapping networks set to the identity on the first ``n`` latent entries
   (:func:`set_pass_through`; the other units keep their random init, wired so they
   contribute nothing yet);
2. the trunk fitted so that the span of ``h`` holds the morph targets, weighted by the
   training distribution's coefficient RMS: variable projection, i.e. per step the
   least-squares head on a batch of area-uniform surface points (SIMS) and an Adam step on
   the trunk through that solve;
3. the head ``P, q`` solved in closed form on all vertices plus surface points and written
   into the output hypernetwork (FiLM's last layer zero: gamma = beta = 0).

Measured (docs/deformation_net.md): a random SIREN trunk alone gives 0.40% held-out error
with the closed-form head; the rank-128 SVD of the vertex basis bounds width 128 at 0.09%.
The usual SIMS pretraining then continues from this network (FiLM learns what is left).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..config import ConfigError
from ..errors import RESUME_HINT, checkpoint_content
from ..mesh import interpolate_barycentric, sample_surface
from .sampling import sample_coefficients

INIT_TAG = 0x11EA  # keeps the init's seeds apart from training's SeedSequence([seed, step])
#: offset carried by one-sided pass-through ReLU units: exact for coefficients above -PASS_OFFSET
#: (used where a mapping network is too narrow for the two-sided form; ICT: M_exp).
PASS_OFFSET = 2.0
#: offset of the two-sided pass-through: exact for |coefficient| < TWO_SIDED_OFFSET (identities
#: are N(0, 1): P(|c| > 6) ~ 2e-9), slope 1/2 beyond.
TWO_SIDED_OFFSET = 6.0


def _seed(seed: int, step: int) -> int:
    return int(np.random.SeedSequence([int(seed), INIT_TAG, int(step)]).generate_state(1)[0]) & 0x7FFFFFFF


def coefficient_rms(face, seed: int, n: int = 4096, **sampling) -> torch.Tensor:
    """RMS of each coefficient under the training distribution: float32 (n_id + n_exp,).

    ``sampling``: keyword arguments of :func:`~mi_lego.train.sampling.sample_coefficients`.
    """
    ident, expr = sample_coefficients(face, n, seed, (1 << 40) + INIT_TAG, **sampling)  # never a training step
    return torch.cat([ident, expr], 1).pow(2).mean(0).sqrt().clamp_min(1e-3)


def morph_basis(face) -> torch.Tensor:
    """The face model's morph targets per vertex: float32 (V, n_id + n_exp, 3), normalised frame."""
    V = face.n_verts
    return torch.cat([face.identity_basis, face.expression_basis]).view(-1, V, 3).permute(1, 0, 2).contiguous()


def set_pass_through(mapping, n: int, offset: float = PASS_OFFSET, two_sided_offset: float = TWO_SIDED_OFFSET
                     ) -> str:
    """Make a :class:`~mi_lego.nets.mapping.MappingNet` output ``z[:n] = coeffs`` exactly.

    If every hidden layer has ``2 n`` units, two blocks carry ``relu(c + K)`` and
    ``relu(K - c)`` (``K = two_sided_offset``) and the output is half their difference:
    exact for ``|c| < K``, slope 1/2 beyond, never a zero gradient (``"two_sided"``).
    Otherwise one block carries ``c + offset`` and the output subtracts it: exact for
    ``c > -offset`` (``"offset"``; for M_exp, whose weights are >= 0). The remaining units keep
    their random init but read only each other (and the input), and the output's first ``n``
    entries ignore them; ``z[n:]`` feeds nothing until trained. Returns the mode used.

    Why the offsets: without one the kink of ``relu`` sits at ``c = 0``, where torch's
    gradient is 0, so an optimisation of the coefficients that starts at the mean face (the
    fits do) would never move. Why small ones: Adam moves every weight by about ``lr`` at
    first, and a weight that reads a unit carrying ``c + K`` moves ``z`` by ``lr * K``.
    """
    linears = [m for m in mapping.net if isinstance(m, torch.nn.Linear)]
    if any(lin.out_features < n for lin in linears):
        raise ConfigError(f"linear_basis init needs every mapping layer at least {n} wide, got "
                          f"{[lin.out_features for lin in linears]}")
    two = all(lin.out_features >= 2 * n for lin in linears[:-1])
    k = 2 * n if two else n  # pass-through units per hidden layer
    eye = torch.eye(n)
    with torch.no_grad():
        for i, lin in enumerate(linears):
            first, last = i == 0, i == len(linears) - 1
            rows = n if last else k
            lin.weight[:rows].zero_()
            lin.bias[:rows] = 0.0
            if not first:  # the random units do not read the pass-through block
                lin.weight[rows:, :k].zero_()
            if first:
                lin.weight[:n, :n] = eye
                if two:
                    lin.weight[n:2 * n, :n] = -eye
                    lin.bias[:2 * n] = two_sided_offset
                else:
                    lin.bias[:n] = offset
            elif last:
                if two:
                    lin.weight[:n, :n] = 0.5 * eye
                    lin.weight[:n, n:2 * n] = -0.5 * eye
                else:
                    lin.weight[:n, :n] = eye
                    lin.bias[:n] = -offset
            else:
                lin.weight[:k, :k] = torch.eye(k)
    return "two_sided" if two else "offset"


def trunk_features(deform, points: torch.Tensor) -> torch.Tensor:
    """SIREN features with FiLM off: ``points float32 (N, 3)`` -> ``h float32 (N, width)``."""
    h = points
    for layer in deform.layers:
        h = torch.sin(deform.omega0 * layer(h))
    return h


FIT_SAMPLING = ("sims", "vertex")


def _vertex_batch(face, target: torch.Tensor, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    idx = torch.randperm(face.n_verts, generator=torch.Generator().manual_seed(seed))[:n]
    return face.neutral[idx], target[idx]


def _surface_batch(face, target: torch.Tensor, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    fidx, bary = sample_surface(face.neutral, face.faces, n, generator=g)
    pts = interpolate_barycentric(face.neutral, face.faces, fidx, bary)[0]
    # the same barycentric point of every morph target: (V, 3K) viewed as K meshes of (V, 3)
    per_target = target.view(target.shape[0], -1, 3).transpose(0, 1)
    y = interpolate_barycentric(per_target, face.faces, fidx, bary)  # (K, n, 3)
    return pts, y.transpose(0, 1).reshape(n, -1)


def _ridge(H: torch.Tensor, Y: torch.Tensor, ridge: float) -> torch.Tensor:
    A = H.T @ H
    A = A + ridge * torch.trace(A) / A.shape[0] * torch.eye(A.shape[0], dtype=A.dtype)
    return torch.linalg.solve(A, H.T @ Y)


def linear_basis_init(net, face, seed: int = 0, steps: int = 2000, lr: float = 1e-4, points: int = 4096,
                      ridge: float = 1e-6, progress: bool = False, coefficient_sampling: dict | None = None,
                      checkpoint: str | Path | None = None, ckpt_every: int = 250, resume: bool = False,
                      meta: dict | None = None, callback: Callable[[int, float], None] | None = None,
                      fit_sampling: str = "sims") -> dict:
    """Initialise ``net`` (a ``film_out`` :class:`~mi_lego.nets.SurfaceDeformationNet`) in place.

    Args:
        net: D_S; its trunk's current weights are the starting point of the fit.
        face: the :class:`~mi_lego.face.FaceModel` it is pretrained on.
        seed: seeds the coefficient RMS estimate and the surface points of every step.
        steps / lr / points: trunk fit (Adam) steps, learning rate, surface points per step.
        ridge: Tikhonov weight of the head solves, relative to ``trace(H^T H) / W``.
        coefficient_sampling: keyword arguments of ``sample_coefficients`` (the RMS weighting).
        checkpoint: written atomically every ``ckpt_every`` fit steps (weights + Adam state +
            ``meta``); with ``resume=True`` the fit continues from it bit-for-bit (the points of a
            step depend only on (seed, step)).
        callback: ``callback(step_done, loss)`` after every fit step (tests inject crashes here).
        fit_sampling: the trunk fit's points: ``"sims"`` (area-uniform surface points) or
            ``"vertex"`` (a random subset of the template's vertices; Table 2's comparison). The
            final head solve uses all vertices + 4 V surface points either way.
    Returns:
        ``{"steps", "wall_s", "fit_rmse_start", "fit_rmse", "pass_through"}`` (RMS residual of
        the weighted basis over the final solve's points, normalised units, before and after the
        trunk fit; the :func:`set_pass_through` mode of each mapping network).
    """
    cfg = net.config
    deform = net.deform
    if fit_sampling not in FIT_SAMPLING:
        raise ConfigError(f"init_sampling must be one of {FIT_SAMPLING}, got {fit_sampling!r}")
    if deform.conditioning != "film_out":
        raise ConfigError("init = 'linear_basis' needs net.conditioning = 'film_out' (the output hypernetwork)")
    if cfg.z_shape < cfg.n_identity or cfg.z_exp < cfg.n_expression:
        raise ConfigError(f"init = 'linear_basis' needs z_shape >= n_identity and z_exp >= n_expression, got "
                          f"{cfg.z_shape} < {cfg.n_identity} or {cfg.z_exp} < {cfg.n_expression}")
    t0 = time.perf_counter()
    n_id, n_exp = cfg.n_identity, cfg.n_expression
    modes = {"shape_map": set_pass_through(net.shape_map, n_id), "exp_map": set_pass_through(net.exp_map, n_exp)}
    rms = coefficient_rms(face, seed, **(coefficient_sampling or {}))
    target = (morph_basis(face) * rms[None, :, None]).reshape(face.n_verts, -1)  # (V, 3K), weighted
    W = deform.width

    def design(h):
        return torch.cat([h, torch.ones(h.shape[0], 1, dtype=h.dtype)], 1)

    # the final solve: every vertex (what vertex-based templates measure) + 4 V surface points,
    # drawn with a step index no fit step uses
    pts_s, y_s = _surface_batch(face, target, 4 * face.n_verts, _seed(seed, 1 << 40))
    solve_pts, solve_y = torch.cat([face.neutral, pts_s]), torch.cat([target, y_s])

    def residual():
        with torch.no_grad():
            H = design(trunk_features(deform, solve_pts)).double()
            sol = _ridge(H, solve_y.double(), ridge)
            return sol, float(((H @ sol - solve_y.double()) ** 2).mean().sqrt())

    params = list(deform.layers.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    start, wall0 = 0, 0.0
    if resume:
        from ..nets import read_checkpoint

        ck = read_checkpoint(checkpoint, RESUME_HINT, resume=True)
        with checkpoint_content(checkpoint, RESUME_HINT):
            net.load_state_dict(ck["state_dict"])
            opt.load_state_dict(ck["resume"]["optimizer"])
            start, wall0, rmse0 = int(ck["step"]), float(ck["meta"]["wall_s"]), float(ck["meta"]["fit_rmse_start"])
        t0 = time.perf_counter()
    else:
        _, rmse0 = residual()

    def save(done: int) -> None:
        from ..nets import save_checkpoint

        save_checkpoint(checkpoint, net, step=done, resume={"optimizer": opt.state_dict()},
                        meta={**(meta or {}), "stage": "linear_basis_init", "fit_rmse_start": rmse0,
                              "wall_s": wall0 + time.perf_counter() - t0})

    from tqdm import tqdm

    for step in tqdm(range(start, steps), initial=start, total=steps, disable=not progress,
                     desc="linear-basis init", dynamic_ncols=True):
        batch = _surface_batch if fit_sampling == "sims" else _vertex_batch
        x, y = batch(face, target, points, _seed(seed, step))
        H = design(trunk_features(deform, x))
        loss = ((H @ _ridge(H, y, ridge) - y) ** 2).mean()
        for g in opt.param_groups:  # cosine to 5% of lr
            g["lr"] = float(lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * step / max(1, steps)))))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if checkpoint is not None and ((step + 1) % ckpt_every == 0 or step + 1 == steps):
            save(step + 1)
        if callback is not None:
            callback(step + 1, float(loss.detach()))
    sol, rmse = residual()
    head = (sol.float() / rms.repeat_interleave(3)[None]).view(W + 1, n_id + n_exp, 3)  # unweighted
    with torch.no_grad():
        hyper = deform.out_hyper
        hyper.weight.zero_()
        hyper.bias.zero_()
        deform.out.weight.zero_()
        deform.out.bias.zero_()
        zcols = torch.cat([torch.arange(n_id), cfg.z_shape + torch.arange(n_exp)])
        # hw[:, c * W + j] multiplies h_j for coordinate c; hw[:, 3 W + c] is the bias.
        hyper.weight[:3 * W, zcols] = head[:W].permute(2, 0, 1).reshape(3 * W, -1)
        hyper.weight[3 * W:, zcols] = head[W].permute(1, 0)
        last = deform.film[-1] if isinstance(deform.film, torch.nn.Sequential) else deform.film
        last.weight.zero_()
        last.bias.zero_()
    return {"steps": steps, "wall_s": wall0 + time.perf_counter() - t0, "fit_rmse_start": rmse0, "fit_rmse": rmse,
            "pass_through": modes}
