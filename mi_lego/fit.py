"""Deprecated: moved to :mod:`mi_lego.lego.fit`; Umeyama, ICP and closest points to
:mod:`mi_lego.mesh.registration` (issue 21). Kept for one release."""

from ._compat import deprecated_module


def _umeyama():
    from .mesh.registration import umeyama

    def umeyama_tuple(src, dst, scale=True, w=None):
        """The old form: ``(R, t, s)``."""
        return tuple(umeyama(src, dst, scale, w))

    return umeyama_tuple


def _icp_similarity():
    from .mesh.registration import Similarity, SurfaceTarget, similarity_icp

    def icp_similarity(P0, verts, faces, init, iters, scale=True, keep=0.9):
        """The old form: ``init`` and the result are ``(R, t, s)``."""
        R, t, s = init
        return tuple(similarity_icp(P0, SurfaceTarget(verts, faces, keep), Similarity(s, R, t), iters, scale))

    return icp_similarity


def _closest_on_mesh():
    from .mesh.registration import closest_points

    return closest_points


def _pca_normals():
    from .mesh.normals import knn, pca_normals

    def pca_normals_old(pts, cloud, k=12):
        """The old form: normals of ``pts`` from their ``k`` nearest points of ``cloud``."""
        return pca_normals(cloud, knn(cloud, k, query=pts), solver="svd")

    return pca_normals_old


def _rodrigues():
    from .mesh.registration import rotation

    return lambda w: rotation(w, method="rodrigues")


__getattr__, __dir__ = deprecated_module(__name__, {
    "umeyama": _umeyama, "icp_similarity": _icp_similarity, "_closest_on_mesh": _closest_on_mesh,
    "pca_normals": _pca_normals, "_rodrigues": _rodrigues})
