"""Batched, differentiable mesh operations in torch.

Conventions: ``verts: float32 (B, V, 3)`` (a single ``(V, 3)`` mesh is treated as B = 1),
``faces: int64 (F, 3)`` shared by the batch, counter-clockwise seen from outside.
"""

from __future__ import annotations

import torch


def _batched(verts: torch.Tensor) -> torch.Tensor:
    verts = torch.as_tensor(verts)
    if verts.ndim == 2:
        verts = verts[None]
    if verts.ndim != 3 or verts.shape[-1] != 3:
        raise ValueError(f"verts must have shape (B, V, 3) or (V, 3), got {tuple(verts.shape)}")
    return verts


def _corners(verts: torch.Tensor, faces: torch.Tensor):
    faces = torch.as_tensor(faces, dtype=torch.long, device=verts.device)
    return verts[:, faces[:, 0]], verts[:, faces[:, 1]], verts[:, faces[:, 2]]


def _cross(verts, faces) -> torch.Tensor:
    a, b, c = _corners(_batched(verts), faces)
    return torch.linalg.cross(b - a, c - a, dim=-1)


def face_areas(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Triangle areas: ``(B, F)``, in squared units of ``verts``."""
    return 0.5 * _cross(verts, faces).norm(dim=-1)


def face_normals(verts: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit face normals: ``(B, F, 3)``; degenerate faces give a zero vector, not NaN."""
    n = _cross(verts, faces)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(eps)


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Area-weighted unit vertex normals: ``(B, V, 3)`` (the sum of unnormalised face normals)."""
    verts = _batched(verts)
    faces = torch.as_tensor(faces, dtype=torch.long, device=verts.device)
    n = _cross(verts, faces)  # |n| = 2 * area: area weighting for free
    out = torch.zeros_like(verts)
    for k in range(3):
        out = out.index_add(1, faces[:, k], n)
    return out / out.norm(dim=-1, keepdim=True).clamp_min(eps)


def interpolate_barycentric(verts: torch.Tensor, faces: torch.Tensor, face_idx: torch.Tensor,
                            bary: torch.Tensor) -> torch.Tensor:
    """Points ``sum_k bary[:, k] * verts[faces[face_idx, k]]``: ``(B, n, 3)``, differentiable."""
    verts = _batched(verts)
    faces = torch.as_tensor(faces, dtype=torch.long, device=verts.device)
    tri = faces[face_idx]  # (n, 3)
    bary = bary.to(verts.dtype)
    return (verts[:, tri[:, 0]] * bary[None, :, 0:1] + verts[:, tri[:, 1]] * bary[None, :, 1:2]
            + verts[:, tri[:, 2]] * bary[None, :, 2:3])
