"""A reconstructed person (``mi-lego reconstruct``) as a glTF avatar: the fitted head with ICT's
UVs and the person's albedo texture, the eyes and mouth interior with its vertex colours, and the
53 ARKit-named ICT blend shapes as morph targets of both.

ICT-FaceKit is linear in its expression weights, so a glTF player's linear blend of the morph
targets is the face model itself: ``rest + sum_k w_k d_k == FaceModel(identity, w)`` at every
vertex (the rest pose is the neutral expression). One clip, ``photo_expression``, goes from the
rest pose to the expression fitted to the first photo and back. Normalised frame (the head's
bounding-box diagonal is about 2), like the other exports.
"""

from __future__ import annotations

import numpy as np
import torch

from .gltf import Animation, MeshExport, Primitive, vertex_normals


def avatar_export(model, uvs, identity, expression=None, albedo_png: bytes | None = None, full=None,
                  interior=None) -> MeshExport:
    """The avatar as a :class:`MeshExport` (write it with :func:`~mi_lego.export.gltf.write_gltf`).

    ``model``: the ``head`` FaceModel; ``uvs``: its :func:`~mi_lego.export.uv.ict_uvs` split;
    ``identity`` float (n_identity,); ``expression`` float (n_expression,) for the clip, or None (no
    clip); ``albedo_png``: the texture. ``full`` (the ``full`` FaceModel) and ``interior`` (an
    :class:`~mi_lego.reconstruct.interior.Interior` with its ``albedo``): the eyes and mouth as a
    second primitive with the same morph targets, or None."""
    ident = torch.as_tensor(np.asarray(identity), dtype=torch.float32)[None]
    src = np.asarray(uvs.source)
    with torch.no_grad():
        rest = model(ident)[0].numpy()
    E = model.n_expression
    basis = model.expression_basis.reshape(E, model.n_verts, 3).numpy()
    normals = vertex_normals(rest, model.faces.numpy())  # on the template: no seams at UV splits
    uv = uvs.uv.astype(np.float32).copy()
    uv[:, 0] /= 2.0  # both UDIM tiles in one texture, as in mesh.obj
    extra = []
    if interior is not None and full is not None:
        idx = np.asarray(interior.index)
        with torch.no_grad():
            v_in = full(ident)[0].numpy()[idx]
        t_in = full.expression_basis.reshape(E, full.n_verts, 3).numpy()[:, idx]
        extra.append(Primitive(v_in, interior.faces, colors=interior.albedo,
                               normals=vertex_normals(v_in, interior.faces), targets=t_in, name="eyes_mouth"))
    anims = []
    if expression is not None:
        e = np.asarray(expression, np.float32).reshape(1, E)
        anims.append(Animation("photo_expression", np.array([0.0, 1.0, 2.0], np.float32),
                               np.concatenate([np.zeros_like(e), e, np.zeros_like(e)])))
    return MeshExport(rest[src], uvs.faces, normals=normals[src], uv=uv, targets=basis[:, src],
                      target_names=list(model.expression_names), albedo_png=albedo_png, name="avatar",
                      animations=anims, extra=extra,
                      mesh_extras={"frame": "mi-lego normalised frame (ICT head, bbox diagonal about 2)",
                                   "morphs": "ICT-FaceKit expression blend shapes (exact: the model is linear)"})
