"""The host's threads for assembling matrices and for their products: how many
(``host_threads``, limited per thread by ``thread_limit``) and a map over them."""
from __future__ import annotations

import os
import threading
from contextlib import contextmanager

_LOCAL = threading.local()              # ``threads``: this thread's own limit (``thread_limit``)


@contextmanager
def thread_limit(n: int):
    """Within the block, this thread's assembly uses at most ``n`` threads (a camera assembled
    beside a larger one: its own threads would only contend for the cores the other has)."""
    old = getattr(_LOCAL, "threads", None)
    _LOCAL.threads = max(1, int(n))
    try:
        yield
    finally:
        _LOCAL.threads = old


def host_threads() -> int:
    """Threads of a host product or assembly: this thread's ``thread_limit``, else
    ``$FLAME_TOMOGRAPHY_THREADS``, else the cores this process may use."""
    limit = getattr(_LOCAL, "threads", None)
    if limit:
        return limit
    env = os.environ.get("FLAME_TOMOGRAPHY_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def map_threads(f, items):
    """``[f(i) for i in items]`` on ``host_threads`` threads (numpy's and scipy's large loops
    release the GIL)."""
    items = list(items)
    if len(items) < 2 or host_threads() < 2:
        return [f(i) for i in items]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=min(len(items), host_threads()), thread_name_prefix="ft-asm") as pool:
        return list(pool.map(f, items))
