"""Choosing the Mitsuba variant and checking that its Dr.Jit backend can run.

Mitsuba's variant is process-global; every public entry point of
:mod:`mi_lego.render` calls :func:`use_variant` first so that mixing it with other
Mitsuba code fails loudly rather than silently rendering on another backend.
"""

from __future__ import annotations

import os
from contextlib import contextmanager

import numpy as np

from .errors import RenderError

#: The default variant: CPU, differentiable, RGB (``$MI_LEGO_VARIANT`` overrides it, e.g.
#: ``cuda_ad_rgb`` to run the render tests and benchmarks on a GPU).
DEFAULT_VARIANT = os.environ.get("MI_LEGO_VARIANT", "llvm_ad_rgb")


def use_variant(variant: str = DEFAULT_VARIANT, threads: int | None = None):
    """Select ``variant`` (e.g. ``"llvm_ad_rgb"``, ``"cuda_ad_rgb"``) and return the ``mitsuba`` module.

    ``threads`` sets Dr.Jit's worker-thread count for the LLVM backend (``None``: leave it).
    Raises :class:`RenderError` when the variant is unknown or its backend cannot start
    (no libLLVM >= 15 for ``llvm_*``, no CUDA driver / GPU for ``cuda_*``).
    """
    import drjit as dr
    import mitsuba as mi

    if variant not in mi.variants():
        raise RenderError(f"Mitsuba variant {variant!r} is not available in this build; "
                          f"choose one of {', '.join(mi.variants())}")
    backend = dr.JitBackend.LLVM if variant.startswith("llvm") else (
        dr.JitBackend.CUDA if variant.startswith("cuda") else None)
    if backend is not None and not dr.has_backend(backend):
        if backend == dr.JitBackend.LLVM:
            hint = os.environ.get("DRJIT_LIBLLVM_PATH")
            raise RenderError(
                "Dr.Jit's LLVM backend is unavailable: libLLVM >= 15 was not found"
                + (f" at DRJIT_LIBLLVM_PATH={hint}" if hint else "")
                + ". Install it (Debian/Ubuntu: `apt-get install -y libllvm19`) or point "
                "DRJIT_LIBLLVM_PATH at the libLLVM .so file.")
        raise RenderError(f"variant {variant!r} needs a CUDA GPU and driver, and none was found; "
                          "use variant='llvm_ad_rgb'")
    if mi.variant() != variant:
        mi.set_variant(variant)
    if threads is not None and backend == dr.JitBackend.LLVM:
        dr.set_thread_count(int(threads))
    return mi


@contextmanager
def single_threaded(variant: str = DEFAULT_VARIANT):
    """Run the block with one Dr.Jit (LLVM) worker thread and one torch thread; both counts are
    restored afterwards, also on an error.

    What it is for: bit-reproducible optimisation. Forward renders are bit-identical at any
    thread count, but the adjoint's float scatter-adds land in a different order on 2+ threads
    (differences of 1e-7 relative), and a few hundred optimiser steps amplify them
    (``docs/reconstruct.md``, "Bit-reproducible fits"). With one thread each, the same input
    gives the same bytes, in one process and across processes. It costs the second core.
    Write EXRs with :func:`mi_lego.render.write_exr` (OpenEXR), not ``mi.Bitmap.write``, inside the
    block: the latter hung at one thread (``../shared/design/mitsuba_notes.md``).
    ``variant``: as for :func:`use_variant` (the thread count belongs to the LLVM backend)."""
    import drjit as dr
    import torch

    use_variant(variant)
    dr_before = dr.thread_count() if variant.startswith("llvm") else None  # None: use_variant leaves it
    torch_before = torch.get_num_threads()
    try:
        use_variant(variant, threads=1)
        torch.set_num_threads(1)
        yield
    finally:
        use_variant(variant, threads=dr_before)
        torch.set_num_threads(torch_before)


def gpu_available() -> bool:
    """True when the ``cuda_ad_rgb`` variant can run here (for skipping tests)."""
    try:
        import drjit as dr
        import mitsuba as mi

        return "cuda_ad_rgb" in mi.variants() and dr.has_backend(dr.JitBackend.CUDA)
    except Exception:  # noqa: BLE001 - any failure means "no GPU path"
        return False


#: numpy dtype of the Dr.Jit array types :func:`owned` is used with (by class name)
_NUMPY_DTYPES = {"Float": "float32", "Float32": "float32", "Float64": "float64", "UInt32": "uint32",
                 "UInt": "uint32", "Int32": "int32", "Int": "int32"}
#: Dr.Jit emits aligned vector loads for mapped memory on this boundary, unaligned ones otherwise
_ALIGN = 64


def _aligned(values, dtype) -> np.ndarray:
    """``values`` as a C-contiguous numpy array of ``dtype`` whose data start on a
    :data:`_ALIGN`-byte boundary (copied only when they do not)."""
    a = np.ascontiguousarray(values, dtype=dtype)
    if a.ctypes.data % _ALIGN == 0:
        return a
    raw = np.empty(a.nbytes + _ALIGN, dtype=np.uint8)
    start = -raw.ctypes.data % _ALIGN
    out = raw[start:start + a.nbytes].view(a.dtype).reshape(a.shape)
    out[...] = a
    return out


def owned(array_type, values):
    """``values`` (numpy / sequence) as a Dr.Jit array of ``array_type`` in memory that Dr.Jit
    allocated itself (evaluated).

    Constructing a Dr.Jit array from numpy *maps* numpy's buffer, and kernels reading mapped
    memory are specialised on its alignment (aligned vector loads when the buffer starts on a
    64-byte boundary, unaligned ones otherwise), which varies from one allocation to the next:
    the same kernel then hashes differently in another process (a kernel-cache miss in every
    new process) or after a re-allocation (a kernel compiled or loaded in the middle of a
    training run, at an iteration that depends on the allocator). So the values are first put
    on a 64-byte boundary, then copied into a fresh Dr.Jit buffer by a kernel that is
    always the same one."""
    import drjit as dr

    dtype = _NUMPY_DTYPES.get(array_type.__name__)
    mapped = array_type(_aligned(values, dtype)) if dtype is not None else array_type(values)
    # ``mapped + opaque 0`` runs a kernel into a new buffer; a literal 0 or a gather with
    # arange indices would be simplified back to ``mapped``. (x + 0 keeps every value; only
    # a float -0.0 becomes +0.0.)
    out = mapped + dr.opaque(array_type, 0)
    dr.eval(out)
    return out
