"""Stage 4, completion (em3d_core.reconstruct.completion), on a two-segment label map and depth cues of
known windows: each segment is completed from its own windows only, and counts them."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.reconstruct.completion import complete_segments
from em3d_core.reconstruct.grid import cell_coords
from em3d_core.reconstruct.segmentation import Segmentation
from recon_synth import cue_windows, synthetic_camera, synthetic_cue

B = 2
Z1, Z2 = 0.7, 1.1


@pytest.fixture(scope="module")
def scene():
    """A 384 px frame (192 px working grid, 6 x 6 windows at frame pixels 71, 119, ..., 311): segment 1
    left of frame column 192, segment 2 right of it, rows above frame row 20 in none. Windows 0-2 of
    each row are centred on segment 1 and 3-5 on segment 2; of those, windows 0-1 and 4-5 lie wholly
    on their segment (window 2 spans frame columns 119-215, window 3 167-263)."""
    cam = synthetic_camera((384, 384))
    cv, cu = cue_windows(cam)
    assert cv.size == cu.size == 6
    h, w = 192, 192
    labels = np.where(np.arange(w) < 96, 1, 2).astype(np.int32)[None, :].repeat(h, 0)
    labels[:10] = 0
    left = (cu < 192)[None, :].repeat(6, 0)
    seg = Segmentation(labels, [left, ~left])
    rv, ru = cell_coords(synthetic_cue(cam, np.zeros((6, 6))), (h, w), B)
    return cam, seg, rv, ru


def _two_depths(voids=((1, 0), (3, 4))):
    d = np.where(np.arange(6) < 3, Z1, Z2) * np.ones((6, 1))
    for ij in voids:
        d[ij] = np.nan
    return d


@pytest.mark.parametrize("improved, counts", [(False, {1: 17, 2: 17}), (True, {1: 11, 2: 11})])
def test_each_segment_gets_its_own_constant_depth_and_counts_its_windows(scene, improved, counts):
    """Paper: every window centred on the segment counts; improved: only those wholly on it (where it
    has any). One void in each segment is filled; nothing leaks across the border between them."""
    cam, seg, rv, ru = scene
    cue = synthetic_cue(cam, _two_depths())
    out = complete_segments(seg, cue, rv, ru, B, cam.reconstruction, improved=improved)
    assert out.windows == counts
    np.testing.assert_allclose(out.depth[seg.labels == 1], Z1, rtol=1e-14)
    np.testing.assert_allclose(out.depth[seg.labels == 2], Z2, rtol=1e-14)
    assert np.isnan(out.depth[seg.labels == 0]).all()


@pytest.mark.parametrize("improved", [False, True])
def test_completed_depth_stays_within_the_segments_own_windows(scene, rng, improved):
    """Void filling (neighbour averages), the normalized Gaussian and bilinear interpolation are all
    weighted averages: every completed pixel of a segment lies between the smallest and the largest
    of its own windows' depths, whatever the other segment holds."""
    cam, seg, rv, ru = scene
    j = np.arange(6)
    d = np.where(j < 3, Z1, Z2) * (1 + 0.02 * rng.random((6, 6)))
    d[2, 1] = d[4, 4] = np.nan
    out = complete_segments(seg, synthetic_cue(cam, d), rv, ru, B, cam.reconstruction, improved=improved)
    for k, region in enumerate(seg.regions, start=1):
        own = d[region & np.isfinite(d)]
        zk = out.depth[seg.labels == k]
        assert np.isfinite(zk).all() and zk.min() >= own.min() and zk.max() <= own.max()
        assert np.ptp(zk) > 0.1 * np.ptp(own)               # not one constant: the windows vary


def _starved_segment_2(textured: bool):
    """Segment 2 with no window above the threshold: its windows' raw depths at 2.0 m with confidence
    0.1, but three textured ones within 85 % of the best (0.30, 0.29, 0.28 at 1.00, 1.02, 1.04 m) and
    a more confident one without texture (0.31 at 3.0 m, SNR 0.1)."""
    depth = _two_depths(voids=())
    raw = depth.copy()
    conf = np.full((6, 6), 0.8)
    snr = np.full((6, 6), 5.0 if textured else 0.1)
    snr[:, :3] = 5.0
    depth[:, 3:] = np.nan
    raw[:, 3:], conf[:, 3:] = 2.0, 0.1
    for (i, j), z, c in zip([(0, 4), (2, 5), (5, 3)], [1.0, 1.02, 1.04], [0.30, 0.29, 0.28]):
        raw[i, j], conf[i, j] = z, c
    raw[3, 4], conf[3, 4], snr[3, 4] = 3.0, 0.31, 0.1
    return depth, raw, conf, snr


@pytest.mark.parametrize("improved", [False, True])
def test_segment_without_valid_windows_takes_the_median_of_its_best_textured_ones(scene, improved):
    cam, seg, rv, ru = scene
    depth, raw, conf, snr = _starved_segment_2(textured=True)
    cue = synthetic_cue(cam, depth, raw_depth_m=raw, confidence=conf, texture_snr=snr)
    out = complete_segments(seg, cue, rv, ru, B, cam.reconstruction, improved=improved)
    assert out.windows[2] == 0 and out.windows[1] == (12 if improved else 18)
    assert np.all(out.depth[seg.labels == 2] == 1.02)           # median of 1.00, 1.02, 1.04: a constant
    np.testing.assert_allclose(out.depth[seg.labels == 1], Z1, rtol=1e-14)


def test_segment_without_any_textured_window_stays_without_depth(scene):
    cam, seg, rv, ru = scene
    depth, raw, conf, snr = _starved_segment_2(textured=False)
    cue = synthetic_cue(cam, depth, raw_depth_m=raw, confidence=conf, texture_snr=snr)
    out = complete_segments(seg, cue, rv, ru, B, cam.reconstruction, improved=False)
    assert out.windows == {1: 18, 2: 0}
    assert np.isnan(out.depth[seg.labels == 2]).all()
    np.testing.assert_allclose(out.depth[seg.labels == 1], Z1, rtol=1e-14)
