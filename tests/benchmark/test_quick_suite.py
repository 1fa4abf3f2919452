"""The quick suite end to end (simulation, every method, scores) must pass its gates: it gates CI.

Budget: <= 5 minutes on 2 cores with a cold simulation cache (the PSF stack build included); with two
jobs and no figures about 1 minute.
"""
from __future__ import annotations

import importlib.util
import json

import pytest
from click.testing import CliRunner

from benchmark.baselines import METHODS
from benchmark.gates import load_gates
from benchmark.suites import load_suite

pytestmark = pytest.mark.skipif(importlib.util.find_spec("mitsuba") is None, reason="the benchmark simulates: needs em3d[sim]")


def test_quick_suite_passes_its_gates(tmp_path, psf_stack):
    """(``psf_stack``: the shared session fixture builds the PSF cache once, before the two job
    processes would each build it.)"""
    from em3d_core.cli import main

    suite = load_suite("quick")
    gates = load_gates("quick")
    gated = {g.where for g in gates}
    assert {f"runs/{r.name}" for r in suite.runs} <= gated, "every quick run needs gates"
    assert {f"groups/{g.name}" for g in suite.groups} <= gated

    out = tmp_path / "quick"
    # two job processes (the runs are independent; the gate values are those of one job, value for
    # value) and no figures (tests/benchmark/test_report.py draws them): ~3x faster on 2 cores
    res = CliRunner().invoke(main, ["bench", "--suite", "quick", "--out", str(out), "--jobs", "2", "--no-figures"])
    summary = json.loads((out / "summary.json").read_text())
    failed = [f"{g['gate']} (value {g['value']})" for g in summary["gates"] if not g["passed"]]
    assert not summary["errors"], summary["errors"]
    assert res.exit_code == 0 and not failed, "failed gates:\n" + "\n".join(failed) + "\n" + res.output
    assert len(summary["gates"]) == len(gates)
    for run in summary["runs"]:
        assert set(run["methods"]) == set(METHODS)
    report = (out / "report.md").read_text()
    assert "The paper's numbers beside ours" in report and "fig3c_glass_beaker" in report
