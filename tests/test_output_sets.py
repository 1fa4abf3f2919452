"""Output sets that are whole or marked, --force that replaces the whole set, and determinism as written
(issue 18): a command's files appear with INCOMPLETE-<command>.txt beside them until the last one is
written; a rerun of a marked folder says so and replaces it; the debris of a killed run goes; the same
inputs give the same bytes in every file but timings.json and provenance.json."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from em3d_core.cli import main
from em3d_core.errors import InputError, OutputExistsError
from em3d_core.io import check_complete, incomplete_marker, output_set, write_json

REPO = Path(__file__).resolve().parents[1]
ROI = "1160,960,128,128"
#: the files whose content may differ between two identical runs (wall-clock times, absolute paths)
VOLATILE = {"timings.json", "provenance.json"}


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


# ------------------------------------------------------------------------------------- output_set
def test_the_marker_stands_while_the_set_is_written(tmp_path):
    out = tmp_path / "o"
    with output_set(out, ["a.json", "b.json"], force=False, kind="x") as d:
        assert (d / incomplete_marker("x")).is_file()
        with pytest.raises(InputError, match="incomplete set of `em3d x` outputs"):
            check_complete(d, "x")
        write_json(d / "a.json", {"a": 1})
        write_json(d / "b.json", {"b": 2})
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "b.json"]
    check_complete(out, "x")


def test_a_failure_before_any_write_leaves_the_folder_as_it_was(tmp_path):
    out = tmp_path / "new"
    with pytest.raises(InputError, match="no DH signal"):
        with output_set(out, ["a.json"], force=False, kind="x"):
            raise InputError("no DH signal")
    assert not out.exists()                                 # made here, so gone again
    old = tmp_path / "old"
    with output_set(old, ["a.json"], force=False, kind="x") as d:
        write_json(d / "a.json", {"v": 1})
    with pytest.raises(KeyboardInterrupt):
        with output_set(old, ["a.json"], force=True, kind="x"):
            raise KeyboardInterrupt
    assert sorted(p.name for p in old.iterdir()) == ["a.json"]     # the old set, whole, unmarked


def test_a_failure_midway_leaves_a_marked_set_that_a_rerun_replaces(tmp_path):
    out = tmp_path / "o"
    with pytest.raises(KeyboardInterrupt):
        with output_set(out, ["a.json", "b.json"], force=False, kind="x") as d:
            write_json(d / "a.json", {"run": 1})
            raise KeyboardInterrupt
    assert (out / incomplete_marker("x")).is_file() and not (out / "b.json").exists()
    with pytest.warns(RuntimeWarning), pytest.raises(InputError):        # refused again before any write:
        with output_set(out, ["a.json", "b.json"], force=False, kind="x"):
            raise InputError("bad frame")
    assert (out / incomplete_marker("x")).is_file()                        # still marked
    with pytest.warns(RuntimeWarning, match="incomplete set of `em3d x` outputs .* replacing it"):
        with output_set(out, ["a.json", "b.json"], force=False, kind="x") as d:    # no --force needed
            write_json(d / "a.json", {"run": 2})
            write_json(d / "b.json", {"run": 2})
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "b.json"]
    with pytest.raises(OutputExistsError, match="--force"):         # a whole set needs --force again
        with output_set(out, ["a.json", "b.json"], force=False, kind="x"):
            pass


def test_force_replaces_the_whole_set_and_nothing_else(tmp_path):
    out = tmp_path / "o"
    with output_set(out, ["a.json", "figures"], force=False, kind="x", stale=("metrics.json",)) as d:
        write_json(d / "a.json", {"run": 1})
        (d / "figures").mkdir()
        write_json(d / "figures" / "1.json", {})
    write_json(out / "metrics.json", {"of": "run 1"})             # another command's, made from the old set
    (out / "notes.txt").write_text("the user's")
    with pytest.raises(OutputExistsError, match="a.json, figures, metrics.json"):
        with output_set(out, ["a.json", "figures"], force=False, kind="x", stale=("metrics.json",)):
            pass
    with output_set(out, ["a.json", "figures"], force=True, kind="x", stale=("metrics.json",)) as d:
        write_json(d / "a.json", {"run": 2})                     # no figures this time
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "notes.txt"]
    assert (out / "notes.txt").read_text() == "the user's"


def test_a_killed_runs_temporaries_go_and_nobody_elses(tmp_path):
    out = tmp_path / "o"
    (out / "figures").mkdir(parents=True)
    debris = [out / ".raw.0123456789ab.tmp.png", out / ".depth.a1b2c3d4e5f6.tmp.exr",
              out / "figures" / ".7_final_depth.b9749e114e9c.tmp.png"]
    kept = [out / ".notes.0123456789ab.tmp.txt", out / ".raw.png.swp", out / "raw.tmp.png"]
    for p in debris + kept:
        p.write_bytes(b"half")
    (out / incomplete_marker("x")).write_text("a SIGKILL left this\n")
    with pytest.warns(RuntimeWarning, match="incomplete"), \
            output_set(out, ["raw.png", "depth.exr", "figures"], force=False, kind="x") as d:
        assert not any(p.exists() for p in debris)
        write_json(d / "depth.exr", {})
    assert not any(p.exists() for p in debris)
    assert all(p.read_bytes() == b"half" for p in kept)


# -------------------------------------------------------------------------------- the commands
@pytest.fixture(scope="module")
def sim(tmp_path_factory, mi):
    d = tmp_path_factory.mktemp("sets")
    res = run("simulate", REPO / "scenes" / "tilted_plane.toml", "--out", d / "a", "--roi", ROI, "--spp", 1, "--quiet")
    assert res.exit_code == 0, res.output
    return d


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_inputs_same_bytes_in_every_file_but_timings_and_provenance(sim, tmp_path):
    """Two simulations of one scene and two reconstructions of one frame (figures included), into
    other folders and from another working directory: every file is the same bytes, but the two that
    hold wall-clock times and absolute paths."""
    res = run("simulate", REPO / "scenes" / "tilted_plane.toml", "--out", tmp_path / "b", "--roi", ROI, "--spp", 1,
              "--quiet")
    assert res.exit_code == 0, res.output
    a, b = _files(sim / "a"), _files(tmp_path / "b")
    assert set(a) == set(b) and VOLATILE <= set(a) and "meta.json" in a
    assert {n for n in a if a[n] != b[n]} <= VOLATILE
    recs = []
    for i, cwd in enumerate((REPO, tmp_path)):
        here = os.getcwd()
        os.chdir(cwd)
        try:
            res = run("reconstruct", sim / "a" / "raw.png", "--camera", sim / "a" / "camera.toml",
                      "--out", tmp_path / f"rec{i}", "--no-progress")
        finally:
            os.chdir(here)
        assert res.exit_code == 0, res.output
        recs.append(_files(tmp_path / f"rec{i}"))
    assert set(recs[0]) == set(recs[1]) and any(n.startswith("figures/") for n in recs[0])
    assert {n for n in recs[0] if recs[0][n] != recs[1][n]} <= VOLATILE


def test_reconstruct_force_replaces_the_whole_set(sim, tmp_path):
    """--force --no-figures after a run with figures and a score: the old figures/ and metrics.json
    (which described the old set) go, the user's own file stays."""
    out = tmp_path / "rec"
    frame = ["reconstruct", sim / "a" / "raw.png", "--camera", sim / "a" / "camera.toml", "--out", out, "--no-progress"]
    assert run(*frame).exit_code == 0
    assert run("score", out, "--truth", sim / "a").exit_code == 0
    (out / "notes.txt").write_text("mine")
    assert (out / "figures").is_dir() and (out / "metrics.json").is_file()
    res = run(*frame, "--force", "--no-figures")
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["cue.npz", "depth.exr", "normals.exr", "notes.txt", "pointcloud.ply", "provenance.json", "result.json",
         "timings.json"])


def test_score_refuses_an_incomplete_set(sim, tmp_path):
    out = tmp_path / "rec"
    assert run("reconstruct", sim / "a" / "raw.png", "--camera", sim / "a" / "camera.toml", "--out", out,
               "--no-figures", "--no-progress").exit_code == 0
    (out / incomplete_marker("reconstruct")).write_text("killed\n")
    res = run("score", out, "--truth", sim / "a")
    assert res.exit_code == 2 and res.stderr.strip().splitlines() == [
        f"em3d: error: {out}: holds an incomplete set of `em3d reconstruct` outputs (INCOMPLETE-reconstruct.txt: "
        "its run was interrupted); rerun `em3d reconstruct` into it"]
    assert not (out / "metrics.json").exists()
