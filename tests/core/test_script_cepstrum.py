"""The authors' script's cepstrum rule (em3d_core.script_cepstrum) on synthetic windows of known lobe
vector: texture convolved with two points d apart, so the true angle is known exactly."""
import numpy as np
import pytest
from scipy import ndimage

from em3d_core.script_cepstrum import (from_package_angle_rad, script_angles_deg, script_cepstra, script_hann,
                                       stretch_contrast, to_package_angle_rad, two_spot_angles)

SEP = 33.6          # lobe separation (px), the prototype's


def _dh_window(n: int, angle_rad: float, rng: np.random.Generator, *, noise: float = 0.0) -> np.ndarray:
    """White texture through two equal lobes at +-d/2 (d from +u toward +v at ``angle_rad``), sub-pixel
    by Fourier shifts; optional additive noise (relative to the texture's SD)."""
    tex = rng.normal(size=(n, n))
    du, dv = 0.5 * SEP * np.cos(angle_rad), 0.5 * SEP * np.sin(angle_rad)
    spec = np.fft.fft2(tex)
    a = np.fft.ifft2(ndimage.fourier_shift(spec, (dv, du))).real
    b = np.fft.ifft2(ndimage.fourier_shift(spec, (-dv, -du))).real
    img = 100.0 + 10.0 * (a + b)
    return img + noise * 10.0 * rng.normal(size=img.shape)


def _read(patches: np.ndarray):
    cep = script_cepstra(patches, ring_min_px=0.7 * SEP, ring_max_px=1.3 * SEP, sigma_px=2.0)
    return two_spot_angles(cep, spot_radius_px=2, noise_factor=1.5, third_peak_ratio=0.44)


@pytest.mark.parametrize("angle_deg", [10.0, 47.0, 95.0, 151.0])
def test_two_spot_angle_is_the_script_convention_of_the_true_lobe_axis(angle_deg):
    rng = np.random.default_rng(int(angle_deg))
    patches = np.stack([_dh_window(256, np.radians(angle_deg), rng) for _ in range(3)])
    spots = _read(patches)
    assert spots.valid.all()
    want = from_package_angle_rad(np.radians(angle_deg))           # 90 deg - angle, mod 180
    err = np.abs((spots.angle_deg - want + 90.0) % 180.0 - 90.0)
    assert np.all(err < 0.7), (spots.angle_deg, want)
    # the two spots are +d and -d: their distance is twice the lobe separation
    assert np.allclose(np.hypot(spots.du_px, spots.dv_px), 2 * SEP, atol=1.0)


def test_confidence_test_rejects_texture_without_double_helix_and_keeps_it_with():
    rng = np.random.default_rng(3)
    plain = np.stack([100.0 + 10.0 * rng.normal(size=(256, 256)) for _ in range(6)])
    dh = np.stack([_dh_window(256, np.radians(30.0), rng, noise=0.3) for _ in range(6)])
    assert not _read(plain).valid.any()
    assert _read(dh).valid.all()
    # a blank window (all zero) has no angle at all
    blank = _read(np.zeros((1, 128, 128)))
    assert not blank.valid[0] and np.isnan(blank.angle_deg[0])


def test_windows_of_a_frame_read_each_sub_image_in_row_major_order():
    rng = np.random.default_rng(5)
    frame = np.zeros((256, 512))
    frame[:, :256] = _dh_window(256, np.radians(20.0), rng)
    frame[:, 256:] = _dh_window(256, np.radians(70.0), rng)
    spots = script_angles_deg(frame, np.array([0]), np.array([0, 256]), 256, ring_min_px=0.7 * SEP,
                              ring_max_px=1.3 * SEP, sigma_px=2.0, spot_radius_px=2, noise_factor=1.5,
                              third_peak_ratio=0.44)
    got = np.degrees(to_package_angle_rad(spots.angle_deg))
    assert np.allclose(got, [20.0, 70.0], atol=1.0)


def test_stretch_maps_the_percentiles_to_0_and_1_and_leaves_constant_patches():
    p = np.arange(10000, dtype=float).reshape(1, 100, 100)
    s = stretch_contrast(p)
    lo, hi = np.quantile(p, [0.01, 0.99])
    assert s.min() == 0.0 and s.max() == 1.0
    assert np.isclose(s[0, 50, 0], (5000 - lo) / (hi - lo))
    const = np.full((1, 8, 8), 0.3)
    assert np.array_equal(stretch_contrast(const), const)


def test_script_hann_is_the_scripts_formula():
    h = script_hann(5)
    i = np.arange(1, 6)
    w = 0.5 * (1 - np.cos(2 * np.pi * i / 4))
    assert np.allclose(h, np.outer(w, w))
    assert np.isclose(h[3, 3], 0.0)          # the script's window reaches 0 at i = n - 1, not at n


def test_angle_conventions_round_trip():
    a = np.linspace(0.0, np.pi, 37, endpoint=False)
    assert np.allclose(to_package_angle_rad(from_package_angle_rad(a)), a)
    assert np.isclose(from_package_angle_rad(0.0), 90.0)
    assert np.isclose(from_package_angle_rad(np.pi / 2), 0.0)
