"""The Cramer-Rao bounds on a cue window's depth (em3d_core.cue_bound) against independent truth.

A small synthetic DH stack (two Gaussian lobes 12 px apart turning 150 deg over 0.5-1.8 m, 17 depths
uniform in 1/z, 33 px kernels) keeps every check to a fraction of a second:

* the known-texture bound against a Monte Carlo of textured images (spatial finite differences);
* the periodic blind bound against the exact Gaussian Fisher information 0.5 tr((C^-1 C')^2) of a
  periodic window, its covariance built pixel by pixel;
* the blind bound with leakage against the Whittle information of the expected periodogram of a
  window cut from an infinite field, from that window's exact covariance;
* the information inequalities, the scaling laws with level and contrast, a depth-blind stack;
* the sensor noise model against the simulator's sensor;
* the study command end to end.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.signal import convolve2d, correlate2d

from em3d_core.cue_bound import TextureModel, depth_bounds, raw_noise_var, texture_spectrum
from em3d_core.dh_spectra import PREWHITEN, half_plane_bins
from em3d_core.psf_stack import PSFStack

Z_LO, Z_HI = 0.5, 1.8
#: the sliding 2 x 2 sum's box through the prewhitening filter (the image model of em3d_core.dh_spectra)
BOX = convolve2d(np.ones((2, 2)), PREWHITEN)


def lobe_stack(k: int = 17, size: int = 33, sep_px: float = 12.0, lobe_px: float = 1.6,
               turn_rad: float = np.deg2rad(150.0), static: bool = False) -> PSFStack:
    """Two Gaussian lobes (sigma ``lobe_px``) ``sep_px`` apart about the kernel centre, their axis turning
    by ``turn_rad`` linearly in 1/z over ``k`` depths uniform in 1/z from 0.5 to 1.8 m (not at all when
    ``static``)."""
    z = 1.0 / np.linspace(1 / Z_LO, 1 / Z_HI, k)
    yy, xx = np.mgrid[0:size, 0:size] - (size - 1) / 2
    psf = []
    for i in range(k):
        a = 0.3 + (0.0 if static else turn_rad * i / (k - 1))
        dy, dx = 0.5 * sep_px * np.sin(a), 0.5 * sep_px * np.cos(a)
        p = sum(np.exp(-((yy - sy) ** 2 + (xx - sx) ** 2) / (2 * lobe_px ** 2)) for sy, sx in ((dy, dx), (-dy, -dx)))
        psf.append(p / p.sum())
    return PSFStack(depths_m=z, psf=np.array(psf), pixel_pitch_m=3.45e-6, wavelengths_m=np.array([8e-7]))


STACK = lobe_stack()
MEAN, NOISE = 1000.0, 400.0          # counts, counts^2 (a raw pixel's level and noise variance)


def kept_mask(n: int, min_radius_bins: float = 2.5) -> np.ndarray:
    """(n, n) the full-plane frequencies the bounds use: DC, the rings below ``min_radius_bins`` and the
    Nyquist row and column left out (the documented rule, written here independently)."""
    kv, ku = np.fft.fftfreq(n)[:, None], np.fft.fftfreq(n)[None, :]
    return (np.hypot(kv, ku) * n >= min_radius_bins) & (np.abs(kv) < 0.5) & (np.abs(ku) < 0.5)


def texture_kernel(feature_px: float, contrast: float, mean: float) -> np.ndarray:
    """The spatial kernel of the texture model: white unit noise through it is the texture (a Gaussian of
    ``feature_px / 2`` px, scaled to the standard deviation ``contrast x mean``; a delta for 1 px)."""
    if feature_px <= 1:
        return np.array([[contrast * mean]])
    r = int(np.ceil(2.5 * feature_px))
    x = np.arange(-r, r + 1)
    g = np.outer(*(2 * [np.exp(-x ** 2 / (2 * (feature_px / 2) ** 2))]))
    return g * contrast * mean / np.sqrt(np.sum(g ** 2))


def circulant(kernel: np.ndarray, n: int) -> np.ndarray:
    """(n^2, n^2) matrix of the circular convolution with ``kernel`` (folded onto the n-torus)."""
    f = np.zeros((n, n))
    yy, xx = np.indices(kernel.shape)
    np.add.at(f, (yy % n, xx % n), kernel)
    iy, ix = np.divmod(np.arange(n * n), n)
    return f[(iy[:, None] - iy[None, :]) % n, (ix[:, None] - ix[None, :]) % n]


def gaussian_fisher(c: np.ndarray, dc: np.ndarray) -> float:
    """Fisher information 0.5 tr((C^-1 C')^2) of a zero-mean Gaussian vector of covariance C."""
    m = np.linalg.solve(c, dc)
    return 0.5 * float(np.sum(m * m.T))


def bounds(z, feature_px=4.0, contrast=0.2, mean=MEAN, noise=NOISE, window=34, stack=STACK):
    return depth_bounds(stack, np.atleast_1d(np.asarray(z, float)), window, TextureModel(feature_px, contrast, mean),
                        noise)


# ------------------------------------------------------------------ the known-texture bound
def known_monte_carlo(z: float, feature_px: float, n: int, *, masked: bool, draws: int = 200, seed: int = 3) -> float:
    """sigma_z (m) from the mean over ``draws`` random textures of the model on an n px torus (masked to the
    bounds' frequencies, or not) of sum_x (d image / dz)^2 / sigma2, each imaged through the stack at
    1/z +- du (spatial finite differences of the kernels)."""
    du = 1e-3
    rng = np.random.default_rng(seed)
    u = 1 / z
    dk = np.zeros((n, n))
    dk[:33, :33] = (STACK.kernel_at(1 / (u + du)) - STACK.kernel_at(1 / (u - du))) / (2 * du)   # d kernel / d(1/z)
    g = np.zeros((n, n))
    tk = texture_kernel(feature_px, 0.2, MEAN)
    g[:tk.shape[0], :tk.shape[1]] = tk
    tf = np.fft.fft2(g) * (kept_mask(n) if masked else 1.0)
    info = []
    for _ in range(draws):
        t = np.fft.fft2(rng.standard_normal((n, n))) * tf
        dm = np.fft.ifft2(t * np.fft.fft2(dk)).real
        info.append(np.sum(dm ** 2) / NOISE)
    return z * z / np.sqrt(np.mean(info))          # d(1/z) -> dz


@pytest.mark.parametrize("feature_px", [1.0, 4.0])
def test_known_bound_is_the_fisher_information_of_monte_carlo_textured_images(feature_px):
    """Random textures on a 64 px torus: the Monte Carlo information (200 draws, ~0.4 % in sigma) is the
    known-texture bound."""
    sigma_mc = known_monte_carlo(0.9, feature_px, 64, masked=False)
    known = bounds(0.9, feature_px, window=66).known_m[0]
    assert abs(sigma_mc / known - 1) < 0.02, (sigma_mc, known)


def test_known_bound_is_the_information_of_the_whole_image():
    """Unmasked textures: a coarse (12 px) texture's information lies largely in the lowest rings, which
    a known texture does not need to leave out."""
    sigma_mc = known_monte_carlo(0.9, 12.0, 64, masked=False)
    known = bounds(0.9, 12.0, window=66).known_m[0]
    assert abs(sigma_mc / known - 1) < 0.03, (sigma_mc, known)


# ------------------------------------------------------------------ the blind bounds against the exact Gaussian
@pytest.mark.parametrize("feature_px, tol", [(1.0, 1e-5), (4.0, 0.01)])
def test_periodic_blind_bound_is_the_exact_fisher_of_a_periodic_window(feature_px, tol):
    """A periodic 18 px window (the bounds' ``blind_periodic``): texture and noise as circulant matrices,
    C(z) = A_z T T' A_z' + sigma2 I (the sliding sum's box filters signal and noise alike and cancels),
    the data projected on the bounds' frequencies. 0.5 tr((C^-1 C')^2) is the bound exactly for a white
    texture; 1 % for a 4 px one, whose spectrum's normalization is ~0.5 % off (see the xfail below)."""
    n, du = 18, 1e-4
    tt = circulant(texture_kernel(feature_px, 0.2, MEAN), n)
    st = tt @ tt.T

    def cov(u):
        a = circulant(STACK.kernel_at(1 / u), n)
        return a @ st @ a.T + NOISE * np.eye(n * n)

    proj = circulant(np.fft.ifft2(kept_mask(n)).real, n)       # onto the kept frequencies
    w, v = np.linalg.eigh(proj)
    q = v[:, w > 0.5]
    for z in (0.6, 1.3):
        u = 1 / z
        c, dc = cov(u), (cov(u + du) - cov(u - du)) / (2 * du)
        exact = z * z / np.sqrt(gaussian_fisher(q.T @ c @ q, q.T @ dc @ q))
        assert abs(exact / bounds(z, feature_px, window=n + 2).blind_periodic_m[0] - 1) < tol


def window_covariance(u: float, n: int, feature_px: float = 1.0) -> np.ndarray:
    """(n^2, n^2) covariance of an n x n window of the prewhitened sliding sum of an infinite textured
    field at 1/z = u, from the field's autocorrelation, pixel pair by pixel pair."""
    sig = convolve2d(convolve2d(BOX, STACK.kernel_at(1 / u)), texture_kernel(feature_px, 0.2, MEAN))
    iy, ix = np.divmod(np.arange(n * n), n)
    ly, lx = iy[:, None] - iy[None, :], ix[:, None] - ix[None, :]
    out = np.zeros(ly.shape)
    for a in (correlate2d(sig, sig), NOISE * correlate2d(BOX, BOX)):
        cy, cx = (a.shape[0] - 1) // 2, (a.shape[1] - 1) // 2
        yy, xx = ly + cy, lx + cx
        ok = (yy >= 0) & (yy < a.shape[0]) & (xx >= 0) & (xx < a.shape[1])
        out[ok] += a[yy[ok], xx[ok]]
    return out


def test_blind_bound_is_the_whittle_information_of_the_windows_expected_periodogram():
    """A 26 px window (24 px prewhitened) cut from an infinite field with a white texture: its exact
    expected periodogram e_k^H C e_k at the bounds' bins, differentiated in 1/z, gives
    sum_k (d log E P(k) / dz)^2 = the blind bound's information (the leakage model exactly). The exact
    Gaussian information of the whole window is at most the known texture's (the information
    inequality), and more than the Whittle sum (which treats the periodogram's bins as independent)."""
    n, du = 24, 1e-4
    bins = half_plane_bins(n, min_radius_bins=2.5)
    kv = np.broadcast_to(np.fft.fftfreq(n)[:, None], (n, n // 2 + 1)).ravel()[bins]
    ku = np.broadcast_to(np.fft.rfftfreq(n)[None, :], (n, n // 2 + 1)).ravel()[bins]
    iy, ix = np.divmod(np.arange(n * n), n)
    f = np.exp(-2j * np.pi * (kv[:, None] * iy[None, :] + ku[:, None] * ix[None, :]))
    for z in (0.6, 1.3):
        u = 1 / z
        c, cp, cm = (window_covariance(x, n) for x in (u, u + du, u - du))
        p = np.sum((f @ c) * np.conj(f), axis=1).real
        dp = (np.sum((f @ cp) * np.conj(f), axis=1).real - np.sum((f @ cm) * np.conj(f), axis=1).real) / (2 * du)
        whittle = z * z / np.sqrt(np.sum((dp / p) ** 2))
        b = bounds(z, 1.0, window=n + 2)
        assert abs(whittle / b.blind_m[0] - 1) < 1e-4, (whittle, b.blind_m[0])
        exact = z * z / np.sqrt(gaussian_fisher(c, (cp - cm) / (2 * du)))
        assert b.known_m[0] < exact < b.blind_m[0]


# ------------------------------------------------------------------ invariants and scaling laws
def test_information_inequalities_over_textures_levels_and_depths():
    """Knowing the texture cannot hurt: known <= blind periodic, per bin (a theorem); the window's
    leakage loses information: blind periodic <= blind (true of the DH's fine spectral fringes)."""
    z = np.linspace(0.52, 1.78, 9)
    for window in (34, 66):
        for f in (1.0, 2.0, 4.0, 8.0):
            for c in (0.02, 0.1, 0.5):
                for mean, noise in ((50.0, 30.0), (MEAN, NOISE), (4000.0, 1600.0)):
                    b = bounds(z, f, c, mean, noise, window)
                    assert np.all(np.isfinite(b.known_m)) and np.all(b.known_m > 0)
                    assert np.all(b.known_m < b.blind_periodic_m), (window, f, c, mean)
                    assert np.all(b.blind_periodic_m < b.blind_m), (window, f, c, mean)


def test_known_bound_falls_as_one_over_root_level_under_shot_noise():
    """Read noise off, shot noise dominant: I_known = sum S |dH/dz|^2 / sigma2 with S ~ level^2 and
    sigma2 ~ level, so sigma_known ~ 1/sqrt(level); and ~ 1/contrast at a fixed level."""
    z = np.array([0.6, 1.0, 1.6])
    g = 2.5
    b1, b4 = (bounds(z, 4.0, 0.2, m, float(raw_noise_var(m, g, 0.0))) for m in (1000.0, 4000.0))
    np.testing.assert_allclose(b1.known_m / b4.known_m, 2.0, rtol=1e-3)
    np.testing.assert_allclose(bounds(z, 4.0, 0.1).known_m / bounds(z, 4.0, 0.4).known_m, 4.0, rtol=1e-9)


def test_blind_bound_saturates_at_high_snr_and_diverges_as_contrast_vanishes():
    """Blind: at high SNR lambda ~ S G_z and d log lambda / dz no longer depends on the level: the bound
    falls ever more slowly towards its noise-free floor (texture-limited), while the known-texture bound
    keeps falling as 1/sqrt(level). At vanishing contrast d log lambda ~ S dG / (sigma2 G_n) ~ contrast^2,
    so the bound grows as 1 / contrast^2."""
    z = np.array([0.6, 1.0, 1.6])
    levels = [1e2, 1e4, 1e6, 1e8, 1e12]
    b = [bounds(z, 4.0, 0.2, m, float(raw_noise_var(m, 2.5, 2.9))) for m in levels]
    blind = np.array([x.blind_m for x in b])
    known = np.array([x.known_m for x in b])
    with np.errstate(divide="ignore"):
        floor = bounds(z, 4.0, 0.2, 1e3, 0.0).blind_m                 # no noise at all
    assert np.all(np.isfinite(floor)) and np.all(floor > 0)
    assert np.all(np.diff(blind, axis=0) < 0) and np.all(blind > floor)  # more light always helps a little
    assert np.all(blind[-2] / blind[-1] < 1.5)                          # 10^4 x the light: < 1.5 x better
    np.testing.assert_allclose(known[-2] / known[-1], 100.0, rtol=1e-3)  # ... where the known bound gains 100 x
    assert np.all(blind[-1] / known[-1] > 1e4)
    c = np.array([1e-2, 1e-3, 1e-4, 5e-5])
    bl = np.array([bounds(z, 4.0, x).blind_m for x in c])
    assert np.all(np.diff(bl, axis=0) > 0)
    np.testing.assert_allclose(bl[-1] / bl[-2], 4.0, rtol=1e-2)
    assert np.all(bl[-1] > 10 * z)                                     # no depth at all in such a window


def test_a_psf_that_does_not_change_with_depth_gives_no_information():
    """A stack whose kernel is the same at every depth: no information on z, every bound infinite."""
    with np.errstate(divide="ignore"):
        b = bounds([0.6, 1.0, 1.6], stack=lobe_stack(static=True))
    for v in (b.blind_m, b.blind_periodic_m, b.known_m):
        assert np.all(~np.isfinite(v) | (v > 1e3))


def test_bounds_do_not_depend_on_the_lobe_axis_orientation_of_an_isotropic_texture():
    """Transposing every kernel (a reflection of the DH, kv <-> ku on the frequency lattice) leaves the
    bounds of an isotropic texture unchanged: the half-plane bookkeeping covers the lattice evenly."""
    flip = PSFStack(depths_m=STACK.depths_m, psf=np.ascontiguousarray(np.transpose(STACK.psf, (0, 2, 1))),
                    pixel_pitch_m=STACK.pixel_pitch_m, wavelengths_m=STACK.wavelengths_m)
    z = np.array([0.6, 1.0, 1.6])
    a, b = bounds(z), bounds(z, stack=flip)
    for name in ("blind_m", "blind_periodic_m", "known_m"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-4)


def test_texture_spectrum_mean_over_the_frequency_square_is_the_variance():
    n = 94
    kv = np.broadcast_to(np.fft.fftfreq(n)[:, None], (n, n))
    ku = np.broadcast_to(np.fft.fftfreq(n)[None, :], (n, n))
    for f in (2.0, 4.0, 15.0):
        s = texture_spectrum(TextureModel(f, 0.2, MEAN), kv, ku)
        assert abs(s.mean() / (0.2 * MEAN) ** 2 - 1) < 1e-3


def test_raw_noise_var_is_the_simulated_sensors_variance():
    """The simulator's sensor (Poisson electrons, Gaussian read noise, rounding ADC) on a flat grey
    field: the raw pixels' variance is raw_noise_var at their mean, shot + read + 1/12 (512 x 512 pixels:
    the variance's spread is 0.3 %; without the read and quantization terms it would be 4 % off)."""
    from em3d_core.camera import Sensor
    from em3d_sim.sensor import expose, mean_electrons

    sensor = Sensor()
    stokes = np.zeros((3, 512, 512))
    stokes[0] = 1.0
    exposure = 200.0 / float(mean_electrons(stokes[:, :2, :2], sensor, exposure=1.0)[0, 0])
    raw = expose(stokes, sensor, exposure=exposure, rng=np.random.default_rng(5)).astype(float)
    mean = float(np.mean(raw))
    predicted = float(raw_noise_var(mean, sensor.gain_e_per_count, sensor.read_noise_e))
    assert abs(np.var(raw) / predicted - 1) < 0.012
    assert abs(np.var(raw) / (mean / sensor.gain_e_per_count) - 1) > 0.03


# ------------------------------------------------------------------ the shipped camera
def test_the_shipped_cameras_cue_is_texture_limited(psf_stack):
    """The em3d-prototype stack, 96 px windows, half the full well, contrast 0.16: the ordering holds at
    every depth and texture scale, and for fine texture (2-4 px) the blind bound is several times the
    known-texture one (what a single snapshot cannot reach), while both stay under 1 % of z."""
    from em3d_core.camera import preset_camera

    s = preset_camera("em3d-prototype").sensor
    mean = 0.5 * s.full_well_e / s.gain_e_per_count
    noise = float(raw_noise_var(mean, s.gain_e_per_count, s.read_noise_e))
    z = 1.0 / np.linspace(1 / 0.5, 1 / 1.8, 14)
    for f in (1.0, 2.0, 4.0, 8.0, 15.0, 30.0):
        b = depth_bounds(psf_stack, z, 96, TextureModel(f, 0.16, mean), noise)
        assert np.all(b.known_m < b.blind_periodic_m) and np.all(b.blind_periodic_m < b.blind_m), f
        if f in (2.0, 4.0):
            assert np.all(b.blind_m > 3 * b.known_m) and np.all(b.blind_m < 0.01 * z), f


# ------------------------------------------------------------------ the study command
def test_study_command_quick_on_a_stack_file(tmp_path, capsys):
    """``python -m studies.cue_bounds --quick --stack FILE``: every case in the JSON with the ordering,
    the settings and the stack; the figure; a second run refuses to overwrite; bad options exit 2."""
    from studies.cue_bounds import QUICK, main

    npz = tmp_path / "psf_stack.npz"
    STACK.save(npz)
    out = tmp_path / "study"
    assert main(["--out", str(out), "--quick", "--stack", str(npz), "--window", "34", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "known texture" in text and "blind" in text
    data = json.loads((out / "cue_bounds.json").read_text())
    assert (out / "cue_bounds.png").stat().st_size > 10_000
    cases = data["cases"]
    assert len(cases) == QUICK.n_depths * len(QUICK.feature_px) * len(QUICK.contrasts)
    assert {(c["feature_px"], c["contrast"]) for c in cases} == {(f, c) for f in QUICK.feature_px for c in QUICK.contrasts}
    np.testing.assert_allclose(sorted({1 / c["z_m"] for c in cases}), np.linspace(1 / 1.8, 1 / 0.5, 3))
    for c in cases:
        assert c["known_m"] < c["blind_periodic_m"] < c["blind_m"]
        assert c["blind_rel"] == pytest.approx(c["blind_m"] / c["z_m"])
    ref = bounds(cases[0]["z_m"], cases[0]["feature_px"], cases[0]["contrast"], data["settings"]["mean_counts"],
                 data["noise"]["noise_var_counts2"], 34)
    assert cases[0]["blind_m"] == pytest.approx(float(ref.blind_m[0]), rel=1e-9)
    assert data["stack"]["source"] == str(npz) and data["settings"]["window_px"] == 34
    assert len(data["panel_depth"]) == len(QUICK.feature_px) * len(QUICK.contrasts)
    before = (out / "cue_bounds.json").read_bytes()
    assert main(["--out", str(out), "--quick", "--stack", str(npz), "--no-progress"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "cue_bounds.json").read_bytes() == before
    for bad in (["--contrasts", "0", "0.1"], ["--z-range", "0.3", "1.0"], ["--mean-counts", "-5"],
                ["--features", "0.5"], ["--contrast-ref", "0.2"], ["--stack", str(tmp_path / "none.npz")]):
        fresh = tmp_path / "bad"
        assert main(["--out", str(fresh), "--stack", str(npz), "--no-progress"] + bad) == 2, bad
        err = capsys.readouterr().err
        assert err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
        assert not fresh.exists()
