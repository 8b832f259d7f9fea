"""Keep glibc from returning freed tensor memory to the OS between gradient steps."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["tune_malloc"]

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_APPLIED: dict[str, int] | None = None


def tune_malloc(*, mmap_threshold: int = 256 * 2**20, trim_threshold: int = 1 * 2**30) -> dict[str, int] | None:
    """Raise glibc's mmap and trim thresholds for this process; returns what was set, or None.

    A gradient step on these small networks allocates and frees a few dozen activation tensors of
    0.1-1 MB. Above glibc's mmap threshold each one is a fresh ``mmap`` whose pages fault in on first
    touch and go back to the OS on ``free``, so an elementwise op such as a ReLU costs several times
    its arithmetic. With the thresholds raised, freed blocks stay in the heap and are reused. The
    same advice as torch's CPU performance guide (jemalloc / tcmalloc), without a dependency
    (docs/performance.md has its measured gain).

    Applies to allocations made after the call; a no-op (None) off glibc or when
    ``TORCHRL_MGSPA_NO_MALLOC_TUNING`` is set. Memory freed by the process is then kept for reuse
    (up to ``trim_threshold``) instead of being returned at once.

    Keyword Args:
        mmap_threshold: allocations at least this large still get their own mapping (bytes).
        trim_threshold: free heap top kept before trimming (bytes).
    """
    global _APPLIED
    if _APPLIED is not None:
        return _APPLIED
    if os.environ.get("TORCHRL_MGSPA_NO_MALLOC_TUNING") or not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    if mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) != 1 or mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) != 1:
        return None
    _APPLIED = {"mmap_threshold": int(mmap_threshold), "trim_threshold": int(trim_threshold)}
    return _APPLIED
