"""Void completion (average of non-vacant neighbours, then Gaussian smoothing) inside a region."""
from __future__ import annotations

import numpy as np

from em3d_core.completion import complete_depth, fill_voids, reject_outliers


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
