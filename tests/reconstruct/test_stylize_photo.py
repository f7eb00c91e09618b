"""`mi-lego stylize RECON_DIR`: the reconstruction's face takes the style as `mi-lego stylize` gives
it (the landmark-warp read-out); a folder that is not a reconstruction is refused in one line."""

from __future__ import annotations

import pytest

from mi_lego.reconstruct import ReconstructError
from mi_lego.reconstruct.stylize_photo import is_reconstruction, stylize_photo


def test_not_a_reconstruction(tmp_path):
    assert not is_reconstruction(tmp_path)
    (tmp_path / "reconstruction.json").write_text("{not json")
    assert is_reconstruction(tmp_path)
    with pytest.raises(ReconstructError, match="not a mi-lego reconstruction"):
        stylize_photo(tmp_path, style=None, out=tmp_path / "o")
    assert not (tmp_path / "o").exists()


def test_reconstruction_takes_the_warp_read_out(tmp_path):
    import json

    import numpy as np
    import torch
    from PIL import Image

    from mi_lego.face import FaceModel
    from mi_lego.lego.stylize import load_style, style_ds, template
    from mi_lego.lego.warp import style_field
    from mi_lego.mesh import load_mesh
    from mi_lego.reconstruct.photometric import TEX_SHAPE

    model = FaceModel("head")
    ident = model.sample_identity(1, 4, 0.8)
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "reconstruction.json").write_text(json.dumps({"identity": ident[0].tolist(), "expression": [{}]}))
    Image.fromarray(np.full((*TEX_SHAPE, 3), 180, np.uint8)).save(rec / "albedo.png")
    style = load_style("big_eyes")
    r = stylize_photo(rec, style, tmp_path / "out", res=32, spp=1)
    got = load_mesh(r["mesh"]).verts
    pts, faces = template("head", model)
    expr = torch.zeros(1, model.n_expression)
    with torch.no_grad():
        face = model(ident, expr)[0]
        xs = style.warp("head", pts, faces, model)(face)
        want = (face + style_field(style.net, style_ds(style), ident, expr, xs)[0]).numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert r["displacement_mean"] > 1e-3 and (tmp_path / "out" / "stylized_relit.png").is_file()
