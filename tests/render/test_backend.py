"""mi_lego.render.backend: ``owned`` makes one copy kernel whatever the source buffer's alignment;
``single_threaded`` gives the caller's thread counts back."""

import drjit as dr
import numpy as np
import pytest

from mi_lego.render.backend import owned, use_variant


def _copy_kernel_hashes(array_type, arrays):
    hashes = []
    for a in arrays:
        dr.kernel_history()  # clears
        dr.set_flag(dr.JitFlag.KernelHistory, True)
        try:
            out = owned(array_type, a)
            hist = dr.kernel_history()
        finally:
            dr.set_flag(dr.JitFlag.KernelHistory, False)
        np.testing.assert_array_equal(np.array(out), a)
        hashes.append({k["hash"] for k in hist if str(k["type"]).endswith("JIT")})
    return hashes


def test_owned_copy_kernel_does_not_depend_on_alignment():
    """Dr.Jit specialises kernels that read mapped numpy memory on whether it starts on a
    64-byte boundary; before owned() realigned its input, the renderer's position copy had two
    variants and the 500-iteration test saw one of them loaded at a random iteration."""
    mi = use_variant()
    n = 3001
    rng = np.random.default_rng(0)
    views = []
    for off_bytes in (0, 4, 16, 32):
        raw = np.zeros(n + 64, np.float32)
        start = (-raw.ctypes.data % 64 + off_bytes) // 4
        v = raw[start:start + n]
        v[:] = rng.standard_normal(n)
        assert v.ctypes.data % 64 == off_bytes
        views.append(v)
    hashes = _copy_kernel_hashes(mi.Float, views)
    assert all(h == hashes[0] and len(h) == 1 for h in hashes), hashes
    ints = [np.arange(7, dtype=np.int64), list(range(7))]  # other dtypes and sequences convert
    assert [list(np.array(owned(mi.UInt32, x))) for x in ints] == [list(range(7))] * 2


def test_single_threaded_restores_the_thread_counts_on_error():
    """single_threaded sets one Dr.Jit and one torch thread inside the block and gives back the
    caller's counts afterwards, also when the block raises."""
    import torch

    from mi_lego.render.backend import single_threaded

    before = (dr.thread_count(), torch.get_num_threads())
    with pytest.raises(RuntimeError, match="inside"):
        with single_threaded():
            assert (dr.thread_count(), torch.get_num_threads()) == (1, 1)
            raise RuntimeError("inside")
    assert (dr.thread_count(), torch.get_num_threads()) == before
