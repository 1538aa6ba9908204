"""When the engine's compiled (numba) kernels run instead of their numpy references.

Every compiled kernel that has a numpy reference is bound to it bit for bit by a test,
so which one runs never changes a result. Compiling costs seconds once per machine (the
on-disk cache keeps it afterwards), while on a handful of items the reference is as fast:
below :data:`COMPILE_MIN_ITEMS` items the reference runs, so a small run — the demo's
three drones — compiles nothing and a cold start stays short.
"""

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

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


@intrinsic
def prefetch(typingctx, arr, idx):  # pragma: no cover - compiled
    """Hint that ``arr[idx]`` (1-D ``arr``) will be read soon (LLVM's prefetch: read,
    keep in all cache levels); it changes no value, only when the line arrives. For
    reads whose addresses are known ahead but scattered over a table larger than the
    caches (gathers through a permutation, a receiver's senders' chunks). Only loads
    with a dependent chain gain (a hash probe, a merge's comparisons): numpy's ``take``
    of independent rows is faster than a compiled gather with prefetches. Like
    :func:`ix`, it is compiled into other modules' cached kernels: after editing it,
    clear their numba caches."""
    sig = types.void(arr, idx)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        i32 = ir.IntType(32)
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
        builder.call(fn, [builder.bitcast(ptr, i8p), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()

    return sig, codegen
