"""The likelihood depth cue (em3d_core.dh_spectra, dh_likelihood, likelihood_cue) against independent
truth: the expected periodogram against the mean of many simulated ones, the estimator's depth and
sigma against the truth on planes of known depth, the null test on frames without a DH signal.

A small synthetic double-helix stack keeps it fast: two Gaussian lobes 12 px apart whose axis turns by
150 degrees over 0.5-1.8 m (linear in 1/z), on 33 px kernels, with 48 px windows.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.fft as sfft
from scipy.signal import fftconvolve

from em3d_core.camera import preset_camera
from em3d_core.cue_bound import TextureModel, depth_bounds, raw_noise_var
from em3d_core.depth_cue import s0_sliding_sum
from em3d_core.dh_likelihood import fit_windows
from em3d_core.dh_spectra import window_spectra
from em3d_core.errors import InputError
from em3d_core.likelihood_cue import LIT_NOISE_SIGMAS, MIN_LIT_SHARE, NO_DH_SIGNAL, likelihood_depth, lit_share, require_dh_signal
from em3d_core.psf_stack import PSFStack

WIN = 48


def dh_stack(n_depths: int = 24, size: int = 33, sep: float = 12.0, sigma: float = 1.5) -> PSFStack:
    inv = np.linspace(1 / 0.5, 1 / 1.8, n_depths)
    z = 1 / inv
    ang = np.deg2rad(150.0) * (inv[0] - inv) / (inv[0] - inv[-1])
    y, x = np.mgrid[:size, :size] - size // 2
    psf = np.zeros((n_depths, size, size))
    for k, a in enumerate(ang):
        for s in (0.5, -0.5):
            psf[k] += np.exp(-((x - s * sep * np.cos(a)) ** 2 + (y - s * sep * np.sin(a)) ** 2) / (2 * sigma ** 2))
    psf /= psf.sum(axis=(1, 2), keepdims=True)
    return PSFStack(depths_m=z, psf=psf, pixel_pitch_m=3.45e-6, wavelengths_m=np.array([800e-9]))


@pytest.fixture(scope="module")
def stack() -> PSFStack:
    return dh_stack()


@pytest.fixture(scope="module")
def camera():
    cam = preset_camera("em3d-prototype")
    cue = dataclasses.replace(cam.reconstruction.cue, window_px=WIN, stride_px=WIN // 2)
    return dataclasses.replace(cam, reconstruction=dataclasses.replace(cam.reconstruction, cue=cue))


def white_frame(rng, stack: PSFStack, z: float, size: int, mean: float, contrast: float, camera, *,
                blur: bool = True) -> np.ndarray:
    """Raw counts (size, size) of a white texture at depth z through the stack, shot + read noise, ADC."""
    pad = stack.psf.shape[1]
    t = mean * (1 + contrast * rng.standard_normal((size + 2 * pad, size + 2 * pad)))
    img = fftconvolve(t, stack.kernel_at(z), mode="same")[pad:pad + size, pad:pad + size] if blur else \
        t[pad:pad + size, pad:pad + size]
    g = camera.sensor.gain_e_per_count
    e = rng.poisson(np.clip(img, 0, None) * g) + rng.normal(0, camera.sensor.read_noise_e, img.shape)
    return np.clip(np.rint(e / g), 0, camera.sensor.max_count)


def test_expected_periodogram_is_the_mean_of_many(stack):
    """S G_z + sigma2 G_n is the mean periodogram of white-textured noisy windows (every bin, each
    ratio within its chi-square sampling spread)."""
    sp = window_spectra(stack, WIN, taper_alpha=0.25)
    rng = np.random.default_rng(3)
    k, reps, mean, var_t = 10, 300, 1000.0, 50.0 ** 2
    acc = np.zeros(sp.bins.size)
    for _ in range(reps):
        pad = stack.psf.shape[1]
        t = mean + np.sqrt(var_t) * rng.standard_normal((WIN + 1 + 2 * pad,) * 2)
        img = fftconvolve(t, stack.psf[k], mode="same")[pad:pad + WIN + 1, pad:pad + WIN + 1]
        img = img + rng.normal(0, 3.0, img.shape)                        # white noise, variance 9 per pixel
        y = s0_sliding_sum(img)[:WIN, :WIN]
        x = y[:-2, 1:-1] + y[2:, 1:-1] + y[1:-1, :-2] + y[1:-1, 2:] - 4 * y[1:-1, 1:-1]
        acc += np.abs(sfft.rfft2(x * sp.taper)).ravel()[sp.bins] ** 2
    ratio = (acc / reps) / (var_t * sp.g_self[k] + 9.0 * sp.g_noise)
    assert abs(ratio.mean() - 1) < 0.02
    assert np.std(ratio) < 1.5 / np.sqrt(reps)          # the periodogram's own spread, 1/sqrt(reps)


def test_transfer_between_stack_depths_is_the_interpolated_psfs_spectrum(stack):
    """G(s) and dG/ds against the interpolated PSF's spectrum written out in float64,
    (1 - t)^2 G_00 + t^2 G_11 + 2 t (1 - t) G_01 and its t-derivative, at stack depths, between them
    and at both ends of the stack (to float32 rounding of the largest entry)."""
    sp = window_spectra(stack, WIN, taper_alpha=0.25, group_above=0.25)
    k = sp.n_depths
    s = np.array([0.0, 0.3, 5.5, 7.0, 11.97, k - 1.5, k - 1.0])
    g, dg = sp.transfer(s)
    k0 = np.minimum(np.floor(s).astype(int), k - 2)
    t = (s - k0)[:, None]
    g0, g1, gx = (np.asarray(a, dtype=np.float64) for a in (sp.g_self[k0], sp.g_self[k0 + 1], sp.g_cross[k0]))
    want = (1 - t) ** 2 * g0 + t ** 2 * g1 + 2 * t * (1 - t) * gx
    want_d = -2 * (1 - t) * g0 + 2 * t * g1 + 2 * (1 - 2 * t) * gx
    scale = np.abs(want).max(axis=1, keepdims=True)
    assert np.max(np.abs(g - want) / scale) < 1e-6
    assert np.max(np.abs(dg - want_d) / scale) < 1e-6
    at_depth = np.isin(s, np.arange(k))
    assert np.allclose(g[at_depth], sp.g_self[s[at_depth].astype(int)], rtol=1e-6, atol=1e-6 * scale.max())


def test_grouped_entries_are_their_bins_mean(stack):
    """aggregate(): each grouped entry is the mean of its bins (an independent loop over the entries),
    a single bin its own value exactly."""
    sp = window_spectra(stack, WIN, taper_alpha=0.25, group_above=0.25)
    assert sp.counts is not None and np.any(sp.counts > 1) and np.any(sp.counts == 1)
    power = np.random.default_rng(0).exponential(size=(3, sp.bins.size)).astype(np.float32)
    got = sp.aggregate(power)
    ends = np.r_[sp.group_starts[1:], sp.bins.size]
    want = np.stack([power[:, a:e].astype(np.float64).mean(axis=1) for a, e in zip(sp.group_starts, ends)], axis=1)
    assert got.shape == want.shape and np.allclose(got, want, rtol=1e-6)
    single = sp.counts == 1
    assert np.array_equal(got[:, single], power[:, sp.group_starts[single]])


@pytest.mark.parametrize("z", [0.62, 1.1])
def test_depth_unbiased_with_honest_sigma(stack, camera, z):
    """Windows of a plane at z: the accepted depths scatter about z by their own sigma (z-score SD in
    0.7-1.4), are unbiased to a third of that scatter, and sit within 1.6x the blind bound."""
    rng = np.random.default_rng(7)
    raw = white_frame(rng, stack, z, 9 * WIN // 2 + WIN + 2, 1500.0, 0.3, camera)
    cue = likelihood_depth(s0_sliding_sum(raw), camera, stack)
    ok = cue.valid
    assert ok.mean() > 0.6
    err = cue.depth_m[ok] - z
    zs = err / cue.sigma_m[ok]
    assert 0.7 < np.std(zs) < 1.4
    assert abs(np.median(err)) < 0.35 * np.std(err) + 1e-4 * z
    bound = depth_bounds(stack, z, WIN, TextureModel(1.0, 0.3, 1500.0),
                         float(raw_noise_var(1500.0, camera.sensor.gain_e_per_count, camera.sensor.read_noise_e)))
    assert bound.known_m[0] < bound.blind_periodic_m[0] < bound.blind_m[0]
    assert np.std(err) < 1.6 * bound.blind_m[0]


def test_null_frames_are_voids(stack, camera):
    """A grey frame with noise and a sharp texture (no DH blur) have no valid window, and a frame
    without any is refused with the message."""
    rng = np.random.default_rng(11)
    size = 5 * WIN // 2 + WIN + 2
    for raw in (white_frame(rng, stack, 1.0, size, 1500.0, 0.0, camera),
                white_frame(rng, stack, 1.0, size, 1500.0, 0.3, camera, blur=False)):
        cue = likelihood_depth(s0_sliding_sum(raw), camera, stack)
        assert not cue.valid.any()
        assert np.all(cue.llr < camera.reconstruction.cue.llr_threshold)
        with pytest.raises(InputError, match="no double-helix signal"):
            require_dh_signal(cue)
    assert "PSF stack" in NO_DH_SIGNAL


def test_lit_share_counts_the_pixels_above_the_dark_level():
    """The share of each window's pixels above the level equals a direct count: a frame lit only in its
    left 40 columns, windows of 20 px every 10."""
    img = np.zeros((60, 80))
    img[:, :40] = 100.0
    starts_v, starts_u = np.array([0, 10, 20]), np.array([0, 10, 20, 30, 40, 50])
    got = lit_share(img, starts_v, starts_u, 20, 2.0)
    want = np.array([[np.mean(img[v:v + 20, u:u + 20] > 2.0) for u in starts_u] for v in starts_v])
    np.testing.assert_allclose(got, want)
    np.testing.assert_allclose(got[0], [1, 1, 1, 0.5, 0, 0])


def test_windows_over_an_unlit_background_are_voids(stack, camera):
    """A DH-blurred textured plane over the left half of the frame and nothing (read noise clipped at 0)
    on the right: no window that is not wholly lit has a depth, those on the plane keep theirs."""
    rng = np.random.default_rng(5)
    size = 5 * WIN // 2 + WIN + 2
    raw = white_frame(rng, stack, 0.8, size, 1500.0, 0.3, camera)
    g = camera.sensor.gain_e_per_count
    half = size // 2
    raw[:, half:] = np.clip(np.rint(rng.normal(0, camera.sensor.read_noise_e, (size, size - half)) / g), 0, None)
    intensity = s0_sliding_sum(raw)
    cue = likelihood_depth(intensity, camera, stack)
    starts = np.rint(cue.centres_u - (WIN - 1) / 2 - 0.5).astype(int)
    level = LIT_NOISE_SIGMAS * 2.0 * camera.sensor.read_noise_e / g
    lit = lit_share(intensity, np.rint(cue.centres_v - (WIN - 1) / 2 - 0.5).astype(int), starts, WIN, level)
    assert (lit < MIN_LIT_SHARE).any() and (lit >= MIN_LIT_SHARE).any()
    assert not cue.valid[lit < MIN_LIT_SHARE].any()
    assert cue.valid[lit >= MIN_LIT_SHARE].mean() > 0.6
    ok = cue.valid
    assert np.all(np.abs(cue.depth_m[ok] - 0.8) < 5 * cue.sigma_m[ok])


def test_fit_windows_recovers_stack_depths(stack):
    """Noise-free windows (sliding sums) at several stack depths give that depth within 3 sigma (the
    texture's own randomness remains) and within a quarter of a stack step."""
    sp = window_spectra(stack, WIN, taper_alpha=0.25)
    rng = np.random.default_rng(5)
    zs = stack.depths_m[[4, 9, 14, 19]]
    pad = stack.psf.shape[1]
    patches = []
    for z in zs:
        t = 1000 * (1 + 0.3 * rng.standard_normal((WIN + 1 + 2 * pad,) * 2))
        patches.append(s0_sliding_sum(fftconvolve(t, stack.kernel_at(z), mode="same")[pad:pad + WIN + 1,
                                                                                     pad:pad + WIN + 1]))
    fit = fit_windows(np.stack(patches), sp, np.full(len(zs), 1.0))
    err = fit.depth_m - zs
    assert np.all(np.abs(err) < 3 * fit.sigma_m)
    np.testing.assert_allclose(fit.position, sp.position_of(zs), atol=0.25)


def test_pixel_pitch_mismatch_is_refused(stack, camera):
    other = dataclasses.replace(stack, pixel_pitch_m=5e-6)
    with pytest.raises(InputError, match="pixels"):
        likelihood_depth(np.ones((WIN + 4, WIN + 4), np.float32), camera, other)
