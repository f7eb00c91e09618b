"""DiffusionNet operators of a mesh or point cloud, computed once and cached by content hash.

For a surface with ``V`` vertices (or points):

- ``mass``  float32 (V,)   lumped (Voronoi) vertex areas, in squared units of ``verts``;
- ``L``     scipy CSR (V, V) positive semi-definite cotan Laplacian (robust-laplacian's
  intrinsic-Delaunay "tufted" Laplacian, :func:`mi_lego.mesh.laplacian`; for point clouds its
  point-cloud Laplacian);
- ``evals`` float32 (k,), ``evecs`` float32 (V, k): the smallest generalised eigenpairs
  ``L phi = lambda M phi``, M-orthonormal (``evecs.T @ (mass * evecs) = I``);
- ``grad_x``, ``grad_y`` scipy CSR (V, V): per-vertex least-squares gradient in a tangent
  frame (``frames`` float32 (V, 3, 3): basis_x, basis_y, normal per vertex; the normals are
  :func:`mi_lego.mesh.vertex_normals_np`).

Safeguards after nmwsharp/diffusion-net's ``geometry.py``: NaN / Inf input raises
:class:`OperatorError`; a tiny shift ``eps * I`` keeps the shift-invert eigensolve
non-singular and is grown 10x per failed try (up to 4 retries); eigenvalues are clamped
to >= 0; mass gets a floor so isolated vertices do not divide by zero; a non-finite result
raises instead of being cached.

Cache: ``<cache_dir>/<sha1>.npz``, the hash over (verts bytes, faces bytes, k_eig, format
version); ``cache_dir`` defaults to ``$MI_LEGO_OPS_CACHE`` or ``~/.cache/mi-lego/ops``.
Writes are atomic (temp file + rename), so concurrent workers never read a torn file.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..io import atomic_path
from ..mesh import MeshError, knn, laplacian, vertex_normals_np

OPS_VERSION = 1
#: neighbours for point-cloud normals, Laplacians and gradients (the reference's n_neighbors_cloud)
N_NEIGHBORS_CLOUD = 30


class OperatorError(MeshError):
    """The operators cannot be computed (NaN input, degenerate geometry, failed eigensolve)."""


@dataclass
class Operators:
    """Operators of one surface (numpy / scipy, CPU). See the module docstring for shapes."""

    mass: np.ndarray
    L: sp.csr_matrix
    evals: np.ndarray
    evecs: np.ndarray
    grad_x: sp.csr_matrix
    grad_y: sp.csr_matrix
    frames: np.ndarray

    @property
    def n_verts(self) -> int:
        return int(self.mass.shape[0])

    @property
    def k_eig(self) -> int:
        return int(self.evals.shape[0])

    def to_torch(self, device=None) -> "TorchOperators":
        """The operators as torch tensors (sparse COO gradients) for :mod:`diffusion_net`."""
        import torch

        def sparse(m):
            m = m.tocoo()
            idx = torch.from_numpy(np.vstack([m.row, m.col]).astype(np.int64))
            return torch.sparse_coo_tensor(idx, torch.from_numpy(m.data.astype(np.float32)), m.shape,
                                           device=device, check_invariants=False).coalesce()

        t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32)).to(device)  # noqa: E731
        return TorchOperators(mass=t(self.mass), evals=t(self.evals), evecs=t(self.evecs),
                              grad_x=sparse(self.grad_x), grad_y=sparse(self.grad_y))


@dataclass
class TorchOperators:
    """``mass (V,)``, ``evals (k,)``, ``evecs (V, k)`` float32; ``grad_x``, ``grad_y`` sparse (V, V)."""

    mass: "object"
    evals: "object"
    evecs: "object"
    grad_x: "object"
    grad_y: "object"


# ----------------------------------------------------------------------------- inputs


def _check_input(verts, faces) -> tuple[np.ndarray, np.ndarray | None]:
    v = np.asarray(verts, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        raise OperatorError(f"verts must have shape (V >= 4, 3), got {v.shape}")
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(1).sum())
        raise OperatorError(f"verts contain NaN/Inf ({bad} of {len(v)} vertices); cannot build operators")
    if faces is None:
        return v, None
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise OperatorError(f"faces must have shape (F >= 1, 3), got {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise OperatorError(f"faces index vertices outside [0, {len(v)})")
    return v, f


def content_hash(verts, faces, k_eig: int) -> str:
    """SHA-1 over the float32 vertices, int64 faces (or none), ``k_eig`` and the format version."""
    h = hashlib.sha1()
    h.update(f"mi-lego-ops-v{OPS_VERSION}-k{int(k_eig)}".encode())
    h.update(np.ascontiguousarray(verts, np.float32).tobytes())
    h.update(b"pc" if faces is None else np.ascontiguousarray(faces, np.int64).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- Laplacian


def laplacian_and_mass(verts, faces=None, mollify_factor: float = 1e-5) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotan Laplacian and lumped mass: ``L`` CSR (V, V) PSD, ``mass`` float64 (V,).

    :func:`mi_lego.mesh.laplacian` of kind ``"robust"`` (robust-laplacian; ``faces=None``: its
    point-cloud Laplacian over ``N_NEIGHBORS_CLOUD`` neighbours), checked for non-finite
    entries, with a floor on the mass so isolated vertices do not divide by zero.
    """
    v, f = _check_input(verts, faces)
    L, mass = laplacian(v, f, "robust", mollify_factor=mollify_factor, n_neighbors=N_NEIGHBORS_CLOUD)
    if not (np.isfinite(L.data).all() and np.isfinite(mass).all()):
        raise OperatorError("the Laplacian has non-finite entries (degenerate geometry?)")
    # unreferenced / isolated vertices have zero mass: floor it (reference: + 1e-8 * mean)
    mass = mass + 1e-8 * max(mass.mean(), 1e-30)
    return L, mass


#: eigenpairs :func:`eigenbasis` computes beyond the ``k`` it returns (see there)
EIG_PAD = 4


def eigenbasis(L: sp.spmatrix, mass: np.ndarray, k: int, eps: float = 1e-8, max_retries: int = 4
               ) -> tuple[np.ndarray, np.ndarray]:
    """Smallest ``k`` eigenpairs of ``L phi = lambda M phi``: ``evals`` (k,) >= 0, ``evecs`` (V, k).

    Solved as the symmetric standard problem ``M^-1/2 L M^-1/2 y = lambda y`` (about twice as
    fast as the generalised form here) by ARPACK in shift-invert mode around ``-eps``; on
    failure the shift grows 10x per retry (the reference's safeguard). Small problems
    (V <= 600 or k >= V - 1) use a dense solver. ``evecs = M^-1/2 y`` are M-orthonormal.

    ARPACK gets a fixed start vector (its default one comes from a generator whose state
    depends on every earlier ARPACK call in the process, so results depended on what ran
    before) and computes :data:`EIG_PAD` pairs beyond ``k``: a degenerate eigenvalue at the
    edge of the window (a sphere's 5-fold second band with k = 9) once came back with one
    member replaced by the next band's value.
    """
    import scipy.linalg as sla_dense
    import scipy.sparse.linalg as sla

    V = L.shape[0]
    k = int(min(k, V - 2))
    if k < 1:
        raise OperatorError(f"too few vertices ({V}) for an eigenbasis")
    s = 1.0 / np.sqrt(mass)
    A = (sp.diags(s) @ L @ sp.diags(s)).tocsc()
    A = (A + A.T) * 0.5  # exact symmetry for ARPACK
    if V <= 600:
        evals, y = sla_dense.eigh(A.toarray(), subset_by_index=[0, k - 1])
    else:
        shift, last = eps, None
        k_solve = min(k + EIG_PAD, V - 2)
        v0 = np.random.default_rng(0).uniform(-1.0, 1.0, V)
        for attempt in range(max_retries + 1):
            try:
                evals, y = sla.eigsh(A, k=k_solve, sigma=-shift, which="LM", v0=v0)
                if not (np.isfinite(evals).all() and np.isfinite(y).all()):
                    raise ArithmeticError("non-finite eigenpairs")
                break
            except Exception as e:  # ARPACK raises several types; all mean "retry with a larger shift"
                last = e
                shift *= 10.0
        else:
            raise OperatorError(f"eigensolve failed after {max_retries + 1} tries "
                                f"(last shift {shift / 10:g}): {type(last).__name__}: {last}")
    order = np.argsort(evals)[:k]
    evals, y = np.clip(evals[order], 0.0, None), y[:, order]
    evecs = y * s[:, None]
    if not (np.isfinite(evals).all() and np.isfinite(evecs).all()):
        raise OperatorError("eigenbasis has NaN/Inf entries")
    return evals, evecs


# ----------------------------------------------------------------------------- normals, frames, gradients


def tangent_frames(normals: np.ndarray) -> np.ndarray:
    """Per-vertex orthonormal frames float64 (V, 3, 3): rows basis_x, basis_y, normal.

    basis_x = (1, 0, 0) projected onto the tangent plane, or (0, 1, 0) where the normal is
    nearly parallel to x. The learned features only use frame-independent dot products.
    """
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    cand = np.tile(np.array([1.0, 0.0, 0.0]), (len(n), 1))
    cand[np.abs(n[:, 0]) > 0.9] = (0.0, 1.0, 0.0)
    bx = cand - (cand * n).sum(1, keepdims=True) * n
    bx /= np.linalg.norm(bx, axis=1, keepdims=True)
    by = np.cross(n, bx)
    return np.stack([bx, by, n], axis=1)


def _edges(verts: np.ndarray, faces: np.ndarray | None) -> np.ndarray:
    """Directed edges int64 (2, E): both directions of mesh edges, or the kNN graph."""
    if faces is None:
        nb = knn(verts, N_NEIGHBORS_CLOUD)
        e = np.stack([np.repeat(np.arange(len(verts)), nb.shape[1]), nb.ravel()])
        e = np.concatenate([e, e[::-1]], axis=1)  # symmetrise the kNN graph
    else:
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).T
        e = np.concatenate([e, e[::-1]], axis=1)
    e = e[:, e[0] != e[1]]
    return np.unique(e, axis=1)


def gradient_operators(verts, edges: np.ndarray, frames: np.ndarray, eps_reg: float = 1e-5
                       ) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Least-squares tangent gradients: ``grad_x``, ``grad_y`` CSR (V, V).

    For a scalar ``f`` (V,), ``(grad_x @ f)[i], (grad_y @ f)[i]`` are the components along
    ``frames[i, 0]``, ``frames[i, 1]`` of the gradient fitted to ``f[j] - f[i]`` over the
    outgoing edges ``i -> j`` projected into ``i``'s tangent plane (regularised by
    ``eps_reg * I`` as in the reference; units 1 / units of ``verts``).
    """
    v = np.asarray(verts, np.float64)
    V = len(v)
    i, j = edges
    d = v[j] - v[i]
    t = np.stack([(d * frames[i, 0]).sum(1), (d * frames[i, 1]).sum(1)], axis=1)  # (E, 2)
    A = np.zeros((V, 2, 2))
    np.add.at(A, i, t[:, :, None] * t[:, None, :])
    A += eps_reg * np.eye(2)
    w = np.einsum("eab,eb->ea", np.linalg.inv(A)[i], t)  # (E, 2): coefficient of f[j] - f[i]
    rows = np.concatenate([i, i])
    cols = np.concatenate([j, i])
    mats = []
    for c in range(2):
        data = np.concatenate([w[:, c], -w[:, c]])
        mats.append(sp.coo_matrix((data, (rows, cols)), shape=(V, V)).tocsr())
    return mats[0], mats[1]


# ----------------------------------------------------------------------------- all together + cache


def compute_operators(verts, faces=None, k_eig: int = 128) -> Operators:
    """All operators of one mesh (``faces`` int64 (F, 3)) or point cloud (``faces=None``).

    ``verts`` float (V, 3) in any units (the encoder passes the normalised frame).
    Raises :class:`OperatorError` on NaN / Inf input or a failed eigensolve.
    """
    v, f = _check_input(verts, faces)
    L, mass = laplacian_and_mass(v, f)
    evals, evecs = eigenbasis(L, mass, k_eig)
    frames = tangent_frames(vertex_normals_np(v, f, "pca", N_NEIGHBORS_CLOUD))
    gx, gy = gradient_operators(v, _edges(v, f), frames)
    ops = Operators(mass=mass.astype(np.float32), L=L.astype(np.float32), evals=evals.astype(np.float32),
                    evecs=evecs.astype(np.float32), grad_x=gx.astype(np.float32), grad_y=gy.astype(np.float32),
                    frames=frames.astype(np.float32))
    for name in ("mass", "evals", "evecs", "frames"):
        if not np.isfinite(getattr(ops, name)).all():
            raise OperatorError(f"operator {name} has NaN/Inf entries")
    for name in ("L", "grad_x", "grad_y"):
        if not np.isfinite(getattr(ops, name).data).all():
            raise OperatorError(f"operator {name} has NaN/Inf entries")
    return ops


def default_cache_dir() -> Path:
    """``$MI_LEGO_OPS_CACHE`` or ``~/.cache/mi-lego/ops``."""
    env = os.environ.get("MI_LEGO_OPS_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "mi-lego" / "ops"


def _save(path: Path, ops: Operators) -> None:
    arrays = {"mass": ops.mass, "evals": ops.evals, "evecs": ops.evecs, "frames": ops.frames}
    for name in ("L", "grad_x", "grad_y"):
        m = getattr(ops, name).tocsr()
        arrays.update({f"{name}_data": m.data, f"{name}_indices": m.indices, f"{name}_indptr": m.indptr})
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:  # a file handle: np.savez would append ".npz" to the temp name
            np.savez(fh, **arrays)


def _load(path: Path) -> Operators:
    with np.load(path) as z:
        V = z["mass"].shape[0]
        mats = {name: sp.csr_matrix((z[f"{name}_data"], z[f"{name}_indices"], z[f"{name}_indptr"]), shape=(V, V))
                for name in ("L", "grad_x", "grad_y")}
        return Operators(mass=z["mass"], evals=z["evals"], evecs=z["evecs"], frames=z["frames"], **mats)


def get_operators(verts, faces=None, k_eig: int = 128, cache_dir: str | os.PathLike | None = None,
                  use_cache: bool = True) -> Operators:
    """:func:`compute_operators`, read from / written to the content-hash cache.

    A cache file that cannot be read (truncated, foreign) is recomputed and overwritten.
    """
    v, f = _check_input(verts, faces)
    if not use_cache:
        return compute_operators(v, f, k_eig)
    path = Path(cache_dir or default_cache_dir()) / f"{content_hash(verts, f, k_eig)}.npz"
    if path.is_file():
        try:
            ops = _load(path)
            if ops.n_verts == len(v):
                return ops
        except Exception:  # unreadable cache entry: recompute below
            pass
    ops = compute_operators(v, f, k_eig)
    try:
        _save(path, ops)
    except OSError:  # a read-only cache must not stop the encoder
        pass
    return ops
