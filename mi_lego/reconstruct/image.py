"""Reading photographs for reconstruction: PNG / JPEG (and what Pillow reads), EXIF rotation
applied, greyscale and 16-bit images converted to 8-bit RGB, everything else refused with a
one-line :class:`ReconstructError`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import MiLegoError


class ReconstructError(MiLegoError, ValueError):
    """A photo (or a reconstruction folder) that cannot be used; the message says why."""


@dataclass
class Photo:
    """An input photo: ``rgb`` uint8 (H, W, 3) display sRGB, upright; ``notes``: what was converted."""

    path: Path
    rgb: np.ndarray
    notes: list[str] = field(default_factory=list)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.rgb.shape[1]), int(self.rgb.shape[0])


def load_photo(path: str | os.PathLike) -> Photo:
    """Read ``path`` as an upright 8-bit RGB photo. Raises :class:`ReconstructError` when it is
    missing, unreadable, not an image, animated, or of a pixel format that cannot be converted."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    p = Path(path)
    if not p.exists():
        raise ReconstructError(f"{p}: no such file")
    if p.is_dir():
        raise ReconstructError(f"{p}: a folder, not a photo (give PNG / JPEG files)")
    notes: list[str] = []
    try:
        with Image.open(p) as im:
            im.load()
            fmt = im.format
            exif_or = im.getexif().get(0x0112, 1) if hasattr(im, "getexif") else 1
            im = ImageOps.exif_transpose(im)
            if exif_or not in (None, 1):
                notes.append(f"applied EXIF orientation {exif_or}")
            if im.mode in ("P", "PA", "CMYK", "YCbCr", "LAB", "HSV"):
                notes.append(f"{im.mode} image converted to RGB")
                im = im.convert("RGBA" if im.mode == "PA" or "transparency" in im.info else "RGB")
            mode = im.mode
            arr = np.asarray(im)
    except UnidentifiedImageError:
        raise ReconstructError(f"{p}: not an image Pillow can read (give a PNG or JPEG photo)") from None
    except (OSError, ValueError, SyntaxError) as e:
        raise ReconstructError(f"{p}: unreadable image ({type(e).__name__}: {str(e).strip()[:120]})") from None
    rgb = _to_rgb8(arr, mode, p, notes)
    if fmt not in ("PNG", "JPEG", "MPO"):
        notes.append(f"{fmt} image")
    if min(rgb.shape[:2]) < 16:
        raise ReconstructError(f"{p}: {rgb.shape[1]} x {rgb.shape[0]} pixels is too small to hold a face")
    return Photo(p, rgb, notes)


def _to_rgb8(arr: np.ndarray, mode: str, p: Path, notes: list[str]) -> np.ndarray:
    """Pillow array of ``mode`` -> uint8 (H, W, 3)."""
    if mode in ("RGB",):
        return np.ascontiguousarray(arr, dtype=np.uint8)
    if mode in ("RGBA", "RGBa"):
        notes.append("dropped the alpha channel")
        return np.ascontiguousarray(arr[..., :3], dtype=np.uint8)
    if mode in ("L", "LA", "1"):
        g = arr[..., 0] if arr.ndim == 3 else arr
        g = (g.astype(np.uint8) * 255) if mode == "1" else g.astype(np.uint8)
        notes.append("greyscale photo converted to RGB (the albedo will be grey)")
        return np.ascontiguousarray(np.repeat(g[..., None], 3, axis=2))
    if mode.startswith("I;16") or mode in ("I", "F"):
        a = arr.astype(np.float64)
        if a.ndim == 3:
            a = a[..., 0]
        if not np.isfinite(a).all():
            raise ReconstructError(f"{p}: the image holds NaN or inf pixels")
        top = 65535.0 if mode != "F" else max(float(a.max()), 1e-12)
        if mode == "I" and a.max() > 65535:
            raise ReconstructError(f"{p}: 32-bit integer pixels (convert it to an 8-bit RGB PNG or JPEG)")
        g = np.clip(np.round(a / top * 255.0), 0, 255).astype(np.uint8)
        notes.append(f"{'16-bit' if mode != 'F' else 'floating-point'} greyscale photo converted to 8-bit RGB "
                     "(the albedo will be grey)")
        return np.ascontiguousarray(np.repeat(g[..., None], 3, axis=2))
    if arr.ndim == 3 and arr.shape[2] >= 3 and arr.dtype == np.uint16:  # 16-bit RGB (some Pillow builds)
        notes.append("16-bit photo converted to 8 bits")
        return np.ascontiguousarray(np.round(arr[..., :3] / 257.0).astype(np.uint8))
    raise ReconstructError(f"{p}: pixel format {mode} (convert it to an 8-bit RGB PNG or JPEG first)")
