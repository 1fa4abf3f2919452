"""Process-level settings for reconstructing full frames (the ``em3d reconstruct`` command, the speed
benchmark); the numerics never depend on them.

Why. A full frame's reconstruction allocates and frees many full-grid temporaries (1.25 Mpx float64:
10 MB each). glibc serves blocks of that size by ``mmap`` and returns them to the system when they
are freed (or trims its heap top), so every temporary starts on fresh pages: one page fault per
4 KiB on first touch. In the project's virtual machines (free-page reporting to the host) a fault
costs ~10 us, i.e. ~25 ms for each fresh 10 MB array -- about 0.2 s of a frame's reconstruction
went to page faults. Keeping freed memory in the process's heap lets later temporaries reuse pages
that are already mapped.

Two more sources of fresh pages, measured with ``perf record -e page-faults`` on the speed frame
(~12k faults per warm reconstruction): the worker threads' own malloc arenas (each thread of the
fan-out gets a secondary arena, whose 64 MiB heaps glibc unmaps or ``MADV_DONTNEED``-shrinks when
they empty, so a thread's temporaries start on fresh pages again) and blocks above the mmap
threshold (32 MiB at most: SuperLU's factor storage, a few full-grid stacks), which always come
from and go back to ``mmap``. One arena for all threads and no mmap'd chunks leave ~4k faults,
nearly all inside SuperLU's first writes to its (over-allocated, partly touched) factor storage.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterable

__all__ = ["retain_freed_memory", "max_threads", "map_parallel", "SharedWork"]


def max_threads() -> int:
    """Threads the reconstruction may run at once: ``EM3D_THREADS`` if set (>= 1), else one per core.

    The reconstruction fans independent work out to threads (window batches of the depth cue,
    segments of the joint solve and the relief fit, separate filters, row strips); ``EM3D_THREADS=1``
    runs all of it serially (the same results).
    """
    env = os.environ.get("EM3D_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            pass
    return max(1, os.cpu_count() or 1)


#: work items of map_parallel running now (a thread waiting for its own nested fan-out does not count)
_running = 0
_running_lock = threading.Lock()
_local = threading.local()


def _add_running(k: int) -> None:
    global _running
    with _running_lock:
        _running += k


def map_parallel(fn: Callable[[Any], Any], items: Iterable[Any], *, threads: int | None = None) -> list:
    """``[fn(x) for x in items]``, on up to ``threads`` threads (default :func:`max_threads`).

    For independent pieces of work that spend their time in numpy, scipy and the FFTs, which release
    the GIL (window batches, row strips, per-segment solves, separate filters). Each piece must write
    only its own part of any shared output, so that the results are those of the serial loop.

    Nested fan-outs share the cores: a call made inside another's work item gets at most the
    threads that :func:`max_threads` leaves beside the items running at the moment of the call (its
    own included, as it waits), so that two branches of work side by side do not each start a
    thread per core (more runnable threads than cores only add switching, GIL hand-offs and cache
    misses; on the speed frame ~0.05-0.1 s of CPU). The share is fixed when the call starts (an
    item that ends later does not lend its core to a running nested call). The number of threads
    never changes the results.
    """
    items = list(items)
    n = min(max_threads() if threads is None else max(1, int(threads)), len(items))
    nested = getattr(_local, "worker", False)
    if n > 1 and nested:
        with _running_lock:
            n = min(n, max(1, max_threads() - _running + 1))
    if n <= 1:
        return [fn(x) for x in items]

    def run(x: Any) -> Any:
        _local.worker = True
        _add_running(1)
        try:
            return fn(x)
        finally:
            _add_running(-1)

    if nested:
        _add_running(-1)            # this item waits for its nested ones
    try:
        with ThreadPoolExecutor(n) as pool:
            return list(pool.map(run, items))
    finally:
        if nested:
            _add_running(1)


class SharedWork:
    """Independent work items that any thread may take in turn, each run exactly once.

    The owner calls :meth:`run` and then :meth:`wait`; another branch of work that finishes early
    may call :meth:`run` too and take the items still left, so that its core does not sit idle while
    the owner works alone (the depth cue beside the polarimetry: :mod:`em3d_core.reconstruct`). As
    with :func:`map_parallel`, each item must write only its own part of any shared output; the
    results do not depend on which thread ran which item.
    """

    def __init__(self, fn: Callable[[Any], Any], items: Iterable[Any]):
        self._fn = fn
        self._items = list(items)
        self._next = 0
        self._done = 0
        self._error: BaseException | None = None
        self._cond = threading.Condition()
        self.results: list = [None] * len(self._items)

    def run(self) -> None:
        """Run items until none is left to take (returns at once when all are taken)."""
        while True:
            with self._cond:
                i = self._next
                if i >= len(self._items) or self._error is not None:
                    return
                self._next += 1
            try:
                self.results[i] = self._fn(self._items[i])
            except BaseException as exc:       # re-raised by wait(), in the owner's thread
                with self._cond:
                    self._error = exc
                    self._done = len(self._items)
                    self._cond.notify_all()
                return
            with self._cond:
                self._done += 1
                self._cond.notify_all()

    def wait(self) -> list:
        """Block until every item has run (on any thread); the results in item order."""
        with self._cond:
            while self._done < len(self._items):
                self._cond.wait()
        if self._error is not None:
            raise self._error
        return self.results


_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -2, -3, -4, -8


def retain_freed_memory(*, mmap_threshold_bytes: int = 32 << 20, trim_threshold_bytes: int = 1 << 30,
                        top_pad_bytes: int = 64 << 20, mmap_chunks: bool = False, one_arena: bool = True) -> bool:
    """Ask glibc's allocator to keep freed memory for reuse (``mallopt``); process-wide.

    Call it early, before the fan-out's first threads (a thread that already has its own arena
    keeps it).

    Parameters
    ----------
    mmap_threshold_bytes : blocks below this come from the heap, not from ``mmap`` (glibc's
        maximum is 32 MiB on 64-bit systems); only matters with ``mmap_chunks``.
    trim_threshold_bytes : free memory at the heap top kept before it is returned to the system.
    top_pad_bytes : extra memory requested each time the heap grows.
    mmap_chunks : allow blocks above the threshold to be mmap'd (glibc's default); False: every
        block comes from the heap (``M_MMAP_MAX`` 0), so that large blocks reuse mapped pages too.
    one_arena : all threads allocate from the main arena (``M_ARENA_MAX`` 1), whose heap keeps its
        memory; the fan-out's threads allocate few, large blocks, so the shared lock costs nothing.

    Returns
    -------
    bool : whether the settings were applied (False where the C library is not glibc). The resident
    memory then stays near its peak until the process ends (the peak itself is unchanged).
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_bytes)) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_bytes)) == 1
    ok &= mallopt(_M_TOP_PAD, int(top_pad_bytes)) == 1
    if not mmap_chunks:
        ok &= mallopt(_M_MMAP_MAX, 0) == 1
    if one_arena:
        ok &= mallopt(_M_ARENA_MAX, 1) == 1
    return bool(ok)
