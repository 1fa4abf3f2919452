"""Stage 3, segmentation (em3d_core.reconstruct.segmentation), on a 384 px frame (192 px working grid at
binning 2; 6 x 6 cue windows centred at frame pixels 71, 119, ..., 311, i.e. working pixels ~35, 59,
83, 107, 131, 155): a user's mask gives its components, the raw cue's depth levels seed the watershed,
segments without a cue window join their neighbour, and a DoLP discontinuity cuts."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.continuity import dolp_continuity
from em3d_core.reconstruct.segmentation import (depth_edge_band, depth_markers, merge_segments_without_cue,
                                                segment_frame, watershed_edges)
from recon_synth import cue_windows, synthetic_camera, synthetic_cue

B = 2
H = W = 192                                 # working grid
Z1, Z2 = 0.7, 1.1


@pytest.fixture(scope="module")
def cam():
    cam = synthetic_camera((2 * H, 2 * W))
    cv, cu = cue_windows(cam)
    assert cv.size == cu.size == 6
    return cam


def _centres(cam) -> tuple[np.ndarray, np.ndarray]:
    """Working-grid pixels nearest the windows' centres (rows, cols)."""
    cv, cu = cue_windows(cam)
    return np.rint((cv - 0.5) / B).astype(int), np.rint((cu - 0.5) / B).astype(int)


def _flat(cam):
    """A uniform DoLP and S0 over the whole grid, all signal, its (continuous) continuity test."""
    cfg = cam.reconstruction
    signal = np.ones((H, W), bool)
    dolp = np.full((H, W), 0.1)
    factor = cfg.segmentation.dcd_downsample // B
    cont = dolp_continuity(dolp, factor=factor, threshold=cfg.segmentation.gdolp_threshold,
                           dcd_threshold=cfg.segmentation.dcd_threshold_px, valid=signal)
    assert cont.continuous
    return signal, dolp, np.ones((H, W)), cont, factor


# ------------------------------------------------------------------------------------- user mask
@pytest.mark.parametrize("improved", [False, True])
def test_user_mask_components_are_the_segments(cam, improved):
    """A frame-resolution mask: its 8-connected components (a binary mask) or its distinct values (a
    labelled one, touching regions included) become the segments, largest first, each of the size it
    has on the working grid (every other frame pixel), only where there is signal; no merging, even of
    a component without any cue window."""
    signal, dolp, s0, cont, factor = _flat(cam)
    signal[:, 180:] = False                   # no signal in the last columns
    cue = synthetic_cue(cam, np.full((6, 6), Z1))
    binary = np.zeros((2 * H, 2 * W), np.uint8)
    binary[20:120, 30:200] = 1                # 50 x 85 working pixels
    binary[200:300, 250:380] = 1              # 50 x 65, of which 50 x 55 have signal
    binary[340:350, 10:20] = 1                # 5 x 5: no cue window centred on it
    seg = segment_frame(signal, dolp, s0, cont, factor, cue, cam, B, cam.reconstruction, improved=improved,
                        mask=binary)
    sizes = np.bincount(seg.labels.ravel())[1:]
    assert sizes.tolist() == [50 * 85, 50 * 55, 25] and seg.count == 3
    assert (seg.labels[binary[::2, ::2] == 0] == 0).all() and (seg.labels[~signal] == 0).all()
    assert (seg.labels[10:60, 15:100] == 1).all() and (seg.labels[100:150, 125:175] == 2).all()
    # each segment's cue cells: the windows centred on it (segment 3 has none)
    rows, cols = _centres(cam)
    for k, region in enumerate(seg.regions, start=1):
        want = seg.labels[np.ix_(rows, cols)] == k
        np.testing.assert_array_equal(region, want)
    assert not seg.regions[2].any()
    # distinct values: two regions that touch are two segments
    valued = np.zeros((2 * H, 2 * W), np.uint8)
    valued[20:120, 30:200] = 7
    valued[120:220, 30:200] = 3               # touching value 7 along a row
    seg = segment_frame(signal, dolp, s0, cont, factor, cue, cam, B, cam.reconstruction, improved=improved,
                        mask=valued)
    assert seg.count == 2 and np.bincount(seg.labels.ravel())[1:].tolist() == [50 * 85, 50 * 85]
    assert len(np.unique(seg.labels[10:60, 15:100])) == 1 and len(np.unique(seg.labels[60:110, 15:100])) == 1
    assert seg.labels[30, 50] != seg.labels[80, 50]


# ----------------------------------------------------------------------------------- depth levels
def test_depth_markers_seed_one_level_per_depth(cam):
    """Windows at Z1 left of frame column 192, Z2 right of it: two levels, the nearer first. Only the
    cells whose neighbours share their cluster seed (not the columns either side of the step), each a
    square of half a stride (+-6 working pixels) around its centre; one stray window at another depth
    (a wrong cepstrum peak) seeds nothing; two separate clusters at one depth share one level."""
    cv, cu = cue_windows(cam)
    rows, cols = _centres(cam)
    jump = cam.reconstruction.segmentation.depth_jump_rel
    depth = np.where(cu < 192, Z1, Z2) * np.ones((6, 1))
    depth[4, 0] = 1.6                          # stray
    m = depth_markers(synthetic_cue(cam, depth), (H, W), B, jump)
    assert m.max() == 2
    at_centres = m[np.ix_(rows, cols)]
    want = np.array([1, 1, 0, 0, 2, 2])[None, :].repeat(6, 0)
    want[4, 0] = 0                             # the stray window (its neighbours stay interior)
    np.testing.assert_array_equal(at_centres, want)
    for level in (1, 2):
        assert (m == level).sum() == (want == level).sum() * 13 * 13      # squares of 13 x 13, disjoint
    # far from any seeding window centre there is no marker
    far = np.ones((H, W), bool)
    for i, j in zip(*np.nonzero(want)):
        far[rows[i] - 6:rows[i] + 7, cols[j] - 6:cols[j] + 7] = False
    assert (m[far] == 0).all()
    # window columns Z1, void, Z2, Z2, void, Z1: the two separate Z1 clusters are one depth level
    depth = np.array([Z1, np.nan, Z2, Z2, np.nan, Z1]) * np.ones((6, 1))
    m = depth_markers(synthetic_cue(cam, depth), (H, W), B, jump)
    np.testing.assert_array_equal(m[np.ix_(rows, cols)], np.array([1, 0, 2, 2, 0, 1])[None, :].repeat(6, 0))
    # one depth: one level
    assert depth_markers(synthetic_cue(cam, np.full((6, 6), Z1)), (H, W), B, jump).max() == 1


def test_improved_segmentation_follows_the_image_edge_between_two_depths(cam):
    """The watershed from the two depth levels' seeds floods the DoLP/log-S0 edge map: the boundary
    between the segments falls on the S0 step at working column 100 (between the cue windows of the
    two depths, which step at frame column 192 = working 96), not on the cue grid."""
    signal, dolp, s0, cont, factor = _flat(cam)
    s0 = np.where(np.arange(W) < 100, 1.0, 0.4) * np.ones((H, 1))
    cv, cu = cue_windows(cam)
    cue = synthetic_cue(cam, np.where(cu < 192, Z1, Z2) * np.ones((6, 1)))
    cfg = cam.reconstruction
    seg = segment_frame(signal, dolp, s0, cont, factor, cue, cam, B, cfg, improved=True,
                        edges=watershed_edges(dolp, s0, signal))
    assert seg.count == 2
    left, right = seg.labels[:, :100], seg.labels[:, 100:]
    assert len(np.unique(left)) == 1 and len(np.unique(right)) == 1 and left[0, 0] != right[0, 0]
    # the paper method ignores the depth levels: one segment (the DoLP is continuous)
    assert segment_frame(signal, dolp, s0, cont, factor, cue, cam, B, cfg, improved=False).count == 1


def test_a_cue_with_sigmas_cuts_a_step_the_relative_test_bridges_where_the_dolp_says_continuous(cam):
    """A 10 % step (0.7 to 0.77 m) on a frame whose DoLP is continuous: the relative test (3 x 6 % there)
    bridges it, one segment; with the likelihood cue's sigmas (0.5 % per window: 14 combined sigmas) the
    depth levels part, two segments split at the image edge; at 3 % sigma (2.4 combined) one segment."""
    import dataclasses

    signal, dolp, s0, cont, factor = _flat(cam)
    assert cont.continuous
    s0 = np.where(np.arange(W) < 100, 1.0, 0.4) * np.ones((H, 1))
    cv, cu = cue_windows(cam)
    depth = np.where(cu < 192, Z1, 1.1 * Z1) * np.ones((6, 1))
    cue = synthetic_cue(cam, depth)
    cfg = cam.reconstruction
    edges = watershed_edges(dolp, s0, signal)
    assert segment_frame(signal, dolp, s0, cont, factor, cue, cam, B, cfg, improved=True, edges=edges).count == 1
    precise = dataclasses.replace(cue, sigma_m=0.005 * depth, estimator="likelihood")
    seg = segment_frame(signal, dolp, s0, cont, factor, precise, cam, B, cfg, improved=True, edges=edges)
    assert seg.count == 2
    left, right = seg.labels[:, :100], seg.labels[:, 100:]
    assert len(np.unique(left)) == 1 and len(np.unique(right)) == 1 and left[0, 0] != right[0, 0]
    noisy = dataclasses.replace(cue, sigma_m=0.03 * depth, estimator="likelihood")
    assert segment_frame(signal, dolp, s0, cont, factor, noisy, cam, B, cfg, improved=True, edges=edges).count == 1


def test_depth_edge_band_lies_about_a_depth_discontinuity_only(cam):
    """Two segments split at working column 100: completed depths 0.7 / 0.77 m (a step of 14 combined
    sigmas at 0.5 %) give a band of +-4 px about the boundary, on both sides, and nothing elsewhere;
    0.7 / 0.701 m (within the noise) or a cue without sigmas give none."""
    import dataclasses

    from em3d_core.reconstruct.segmentation import Segmentation
    from em3d_core.reconstruct.grid import cell_fractions

    labels = np.where(np.arange(W) < 100, 1, 2).astype(np.int32)[None, :].repeat(H, 0)
    cv, cu = cue_windows(cam)
    depth = np.where(cu < 192, Z1, 1.1 * Z1) * np.ones((6, 1))
    cue = dataclasses.replace(synthetic_cue(cam, depth), sigma_m=0.005 * depth, estimator="likelihood")
    seg = Segmentation(labels, [cell_fractions(labels == k, cue, B, 0.25) > 0.5 for k in (1, 2)])
    completed = np.where(labels == 1, Z1, 1.1 * Z1)
    band = depth_edge_band(seg, completed, cue, 4.0)
    cols = np.nonzero(band.any(axis=0))[0]
    assert band[:, 95:105].all() and cols.min() == 95 and cols.max() == 104
    assert not depth_edge_band(seg, np.where(labels == 1, Z1, 1.001 * Z1), cue, 4.0).any()
    assert not depth_edge_band(seg, completed, synthetic_cue(cam, depth), 4.0).any()


# ---------------------------------------------------------------------------------- without cue
def _three_segments():
    """A (cols < 96), B (cols >= 96) and C, a box over both (rows 70-100, cols 66-112: 30 columns over A's
    area, 16 over B's), drawn over them; C holds the window centres (2, 2) and (2, 3)."""
    labels = np.where(np.arange(W) < 96, 1, 2).astype(np.int32)[None, :].repeat(H, 0)
    labels[70:100, 66:112] = 3
    return labels


def test_segment_without_cue_windows_joins_the_neighbour_it_borders_most(cam):
    labels = _three_segments()
    depth = np.full((6, 6), Z1)
    # with its windows C stays a segment (the labels are those given)
    np.testing.assert_array_equal(merge_segments_without_cue(labels, synthetic_cue(cam, depth), B), labels)
    depth[2, 2] = depth[2, 3] = np.nan
    out = merge_segments_without_cue(labels, synthetic_cue(cam, depth), B)
    c = labels == 3
    assert out.max() == 2 and len(np.unique(out[c])) == 1
    assert (out[c] == out[0, 0]).all()                     # A's label
    # A and B otherwise keep their pixels (A, now the larger, is label 1)
    assert (out[labels == 1] == out[0, 0]).all() and (out[labels == 2] == out[0, -1]).all()
    assert out[0, 0] == 1 and out[0, -1] == 2
    # mirrored (C over 16 of A's columns and 30 of B's): it joins B
    flip = np.where(labels == 3, 3, 3 - labels)[:, ::-1].astype(np.int32)
    depth_f = np.full((6, 6), Z1)
    depth_f[2, 2] = depth_f[2, 3] = np.nan
    out_f = merge_segments_without_cue(flip, synthetic_cue(cam, depth_f), B)
    assert (out_f[flip == 3] == out_f[0, -1]).all()


def test_isolated_segment_without_cue_windows_is_dropped(cam):
    """No neighbour to join (nothing labelled within 2 px): the segment is removed (label 0)."""
    labels = np.zeros((H, W), np.int32)
    labels[:, :96] = 1
    labels[120:170, 120:170] = 2                          # holds window centres (4..5, 4..5)
    depth = np.full((6, 6), Z1)
    depth[4:, 4:] = np.nan
    out = merge_segments_without_cue(labels, synthetic_cue(cam, depth), B)
    assert (out[labels == 2] == 0).all() and (out[labels == 1] == 1).all() and out.max() == 1


# ------------------------------------------------------------------------------- DoLP barriers
@pytest.mark.parametrize("improved", [False, True])
def test_dolp_discontinuity_splits_the_frame_along_its_barrier(cam, improved):
    """A DoLP step on a circle of radius 50 working pixels (0.1 outside, 0.5 inside): the continuity test
    (blocks of 5 working pixels) says discontinuous and the segments are the disc and its surround, each
    right beyond the barrier's band (the regrown cut pixels); on the same grid with a uniform DoLP, one
    segment. (A constant-depth cue: the improved method's markers are one level, so it cuts as the
    paper does.)"""
    cfg = cam.reconstruction
    signal, dolp_flat, s0, _, factor = _flat(cam)
    v, u = np.mgrid[:H, :W]
    r = np.hypot(v - 95.5, u - 95.5)
    dolp = np.where(r < 50, 0.5, 0.1)
    cont = dolp_continuity(dolp, factor=factor, threshold=cfg.segmentation.gdolp_threshold,
                           dcd_threshold=cfg.segmentation.dcd_threshold_px, valid=signal)
    assert not cont.continuous
    cue = synthetic_cue(cam, np.full((6, 6), Z1))
    seg = segment_frame(signal, dolp, s0, cont, factor, cue, cam, B, cfg, improved=improved)
    assert seg.count == 2
    inside, outside = seg.labels[r < 50 - 2 * factor], seg.labels[r > 50 + 2 * factor]
    assert len(np.unique(inside)) == 1 and len(np.unique(outside)) == 1 and inside[0] != outside[0]
    assert inside[0] > 0 and outside[0] > 0
    assert outside[0] == 1                                  # the larger is label 1
    # the boundary itself within the barrier band: disc area right to 10 %
    assert abs((seg.labels == inside[0]).sum() / (np.pi * 50 ** 2) - 1) < 0.1
    flat_cont = dolp_continuity(dolp_flat, factor=factor, valid=signal)
    assert segment_frame(signal, dolp_flat, s0, flat_cont, factor, cue, cam, B, cfg, improved=improved).count == 1
