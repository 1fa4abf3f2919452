"""`em3d psf`: the files it writes, their contents, and bad input."""
from __future__ import annotations

import json

import numpy as np
from click.testing import CliRunner

from em3d_core.camera import load_camera, preset_camera, save_camera
from em3d_core.cli import main
from em3d_core.psf_stack import PSFStack


def test_psf_command_writes_stack_camera_report_figures(tmp_path, psf_stack):
    out = tmp_path / "psf"
    res = CliRunner().invoke(main, ["psf", "--preset", "em3d-prototype", "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    for name in ("psf_stack.npz", "camera.toml", "psf_report.json", "doe_phase.png", "psf_depths.png",
                 "calibration.png"):
        assert (out / name).is_file(), name
    st = PSFStack.load(out / "psf_stack.npz")
    np.testing.assert_array_equal(st.psf, psf_stack.psf)          # the cached stack, unchanged
    np.testing.assert_allclose(st.psf.sum(axis=(1, 2)), 1.0)
    cam = load_camera(out / "camera.toml")
    assert cam.calibration.psf_stack == str((out / "psf_stack.npz").resolve())   # named, beside it
    assert cam.calibration is not None
    rep = json.loads((out / "psf_report.json").read_text())
    assert rep["cache_hit"] and rep["cache_key"] == psf_stack.key
    span = rep["rotation_span_deg"][rep["calibration"]["estimator"]]
    assert 135 <= abs(span) < 180
    assert len(rep["per_depth"]) == len(cam.calibration.depths_m)
    assert rep["doe"]["quantized_gains"]["main_energy_gain"] > 0
    assert rep["calibration"]["residual_rms_deg"] == np.degrees(cam.calibration.residual_rms_rad)
    # the written calibration is the shipped preset's (same optics, same code)
    shipped = preset_camera("em3d-prototype").calibration
    np.testing.assert_allclose(cam.calibration.angles_rad, shipped.angles_rad, atol=1e-6)
    # existing outputs are kept without --force
    again = CliRunner().invoke(main, ["psf", "--preset", "em3d-prototype", "--out", str(out), "--no-progress"])
    assert again.exit_code == 2 and "--force" in again.output


def test_psf_command_rejects_bad_input(tmp_path):
    r = CliRunner().invoke(main, ["psf", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--preset" in r.output
    r = CliRunner().invoke(main, ["psf", "--camera", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "missing.toml" in r.output
    bad = tmp_path / "bad.toml"
    cam = preset_camera("em3d-prototype")
    save_camera(cam, bad)
    bad.write_text(bad.read_text().replace("focus_distance_m = 0.78", "focus_distance_m = -1.0"))
    r = CliRunner().invoke(main, ["psf", "--camera", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "focus_distance_m" in r.output
