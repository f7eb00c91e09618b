"""SP / IP scores on embeddings (the rendering half is covered with the renderer)."""

import numpy as np
import torch

from mi_lego.eval import cosine_scores, score_name
from mi_lego.eval.dlib_id import retrieval_accuracy, to_uint8_srgb


def test_cosine_scores_shapes_and_values():
    emb = torch.tensor([[[1.0, 0.0], [0.0, 2.0]], [[-1.0, 0.0], [1.0, 1.0]]])  # (N=2, views=2, D=2)
    ref = torch.tensor([[2.0, 0.0], [0.0, 1.0]])
    s = cosine_scores(emb, ref)
    torch.testing.assert_close(s, torch.tensor([[1.0, 1.0], [-1.0, 2 ** -0.5]]))
    torch.testing.assert_close(cosine_scores(emb, emb), torch.ones(2, 2))
    assert score_name("SP", "clip:ViT-B-32") == "SP[clip:ViT-B-32]"


def test_retrieval_accuracy():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(20, 8))
    assert retrieval_accuracy(g + 0.01 * rng.normal(size=g.shape), g) == 1.0
    q = g.copy()
    q[3] = np.nan
    q[5] = g[6]
    assert retrieval_accuracy(q, g) == 18 / 20


def test_srgb_uint8_uses_colour_science():
    import colour

    x = np.linspace(0, 1, 256).reshape(1, -1, 1).repeat(3, axis=2)
    u = to_uint8_srgb(x)
    assert u.dtype == np.uint8 and u[0, 0, 0] == 0 and u[0, -1, 0] == 255
    np.testing.assert_array_equal(u, np.round(colour.cctf_encoding(x, function="sRGB") * 255).astype(np.uint8))
