"""Stage 1, polarimetry (em3d_core.reconstruct.polarimetry), on analytic Stokes fields mosaicked by the
sensor model (recon_synth.raw_from_stokes: partial polarizers of the camera's transmission and
extinction ratio, 12-bit counts): the DoLP and AoLP are the analytic ones up to the counts' rounding,
on the grid of each method; the signal mask, the raw zenith and the DoLP continuity test follow."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.reconstruct.grid import grid_rays
from em3d_core.reconstruct.polarimetry import polarization, polarization_branch
from em3d_core.sfp import dolp_diffuse, zenith_from_dolp_diffuse
from em3d_core.stokes import principal_transmittances
from recon_synth import raw_from_stokes, synthetic_camera

SHAPE = (128, 160)
PEAK = 4000.0


@pytest.fixture(scope="module")
def cam():
    return synthetic_camera(SHAPE)


def _stokes(s0: np.ndarray, dolp: np.ndarray, aolp: np.ndarray) -> np.ndarray:
    return np.stack([s0, s0 * dolp * np.cos(2 * aolp), s0 * dolp * np.sin(2 * aolp)])


def _rounding_bounds(cam, s0_counts: np.ndarray, dolp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest DoLP and AoLP errors (first order, x 1.1) from rounding each channel to whole counts
    (+-0.5): the four-channel sums S0' = (k1 + k2) S0 and |S'| = (k1 - k2) DoLP S0 move by at most 1
    and sqrt 2 counts, so DoLP = (k1 + k2) / (k1 - k2) |S'| / S0' moves by (k1 + k2) / (k1 - k2)
    (sqrt 2 + DoLP') / S0' and the AoLP, half the angle of S', by sqrt 2 / (2 |S'|)."""
    k1, k2 = principal_transmittances(transmission=cam.sensor.polarizer_transmission,
                                      extinction_ratio=cam.sensor.extinction_ratio)
    s0p = (k1 + k2) * s0_counts
    lin = (k1 - k2) * dolp * s0_counts
    d_dolp = (k1 + k2) / (k1 - k2) * (np.sqrt(2) + lin / s0p) / s0p
    d_aolp = np.sqrt(2) / (2 * lin)
    return 1.1 * d_dolp + 1e-6, 1.1 * d_aolp + 1e-6


def _angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| of two AoLPs modulo pi."""
    return np.abs(np.angle(np.exp(2j * (a - b)))) / 2


def _superpixel_field():
    """An analytic field constant on each 2 x 2 superpixel (S0 0.6-1, DoLP 0.05-0.55, AoLP wrapping
    through [0, pi)), at superpixel and at frame resolution."""
    h, w = SHAPE[0] // 2, SHAPE[1] // 2
    v, u = np.mgrid[:h, :w]
    s0 = 0.6 + 0.4 * u / w
    dolp = 0.05 + 0.5 * v / h
    aolp = np.mod(0.3 + 0.05 * u + 0.02 * v, np.pi)
    full = _stokes(s0, dolp, aolp).repeat(2, axis=1).repeat(2, axis=2)
    return s0, dolp, aolp, full


def _counts_scale(full: np.ndarray, cam) -> float:
    """Counts per unit S0 of raw_from_stokes (it scales the brightest channel to PEAK)."""
    from em3d_core.stokes import polarizer_intensities
    inten = polarizer_intensities(full, transmission=cam.sensor.polarizer_transmission,
                                  extinction_ratio=cam.sensor.extinction_ratio)
    return PEAK / inten.max()


def test_improved_superpixels_give_the_analytic_dolp_and_aolp(cam):
    """No smoothing: each superpixel's four samples are the four polarizer angles of one Stokes vector,
    so DoLP and AoLP are exact but for the rounding of the counts (and float32)."""
    s0, dolp, aolp, full = _superpixel_field()
    raw = raw_from_stokes(full, cam, peak_counts=PEAK)
    cfg = cam.reconstruction.updated(stokes_sigma_px=0.0)
    s0_m, dolp_m, aolp_m, b, sat = polarization(raw, cam, "improved", cfg)
    assert b == 2 and dolp_m.shape == aolp_m.shape == s0_m.shape == s0.shape
    assert not sat.any()
    scale = _counts_scale(full, cam)
    np.testing.assert_allclose(s0_m, s0 * scale, rtol=2e-3)       # S0 in counts, the polarizer loss removed
    tol_d, tol_a = _rounding_bounds(cam, s0 * scale, dolp)
    assert np.all(np.abs(dolp_m - dolp) <= tol_d)
    assert np.all(_angle_error(aolp_m, aolp) <= tol_a)
    assert np.abs(dolp_m - dolp).max() < 1e-3 and np.all((aolp_m >= 0) & (aolp_m < np.pi))
    # the smoothing of the Stokes components (default 1 px) keeps a uniform field's values
    uniform = _stokes(np.ones(SHAPE), np.full(SHAPE, 0.3), np.full(SHAPE, 2.0))
    _, d_u, a_u, _, _ = polarization(raw_from_stokes(uniform, cam, peak_counts=PEAK), cam, "improved",
                                     cam.reconstruction)
    assert np.abs(d_u - 0.3).max() < 1e-3 and _angle_error(a_u, 2.0).max() < 2e-3


def test_paper_full_resolution_gives_the_analytic_dolp_and_aolp(cam):
    """Bilinear demosaicking reproduces intensities linear in the image coordinates exactly, and the
    5 px median filter keeps a field that varies monotonically along one axis: on a field whose Stokes
    components are linear in u the paper's full-resolution DoLP and AoLP are the analytic ones."""
    h, w = SHAPE
    t = np.broadcast_to(np.arange(w) / w, SHAPE)
    # (S2 > 0: the AoLP stays inside (0, pi/2); the median filter, of the angle's value, would take a
    # neighbour's value where the AoLP wraps from pi to 0 -- an error of up to 0.5 deg there)
    s = np.stack([0.6 + 0.4 * t, 0.02 + 0.5 * t, 0.02 + 0.1 * t])
    raw = raw_from_stokes(s, cam, peak_counts=PEAK)
    s0_m, dolp_m, aolp_m, b, sat = polarization(raw, cam, "paper-text", cam.reconstruction)
    assert b == 1 and dolp_m.shape == SHAPE and not sat.any()
    dolp = np.hypot(s[1], s[2]) / s[0]
    aolp = np.mod(0.5 * np.arctan2(s[2], s[1]), np.pi)
    inner = (slice(4, -4), slice(4, -4))             # beyond the bilinear edge replication and the median
    tol_d, tol_a = _rounding_bounds(cam, s[0] * _counts_scale(s, cam), dolp)
    assert np.all(np.abs(dolp_m - dolp)[inner] <= tol_d[inner])
    assert np.all(_angle_error(aolp_m, aolp)[inner] <= tol_a[inner])
    assert np.ptp(dolp[inner]) > 0.4                 # a real variation (DoLP 0.05-0.5), recovered


def test_paper_superpixels_give_the_analytic_dolp_less_the_scripts_dark_offset(cam):
    """Method "paper" (the authors' script): the 2 x 2 superpixels without interpolation, a 5 px median
    filter of DoLP and AoLP, then ``dolp_dark_offset`` (0.01) off the DoLP: on a field constant per
    superpixel column and monotonic along u, the analytic DoLP - 0.01 and the analytic AoLP."""
    h, w = SHAPE
    col = (np.arange(w) // 2) * 2 / w
    t = np.broadcast_to(col, SHAPE)
    s = np.stack([0.6 + 0.4 * t, 0.02 + 0.5 * t, 0.02 + 0.1 * t])
    raw = raw_from_stokes(s, cam, peak_counts=PEAK)
    s0_m, dolp_m, aolp_m, b, sat = polarization(raw, cam, "paper", cam.reconstruction)
    assert b == 2 and dolp_m.shape == (h // 2, w // 2) and not sat.any()
    # the channels as they are: the polarizers' finite extinction ratio scales the DoLP (no correction)
    er = cam.sensor.extinction_ratio
    dolp = (np.hypot(s[1], s[2]) / s[0])[::2, ::2] * (er - 1) / (er + 1)
    aolp = np.mod(0.5 * np.arctan2(s[2], s[1]), np.pi)[::2, ::2]
    inner = (slice(3, -3), slice(3, -3))             # beyond the median filter's zero padding
    assert cam.reconstruction.paper.dolp_dark_offset == 0.01
    assert np.abs(dolp_m + 0.01 - dolp)[inner].max() < 2e-3
    assert _angle_error(aolp_m, aolp)[inner].max() < 5e-3
    # the edge pixels see the script's zero padding (medfilt2): a lower DoLP, never a higher one
    assert np.all(dolp_m[0, 3:-3] <= dolp_m[3, 3:-3] + 1e-9)


def test_signal_mask_leaves_out_dark_and_saturated_pixels(cam):
    """Signal: S0 above ``dark_fraction`` of the frame's 99.9th percentile and no saturated sample
    (improved: any of the superpixel's four; paper: within one pixel)."""
    h, w = SHAPE
    s0 = np.ones(SHAPE)
    s0[:, :32] = 0.005                               # 0.5 % of the rest: below the 2 % of dark_fraction
    s0[:, 32:48] = 0.05                              # dim but above it
    s = _stokes(s0, np.full(SHAPE, 0.2), np.full(SHAPE, 0.7))
    raw = raw_from_stokes(s, cam, peak_counts=3000)
    top = cam.sensor.max_count
    raw[60:70, 100:120] = top                        # a saturated patch (frame pixels)
    raw[20, 130] = top                               # one saturated pixel
    for method in ("improved", "paper-text", "paper"):
        pb = polarization_branch(raw, cam, method, cam.reconstruction, edges=False, pol_vec=False)
        b = pb.binning
        v, u = np.mgrid[:h // b, :w // b] * b + (b - 1) / 2       # frame coordinates of the grid pixels
        dark = u < 32
        # grid pixels whose samples (superpixel, or the bilinear/3 px neighbourhood) include a saturated one
        near = lambda r0, r1, c0, c1, m: (v > r0 - m) & (v < r1 - 1 + m) & (u > c0 - m) & (u < c1 - 1 + m)
        margin = 1.0 if b == 2 else 2.0
        saturated = near(60, 70, 100, 120, margin) | near(20, 21, 130, 131, margin)
        assert not pb.signal[dark].any()
        assert not pb.signal[saturated].any()
        clear = ~dark & ~near(60, 70, 100, 120, 3) & ~near(20, 21, 130, 131, 3)
        if b == 1:
            clear &= u >= 34                         # the bilinear blend across the dark edge
        assert pb.signal[clear].all(), method


@pytest.mark.parametrize("method", ["improved", "paper-text"])
@pytest.mark.parametrize("initial_ns", [1.5, 1.62])
def test_raw_zenith_is_eq2_inverted_at_the_initial_index(cam, method, initial_ns):
    """theta_raw is Eq. 2 inverted at ``initial_ns`` of the branch's own DoLP, and for a diffuse field
    of that index the true zenith (up to the DoLP's rounding)."""
    b = 2 if method == "improved" else 1
    h, w = SHAPE
    # zenith rising along u: per superpixel column for "improved" (its four samples one Stokes vector),
    # per pixel for "paper-text" (smooth: bilinear and the median filter keep it)
    col = (np.arange(w) // b) * b + (b - 1) / 2
    theta = np.broadcast_to(np.radians(10 + 60 * col / w), SHAPE)
    s = _stokes(np.ones(SHAPE), dolp_diffuse(theta, initial_ns), np.full(SHAPE, 0.4))
    raw = raw_from_stokes(s, cam, peak_counts=PEAK)
    cfg = cam.reconstruction.updated(initial_ns=initial_ns, stokes_sigma_px=0.0)
    pb = polarization_branch(raw, cam, method, cfg, edges=False, pol_vec=True)
    np.testing.assert_array_equal(pb.theta_raw, zenith_from_dolp_diffuse(np.clip(pb.dolp, 0, 1), initial_ns))
    truth = theta[::b, ::b]
    inner = (slice(4, -4), slice(4, -4))
    # d theta / d DoLP reaches 50 rad per unit DoLP at 10 deg (n 1.5), where the counts' rounding moves
    # the DoLP by a few 1e-5: measured largest error 0.11-0.17 deg
    err = np.abs(pb.theta_raw - truth)[inner]
    assert err.max() < np.radians(0.3), np.degrees(err.max())
    # the branch's other products: the DoLP vector and (paper-text only) the working grid's rays
    c, s2 = pb.pol_vec
    np.testing.assert_allclose(c, pb.dolp * np.cos(2 * pb.aolp), atol=1e-6)
    np.testing.assert_allclose(s2, pb.dolp * np.sin(2 * pb.aolp), atol=1e-6)
    assert pb.edges is None
    if method == "paper-text":
        x, y, rays = grid_rays(cam, pb.dolp.shape, 1)
        np.testing.assert_array_equal(pb.rays, rays)
        np.testing.assert_array_equal(pb.x, x)
    else:
        assert pb.rays is None and pb.x is None


def _disc_scene(step: bool, shape=(320, 320)):
    """A smooth DoLP field (0.1-0.25 over the frame), with ``step`` a disc of radius 100 px where the
    DoLP is 0.5 higher (a different surface: GDOLP far above 0.15 on its ring)."""
    h, w = shape
    v, u = np.mgrid[:h, :w]
    dolp = 0.1 + 0.15 * (u + v) / (h + w)
    disc = (v - h / 2) ** 2 + (u - w / 2) ** 2 < 100 ** 2
    if step:
        dolp = dolp + 0.5 * disc
    return _stokes(np.ones(shape), dolp, np.full(shape, 1.1)), disc


@pytest.mark.parametrize("method", ["improved", "paper-text", "paper"])
def test_continuity_is_continuous_for_a_smooth_field_and_finds_a_dolp_step(method):
    """DCD (the largest 8-connected region of GDOLP > 0.15 on blocks of ``dcd_downsample`` sensor
    pixels) is 0 on a smooth DoLP ramp; a DoLP step along a 100 px circle (~63 blocks of 10 px)
    makes it at least the 50 of the threshold, and the discontinuity blocks lie on the circle."""
    cam = synthetic_camera((320, 320))
    cfg = cam.reconstruction
    smooth, _ = _disc_scene(False)
    pb = polarization_branch(raw_from_stokes(smooth, cam, peak_counts=PEAK), cam, method, cfg,
                             edges=False, pol_vec=False)
    b = pb.binning
    assert pb.factor == cfg.segmentation.dcd_downsample // b
    assert pb.continuity.continuous and pb.continuity.dcd == 0 and not pb.continuity.discontinuity.any()
    stepped, disc = _disc_scene(True)
    pb = polarization_branch(raw_from_stokes(stepped, cam, peak_counts=PEAK), cam, method, cfg,
                             edges=False, pol_vec=False)
    cont = pb.continuity
    # measured: DCD 69 (improved), 66 (paper)
    assert not cont.continuous and cont.dcd >= cfg.segmentation.dcd_threshold_px
    # blocks of 10 sensor pixels: their centres' distance to the circle
    n = cont.discontinuity.shape[0]
    c = (np.arange(n) + 0.5) * 10
    r = np.hypot(*np.meshgrid(c - 160, c - 160, indexing="ij"))
    assert np.all(np.abs(r[cont.discontinuity] - 100) < 15)
    assert cont.discontinuity.sum() >= cfg.segmentation.dcd_threshold_px
