"""Suite statistics (median, 90th percentile of the headline metrics per method) and their gates."""
from __future__ import annotations

import math

import numpy as np
import pytest

from benchmark.gates import evaluate, load_gates
from benchmark.groups import suite_statistics
from benchmark.runner import gate_values


def test_percentiles_are_observed_values_and_a_missing_value_counts_as_failure():
    runs = [{"m": {"depth.normalized_error": e, "shape.beats_flat": b}} for e, b in
            [(0.01, 1.0), (0.02, 1.0), (0.03, 0.0), (0.04, 1.0), (float("nan"), 0.0)]]
    st = suite_statistics(runs, metrics=("depth.normalized_error",))["m"]
    assert st["median.depth.normalized_error"] == 0.03          # the 3rd of 5 (NaN sorted last, as inf)
    assert st["p90.depth.normalized_error"] == math.inf          # the run without a depth is the worst
    assert st["share_beats_flat"] == pytest.approx(0.6) and st["n_runs"] == 5
    ten = [{"m": {"x": float(v)}} for v in range(1, 11)]
    st = suite_statistics(ten, metrics=("x",))["m"]
    assert st["median.x"] == 5.0 and st["p90.x"] == 9.0 and np.isnan(st["share_beats_flat"])


def test_suite_gates_read_the_statistics(tmp_path):
    gates = tmp_path / "gates.toml"
    gates.write_text('[s.suite."all".em3d_improved]\n"median.depth.normalized_error" = { max = 0.025 }\n'
                     '"p90.depth.normalized_error" = { max = 0.05 }\n')
    rows = [{"name": f"r{i}", "methods": {"em3d_improved": {"flat": {"depth.normalized_error": e}}}}
            for i, e in enumerate([0.01, 0.02, 0.03, 0.06])]
    from benchmark.runner import suite_summary

    verdicts = evaluate(load_gates("s", path=gates), gate_values(rows, {}, suite_summary(rows)))
    assert [v.passed for v in verdicts] == [True, False]       # median 0.02; p90 0.06 > 0.05
    assert verdicts[1].gate.where == "suite/all" and verdicts[1].value == 0.06


def test_the_suite_rule_needs_every_headline_statistic_no_worse():
    from benchmark.gates import GATED_SUITE_METHODS, suite_rule
    from benchmark.groups import HEADLINE_METRICS

    base = {m: {f"{q}.{k}": 1.0 for k in HEADLINE_METRICS for q in ("median", "p90")}
            for m in GATED_SUITE_METHODS}
    same = {m: dict(v) for m, v in base.items()}
    assert suite_rule(base, same)[0] is False                    # nothing better: no reason to move gates
    better = {m: dict(v) for m, v in base.items()}
    better["em3d_improved"]["median.depth.normalized_error"] = 0.5
    allowed, lines = suite_rule(base, better)
    assert allowed and len(lines) == len(GATED_SUITE_METHODS) * 2 * len(HEADLINE_METRICS)
    mixed = {m: dict(v) for m, v in better.items()}
    mixed["em3d_paper"]["p90.shape.relief_error_mm"] = 1.02      # one statistic worse: not allowed
    assert suite_rule(base, mixed)[0] is False
    mixed["em3d_paper"]["p90.shape.relief_error_mm"] = 1.005     # within the 1 % tolerance: unchanged
    assert suite_rule(base, mixed)[0] is True
    tiny = {m: dict(v) for m, v in base.items()}
    tiny["em3d_improved"]["median.depth.normalized_error"] = 0.995   # better only within the tolerance
    assert suite_rule(base, tiny)[0] is False
    missing = {m: dict(v) for m, v in better.items()}
    missing["em3d_improved"]["p90.shape.normal_error_median_deg"] = float("nan")
    assert suite_rule(base, missing)[0] is False
