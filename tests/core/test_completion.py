"""Void completion (average of non-vacant neighbours, then Gaussian smoothing) inside a region."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.completion import complete_depth, fill_voids, reject_far_from_median, reject_outliers, rescue_agreeing


def test_fill_voids_interpolates_a_ramp_and_stays_in_region(rng):
    v, u = np.mgrid[0:20, 0:30]
    z = 0.8 + 0.01 * u
    region = u < 25
    holes = z.copy()
    holes[rng.random(z.shape) < 0.4] = np.nan
    holes[~region] = 5.0                                       # another object: must not leak in
    f = fill_voids(holes, region)
    assert np.all(np.isfinite(f[region])) and np.all(np.isnan(f[~region]))
    assert np.max(np.abs(f - z)[region]) < 0.03
    c = complete_depth(holes, region, sigma=1.0)
    assert np.nanmax(c[region]) < 1.05 and np.all(np.isnan(c[~region]))   # nothing of the 5 m object


def test_reject_outliers_drops_isolated_wrong_depths():
    z = np.full((7, 7), 0.8)
    z[3, 3] = 1.5
    out = reject_outliers(z, np.ones((7, 7), bool))
    assert np.isnan(out[3, 3]) and np.isfinite(out).sum() == 48


def test_far_from_median_drops_an_isolated_wrong_window_and_keeps_relief():
    # a tilted plane's windows (0.78-0.82 m, a relief well above the 0.5 % noise floor) with one
    # isolated wrong cepstrum peak at 1.23 m and voids
    z = np.linspace(0.78, 0.82, 16).reshape(4, 4)
    z[0, 1] = 1.23
    z[2, 2] = np.nan
    out = reject_far_from_median(z, rel_floor=0.005)
    assert np.isnan(out[0, 1]) and np.isnan(out[2, 2])
    keep = np.isfinite(z) & (z < 1.0)
    np.testing.assert_array_equal(out[keep], z[keep])
    # a cluster of windows that agree with one another (another surface) is not an outlier
    z2 = np.full((5, 5), 0.90)
    z2[:2, :2] = 1.20
    np.testing.assert_array_equal(reject_far_from_median(z2, rel_floor=0.005), z2)
    # fewer than three values: nothing to vote with, nothing dropped
    two = np.array([[0.8, 1.2, np.nan]])
    np.testing.assert_array_equal(reject_far_from_median(two, rel_floor=0.005), two)


def test_nanmedian_without_warnings_equals_numpy(rng):
    import warnings

    from em3d_core.completion import _nanmedian0

    a = rng.random((9, 6, 7))
    a[rng.random(a.shape) < 0.6] = np.nan
    a[:, 0, 0] = np.nan                                   # an all-NaN column
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = np.nanmedian(a, axis=0)
    np.testing.assert_array_equal(_nanmedian0(a), ref)


def test_rescue_keeps_faint_windows_that_agree_and_only_those():
    """A plane at 0.6 m seen by windows of low confidence: two neighbours within 2 % add up past the
    threshold and both count; a faint window whose neighbours disagree, one whose only agreeing
    neighbour is below the floor, and an untextured one stay voids; above the threshold nothing changes."""
    z = np.full((5, 6), 0.6)
    conf = np.full((5, 6), 0.05)                 # below the floor: votes for nobody
    usable = np.ones((5, 6), bool)
    conf[1, 1], conf[1, 2] = 0.2, 0.2            # an agreeing pair: 0.2 + 0.2 >= 0.35
    z[1, 2] = 0.606                              # 1 % apart
    conf[3, 4] = 0.3                             # faint, its neighbours below the floor
    conf[3, 1] = 0.25                            # faint, next to a window 5 % off
    conf[4, 1], z[4, 1] = 0.25, 0.63
    conf[0, 5] = 0.6                             # confident: kept as the threshold keeps it
    z[0, 5] = 1.2                                # (wrong, but rejecting it is not this step's job)
    conf[2, 4], usable[2, 4] = 0.3, False        # agrees with (3, 4) but has no texture
    out = rescue_agreeing(z, conf, usable, threshold=0.35, floor=0.15, rel_agree=0.02)
    kept = np.isfinite(out)
    assert kept[1, 1] and kept[1, 2] and kept[0, 5]
    assert kept.sum() == 3
    assert out[1, 2] == 0.606 and out[0, 5] == 1.2
    # without a floor below the threshold nothing is rescued
    same = rescue_agreeing(z, conf, usable, threshold=0.35, floor=0.35)
    assert np.isfinite(same).sum() == 1


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("n", [1, 2, 7, 8, 10001, 10000])
def test_median_inplace_is_np_median(rng, dtype, n):
    """The one-partition median gives np.median's value and type bit for bit (odd and even sizes,
    ties, NaN), reordering only its argument."""
    from em3d_core.completion import median_inplace

    x = rng.gamma(2.0, size=n).astype(dtype)
    x[: n // 3] = x[0]                                    # ties
    got = median_inplace(x.copy())
    want = np.median(x)
    assert got == want and type(got) is type(want)
    y = x.copy()
    y[n // 2] = np.nan
    assert np.isnan(median_inplace(y.copy())) and np.isnan(np.median(y))
    z = x.copy()
    median_inplace(z)
    np.testing.assert_array_equal(np.sort(z), np.sort(x))


def test_weighted_smoothing_is_the_weighted_mean():
    """With weights, the normalized convolution is the weighted mean: on a constant-weight region it is
    the unweighted smoothing, and a cell of 100x the weight pulls its neighbourhood to its value."""
    from em3d_core.completion import complete_depth, masked_gaussian

    rng = np.random.default_rng(0)
    v = 1.0 + 0.01 * rng.standard_normal((9, 9))
    region = np.ones((9, 9), bool)
    np.testing.assert_allclose(masked_gaussian(v, region, 1.5, np.full((9, 9), 7.0)), masked_gaussian(v, region, 1.5))
    w = np.ones((9, 9))
    v2 = v.copy()
    v2[4, 4], w[4, 4] = 2.0, 100.0
    out = masked_gaussian(v2, region, 1.0, w)
    plain = masked_gaussian(v2, region, 1.0)
    assert out[4, 4] > 1.9 > plain[4, 4] and out[4, 5] > plain[4, 5]
    # a void takes the measured cells' mean weight: the same as an unweighted fill on equal weights
    v3 = v.copy()
    v3[2, 2] = np.nan
    np.testing.assert_allclose(complete_depth(v3, region, sigma=1.0, weights=np.full((9, 9), 3.0)),
                               complete_depth(v3, region, sigma=1.0))
