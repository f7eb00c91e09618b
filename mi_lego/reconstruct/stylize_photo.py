"""Stylize a reconstruction: ``mi-lego stylize RECON_DIR --style NAME --out OUT``.

The reconstruction's face (the face model at its identity / expression coefficients, head topology)
takes the style as ``mi-lego stylize`` gives it to a target of the template's topology: the style
field ``D_T - D_S`` read where the face lands on the exemplar (:mod:`mi_lego.lego.warp`; the
per-vertex read-out for a style without exemplar coefficients). The stylized mesh keeps the
template's vertex order, so ICT's UV layout -- and with it the
person's albedo (``albedo.png``) -- carries over unchanged. The stylized face is rendered through
the eval rig's front camera (``scenes/eval.xml``, ``l0_front``) under a new light (the rig's key
light and ambient, not the photo's), next to the unstylized reconstruction under the same light.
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
    with atomic_path(out_dir / "albedo.png") as tmp:
        shutil.copyfile(folder / "albedo.png", tmp)
    write_obj(out_dir / mesh_name, v_sty, uvs, "albedo.png")
    # render: eval rig front camera, camera space = world - origin (it looks down -z, y up)
    view = next(v for v in read_rig("eval").views if v.id == "l0_front")
    uv = uvs.uv.copy()
    uv[:, 0] /= 2
    uv[:, 1] = 1 - uv[:, 1]
    ppo_y = 0.0
    sc = PhotoScene(uvs.faces, uv, TEX_SHAPE, res=res, fov_x=view.fov, ppo=(0.0, ppo_y), spp=spp)
    sc.set_sun(NEW_LIGHT["sun_dir"])
    alb = torch.as_tensor(srgb_to_linear(np.asarray(Image.open(folder / "albedo.png").convert("RGB")) / 255.0),
                          dtype=torch.float32)
    src = torch.as_tensor(uvs.source)
    panels = []
    for v in (v_rec, v_sty):
        vc = torch.as_tensor(v - view.origin.astype(np.float32), dtype=torch.float32)
        n = vertex_normals(vc, model.faces)
        img = sc.render_np(vc[src], n[src], alb, np.full(3, NEW_LIGHT["ambient"], np.float32),
                           np.full(3, NEW_LIGHT["sun"], np.float32), spp=spp, seed=1)
        panels.append(np.round(linear_to_srgb(img) * 255).astype(np.uint8))
    with atomic_path(out_dir / "stylized_relit.png") as tmp:
        Image.fromarray(np.concatenate(panels, 1)).save(tmp, format="PNG")
    r = {"reconstruction": str(folder), "style": style.name, "mesh": str(out_dir / mesh_name),
         "render": str(out_dir / "stylized_relit.png"), "light": NEW_LIGHT, "camera": "scenes/eval.xml l0_front",
         "neutral": neutral, "displacement_mean": float(np.linalg.norm(v_sty - v_rec, axis=1).mean())}
    atomic_write_text(out_dir / "stylized.json", json.dumps(r, indent=1))
    return r
