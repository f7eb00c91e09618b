"""LeGO's fine-tuning losses (paper eq. 3-8).

Symbols: ``M_S``, ``M_T`` the exemplar pair; ``M_T* = D_T(z_ref)``; ``M_S^samp = D_S(z^samp)``,
``M_T^samp = D_T(z^samp)``; ``E(R(.))`` an image embedding of a render, one per view of the
hierarchical rig (levels x views), never averaged over views.

Shapes: embeddings ``float32 (B, n_views, D)`` (a fixed mesh's may be ``(n_views, D)`` or
``(1, n_views, D)`` and broadcasts); meshes ``float32 (B, V, 3)`` or ``(V, 3)``; ``faces int64 (F, 3)``.
Reductions (documented once): embedding losses sum the squared norm over views and average
over the batch; ``l_vert`` is the mean squared coordinate error (MSE, LeGO's weight 80 is for
an MSE); ``l_style`` sums ``1 - cos`` over faces and averages over the batch. Every loss is 0
for identical inputs and differentiable in every argument.

Not in LeGO (project issue 16, ``FinetuneConfig.w_transfer``): :class:`TransferLoss`, the
exemplar's deformation transferred onto sampled faces (``energy``: Sumner & Popovic's
Deformation Transfer energy, dimensionless; ``solve``: MSE to its solved face; ``offset``: MSE to
``D_S(z) + M_T - M_S``), and :class:`LinearTransfer` (``linear``), the offset MSE in exact
expectation over the sampler for a D_S that is linear in ``z``. Measured in
``runs/issue16_notes.md``: only ``linear`` (with a widened D_T) carries the style to new faces.
"""

from __future__ import annotations

import torch

from ..mesh import face_normals

#: LeGO's weights (authors' code): L_total = sum_k WEIGHTS[k] * L_k.
WEIGHTS = {"vert": 80.0, "clip": 0.002, "in": 0.006, "across": 0.006, "style": 0.004}


def _emb(e: torch.Tensor) -> torch.Tensor:
    if e.ndim == 2:
        e = e[None]
    if e.ndim != 3:
        raise ValueError(f"embeddings must have shape (B, n_views, D) or (n_views, D), got {tuple(e.shape)}")
    return e


def _sq_views(d: torch.Tensor) -> torch.Tensor:
    """(B, n_views, D) difference -> scalar: sum over views and D, mean over the batch."""
    return d.pow(2).sum(dim=(1, 2)).mean()


def l_vert(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``L_vert = ||M_T - D_T(z_ref)||^2`` as an MSE.

    Args: ``pred`` float32 (B, V, 3) or (V, 3); ``target`` (V, 3) or (B, V, 3), same V.
    Returns: scalar, normalised units squared.
    """
    if pred.shape[-2:] != target.shape[-2:]:
        raise ValueError(f"l_vert: shapes {tuple(pred.shape)} and {tuple(target.shape)} differ in (V, 3)")
    return (pred - target).pow(2).mean()


def l_clip(e_pred: torch.Tensor, e_target: torch.Tensor) -> torch.Tensor:
    """``L_CLIP = sum_{level, view} ||E(R(M_T)) - E(R(M_T*))||^2``.

    Args: ``e_pred`` (B, n_views, D) embeddings of ``D_T(z_ref)``; ``e_target`` (n_views, D) of M_T.
    """
    return _sq_views(_emb(e_pred) - _emb(e_target))


def _pair(a: torch.Tensor, b: torch.Tensor, kind: str) -> torch.Tensor:
    """Compare two embedding differences (B, n_views, D): ``l2`` = sum over views of the squared
    norm of ``a - b``; ``direction`` = sum over views of ``1 - cos(a, b)`` (StyleGAN-NADA's
    directional loss). Batch mean."""
    if kind == "l2":
        return _sq_views(a - b)
    if kind == "direction":
        a, b = torch.broadcast_tensors(a, b)
        return (1.0 - torch.nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-8)).sum(1).mean()
    raise ValueError(f"embedding loss kind must be 'l2' or 'direction', got {kind!r}")


def l_in(e_s_samp: torch.Tensor, e_s: torch.Tensor, e_t_samp: torch.Tensor, e_t: torch.Tensor,
         kind: str = "l2") -> torch.Tensor:
    """``L_in = sum ||(E(M_S^samp) - E(M_S)) - (E(M_T^samp) - E(M_T))||^2``: within each domain the
    sampled face must differ from the exemplar in the same way.

    Args: ``e_s_samp``, ``e_t_samp`` (B, n_views, D); ``e_s``, ``e_t`` (n_views, D) of M_S, M_T.
    ``kind="l2"`` is the reference formula; note that in that form L_in and L_across are the
    same polynomial (both are ``||e_s_samp - e_s - e_t_samp + e_t||^2``); ``kind="direction"``
    compares the two directions by cosine, and then they differ.
    """
    return _pair(_emb(e_s_samp) - _emb(e_s), _emb(e_t_samp) - _emb(e_t), kind)


def l_across(e_t: torch.Tensor, e_s: torch.Tensor, e_t_samp: torch.Tensor, e_s_samp: torch.Tensor,
             kind: str = "l2") -> torch.Tensor:
    """``L_across = sum ||(E(M_T) - E(M_S)) - (E(M_T^samp) - E(M_S^samp))||^2``: the style direction
    of the exemplar pair, reproduced for the sampled pair.

    Args: ``e_t``, ``e_s`` (n_views, D); ``e_t_samp``, ``e_s_samp`` (B, n_views, D); ``kind`` as in
    :func:`l_in`.
    """
    return _pair(_emb(e_t) - _emb(e_s), _emb(e_t_samp) - _emb(e_s_samp), kind)


def l_style(verts: torch.Tensor, target: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``L_style = sum_faces (1 - cos(n_f(M_T), n_f(verts)))``.

    The caller picks ``verts``: the pseudo pair ``D_T([z_s^samp; z_e^ref])`` (LeGO) or the
    direct variant ``D_T(z^samp)``; see :func:`style_latent`.

    Args: ``verts`` float32 (B, V, 3); ``target`` (V, 3) M_T (same topology); ``faces`` (F, 3).
    Returns: scalar (faces summed, batch averaged), in [0, 2 F].
    """
    n_a = face_normals(verts, faces)
    n_b = face_normals(target, faces)
    return (1.0 - (n_a * n_b).sum(-1)).sum(-1).mean()


def style_latent(z_samp: torch.Tensor, z_ref: torch.Tensor, z_shape: int, variant: str = "pseudo") -> torch.Tensor:
    """The latent whose D_T output L_style compares with M_T.

    ``pseudo``: ``[z_s^samp; z_e^ref]`` (sampled identity, the exemplar's expression: the
    style is enforced without collapsing the expression space); ``direct``: ``z^samp``.
    ``z_samp`` (B, Z), ``z_ref`` (1, Z) -> (B, Z).
    """
    if variant == "direct":
        return z_samp
    if variant != "pseudo":
        raise ValueError(f"style variant must be 'pseudo' or 'direct', got {variant!r}")
    return torch.cat([z_samp[:, :z_shape], z_ref[:, z_shape:].expand(z_samp.shape[0], -1)], dim=1)


def total(terms: dict[str, torch.Tensor], weights: dict[str, float] | None = None) -> torch.Tensor:
    """``L_total = sum_k w_k L_k`` over the terms present (weights default :data:`WEIGHTS`)."""
    w = WEIGHTS if weights is None else weights
    out = None
    for k, v in terms.items():
        t = w[k] * v
        out = t if out is None else out + t
    if out is None:
        raise ValueError("total: no loss terms")
    return out


# -- geometric style transfer over sampled identities (not in LeGO; project issue 16) ---------------
#: ``FinetuneConfig.transfer_loss`` kinds (:class:`TransferLoss`).
TRANSFER_KINDS = ("energy", "solve", "offset", "linear")
#: A vertex with ``|M_T - M_S| <= ANCHOR_TOL`` (normalised units) counts as unmoved by the style.
ANCHOR_TOL = 1e-6


class TransferLoss:
    """``L_transfer``: Deformation Transfer (Sumner & Popovic 2004) of the exemplar's deformation
    ``M_S -> M_T`` onto sampled faces, as a loss on ``D_T(z)`` given ``D_S(z)``.

    Fixed once from the exemplar: ``S_j`` (F, 3, 3), the per-triangle deformation gradients of
    ``M_S -> M_T`` (:func:`mi_lego.mesh.deformation.deformation_gradients`), the offset
    ``o = M_T - M_S`` (V, 3), the unmoved vertices ``U = {v: |o_v| <= ANCHOR_TOL}`` and a squared
    length ``h^2 = mean vertex area / mean diagonal of the Poisson matrix`` of M_S (about the
    squared edge length) that makes ``mu`` and ``anchor`` dimensionless.

    For ``x = D_T(z)``, ``b = D_S(z)`` (both (B, V, 3)), the energy is, per sample,

        E(x; b) = [ sum_j a_j tr(R_j (E_j(b)^T E_j(b))^-1 R_j^T)
                    + sum_v m_v p_v |x_v - b_v - o_v|^2 / h^2 ] / sum_j a_j,
        R_j = E_j(x) - S_j E_j(b),   p_v = mu + anchor [v in U],

    ``E_j(.)`` (3, 2) the two edge vectors of triangle j, ``a_j`` its area and ``m_v`` the
    barycentric vertex areas, both on ``b``. The first sum is exactly S&P's energy
    ``sum_j a_j ||grad_j x - S_j||_F^2`` up to a constant (the in-plane gradient on ``b``'s
    triangles, see :mod:`mi_lego.mesh.deformation`): 0 when every triangle of ``x``
    is ``S_j`` applied to ``b``'s, e.g. ``b = M_S, x = M_T``. The second fixes the
    translation null space: ``mu`` pulls every vertex softly toward the naive offset ``b + o``
    (``mu -> inf``: the offset itself; ``mu = 0.1``: the best measured mix, runs/issue16_notes.md),
    ``anchor`` pulls the unmoved vertices toward ``b`` (``anchor -> inf, mu = 0``: DT with hard
    anchors where the style moves nothing). ``mu + anchor > 0`` is required.

    ``kind`` (what :meth:`__call__` returns, a scalar, batch mean):

    - ``"energy"``: ``E(x; b)`` itself, dimensionless (squared deformation-gradient mismatch,
      area-averaged); torch only, about 10 ms per sample on the head;
    - ``"solve"``: the MSE (normalised units^2, like :func:`l_vert`) between ``x`` and the exact
      minimiser ``x* = argmin E(.; b)``, one sparse solve per sample (scipy, ~0.1-0.2 s on
      11,248 vertices, no gradient through it); 0 when ``x`` is the transferred face;
    - ``"offset"``: the MSE between ``x - b`` and ``o`` (the naive offset as a loss).
    """

    def __init__(self, ms: torch.Tensor, mt: torch.Tensor, faces: torch.Tensor, kind: str = "energy",
                 mu: float = 0.1, anchor: float = 0.0):
        import numpy as np

        from ..mesh.deformation import deformation_gradients, gradient_operator, vertex_mass

        if kind not in ("energy", "solve", "offset"):
            raise ValueError(f"transfer loss kind must be energy, solve or offset (linear: LinearTransfer), got {kind!r}")
        if mu < 0 or anchor < 0 or (kind != "offset" and not mu + anchor > 0):
            raise ValueError(f"transfer loss: mu >= 0 and anchor >= 0 with mu + anchor > 0 are required "
                             f"(got mu={mu}, anchor={anchor}); the energy has a translation null space")
        self.kind, self.mu, self.anchor = kind, float(mu), float(anchor)
        ms_np = ms.detach().cpu().double().numpy()
        mt_np = mt.detach().cpu().double().numpy()
        self.faces_np = faces.detach().cpu().numpy().astype(np.int64)
        self.faces = torch.as_tensor(self.faces_np)
        self.S_np = deformation_gradients(ms_np, self.faces_np, mt_np)               # (F, 3, 3)
        self.S = torch.from_numpy(self.S_np).float()
        self.offset = (mt.detach() - ms.detach()).float().cpu()                        # (V, 3)
        self.unmoved = self.offset.norm(dim=1) <= ANCHOR_TOL                          # (V,)
        G, area = gradient_operator(ms_np, self.faces_np)
        kdiag = np.asarray(G.multiply(G).T @ np.repeat(area, 3)).ravel()
        self.h2 = float(vertex_mass(ms_np, self.faces_np, area).mean() / kdiag.mean())
        self.pull = ((self.mu + self.anchor * self.unmoved.float()) / self.h2)        # (V,) 1 / units^2

    def _edges(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.faces
        a = v[:, f[:, 0]]
        return v[:, f[:, 1]] - a, v[:, f[:, 2]] - a

    def energy(self, x: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """``E(x; b)`` per sample: ``x``, ``base`` float32 (B, V, 3) -> (B,). Gradients flow into ``x`` only."""
        base = base.detach()
        b1, b2 = self._edges(base)
        g11, g12, g22 = (b1 * b1).sum(-1), (b1 * b2).sum(-1), (b2 * b2).sum(-1)        # (B, F)
        det = (g11 * g22 - g12 * g12).clamp_min(1e-30)
        area = 0.5 * det.sqrt()
        S = self.S.to(x)
        x1, x2 = self._edges(x)
        r1 = x1 - torch.einsum("fij,bfj->bfi", S, b1)
        r2 = x2 - torch.einsum("fij,bfj->bfi", S, b2)
        en = (g22 * (r1 * r1).sum(-1) - 2 * g12 * (r1 * r2).sum(-1) + g11 * (r2 * r2).sum(-1)) / det
        mass = torch.zeros(base.shape[:2], dtype=x.dtype, device=x.device)
        mass = mass.index_add(1, self.faces.reshape(-1).to(x.device), (area / 3).repeat_interleave(3, dim=1))
        pull = (mass * self.pull.to(x) * (x - base - self.offset.to(x)).pow(2).sum(-1)).sum(-1)
        return ((area * en).sum(-1) + pull) / area.sum(-1)

    @torch.no_grad()
    def solve(self, base: torch.Tensor) -> torch.Tensor:
        """The transferred faces ``argmin_x E(x; b)``: ``base`` (B, V, 3) -> float32 (B, V, 3).

        One sparse Cholesky-like factorisation per sample of ``K + diag(m p / h^2)``, ``K`` the
        Poisson matrix on ``b`` (:mod:`mi_lego.mesh.deformation`)."""
        import numpy as np
        import scipy.sparse as sp

        from ..mesh.deformation import factor_spd, gradient_operator, vertex_mass

        rhs_grad = self.S_np.transpose(0, 2, 1).reshape(-1, 3)   # row 3j+k, column r: S_j[r, k]
        pull = self.pull.double().numpy()
        off = self.offset.double().numpy()
        out = []
        for b in base.detach().cpu().double().numpy():
            G, area = gradient_operator(b, self.faces_np)
            aw = np.repeat(area, 3)
            w = vertex_mass(b, self.faces_np, area) * pull
            K = (G.T @ sp.diags(aw) @ G + sp.diags(w)).tocsc()
            rhs = G.T @ (aw[:, None] * rhs_grad) + w[:, None] * (b + off)
            out.append(factor_spd(K).solve(rhs))
        return torch.from_numpy(np.stack(out)).to(base.dtype)

    def __call__(self, x: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """``L_transfer``: ``x = D_T(z)``, ``base = D_S(z)`` float32 (B, V, 3) -> scalar (batch mean)."""
        if x.shape != base.shape or x.ndim != 3 or x.shape[1:] != self.offset.shape:
            raise ValueError(f"transfer loss: x {tuple(x.shape)} and base {tuple(base.shape)} must both be "
                             f"(B, {self.offset.shape[0]}, 3)")
        if self.kind == "energy":
            return self.energy(x, base).mean()
        if self.kind == "solve":
            return (x - self.solve(base).to(x)).pow(2).mean()
        return (x - base.detach() - self.offset.to(x)).pow(2).mean()


def _trunk_features(net, points: torch.Tensor) -> torch.Tensor:
    """``[h(x), 1]`` float64 (V, width + 1): the SIREN trunk features of a deformation net with FiLM
    off (``gamma = beta = 0``), the basis its output layers read out."""
    h = net.trunk_features(points)
    return torch.cat([h, torch.ones(len(h), 1, dtype=h.dtype, device=h.device)], 1).double()


class LinearTransfer:
    """``transfer_loss = "linear"``: the offset transfer ``D_T(z) = D_S(z) + (M_T - M_S)`` in exact
    expectation over the sampler, for a D_S that is linear in ``z`` (the shipped linear-basis D_S).

    Such a D_S (``film_out`` with FiLM's last layer zero: the trunk ignores ``z``) is
    ``D_S(x, z) = x + A_0(x) (B_0 + G z)``, ``A_0 = [h(x), 1]`` (V, W + 1) its trunk features,
    ``B_0`` / ``G`` read from ``out`` / ``out_hyper``. D_T keeps FiLM off and trains only the trunk
    ``h'``; its output layer and output hypernetwork are the least-squares read-outs of
    ``c_0 + o`` and of the morph fields ``Phi z = A_0 G z`` on ``A = [h', 1]`` (:meth:`write`). Then
    ``D_T(z) - D_S(z) - o = -P_perp (c_0 + o + Phi z)`` exactly (``P_perp`` the projector off
    ``span A``, ``c_0 = A_0 B_0``, ``o = M_T - M_S``), and the loss

        L = E_z || D_T(z) - D_S(z) - o ||^2 / V = || P_perp Y ||_F^2 / V,
        Y = [ sqrt(style_weight) (c_0 + o + Phi mu),  A_0 U S ]   (V, 3 + W + 1),

    with ``mu`` / ``Sigma`` the mean / covariance of ``z`` over ``z_samples`` and
    ``U S`` the singular factors of ``[G_c Sigma^1/2]_c`` (the covariance-weighted morph fields,
    lossless). Units: normalised units^2 summed over x, y, z, averaged over vertices (an MSE times
    3). Deterministic: no sampled faces, no renders; one (V, W+1) least-squares per call.
    When D_T's trunk still holds all of D_S's features (a widened D_T with the old neurons frozen,
    ``FinetuneConfig.extra_only``), ``P_perp A_0 = 0`` and the loss is just ``||P_perp o||^2 / V``:
    D_T(z) - D_S(z) = P o for every z (identity and expression).
    Raises ``ValueError`` for a D_S that is not of that form.
    """

    def __init__(self, ds, points: torch.Tensor, ms: torch.Tensor, mt: torch.Tensor, z_samples: torch.Tensor,
                 style_weight: float = 1.0):
        net = ds.deform
        film_last = getattr(net, "film", None)
        film_last = film_last[-1] if isinstance(film_last, torch.nn.Sequential) else film_last
        if (net.conditioning != "film_out" or film_last is None or net.out_hyper is None
                or film_last.weight.abs().max() > 0 or film_last.bias.abs().max() > 0):
            raise ValueError("transfer_loss = 'linear' needs a D_S linear in z: conditioning 'film_out' with FiLM "
                             "off (its last layer zero), as `init = \"linear_basis\"` makes it")
        self.points = points.detach().float()
        Wd = net.width
        with torch.no_grad():
            A0 = _trunk_features(net, self.points)                                # (V, W+1)
            hw = net.out_hyper.weight.double()                                    # (3W+3, Z)
            hb = net.out_hyper.bias.double()
            self.G = torch.cat([hw[:3 * Wd].view(3, Wd, -1), hw[3 * Wd:].view(3, 1, -1)], 1)   # (3, W+1, Z)
            B0 = torch.cat([(net.out.weight.double() + hb[:3 * Wd].view(3, Wd)).T,
                            (net.out.bias.double() + hb[3 * Wd:])[None]], 0)   # (W+1, 3)
            z = z_samples.detach().double()
            zt = z[:2]
            pred = self.points.double() + torch.einsum("vk,kc->vc", A0, B0) + torch.einsum("vk,ckz,bz->bvc", A0, self.G, zt)
            err = float((ds.deform_points(self.points, zt.float()).double() - pred).abs().max())
            if not err < 1e-4:
                raise ValueError(f"transfer_loss = 'linear': D_S is not linear in z here (error {err:.2e})")
            mu, cov = z.mean(0), torch.cov(z.T, correction=0)
            L = torch.linalg.cholesky(cov + 1e-10 * cov.diagonal().mean() * torch.eye(len(cov), dtype=cov.dtype))
            U, S, _ = torch.linalg.svd(torch.cat([self.G[c] @ L for c in range(3)], 1), full_matrices=False)
            self.A0, self.B0 = A0, B0
            self.style_field = A0 @ B0 + (mt - ms).detach().double() + torch.einsum("vk,ckz,z->vc", A0, self.G, mu)
            self.Y = torch.cat([float(style_weight) ** 0.5 * self.style_field, A0 @ (U * S)], 1)   # (V, 3+W+1)
            self.c_o = A0 @ B0 + (mt - ms).detach().double()                      # c_0 + o (V, 3)
            self.y2 = float(self.Y.pow(2).sum())

    def __call__(self, net) -> torch.Tensor:
        """``L`` for D_T's deformation net ``net`` (gradients into its trunk): a scalar."""
        A = _trunk_features(net, self.points)
        AtA = A.T @ A
        AtA = AtA + 1e-12 * AtA.diagonal().mean() * torch.eye(len(AtA), dtype=AtA.dtype)
        AtY = A.T @ self.Y
        return ((self.y2 - (AtY * torch.linalg.solve(AtA, AtY)).sum()) / len(A)).float()

    @torch.no_grad()
    def write(self, net) -> None:
        """Set ``net``'s output layer and output hypernetwork to the least-squares read-outs on its
        current trunk (FiLM stays off): ``D_T(z) = D_S(z) + o - P_perp(c_0 + o + Phi z)``."""
        Wd = net.width
        A = _trunk_features(net, self.points)
        AtA = A.T @ A
        AtA = AtA + 1e-12 * AtA.diagonal().mean() * torch.eye(len(AtA), dtype=AtA.dtype)
        sol_c = torch.linalg.solve(AtA, A.T @ self.c_o)                              # (W+1, 3)
        M = torch.linalg.solve(AtA, A.T @ self.A0)                                   # (W+1, W0+1)
        Gn = torch.einsum("kj,cjz->ckz", M, self.G)                                  # (3, W+1, Z)
        net.out.weight.copy_(sol_c[:Wd].T.float())
        net.out.bias.copy_(sol_c[Wd].float())
        net.out_hyper.weight.copy_(torch.cat([Gn[:, :Wd].reshape(3 * Wd, -1), Gn[:, Wd]], 0).float())
        net.out_hyper.bias.zero_()
