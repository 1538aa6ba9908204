"""When the engine's compiled (numba) kernels run instead of their numpy references.

Every compiled kernel that has a numpy reference is bound to it bit for bit by a test,
so which one runs never changes a result. Compiling costs seconds once per machine (the
on-disk cache keeps it afterwards), while on a handful of items the reference is as fast:
below :data:`COMPILE_MIN_ITEMS` items the reference runs, so a small run — the demo's
three drones — compiles nothing and a cold start stays short.
"""

#: Items (links, deliveries, table entries) from which a compiled kernel pays.
COMPILE_MIN_ITEMS = 1024
