"""The camera file's PSF stack ([calibration].psf_stack): found beside the camera file, checked against
the sensor and the calibration, and the preset's shipped stack is the simulator's."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from em3d_core.camera import load_camera, preset_camera, save_camera
from em3d_core.errors import InputError
from em3d_core.psf_stack import PSFStack, camera_psf_stack


def _stack(z0: float = 0.45, z1: float = 2.0, pitch: float = 3.45e-6) -> PSFStack:
    z = 1 / np.linspace(1 / z0, 1 / z1, 5)
    psf = np.ones((5, 9, 9)) / 81
    return PSFStack(depths_m=z, psf=psf, pixel_pitch_m=pitch, wavelengths_m=np.array([8e-7]))


def _camera_with(tmp_path, name: str):
    cam = preset_camera("em3d-prototype")
    cam = dataclasses.replace(cam, calibration=dataclasses.replace(cam.calibration, psf_stack=name))
    save_camera(cam, tmp_path / "camera.toml")
    return tmp_path / "camera.toml"


def test_relative_stack_is_found_beside_the_camera_file(tmp_path):
    _stack().save(tmp_path / "my_stack.npz")
    cam = load_camera(_camera_with(tmp_path, "my_stack.npz"))
    assert cam.calibration.psf_stack == str((tmp_path / "my_stack.npz").resolve())
    stack = camera_psf_stack(cam)
    np.testing.assert_allclose(stack.depths_m, _stack().depths_m)


def test_missing_stack_names_the_field(tmp_path):
    cam = load_camera(_camera_with(tmp_path, "nowhere.npz"))
    with pytest.raises(InputError) as exc:
        camera_psf_stack(cam)
    assert exc.value.field == "calibration.psf_stack" and "nowhere.npz" in str(exc.value)


@pytest.mark.parametrize("stack, match", [(_stack(pitch=5e-6), "pixels"), (_stack(0.6, 2.0), "spans")])
def test_mismatched_stack_is_refused(tmp_path, stack, match):
    stack.save(tmp_path / "s.npz")
    with pytest.raises(InputError, match=match):
        camera_psf_stack(load_camera(_camera_with(tmp_path, "s.npz")))


def test_not_a_stack_is_refused(tmp_path):
    (tmp_path / "s.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a PSF stack"):
        camera_psf_stack(load_camera(_camera_with(tmp_path, "s.npz")))


def test_camera_without_a_stack_has_none():
    cam = preset_camera("em3d-prototype")
    assert camera_psf_stack(dataclasses.replace(cam, calibration=dataclasses.replace(cam.calibration, psf_stack=""))) is None


def test_preset_ships_the_simulators_stack(psf_stack):
    """The preset's shipped stack (float32) is the one the simulator builds from the preset's optics."""
    shipped = camera_psf_stack(preset_camera("em3d-prototype"))
    np.testing.assert_allclose(shipped.depths_m, psf_stack.depths_m, rtol=1e-12)
    np.testing.assert_allclose(shipped.psf, psf_stack.psf, atol=1e-7 * psf_stack.psf.max(), rtol=1e-5)
    assert shipped.pixel_pitch_m == psf_stack.pixel_pitch_m
