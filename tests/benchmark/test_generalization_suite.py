"""The short generalization suite end to end: six randomized scenes (benchmark/generalization.toml,
seed 1000, 512 px windows, 4 spp) simulated, reconstructed by every method and scored, then gated.

No parameter of the reconstruction was tuned on these scenes. Its gates (suite-level median / p90
gates of benchmark/gates.toml) are the lead's; until they exist the gates assertion fails.
Budget: about 100 s on 2 shared cores with a cold simulation cache and two jobs, no figures.
"""
from __future__ import annotations

import importlib.util
import json
import math

import pytest
from click.testing import CliRunner

from benchmark.baselines import METHODS
from benchmark.suites import load_suite

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mitsuba") is None, reason="the benchmark simulates: needs em3d[sim]")


def test_generalization_short_suite_simulates_scores_and_passes_its_gates(tmp_path, psf_stack):
    """(``psf_stack``: the shared session fixture builds the PSF cache once, before the two job
    processes would each build it.)"""
    from em3d_core.cli import main

    from benchmark.cache import default_cache_dir
    from benchmark.runner import simulate_cached

    suite = load_suite("generalization-short")
    assert len(suite.runs) == 6
    out = tmp_path / "generalization-short"
    res = CliRunner().invoke(main, ["bench", "--suite", "generalization-short", "--out", str(out), "--jobs", "2",
                                    "--no-figures"])
    summary = json.loads((out / "summary.json").read_text())
    assert not summary["errors"], summary["errors"]
    assert [r["name"] for r in summary["runs"]] == [r.name for r in suite.runs]
    for run, row in zip(suite.runs, summary["runs"]):
        assert row["roi"][2:] == [512, 512] and row["spp"] == 4
        assert run.description in row["description"]            # the report names shape, material, ...
        assert set(row["methods"]) == set(METHODS)
        for m, v in row["methods"].items():
            depth = v["metrics"]["depth"]
            assert depth["n_scored"] > 0, f"{row['name']}: no scored pixel for {m}"
            if depth["n_valid"]:
                assert math.isfinite(depth["normalized_error"]) and depth["rmse_mm"] >= 0
        assert row["methods"]["em3d_improved"]["metrics"]["depth"]["n_valid"] > 0
        assert math.isfinite(row["methods"]["em3d_improved"]["flat"]["shape.relief_error_mm"])
    # the same suite loaded again resolves to the same simulations: a second bench run only reconstructs
    for run, row in zip(load_suite("generalization-short").runs, summary["runs"]):
        sim_dir, cached, _, key = simulate_cached(run, default_cache_dir())
        assert cached and key == row["sim_key"]
    failed = [f"{g['gate']} (value {g['value']})" for g in summary["gates"] if not g["passed"]]
    assert summary["gates"], "generalization-short has no gates in benchmark/gates.toml yet"
    assert res.exit_code == 0 and not failed, "failed gates:\n" + "\n".join(failed) + "\n" + res.output
