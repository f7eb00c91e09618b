"""CLIP through open_clip, offline by default.

Weights come from, in order: a local checkpoint file (``clip:ViT-B-32:/path/file``), or a
pretrained tag found in the local open_clip / Hugging Face cache (``clip:ViT-B-32`` means
the ``openai`` tag, as in the paper; ``clip:ViT-B-32:laion2b_s34b_b79k`` names another).
No network call is made unless ``MI_LEGO_CLIP_DOWNLOAD=1`` is set. ``random`` builds a
randomly initialised model (tests, metric floors).

CLIP's own preprocessing is applied inside: resize of the shorter side to the model's
input size (bicubic, antialiased, differentiable), centre crop, and its mean / std
normalisation. The original LeGO skipped the normalisation: ``normalize=False`` reproduces
that (off by default).
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import torch
import torch.nn.functional as F

from ..errors import import_extra, load_error_reason
from .base import EncoderError, ImageEncoder

_HOWTO = ("On a machine with internet, run\n"
          "  python -c \"import open_clip; open_clip.create_model('{model}', pretrained='{tag}', "
          "cache_dir='clip_weights')\"\n"
          "copy the downloaded file (clip_weights/**/open_clip_pytorch_model.bin or *.pt) here, and pass "
          "--encoder clip:{model}:/path/to/that/file (for OpenAI weights from a file use the model name "
          "'{model}-quickgelu'), or copy the Hugging Face cache folder to ~/.cache/huggingface/hub.")


def cached_weights(model: str, tag: str, cache_dir: str | None = None) -> str | None:
    """Path of the weights for ``(model, tag)`` if the local cache holds them, else None. No network."""
    open_clip = import_extra("open_clip", "clip")

    cfg = open_clip.get_pretrained_cfg(model, tag)
    if not cfg:
        raise EncoderError(f"open_clip knows no pretrained tag {tag!r} for {model!r}; "
                           f"known: {open_clip.list_pretrained_tags_by_model(model)}")
    hub = cfg.get("hf_hub", "")
    if hub:
        from huggingface_hub import try_to_load_from_cache

        repo, filename = os.path.split(hub.rstrip("/")) if not hub.endswith("/") else (hub.rstrip("/"), "")
        for name in ([filename] if filename else ["open_clip_model.safetensors", "open_clip_pytorch_model.bin"]):
            hit = try_to_load_from_cache(repo, name, cache_dir=cache_dir)
            if isinstance(hit, str) and os.path.isfile(hit):
                return hit
    url = cfg.get("url", "")
    if url:
        p = Path(cache_dir or os.path.expanduser("~/.cache/clip")) / os.path.basename(url)
        if p.is_file():
            return str(p)
    return None


class ClipEncoder(ImageEncoder):
    """open_clip image tower: ``embed`` -> float32 (N, D) (D = 512 for ViT-B-32)."""

    def __init__(self, model: str = "ViT-B-32", weights: str | None = None, normalize: bool = True,
                 cache_dir: str | None = None):
        super().__init__()
        open_clip = import_extra("open_clip", "clip")

        if model not in open_clip.list_models():
            raise EncoderError(f"open_clip has no model {model!r}; e.g. ViT-B-32, ViT-B-16, RN50")
        tag = None
        if weights is None or (weights not in ("random",) and not _looks_like_path(weights)):
            tag = weights or "openai"
            path = cached_weights(model, tag, cache_dir)
            if path is None and os.environ.get("MI_LEGO_CLIP_DOWNLOAD") == "1":
                path = tag  # let open_clip download it: the user asked for it
            if path is None:
                raise EncoderError(f"CLIP weights {model}/{tag} are not in the local cache and downloads are "
                                   "off (set MI_LEGO_CLIP_DOWNLOAD=1 to allow one). " +
                                   _HOWTO.format(model=model, tag=tag))
            pretrained = path
        elif weights == "random":
            pretrained = None
        else:
            if not Path(weights).is_file():
                raise EncoderError(f"CLIP checkpoint {weights} not found. " + _HOWTO.format(model=model, tag="openai"))
            pretrained = weights
        quick = bool(tag and open_clip.get_pretrained_cfg(model, tag).get("quick_gelu"))
        try:
            clip = open_clip.create_model(model, pretrained=pretrained, force_quick_gelu=quick)
        except (RuntimeError, KeyError, ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
            # open_clip loads with weights_only=True; the reason drops torch's advice to load unsafely
            raise EncoderError(f"{pretrained}: could not load CLIP {model} weights ({load_error_reason(e)})") from None
        self.visual = clip.visual
        del clip
        pre = getattr(self.visual, "preprocess_cfg", None) or {}
        self.image_size = tuple(self.visual.image_size) if isinstance(self.visual.image_size, (tuple, list)) \
            else (self.visual.image_size,) * 2
        self.register_buffer("mean", torch.tensor(pre.get("mean", open_clip.OPENAI_DATASET_MEAN)).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(pre.get("std", open_clip.OPENAI_DATASET_STD)).view(1, 3, 1, 1))
        self.normalize = normalize
        self.name = f"clip:{model}" + ("" if tag in (None, "openai") and weights is None else f":{weights}")
        with torch.no_grad():
            self.dim = int(self.visual(torch.zeros(1, 3, *self.image_size)).shape[-1])

    def preprocess(self, x: torch.Tensor) -> torch.Tensor:
        """CLIP's resize (shorter side, bicubic, antialiased) + centre crop + normalisation. (N,3,H,W)."""
        h, w = x.shape[-2:]
        th, tw = self.image_size
        s = max(th / h, tw / w)
        nh, nw = max(th, round(h * s)), max(tw, round(w * s))
        if (nh, nw) != (h, w):
            x = F.interpolate(x, size=(nh, nw), mode="bicubic", align_corners=False, antialias=True)
        top, left = (nh - th) // 2, (nw - tw) // 2
        x = x[..., top:top + th, left:left + tw]
        return (x - self.mean) / self.std if self.normalize else x

    def forward_srgb(self, images_nchw: torch.Tensor) -> torch.Tensor:
        return self.visual(self.preprocess(images_nchw))


def _looks_like_path(s: str) -> bool:
    return os.sep in s or s.endswith((".pt", ".pth", ".bin", ".safetensors")) or Path(s).exists()
