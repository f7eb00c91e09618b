"""Meshes: robust I/O and validation, remeshing variants, and the geometry every other part
uses: normals, surface sampling, Laplacians, registration, deformation gradients.

numpy in and out for I/O, remeshing and registration; torch (batched, differentiable) for
:mod:`.ops` and :func:`sample_surface`, which the networks use.
"""

from .io import Mesh, MeshError, ObjFile, load_mesh, read_obj, read_obj_file, save_mesh, validate_mesh, write_obj
from .laplacian import LAPLACIAN_KINDS, laplacian
from .normals import knn, pca_normals, vertex_normals_np
from .ops import face_areas, face_normals, interpolate_barycentric, vertex_normals
from .remesh import (REMESH_KINDS, denormalize, hausdorff, isotropic_remesh, loop_subdivide, mask_crop,
                     normalize_to_frame, remesh, simplify)
from .sampling import SAMPLE_METHODS, sample_points, sample_surface, surface_samples

__all__ = [
    "Mesh", "MeshError", "ObjFile", "load_mesh", "read_obj", "read_obj_file", "save_mesh", "validate_mesh",
    "write_obj", "LAPLACIAN_KINDS", "laplacian", "knn", "pca_normals", "vertex_normals_np",
    "face_areas", "face_normals", "interpolate_barycentric", "vertex_normals",
    "REMESH_KINDS", "denormalize", "hausdorff", "isotropic_remesh", "loop_subdivide", "mask_crop",
    "normalize_to_frame", "remesh", "simplify", "SAMPLE_METHODS", "sample_points", "sample_surface",
    "surface_samples",
]
