"""``em3d bench`` on Dask (``--workers`` / ``--scheduler``): the same summary as one process, the same cache.

A two-run suite (256 px windows, 2 spp, a group over both) is run in this process with its own cache
and on a 2-worker LocalCluster with another: the independent truth is the in-process run, and the
Dask run must reproduce its rows, groups, gate verdicts, summary.json and report.md value for value
(timings, paths and the engine aside) and simulate the same bytes. A rerun on a joined cluster after
an interruption (an entry missing, its ``.KEY.partial`` debris left) simulates only that run.
"""
from __future__ import annotations

import functools
import importlib.util
import json
import os
import re
import shutil
import signal
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from em3d_core.cli import main

HAS_SIM = importlib.util.find_spec("mitsuba") is not None and importlib.util.find_spec("distributed") is not None
needs_sim = pytest.mark.skipif(not HAS_SIM, reason="simulates on Dask: needs em3d[sim,dist]")
if HAS_SIM:
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])   # workers need not import this test file

SUITE = """
[tiny]
description = "two 256 px runs at 2 spp and a group over both (tests/benchmark/test_bench_dask.py)"
spp = 2

[[tiny.runs]]
scene = "tilted_plane"
roi = [1096, 896, 256, 256]

[[tiny.runs]]
scene = "calibration_sphere"
roi = [1096, 896, 256, 256]
set = { "objects.0.radius" = 0.0035, "objects.0.position" = [0.0, 0.0, 0.6035] }

[[tiny.groups]]
name = "pair"
kind = "distinct"
runs = ["tilted_plane", "calibration_sphere"]
"""
#: one gate that passes and one that fails on every realization: both verdicts must be the same
GATES = """
[tiny.runs.tilted_plane.em3d_improved]
"depth.completeness" = { min = 0.0 }
[tiny.runs.calibration_sphere.sfp_only]
"depth.normalized_error" = { max = 0.0 }
"""
#: what may differ between two engines: timings, where the cache is, which engine ran; and the figures,
#: which only the Dask run draws (they take longer than the rest)
ENGINE_KEYS = {"seconds_total", "seconds_simulate", "seconds_figures", "seconds", "timings_s", "sim_dir", "cache_dir",
               "jobs", "workers", "scheduler", "figures"}


def _suite(tmp: Path):
    from benchmark.suites import load_suite

    (tmp / "suites.toml").write_text(SUITE)
    (tmp / "gates.toml").write_text(GATES)
    return load_suite("tiny", path=tmp / "suites.toml")


def _opts(tmp: Path, name: str, *, cache: str | None = None, **kw):
    """Options writing into ``tmp/name``, simulating into ``tmp/cache-<cache or name>``."""
    from benchmark.runner import BenchOptions

    return BenchOptions(out_dir=tmp / name, cache_dir=tmp / f"cache-{cache or name}", gates_file=tmp / "gates.toml",
                        **kw)


def _without_engine(x):
    """summary.json without what depends on the engine and the clock (see ENGINE_KEYS)."""
    if isinstance(x, dict):
        return {k: _without_engine(v) for k, v in x.items() if k not in ENGINE_KEYS}
    if isinstance(x, list):
        return [_without_engine(v) for v in x]
    return x


def _report_without_times(path: Path) -> str:
    """report.md with the seconds masked (the time in all, each simulation's, each method's column) and
    without the figures."""
    text = re.sub(r"!\[.*\n", "", path.read_text())
    text = re.sub(r"\d+\.\d s in all", "T s in all", text)
    text = re.sub(r"simulation \d+\.\d s", "simulation T s", text)
    return re.sub(r"\| \d+\.\d\d \|\n", "| T |\n", text)


@pytest.fixture(scope="module")
def local_and_dask(tmp_path_factory, psf_stack):
    """The tiny suite in this process (``--jobs 1``, no figures) and on 2 local Dask workers, each
    simulating into its own cache. (``psf_stack``: the PSF cache is built once, before the workers
    load it.)"""
    from benchmark.runner import run_suite

    tmp = tmp_path_factory.mktemp("bench-dask")
    suite = _suite(tmp)
    local = run_suite(suite, _opts(tmp, "local", jobs=1, figures=False), progress=False)
    dask = run_suite(suite, _opts(tmp, "dask", workers=2), progress=False)
    return tmp, suite, local, dask


@needs_sim
def test_dask_summary_equals_the_local_one(local_and_dask):
    from benchmark.baselines import METHODS

    tmp, suite, local, dask = local_and_dask
    assert not local["errors"] and not dask["errors"], (local["errors"], dask["errors"])
    assert (local["workers"], dask["workers"], dask["jobs"]) == (None, 2, 1)
    assert local["simulated"] == dask["simulated"] == 2
    # the flat metrics of every run and method, value for value (NaN as NaN)
    on_disk = {k: json.loads((tmp / k / "summary.json").read_text()) for k in ("local", "dask")}
    flat = {k: {(r["name"], m): v["flat"] for r in s["runs"] for m, v in r["methods"].items()} for k, s in on_disk.items()}
    assert set(flat["local"]) == {(r.name, m) for r in suite.runs for m in METHODS} and flat["dask"] == flat["local"]
    assert any(isinstance(x, float) for f in flat["local"].values() for x in f.values())
    # groups, gates (one passes, one fails, in both) and everything else in summary.json
    assert [g["passed"] for g in on_disk["dask"]["gates"]] == [True, False]
    assert _without_engine(on_disk["dask"]) == _without_engine(on_disk["local"])
    assert _report_without_times(tmp / "dask" / "report.md") == _report_without_times(tmp / "local" / "report.md")
    # the workers wrote the figures into --out, and simulated the very bytes of this process
    for r in dask["runs"]:
        assert r["figures"] and all((tmp / "dask" / "scenes" / r["name"] / f).is_file() for f in r["figures"])
    for a, b in zip(local["runs"], dask["runs"]):
        assert a["sim_key"] == b["sim_key"]
        assert (Path(b["sim_dir"]) / "raw.png").read_bytes() == (Path(a["sim_dir"]) / "raw.png").read_bytes()


def _killed_before_the_rename(run, opts, *, marker: str):
    """``_run_one_safe``, except that the first simulation (no ``marker`` file yet) SIGKILLs its worker
    once its files are written into ``.KEY.partial``, before the rename into the cache."""
    import em3d_sim.simulate

    from benchmark.runner import _run_one_safe

    real = em3d_sim.simulate.simulate_scene

    def dying(*args, **kwargs):
        meta = real(*args, **kwargs)
        if not os.path.exists(marker):
            Path(marker).touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return meta

    em3d_sim.simulate.simulate_scene = dying
    try:
        return _run_one_safe(run, opts)
    finally:
        em3d_sim.simulate.simulate_scene = real


@needs_sim
def test_rerun_on_a_joined_cluster_simulates_only_what_an_interruption_left_missing(local_and_dask):
    """An interrupted simulation leaves ``.KEY.partial`` (here: with a meta.json and a truncated
    raw.png in it), never ``KEY``: the rerun does not take it for cached and simulates that run
    alone; its worker killed before the rename, Dask runs the task again on the restarted worker.
    The joined cluster is left running."""
    from distributed import Client, LocalCluster

    from benchmark.runner import run_suite

    tmp, suite, local, dask = local_and_dask
    cache = tmp / "cache-dask"
    gone = dask["runs"][1]
    entry = cache / gone["sim_key"]
    partial = cache / f".{gone['sim_key']}.partial"
    shutil.copytree(entry, partial)
    (partial / "raw.png").write_bytes((entry / "raw.png").read_bytes()[:100])
    shutil.rmtree(entry)
    marker = tmp / "killed"
    worker = functools.partial(_killed_before_the_rename, marker=str(marker))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        again = run_suite(suite, _opts(tmp, "rerun", cache="dask", scheduler=cluster.scheduler_address, figures=False),
                          progress=False, worker=worker)
        with Client(cluster) as client:
            assert len(client.scheduler_info()["workers"]) == 1
    assert marker.exists(), "the worker was not killed"
    assert not again["errors"], again["errors"]
    assert (again["simulated"], again["cached"], again["workers"]) == (1, 1, 1)
    assert [r["cached"] for r in again["runs"]] == [True, False]
    assert not partial.exists()
    assert (entry / "raw.png").read_bytes() == (Path(local["runs"][1]["sim_dir"]) / "raw.png").read_bytes()
    assert _without_engine(json.loads(json.dumps(again["runs"][1]["methods"], default=str))) == \
        _without_engine(json.loads(json.dumps(local["runs"][1]["methods"], default=str)))


def _dies_on(run, opts, *, name: str):
    """A stand-in for ``_run_one_safe`` that kills its worker on run ``name`` and returns a row otherwise
    (with the worker's SIGINT handler)."""
    if run.name == name:
        os.kill(os.getpid(), signal.SIGKILL)
    return {"name": run.name, "scene": run.scene, "variable": None, "x": None, "changes": {}, "methods": {},
            "cached": True, "sigint": str(signal.getsignal(signal.SIGINT))}


@pytest.mark.skipif(not HAS_SIM, reason="needs em3d[dist]")
def test_a_run_whose_worker_keeps_dying_is_an_error_row_and_the_others_go_on(tmp_path):
    """... and the local workers leave a Ctrl-C (SIGINT to the terminal's process group) to the client."""
    import dask

    from benchmark.runner import run_suite

    suite = _suite(tmp_path)
    # one task at a time per worker, so the two runs go to the two workers: the death of one takes
    # neither a second task queued there nor a finished result not yet gathered from it
    with dask.config.set({"distributed.scheduler.allowed-failures": 0, "distributed.scheduler.worker-saturation": 1.0}):
        summary = run_suite(suite, _opts(tmp_path, "out", workers=2, figures=False), progress=False,
                            worker=functools.partial(_dies_on, name="calibration_sphere"))
    assert [r["name"] for r in summary["runs"]] == ["tilted_plane", "calibration_sphere"]
    assert summary["runs"][0].get("error") is None and summary["cached"] == 1
    assert summary["runs"][0]["sigint"] == str(signal.SIG_IGN)
    assert [e["run"] for e in summary["errors"]] == ["calibration_sphere"] and not summary["passed"]
    assert summary["errors"][0]["error"].startswith("KilledWorker")
    assert "**failed:** KilledWorker" in (tmp_path / "out" / "report.md").read_text()


# ---------------------------------------------------------------------- refused before anything runs
def _never_run(monkeypatch):
    import benchmark.runner as runner

    def fail(*args, **kwargs):
        raise AssertionError("the suite ran although its options were refused")

    monkeypatch.setattr(runner, "run_suite", fail)


def test_jobs_and_a_dask_cluster_are_exclusive(tmp_path, monkeypatch):
    _never_run(monkeypatch)
    for extra in (["--jobs", "2", "--workers", "2"], ["--jobs", "1", "--scheduler", "tcp://127.0.0.1:8786"]):
        res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--out", str(tmp_path / "out"), *extra])
        assert res.exit_code == 2 and "either --jobs" in res.stderr and "--workers/--scheduler" in res.stderr
    res = CliRunner().invoke(main, ["bench", "--out", str(tmp_path / "out"), "--workers", "2",
                                    "--scheduler", "tcp://127.0.0.1:8786"])
    assert res.exit_code == 2 and "give either --workers or --scheduler" in res.stderr
    res = CliRunner().invoke(main, ["bench", "--out", str(tmp_path / "out"), "--workers", "0"])
    assert res.exit_code == 2 and "--workers: must be >= 1, got 0" in res.stderr
    assert not (tmp_path / "out").exists()


def test_run_suite_refuses_jobs_with_a_cluster_before_writing(tmp_path):
    from em3d_core.errors import InputError

    from benchmark.runner import run_suite

    with pytest.raises(InputError, match="--jobs: give either --jobs"):
        run_suite(_suite(tmp_path), _opts(tmp_path, "out", jobs=2, workers=2), progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("address, message", [
    ("localhost", "missing port number"),
    ("http://localhost:8786", "unknown address scheme 'http'"),
    ("tcp://:8786", "no host"),
    ("tcp://127.0.0.1:99999", "port 99999 outside 1..65535"),
    ("tcp://127.0.0.1:9", "cannot reach the Dask scheduler"),     # the discard port: nothing listens
])
def test_a_bad_scheduler_is_one_line_exit_2_and_nothing_written(tmp_path, monkeypatch, address, message):
    pytest.importorskip("distributed")
    import em3d_sim.cluster

    _never_run(monkeypatch)
    monkeypatch.setattr(em3d_sim.cluster, "CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--out", str(out), "--scheduler", address])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("em3d: error: --scheduler:") and message in lines[0], res.stderr
    assert not out.exists()
