"""The truth of depth discontinuities against analytic scenes seen through a pinhole, and the boundary score
against label maps whose boundaries are known."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.boundaries import MIN_GAP_REL, boundary_score, label_boundaries, truth_boundaries

H = W = 64
F_PX = 300.0            # a wide field (12 deg across 64 px): per-pixel depth changes well above MIN_GAP_REL


def _rays(h=H, w=W, f=F_PX):
    """x = X/Z, y = Y/Z of each pixel centre (principal point at the centre)."""
    v, u = np.mgrid[0:h, 0:w].astype(float)
    return (u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f


def _plane(n, d, h=H, w=W, f=F_PX):
    """Z of the plane n . X = d (camera frame, metres) along each pixel's ray."""
    x, y = _rays(h, w, f)
    return d / (n[0] * x + n[1] * y + n[2])


def _tilted(tilt_deg, z0=0.6, axis="y"):
    """A plane through (0, 0, z0) turned by ``tilt_deg`` about the y (or x) axis."""
    t = np.radians(tilt_deg)
    n = (np.sin(t), 0.0, np.cos(t)) if axis == "y" else (0.0, np.sin(t), np.cos(t))
    return _plane(n, n[2] * z0)


def _sphere(centre, radius, h=H, w=W, f=F_PX):
    """Z of the front of a sphere along each ray (NaN where the ray misses it)."""
    x, y = _rays(h, w, f)
    d = np.stack([x, y, np.ones_like(x)], -1)
    c = np.asarray(centre, float)
    b = d @ c
    dd = np.sum(d * d, -1)
    disc = b * b - dd * (c @ c - radius ** 2)
    with np.errstate(invalid="ignore"):
        t = (b - np.sqrt(disc)) / dd
    return np.where(disc >= 0, t, np.nan)


def _ids(*regions):
    """Object ids: 0 everywhere, then k + 1 where the k-th region is true."""
    out = np.zeros((H, W), int)
    for k, r in enumerate(regions):
        out[r] = k + 1
    return out


def _neighbours_differ(ids):
    """Both pixels of every 4-neighbour pair of different ids (the expected occlusion line)."""
    out = np.zeros(ids.shape, bool)
    d = ids[:, 1:] != ids[:, :-1]
    out[:, 1:] |= d
    out[:, :-1] |= d
    d = ids[1:] != ids[:-1]
    out[1:] |= d
    out[:-1] |= d
    return out


# ------------------------------------------------------------------------------------------ truth
def test_a_frontal_plane_has_no_boundary():
    z = _plane((0.0, 0.0, 1.0), 0.6)
    assert not truth_boundaries(z, np.zeros(z.shape, int)).any()


@pytest.mark.parametrize("tilt_deg", [20.0, 45.0, 60.0, 75.0, 80.0])
@pytest.mark.parametrize("axis", ["x", "y"])
def test_a_tilted_plane_has_no_boundary_however_steep(tilt_deg, axis):
    z = _tilted(tilt_deg, axis=axis)
    rel = np.abs(np.diff(z, axis=1 if axis == "y" else 0)) / np.max(z)
    if tilt_deg >= 60.0:      # the per-pixel depth change is far above the gap threshold: only the slope rule holds
        assert rel.min() > 2 * MIN_GAP_REL
    assert not truth_boundaries(z, np.zeros(z.shape, int)).any()


@pytest.mark.parametrize("height_m", [0.005, 0.02, 0.1])
@pytest.mark.parametrize("tilt_deg", [0.0, 30.0])
def test_a_step_is_a_boundary_exactly_on_its_line(height_m, tilt_deg):
    # the right part (u >= 40) stands height_m nearer, on a plane that may be tilted (30 deg: 1.2 mm per
    # pixel at this wide field, so even the 5 mm step is over SLOPE_FACTOR times the slope); one object
    z = _tilted(tilt_deg)
    z[:, 40:] -= height_m
    b = truth_boundaries(z, np.zeros(z.shape, int))
    expected = np.zeros(z.shape, bool)
    expected[:, 39:41] = True
    np.testing.assert_array_equal(b, expected)


def test_a_step_below_the_gap_threshold_is_no_boundary():
    z = _plane((0.0, 0.0, 1.0), 0.6)
    z[:, 40:] -= 0.5 * MIN_GAP_REL * 0.6
    assert not truth_boundaries(z, np.zeros(z.shape, int)).any()


def test_two_touching_boxes_at_equal_depth_are_no_boundary():
    # two objects side by side on one (tilted) plane: the id changes, the depth does not jump
    z = _tilted(40.0)
    ids = np.where(np.arange(W)[None, :] < 30, 0, 1) * np.ones((H, 1), int)
    assert not truth_boundaries(z, ids).any()


def test_a_disc_before_a_wall_is_a_circle():
    x, y = _rays()
    r_px = 20.0
    inside = np.hypot(x, y) * F_PX < r_px
    z = np.where(inside, 0.55, _plane((0.0, 0.0, 1.0), 0.6))
    ids = _ids(inside)
    b = truth_boundaries(z, ids)
    np.testing.assert_array_equal(b, _neighbours_differ(ids))
    dist = np.hypot(x, y)[b] * F_PX
    assert np.all(np.abs(dist - r_px) < 1.5)          # within a pixel (and a half diagonal) of the circle


def test_a_sphere_against_nothing_has_no_boundary_and_before_a_wall_a_circle():
    zs = _sphere((0.0, 0.0, 0.6), 0.03)              # 30 px across at this focal length
    on = np.isfinite(zs)
    assert 12 < np.sqrt(on.sum() / np.pi) < 18
    # alone: its limb (steep, but a smooth surface) is no step, its silhouette against nothing is not scored
    assert not truth_boundaries(zs, np.where(on, 0, -1)).any()
    # before a wall: exactly the pixels where the id changes
    wall = _plane((0.0, 0.0, 1.0), 0.7)
    z = np.where(on, zs, wall)
    ids = _ids(on)
    np.testing.assert_array_equal(truth_boundaries(z, ids), _neighbours_differ(ids))


def test_only_pairs_touching_a_scored_object_count():
    x, y = _rays()
    inside = np.hypot(x, y) * F_PX < 20.0
    z = np.where(inside, 0.55, 0.6)
    ids = _ids(inside)
    assert truth_boundaries(z, ids, scored=ids == 1).any()            # the disc scored: its contour counts
    assert truth_boundaries(z, ids, scored=ids == 0).any()            # the wall scored: the same contour
    assert not truth_boundaries(z, ids, scored=np.zeros(z.shape, bool)).any()


# ------------------------------------------------------------------------------------------ score
def _disc_scene():
    x, y = _rays()
    inside = np.hypot(x, y) * F_PX < 20.0
    z = np.where(inside, 0.55, 0.6)
    return z, _ids(inside)


def test_labels_equal_to_the_objects_score_one():
    z, ids = _disc_scene()
    s = boundary_score(label_boundaries(ids + 1), truth_boundaries(z, ids))
    assert s["precision"] == 1.0 and s["recall"] == 1.0 and s["f_score"] == 1.0
    assert s["n_truth_px"] == s["n_detected_px"] > 100


@pytest.mark.parametrize("shift, f_score", [(1, 1.0), (2, 1.0), (5, 0.0)])
def test_a_shifted_label_boundary_scores_by_the_tolerance(shift, f_score):
    z = _plane((0.0, 0.0, 1.0), 0.6)
    z[:, 32:] -= 0.02
    truth = truth_boundaries(z, np.zeros(z.shape, int))
    labels = np.where(np.arange(W)[None, :] < 32 + shift, 1, 2) * np.ones((H, 1), int)
    s = boundary_score(label_boundaries(labels), truth)
    assert s["f_score"] == f_score and s["precision"] == f_score and s["recall"] == f_score


def test_a_spurious_cut_on_a_plane_has_precision_zero_and_no_recall():
    z = _tilted(30.0)
    labels = np.where(np.arange(W)[None, :] < 20, 1, 2) * np.ones((H, 1), int)
    s = boundary_score(label_boundaries(labels), truth_boundaries(z, np.zeros(z.shape, int)))
    assert s["precision"] == 0.0 and np.isnan(s["recall"]) and np.isnan(s["f_score"])
    assert s["n_truth_px"] == 0 and s["n_detected_px"] == 2 * H


def test_no_cut_on_a_plane_is_precise_and_a_missed_step_has_no_recall():
    z = _tilted(30.0)
    one = np.ones(z.shape, int)
    s = boundary_score(label_boundaries(one), truth_boundaries(z, np.zeros(z.shape, int)))
    assert s["precision"] == 1.0 and np.isnan(s["recall"]) and s["n_detected_px"] == 0
    z[:, 40:] -= 0.02
    s = boundary_score(label_boundaries(one), truth_boundaries(z, np.zeros(z.shape, int)))
    assert s["recall"] == 0.0 and s["f_score"] == 0.0 and s["n_truth_px"] == 2 * H


def test_unlabelled_pixels_and_unjudged_pairs_are_no_detection():
    z, ids = _disc_scene()
    # the disc labelled, the wall not (0 and -1 both mean none): no pair of two labels, nothing detected
    for none in (0, -1):
        assert not label_boundaries(np.where(ids == 1, 1, none)).any()
    # a cut through pixels without a surface on one side is not judged
    labels = np.where(np.arange(W)[None, :] < 20, 1, 2) * np.ones((H, 1), int)
    surface = np.arange(W)[None, :] >= 20 * np.ones((H, 1), int)
    assert not label_boundaries(labels, surface).any()
    assert label_boundaries(labels, np.ones(z.shape, bool)).sum() == 2 * H


def test_a_riser_of_one_pixel_is_part_of_the_step_and_a_wide_one_a_continuous_surface():
    # a block's front face (0.6 m, columns < 30) and the wall (0.7 m) with the block's riser between:
    # one pixel wide, the jump goes through it; ten pixels wide (a steep but followed surface), none
    z = np.full((H, W), 0.7)
    z[:, :30] = 0.6
    ids = np.where(np.arange(W)[None, :] < 31, 0, 1) * np.ones((H, 1), int)
    one = z.copy()
    one[:, 30] = 0.65
    b = truth_boundaries(one, ids)
    assert b[:, 29:31].all() and b.sum() == 2 * H
    wide = z.copy()
    ids_wide = np.where(np.arange(W)[None, :] < 40, 0, 1) * np.ones((H, 1), int)
    wide[:, 30:40] = 1.0 / np.linspace(1 / 0.6, 1 / 0.7, 12)[1:-1]      # 1/Z linear: a plane, seen obliquely
    assert not truth_boundaries(wide, ids_wide).any()
