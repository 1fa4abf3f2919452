"""`em3d psf import`: point-source frames made from the simulator's own PSF stack through its sensor model
(a polarized pinhole off the optical axis at sub-pixel positions, shot and read noise, black level, 12-bit
ADC) are imported back, against the true kernels and the preset's rotation table."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy import ndimage

from em3d_core.camera import preset_camera, save_camera
from em3d_core.cli import main
from em3d_core.io import write_raw_png
from em3d_core.psf_stack import PSFStack
from em3d_sim.sensor import auto_exposure, expose

FRAME = (200, 220)
#: 8 distances off the stack's grid, across the design range 0.5-1.8 m
DEPTHS = (0.52, 0.57, 0.66, 0.74, 0.86, 1.02, 1.3, 1.75)


def _camera(tmp_path: Path) -> Path:
    """The preset camera with a black level, so that the noise of the background is not clipped at 0."""
    cam = preset_camera("em3d-prototype")
    cam = dataclasses.replace(cam, sensor=dataclasses.replace(cam.sensor, dark_offset_counts=40.0))
    save_camera(cam, tmp_path / "camera.toml")
    return tmp_path / "camera.toml"


def point_source_frame(stack: PSFStack, z: float, centre: tuple[float, float], rng: np.random.Generator, *,
                       dolp: float = 0.4, aolp: float = 0.5) -> np.ndarray:
    """Raw mosaic frame (uint16) of a pinhole at depth ``z`` imaged at ``centre`` (v, u) of the frame: the
    stack's kernel moved there by a cubic-spline shift, partially linearly polarized (``dolp``, ``aolp``)
    on a faint unpolarized background, exposed to 70 % of the full well at the peak."""
    cam = preset_camera("em3d-prototype")
    sensor = dataclasses.replace(cam.sensor, dark_offset_counts=40.0)
    k = stack.kernel_at(z)
    half = k.shape[0] // 2
    iv, iu = int(centre[0]), int(centre[1])
    img = np.zeros(FRAME)
    img[iv - half:iv + half + 1, iu - half:iu + half + 1] = k
    img = np.clip(ndimage.shift(img, (centre[0] - iv, centre[1] - iu), order=3, mode="constant"), 0.0, None)
    s0 = img + 5e-4 * img.max()
    stokes = np.stack([s0, dolp * np.cos(2 * aolp) * img, dolp * np.sin(2 * aolp) * img])
    return expose(stokes, sensor, exposure=auto_exposure(stokes, sensor, percentile=100, fill=0.7), rng=rng)


def write_frames(folder: Path, stack: PSFStack, depths, *, seed: int = 7, names=None) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i, z in enumerate(depths):
        p = folder / (names[i] if names else f"z_{z:.4f}m.png")
        write_raw_png(p, point_source_frame(stack, z, (97.3 + 0.37 * i, 112.6 - 0.21 * i), rng))
        paths.append(p)
    return paths


def corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normalized correlation of kernels (..., H, W)."""
    a = a - a.mean(axis=(-2, -1), keepdims=True)
    b = b - b.mean(axis=(-2, -1), keepdims=True)
    return (a * b).sum(axis=(-2, -1)) / np.sqrt((a * a).sum(axis=(-2, -1)) * (b * b).sum(axis=(-2, -1)))


def run(*args: str):
    return CliRunner().invoke(main, ["psf", "import", *map(str, args)])


def test_import_round_trip_against_the_simulated_stack(tmp_path, psf_stack):
    frames = tmp_path / "frames"
    write_frames(frames, psf_stack, DEPTHS)
    cam = _camera(tmp_path)
    out = tmp_path / "out"
    res = run(frames, "--camera", cam, "--out", out, "--n-depths", 32)
    assert res.exit_code == 0, res.output
    assert "measure more densely" in res.stderr            # 8 frames: up to 26 deg between neighbours
    st = PSFStack.load(out / "psf_stack.npz")
    assert st.psf.shape == (32, 129, 129) and st.pixel_pitch_m == psf_stack.pixel_pitch_m
    np.testing.assert_allclose(st.wavelengths_m, psf_stack.wavelengths_m)
    np.testing.assert_allclose(st.psf.sum(axis=(1, 2)), 1.0)
    assert st.depths_m[0] == DEPTHS[0] and st.depths_m[-1] == DEPTHS[-1]
    np.testing.assert_allclose(np.diff(1 / st.depths_m), np.diff(1 / st.depths_m)[0])
    # each grid kernel is the 1/z blend of the true kernels at its measured neighbours
    truth = PSFStack(depths_m=np.array(DEPTHS), psf=psf_stack.kernels_at(np.array(DEPTHS)),
                     pixel_pitch_m=psf_stack.pixel_pitch_m, wavelengths_m=psf_stack.wavelengths_m)
    assert corr(st.psf, truth.kernels_at(st.depths_m)).min() > 0.99
    rep = json.loads((out / "psf_import.json").read_text())
    rows = rep["per_frame"]
    assert [r["depth_m"] for r in rows] == list(DEPTHS)
    for i, r in enumerate(rows):       # the pinhole's image positions (the noise moves the centroid by ~0.05 px RMS)
        assert abs(r["centre_v_px"] - (97.3 + 0.37 * i)) < 0.15 and abs(r["centre_u_px"] - (112.6 - 0.21 * i)) < 0.15
        assert r["background_counts"] > 40 and r["peak_snr"] > 100
    # the angles against the preset's calibration table (lobe centroids of the noiseless kernels)
    cal = preset_camera("em3d-prototype").calibration
    ref = np.interp(-1 / np.array(DEPTHS), -1 / np.array(cal.depths_m), cal.angles_rad)
    got = np.array([r["angle_rad"] for r in rows])
    dev = np.angle(np.exp(2j * (got - ref))) / 2
    assert np.abs(np.degrees(dev)).max() < 1.0
    assert rep["rotation_fit"]["residual_rms_deg"] < 0.5
    assert rep["settings"]["kernel_px"] == 129
    gains = np.array([r["channel_gains"] for r in rows])           # the polarized pinhole did imprint
    assert np.all(gains.max(axis=(1, 2)) / gains.min(axis=(1, 2)) > 1.3)
    for name in ("psf_import_kernels.png", "psf_import_rotation.png"):
        assert (out / name).stat().st_size > 0
    again = run(frames, "--camera", cam, "--out", out)
    assert again.exit_code == 2 and "--force" in again.stderr
    assert run(frames, "--camera", cam, "--out", out, "--force").exit_code == 0


def test_densely_measured_stack_matches_the_true_kernels(tmp_path, psf_stack):
    """Frames every ~7 deg of rotation: the imported kernels at the grid depths are the true ones."""
    depths = 1 / np.linspace(1 / 0.5, 1 / 1.8, 24)
    write_frames(tmp_path / "frames", psf_stack, depths)
    res = run(tmp_path / "frames", "--preset", "em3d-prototype", "--out", tmp_path / "out", "--n-depths", 40)
    assert res.exit_code == 0, res.output
    assert "warning" not in res.stderr
    st = PSFStack.load(tmp_path / "out" / "psf_stack.npz")
    assert corr(st.psf, psf_stack.kernels_at(st.depths_m)).min() > 0.98


def test_mislabelled_frames_fail_the_rotation_check(tmp_path, psf_stack):
    names = [f"z_{z:.4f}m.png" for z in DEPTHS]
    names[3], names[4] = names[4], names[3]                 # 0.74 and 0.86 m swapped
    write_frames(tmp_path / "frames", psf_stack, DEPTHS, names=names)
    res = run(tmp_path / "frames", "--preset", "em3d-prototype", "--out", tmp_path / "out")
    assert res.exit_code == 2
    line = res.stderr.strip()
    assert "\n" not in line and line.startswith("em3d: error:") and "not monotonic" in line
    assert "z_0.7400m.png" in line and "z_0.8600m.png" in line and "z_0.5200m.png" not in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("case, pattern", [
    ("empty", "holds no PNG"),
    ("no_distance", "no distance in the file name"),
    ("duplicate", "same distance"),
    ("one", "2 or more distances"),
    ("flat", "no point-source image"),
    ("small", "does not fit"),
    ("unreadable", "cannot read image"),
    ("same_folder", "must not be the frames' folder"),
    ("options_before", "give them after 'import'"),
    ("even_kernel", "--kernel-px: must be an odd number"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, psf_stack, case, pattern):
    frames = tmp_path / "frames"
    frames.mkdir()
    out = tmp_path / "out"
    args = [frames, "--preset", "em3d-prototype", "--out", out]
    if case != "empty":
        write_frames(frames, psf_stack, (0.6, 1.0))
    if case == "no_distance":
        write_frames(frames, psf_stack, (0.8,), names=["pinhole.png"])
    elif case == "duplicate":
        write_frames(frames, psf_stack, (0.6,), names=["600mm.png"])
    elif case == "one":
        (frames / "z_1.0000m.png").unlink()
    elif case == "flat":
        write_raw_png(frames / "z_0.8000m.png", np.full(FRAME, 40, np.uint16))
    elif case == "small":
        write_raw_png(frames / "z_0.8000m.png", point_source_frame(psf_stack, 0.8, (97.3, 112.6),
                                                                   np.random.default_rng(0))[40:160, 50:170])
        args += ["--kernel-px", 129]
    elif case == "unreadable":
        (frames / "z_0.8000m.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    elif case == "even_kernel":
        args += ["--kernel-px", 64]
    elif case == "same_folder":
        args = [frames, "--preset", "em3d-prototype", "--out", frames]
    res = (CliRunner().invoke(main, ["psf", "--preset", "em3d-prototype", "import", frames, "--out", out])
           if case == "options_before" else run(*args))
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert "\n" not in err and err.startswith("em3d: error:"), err     # a usage error is one line too
    assert pattern in err
    assert not out.exists()
