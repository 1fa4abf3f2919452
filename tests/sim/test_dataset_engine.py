"""The dataset engine on a real Dask LocalCluster, with a small deterministic sample function.

The sample function here stands in for the simulator (which the end-to-end test uses): it writes the
same files, from the scene and the seed alone, so the engine's bookkeeping (atomic folders, manifest,
checksums, retries, resumption) is checked quickly and against an independent truth: the bytes that
the function writes when called directly.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

cloudpickle = pytest.importorskip("cloudpickle")   # comes with dask (the 'dist' extra)
pytest.importorskip("distributed")
from click.testing import CliRunner

from em3d_core.camera import preset_camera, save_camera
from em3d_core.cli import main
from em3d_core.errors import InputError
from em3d_core.io import write_exr, write_json, write_raw_png
from em3d_sim.dataset.config import config_from_dict
from em3d_sim.dataset.manifest import Manifest, folder_checksums
from em3d_sim.dataset.randomize import randomize_sample, resolve_library
from em3d_sim.dataset.runner import TMP_DIR, _prepare_root, generate, run_sample
from em3d_sim.dataset.verify import verify_dataset
from sim_helpers import session_gone, wait_for_records

cloudpickle.register_pickle_by_value(sys.modules[__name__])   # workers need not import this test file

CFG = config_from_dict({"n": 6, "seed": 4, "camera": {"window_px": [16, 12], "spp": 1}})


def fake_sample(scene_path: Path, out_dir: Path, *, seed: int, psf_stack, threads: int = 1, kill_index: int | None = None,
                marker: str | None = None, fail_index: int | None = None) -> dict:
    """Deterministic stand-in for the simulator: a fronto-parallel plane at the first object's depth.

    ``kill_index``: on that sample's first attempt (no ``marker`` file yet) write part of the sample,
    then SIGKILL the worker process. ``fail_index``: raise on that sample.
    """
    scene = tomllib.loads(Path(scene_path).read_text())
    index = int(scene["name"].rsplit("_", 1)[1])
    cam = preset_camera(scene["camera"]["preset"]).with_roi(tuple(scene["camera"]["roi"]))
    h, w = cam.frame_shape
    rng = np.random.default_rng(seed)
    write_raw_png(out_dir / "raw.png", rng.integers(0, cam.sensor.max_count + 1, (h, w)).astype(np.uint16))
    if index == kill_index and not os.path.exists(marker):
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    if index == fail_index:
        raise RuntimeError("a sample that cannot be made")
    save_camera(cam, out_dir / "camera.toml")
    z = np.full((h, w), scene["objects"][0]["position"][2], np.float32)
    zero = np.zeros((h, w), np.float32)
    write_exr(out_dir / "truth.exr", {"Z": z, "N.X": zero, "N.Y": zero, "N.Z": zero - 1, "ior": zero + 1.5,
                                      "material": zero, "mask": zero + 1})
    s0 = rng.uniform(0.1, 1.0, (h, w)).astype(np.float32)
    write_exr(out_dir / "stokes.exr", {"S0": s0, "S1": 0.1 * s0, "S2": -0.2 * s0})
    write_json(out_dir / "meta.json", {"seed": seed, "scene": scene["name"]})
    return {}


def _reference_bytes(cfg, index: int, tmp: Path) -> dict[str, bytes]:
    """The files of sample ``index`` made in this process, without Dask."""
    root = tmp / f"ref{index}"
    from em3d_sim.dataset.runner import _config_sha256, provenance

    lib = resolve_library(cfg)
    opts = {"preset": cfg.camera.preset, "stokes": True, "simulator": False, "provenance": provenance(), "drjit_threads": 1,
            "config_sha256": _config_sha256(cfg, lib), "dataset_seed": cfg.seed}
    rec = run_sample(cfg, index, lib, str(root), fake_sample, opts)
    assert rec["status"] == "done"
    folder = root / "samples" / rec["id"]
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Path:
    """A 6-sample dataset made on 2 workers, one of which is killed in the middle of sample 2."""
    tmp = tmp_path_factory.mktemp("engine")
    marker = tmp / "killed"
    fn = functools.partial(fake_sample, kill_index=2, marker=str(marker))
    res = generate(CFG, tmp / "ds", workers=2, sample_fn=fn, progress=False)
    assert marker.exists(), "the worker was not killed"
    assert (res.done, res.skipped, res.failed, res.workers) == (6, 0, [], 2)
    return tmp / "ds"


def test_worker_killed_mid_task_dataset_still_complete_and_identical(made: Path, tmp_path: Path) -> None:
    recs = list(Manifest(made).lines())
    assert sorted(r["id"] for r in recs) == [f"sample_{k:06d}" for k in range(6)]   # one line each
    assert all(r["status"] == "done" for r in recs)
    assert verify_dataset(made).ok
    for k in (2, 5):   # the killed sample, and another: byte-identical to a direct call
        assert {p.name: p.read_bytes() for p in (made / "samples" / f"sample_{k:06d}").iterdir()} \
            == _reference_bytes(CFG, k, tmp_path)
    meta = json.loads((made / "samples" / "sample_000002" / "meta.json").read_text())
    assert meta["dataset"]["index"] == 2 and meta["dataset"]["scene"] == randomize_sample(CFG, 2)["scene"]
    assert {"em3d_version", "git_commit", "mitsuba_version", "drjit_version"} <= set(meta["provenance"])


def test_preview_contact_sheet(made: Path, tmp_path: Path) -> None:
    import imageio.v3 as iio

    r = CliRunner().invoke(main, ["dataset", "preview", str(made), "--out", str(tmp_path / "p.png"),
                                  "--max-samples", "4"])
    assert r.exit_code == 0 and "4 sample(s)" in r.output
    img = iio.imread(tmp_path / "p.png")
    assert img.shape[0] == 4 * 230 and img.shape[1] == 750      # one 2.3-inch row per sample, at 100 dpi


def test_rerun_skips_complete_samples_without_a_cluster(made: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(made, ds)
    before = folder_checksums(ds / "samples")
    res = generate(CFG, ds, workers=2, sample_fn=fake_sample, progress=False)
    assert (res.done, res.skipped, res.workers) == (0, 6, 0)
    assert folder_checksums(ds / "samples") == before


def test_verify_names_corrupted_samples_and_rerun_repairs_them(made: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(made, ds)
    before = folder_checksums(ds / "samples")
    truth = ds / "samples" / "sample_000001" / "truth.exr"
    data = bytearray(truth.read_bytes())
    data[len(data) // 2] ^= 0xFF
    truth.write_bytes(bytes(data))
    (ds / "samples" / "sample_000003" / "raw.png").unlink()
    shutil.rmtree(ds / "samples" / "sample_000004")
    (ds / TMP_DIR / "sample_000005.deadbeef").mkdir(parents=True)       # debris of a killed task
    rep = verify_dataset(ds)
    assert [s.id for s in rep.bad] == ["sample_000001", "sample_000003", "sample_000004"]
    assert any("truth.exr checksum mismatch" in p for p in rep.bad[0].problems)
    assert any("raw.png missing" in p for p in rep.bad[1].problems)
    r = CliRunner().invoke(main, ["dataset", "verify", str(ds)])
    assert r.exit_code == 1 and "sample_000001" in r.output and "sample_000002" not in r.output
    r = CliRunner().invoke(main, ["dataset", "verify", "--json", str(ds)])
    assert r.exit_code == 1 and sorted(json.loads(r.output)["bad"]) == [s.id for s in rep.bad]

    res = generate(CFG, ds, workers=1, sample_fn=fake_sample, progress=False)
    assert (res.done, res.skipped) == (3, 3)
    assert folder_checksums(ds / "samples") == before
    assert not any((ds / TMP_DIR).iterdir()) if (ds / TMP_DIR).exists() else True
    assert verify_dataset(ds).ok
    assert len(list(Manifest(ds).lines())) == 6                        # compacted: no duplicates


def test_content_checks_catch_bad_values_with_valid_checksums(made: Path, tmp_path: Path) -> None:
    """A sample rewritten with NaN depth and re-recorded checksums still fails verify."""
    ds = tmp_path / "ds"
    shutil.copytree(made, ds)
    folder = ds / "samples" / "sample_000000"
    z = np.full((12, 16), np.nan, np.float32)
    one = np.ones_like(z)
    write_exr(folder / "truth.exr", {"Z": z, "N.X": 0 * one, "N.Y": 0 * one, "N.Z": 2 * one, "ior": one,
                                     "material": 0 * one, "mask": one})
    m = Manifest(ds)
    recs = m.records()
    recs["sample_000000"]["files"] = folder_checksums(folder)
    m.compact(recs)
    bad = {s.id: s.problems for s in verify_dataset(ds).bad}
    assert list(bad) == ["sample_000000"]
    assert any("Z outside" in p for p in bad["sample_000000"])
    assert any("unit length" in p for p in bad["sample_000000"])


def test_failed_samples_are_recorded_reported_and_retried(tmp_path: Path) -> None:
    """Sample 0 raises; sample 2 (the last, so no other task shares its worker's death) kills its
    worker with no retries allowed (Dask's KilledWorker)."""
    import dask

    cfg = config_from_dict({"n": 3, "seed": 1, "camera": {"window_px": [8, 8], "spp": 1, "stokes": False}})
    ds = tmp_path / "ds"
    fn = functools.partial(fake_sample, fail_index=0, kill_index=2, marker=str(tmp_path / "killed"))
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        res = generate(cfg, ds, workers=1, sample_fn=fn, progress=False)
    assert sorted(res.failed) == ["sample_000000", "sample_000002"] and res.done == 1
    recs = Manifest(ds).records()
    assert recs["sample_000000"]["error"].startswith("RuntimeError")
    assert recs["sample_000002"]["error"].startswith("KilledWorker")
    assert not (ds / "samples" / "sample_000000").exists()
    assert not (ds / "samples" / "sample_000001" / "stokes.exr").exists()    # stokes = false
    assert [s.id for s in verify_dataset(ds).bad] == ["sample_000000", "sample_000002"]
    res = generate(cfg, ds, workers=1, sample_fn=fake_sample, progress=False)
    assert (res.done, res.skipped, res.failed) == (2, 1, [])
    assert verify_dataset(ds).ok


def test_folder_of_another_configuration_is_refused_unless_forced(tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    cfg0 = config_from_dict({"n": 0})
    generate(cfg0, ds, sample_fn=fake_sample, progress=False)
    other = config_from_dict({"n": 0, "seed": 9})
    with pytest.raises(InputError, match="seed"):
        generate(other, ds, sample_fn=fake_sample, progress=False)
    _prepare_root(ds, dataclasses.replace(cfg0, n=5), resolve_library(cfg0), force=False)  # n may change
    generate(other, ds, sample_fn=fake_sample, progress=False, force=True)
    assert json.loads((ds / "dataset.json").read_text())["config"]["seed"] == 9


def test_joins_an_existing_cluster_and_leaves_it_running(tmp_path: Path) -> None:
    from distributed import Client, LocalCluster

    cfg = config_from_dict({"n": 2, "seed": 2, "camera": {"window_px": [8, 8], "spp": 1}})
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        res = generate(cfg, tmp_path / "ds", scheduler=cluster.scheduler_address, sample_fn=fake_sample,
                       progress=False)
        assert (res.done, res.workers) == (2, 1)
        with Client(cluster) as client:     # still up, and the plugin is registered on its worker
            assert len(client.scheduler_info()["workers"]) == 1
            plugins = client.run(lambda dask_worker: sorted(dask_worker.plugins))
            assert all("em3d-simulator" in p for p in plugins.values())
    assert verify_dataset(tmp_path / "ds").ok
    with pytest.raises(InputError, match="cannot reach"):
        generate(dataclasses.replace(cfg, n=3), tmp_path / "ds", scheduler="tcp://127.0.0.1:9", progress=False,
                 sample_fn=fake_sample, connect_timeout_s=1.0)


def test_without_dask_generate_says_what_to_install(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)     # makes `import distributed` fail
    with pytest.raises(InputError, match=r"pip install 'em3d\[dist\]'"):
        generate(config_from_dict({"n": 1}), tmp_path / "ds", sample_fn=fake_sample, progress=False)


def test_a_second_client_on_the_same_folder_is_refused(tmp_path: Path) -> None:
    from em3d_sim.dataset.runner import _exclusive

    (tmp_path / "ds").mkdir()
    with _exclusive(tmp_path / "ds"):
        with pytest.raises(InputError, match="another"):
            generate(config_from_dict({"n": 1}), tmp_path / "ds", sample_fn=fake_sample, progress=False)


_INTERRUPTIBLE = """
import sys, time
sys.path.insert(0, {here!r})
from em3d_core.cli import main
from em3d_sim.dataset.config import config_from_dict
from em3d_sim.dataset.runner import generate
from test_dataset_engine import fake_sample

def slow_sample(*args, **kw):
    out = fake_sample(*args, **kw)
    time.sleep(0.5)
    return out

@main.command("gen")
def gen():
    generate(config_from_dict({cfg!r}), {out!r}, workers=2, sample_fn=slow_sample, progress=False)

sys.exit(main(["gen"]))
"""


def _interruptible(out: Path) -> subprocess.Popen:
    """``em3d gen``: the dataset engine on 2 Dask workers through the em3d command line, with a slow
    stand-in simulator, in its own session (process group)."""
    code = _INTERRUPTIBLE.format(here=str(Path(__file__).parent), out=str(out),
                                 cfg={"n": 24, "seed": 4, "camera": {"window_px": [16, 12], "spp": 1}})
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def test_interrupted_and_killed_clients_leave_complete_samples_and_no_workers(tmp_path: Path) -> None:
    """The quick stand-in for tests/sim/test_dataset_e2e.py's slow test (its steps 1 and 2, with the
    stand-in simulator): Ctrl-C (SIGINT) stops `em3d` with status 130 and a line saying so (no traceback), SIGKILL of the client
    takes its Dask workers with it, and every recorded sample is complete and intact."""
    out = tmp_path / "ds"
    proc = _interruptible(out)
    wait_for_records(proc, out, 1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130
    said = proc.stdout.read()
    assert "em3d: interrupted" in said and "Traceback" not in said, said
    assert session_gone(proc.pid)

    proc = _interruptible(out)
    wait_for_records(proc, out, len(list(Manifest(out).lines())) + 1)
    proc.kill()
    proc.wait(timeout=30)
    assert session_gone(proc.pid), "Dask workers outlived the killed client"
    records = Manifest(out).records()
    assert 1 <= len(records) < 24
    for sid, rec in records.items():
        assert rec["status"] == "done" and folder_checksums(out / "samples" / sid) == rec["files"]
    assert not verify_dataset(out).ok                               # the rest is missing (a rerun: the tests above)


def test_a_sample_carries_copies_of_its_image_textures(tmp_path: Path) -> None:
    """With image textures, each sample folder holds the images its scene names (byte copies of the
    sources), so its scene.toml loads on its own; without them no texture file is written."""
    pytest.importorskip("mitsuba")
    from em3d_sim.scene import load_scene

    textures = Path(__file__).resolve().parents[2] / "scenes" / "textures"
    cfg = config_from_dict({"n": 4, "seed": 9, "camera": {"window_px": [16, 12], "spp": 1},
                            "materials": {"library_probability": 0.0, "texture_probability": 1.0,
                                          "texture_kinds": ["image"],
                                          "texture_images": [str(textures / "brick.png"), str(textures / "grass.png")]}})
    files = _reference_bytes(cfg, 1, tmp_path)
    spec = randomize_sample(cfg, 1)
    assert spec["textures"] and set(spec["textures"]) <= set(files)
    for name, src in spec["textures"].items():
        assert files[name] == Path(src).read_bytes()
    folder = tmp_path / "ref1" / "samples" / spec["id"]
    scene = load_scene(folder / "scene.toml")
    paths = {o.material.texture.path for o in scene.objects if o.material.texture is not None}
    assert paths and all(p.parent == folder.resolve() for p in paths)
    assert not any(n.startswith("texture_") for n in _reference_bytes(CFG, 1, tmp_path / "plain"))
