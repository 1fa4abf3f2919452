"""Run a benchmark suite: simulate (cached), reconstruct with every method, score, gate, report.

For each run of the suite: the scene file with the run's changes is validated, simulated into the
content-keyed cache (:mod:`benchmark.cache`) unless already there, reconstructed by every method of
:mod:`benchmark.baselines` and scored with :func:`em3d_core.metrics.score_arrays` (exactly the metrics
of ``em3d score``). Figures per run, group metrics, gates, ``summary.json`` and ``report.md`` follow.
"""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import multiprocessing
import os
import platform
import sys
import time
import uuid
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from em3d_core.errors import InputError
from em3d_core.io import read_json, read_toml, write_json
from em3d_core.metrics import as_float, flat_metrics, load_truth, score_arrays

from benchmark import groups as group_metrics
from benchmark.cache import default_cache_dir, simulation_key, simulator_version
from benchmark.gates import GATES_FILE, evaluate, suite_gates
from benchmark.suites import Run, Suite, apply_changes

OUTPUTS = ("summary.json", "report.md")
COMMAND = "em3d bench"
JOBS_OR_DASK = "give either --jobs (processes on this machine) or --workers/--scheduler (Dask), not both"


@dataclass(frozen=True)
class BenchOptions:
    """How to run a suite.

    Attributes
    ----------
    out_dir : where summary.json, report.md and scenes/<run>/ figures go.
    cache_dir : simulation cache (default ``$EM3D_CACHE_DIR/bench`` or ``~/.cache/em3d/bench``).
    jobs : runs in parallel on this machine (processes).
    figures : write the per-run and per-sweep figures.
    gates_file : the thresholds file (it must exist; a suite it holds no gate of is not gated).
    methods : the methods to run (default: all of :data:`benchmark.baselines.METHODS`).
    workers : run on a local Dask cluster of this many worker processes instead (the engine of
        ``em3d dataset``, :mod:`em3d_sim.cluster`); exclusive with ``jobs`` > 1 and ``scheduler``.
    scheduler : run on the Dask cluster at this address (``tcp://HOST:PORT``) instead; its workers must
        see ``out_dir`` and ``cache_dir`` at the same paths.
    """

    out_dir: Path
    cache_dir: Path = field(default_factory=default_cache_dir)
    jobs: int = 1
    figures: bool = True
    gates_file: Path = GATES_FILE
    methods: tuple[str, ...] | None = None
    workers: int | None = None
    scheduler: str | None = None

    @property
    def on_dask(self) -> bool:
        """Whether the runs go to a Dask cluster (``workers`` or ``scheduler``)."""
        return self.workers is not None or self.scheduler is not None


def _share_threads(threads: int) -> None:
    """Job-process (and local Dask worker) initializer: bound the reconstruction's threads
    (``EM3D_THREADS``) unless set."""
    os.environ.setdefault("EM3D_THREADS", str(threads))


def _threads_per_job(jobs: int) -> int:
    """The cores shared among ``jobs`` processes running side by side: each reconstruction's threads."""
    return max(1, (os.cpu_count() or 1) // jobs)


def resolve_scene(run: Run):
    """The validated :class:`em3d_sim.scene.Scene` of ``run`` (its scene file plus its changes)."""
    from em3d_sim.scene import scene_from_dict

    data = read_toml(run.scene_path, what="scene file")
    changes = dict(run.changes)
    if run.roi is not None:
        changes["camera.roi"] = list(run.roi)
    if run.spp is not None:
        changes["render.spp"] = int(run.spp)
    return scene_from_dict(apply_changes(data, changes), path=run.scene_path)


def simulate_cached(run: Run, cache_dir: Path) -> tuple[Path, bool, float, str]:
    """Simulate ``run`` into ``cache_dir/<key>`` unless it is there.

    Returns
    -------
    (sim_dir, cached, seconds, key)
    """
    from em3d_core.camera import camera_to_toml
    from em3d_sim.simulate import simulate_scene

    scene = resolve_scene(run)
    key = simulation_key(scene.to_dict(), camera_to_toml(scene.build_camera()))
    sim_dir = Path(cache_dir) / key
    if (sim_dir / "meta.json").is_file() and (sim_dir / "raw.png").is_file():
        return sim_dir, True, 0.0, key
    t0 = time.perf_counter()
    tmp = sim_dir.with_name(f".{key}.partial")
    simulate_scene(scene, tmp, force=True, progress=False)
    if sim_dir.exists():       # another process finished the same key meanwhile
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        tmp.rename(sim_dir)
    return sim_dir, False, time.perf_counter() - t0, key


def run_one(run: Run, opts: BenchOptions) -> dict[str, Any]:
    """Simulate (cached), reconstruct with every method, score and draw one run; its summary row."""
    from em3d_core.camera import load_camera
    from em3d_core.io import read_raw

    from benchmark.baselines import SHAPE_REFERENCE, beats_flat, flat_true_level, run_methods
    from benchmark.figures import run_figures

    row: dict[str, Any] = {"name": run.name, "scene": run.scene, "variable": run.variable, "x": run.x,
                           "changes": run.changes, "spp": run.spp, "roi": list(run.roi) if run.roi else None}
    t0 = time.perf_counter()
    sim_dir, cached, t_sim, key = simulate_cached(run, opts.cache_dir)
    meta = read_json(sim_dir / "meta.json")
    row.update(sim_dir=str(sim_dir), sim_key=key, cached=cached, seconds_simulate=t_sim,
               description=meta.get("description") or meta.get("scene", {}).get("description", ""),
               objects=meta.get("objects", []))
    if row["roi"] is None or row["spp"] is None:
        cam = load_camera(sim_dir / "camera.toml")
        row["roi"] = row["roi"] or list(cam.sensor.roi)
        row["spp"] = row["spp"] or meta.get("spp", meta.get("render", {}).get("spp"))
    raw = read_raw(sim_dir / "raw.png")
    camera = load_camera(sim_dir / "camera.toml")
    truth = load_truth(sim_dir)
    outputs = run_methods(raw, camera, methods=opts.methods)
    if opts.methods is None or SHAPE_REFERENCE in opts.methods:
        shape = next(iter(outputs.values())).recon.z.shape if outputs else truth.z.shape
        outputs = {SHAPE_REFERENCE: flat_true_level(truth, shape), **outputs}
    row["methods"] = {}
    metrics = {m: score_arrays(o.recon, truth) for m, o in outputs.items()}
    shaped = beats_flat(metrics)
    for m, o in outputs.items():
        flat = flat_metrics(metrics[m])
        if m in shaped:
            flat["shape.beats_flat"] = shaped[m]
        row["methods"][m] = {"metrics": metrics[m], "flat": flat, "seconds": o.seconds, "info": o.info}
    main = outputs.get("em3d_improved") or next(iter(outputs.values()))
    row["dcd"] = main.info.get("dcd")
    row["coverage"] = main.info.get("coverage")
    if opts.figures:
        t_fig = time.perf_counter()
        row["figures"] = run_figures(opts.out_dir / "scenes" / run.name, run.name, truth,
                                     {m: o.recon for m, o in outputs.items()}, metrics)
        row["seconds_figures"] = time.perf_counter() - t_fig
    row["seconds_total"] = time.perf_counter() - t0
    return row


def _run_one_safe(run: Run, opts: BenchOptions) -> dict[str, Any]:
    try:
        return run_one(run, opts)
    except Exception as exc:  # one broken run must not hide the others; it fails its gates
        return _error_row(run, exc)


def _error_row(run: Run, exc: BaseException) -> dict[str, Any]:
    """The summary row of a run that failed with ``exc`` (call it while ``exc`` is handled)."""
    import traceback
    return {"name": run.name, "scene": run.scene, "variable": run.variable, "x": run.x,
            "changes": run.changes, "methods": {}, "error": f"{type(exc).__name__}: {exc}",
            "traceback": traceback.format_exc()}


def group_summary(suite: Suite, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Group metrics per method (see :mod:`benchmark.groups`)."""
    by_name = {r["name"]: r for r in rows}
    out = {}
    for g in suite.groups:
        members = [by_name[n] for n in g.runs if n in by_name]
        methods = sorted({m for r in members for m in r.get("methods", {})})
        fn = group_metrics.repeatability if g.kind == "repeatability" else group_metrics.distinct
        res = {}
        for m in methods:
            objs = [r["methods"][m]["metrics"].get("objects", []) for r in members if m in r.get("methods", {})]
            res[m] = fn(objs)
        out[g.name] = {"kind": g.kind, "runs": list(g.runs), "methods": res}
    return out


def suite_summary(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """The suite statistics of the runs that ran (:func:`benchmark.groups.suite_statistics`)."""
    return group_metrics.suite_statistics([{m: v["flat"] for m, v in r.get("methods", {}).items()}
                                           for r in rows if r.get("methods")])


def gate_values(rows: list[dict[str, Any]], groups: dict[str, Any],
                statistics: dict[str, dict[str, float]] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """The flat values the gates look at: ``{"runs/NAME": {method: flat}, "groups/NAME": {method: {...}},
    "suite/all": {method: {"median.METRIC": ...}}}``."""
    values: dict[str, dict[str, dict[str, float]]] = {"suite/all": dict(statistics or {})}
    for r in rows:
        values[f"runs/{r['name']}"] = {m: dict(v["flat"], dcd=as_float(v.get("info", {}).get("dcd")))
                                       for m, v in r.get("methods", {}).items()}
    for name, g in groups.items():
        values[f"groups/{name}"] = {m: {k: x for k, x in v.items() if isinstance(x, (int, float))}
                                    for m, v in g["methods"].items()}
    return values


def versions() -> dict[str, str]:
    try:
        em3d = version("em3d")
    except PackageNotFoundError:  # pragma: no cover
        em3d = "source"
    vs = {"em3d": em3d, "simulator": simulator_version(), "python": platform.python_version(),
          "numpy": np.__version__}
    for pkg in ("mitsuba", "drjit", "scipy"):
        try:
            vs[pkg] = version(pkg)
        except PackageNotFoundError:
            vs[pkg] = "not installed"
    return vs


def run_suite(suite: Suite, opts: BenchOptions, *, progress: bool = True,
              worker: Callable[[Run, BenchOptions], dict[str, Any]] = _run_one_safe,
              client: Any = None) -> dict[str, Any]:
    """Run every run of ``suite``; write summary.json, report.md and figures under ``opts.out_dir``.

    The runs go one after the other, to ``opts.jobs`` processes, or (``opts.workers`` /
    ``opts.scheduler``) to a Dask cluster, one task each; the summary is the same (timings aside).
    ``client``: a ``distributed.Client`` from :func:`dask_engine` to use (left open), instead of
    opening one here.

    Returns
    -------
    summary : dict with ``runs`` (one row per run: every metric per method, times, DCD, figures),
        ``groups``, ``gates`` (each verdict), ``passed``, ``versions`` and timings.
    """
    from benchmark.figures import sweep_figure
    from benchmark.report import write_report

    t0 = time.perf_counter()
    gates = suite_gates(suite, opts.gates_file)      # a bad gates file fails before the runs, not after
    check_engine(opts)
    with contextlib.ExitStack() as stack:
        n_workers = None
        if client is None and opts.on_dask:          # an unreachable scheduler: refused before anything is written
            client = stack.enter_context(dask_engine(opts))
        if client is not None:
            from em3d_sim.cluster import worker_count
            n_workers = worker_count(client)
        opts.out_dir.mkdir(parents=True, exist_ok=True)
        rows = _run_all(suite, opts, worker, progress=progress, client=client)
    ordered = [rows[r.name] for r in suite.runs]
    groups = group_summary(suite, ordered)
    statistics = suite_summary(ordered)
    verdicts = evaluate(gates, gate_values(ordered, groups, statistics))   # an included suite's gates hold here too
    errors = [r for r in ordered if r.get("error")]
    summary: dict[str, Any] = {
        "suite": suite.name, "description": suite.description, "runs": ordered, "groups": groups,
        "statistics": statistics,
        "gates": [v.to_dict() for v in verdicts], "passed": all(v.passed for v in verdicts) and not errors,
        "errors": [{"run": r["name"], "error": r["error"]} for r in errors],
        "versions": versions(), "simulated": sum(1 for r in ordered if r.get("cached") is False),
        "cached": sum(1 for r in ordered if r.get("cached") is True), "cache_dir": str(opts.cache_dir),
        "jobs": opts.jobs, "workers": n_workers, "scheduler": opts.scheduler,
    }
    sweeps: dict[str, list[dict[str, Any]]] = {}
    for r in ordered:
        if r.get("variable") and r.get("methods"):
            sweeps.setdefault(f"{r['scene']}-{r['variable']}", []).append(r)
    summary["sweep_figures"] = {}
    if opts.figures:
        for name, members in sweeps.items():
            if len(members) >= 2:
                fig = f"sweep_{name}.png"
                sweep_figure(opts.out_dir / fig, members[0]["variable"], members)
                summary["sweep_figures"][name] = fig
    summary["seconds_total"] = time.perf_counter() - t0
    write_json(opts.out_dir / "summary.json", summary)
    write_report(opts.out_dir / "report.md", summary)
    return summary


# ------------------------------------------------------------------------------ where the runs go
def check_engine(opts: BenchOptions) -> None:
    """Refuse ``jobs`` > 1 with a Dask cluster, and bad ``workers`` / ``scheduler`` (form only).

    Raises
    ------
    InputError : naming the option at fault (``--jobs``, ``--workers``, ``--scheduler``).
    """
    from em3d_sim.cluster import check_cluster_options

    if opts.jobs > 1 and opts.on_dask:
        raise InputError(JOBS_OR_DASK, field="--jobs")
    check_cluster_options(opts.workers, opts.scheduler, command=COMMAND)


@contextlib.contextmanager
def dask_engine(opts: BenchOptions) -> Iterator[Any]:
    """A ``distributed.Client`` for the runs of ``opts`` (:func:`em3d_sim.cluster.dask_client`).

    With ``opts.workers`` a LocalCluster of that many processes, one run at a time each, whose
    reconstructions share the cores like ``--jobs`` processes do (``EM3D_THREADS`` = cores /
    workers unless set); with ``opts.scheduler`` the cluster there, whose workers keep their own
    ``EM3D_THREADS`` (unset: every core of their machine for each reconstruction).

    Raises
    ------
    InputError : bad options (:func:`check_engine`), Dask missing, no scheduler answering.
    """
    from em3d_sim.cluster import dask_client

    check_engine(opts)
    local = opts.scheduler is None
    with dask_client(workers=opts.workers, scheduler=opts.scheduler, command=COMMAND,
                     initializer=_share_threads if local else None,
                     initargs=(_threads_per_job(opts.workers),) if local else ()) as client:
        yield client


def _run_all(suite: Suite, opts: BenchOptions, worker: Callable[[Run, BenchOptions], dict[str, Any]], *,
             progress: bool, client: Any) -> dict[str, dict[str, Any]]:
    """Every run's row, by run name: here one by one, in ``opts.jobs`` processes, or on ``client``."""
    from em3d_core.progress import progress_bar

    rows: dict[str, dict[str, Any]] = {}
    bar = progress_bar(total=len(suite.runs), desc=f"bench {suite.name}", unit="run", progress=progress,
                       file=sys.stderr)
    try:
        if client is not None:
            for run, row in _on_dask(client, suite.runs, opts, worker):
                rows[run.name] = row
                bar.set_postfix_str(run.name)
                bar.update()
        elif opts.jobs <= 1:
            for run in suite.runs:
                bar.set_postfix_str(run.name)
                rows[run.name] = worker(run, opts)
                bar.update()
        else:
            ctx = multiprocessing.get_context("spawn")
            # the cores are shared among the job processes: each reconstruction gets its share of threads
            with cf.ProcessPoolExecutor(max_workers=opts.jobs, mp_context=ctx, initializer=_share_threads,
                                        initargs=(_threads_per_job(opts.jobs),)) as pool:
                futs = {pool.submit(worker, run, opts): run for run in suite.runs}
                for fut in cf.as_completed(futs):
                    rows[futs[fut].name] = fut.result()
                    bar.set_postfix_str(futs[fut].name)
                    bar.update()
    finally:
        bar.close()
    return rows


def _on_dask(client: Any, runs: tuple[Run, ...], opts: BenchOptions,
             worker: Callable[[Run, BenchOptions], dict[str, Any]]) -> Iterator[tuple[Run, dict[str, Any]]]:
    """``(run, row)`` of every run as its task ends on ``client``'s cluster (one task per run).

    The folders go to the workers as absolute paths (the client's). A task whose worker died too
    often (``distributed.scheduler.allowed-failures``) or that could not run gives an error row, as a
    run that raised does; an interruption cancels the tasks still queued. What a killed task left in
    the cache is a ``.KEY.partial`` folder, never an entry (:func:`simulate_cached`).
    """
    from distributed import as_completed

    remote = dataclasses.replace(opts, out_dir=Path(opts.out_dir).resolve(), cache_dir=Path(opts.cache_dir).resolve())
    tag = uuid.uuid4().hex[:8]
    futs = {client.submit(worker, run, remote, key=f"em3d-bench-{tag}-{i}-{run.name}", pure=False): run
            for i, run in enumerate(runs)}
    try:
        for fut in as_completed(futs):
            run = futs[fut]
            try:
                row = fut.result()
            except Exception as exc:   # KilledWorker, a task that could not be unpickled, ...
                row = _error_row(run, exc)
            fut.release()
            yield run, row
    except BaseException:
        with contextlib.suppress(Exception):
            client.cancel(list(futs))
        raise
