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


def test_shared_work_runs_each_item_once_whoever_takes_it():
    import threading
    import time

    from em3d_core.runtime import SharedWork

    seen = []
    lock = threading.Lock()
    owner = threading.get_ident()
    helper_took_one = threading.Event()

    def item(i):
        if threading.get_ident() == owner:
            helper_took_one.wait(5.0)        # let the helper in before the owner takes everything
        else:
            helper_took_one.set()
        time.sleep(0.002)
        with lock:
            seen.append((i, threading.get_ident()))
        return i * i

    work = SharedWork(item, range(40))
    helper = threading.Thread(target=work.run)
    helper.start()
    work.run()
    out = work.wait()
    helper.join()
    assert out == [i * i for i in range(40)]
    assert sorted(i for i, _ in seen) == list(range(40))              # each exactly once
    assert len({t for _, t in seen}) == 2                              # both threads took items
    work.run()                                                         # nothing left: returns at once
    assert len(seen) == 40


def test_shared_work_raises_the_items_error_in_the_owner():
    import pytest

    from em3d_core.runtime import SharedWork

    def item(i):
        if i == 3:
            raise ValueError("bad item")
        return i

    work = SharedWork(item, range(6))
    work.run()
    with pytest.raises(ValueError, match="bad item"):
        work.wait()


def test_depth_cue_with_a_helping_thread_equals_the_plain_cue(rng):
    """Window batches taken by another thread (diffraction_depth's ``share``) give the same cue."""
    import threading

    from em3d_core.depth_cue import diffraction_depth, s0_sliding_sum
    from recon_synth import plane_scene, synthetic_camera

    cam = synthetic_camera((384, 512))
    sc = plane_scene(cam, z0_m=0.8, tilt_rad=0.3, rng=rng)
    s0 = s0_sliding_sum(sc["raw"])
    plain = diffraction_depth(s0, cam, workers=1)
    helpers = []

    def share(work):
        t = threading.Thread(target=work.run)
        t.start()
        helpers.append(t)

    shared = diffraction_depth(s0, cam, share=share)
    for t in helpers:
        t.join()
    assert helpers
    for name in ("depth_m", "raw_depth_m", "confidence", "texture_snr", "angle_rad"):
        np.testing.assert_array_equal(getattr(shared, name), getattr(plain, name))
