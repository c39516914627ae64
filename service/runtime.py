"""Process-wide tuning for the hot paths, applied once by each entry point: the CLI, for every command, and each
simulator job-slot process (``clients.sim.slots``)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's ceiling on 64-bit

log = logging.getLogger(__name__)


def tune_allocator() -> bool:
    """Keep freed tensor memory in glibc's heap instead of returning it to the kernel, and serve every thread
    from one heap.

    A 10,000-rollout plan allocates tens of megabytes of temporaries; by default glibc serves each from a fresh
    mmap and unmaps it on free, so every plan pays the page faults again, which doubles its time on this CPU.
    Threads started later share the main heap (glibc otherwise gives each its own arena): measured here, a CPU
    worker's risk map took 14.0–14.1 ms a frame with one arena against 14.7 ms with its own, and `aras bench loop`
    ran 4–5 % more steps a second. The interpreter lock keeps threads from allocating at the same moment most of
    the time, so the shared heap's lock costs little. Call it before starting threads: one that has allocated
    keeps its arena. Returns whether the settings took (it is a no-op off glibc).
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    settings = ((_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX), (_M_TRIM_THRESHOLD, 1 << 30), (_M_ARENA_MAX, 1))
    tuned = all([bool(mallopt(option, value)) for option, value in settings])
    if not tuned:
        log.warning("could not tune glibc malloc; large plans will be slower")
    return tuned
