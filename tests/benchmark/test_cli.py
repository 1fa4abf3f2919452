"""em3d bench: listing, refusing to overwrite, and exit 1 naming a failed gate."""
from __future__ import annotations

import pytest
from click.testing import CliRunner

from em3d_core.cli import main


def test_list_prints_every_run_and_group():
    res = CliRunner().invoke(main, ["bench", "--list", "--suite", "paper"])
    assert res.exit_code == 0
    assert "s17_cardboard_box-pose-8" in res.output and "group fig4_materials (distinct)" in res.output
    assert "fig3d_face" in res.output
    bad = CliRunner().invoke(main, ["bench", "--list", "--suite", "nope"])
    assert bad.exit_code == 2 and "unknown suite" in bad.output


def test_failed_gate_exits_1_and_is_named(tmp_path, monkeypatch):
    import benchmark.runner as runner

    def fake_run_suite(suite, opts, progress=True, client=None):
        return {"runs": [{"name": "tilted_plane"}], "errors": [], "simulated": 1, "cached": 0, "seconds_total": 1.0,
                "gates": [{"gate": "quick:runs/tilted_plane:em3d_improved:depth.normalized_error <= 0.002",
                           "passed": False, "value": 0.01},
                          {"gate": "quick:runs/tilted_plane:em3d_paper:depth.completeness >= 0.9",
                           "passed": True, "value": 1.0}]}

    monkeypatch.setattr(runner, "run_suite", fake_run_suite)
    res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--out", str(tmp_path)])
    assert res.exit_code == 1
    assert "FAILED gate quick:runs/tilted_plane:em3d_improved:depth.normalized_error <= 0.002" in res.output
    assert "gates 1/2 passed" in res.output
    (tmp_path / "summary.json").write_text("{}")
    again = CliRunner().invoke(main, ["bench", "--suite", "quick", "--out", str(tmp_path)])
    assert again.exit_code == 2 and "--force" in again.output


def test_cache_key_follows_content(tmp_path):
    pytest.importorskip("mitsuba")
    from em3d_core.camera import camera_to_toml

    from benchmark.cache import simulation_key
    from benchmark.runner import resolve_scene
    from benchmark.suites import Run

    base = Run(name="p", scene="distance_plane", roi=(1200, 1000, 48, 48), spp=1)
    moved = Run(name="q", scene="distance_plane", roi=(1200, 1000, 48, 48), spp=1,
                changes={"objects.0.position.2": 0.7})

    def key(run):
        s = resolve_scene(run)
        return simulation_key(s.to_dict(), camera_to_toml(s.build_camera()))

    assert key(base) == key(Run(name="other-name", scene="distance_plane", roi=(1200, 1000, 48, 48), spp=1))
    assert key(base) != key(moved)
    assert key(base) != key(Run(name="p", scene="distance_plane", roi=(1200, 1000, 48, 48), spp=2))


def test_cache_key_follows_the_psf_stack_content_not_its_path(tmp_path):
    """A preset camera names its PSF stack by absolute path: a second checkout (another path, the same
    bytes) keeps the key, a stack of other bytes changes it."""
    from benchmark.cache import simulation_key

    a, b, c = tmp_path / "a.npz", tmp_path / "elsewhere.npz", tmp_path / "other.npz"
    a.write_bytes(b"stack")
    b.write_bytes(b"stack")
    c.write_bytes(b"another stack")
    cam = '[calibration]\na_rad = 1.0\npsf_stack = "{}"\n'
    scene = {"name": "s", "objects": []}
    assert simulation_key(scene, cam.format(a)) == simulation_key(scene, cam.format(b))
    assert simulation_key(scene, cam.format(a)) != simulation_key(scene, cam.format(c))
    assert simulation_key(scene, cam.format(a)) != simulation_key(scene, cam.format(a).replace("1.0", "2.0"))


# ------------------------------------------------------------------- gates that cannot pass vacuously
def _never_run(monkeypatch):
    """Make running a suite an error: a refused gates file must be refused before any work."""
    import benchmark.runner as runner

    def fail(*args, **kwargs):
        raise AssertionError("the suite ran although its gates file was refused")

    monkeypatch.setattr(runner, "run_suite", fail)


@pytest.mark.parametrize("content, message", [
    (None, "no such gates file"),
    ("", "holds no gate of suite 'quick'"),
    ("# only comments\nversion = 3\n", "holds no gate of suite 'quick'"),
    ('[paper.runs.fig3d_face.em3d_improved]\n"depth.normalized_error" = { max = 0.1 }\n',
     "holds no gate of suite 'quick'"),
    ('[quick.runs.no_such_run.em3d_improved]\n"depth.normalized_error" = { max = 0.1 }\n'
     '[quick.groups.no_such_group.em3d_paper]\nn_s_spread = { max = 0.1 }\n',
     "none of its 2 gates names a run or group of suite 'quick'"),
    (b"# r\xe9glage\n", "not UTF-8"),
])
def test_a_gates_file_that_gates_nothing_is_refused(tmp_path, monkeypatch, content, message):
    """Missing, empty, for another suite, for runs the suite does not have, unreadable: exit 2 with one
    line naming the file, before anything runs or is written (``gates 0/0 passed`` and exit 0 before)."""
    _never_run(monkeypatch)
    gates = tmp_path / "mygates.toml"
    if isinstance(content, str):
        gates.write_text(content)
    elif content is not None:
        gates.write_bytes(content)
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--gates", str(gates), "--out", str(out)])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(gates) in lines[0] and message in lines[0], res.stderr
    assert not out.exists()


def test_an_ungated_suite_says_so_and_a_gated_one_keeps_its_gates(tmp_path, monkeypatch):
    """With the versioned gates file, a measurement suite without gates (frames) runs and says it is
    not gated, instead of "gates 0/0 passed"; the quick suite is gated by the default file."""
    import benchmark.runner as runner
    from benchmark.gates import GATES_FILE, suite_gates
    from benchmark.suites import load_suite

    assert suite_gates(load_suite("frames"), GATES_FILE) == []
    assert len(suite_gates(load_suite("quick"), GATES_FILE)) > 0

    monkeypatch.setattr(runner, "run_suite", lambda suite, opts, progress=True, client=None: {
        "runs": [{"name": r.name} for r in suite.runs], "errors": [], "simulated": 0, "cached": 3,
        "seconds_total": 1.0, "gates": []})
    res = CliRunner().invoke(main, ["bench", "--suite", "frames", "--out", str(tmp_path / "f")])
    assert res.exit_code == 0, res.output
    assert "suite frames has no gates" in res.output and "0/0" not in res.output
    explicit = CliRunner().invoke(main, ["bench", "--suite", "frames", "--gates", str(GATES_FILE),
                                         "--out", str(tmp_path / "g")])
    assert explicit.exit_code == 2 and "holds no gate of suite 'frames'" in explicit.stderr


def test_every_run_of_a_gated_suite_is_gated_or_listed_as_ungated(tmp_path, monkeypatch):
    """A gates file that gates some of the suite's runs: the others would pass unchecked, so the suite
    is refused (exit 2, one line naming the file and the runs) until they are gated or listed under
    ``[SUITE] ungated``; listed, the suite runs and says how many runs are ungated. The shipped file
    gates every run of quick and paper (each has gates of its own)."""
    import benchmark.runner as runner
    from benchmark.gates import GATES_FILE, suite_gates, unmatched_runs
    from benchmark.suites import load_suite

    for name in ("quick", "paper", "generalization", "generalization-short"):
        suite = load_suite(name)
        assert unmatched_runs(suite, suite_gates(suite, GATES_FILE)) == [], name
    quick = load_suite("quick")
    one = '[quick.runs.tilted_plane.em3d_improved]\n"depth.normalized_error" = { max = 0.1 }\n'
    gates = tmp_path / "some.toml"
    gates.write_text(one)
    _never_run(monkeypatch)
    res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--gates", str(gates), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(gates) in lines[0] and f"{len(quick.runs) - 1} run(s) of suite 'quick' have no gate" \
        in lines[0] and "quick.ungated" in lines[0], lines
    assert not (tmp_path / "o").exists()
    others = [r.name for r in quick.runs if r.name != "tilted_plane"]
    gates.write_text('[quick]\nungated = ["calibration_sphere*", "fig3*", "s17_plastic_box-pose-*", "tilted_plane-512"]\n' + one)
    assert unmatched_runs(quick, suite_gates(quick, gates), ("calibration_sphere*", "fig3*", "s17_plastic_box-pose-*",
                                                               "tilted_plane-512")) == []
    monkeypatch.setattr(runner, "run_suite", lambda suite, opts, progress=True, client=None: {
        "runs": [{"name": r.name} for r in suite.runs], "errors": [], "simulated": 0, "cached": 10,
        "seconds_total": 1.0, "gates": [{"gate": "g", "passed": True, "value": 0.01}]})
    res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--gates", str(gates), "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert f"gates 1/1 passed; {len(others)} run(s) listed as ungated" in res.output
    gates.write_text('[quick]\nungated = "fig3*"\n' + one)
    res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--gates", str(gates), "--out", str(tmp_path / "p")])
    assert res.exit_code == 2 and "quick.ungated: must be an array" in res.stderr
