"""The steps of the paper method that follow the authors' released script: the outlier removal, the
moving-mean fill (MATLAB's fillmissing 'movmean'), the greedy index search and the cell zeniths, each
against a case worked out by hand or in closed form."""
import numpy as np
import pytest

from em3d_core.completion import moving_mean_fill, trim_around_mean
from em3d_core.reconstruct.surface_index import script_cell_zeniths
from em3d_core.sfp import dolp_diffuse, zenith_from_dolp_diffuse
from em3d_core.surface_index import descend_index
from recon_synth import synthetic_camera


def test_trim_drops_what_lies_beyond_each_limit_around_the_remaining_mean():
    a = np.array([30.0, 31.0, 29.0, 30.5, 55.0, np.nan, 39.5])
    # mean of the finite 6: 35.83 -> |55 - 35.8| > 12 goes; mean of the rest 32.0 -> 39.5 is 7.5 off (kept at 8)
    out = trim_around_mean(a, (12.0, 8.0))
    assert np.isnan(out[4]) and np.isnan(out[5])
    np.testing.assert_array_equal(out[[0, 1, 2, 3, 6]], a[[0, 1, 2, 3, 6]])
    # and a second, tighter pass would take 39.5 too
    assert np.isnan(trim_around_mean(a, (12.0, 6.0))[6])
    assert np.isnan(trim_around_mean(np.full(3, np.nan), (12.0,))).all()


def _movmean_reference(col: np.ndarray, k: int) -> np.ndarray:
    """fillmissing(col, 'movmean', k) written out element by element (MATLAB's window: centred; even
    k reaches k/2 back and k/2 - 1 ahead; cut at the ends; NaN where the window holds none)."""
    back, ahead = (k // 2, k // 2 - 1) if k % 2 == 0 else ((k - 1) // 2, (k - 1) // 2)
    out = col.copy()
    for i in range(col.size):
        if np.isnan(col[i]):
            win = col[max(0, i - back):i + ahead + 1]
            win = win[np.isfinite(win)]
            out[i] = win.mean() if win.size else np.nan
    return out


@pytest.mark.parametrize("k", [1, 2, 3, 6, 45])
def test_moving_mean_fill_is_matlabs_along_the_axis(k):
    rng = np.random.default_rng(k)
    a = rng.normal(size=(17, 5))
    a[rng.random(a.shape) < 0.5] = np.nan
    a[:, 2] = np.nan                                  # a column with nothing to fill from
    got = moving_mean_fill(a, k, axis=0)
    want = np.stack([_movmean_reference(a[:, j], k) for j in range(a.shape[1])], axis=1)
    np.testing.assert_allclose(got, want, equal_nan=True)
    got_rows = moving_mean_fill(a.T, k, axis=1)
    np.testing.assert_allclose(got_rows, want.T, equal_nan=True)


def test_index_search_walks_down_to_the_minimum_in_three_step_sizes():
    assert descend_index(lambda n: (n - 1.537) ** 2, 1.0, (0.1, 0.01, 0.001), (10, 20, 20)) == pytest.approx(1.537)
    # a cost that keeps falling: the search ends at its reach, 1.9 + 20 x 0.01 - 0.01 + 20 x 0.001 = 2.11
    # (the paper method's index on a frame whose completed depth is flat)
    assert descend_index(lambda n: -n, 1.0, (0.1, 0.01, 0.001), (10, 20, 20)) == pytest.approx(2.11)
    # greedy: it stops at the first rise, not at the global minimum behind a bump
    bumpy = lambda n: (n - 1.8) ** 2 + (0.2 if abs(n - 1.3) < 0.02 else 0.0)
    assert descend_index(bumpy, 1.0, (0.1,), (10,)) == pytest.approx(1.2)


def test_cell_zeniths_of_a_plane_are_its_tilt_and_give_its_index_back():
    cam = synthetic_camera((1024, 1024))
    stride = 100
    z0, tilt = 0.8, np.radians(30.0)
    rows = np.arange(7)
    foot = stride * cam.sensor.pixel_pitch_m * z0 / cam.optics.image_distance_m
    z = z0 + np.tan(tilt) * foot * (rows - 3)[:, None] * np.ones((1, 7))
    theta = script_cell_zeniths(z, stride, cam)
    inner = theta[1:-1, 1:-1]
    # the footprint is taken at each cell's own depth: 30 deg to within the depth's change across the grid
    assert np.allclose(inner[3], tilt, atol=np.radians(0.2))
    assert np.allclose(np.degrees(inner), 30.0, atol=3.0)
    # Eq. S22 as the script solves it recovers the index of a diffuse DoLP of that zenith
    d = dolp_diffuse(np.full(5, tilt), 1.6)
    t = np.full(5, tilt)
    cost = lambda n: abs(float(np.sum(zenith_from_dolp_diffuse(d, n) - t)))
    assert descend_index(cost, 1.05, (0.1, 0.01, 0.001), (10, 20, 20)) == pytest.approx(1.6, abs=1.5e-3)


def test_cell_dolp_is_the_mean_of_each_tile_of_the_whole_grid():
    from em3d_core.reconstruct.surface_index import script_cell_dolp

    d = np.kron(np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]), np.ones((10, 7)))     # 20 x 21, tiles 10 x 7
    d[0, 0] = np.nan                                        # a pixel without a DoLP does not count
    np.testing.assert_allclose(script_cell_dolp(d, (2, 3)), [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    assert np.isnan(script_cell_dolp(np.full((4, 4), np.nan), (1, 1))).all()


def test_imgaussfilt_has_matlabs_filter_size_and_sums_to_one():
    from em3d_core.script_cepstrum import imgaussfilt

    a = np.zeros((41, 41))
    a[20, 20] = 1.0
    k = imgaussfilt(a, (4.7, 1.3))
    rows, cols = np.nonzero(k > 0)
    assert np.ptp(rows) + 1 == 2 * int(np.ceil(2 * 4.7)) + 1 == 21      # MATLAB: 2 ceil(2 sigma) + 1 taps
    assert np.ptp(cols) + 1 == 2 * int(np.ceil(2 * 1.3)) + 1 == 7
    assert np.isclose(k.sum(), 1.0)
    # replicated edges: a constant map stays constant
    np.testing.assert_allclose(imgaussfilt(np.full((5, 3), 2.5), (4.7, 1.3)), 2.5)
