"""Meshes: robust I/O and validation, remeshing variants, normals and surface sampling.

numpy in and out for I/O and remeshing; torch (batched, differentiable) for normals and
barycentric sampling, which the networks use.
"""

from .io import Mesh, MeshError, load_mesh, save_mesh, validate_mesh
from .ops import face_areas, face_normals, interpolate_barycentric, sample_surface, vertex_normals
from .remesh import (REMESH_KINDS, denormalize, hausdorff, isotropic_remesh, loop_subdivide, mask_crop,
                     normalize_to_frame, remesh, sample_points, simplify)

__all__ = [
    "Mesh", "MeshError", "load_mesh", "save_mesh", "validate_mesh",
    "face_areas", "face_normals", "interpolate_barycentric", "sample_surface", "vertex_normals",
    "REMESH_KINDS", "denormalize", "hausdorff", "isotropic_remesh", "loop_subdivide", "mask_crop",
    "normalize_to_frame", "remesh", "sample_points", "simplify",
]
