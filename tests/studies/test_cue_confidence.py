"""The depth-error-against-confidence study: window truth on analytic surfaces, the tables, the CLI."""
import numpy as np
import pytest

from studies.cue_confidence import (bias_by_depth, confidence_table, main, suggest_threshold, threshold_curve,
                                      window_truth)
from em3d_core.depth_cue import DepthCue
from em3d_core.metrics import Truth


def _cue(shape=(256, 256), win=96, stride=48) -> DepthCue:
    sv = np.arange(0, shape[0] - win + 1, stride)
    su = np.arange(0, shape[1] - win + 1, stride)
    g = np.zeros((sv.size, su.size))
    c = (win - 1) / 2 + 0.5
    return DepthCue(depth_m=g, raw_depth_m=g, confidence=g, texture_snr=g, angle_rad=g, separation_px=g,
                    centres_v=sv + c, centres_u=su + c, window_px=win, stride_px=stride, threshold=0.35, pooled=False)


def _truth(z, object_id=None) -> Truth:
    oid = np.zeros(z.shape, int) if object_id is None else object_id
    return Truth(z=z, normals=np.zeros(z.shape + (3,)), object_id=oid, mask=np.isfinite(z) & (oid >= 0), objects=[])


def test_window_truth_of_a_plane_is_its_depth_at_the_window_centre():
    """A plane's 1/z is affine in the pixel coordinates; the symmetric, normalized weights of a window
    average it to its value at the window's centre."""
    cue = _cue()
    v, u = np.mgrid[0:256, 0:256].astype(float)
    inv = 1 / 0.8 + 2e-4 * (u - 128) - 1e-4 * (v - 128)          # a plane tilted ~20 deg at 0.8 m
    zw, clean = window_truth(_truth(1 / inv), cue, max_depth_spread=0.02)
    cv, cu = np.meshgrid(cue.centres_v, cue.centres_u, indexing="ij")
    expect = 1 / (1 / 0.8 + 2e-4 * (cu - 128) - 1e-4 * (cv - 128))
    np.testing.assert_allclose(zw, expect, rtol=1e-9)
    assert clean.all()


def test_window_truth_rejects_steps_edges_and_two_objects():
    cue = _cue()
    z = np.full((256, 256), 0.8)
    z[:, 150:] = 1.0                     # a 20 cm step inside the windows over columns ~100-200
    zw, clean = window_truth(_truth(z), cue, max_depth_spread=0.01)
    cu = cue.centres_u
    left = (cu + 48 <= 150)              # windows wholly left of the step
    across = np.abs(cu - 150) < 20       # the step near the middle of the window
    assert clean[:, left].all() and not clean[:, across].any()
    np.testing.assert_allclose(zw[:, left], 0.8)
    assert np.all((zw[:, across] > 0.82) & (zw[:, across] < 0.98))
    # the same depth but two objects: not one surface
    oid = np.zeros((256, 256), int)
    oid[:, 150:] = 1
    _, clean2 = window_truth(_truth(np.full((256, 256), 0.8), oid), cue, max_depth_spread=0.01)
    assert clean2[:, left].all() and not clean2[:, across].any()
    # a window touching the background is not whole
    z3 = np.full((256, 256), 0.8)
    z3[:20] = np.inf
    zw3, clean3 = window_truth(_truth(z3), cue, max_depth_spread=0.01)
    assert not clean3[0].any() and np.isnan(zw3[0]).all() and clean3[1:].all()


def test_tables_and_the_suggested_threshold():
    rng = np.random.default_rng(0)
    conf = rng.uniform(0, 1, 4000)
    err = np.where(conf < 0.3, rng.normal(0, 0.2, conf.size), rng.normal(0, 0.003, conf.size))
    err[:50] = np.nan                                        # no depth at all: an outlier
    conf[:50] = 0.05
    rows = confidence_table(err, conf, outlier_rel=0.02)
    assert sum(r["windows"] for r in rows) == conf.size
    low = [r for r in rows if r["hi"] <= 0.3]
    high = [r for r in rows if r["lo"] >= 0.3]
    assert all(r["outlier_share"] > 0.8 for r in low) and all(r["outlier_share"] < 0.01 for r in high)
    curve = threshold_curve(err, conf, np.round(np.arange(0, 0.91, 0.05), 2), outlier_rel=0.02)
    assert curve[0]["kept_share"] == 1.0
    assert all(a["kept_share"] >= b["kept_share"] for a, b in zip(curve, curve[1:]))
    assert suggest_threshold(curve, 0.05) == pytest.approx(0.3)
    # depth bins recover a known bias per bin
    z = rng.uniform(0.5, 1.3, 3000)
    e = np.where(z < 0.85, 0.004, -0.002) + rng.normal(0, 1e-4, z.size)
    b = {(r["lo_m"], r["hi_m"]): r for r in bias_by_depth(e, z)}
    assert b[(0.55, 0.65)]["median_error"] == pytest.approx(0.004, abs=1e-4)
    assert b[(0.95, 1.1)]["median_error"] == pytest.approx(-0.002, abs=1e-4)
    assert b[(1.5, 1.7)]["windows"] == 0


def test_cli_unknown_run_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["--suite", "quick", "--runs", "no_such_run", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_run" in err[0]
    assert not out.exists()
