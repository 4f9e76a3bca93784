"""glibc's malloc from Python (ctypes): each function is a no-op, returning None or False, with
another C library or on another system.

``keep_freed_memory``: glibc hands a freed block of 128 KiB or more straight back to the OS
(``munmap``) and trims the top of its heap once 128 KiB there are free, so a loop whose every
pass allocates and frees the same few MB of temporaries pays for page faults on fresh memory in
every pass. ObserveNet's forward for one window (about 10 MB of temporaries) took from 0 to
900 minor page faults a call, by the heap's layout (over 500 in 6 of 10 processes measured),
and then 10-12 ms instead of 8.5-9 ms on this project's CPU (README's training section); with
the thresholds raised, 0-7 faults and 8.5-9 ms in every process.
"""

from __future__ import annotations

import ctypes
from functools import lru_cache

_M_TRIM_THRESHOLD = -1  # mallopt parameters, <malloc.h>
_M_MMAP_THRESHOLD = -3


@lru_cache(maxsize=1)
def _libc():
    try:
        return ctypes.CDLL(None)  # the C library this process already runs on
    except (OSError, TypeError):
        return None


def _function(name: str, argtypes: list, restype):
    f = getattr(_libc(), name, None)
    if f is not None:
        f.argtypes, f.restype = argtypes, restype
    return f


@lru_cache(maxsize=1)
def malloc_trim():
    """glibc's ``malloc_trim``, or None (another C library, another system)."""
    return _function("malloc_trim", [ctypes.c_size_t], ctypes.c_int)


def keep_freed_memory(mmap_threshold_bytes: int = 8 << 20, trim_threshold_bytes: int = 64 << 20) -> bool:
    """Process-wide: serve blocks below ``mmap_threshold_bytes`` from the heap (not a fresh
    ``mmap`` each) and keep up to ``trim_threshold_bytes`` of free heap top mapped for reuse.
    An explicit ``malloc_trim(0)`` (``observenet.eval.closed_loop.release_memory``) still
    returns the free pages. Returns whether glibc took both settings."""
    if not 0 < mmap_threshold_bytes <= 32 << 20 or trim_threshold_bytes < 0:  # glibc's own bounds
        raise ValueError(f"mmap_threshold_bytes must be in (0, 32 MiB] and trim_threshold_bytes >= 0, "
                         f"got {mmap_threshold_bytes} and {trim_threshold_bytes}")
    mallopt = _function("mallopt", [ctypes.c_int, ctypes.c_int], ctypes.c_int)
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_bytes))) and \
        bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_bytes)))
