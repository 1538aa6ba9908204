"""When the engine's compiled (numba) kernels run instead of their numpy references.

Every compiled kernel that has a numpy reference is bound to it bit for bit by a test,
so which one runs never changes a result. Compiling costs seconds once per machine (the
on-disk cache keeps it afterwards), while on a handful of items the reference is as fast:
below :data:`COMPILE_MIN_ITEMS` items the reference runs, so a small run — the demo's
three drones — compiles nothing and a cold start stays short.
"""

import numba
import numpy as np

#: Items (links, deliveries, table entries) from which a compiled kernel pays.
COMPILE_MIN_ITEMS = 1024


@numba.njit(cache=True, inline="always")
def ix(i):  # pragma: no cover - compiled
    """An index known to be ≥ 0, as unsigned, for compiled kernels: numba then reads
    ``a[ix(i)]`` without its negative-index wraparound (a compare and a select per
    read, and a loop over such reads is not vectorized). About −10 % of the 2-hop
    kernel and of its compaction, −10 to −20 % of the neighbour cache's merge at
    10 000 robots (measured alone on captured inputs).

    Inlined into ``cache=True`` kernels of other modules: numba checks a cached
    kernel against its own file only, so after editing this function clear the
    caches (``__pycache__/*.nbi``, ``*.nbc``) or those kernels keep the old code."""
    return np.uint64(i)
