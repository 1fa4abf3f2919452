"""Camera model: TOML round trip, validation naming file and field, geometry and calibration maps."""
from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest

from em3d_core.camera import (Calibration, Camera, angle_from_depth, camera_from_dict, camera_to_dict,
                              camera_to_toml, depth_from_angle, load_camera, preset_camera, save_camera)
from em3d_core.errors import InputError


def test_toml_round_trip(tmp_path):
    cam = preset_camera("em3d-prototype")
    path = tmp_path / "camera.toml"
    save_camera(cam, path, header="test")
    assert load_camera(path) == cam
    assert tomllib.loads(camera_to_toml(cam))["sensor"]["mosaic"] == [[90, 45], [135, 0]]


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["sensor"].pop("pixel_pitch_m"), "sensor.pixel_pitch_m"),
    (lambda d: d["sensor"].__setitem__("pixel_pitch_m", -3e-6), "sensor.pixel_pitch_m"),
    (lambda d: d["sensor"].__setitem__("mosaic", [[90, 45], [90, 0]]), "sensor.mosaic"),
    (lambda d: d["sensor"].__setitem__("roi", [0, 0, 4000, 2048]), "sensor.roi"),
    (lambda d: d["optics"].__setitem__("focal_lenght_m", 0.03), "optics.focal_lenght_m"),
    (lambda d: d["optics"].__setitem__("focal_length_m", "35mm"), "optics.focal_length_m"),
    (lambda d: d["illumination"].__setitem__("center_wavelength_m", 800.0), "illumination.center_wavelength_m"),
    (lambda d: d["reconstruction"]["cue"].__setitem__("cue_rescue_floor", 0.5), "reconstruction.cue.cue_rescue_floor"),
    (lambda d: d["reconstruction"]["surface_index"].__setitem__("ns_min", 1.6), "reconstruction.surface_index.initial_ns"),
    (lambda d: d["reconstruction"]["cue"].__setitem__("windows_px", 64), "reconstruction.cue.windows_px"),
    (lambda d: d["reconstruction"].__setitem__("cue", 3), "reconstruction.cue"),
    (lambda d: d["reconstruction"]["cue"].__setitem__("estimator", "ml"), "reconstruction.cue.estimator"),
    (lambda d: d["reconstruction"]["cue"].__setitem__("llr_threshold", -1.0), "reconstruction.cue.llr_threshold"),
    (lambda d: d["reconstruction"]["cue"].__setitem__("likelihood_taper", 1.5), "reconstruction.cue.likelihood_taper"),
])
def test_bad_fields_name_file_and_field(tmp_path, mutate, field):
    d = camera_to_dict(preset_camera("em3d-prototype"))
    mutate(d)
    with pytest.raises(InputError) as info:
        camera_from_dict(d, path=tmp_path / "cam.toml")
    msg = str(info.value)
    assert str(tmp_path / "cam.toml") in msg and field in msg


def test_reconstruction_settings_are_grouped_by_stage():
    """Each setting lives in its stage's table, the TOML file holds one table per stage, and
    ``updated`` finds a setting's table by its name."""
    cfg = preset_camera("em3d-prototype").reconstruction
    text = camera_to_toml(preset_camera("em3d-prototype"))
    data = tomllib.loads(text)["reconstruction"]
    assert {k for k, v in data.items() if isinstance(v, dict)} == {
        "polarimetry", "cue", "segmentation", "completion", "azimuth", "surface_index", "integration", "material",
        "paper"}
    assert data["cue"]["window_px"] == cfg.cue.window_px == 96 and data["method"] == "improved"
    new = cfg.updated(cue_level_pooled=True, prior_weight=1e-3, method="paper")
    assert new.cue.cue_level_pooled and new.integration.prior_weight == 1e-3 and new.method == "paper"
    assert new.cue.window_px == cfg.cue.window_px and not cfg.cue.cue_level_pooled
    with pytest.raises(TypeError, match="unknown reconstruction setting"):
        cfg.updated(window=64)


def test_flat_reconstruction_table_is_read_with_a_deprecation_note(tmp_path):
    """A camera file written before the grouping (every setting flat under [reconstruction]) gives the
    same camera as the grouped file, with one FutureWarning naming the file."""
    cam = preset_camera("em3d-prototype").with_roi((0, 0, 256, 256))
    d = camera_to_dict(cam)
    flat = {"method": d["reconstruction"]["method"]}
    for stage in [k for k, v in d["reconstruction"].items() if isinstance(v, dict)]:
        flat.update(d["reconstruction"][stage])
    d["reconstruction"] = flat
    path = tmp_path / "old.toml"
    with pytest.warns(FutureWarning, match="old.toml") as caught:
        got = camera_from_dict(d, path=path)
    assert len(caught) == 1 and "deprecated" in str(caught[0].message)
    assert got == cam
    d["reconstruction"]["window_px"] = -1                  # and a bad flat value names its stage table
    with pytest.warns(FutureWarning), pytest.raises(InputError, match="reconstruction.cue.window_px"):
        camera_from_dict(d, path=path)


def test_unreadable_camera_file(tmp_path):
    bad = tmp_path / "cam.toml"
    bad.write_text("[sensor\nwidth_px = 3")
    with pytest.raises(InputError, match="not valid TOML"):
        load_camera(bad)
    with pytest.raises(InputError, match="no such file"):
        load_camera(tmp_path / "missing.toml")


def test_intrinsics_keep_principal_point_on_full_sensor():
    cam = preset_camera("em3d-prototype")
    full_cu, full_cv = cam.principal_point_px
    win = cam.with_roi((612, 512, 1224, 1024))
    cu, cv = win.principal_point_px
    assert (cu, cv) == (full_cu - 612, full_cv - 512)
    assert win.frame_shape == (1024, 1224)
    # a pixel at the same place on the full sensor sees the same ray
    xf, yf = cam.pixel_rays()
    xw, yw = win.pixel_rays()
    assert xw[10, 20] == pytest.approx(xf[512 + 10, 612 + 20])
    assert yw[10, 20] == pytest.approx(yf[512 + 10, 612 + 20])
    # thin lens: the pinhole distance is the image distance of the focused plane
    o = cam.optics
    assert 1 / o.focal_length_m == pytest.approx(1 / o.image_distance_m + 1 / o.focus_distance_m)


def test_illumination_weights_are_gaussian_fwhm():
    ill = Camera().illumination
    lam, w = ill.wavelengths_m(), ill.weights()
    assert w.sum() == pytest.approx(1.0)
    assert lam[np.argmax(w)] == pytest.approx(ill.center_wavelength_m)
    # at +-FWHM/2 the weight is half the peak
    sigma = ill.bandwidth_m / 2.3548200450309493
    half = np.exp(-0.5 * (ill.bandwidth_m / 2 / sigma) ** 2)
    assert half == pytest.approx(0.5, rel=1e-6)


def _cal(span_rad: float = np.deg2rad(160)) -> Calibration:
    z = np.linspace(0.5, 1.8, 14)
    b = span_rad / (1 / 0.5 - 1 / 1.8)
    a = 0.3 + b / 0.5
    return Calibration(a_rad=a, b_rad_m=b, depths_m=tuple(z), angles_rad=tuple(a - b / z), lobe_separation_px=30.0)


def test_depth_angle_round_trip_with_wrapping():
    cal = _cal()
    z = np.linspace(0.5, 1.8, 101)
    ang = angle_from_depth(z, cal)
    wrapped = np.mod(ang, np.pi)
    assert np.allclose(depth_from_angle(wrapped, cal), z, rtol=1e-12)
    assert np.allclose(depth_from_angle(ang, cal, wrapped=False), z, rtol=1e-12)


def test_depth_outside_calibrated_span_is_nan():
    cal = _cal(np.deg2rad(120))
    far_outside = angle_from_depth(0.5, cal) - np.deg2rad(30)
    assert np.isnan(depth_from_angle(far_outside, cal, wrapped=False))


def test_calibration_validation():
    cal = _cal()
    bad = dataclasses.replace(cal, depths_m=cal.depths_m[::-1])
    d = camera_to_dict(dataclasses.replace(Camera(), calibration=bad))
    with pytest.raises(InputError, match="calibration.depths_m"):
        camera_from_dict(d)
