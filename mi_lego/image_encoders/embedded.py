"""The embedded face-render encoder: a compact CNN trained on the project's own renders.

Why a project-trained CNN: pretrained CLIP weights cannot be downloaded on every machine,
and a user on a fresh machine must still get a working, deterministic result. The network
is small (1.10 M parameters, 4.4 MB), trained by ``scripts/train_render_encoder.py`` on
Mitsuba renders of random faces; its weights, training config, data seed, wall time and
validation numbers live in ``mi_lego/assets/render_encoder/``.

Input: display sRGB (N, 3, H, W), any H, W (resized to the training size, ``size`` in the
weights' ``config.json``: 96 x 96). Output: float32 (N, 256).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import checkpoint_content, load_torch
from ..nets import register_network
from ..resources import ASSETS
from .base import EncoderError, ImageEncoder

ASSET_DIR = ASSETS / "render_encoder"


def _block(cin: int, cout: int) -> nn.Sequential:
    # stride-2 conv + a residual-free 3x3: enough depth for 128 px grey renders, cheap on CPU
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), nn.GroupNorm(8, cout), nn.GELU(),
        nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.GroupNorm(8, cout), nn.GELU())


class RenderEncoderNet(nn.Module):
    """CNN trunk: (N, 3, S, S) sRGB -> (N, dim). Grey renders, so the input is averaged to luma.

    ``widths``: one stride-2 block each; ``pool``: the trunk's output is average-pooled to
    ``pool x pool`` cells and read out linearly, so a larger ``pool`` keeps more of the image
    layout (where a shading change is tells which part of the face moved)."""

    def __init__(self, dim: int = 256, widths: tuple[int, ...] = (32, 64, 96, 128, 192, 256), size: int = 128,
                 pool: int = 2):
        super().__init__()
        self.size, self.dim, self.pool = size, dim, int(pool)
        chans = (1,) + tuple(widths)
        self.trunk = nn.Sequential(*[_block(a, b) for a, b in zip(chans[:-1], chans[1:])])
        self.head = nn.Linear(widths[-1] * self.pool ** 2, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.mean(dim=1, keepdim=True)
        if x.shape[-2:] != (self.size, self.size):
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True)
        x = self.trunk(x * 2 - 1)
        return self.head(F.adaptive_avg_pool2d(x, self.pool).flatten(1))


def net_from_arch(arch: dict) -> RenderEncoderNet:
    """The network of an ``arch`` config (``config.json``'s ``arch``; lists stand for tuples)."""
    return RenderEncoderNet(**{k: tuple(v) if isinstance(v, list) else v for k, v in arch.items()})


register_network("RenderEncoderNet", net_from_arch)


class EmbeddedEncoder(ImageEncoder):
    """The shipped render encoder behind the common interface (``name = "embedded"``)."""

    def __init__(self, net: RenderEncoderNet, name: str = "embedded"):
        super().__init__()
        self.net, self.name, self.dim = net, name, net.dim

    def forward_srgb(self, images_nchw: torch.Tensor) -> torch.Tensor:
        return self.net(images_nchw)

    @classmethod
    def load(cls, path: str | None = None) -> "EmbeddedEncoder":
        """Load the shipped weights (or a checkpoint ``path`` written by the training script)."""
        folder = Path(path) if path else ASSET_DIR
        ckpt = folder / "encoder.pt" if folder.is_dir() else folder
        if not ckpt.is_file():
            raise EncoderError(f"embedded encoder weights not found at {ckpt}; they are produced by "
                               "`python scripts/train_render_encoder.py` (or pass --encoder clip:ViT-B-32:PATH)")
        hint = "pass the encoder.pt (or its folder) written by scripts/train_render_encoder.py"
        state = load_torch(ckpt, hint)
        cfg_path = ckpt.with_name("config.json")
        with checkpoint_content(ckpt, hint):
            net = net_from_arch(json.loads(cfg_path.read_text()).get("arch", {}) if cfg_path.is_file() else {})
            net.load_state_dict(state)
        enc = cls(net, "embedded" if path is None else f"embedded:{path}")
        enc.fingerprint = hashlib.sha256(ckpt.read_bytes()).hexdigest()[:12]
        return enc
