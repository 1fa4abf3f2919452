"""End to end with the real simulator: `em3d dataset generate` interrupted (SIGINT), killed (SIGKILL),
rerun to completion, verified, compared byte for byte with a 1-worker run of the same dataset, and a
sample remade from its own scene.toml by `simulate_scene`."""
from __future__ import annotations

import importlib.util
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from em3d_sim.dataset.config import load_config
from em3d_sim.dataset.manifest import Manifest, folder_checksums
from em3d_sim.dataset.runner import generate
from em3d_sim.dataset.verify import verify_dataset
from sim_helpers import session_gone, wait_for_records

pytestmark = pytest.mark.skipif(
    any(importlib.util.find_spec(m) is None for m in ("mitsuba", "em3d_sim.simulate", "distributed")),
    reason="needs the simulator (mitsuba, em3d_sim.simulate) and Dask (distributed)")

N = 5
CONFIG = f"""
n = {N}
seed = 21
[camera]
window_px = [32, 32]
spp = 1
[objects]
count = [1, 2]
"""


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "em3d_core.cli", "dataset", *args]


def _start(cfg: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(_cli("generate", str(cfg), "--out", str(out), "--workers", "2", "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _sample_bytes(root: Path) -> dict[str, dict[str, bytes]]:
    out = {}
    for folder in sorted((root / "samples").iterdir()):
        files = {p.name: p.read_bytes() for p in sorted(folder.iterdir())}
        meta = json.loads(files["meta.json"])
        for k in ("git_commit", "git_dirty"):   # the shared tree may get a commit between the runs
            meta["provenance"].pop(k)
        files["meta.json"] = json.dumps(meta, sort_keys=True).encode()
        out[folder.name] = files
    return out


def test_a_generated_sample_is_remade_from_its_scene_file(tmp_path: Path, psf_stack) -> None:
    """The quick stand-in for the slow test below (its steps 4 and 5, on one sample and one worker):
    the real simulator through the dataset engine makes a complete, verified sample whose scene.toml
    alone reproduces it, byte for byte, with ``simulate_scene``."""
    from em3d_sim.dataset.config import config_from_dict
    from em3d_sim.simulate import simulate_scene

    cfg = config_from_dict({"n": 1, "seed": 21, "camera": {"window_px": [32, 32], "spp": 1},
                            "objects": {"count": [1, 2]}})
    res = generate(cfg, tmp_path / "ds", workers=1, progress=False)
    assert (res.done, res.failed) == (1, []) and verify_dataset(tmp_path / "ds").ok
    sample = tmp_path / "ds" / "samples" / "sample_000000"
    assert json.loads((sample / "meta.json").read_text())["settings"]["threads"] == 1
    simulate_scene(sample / "scene.toml", tmp_path / "again", progress=False, threads=1)
    for name in ("raw.png", "truth.exr", "stokes.exr", "camera.toml"):
        assert (tmp_path / "again" / name).read_bytes() == (sample / name).read_bytes(), name


@pytest.mark.slow
def test_generate_interrupted_killed_and_rerun_equals_a_one_worker_run(tmp_path: Path, psf_stack) -> None:
    """(``psf_stack``: the shared session fixture, so the PSF cache is built once for all tests.)"""
    cfg_path = tmp_path / "cfg.toml"
    cfg_path.write_text(CONFIG)
    out = tmp_path / "ds"

    # 1. SIGINT (Ctrl-C) after the first sample: exit 130, the finished samples stay valid
    proc = _start(cfg_path, out)
    wait_for_records(proc, out, 1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130, proc.stdout.read()
    assert session_gone(proc.pid)

    # 2. SIGKILL after one more sample: no clean-up at all, the workers die with their client
    proc = _start(cfg_path, out)
    recorded = wait_for_records(proc, out, len(list(Manifest(out).lines())) + 1)
    proc.kill()
    proc.wait(timeout=30)
    assert session_gone(proc.pid), "Dask workers outlived the killed client"
    records = Manifest(out).records()
    assert 1 <= recorded < N and len(records) == recorded
    for sid, rec in records.items():                 # every recorded sample is complete and intact
        assert rec["status"] == "done" and folder_checksums(out / "samples" / sid) == rec["files"]
    r = subprocess.run(_cli("verify", str(out)), capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "missing" in r.stdout

    # 3. the same command again finishes the rest
    r = subprocess.run(_cli("generate", str(cfg_path), "--out", str(out), "--workers", "2", "--quiet"),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"{N - recorded} made, {recorded} already complete, 0 failed" in r.stdout
    r = subprocess.run(_cli("verify", str(out)), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout
    lines = list(Manifest(out).lines())
    assert sorted(x["id"] for x in lines) == [f"sample_{k:06d}" for k in range(N)]   # no duplicates
    assert sorted(p.name for p in (out / "samples").iterdir()) == [f"sample_{k:06d}" for k in range(N)]
    assert not (out / ".tmp").exists()

    # 4. byte-identical to the same dataset made in one go by one worker
    ref = tmp_path / "ref"
    res = generate(load_config(cfg_path), ref, workers=1, progress=False)
    assert res.done == N and verify_dataset(ref).ok
    meta = json.loads((ref / "samples" / "sample_000000" / "meta.json").read_text())
    assert meta["settings"]["threads"] == 1                 # drjit and FFT threads bounded per worker
    assert _sample_bytes(out) == _sample_bytes(ref)

    # 5. a sample's scene.toml alone reproduces it with the simulator (seed, spp and window are in it)
    from em3d_sim.simulate import simulate_scene

    sample = out / "samples" / "sample_000003"
    simulate_scene(sample / "scene.toml", tmp_path / "again", progress=False, threads=1)
    for name in ("raw.png", "truth.exr", "stokes.exr", "camera.toml"):
        assert (tmp_path / "again" / name).read_bytes() == (sample / name).read_bytes(), name
