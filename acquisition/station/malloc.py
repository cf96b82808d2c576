"""Process-wide malloc tuning for processes that handle frame-sized buffers (the daemon's bus, the
MCAP writer process). A module of its own so a bare child process can apply it without importing
the bus (zenoh, pydantic)."""

from __future__ import annotations

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8  # <malloc.h>
_malloc_tuned = 0


def keep_freed_memory(limit_bytes: int) -> bool:
    """Make glibc's malloc reuse freed frame-sized buffers (process-wide, idempotent).

    By default glibc serves allocations above 32 MiB with their own mmap and unmaps them on
    free, and a thread's arena unmaps a sub-heap as soon as it is empty, so every frame's
    serialised bytes, zenoh's copy of them and the subscriber's decoded copy arrive in fresh
    pages that the kernel faults in and zeroes: SerializeToString of a 38 MB PointCloud took
    100-120 ms instead of 20 ms, ``ZBytes(data)`` 50 ms instead of 10 ms. Allocations up to
    ``limit_bytes`` now come from the heap, up to ``limit_bytes`` of free memory stays there,
    and threads started from now on share the main arena, the one that keeps its memory
    (threads that already allocated keep their arenas). Returns False if this is not glibc.
    """
    global _malloc_tuned
    if limit_bytes <= 0 or limit_bytes <= _malloc_tuned:
        return _malloc_tuned > 0
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to tune
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    limit = min(int(limit_bytes), 2**31 - 1)
    ok = bool(mallopt(_M_MMAP_THRESHOLD, limit)) and bool(mallopt(_M_TRIM_THRESHOLD, limit)) \
        and bool(mallopt(_M_ARENA_MAX, 1))
    if ok:
        _malloc_tuned = limit
    return ok
