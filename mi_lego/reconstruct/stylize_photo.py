"""Stylize a reconstruction: ``mi-lego stylize RECON_DIR --style NAME --out OUT``.

The reconstruction's face (the face model at its identity / expression coefficients, head topology)
takes the style as ``mi-lego stylize`` gives it to a target of the template's topology: the style
field ``D_T - D_S`` read where the face lands on the exemplar (:mod:`mi_lego.lego.warp`; the
per-vertex read-out for a style without exemplar coefficients). The stylized mesh keeps the
template's vertex order, so ICT's UV layout -- and with it the
person's albedo (``albedo.png``) -- carries over unchanged. The stylized face is rendered through
the eval rig's front camera (``scenes/eval.xml``, ``l0_front``) under a new light (the rig's key
light and ambient, not the photo's), next to the unstylized reconstruction under the same light.
The eyes and mouth interior (``interior.ply``, when the reconstruction has it) moves with the
stylized face around it (:func:`.interior.carry`) and is written as ``stylized_interior.ply``.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import torch

from ..io import atomic_path, atomic_write_text
from .image import ReconstructError
from .pipeline import RESULT_JSON, write_obj

#: The new light: eval.xml's key light (direction it travels) and ambient.
NEW_LIGHT = {"sun_dir": (-0.35, -0.45, -1.0), "sun": 2.5, "ambient": 1.0}


def is_reconstruction(path) -> bool:
    return Path(path).is_dir() and (Path(path) / RESULT_JSON).is_file()


def stylize_photo(folder, style, out, neutral: bool = False, res: int = 256, spp: int = 64) -> dict:
    """Stylize the reconstruction in ``folder`` with ``style`` (:func:`mi_lego.lego.stylize.load_style`);
    ``out``: a folder, or an ``.obj`` path (the other files go next to it)."""
    from PIL import Image

    from ..export.uv import ict_uvs
    from ..face import FaceModel
    from ..render.rig import read_rig
    from ..lego.stylize import style_ds, template
    from ..lego.warp import style_field
    from .photometric import TEX_SHAPE, linear_to_srgb, srgb_to_linear, vertex_normals
    from .scene import PhotoScene

    folder = Path(folder)
    try:
        rec = json.loads((folder / RESULT_JSON).read_text())
        ident = torch.tensor([rec["identity"]], dtype=torch.float32)
    except (OSError, ValueError, KeyError) as e:
        raise ReconstructError(f"{folder / RESULT_JSON}: not a mi-lego reconstruction ({type(e).__name__}: {e})") from None
    if not (folder / "albedo.png").is_file():
        raise ReconstructError(f"{folder}: albedo.png is missing (re-run mi-lego reconstruct)")
    model = FaceModel("head")
    expr = torch.zeros(1, model.n_expression) if neutral else torch.tensor(
        [[rec["expression"][0].get(n, 0.0) for n in model.expression_names]], dtype=torch.float32)
    pts, faces = template("head", model)
    with torch.no_grad():
        v_rec_t = model(ident, expr)[0]
        xs = style.warp("head", pts, faces, model)(v_rec_t) if style.has_reference else pts
        v_sty = (v_rec_t + style_field(style.net, style_ds(style), ident, expr, xs)[0]).numpy()
    v_rec = v_rec_t.numpy()
    out = Path(out)
    out_dir, mesh_name = (out.parent, out.name) if out.suffix.lower() == ".obj" else (out, "stylized.obj")
    out_dir.mkdir(parents=True, exist_ok=True)
    uvs = ict_uvs(model.faces.numpy(), model.n_verts)
    inner = _interior(folder, neutral)
    files = [str(out_dir / mesh_name)]
    if inner is not None:
        from .interior import carry, write_interior_ply

        interior, v_in = inner
        v_in_sty = carry(interior, v_in, v_rec, v_sty)
        write_interior_ply(out_dir / "stylized_interior.ply", v_in_sty, interior)
        files.append(str(out_dir / "stylized_interior.ply"))
    with atomic_path(out_dir / "albedo.png") as tmp:
        shutil.copyfile(folder / "albedo.png", tmp)
    write_obj(out_dir / mesh_name, v_sty, uvs, "albedo.png")
    # render: eval rig front camera, camera space = world - origin (it looks down -z, y up)
    view = next(v for v in read_rig("eval").views if v.id == "l0_front")
    uv = uvs.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    ppo_y = 0.0
    sc = PhotoScene(uvs.faces, uv, TEX_SHAPE, res=res, fov_x=view.fov, ppo=(0.0, ppo_y), spp=spp,
                    interior=None if inner is None else inner[0])
    sc.set_sun(NEW_LIGHT["sun_dir"])
    alb = torch.as_tensor(srgb_to_linear(np.asarray(Image.open(folder / "albedo.png").convert("RGB")) / 255.0),
                          dtype=torch.float32)
    src = torch.as_tensor(uvs.source)
    panels = []
    for k, v in enumerate((v_rec, v_sty)):
        vc = torch.as_tensor(v - view.origin.astype(np.float32), dtype=torch.float32)
        if inner is not None:
            sc.set_interior((v_in, v_in_sty)[k] - view.origin, inner[0].albedo)
        n = vertex_normals(vc, model.faces)
        img = sc.render_np(vc[src], n[src], alb, np.full(3, NEW_LIGHT["ambient"], np.float32),
                           np.full(3, NEW_LIGHT["sun"], np.float32), spp=spp, seed=1)
        panels.append(np.round(linear_to_srgb(img) * 255).astype(np.uint8))
    with atomic_path(out_dir / "stylized_relit.png") as tmp:
        Image.fromarray(np.concatenate(panels, 1)).save(tmp, format="PNG")
    r = {"reconstruction": str(folder), "style": style.name, "mesh": str(out_dir / mesh_name),
         "render": str(out_dir / "stylized_relit.png"), "light": NEW_LIGHT, "camera": "scenes/eval.xml l0_front",
         "neutral": neutral, "displacement_mean": float(np.linalg.norm(v_sty - v_rec, axis=1).mean()),
         "files": files + [str(out_dir / "albedo.png"), str(out_dir / "stylized_relit.png")],
         "interior": None if inner is None else "stylized_interior.ply (moved with the face: interior.carry)"}
    atomic_write_text(out_dir / "stylized.json", json.dumps(r, indent=1))
    return r


def _interior(folder: Path, neutral: bool):
    """(Interior with its albedo, verts (N, 3)) of the reconstruction in ``folder``, or None when it
    has none (an older reconstruction, or a data folder without the full model)."""
    from ..face import DataNotFoundError, FaceModel, FaceModelError
    from .interior import interior_topology, read_interior_ply

    ply = folder / ("interior_neutral.ply" if neutral else "interior.ply")
    if not ply.is_file():
        return None
    try:
        full = FaceModel("full")
    except (DataNotFoundError, FaceModelError):
        return None
    interior = interior_topology(full.faces.numpy(), full.n_verts)
    try:
        v, interior.albedo = read_interior_ply(ply, interior)
    except ValueError as e:
        raise ReconstructError(str(e)) from None
    return interior, v
