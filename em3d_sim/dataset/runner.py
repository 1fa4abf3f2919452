"""The dataset engine: randomized samples rendered on a Dask cluster, resumable and fault-tolerant.

Layout of a dataset folder ``DIR``::

    DIR/dataset.json          the configuration (without ``n``) and material library it was made with
    DIR/manifest.jsonl        one line per finished sample (see :mod:`em3d_sim.dataset.manifest`)
    DIR/samples/sample_000000/ raw.png camera.toml truth.exr [stokes.exr] meta.json scene.toml [mesh_*.ply]
                              [texture_*.png: the image textures it uses, copied]
    DIR/.tmp/                 samples being written (a kill leaves debris here; the next run clears it)
    DIR/.lock                 held by the one client writing the folder (released even on SIGKILL)

How nothing is lost
-------------------
Each task (:func:`run_sample`) writes its sample into a fresh folder under ``DIR/.tmp``, fsyncs it and
renames it into ``DIR/samples`` in one step; the client appends the manifest line (flush + fsync) only
after the task has returned, i.e. after the rename. So every manifest record names a complete folder
and every task is idempotent: a sample is a pure function of (configuration, index), and a task run
twice (a worker thought dead, a rerun) writes the same bytes. A rerun checks every recorded sample
against its checksums, skips the intact ones and redoes the rest (missing, partial, corrupted,
failed), then compacts the manifest to one record per sample. Dask reschedules the tasks of a killed
worker (up to ``distributed.scheduler.allowed-failures``); the manifest on disk, not Dask, is the record.

Workers share the dataset folder: with ``scheduler=`` every worker must see ``DIR`` at the same path.
"""
from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import subprocess
import sys
import time
import traceback
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator, Protocol

import numpy as np

from em3d_core.errors import InputError
from em3d_core.io import prepare_out_dir, read_json, write_json

from em3d_sim.cluster import check_cluster_options, dask_client, worker_count
from em3d_sim.dataset.config import DatasetConfig, config_identity
from em3d_sim.dataset.manifest import Manifest, folder_checksums, fsync_path, fsync_tree
from em3d_sim.dataset.randomize import randomize_sample, resolve_library, sample_id, write_mesh

DATASET_FILE = "dataset.json"
SAMPLES_DIR = "samples"
TMP_DIR = ".tmp"
LOCK_FILE = ".lock"
REQUIRED_FILES = ("raw.png", "camera.toml", "truth.exr", "meta.json")
PLUGIN_NAME = "em3d-simulator"
FORMAT = "em3d-dataset/1"
COMMAND = "em3d dataset generate"


class SampleFunction(Protocol):
    """What renders one sample: writes raw.png, camera.toml, truth.exr, stokes.exr, meta.json."""

    def __call__(self, scene_path: Path, out_dir: Path, *, seed: int, psf_stack: Any, threads: int) -> dict: ...


# ----------------------------------------------------------------------------- the real simulator
def simulate_sample(scene_path: Path, out_dir: Path, *, seed: int, psf_stack: Any, threads: int) -> dict:
    """Render one sample with the simulator (:func:`em3d_sim.simulate.simulate_scene`).

    Mitsuba keeps its variant per thread, so it is selected here, in the thread that renders;
    ``threads`` bounds drjit's render threads and the imaging FFT's workers.
    """
    from em3d_sim.backend import mitsuba
    from em3d_sim.simulate import simulate_scene

    mitsuba(threads=threads)
    return simulate_scene(scene_path, out_dir, seed=seed, force=True, psf_stack=psf_stack, progress=False,
                          threads=threads)


_PSF_CACHE: dict[str, Any] = {}


def worker_psf_stack(preset: str) -> Any:
    """The PSF stack of camera ``preset``, loaded once per process (from the on-disk cache)."""
    if preset not in _PSF_CACHE:
        from em3d_core.camera import preset_camera
        from em3d_sim.optics import build_psf_stack

        _PSF_CACHE[preset] = build_psf_stack(preset_camera(preset), progress=False)
    return _PSF_CACHE[preset]


def _worker_plugin_class() -> type:
    from distributed.diagnostics.plugin import WorkerPlugin

    class SimulatorPlugin(WorkerPlugin):
        """Per worker, once: set drjit's thread count and load the PSF stack (for the simulator)."""

        def __init__(self, preset: str, drjit_threads: int, simulator: bool):
            self.preset, self.drjit_threads, self.simulator = preset, drjit_threads, simulator

        def setup(self, worker: Any) -> None:
            import trimesh  # noqa: F401  (procedural meshes: imported once here, not in the first task)

            if self.simulator:
                from em3d_sim.backend import mitsuba

                mitsuba(threads=self.drjit_threads)
                worker_psf_stack(self.preset)

    return SimulatorPlugin


# ----------------------------------------------------------------------------------- provenance
@functools.lru_cache(maxsize=1)
def provenance() -> dict[str, Any]:
    """Versions and source commit of the software that makes a dataset (resolved on the client)."""
    def version(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    src = Path(__file__).resolve().parents[2]
    commit = dirty = None
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        r = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if r.returncode == 0:
            commit = r.stdout.strip()
            s = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
            dirty = bool(s.stdout.strip()) if s.returncode == 0 else None
    from em3d_sim.dataset.manifest import sha256_file
    from em3d_sim.dataset.randomize import MATERIALS_PATH

    materials = sha256_file(MATERIALS_PATH) if MATERIALS_PATH.is_file() else None
    return {"em3d_version": version("em3d"), "git_commit": commit, "git_dirty": dirty, "materials_sha256": materials,
            "mitsuba_version": version("mitsuba"), "drjit_version": version("drjit"),
            "numpy_version": np.__version__, "python_version": sys.version.split()[0]}


# -------------------------------------------------------------------------------------- the task
def run_sample(cfg: DatasetConfig, index: int, library: tuple[str, ...], root: str, sample_fn: SampleFunction | None,
               options: dict[str, Any]) -> dict:
    """Make sample ``index`` of ``cfg`` as a folder under ``root/samples`` (idempotent); return its record.

    The scene is drawn here, on the worker (:func:`~em3d_sim.dataset.randomize.randomize_sample`, a
    pure function, with the library materials the client resolved); ``options`` holds
    ``preset``, ``stokes`` (keep stokes.exr), ``simulator`` (load the PSF stack), ``provenance`` and
    ``config_sha256``. An exception in the sample function becomes a "failed" record (the client
    records it; a rerun retries it); the temporary folder is always removed.
    """
    import tomli_w

    t0 = time.perf_counter()
    root_p = Path(root)
    sid = sample_id(index)
    final = root_p / SAMPLES_DIR / sid
    tmp = root_p / TMP_DIR / f"{sid}.{uuid.uuid4().hex[:12]}"
    tmp.mkdir(parents=True)
    base: dict[str, Any] = {"id": sid, "index": int(index), "seed": None, "worker": _worker_name()}
    try:
        spec = randomize_sample(cfg, index, library=library)
        base["seed"] = spec["seed"]
        scene_path = tmp / "scene.toml"
        scene_path.write_text(f"# {spec['scene']['description']}\n" + tomli_w.dumps(spec["scene"]))
        for name, mesh in spec["meshes"].items():
            write_mesh(mesh, tmp / name)
        for name, src in spec["textures"].items():      # image textures travel with their sample
            shutil.copyfile(src, tmp / name)
        psf = worker_psf_stack(options["preset"]) if options["simulator"] else None
        t1 = time.perf_counter()
        fn = sample_fn or simulate_sample
        fn(scene_path, tmp, seed=spec["seed"], psf_stack=psf, threads=options["drjit_threads"])
        t2 = time.perf_counter()
        if not options["stokes"]:
            (tmp / "stokes.exr").unlink(missing_ok=True)
        missing = [f for f in REQUIRED_FILES if not (tmp / f).is_file()]
        if missing:
            raise RuntimeError(f"the sample function wrote no {', '.join(missing)}")
        meta = read_json(tmp / "meta.json")
        # meta.json must be the same bytes however and wherever the sample is made: the simulator's
        # timings go to the manifest (and its provenance.json gives way to the dataset's provenance),
        # and its scene file is named relative to the sample folder
        timings_file = tmp / "timings.json"
        sim_timings = (read_json(timings_file).get("timings") if timings_file.is_file() else None) or {}
        for own in (timings_file, tmp / "provenance.json"):
            own.unlink(missing_ok=True)
        meta = _relative_paths(meta, tmp)
        meta["provenance"] = options["provenance"]
        meta["dataset"] = {"id": sid, "index": spec["index"], "sample_seed": spec["seed"],
                           "dataset_seed": options["dataset_seed"], "config_sha256": options["config_sha256"],
                           "scene": spec["scene"],
                           "meshes": spec["meshes"]}
        write_json(tmp / "meta.json", meta)
        fsync_tree(tmp)
        files = folder_checksums(tmp)
        _place(tmp, final, files)
        t3 = time.perf_counter()
        return {**base, "status": "done", "files": files, "finished_utc": _now(),
                "timings": {"setup_s": round(t1 - t0, 4), "simulate_s": round(t2 - t1, 4),
                            "write_s": round(t3 - t2, 4), "total_s": round(t3 - t0, 4),
                            **{f"simulator_{k}": round(float(v), 4) for k, v in sim_timings.items()
                               if isinstance(v, (int, float))}}}
    except Exception as exc:  # the sample is recorded as failed; the dataset goes on
        tb = traceback.format_exc(limit=-3)
        return {**base, "status": "failed", "error": f"{type(exc).__name__}: {exc}", "traceback": tb,
                "finished_utc": _now(), "timings": {"total_s": round(time.perf_counter() - t0, 4)}}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _relative_paths(x: Any, folder: Path) -> Any:
    """``x`` with every string path inside ``folder`` made relative to it (JSON-like data)."""
    prefix = str(folder) + os.sep
    if isinstance(x, dict):
        return {k: _relative_paths(v, folder) for k, v in x.items()}
    if isinstance(x, list):
        return [_relative_paths(v, folder) for v in x]
    if isinstance(x, str) and x.startswith(prefix):
        return x[len(prefix):]
    return x


def _place(tmp: Path, final: Path, files: dict[str, str]) -> None:
    """Rename the finished folder ``tmp`` onto ``final``, replacing a stale one there."""
    final.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(3):
        try:
            os.rename(tmp, final)
            fsync_path(final.parent)
            return
        except OSError:
            if not final.exists():
                continue
            if _checksums_or_none(final) == files:   # the same sample, made by a twin task: keep it
                return
            shutil.rmtree(final, ignore_errors=True)   # stale (partial or corrupted): replace it
    raise RuntimeError(f"could not move the finished sample into {final}")


def _checksums_or_none(folder: Path) -> dict[str, str] | None:
    try:
        return folder_checksums(folder)
    except OSError:
        return None


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return f"pid{os.getpid()}"


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ------------------------------------------------------------------------------------ the client
@dataclass
class GenerateResult:
    """What a run did: samples requested, skipped (already complete), made, failed (their ids)."""

    out: Path
    n: int
    skipped: int
    done: int
    failed: list[str]
    workers: int
    elapsed_s: float

    @property
    def complete(self) -> bool:
        return not self.failed


def generate(cfg: DatasetConfig, out: str | Path, *, workers: int | None = None, scheduler: str | None = None,
             sample_fn: SampleFunction | None = None, drjit_threads: int = 1, force: bool = False,
             progress: bool = True, connect_timeout_s: float = 30.0) -> GenerateResult:
    """Generate (or finish) the dataset ``cfg`` in folder ``out``.

    Parameters
    ----------
    cfg : DatasetConfig, with ``cfg.n`` samples (indices ``0 .. n-1``).
    out : dataset folder; created if needed. A rerun into the same folder skips complete samples.
    workers : number of worker processes of the LocalCluster started here (default: the CPU count).
        One thread each; drjit's thread count is set to ``drjit_threads`` in each.
    scheduler : address (``tcp://HOST:PORT``) of an existing Dask scheduler to use instead.
    sample_fn : what renders a sample; default :func:`simulate_sample` (the simulator). Another
        function (tests, other renderers) skips the PSF stack and Mitsuba set-up.
    force : start over when ``out`` holds a dataset of another configuration (its samples are removed).
    progress : show a tqdm bar of samples done, failed and remaining.
    connect_timeout_s : how long to try reaching ``scheduler`` (seconds).

    Raises
    ------
    InputError : ``out`` holds another dataset (without ``force``), or ``workers`` < 1.
    """
    t_start = time.perf_counter()
    check_cluster_options(workers, scheduler, command=COMMAND)
    library = resolve_library(cfg)
    root = prepare_out_dir(Path(out).resolve(), [], force=True)     # a file there, or no way to make it: refused
    with _exclusive(root):
        _prepare_root(root, cfg, library, force=force)
        manifest = Manifest(root)
        todo, skipped = _plan(cfg, root, manifest, progress=progress)
        options = {"preset": cfg.camera.preset, "stokes": cfg.camera.stokes, "simulator": sample_fn is None,
                   "drjit_threads": drjit_threads, "provenance": provenance(),
                   "config_sha256": _config_sha256(cfg, library), "dataset_seed": cfg.seed}
        if not todo:
            return GenerateResult(root, cfg.n, skipped, 0, [], 0, time.perf_counter() - t_start)
        randomize_sample(cfg, todo[0], library=library)   # a configuration error stops here, as an InputError
        if sample_fn is None and scheduler is None:
            worker_psf_stack(cfg.camera.preset)   # warm the on-disk PSF cache once, before the workers load it
        done, failed, n_workers = _run(cfg, root, manifest, todo, library, options, sample_fn=sample_fn,
                                       workers=workers, scheduler=scheduler, drjit_threads=drjit_threads,
                                       progress=progress, connect_timeout_s=connect_timeout_s)
        manifest.compact()
        shutil.rmtree(root / TMP_DIR, ignore_errors=True)   # debris of tasks whose worker was killed
    return GenerateResult(root, cfg.n, skipped, done, failed, n_workers, time.perf_counter() - t_start)


@contextlib.contextmanager
def _exclusive(root: Path) -> Iterator[None]:
    """Hold ``root/.lock`` (an advisory lock the kernel drops when the process dies, even by SIGKILL)."""
    import fcntl

    with open(root / LOCK_FILE, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError("another 'em3d dataset generate' is writing this folder", path=root) from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _run(cfg: DatasetConfig, root: Path, manifest: Manifest, todo: list[int], library: tuple[str, ...],
         options: dict[str, Any], *, sample_fn: SampleFunction | None, workers: int | None,
         scheduler: str | None, drjit_threads: int, progress: bool,
         connect_timeout_s: float) -> tuple[int, list[str], int]:
    from em3d_core.progress import progress_bar

    done, failed, futures = 0, [], []
    with dask_client(workers=workers, scheduler=scheduler, command=COMMAND,
                     connect_timeout_s=connect_timeout_s) as client:
        from distributed import as_completed

        try:
            n_workers = worker_count(client)
            plugin = _worker_plugin_class()(cfg.camera.preset, drjit_threads, sample_fn is None)
            client.register_plugin(plugin, name=PLUGIN_NAME)
            root_s = str(root)
            futures = [client.submit(run_sample, cfg, k, library, root_s, sample_fn, options,
                                     key=f"em3d-sample-{options['config_sha256'][:12]}-{k}", pure=False)
                       for k in todo]
            bar = progress_bar(total=len(todo), desc="dataset", unit="sample", progress=progress, dynamic_ncols=True)
            try:
                for fut in as_completed(futures):
                    try:
                        rec = fut.result()
                    except Exception as exc:   # the task's worker died too often (KilledWorker) or similar
                        kk = int(str(fut.key).rsplit("-", 1)[1])
                        rec = {"id": sample_id(kk), "index": kk, "status": "failed", "seed": None,
                               "error": f"{type(exc).__name__}: {exc}", "finished_utc": _now()}
                    manifest.append(rec)
                    if rec["status"] == "done":
                        done += 1
                    else:
                        failed.append(rec["id"])
                    bar.set_postfix(done=done, failed=len(failed), remaining=len(todo) - done - len(failed),
                                    refresh=False)
                    bar.update(1)
                    fut.release()
            finally:
                bar.close()
        except BaseException:
            with contextlib.suppress(Exception):
                client.cancel(futures)
            raise
    return done, failed, n_workers


# ------------------------------------------------------------------------------- the dataset folder
def _identity(cfg: DatasetConfig, library: tuple[str, ...]) -> dict[str, Any]:
    """What makes a dataset this dataset: its configuration (``n`` aside) and its library materials."""
    return {"config": {k: v for k, v in config_identity(cfg).items() if k != "n"}, "library": list(library)}


def _config_sha256(cfg: DatasetConfig, library: tuple[str, ...]) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(_identity(cfg, library), sort_keys=True).encode()).hexdigest()


def _prepare_root(root: Path, cfg: DatasetConfig, library: tuple[str, ...], *, force: bool) -> Path:
    """Check that ``root`` holds this dataset, or none; record the configuration in dataset.json."""
    info_path = root / DATASET_FILE
    ident = _identity(cfg, library)
    if info_path.is_file():
        old = read_json(info_path)
        diff = _first_difference({"config": old.get("config"), "library": old.get("library")}, ident)
        if diff is not None and not force:
            raise InputError(f"holds a dataset made with another configuration ({diff}); use another --out, "
                             f"or --force to delete its samples and start over", path=root)
        if diff is not None:
            _wipe(root)
    elif (root / SAMPLES_DIR).exists() or (root / "manifest.jsonl").exists():
        if not force:
            raise InputError(f"has samples but no {DATASET_FILE}; use another --out, or --force to start over",
                             path=root)
        _wipe(root)
    root.mkdir(parents=True, exist_ok=True)
    write_json(info_path, {"format": FORMAT, **ident, "n": cfg.n, "config_sha256": _config_sha256(cfg, library)})
    return root


def _wipe(root: Path) -> None:
    shutil.rmtree(root / SAMPLES_DIR, ignore_errors=True)
    shutil.rmtree(root / TMP_DIR, ignore_errors=True)
    (root / "manifest.jsonl").unlink(missing_ok=True)


def _first_difference(a: Any, b: Any, where: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else k)
            if d is not None:
                return d
        return None
    return None if a == b else f"{where}: {json.dumps(a)} there, {json.dumps(b)} here"


def _plan(cfg: DatasetConfig, root: Path, manifest: Manifest, *, progress: bool) -> tuple[list[int], int]:
    """Indices still to make, and how many are complete (recorded done and matching their checksums).

    Clears ``.tmp`` debris, removes sample folders that are not complete, and compacts the manifest to
    the records of complete samples.
    """
    from em3d_core.progress import progress_bar

    shutil.rmtree(root / TMP_DIR, ignore_errors=True)
    records = manifest.records()
    keep: dict[str, dict[str, Any]] = {}
    todo: list[int] = []
    for k in progress_bar(range(cfg.n), desc="checking", unit="sample", progress=progress and bool(records), leave=False):
        sid = sample_id(k)
        rec = records.get(sid)
        folder = root / SAMPLES_DIR / sid
        if rec is not None and rec.get("status") == "done" and folder.is_dir() \
                and _checksums_or_none(folder) == rec.get("files"):
            keep[sid] = rec
            continue
        todo.append(k)
        if folder.exists():
            shutil.rmtree(folder, ignore_errors=True)
    # records of samples beyond this run's n stay as they are
    keep.update({sid: r for sid, r in records.items() if r.get("index", -1) >= cfg.n and r.get("status") == "done"})
    manifest.compact(keep)
    return todo, cfg.n - len(todo)
