"""The CLIP path with a randomly initialised open_clip model (no weights can be downloaded)."""

import numpy as np
import pytest
import torch

from mi_lego.image_encoders import EncoderError, get_encoder, linear_to_srgb, srgb_to_linear
from mi_lego.image_encoders.clip import ClipEncoder


@pytest.fixture(scope="module")
def clip_random():
    torch.manual_seed(0)
    return get_encoder("clip:ViT-B-32:random")


def test_srgb_matches_colour_science():
    import colour

    x = np.linspace(0, 1, 2001)
    ours = linear_to_srgb(torch.tensor(x, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(ours, colour.cctf_encoding(x, function="sRGB"), atol=1e-12)
    back = srgb_to_linear(torch.tensor(ours)).numpy()
    np.testing.assert_allclose(back, x, atol=1e-12)


def test_srgb_gradient_is_finite_everywhere():
    x = torch.tensor([0.0, 1e-6, 0.0031308, 0.5, 1.0, 2.0], requires_grad=True)
    linear_to_srgb(x).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad[-1] == 0  # saturates above 1


def test_shapes_and_name(clip_random):
    imgs = torch.rand(3, 96, 80, 3)
    e = clip_random.embed(imgs)
    assert e.shape == (3, 512) and e.dtype == torch.float32 and clip_random.dim == 512
    assert clip_random.name == "clip:ViT-B-32:random"


def test_preprocessing(clip_random):
    x = torch.rand(2, 3, 100, 150)
    p = clip_random.preprocess(x)
    assert p.shape == (2, 3, 224, 224)
    # normalisation is CLIP's mean / std; off reproduces the original work
    clip_random.normalize = False
    q = clip_random.preprocess(x)
    clip_random.normalize = True
    torch.testing.assert_close(p, (q - clip_random.mean) / clip_random.std)
    # a constant image stays constant through resize + crop
    c = clip_random.preprocess(torch.full((1, 3, 50, 70), 0.25))
    torch.testing.assert_close(c, ((torch.full_like(c, 0.25) - clip_random.mean) / clip_random.std),
                               atol=1e-5, rtol=0)


def test_linear_input_is_converted_once(clip_random):
    lin = torch.rand(2, 64, 64, 3)
    a = clip_random.embed(lin)
    b = clip_random.embed(linear_to_srgb(lin), space="srgb")
    torch.testing.assert_close(a, b)


def test_gradients_reach_images_and_eval_is_deterministic(clip_random):
    imgs = torch.rand(2, 64, 64, 3, requires_grad=True)
    e = clip_random.embed(imgs)
    e.square().sum().backward()
    assert imgs.grad is not None and imgs.grad.abs().sum() > 0
    clip_random.train()  # stays in eval mode
    assert not clip_random.training
    torch.testing.assert_close(clip_random.embed(imgs.detach()), clip_random.embed(imgs.detach()), atol=0, rtol=0)


def test_local_checkpoint_gives_identical_outputs(clip_random, tmp_path):
    import open_clip

    torch.manual_seed(1)
    full = open_clip.create_model("ViT-B-32", pretrained=None)
    path = tmp_path / "clip_random.pt"
    torch.save(full.state_dict(), path)
    a = ClipEncoder("ViT-B-32", str(path))
    b = ClipEncoder("ViT-B-32", "random")
    b.visual.load_state_dict(full.visual.state_dict())
    imgs = torch.rand(2, 64, 64, 3)
    torch.testing.assert_close(a.embed(imgs), b.embed(imgs), atol=0, rtol=0)
    assert a.name == f"clip:ViT-B-32:{path}"


def test_missing_weights_say_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.delenv("MI_LEGO_CLIP_DOWNLOAD", raising=False)
    with pytest.raises(EncoderError, match="not in the local cache") as e:
        ClipEncoder("ViT-B-32", None, cache_dir=str(tmp_path / "cache"))
    assert "--encoder clip:ViT-B-32" in str(e.value) and "internet" in str(e.value)
    with pytest.raises(EncoderError, match="not found"):
        ClipEncoder("ViT-B-32", str(tmp_path / "nope.pt"))


def test_bad_specs():
    with pytest.raises(EncoderError, match="unknown encoder"):
        get_encoder("resnet")
    with pytest.raises(EncoderError, match="no model"):
        get_encoder("clip:ViT-Z-99:random")
    with pytest.raises(EncoderError, match="shape"):
        get_encoder("clip:ViT-B-32:random").embed(torch.rand(2, 3, 32, 32))
