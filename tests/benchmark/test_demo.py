"""em3d demo: its table, its window, its figures, and end to end on a small window (the default
1024 px window takes ~30 s more; `make demo` runs it) where its files must agree with em3d score."""
from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from em3d_core.cli import main
from em3d_core.metrics import Recon, Truth, score_arrays

from benchmark.demo import COLUMNS, DEMO_ROI, DEMO_SCENE, centred_window, method_table

HAS_MITSUBA = importlib.util.find_spec("mitsuba") is not None


def _methods(**flat):
    return {m: {"flat": dict(f), "seconds": 1.5} for m, f in flat.items()}


def test_table_has_a_column_per_metric_and_dashes_where_none():
    rows = _methods(a={"depth.normalized_error": 0.001, "shape.relief_error_mm": 0.4, "shape.relief_error_rel": 0.06,
                       "shape.normal_error_median_deg": 2.6, "depth.completeness": 1.0},
                    b={"depth.normalized_error": 0.06, "shape.relief_error_mm": float("nan"),
                       "depth.completeness": 0.4})
    head, a, b = method_table(rows).splitlines()
    assert head.split()[:7] == ["method", "dz/z", "%", "relief", "mm", "relief", "rel"]
    assert head.split()[-2:] == ["time", "s"]
    assert a.split() == ["a", "0.100", "0.40", "0.060", "2.6", "-", "-", "100.0", "1.50"]
    assert b.split() == ["b", "6.000", "-", "-", "-", "-", "-", "40.0", "1.50"]      # NaN and absent: -
    assert len(head.split("  ")) >= len(COLUMNS) + 2


def test_centred_window_keeps_the_centre_inside_the_sensor():
    cx, cy = DEMO_ROI[0] + DEMO_ROI[2] / 2, DEMO_ROI[1] + DEMO_ROI[3] / 2
    for size in (2, 128, 256, 1024):
        x, y, w, h = centred_window(DEMO_ROI, size, (2448, 2048))
        assert (w, h) == (size, size) and x % 2 == 0 and y % 2 == 0
        assert abs(x + w / 2 - cx) <= 1 and abs(y + h / 2 - cy) <= 1
    assert centred_window((2300, 0, 100, 100), 256, (2448, 2048)) == (2192, 0, 256, 256)   # moved in
    assert centred_window(DEMO_ROI, 2048, (2448, 2048)) == (400, 0, 2048, 2048)   # 598 + 2048 > 2448
    for bad in (0, 7, 2050):
        with pytest.raises(ValueError, match="even number of pixels"):
            centred_window(DEMO_ROI, bad, (2448, 2048))


def test_normals_figure_and_normal_colours(tmp_path):
    from benchmark.figures import normal_rgb, normals_figure

    rgb = normal_rgb(np.array([[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [np.nan, np.nan, np.nan]]]))
    np.testing.assert_allclose(rgb[0], [[0.5, 0.5, 0.0], [1.0, 0.5, 0.5], [1.0, 1.0, 1.0]])
    h, w = 32, 40
    n_true = np.zeros((h, w, 3))
    n_true[..., 2] = -1.0
    tilt = np.radians(10.0)                       # the recon tilted by 10 deg everywhere
    n = np.zeros((h, w, 3))
    n[..., 0], n[..., 2] = np.sin(tilt), -np.cos(tilt)
    truth = Truth(z=np.full((h, w), 0.6), normals=n_true, object_id=np.zeros((h, w), int),
                  mask=np.ones((h, w), bool), objects=[{"id": 0, "name": "p", "score": True}])
    recon = Recon(z=np.full((h, w), 0.6), normals=n)
    m = score_arrays(recon, truth)
    assert m["normals"]["median_deg"] == pytest.approx(10.0, abs=1e-6)
    normals_figure(tmp_path / "normals.png", truth, recon, m)
    with Image.open(tmp_path / "normals.png") as im:
        assert im.format == "PNG" and im.size[0] > 2 * im.size[1]


def test_demo_refuses_bad_input_with_one_line(tmp_path):
    res = CliRunner().invoke(main, ["demo", "--scene", "nope", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "no scene scenes/nope.toml" in res.output
    res = CliRunner().invoke(main, ["demo", "--window", "7", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--window" in res.output and "even number" in res.output
    assert not (tmp_path / "o").exists()               # nothing made before the input is checked


@pytest.mark.skipif(not HAS_MITSUBA, reason="the demo simulates: needs em3d[sim]")
def test_demo_end_to_end_on_a_small_window(tmp_path, psf_stack):
    """``--window 256 --spp 4``: every output is there; metrics.json is em3d score of reconstruction/,
    value for value, and the summary's improved method; the PLY holds the depth map's points; the
    fused reconstruction beats each cue alone (the demo's point). The simulation goes to the
    benchmark's cache, like the quick suite's (``psf_stack``: the session's PSF stack, built once)."""
    out = tmp_path / "demo"
    res = CliRunner().invoke(main, ["demo", "--out", str(out), "--window", "256", "--spp", "4"])
    assert res.exit_code == 0, res.output
    summary = json.loads((out / "summary.json").read_text())
    row = summary["runs"][0]
    assert row["scene"] == DEMO_SCENE and row["roi"] == list(centred_window(DEMO_ROI, 256, (2448, 2048)))
    fig_dir = out / "scenes" / DEMO_SCENE
    for f in ("depth.png", "methods.png", "ns.png", "normals.png", "pointcloud.png"):
        assert f in row["figures"] and str(fig_dir / f) in res.output
        with Image.open(fig_dir / f) as im:
            im.verify()
    for f in ("depth.exr", "normals.exr", "result.json", "pointcloud.ply"):
        assert (out / "reconstruction" / f).is_file()

    metrics = json.loads((out / "metrics.json").read_text())
    scored = CliRunner().invoke(main, ["score", str(out / "reconstruction"), "--truth", row["sim_dir"],
                                       "--out", str(tmp_path / "score"), "--json"])
    assert scored.exit_code == 0, scored.output
    assert json.loads((tmp_path / "score" / "metrics.json").read_text()) == metrics
    flat = row["methods"]["em3d_improved"]["flat"]
    for key in ("normalized_error", "rmse_mm", "completeness"):
        assert metrics["depth"][key] == pytest.approx(flat[f"depth.{key}"], rel=1e-5)
    assert metrics["normals"]["median_deg"] == pytest.approx(flat["normals.median_deg"], rel=1e-5)

    from em3d_core.io import read_exr
    z = read_exr(out / "reconstruction" / "depth.exr")["Z"]
    ply = (out / "reconstruction" / "pointcloud.ply").read_bytes()
    header, body = ply.split(b"end_header\n", 1)
    n = int(header.split(b"element vertex ")[1].split()[0])
    assert n == int((np.isfinite(z) & (z > 0)).sum()) and len(body) == n * 6 * 4
    np.testing.assert_array_equal(np.sort(np.frombuffer(body, "<f4").reshape(n, 6)[:, 2]), np.sort(z[z > 0]))

    err = {m: v["flat"]["depth.normalized_error"] for m, v in row["methods"].items()}
    assert all(err["em3d_improved"] < err[m] / 3 for m in ("dh_raw", "dh_completed", "sfp_only")), err
    for m in row["methods"]:
        assert m in res.output
    again = CliRunner().invoke(main, ["demo", "--out", str(out), "--window", "256", "--spp", "4"])
    assert again.exit_code == 2 and "--force" in again.output

