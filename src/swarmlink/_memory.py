"""Keep freed memory for reuse (glibc): what a large swarm's process asks of malloc.

A step of a 100 000-robot swarm allocates and frees ~0.6–1 GB of arrays of 38–260 MB
each (per-link values, gathered message columns, the 2-hop kernel's output rows).
glibc serves any block above 32 MB (the most its mmap threshold can be set to) with a
fresh ``mmap`` and returns it with ``munmap`` when freed, so every step faults those
pages in again and the kernel zeroes them: 0.22–0.32 s of system time per step, 15–20 %
of the step. :func:`keep_freed_memory` sets ``M_MMAP_MAX = 0`` (blocks come from the
heap) and a trim threshold of 2 GiB, the most ``mallopt`` takes (the heap is not shrunk
after each step: a step frees less than that at its top), so the next step reuses the
same pages. Measured at 100 000 robots, same minutes: system time 0.006 s a step, the
step −13 to −28 %, peak RSS +13–19 % (heap fragmentation). At 1 000 and 10 000 robots the
blocks stay under the threshold and glibc already reuses them: no gain.

The setting is process-wide, cannot be undone and changes no result. The process keeps
its freed memory until it exits, and a pattern of large frees with small survivors in
between can pin far more than the live data (a reviewer's probe: 1.3 GB resident
against 32 MB), so the library never sets it on its own: ``swarmlink run`` (one
simulation per process) and ``benchmarks/sim.py`` call it from
:data:`KEEP_FREED_MIN_ROBOTS` robots; sweep and Dask workers do not.
``SWARMLINK_MALLOC=default`` in the environment makes it a no-op. Elsewhere than glibc
(macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import os
import platform

__all__ = ["KEEP_FREED_MIN_ROBOTS", "MALLOC_ENV", "keep_freed_memory"]

#: Swarms from this many robots get :func:`keep_freed_memory` (``swarmlink run``).
KEEP_FREED_MIN_ROBOTS = 20_000
#: ``default`` here: leave malloc's settings alone.
MALLOC_ENV = "SWARMLINK_MALLOC"

# glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_TRIM_THRESHOLD_BYTES = 2**31 - 1  # mallopt takes an int

_applied = False


def keep_freed_memory() -> bool:
    """Ask glibc to serve large blocks from the heap and keep freed ones (see the module
    docstring). Returns whether the setting is in force (idempotent: once set, later
    calls return True without calling malloc again)."""
    global _applied
    if _applied:
        return True
    if os.environ.get(MALLOC_ENV, "").strip().lower() == "default":
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int  # 1 on success
    # Heap blocks first: should the second call fail, the first alone is harmless.
    ok = mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_BYTES) == 1
    _applied = bool(ok)
    return _applied
