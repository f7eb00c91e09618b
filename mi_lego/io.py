"""Small I/O helpers shared by every stage: atomic writes, run records."""

from __future__ import annotations

import contextlib
import os
import platform
import sys
import tempfile
from pathlib import Path
from typing import Iterator


_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    A job killed while writing leaves the previous file intact (``os.replace`` is
    atomic on POSIX within one file system). The temporary file keeps ``path``'s
    suffix so writers that dispatch on the extension (trimesh, numpy) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; the result should be an ordinary file
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (temp file + rename)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def package_versions(names: tuple[str, ...] = ("mi_lego", "torch", "numpy", "scipy", "trimesh",
                                                "mitsuba", "drjit")) -> dict[str, str]:
    """Versions of the packages that shape results, for run records.

    Packages that are not installed are reported as ``"missing"``; nothing is imported
    that is not already importable (mitsuba is only queried through its metadata).
    """
    from importlib import metadata

    out: dict[str, str] = {}
    for name in names:
        dist = {"mi_lego": "mi-lego"}.get(name, name)
        try:
            out[name] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def _cpu_facts() -> dict[str, str]:
    """CPU model and widest SIMD extension from /proc/cpuinfo (Linux; empty elsewhere).

    Dr.Jit's LLVM kernels and Embree run 16 lanes wide with AVX-512 and 8 with AVX2, so the
    same shared host type can trace rays 2-3x faster from one day to the next."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return {}
    out: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and "cpu_model" not in out:
            out["cpu_model"] = value.strip()
        elif key == "flags" and "simd" not in out:
            flags = set(value.split())
            out["simd"] = next((f for f in ("avx512f", "avx2", "avx", "sse4_2") if f in flags), "none")
    return out


def machine_info() -> dict[str, str | int]:
    """Facts about the machine a result was computed on (CPU model and SIMD level where the OS
    reports them)."""
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count() or 0,
        **_cpu_facts(),
    }
