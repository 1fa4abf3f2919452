"""Optics: Fourier optics against closed forms, DOE design invariants, stack, cache and calibration."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.special import j1

from em3d_core.camera import Camera, Illumination, Optics, angle_from_depth, depth_from_angle, preset_camera
from em3d_sim.optics.build import build_psf_stack, cache_key, cache_paths
from em3d_sim.optics.calibration import calibrate, centroid_table, calibration_kernels, fit_rotation
from em3d_sim.optics.doe import (OptimizationSettings, fresnel_zone_phase, optimize_doe, quantization_efficiency,
                                 quantize_phase)
from em3d_sim.optics.propagation import PupilGrid, fft_psf_field, fft_pupil_field
from em3d_sim.optics.psf import PSFSettings, monochromatic_psfs, stack_depths
from em3d_core.psf_stack import PSFStack

LAM = 800e-9


# ------------------------------------------------------------------------------ Fourier optics
def test_fft_propagation_is_unitary_and_inverts(rng):
    """Energy is the same in both planes, and back-propagation restores the pupil field."""
    p = rng.normal(size=(32, 32)) + 1j * rng.normal(size=(32, 32))
    f = fft_psf_field(p, 96)
    assert np.sum(np.abs(f) ** 2) == pytest.approx(np.sum(np.abs(p) ** 2), rel=1e-5)
    np.testing.assert_allclose(fft_pupil_field(f, 32), p, atol=1e-4)


def test_matrix_dft_conserves_energy_over_one_period():
    """A window of exactly one period lambda s_i / dx of the sampled pupil's spectrum holds all the
    pupil's light (discrete Parseval), whatever the DOE and the defocus."""
    grid = PupilGrid(64, 4e-3)
    pupil = grid.aperture() * np.exp(1j * fresnel_zone_phase(*grid.polar()))
    s_i, n_px = 0.05, 161
    pitch = LAM * s_i / grid.dx_m / n_px
    inten = monochromatic_psfs(pupil.astype(np.complex64), grid, np.array([0.6, 1.0, 2.0]), wavelength_m=LAM,
                               focus_distance_m=1.0, image_distance_m=s_i, pixel_pitch_m=pitch,
                               kernel_px=n_px, oversample=1)
    np.testing.assert_allclose(inten.sum(axis=(1, 2)), 1.0, rtol=1e-4)


def test_clear_aperture_in_focus_is_the_airy_pattern():
    """First dark ring at 1.22 lambda s_i / D (within one pixel), and the profile follows the Airy law."""
    d, s_i, pitch = 4e-3, 0.05, 0.5e-6                   # 1.22 lambda s_i / D = 12.2 um = 24.4 px
    grid = PupilGrid(256, d)
    inten = monochromatic_psfs(grid.aperture().astype(np.complex64), grid, np.array([1.0]), wavelength_m=LAM,
                               focus_distance_m=1.0, image_distance_m=s_i, pixel_pitch_m=pitch,
                               kernel_px=81, oversample=3)[0]
    c = 81 // 2
    prof = inten[c, c:]                                   # along +u from the axis
    r_first_zero_px = 1.22 * LAM * s_i / d / pitch
    first_min = int(np.argmax((prof[1:-1] < prof[:-2]) & (prof[1:-1] < prof[2:]))) + 1
    assert abs(first_min - r_first_zero_px) <= 1.0
    # shape: pixel centres against (2 J1(x) / x)^2, x = pi D r / (lambda s_i)
    r = np.arange(1, 20) * pitch
    x = np.pi * d * r / (LAM * s_i)
    np.testing.assert_allclose(prof[1:20] / prof[0], (2 * j1(x) / x) ** 2, atol=0.02)
    # symmetric about the axis pixel: the geometric image point is pixel (H // 2, W // 2)
    np.testing.assert_allclose(inten, inten[::-1, ::-1], rtol=1e-3, atol=1e-9 * inten.max())


# ------------------------------------------------------------------------------ DOE design
def test_fresnel_zone_phase_has_the_charges_of_eq_s4():
    """Around a circle inside zone l the phase winds (l - 1) N + 1 times."""
    n_zones, eps, n_foci = 12, 0.8, 2
    phi = np.linspace(-np.pi, np.pi, 2001)
    for l in (1, 5, 12):
        rho = np.full_like(phi, (((l - 0.5) / n_zones) ** eps))
        psi = fresnel_zone_phase(rho, phi, n_foci=n_foci, n_zones=n_zones, epsilon=eps)
        winding = np.sum(np.angle(np.exp(1j * np.diff(psi)))) / (2 * np.pi)
        assert round(winding) == (l - 1) * n_foci + 1


def test_quantization_gives_exactly_eight_levels_and_sinc_efficiency(rng):
    grid = PupilGrid(128, 5e-3)
    psi = np.mod(fresnel_zone_phase(*grid.polar()) + rng.uniform(0, 2 * np.pi, (128, 128)), 2 * np.pi)
    ap = grid.aperture()
    q = quantize_phase(psi, 8)
    levels = np.unique(np.round(q[ap > 0] / (2 * np.pi / 8), 9))
    np.testing.assert_array_equal(levels, np.arange(8))
    assert quantization_efficiency(psi, q, ap) == pytest.approx(np.sinc(1 / 8) ** 2, abs=0.003)


@pytest.mark.parametrize("target", ["peak", "linear"])
def test_optimization_raises_main_lobe_energy(target):
    grid = PupilGrid(96, 6.4e-3)
    res = optimize_doe(grid, n_foci=2, n_zones=12, epsilon=0.8, wavelength_m=LAM, focus_distance_m=0.78,
                       settings=OptimizationSettings(iterations=3, target=target))
    h = res.history
    assert h[-1]["main_energy"] > 1.1 * h[0]["main_energy"]
    assert h[-1]["peak"] > h[0]["peak"]
    assert np.all((res.psi_optimized >= 0) & (res.psi_optimized < 2 * np.pi))


# ------------------------------------------------------------------------------ stack and cache
def _tiny_camera(**optics) -> Camera:
    return Camera(illumination=Illumination(n_wavelengths=3),
                  optics=dataclasses.replace(Optics(), optimize_iterations=1, **optics))


TINY = PSFSettings(kernel_px=65, oversample=1, pupil_samples=64, clear_pupil_samples=32, margin_steps=1)


def test_cache_hit_returns_identical_arrays_and_a_change_misses(tmp_path):
    cam = _tiny_camera()
    a = build_psf_stack(cam, n_depths=6, cache_dir=tmp_path, settings=TINY)
    npz, meta = cache_paths(cam, n_depths=6, cache_dir=tmp_path, settings=TINY)
    assert npz.is_file() and meta.is_file() and a.key in npz.name
    b = build_psf_stack(cam, n_depths=6, cache_dir=tmp_path, settings=TINY)
    np.testing.assert_array_equal(a.psf, b.psf)
    np.testing.assert_array_equal(a.depths_m, b.depths_m)
    assert a.key == b.key
    moved = _tiny_camera(focus_distance_m=0.9)
    assert cache_key(moved, n_depths=6, settings=TINY) != a.key
    assert cache_key(dataclasses.replace(cam, illumination=Illumination(n_wavelengths=5)), n_depths=6,
                     settings=TINY) != a.key
    c = build_psf_stack(moved, n_depths=6, cache_dir=tmp_path, settings=TINY)
    assert not np.allclose(c.psf, a.psf)
    assert len(list(tmp_path.glob("psf_stack-*.npz"))) == 2
    # kernels: energy-normalized, non-negative, depth grid uniform in 1/z
    np.testing.assert_allclose(a.psf.sum(axis=(1, 2)), 1.0, rtol=1e-9)
    assert a.psf.min() >= 0
    assert np.allclose(np.diff(1 / a.depths_m), np.diff(1 / a.depths_m)[0])


def test_stack_depths_put_the_design_range_on_the_grid():
    d = stack_depths(0.5, 1.8, 64, margin_steps=2)
    assert d[2] == pytest.approx(0.5) and d[-3] == pytest.approx(1.8)
    assert np.all(np.diff(d) > 0)


def test_kernel_interpolation_is_linear_in_inverse_depth(rng):
    depths = 1 / np.array([2.0, 1.5, 1.0])
    psf = rng.random((3, 5, 5))
    psf /= psf.sum(axis=(1, 2), keepdims=True)
    st = PSFStack(depths_m=depths, psf=psf, pixel_pitch_m=3.45e-6, wavelengths_m=np.array([LAM]))
    np.testing.assert_allclose(st.kernel_at(depths[1]), psf[1])
    mid = 1 / 1.25                                        # halfway between 1/z = 1.5 and 1.0
    np.testing.assert_allclose(st.kernel_at(mid), 0.5 * (psf[1] + psf[2]))
    np.testing.assert_allclose(st.kernel_at(0.1), psf[0])  # clamped at the ends
    np.testing.assert_allclose(st.kernel_at(10.0), psf[2])
    np.testing.assert_allclose(st.kernels_at(np.array([mid, depths[0]])), [st.kernel_at(mid), psf[0]])


def test_stack_file_round_trip(tmp_path, rng):
    st = PSFStack(depths_m=np.array([0.5, 1.0]), psf=rng.random((2, 3, 3)), pixel_pitch_m=3.45e-6,
                  wavelengths_m=np.array([LAM]), key="abc")
    st.save(tmp_path / "s.npz")
    back = PSFStack.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(back.psf, st.psf)
    assert back.key == "abc" and back.pixel_pitch_m == st.pixel_pitch_m


# ------------------------------------------------------------------------------ the preset
def test_preset_stack_meets_the_rotation_and_separation_targets(psf_stack):
    cam = preset_camera("em3d-prototype")
    assert psf_stack.psf.shape[0] >= 64 and min(psf_stack.psf.shape[1:]) >= 128
    assert len(psf_stack.wavelengths_m) >= 7
    np.testing.assert_allclose(psf_stack.psf.sum(axis=(1, 2)), 1.0, rtol=1e-9)
    depths, kernels = calibration_kernels(cam, psf_stack)
    assert depths[0] == pytest.approx(0.5) and depths[-1] == pytest.approx(1.8)
    tab = centroid_table(kernels, depths, min_radius_px=5.0)
    d_ang = np.diff(tab.angles_rad)
    assert np.all(d_ang > 0) or np.all(d_ang < 0), "rotation must be monotonic in 1/z"
    span = np.degrees(abs(tab.angles_rad[-1] - tab.angles_rad[0]))
    assert 135.0 <= span < 180.0
    assert np.all((tab.separation_px >= 25) & (tab.separation_px <= 35))


def test_calibration_round_trip_depth_angle_depth(psf_stack):
    cam = preset_camera("em3d-prototype")
    cal = calibrate(cam, psf_stack, estimator="lobe_centroid")
    z = np.linspace(0.5, 1.8, 50)
    wrapped = np.mod(angle_from_depth(z, cal), np.pi)   # what an image measures
    np.testing.assert_allclose(depth_from_angle(wrapped, cal), z, rtol=1e-9)
    # the fit describes the measured table to its residual; the shipped preset carries a calibration
    a, b, rms = fit_rotation(np.array(cal.depths_m), np.array(cal.angles_rad))
    assert (a, b) == pytest.approx((cal.a_rad, cal.b_rad_m))
    assert np.degrees(rms) < 0.2                          # the requirement on the a - b/z model
    assert cam.calibration is not None and cam.calibration.b_rad_m == pytest.approx(cal.b_rad_m, rel=0.02)


def test_window_dft_matches_the_padded_fft_and_its_adjoint_inverts(rng):
    from em3d_sim.optics.doe import back_propagate, window_dft
    n, pad, win = 16, 48, 20
    p = (rng.normal(size=(2, n, n)) + 1j * rng.normal(size=(2, n, n))).astype(np.complex64)
    e = window_dft(n, pad, win)
    full = fft_psf_field(p, pad)
    o = pad // 2 - win // 2
    np.testing.assert_allclose(np.matmul(e, p @ e.T), full[:, o:o + win, o:o + win], atol=1e-4)
    # adjoint of the window transform == the FFT back-propagation of a field zero outside the window
    f = np.zeros_like(full)
    f[:, o:o + win, o:o + win] = full[:, o:o + win, o:o + win]
    np.testing.assert_allclose(back_propagate(f[:, o:o + win, o:o + win], e), fft_pupil_field(f, n), atol=1e-4)


def test_cepstrum_and_centroid_tables_agree(psf_stack):
    """The core's cepstrum estimator on textured images through the kernels measures the lobe axis
    that the centroids see (same convention, same branch), to within its texture scatter."""
    pytest.importorskip("em3d_core.cepstrum")
    cam = preset_camera("em3d-prototype")
    tables: dict = {}
    calibrate(cam, psf_stack, estimator="cepstrum", tables=tables)
    diff = np.degrees(tables["cepstrum"].angles_rad - tables["lobe_centroid"].angles_rad)
    assert np.median(np.abs(diff)) < 0.5 and np.max(np.abs(diff)) < 3.0
    dsep = tables["cepstrum"].separation_px - tables["lobe_centroid"].separation_px
    assert np.median(np.abs(dsep)) < 0.5 and np.max(np.abs(dsep)) < 3.0


def test_undiffracted_share_mixes_linearly_and_puts_the_clear_focus_on_axis():
    """eta x DOE image + (1 - eta) x DOE-free image; at focus the DOE-free part is a spot on the axis."""
    from em3d_sim.optics.psf import polychromatic_psfs

    grid = PupilGrid(64, 6.4e-3)
    psi = fresnel_zone_phase(*grid.polar())
    st = PSFSettings(kernel_px=65, oversample=1, pupil_samples=64, clear_pupil_samples=64)
    kw = dict(wavelengths_m=np.array([LAM]), weights=np.ones(1), design_wavelength_m=LAM, focus_distance_m=0.78,
              image_distance_m=0.0592, pixel_pitch_m=3.45e-6, settings=st)
    z = np.array([0.6, 0.78])
    out = {eta: polychromatic_psfs(psi, grid, z, diffraction_efficiency=eta, **kw) for eta in (0.0, 0.5, 1.0)}
    raw = {eta: p * info["captured"][:, None, None] for eta, (p, info) in out.items()}
    np.testing.assert_allclose(raw[0.5], 0.5 * raw[1.0] + 0.5 * raw[0.0], rtol=1e-6, atol=1e-12)
    clear_focus = out[0.0][0][1]
    assert np.unravel_index(np.argmax(clear_focus), clear_focus.shape) == (32, 32)
    doe_focus = out[1.0][0][1]
    assert doe_focus[32, 32] < 0.1 * doe_focus.max()            # the DH PSF has no on-axis lobe
