"""Segmentation (em3d_core.segmentation): regions cut by a barrier, user masks, depth clusters and the
watershed on image edges, each against regions whose pixels are known by construction."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.segmentation import (depth_clusters, depth_levels, segment, segments_from_mask, upsample_nearest,
                                    watershed_segments)


def _sizes(lab: np.ndarray) -> list[int]:
    """Pixel count of labels 1..K, in label order."""
    return np.bincount(lab.ravel(), minlength=lab.max() + 1)[1:].tolist()


# ------------------------------------------------------------------------------------------ segment
def test_two_regions_across_a_barrier_are_two_segments_with_their_pixel_counts():
    sig = np.ones((40, 60), bool)
    barrier = np.zeros((40, 60), bool)
    barrier[:, 20] = True                                        # left 40 x 20, right 40 x 39
    lab = segment(sig, barrier, min_px=50, regrow_px=0)
    assert lab.dtype == np.int32
    assert _sizes(lab) == [40 * 39, 40 * 20]                     # largest first
    assert (lab[:, 21:] == 1).all() and (lab[:, :20] == 2).all() and (lab[:, 20] == 0).all()
    # regrown: the cut column goes back to a neighbour, every signal pixel is labelled
    grown = segment(sig, barrier, min_px=50, regrow_px=1)
    assert (grown > 0).all() and grown.max() == 2
    assert (grown[:, 21:] == 1).all() and (grown[:, :20] == 2).all()


def test_a_wide_barrier_is_given_back_only_within_regrow_px():
    sig = np.ones((30, 70), bool)
    barrier = np.zeros((30, 70), bool)
    barrier[:, 30:40] = True                                     # 10 columns wide
    lab = segment(sig, barrier, min_px=10, regrow_px=3)
    # columns 30..32 are within 3 px of the left region, 37..39 of the right; 33..36 stay cut
    assert (lab[:, :33] == lab[0, 0]).all() and (lab[:, 37:] == lab[0, 69]).all()
    assert (lab[:, 33:37] == 0).all()
    assert lab[0, 0] != lab[0, 69] and lab.max() == 2


def test_segments_below_min_px_are_dropped_and_not_regrown_from_afar():
    sig = np.zeros((60, 60), bool)
    sig[5:35, 5:35] = True                                      # 900 px
    sig[50:55, 50:55] = True                                    # 25 px island, far from the rest
    lab = segment(sig, np.zeros_like(sig), min_px=100, regrow_px=5)
    assert _sizes(lab) == [900]
    assert (lab[50:55, 50:55] == 0).all()
    kept = segment(sig, np.zeros_like(sig), min_px=25, regrow_px=5)
    assert _sizes(kept) == [900, 25]                            # at min_px exactly: kept


def test_no_signal_pixel_is_labelled_and_no_region_gives_all_zero():
    sig = np.zeros((40, 40), bool)
    sig[:, :15] = True
    lab = segment(sig, np.zeros_like(sig), min_px=10, regrow_px=12)
    assert (lab[:, 15:] == 0).all() and (lab[:, :15] == 1).all()   # regrowth never leaves the signal
    none = segment(sig, np.zeros_like(sig), min_px=10_000)
    assert none.shape == sig.shape and not none.any()


def test_labels_are_ordered_by_size_ties_in_scan_order():
    sig = np.zeros((40, 100), bool)
    sig[2:12, 2:12] = True                                      # 100 px, first in scan order
    sig[2:22, 30:45] = True                                     # 300 px
    sig[2:12, 60:80] = True                                     # 200 px
    sig[25:35, 2:12] = True                                     # 100 px, a tie with the first, later
    lab = segment(sig, np.zeros_like(sig), min_px=1, regrow_px=0)
    assert _sizes(lab) == [300, 200, 100, 100]
    assert lab[10, 35] == 1 and lab[5, 70] == 2 and lab[5, 5] == 3 and lab[30, 5] == 4


# -------------------------------------------------------------------------------- segments_from_mask
def test_user_mask_components_and_values():
    m = np.zeros((40, 40), np.uint8)
    m[2:10, 2:10] = 255                                         # 64 px
    m[20:30, 20:35] = 255                                       # 150 px
    lab = segments_from_mask(m)
    assert _sizes(lab) == [150, 64] and lab[25, 25] == 1 and lab[5, 5] == 2
    m[20:30, 20:35] = 128                                       # two values: one segment each
    assert _sizes(segments_from_mask(m)) == [150, 64]


def test_user_mask_distinct_values_split_touching_regions():
    m = np.zeros((20, 20), np.uint8)
    m[:, :8] = 50                                               # 160 px
    m[:, 8:12] = 200                                            # 80 px, touching the first
    lab = segments_from_mask(m)
    assert _sizes(lab) == [160, 80] and (lab[:, :8] == 1).all() and (lab[:, 8:12] == 2).all()
    assert (lab[:, 12:] == 0).all()


def test_user_mask_of_one_value_is_8_connected_and_min_px_drops():
    m = np.zeros((20, 20), bool)
    m[2:6, 2:6] = True                                          # 16 px
    m[6:10, 6:10] = True                                        # 16 px, touching the first at a corner
    m[15:17, 15:17] = True                                      # 4 px
    assert _sizes(segments_from_mask(m)) == [32, 4]
    assert _sizes(segments_from_mask(m, min_px=5)) == [32]


# -------------------------------------------------------------------------------- upsample_nearest
@pytest.mark.parametrize("shape", [(6, 8), (7, 9), (8, 11)])
def test_upsample_nearest_repeats_cells_and_pads_with_the_edge(shape):
    small = np.arange(12).reshape(3, 4)
    big = upsample_nearest(small, 2, shape)
    assert big.shape == shape
    v, u = np.mgrid[:shape[0], :shape[1]]
    np.testing.assert_array_equal(big, small[np.minimum(v // 2, 2), np.minimum(u // 2, 3)])


# ---------------------------------------------------------------------------------- depth_clusters
def test_depth_clusters_split_two_depths():
    z = np.full((6, 8), 0.8)
    z[:, 4:] = 0.6
    z[2, 1] = np.nan
    lab = depth_clusters(z, rel=0.05)
    assert lab.max() == 2 and lab[2, 1] == 0
    assert len(np.unique(lab[:, :4][np.isfinite(z[:, :4])])) == 1 and (lab[:, 4:] != lab[0, 0]).all()
    assert _sizes(lab) == [24, 23]                              # the hole makes the left one smaller


def test_depth_clusters_chain_a_gradual_slope_but_cut_a_step_above_rel():
    z = np.tile(np.linspace(0.5, 1.0, 20), (5, 1))             # neighbours differ by < 6 %
    assert depth_clusters(z, rel=0.06).max() == 1
    step = z.copy()
    step[:, 12:] *= 1.07                                        # a 7 % step between columns 11 and 12
    lab = depth_clusters(step, rel=0.06)
    assert lab.max() == 2 and _sizes(lab) == [60, 40]
    assert (lab[:, :12] == 1).all() and (lab[:, 12:] == 2).all()


def test_depth_levels_cut_gaps_beyond_the_noise_and_never_a_continuous_range():
    """Two depths 16 % apart at 0.7 % sigma (16 combined sigmas): two levels, nearer first, wherever the
    cells lie; a 40 % range of depths filled by cells (a slanted plane) at 0.3 % sigma: one level; a
    stray cell in the gap: in no level; the same step at 5 % sigma (2.3 combined sigmas): one level."""
    rng = np.random.default_rng(0)
    z = np.where(rng.random((8, 8)) < 0.5, 0.6, 0.7) * (1 + 0.003 * rng.standard_normal((8, 8)))
    lv = depth_levels(z, 0.007 * z)
    assert lv.max() == 2 and np.all(lv[z < 0.65] == 1) and np.all(lv[z > 0.65] == 2)
    ramp = np.linspace(0.6, 0.84, 64).reshape(8, 8)
    assert depth_levels(ramp, 0.003 * ramp).max() == 1
    stray = z.copy()
    stray[0, 0] = 0.65
    lv = depth_levels(stray, 0.007 * stray)
    assert lv[0, 0] == 0 and lv.max() == 2
    assert depth_levels(z, 0.05 * z).max() == 1
    voids = z.copy()
    voids[::2] = np.nan
    assert np.all(depth_levels(voids, 0.007 * voids)[::2] == 0)


def test_depth_clusters_link_only_4_neighbours():
    z = np.full((4, 4), np.nan)
    z[0, 0] = z[1, 1] = 0.7                                     # diagonal: two clusters
    assert _sizes(depth_clusters(z)) == [1, 1]


# ------------------------------------------------------------------------------ watershed_segments
def test_watershed_follows_the_edge_between_markers():
    edges = np.zeros((50, 60))
    edges[:, 37] = 10.0                                        # a ridge at column 37
    markers = np.zeros((50, 60), np.int32)
    markers[20:25, 5:10] = 1
    markers[20:25, 50:55] = 2
    lab = watershed_segments(markers, edges, np.ones((50, 60), bool), min_px=10)
    assert (lab[:, :37] == lab[22, 7]).all() and (lab[:, 38:] == lab[22, 52]).all()
    assert lab[22, 7] == 1 and lab[22, 52] == 2                # the left region is the larger


def test_watershed_stays_on_signal_and_drops_small_regions():
    edges = np.zeros((40, 40))
    edges[:, 30] = 10.0
    sig = np.ones((40, 40), bool)
    sig[:, :5] = False
    markers = np.zeros((40, 40), np.int32)
    markers[10, 10] = 1
    markers[10, 35] = 2                                         # its basin: columns 31..39 (+ the ridge), <= 400 px
    lab = watershed_segments(markers, edges, sig, min_px=500)
    assert (lab[:, :5] == 0).all()
    assert (lab[:, 31:] == 0).all()                             # below min_px: dropped
    assert lab.max() == 1 and (lab[:, 5:30] == 1).all()
