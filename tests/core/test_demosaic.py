"""Demosaicking against known fields: registration, exactness on model fields, synthetic-field accuracy."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from em3d_core import stokes as st
from em3d_core.demosaic import METHODS, demosaic
from em3d_core.polarimetry import synthetic_stokes_field

IMX = ((90, 45), (135, 0))
ANGLES = (0, 45, 90, 135)
LAYOUTS = [((p[0], p[1]), (p[2], p[3])) for p in itertools.permutations(ANGLES)]


def mosaic_of(intensities: np.ndarray, layout) -> np.ndarray:
    """The test's own mosaicking: pixel (r, c) of each superpixel keeps the channel the layout puts there."""
    _, h, w = intensities.shape
    raw = np.empty((h, w))
    for r in range(2):
        for c in range(2):
            raw[r::2, c::2] = intensities[ANGLES.index(layout[r][c]), r::2, c::2]
    return raw


def wrapped_aolp_error(a, b):
    return np.mod(a - b + np.pi / 2, np.pi) - np.pi / 2


def rmse(x):
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.fixture(scope="module")
def field():
    s = synthetic_stokes_field((128, 160), seed=7)
    return s, st.polarizer_intensities(s)


@pytest.fixture(scope="module")
def errors(field):
    """RMSE of S0 (counts), DoLP and AoLP (deg) of each method on the known smooth+textured field."""
    s, intens = field
    raw = mosaic_of(intens, IMX)
    out = {}
    for m in METHODS:
        rec = st.stokes_from_intensities(demosaic(raw, IMX, method=m))
        out[m] = (rmse(rec[0] - s[0]), rmse(st.dolp(rec) - st.dolp(s)),
                  np.degrees(rmse(wrapped_aolp_error(st.aolp(rec), st.aolp(s)))))
    return out


# Measured (seed 7; seeds 0-2 agree within 10 %): bilinear 69 counts / 0.041 / 5.1 deg, newton 41 / 0.077 /
# 1.3 deg, newton_ratio 15.5 / 0.0095 / 1.3 deg. Tolerances leave ~25 % headroom.
TOLERANCES = {"bilinear": (85.0, 0.05, 6.5), "newton": (50.0, 0.095, 1.8), "newton_ratio": (20.0, 0.012, 1.8)}


@pytest.mark.parametrize("method", METHODS)
def test_synthetic_field_recovered(errors, method):
    for err, tol, name in zip(errors[method], TOLERANCES[method], ("S0", "DoLP", "AoLP")):
        assert err < tol, f"{method}: {name} RMSE {err:.4g} >= {tol}"


def test_better_method_beats_bilinear(errors):
    """newton_ratio beats the paper's bilinear on all three by at least 2x; plain newton on S0 and AoLP."""
    for b, r in zip(errors["bilinear"], errors["newton_ratio"]):
        assert r < 0.5 * b
    assert errors["newton"][0] < errors["bilinear"][0] and errors["newton"][2] < errors["bilinear"][2]


@pytest.mark.parametrize("method", METHODS)
def test_registration_samples_kept(field, method):
    """Each channel equals the raw frame wherever that channel was sampled, for every layout."""
    _, intens = field
    for layout in LAYOUTS[::5]:
        raw = mosaic_of(intens[:, :32, :40], layout)
        out = demosaic(raw, layout, method=method)
        assert out.shape == (4, 32, 40) and out.dtype == np.float64
        for r in range(2):
            for c in range(2):
                k = ANGLES.index(layout[r][c])
                np.testing.assert_allclose(out[k, r::2, c::2], raw[r::2, c::2], rtol=1e-12)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_bilinear_exact_on_affine_channels(layout):
    """Bilinear interpolation reproduces per-channel affine fields wherever it interpolates (not at the
    last row/column, where a channel has no sample beyond and the nearest one is replicated)."""
    v, u = np.mgrid[0:12, 0:14].astype(float)
    intens = np.stack([100 + 3 * k + (k + 1) * 0.7 * u - (2 - k) * 0.4 * v for k in range(4)])
    out = demosaic(mosaic_of(intens, layout), layout, method="bilinear")
    np.testing.assert_allclose(out[:, 1:-1, 1:-1], intens[:, 1:-1, 1:-1], atol=1e-10)


def test_newton_exact_on_difference_model():
    """Channels that differ by constants (the polarization difference model) and vary as a cubic
    polynomial along rows, columns and diagonals are reproduced exactly away from the border (to
    float32 rounding)."""
    v, u = np.mgrid[0:40, 0:44].astype(float)
    base = 500 + 2 * u - 1.5 * v + 0.03 * u * v + 0.02 * u**2 - 0.01 * v**2
    intens = np.stack([base + off for off in (0.0, 30.0, 55.0, 20.0)])
    out = demosaic(mosaic_of(intens, IMX), IMX, method="newton")
    # exact up to the float32 rounding the interpolation runs in (bilinear is off by 0.02 here)
    np.testing.assert_allclose(out[:, 12:-12, 12:-12], intens[:, 12:-12, 12:-12], rtol=1e-6)


def test_newton_ratio_exact_on_ratio_model():
    """Channels that are S0 times a constant per-channel factor (constant DoLP and AoLP) with log S0
    quadratic are reproduced by the ratio-model variant (up to its small log offset c = 1 % of the
    mean), far better than by plain newton."""
    v, u = np.mgrid[0:40, 0:44].astype(float)
    s0 = 800 * np.exp(0.02 * u - 0.015 * v + 0.0008 * (u - 20) ** 2)
    s = np.stack([s0, 0.3 * s0 * np.cos(1.0), 0.3 * s0 * np.sin(1.0)])
    intens = st.polarizer_intensities(s)
    raw = mosaic_of(intens, IMX)
    out = demosaic(raw, IMX, method="newton_ratio")
    inner = (slice(None), slice(12, -12), slice(12, -12))
    err_ratio = np.abs(out - intens)[inner].max() / intens.max()
    err_plain = np.abs(demosaic(raw, IMX, method="newton") - intens)[inner].max() / intens.max()
    assert err_ratio < 2e-5 and err_ratio < 0.05 * err_plain   # measured 3.1e-6 vs 5.4e-4


@pytest.mark.parametrize("method", METHODS)
def test_transpose_equivariance(rng, method):
    """Transposing the frame and the layout transposes the result (no hidden row/column bias)."""
    raw = rng.uniform(100, 200, (24, 28))
    a = demosaic(raw, IMX, method=method)
    b = demosaic(raw.T.copy(), ((90, 135), (45, 0)), method=method)
    np.testing.assert_allclose(a, b.transpose(0, 2, 1), rtol=1e-12 if method == "bilinear" else 1e-6)


def test_bad_arguments():
    with pytest.raises(ValueError):
        demosaic(np.zeros((4, 4)), IMX, method="cubic")
    with pytest.raises(ValueError):
        demosaic(np.zeros((4, 5)), IMX)


def test_newton_strips_equal_whole_frame(rng, monkeypatch):
    """Strip processing (halo = padding) gives the same bytes as one block, threaded or not."""
    import em3d_core.demosaic as dm

    raw = rng.uniform(0, 4000, (52, 44))
    monkeypatch.setattr(dm, "_STRIP_ROWS", 10_000)
    whole = dm.newton(raw, IMX)
    monkeypatch.setattr(dm, "_STRIP_ROWS", 8)
    np.testing.assert_array_equal(dm.newton(raw, IMX), whole)
    monkeypatch.setenv("EM3D_THREADS", "1")          # serial strips
    np.testing.assert_array_equal(dm.newton(raw, IMX), whole)
