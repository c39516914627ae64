"""Process-wide tuning for the engine's hot paths, applied once by each entry point (CLI, app, benchmark)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's ceiling on 64-bit

log = logging.getLogger(__name__)


def tune_allocator() -> bool:
    """Keep freed tensor memory in glibc's heap instead of returning it to the kernel.

    A 10,000-rollout plan allocates tens of megabytes of temporaries; by default glibc serves each from a fresh
    mmap and unmaps it on free, so every plan pays the page faults again, which doubles its time on this CPU.
    Returns whether the setting took (it is a no-op off glibc).
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    tuned = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)) and bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30))
    if not tuned:
        log.warning("could not tune glibc malloc; large plans will be slower")
    return tuned
