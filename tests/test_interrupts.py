"""Interrupted runs (issue 18): SIGINT and SIGKILL at a few points of a tiny ``em3d simulate`` and
``em3d reconstruct`` (separate processes). Wherever the signal lands, the output folder holds no partial
set under its final names without the INCOMPLETE marker; an interrupt exits 130 with one line (never a
traceback); the Mitsuba variant never changes; and a rerun without --force finishes the set, whole, with
the same bytes as an uninterrupted run (all but timings.json and provenance.json) and no debris.

The points are reached by watching the folder, not by timing: the start (before the process has
imported anything), the marker's appearance (the set being written) and the first output file's.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from em3d_core.cli import main
from em3d_core.io import incomplete_marker, read_json

REPO = Path(__file__).resolve().parents[1]
ROI = "1160,960,128,128"
VOLATILE = {"timings.json", "provenance.json"}
SETS = {"simulate": ["raw.png", "camera.toml", "truth.exr", "stokes.exr", "meta.json", "timings.json",
                     "provenance.json"],
        "reconstruct": ["depth.exr", "normals.exr", "result.json", "timings.json", "pointcloud.ply", "cue.npz",
                        "provenance.json"]}
POINTS = ("start", "marker", "first file")


def _args(kind: str, out: Path, sim: Path) -> list[str]:
    if kind == "simulate":
        return ["simulate", str(REPO / "scenes" / "tilted_plane.toml"), "--out", str(out), "--roi", ROI, "--spp", "2",
                "--quiet"]
    return ["reconstruct", str(sim / "raw.png"), "--camera", str(sim / "camera.toml"), "--out", str(out),
            "--no-progress"]


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory, mi):
    """An uninterrupted simulation and reconstruction (in-process), and the variant in use."""
    d = tmp_path_factory.mktemp("ref")
    for kind in ("simulate", "reconstruct"):
        res = CliRunner().invoke(main, _args(kind, d / kind, d / "simulate"))
        assert res.exit_code == 0, res.output
    return d, mi.variant()


def _interrupt(args: list[str], out: Path, point: str, sig: int) -> subprocess.CompletedProcess:
    """Run ``em3d ARGS`` in a new process and send ``sig`` at ``point`` (or when it ends first)."""
    proc = subprocess.Popen([sys.executable, "-m", "em3d_core.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    kind = args[0]
    first = out / SETS[kind][0]
    while proc.poll() is None:
        if point == "start" or (point == "marker" and (out / incomplete_marker(kind)).exists()) or \
                (point == "first file" and first.exists()):
            proc.send_signal(sig)
            break
        time.sleep(0.002)
    stdout, stderr = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(args, proc.returncode, stdout, stderr)


@pytest.mark.parametrize("kind", ["simulate", "reconstruct"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_an_interrupted_run_leaves_a_whole_or_marked_set_and_a_clean_rerun(reference, tmp_path, kind, sig):
    ref, variant = reference
    names = SETS[kind]
    for point in POINTS:
        out = tmp_path / point.replace(" ", "_")
        proc = _interrupt(_args(kind, out, ref / "simulate"), out, point, sig)
        assert "Traceback" not in proc.stderr, proc.stderr
        if proc.returncode == 0:                            # it finished before the signal came
            assert not (out / incomplete_marker(kind)).exists()
        elif sig == signal.SIGINT:
            assert proc.returncode in (130, -signal.SIGINT), (point, proc.returncode, proc.stderr)
            assert proc.stderr.strip().splitlines() in ([], ["em3d: interrupted"]), proc.stderr
        else:
            assert proc.returncode == -signal.SIGKILL
        present = [n for n in names if (out / n).exists()]
        marked = (out / incomplete_marker(kind)).exists()
        print(f"{kind} {sig!r} at {point}: exit {proc.returncode}, marked {marked}, {len(present)}/{len(names)} files")
        assert marked or present in ([], names), (point, present)          # partial only when marked
        if kind == "simulate" and (out / "meta.json").exists():
            assert read_json(out / "meta.json")["settings"]["variant"] == variant
        rerun = CliRunner().invoke(main, _args(kind, out, ref / "simulate"))
        if present == names and not marked:                # a whole set: a rerun needs --force
            assert rerun.exit_code == 2 and "--force" in rerun.stderr
        else:
            assert rerun.exit_code == 0, (point, rerun.output)
            assert ("incomplete set" in rerun.stderr) == marked
        got, want = _files(out), _files(ref / kind)
        assert set(got) == set(want), (point, sorted(set(got) ^ set(want)))    # no marker, no temporaries
        assert {n for n in want if got[n] != want[n]} <= VOLATILE, point
