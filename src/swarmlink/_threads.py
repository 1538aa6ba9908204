"""Kept thread pools for the optional second core (``threads`` ≥ 2).

One pool per (name, workers), made on first use and kept for the process: starting
threads every step would cost more than a small step. A forked child inherits the pools
but not their threads, so it would wait forever on its first task (the fleet forks nodes
from a zygote): it starts its own pools instead.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

__all__ = ["kept_pool"]

_POOLS: dict[tuple[str, int], ThreadPoolExecutor] = {}
os.register_at_fork(after_in_child=_POOLS.clear)


def kept_pool(name: str, workers: int) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` threads named ``name`` (thread name prefix)."""
    pool = _POOLS.get((name, workers))
    if pool is None:
        pool = _POOLS[name, workers] = ThreadPoolExecutor(workers, thread_name_prefix=name)
    return pool
