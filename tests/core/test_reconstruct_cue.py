"""Stage 2's later uses (em3d_core.reconstruct.cue) on depth cues of known windows: the improved
method's rescue of texture-starved segments, and each segment's outlier-free prior windows."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.camera import Reconstruction
from em3d_core.reconstruct.cue import prior_windows, rescue_sparse_segments
from recon_synth import cue_windows, plane_depth, synthetic_camera, synthetic_cue, tilted_plane_normal

THRESHOLD, FLOOR, MIN_SNR = 0.35, 0.15, 0.5
CFG = Reconstruction().updated(confidence_threshold=THRESHOLD, cue_rescue_floor=FLOOR, min_texture_snr=MIN_SNR)


@pytest.fixture(scope="module")
def cam():
    cam = synthetic_camera((384, 672))
    assert tuple(c.size for c in cue_windows(cam)) == (6, 12)
    return cam


def _two_segment_cue(cam):
    """A 6 x 12 window grid: segment A (cols 0-5) well textured, segment B (cols 6-11) texture-starved.

    A: every window at 0.9 m passes (confidence 0.8) but a 2 x 2 block of agreeing sub-threshold
    windows (0.25). B: sub-threshold windows (0.25) agreeing on 0.6 m, one passing window on a wrong
    peak (1.15 m), one below the rescue floor (0.1), one sub-threshold window no neighbour agrees with
    (0.75 m), and a textureless top row (SNR 0.1, confidence 0.25).
    """
    raw = np.where(np.arange(12) < 6, 0.9, 0.6) * np.ones((6, 1))
    conf = np.where(np.arange(12) < 6, 0.8, 0.25) * np.ones((6, 1))
    snr = np.full((6, 12), 5.0)
    conf[2:4, 1:3] = 0.25
    raw[1, 8], conf[1, 8] = 1.15, 0.5
    conf[4, 10] = 0.1
    raw[3, 6] = 0.75
    snr[0, 6:] = 0.1
    depth = np.where((conf >= THRESHOLD) & (snr >= MIN_SNR), raw, np.nan)
    regions = [np.arange(12)[None, :].repeat(6, 0) < 6]
    regions.append(~regions[0])
    return synthetic_cue(cam, depth, raw_depth_m=raw, confidence=conf, texture_snr=snr), regions


def test_rescue_changes_only_the_texture_starved_segment(cam):
    cue, (seg_a, seg_b) = _two_segment_cue(cam)
    assert cue.valid[seg_b].sum() == 1          # 1 of B's 30 textured windows passes: starved (< 40 %)
    out = rescue_sparse_segments(cue, [seg_a, seg_b], CFG)
    # A (32 of 36 pass): the threshold alone decides, its agreeing sub-threshold block stays void
    np.testing.assert_array_equal(out.depth_m[seg_a], cue.depth_m[seg_a])
    assert np.isnan(out.depth_m[2:4, 1:3]).all()
    # B: the agreeing sub-threshold windows join at their raw depth; the passing one stays; the one
    # below the floor, the one without an agreeing neighbour and the textureless row stay void
    want = np.full((6, 12), np.nan)
    want[1:, 6:] = 0.6
    want[1, 8] = 1.15
    want[4, 10] = want[3, 6] = np.nan
    np.testing.assert_array_equal(out.depth_m[seg_b], want[seg_b])
    # everything but the depths is the cue's own
    for name in ("raw_depth_m", "confidence", "texture_snr", "centres_v", "centres_u"):
        assert getattr(out, name) is getattr(cue, name)
    assert (out.window_px, out.stride_px, out.threshold) == (cue.window_px, cue.stride_px, cue.threshold)


def test_rescue_leaves_a_well_covered_cue_alone(cam):
    cue, (seg_a, seg_b) = _two_segment_cue(cam)
    out = rescue_sparse_segments(cue, [seg_a], CFG)            # B is no segment: not rescued
    np.testing.assert_array_equal(out.depth_m, cue.depth_m)
    # B as a segment, but with half its textured windows passing (40 % or more): not starved either
    conf = cue.confidence.copy()
    conf[1:, 6:][::2] = 0.8
    covered = synthetic_cue(cam, np.where((conf >= THRESHOLD) & (cue.texture_snr >= MIN_SNR), cue.raw_depth_m, np.nan),
                            raw_depth_m=cue.raw_depth_m, confidence=conf, texture_snr=cue.texture_snr)
    assert covered.valid[seg_b].sum() >= 0.4 * 30
    np.testing.assert_array_equal(rescue_sparse_segments(covered, [seg_a, seg_b], CFG).depth_m, covered.depth_m)


def test_prior_windows_drop_an_isolated_outlier_and_keep_the_rest(cam):
    """Windows of a tilted plane (relief ~5 %); the segment covers frame columns < 264, so windows
    0-3 of each row lie on it (the 5th spans 215-311); one void, one wrong peak (+15 %)."""
    cv, cu = cue_windows(cam)
    (cx, cy), f = cam.principal_point_px, cam.focal_px
    x, y = np.meshgrid((cu - cx) / f, (cv - cy) / f)
    depth = plane_depth(tilted_plane_normal(np.radians(40), 0.6), 0.8, x, y)
    depth[4, 2] = np.nan
    depth[2, 1] *= 1.15
    depth[:, 8] *= 1.5                          # off the segment: never a prior window
    cue = synthetic_cue(cam, depth)
    b = 2
    seg = np.zeros((cam.frame_shape[0] // b, cam.frame_shape[1] // b), bool)
    seg[:, :132] = True
    gi, gj, z = prior_windows(seg, cue, b, CFG)
    want = [(i, j) for i in range(6) for j in range(4) if (i, j) not in ((4, 2), (2, 1))]
    assert sorted(zip(gi.tolist(), gj.tolist())) == want
    np.testing.assert_array_equal(z, depth[gi, gj])
    # without the wrong peak every window on the segment is kept
    clean = depth.copy()
    clean[2, 1] /= 1.15
    gi, gj, _ = prior_windows(seg, synthetic_cue(cam, clean), b, CFG)
    assert len(gi) == len(want) + 1
