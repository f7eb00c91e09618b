"""Rendering: camera rigs from ``scenes/*.xml``, the differentiable renderer, AOVs, EXR I/O
and image comparison. Everything runs on Mitsuba 3 (``llvm_ad_rgb`` by default).

- :class:`Renderer` -- ``renderer(verts (B, V, 3)) -> images (B, n_views, H, W, 3)``, differentiable.
- :func:`read_rig`, :class:`Rig`, :class:`View` -- the rig information in a scene file.
- :func:`write_exr`, :func:`read_exr` -- float32 multi-channel EXR with header metadata.
- :func:`compare_images` -- RMSE, relMSE, PSNR / SSIM (display sRGB), CIEDE2000, Z-test.
- :func:`single_threaded` -- a block with one Dr.Jit and one torch thread: bit-reproducible optimisation.
- :class:`RenderError` -- rig / renderer problems (mesh problems raise ``mi_lego.mesh.MeshError``).

Frame, rig and integrator choices: ``docs/render.md``.
"""

from .backend import DEFAULT_VARIANT, gpu_available, single_threaded, use_variant
from .errors import RenderError
from .rig import Jitter, Rig, View, draw_jitter, read_rig
from .renderer import PROJECTIVE, SHADING_ONLY, Renderer
from .aov import AOV_CHANNELS
from .exr import read_exr, write_exr
from .compare import compare_images, z_test

__all__ = [
    "DEFAULT_VARIANT", "gpu_available", "single_threaded", "use_variant", "RenderError",
    "Jitter", "Rig", "View", "draw_jitter", "read_rig",
    "PROJECTIVE", "SHADING_ONLY", "Renderer", "AOV_CHANNELS",
    "read_exr", "write_exr", "compare_images", "z_test",
]
