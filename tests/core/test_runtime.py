"""runtime.map_parallel: the serial loop's results, and nested fan-outs that share the cores."""
from __future__ import annotations

import threading
import time

import numpy as np

from em3d_core.runtime import map_parallel


def _counting_leaf(lock: threading.Lock, running: list, peak: list, threads: set):
    def leaf(x: int) -> float:
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            threads.add(threading.get_ident())
        time.sleep(0.002)
        with lock:
            running[0] -= 1
        return float(np.sum(np.arange(x)))
    return leaf


def test_nested_fan_outs_give_the_serial_results(monkeypatch):
    monkeypatch.setenv("EM3D_THREADS", "2")
    leaf = _counting_leaf(threading.Lock(), [0], [0], set())
    got = map_parallel(lambda k: map_parallel(leaf, range(k, k + 6)), [10, 20, 30])
    assert got == [[float(np.sum(np.arange(x))) for x in range(k, k + 6)] for k in (10, 20, 30)]


def test_nested_fan_outs_beside_each_other_take_no_extra_threads(monkeypatch):
    """Two outer items running side by side on two cores: each one's nested fan-out runs on its
    own thread (no more leaves at once than cores)."""
    monkeypatch.setenv("EM3D_THREADS", "2")
    running, peak = [0], [0]
    leaf = _counting_leaf(threading.Lock(), running, peak, set())
    both = threading.Barrier(2)

    def branch(k: int) -> list:
        both.wait()                        # both outer items are running
        return map_parallel(leaf, range(k, k + 6))

    map_parallel(branch, [10, 20])
    assert peak[0] <= 2


def test_a_nested_fan_out_alone_uses_the_free_cores(monkeypatch):
    monkeypatch.setenv("EM3D_THREADS", "2")
    threads: set = set()
    leaf = _counting_leaf(threading.Lock(), [0], [0], threads)
    # an outer item running alone (the other has finished): its nested fan-out uses both cores,
    # its own thread's included as it waits
    def late() -> list:
        time.sleep(0.05)                   # the other outer item has long finished
        return map_parallel(leaf, range(8))

    map_parallel(lambda f: f(), [late, lambda: None])
    assert len(threads) == 2
