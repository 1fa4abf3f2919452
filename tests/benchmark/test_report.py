"""Gates, group metrics, summary and report on synthetic runs (no simulator, no reconstruction)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from em3d_core.metrics import Recon, Truth, flat_metrics, score_arrays

from benchmark.gates import Gate, evaluate, load_gates
from benchmark.groups import distinct, repeatability
from benchmark.runner import BenchOptions, run_suite
from benchmark.suites import Group, Run, Suite


def test_repeatability_and_distinct_by_hand():
    runs = [[{"name": "box", "n_s": v, "ior": 1.484, "score": True}] for v in (1.480, 1.488, 1.485)]
    r = repeatability(runs)
    assert r["n_s_spread"] == pytest.approx(0.008) and r["n_s_error_max"] == pytest.approx(0.004)
    runs[1][0]["n_s"] = float("nan")
    assert np.isnan(repeatability(runs)["n_s_spread"]), "a missing n_s must not pass a spread gate"

    objs = [[{"material": "iron", "ior": 2.92, "n_s": 2.5, "score": True, "material_verdict": "correct"},
             {"material": "plastic", "ior": 1.484, "n_s": 1.49, "score": True, "material_verdict": "correct"},
             {"material": "ceramic", "ior": 1.76, "n_s": 1.70, "score": True, "material_verdict": "wrong"},
             {"material": "wood", "ior": 1.56, "n_s": 9.0, "score": False}]]
    d = distinct(objs)
    assert d["separation_min"] == pytest.approx(0.21) and d["order_correct"] == 1.0
    assert d["material_accuracy"] == pytest.approx(2 / 3) and "wood" not in d["n_s_by_material"]
    objs[0][2]["n_s"] = 1.45                  # ceramic below plastic: wrong order
    assert distinct(objs)["order_correct"] == 0.0
    for o in objs[0][:3]:
        o["n_s"] = 1.2                        # all at the search bound: a tie is no order
    assert distinct(objs)["order_correct"] == 0.0 and distinct(objs)["separation_min"] == 0.0


def test_gates_load_and_evaluate(tmp_path):
    f = tmp_path / "gates.toml"
    f.write_text('version = 1\n[q.runs.a.m]\n"depth.normalized_error" = { max = 0.01 }\n'
                 '"azimuth.accuracy" = { min = 0.9 }\n[q.groups.g.m]\nn_s_spread = { max = 0.01 }\n')
    gates = load_gates("q", path=f)
    assert len(gates) == 3 and load_gates("other", path=f) == []
    values = {"runs/a": {"m": {"depth.normalized_error": 0.005, "azimuth.accuracy": float("nan")}},
              "groups/g": {"m": {"n_s_spread": 0.02}}}
    v = {x.gate.metric: x.passed for x in evaluate(gates, values)}
    assert v == {"depth.normalized_error": True, "azimuth.accuracy": False, "n_s_spread": False}
    assert "q:runs/a:m:depth.normalized_error <= 0.01" == gates[0].name
    f.write_text('[q.runs.a.m]\n"x" = { below = 1 }\n')
    with pytest.raises(Exception, match="max = X"):
        load_gates("q", path=f)


def _fake_worker(run: Run, opts: BenchOptions) -> dict:
    """A run whose reconstruction is the truth plus a known relative depth error ``run.x``."""
    from benchmark.figures import run_figures

    shape = (24, 32)
    z = np.full(shape, 0.6)
    n = np.zeros(shape + (3,))
    n[..., 2] = -1.0
    ids = np.zeros(shape, int)
    objs = [{"id": 0, "name": "box", "material": "plastic", "ior": 1.484, "score": True}]
    truth = Truth(z=z, normals=n, object_id=ids, mask=np.ones(shape, bool), objects=objs)
    labels = np.zeros(shape, int)
    recons = {m: Recon(z=z * (1 + run.x * k), normals=n, labels=labels,
                       segments=[{"label": 0, "n_s": 1.484 + run.x, "material": "plastic", "pixels": 768}])
              for m, k in (("dh_raw", 3.0), ("em3d_improved", 1.0))}
    metrics = {m: score_arrays(r, truth) for m, r in recons.items()}
    figs = run_figures(opts.out_dir / "scenes" / run.name, run.name, truth, recons, metrics) if opts.figures else []
    return {"name": run.name, "scene": run.scene, "variable": run.variable, "x": run.x, "changes": {},
            "cached": False, "figures": figs,
            "methods": {m: {"metrics": mt, "flat": flat_metrics(mt), "seconds": 0.1, "info": {"dcd": 3}}
                        for m, mt in metrics.items()}}


def test_run_suite_writes_summary_report_figures_and_gates(tmp_path):
    runs = tuple(Run(name=f"plane-d-{i}", scene="distance_plane", variable="d", x=x)
                 for i, x in enumerate((0.001, 0.003)))
    suite = Suite(name="t", description="synthetic", runs=runs,
                  groups=(Group(name="g", kind="repeatability", runs=tuple(r.name for r in runs)),))
    gates = tmp_path / "gates.toml"
    gates.write_text('[t.runs."plane-d-0".em3d_improved]\n"depth.normalized_error" = { max = 0.002 }\n'
                     '[t.runs."plane-d-1".em3d_improved]\n"depth.normalized_error" = { max = 0.002 }\n'
                     '[t.groups.g.em3d_improved]\nn_s_spread = { max = 0.01 }\n')
    out = tmp_path / "out"
    s = run_suite(suite, BenchOptions(out_dir=out, gates_file=gates), progress=False, worker=_fake_worker)
    verdicts = {g["where"]: g["passed"] for g in s["gates"]}
    assert verdicts == {"runs/plane-d-0": True, "runs/plane-d-1": False, "groups/g": True}
    assert not s["passed"]
    assert s["groups"]["g"]["methods"]["em3d_improved"]["n_s_spread"] == pytest.approx(0.002)
    saved = json.loads((out / "summary.json").read_text())
    assert saved["runs"][1]["methods"]["em3d_improved"]["flat"]["depth.normalized_error"] == pytest.approx(0.003)
    report = (out / "report.md").read_text()
    assert "plane-d-1" in report and "gates: 2 of 3 passed" in report and "## Failed gates" in report
    # the suite statistics: observed values (the lower of two runs is their median)
    assert s["statistics"]["em3d_improved"]["median.depth.normalized_error"] == pytest.approx(0.001)
    assert s["statistics"]["em3d_improved"]["p90.depth.normalized_error"] == pytest.approx(0.003)
    assert "## Over the suite" in report
    for fig in ("depth.png", "methods.png", "ns.png"):
        assert (out / "scenes" / "plane-d-0" / fig).stat().st_size > 1000
    assert (out / "sweep_distance_plane-d.png").is_file()


def test_proposed_gates_pass_their_measurement_and_catch_a_regression(tmp_path):
    from benchmark.gates import propose_gates
    from benchmark.runner import gate_values

    runs = (Run(name="a", scene="distance_plane", x=0.002),)
    suite = Suite(name="t", description="", runs=runs)
    (tmp_path / "empty.toml").write_text("")          # no gates yet (a missing file is an error)
    s = run_suite(suite, BenchOptions(out_dir=tmp_path / "o", gates_file=tmp_path / "empty.toml", figures=False),
                  progress=False, worker=_fake_worker)
    f = tmp_path / "gates.toml"
    f.write_text(propose_gates(s))
    gates = load_gates("t", path=f)
    assert {g.metric for g in gates} >= {"depth.normalized_error", "objects.box.n_s_error"}
    values = gate_values(s["runs"], s["groups"], s["statistics"])
    assert all(v.passed for v in evaluate(gates, values))
    values["runs/a"]["em3d_improved"]["depth.normalized_error"] *= 2
    assert not all(v.passed for v in evaluate(gates, values))


def test_the_run_table_names_the_methods_that_recovered_no_shape():
    from benchmark.report import run_table

    def row(beats):
        return {"flat": {"depth.normalized_error": 0.001, "shape.relief_error_mm": 1.0, "shape.beats_flat": beats},
                "metrics": {"objects": []}, "seconds": 0.1}
    run = {"methods": {"flat_true_level": row(0.0), "sfp_only": row(0.0), "em3d_improved": row(1.0)}}
    lines = run_table(run)
    assert lines[-1].startswith("No shape recovered") and "SfP only" in lines[-1]
    assert "EM3D (improved)" not in lines[-1] and "oracle" not in lines[-1]
    run["methods"]["sfp_only"] = row(1.0)
    assert not any(line.startswith("No shape") for line in run_table(run))


def test_the_s13_runs_get_a_depth_discontinuity_table_from_their_scores():
    from benchmark.report import discontinuity_table, run_table

    # a block before a wall, its segments the objects (F = 1), the paper method one segment (recall 0)
    shape = (24, 32)
    z = np.where(np.arange(32)[None, :] < 16, 0.6, 0.7) * np.ones((24, 1))
    ids = np.where(np.arange(32)[None, :] < 16, 0, 1) * np.ones((24, 1), int)
    truth = Truth(z=z, normals=np.zeros(shape + (3,)), object_id=ids, mask=np.ones(shape, bool),
                  objects=[{"id": 0, "name": "block"}, {"id": 1, "name": "wall"}])

    def row(labels):
        m = score_arrays(Recon(z=z, labels=labels), truth)
        return {"flat": flat_metrics(m), "metrics": m, "info": {"dcd": 3}, "seconds": 0.1}
    run = {"name": "s13_block", "methods": {"em3d_improved": row(ids + 1), "em3d_paper": row(np.ones(shape, int))}}
    lines = discontinuity_table({"runs": [run, {"name": "tilted_plane", "methods": run["methods"]}]})
    assert len(lines) == 4 and all("s13_block" in line for line in lines[2:])     # S13 runs only
    improved = next(line for line in lines if "improved" in line)
    paper = next(line for line in lines if "improved" not in line and "s13_block" in line)
    assert "| 48 | 48 | 100.0 | 100.0 | 100.0 |" in improved
    assert "| 48 | 0 | 100.0 | 0.0 | 0.0 |" in paper
    assert "100 / 100 / 100" in next(line for line in run_table(run) if line.startswith("| EM3D (improved)"))
    assert discontinuity_table({"runs": [{"name": "tilted_plane", "methods": {}}]}) == []
