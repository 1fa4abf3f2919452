"""Stage 7, integration (em3d_core.reconstruct.integration), on the analytic normals of a tilted plane and
of a sphere cap with the completed depth equal to the truth: both methods give the truth's shape (the
relief, depth minus its segment mean) and level; relevel moves a segment's level to its cue windows';
grazing normals lose their weight."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.reconstruct.grid import grid_rays
from em3d_core.reconstruct.integration import grazing_weights, integrate_improved, integrate_paper, relevel
from recon_synth import cue_windows, plane_depth, synthetic_camera, synthetic_cue, tilted_plane_normal

FRAME = (256, 256)
Z0 = 0.8


@pytest.fixture(scope="module")
def cam():
    return synthetic_camera(FRAME)


def _scene(cam, b: int):
    """Working grid of binning ``b``: segment 1 a 30 deg plane through (0, 0, Z0) (left half), segment 2 a
    sphere cap (right half; the camera-facing part within 55 deg of the ray, radius 1.5 x the half's
    width at Z0), each with its true depth and normals (NaN off the segments)."""
    shape = (FRAME[0] // b, FRAME[1] // b)
    x, y, rays = grid_rays(cam, shape, b)
    n_plane = tilted_plane_normal(np.radians(30), 0.7)
    z_plane = plane_depth(n_plane, Z0, x, y)
    j = 3 * shape[1] // 4
    half_width = Z0 * (x[0, -1] - x[0, shape[1] // 2])
    radius = 1.5 * half_width
    centre = rays[shape[0] // 2, j] / rays[shape[0] // 2, j, 2] * (Z0 + radius)
    bq = rays @ centre
    disc = bq ** 2 - (centre @ centre - radius ** 2)
    t = np.where(disc > 0, bq - np.sqrt(np.abs(disc)), np.nan)
    n_sph = (rays * t[..., None] - centre) / radius
    z_sph = t * rays[..., 2]
    cos_zen = -np.sum(n_sph * rays, axis=-1)
    labels = np.zeros(shape, np.int32)
    labels[2:-2, 2:shape[1] // 2 - 2] = 1
    cap = (cos_zen > np.cos(np.radians(55))) & (np.arange(shape[1]) > shape[1] // 2 + 2)
    labels[np.nan_to_num(cap)] = 2
    depth = np.where(labels == 1, z_plane, np.where(labels == 2, z_sph, np.nan))
    normals = np.where((labels == 1)[..., None], np.broadcast_to(n_plane, rays.shape), n_sph)
    normals[labels == 0] = np.nan
    return labels, depth, normals


def _shape_and_level(out, truth, seg):
    """Relief RMSE / relief std, and |level error| / level, of one segment."""
    r_out, r_true = out[seg] - out[seg].mean(), truth[seg] - truth[seg].mean()
    return (float(np.sqrt(np.mean((r_out - r_true) ** 2)) / r_true.std()),
            float(abs(out[seg].mean() - truth[seg].mean()) / truth[seg].mean()))


# measured (256 px frame; relief RMSE / relief std, relative level error): paper (b = 1) plane
# 0.0027 / 0, sphere cap 0.0038 / 1e-16; improved (b = 2, solve grid 2x coarser) plane 0.0030 / 2.2e-6,
# sphere cap 0.0125 / 1.2e-6 (the coarse grid's border cells and the bilinear upsampling)
@pytest.mark.parametrize("method, bounds, level", [("paper", {1: 0.01, 2: 0.015}, 1e-12),
                                                   ("improved", {1: 0.01, 2: 0.03}, 1e-5)])
def test_integration_of_true_normals_gives_the_true_shape_and_level(cam, method, bounds, level):
    b = 1 if method == "paper" else 2
    labels, truth, normals = _scene(cam, b)
    solvable = labels > 0
    cfg = cam.reconstruction
    if method == "paper":
        out = integrate_paper(normals, truth, labels, solvable, cam, b)
    else:
        lam = np.broadcast_to(float(cfg.integration.prior_weight), labels.shape)
        out = integrate_improved(normals, truth, labels, solvable, cam, b, cfg, lam)
    assert np.isfinite(out[solvable]).all() and np.isnan(out[~solvable]).all()
    for k, bound in bounds.items():
        seg = labels == k
        shape_err, level_err = _shape_and_level(out, truth, seg)
        assert truth[seg].std() > 5e-4                 # relief std: plane 1.4 mm, sphere cap 0.7 mm
        assert shape_err < bound, (k, shape_err)
        assert level_err < level, (k, level_err)
    # the level follows the completed depth: 2 % farther, 2 % farther (Eq. S23's mean / the prior)
    if method == "paper":
        far = integrate_paper(normals, 1.02 * truth, labels, solvable, cam, b)
    else:
        far = integrate_improved(normals, 1.02 * truth, labels, solvable, cam, b, cfg, lam)
    for k in bounds:
        seg = labels == k
        assert abs(far[seg].mean() / out[seg].mean() - 1.02) < 1e-4


def test_the_normals_not_the_completed_depth_give_the_shape(cam):
    """A flat completed depth (each segment's mean): Eq. S23 takes only its mean, the same relief; the
    improved method's prior is weak (``prior_weight``): the relief is still the normals' but for a few
    per cent (measured: plane 0.033, sphere cap 0.017 of the relief std; 1 would be flat)."""
    b = 2
    labels, truth, normals = _scene(cam, b)
    flat = truth.copy()
    for k in (1, 2):
        flat[labels == k] = truth[labels == k].mean()
    cfg = cam.reconstruction
    lam = np.broadcast_to(float(cfg.integration.prior_weight), labels.shape)
    solvable = labels > 0
    np.testing.assert_allclose(integrate_paper(normals, flat, labels, solvable, cam, b),
                               integrate_paper(normals, truth, labels, solvable, cam, b), rtol=1e-13)
    out = integrate_improved(normals, flat, labels, solvable, cam, b, cfg, lam)
    for k in (1, 2):
        shape_err, level_err = _shape_and_level(out, truth, labels == k)
        assert shape_err < 0.06 and level_err < 1e-4, (k, shape_err, level_err)


def test_relevel_sets_the_median_cue_to_surface_log_ratio_to_zero(cam):
    """Two segments of a tilted plane, integrated 3 % too far and 2 % too near, against a cue holding the
    plane's depth at its window centres: relevel scales each segment (one factor: the shape is kept)
    so that the median log ratio of the windows on it to the surface at their centres is zero; a
    segment with fewer than three windows wholly on it keeps its level."""
    big = synthetic_camera((384, 384))
    b = 2
    shape = (192, 192)
    x, y, _ = grid_rays(big, shape, b)
    n = tilted_plane_normal(np.radians(35), -0.4)
    truth = plane_depth(n, Z0, x, y)
    labels = np.zeros(shape, np.int32)
    labels[:, :96] = 1
    labels[:120, 96:] = 2
    labels[130:180, 120:180] = 3                  # one window wholly on it: fewer than three
    depth = truth * np.select([labels == 1, labels == 2, labels == 3], [1.03, 0.98, 1.05], np.nan)
    cv, cu = cue_windows(big)
    (cx, cy), f = big.principal_point_px, big.focal_px
    xc, yc = np.meshgrid((cu - cx) / f, (cv - cy) / f)
    cue_depth = plane_depth(n, Z0, xc, yc)
    cue_depth[2, 0] *= 1.015                     # one window 1.5 % off, within the outlier tests' 2 %:
    cue_depth[3, 1] *= 1.012                     # the median ignores them (a mean would move 0.2 %)
    cue = synthetic_cue(big, cue_depth)
    out = relevel(depth, labels, cue, b, big.reconstruction)
    for k in (1, 2):
        seg = labels == k
        ratio = out[seg] / depth[seg]
        assert np.ptp(ratio) < 1e-12                                    # one scale per segment
        np.testing.assert_allclose(out[seg], truth[seg], rtol=1e-4)     # the plane's level
        # the windows wholly on the segment, sampled at their nearest working pixel
        iv, iu = np.rint((cv - 0.5) / b).astype(int), np.rint((cu - 0.5) / b).astype(int)
        on = np.array([[labels[max(i - 24, 0):i + 24, max(j - 24, 0):j + 24].min() == k and
                        labels[max(i - 24, 0):i + 24, max(j - 24, 0):j + 24].max() == k for j in iu] for i in iv])
        assert on.sum() >= 3
        log_ratio = np.log(cue.depth_m[on]) - np.log(out[np.ix_(iv, iu)][on])
        assert abs(np.median(log_ratio)) < 1e-4
    np.testing.assert_array_equal(out[labels == 3], depth[labels == 3])
    assert np.isnan(out[labels == 0]).all()


def test_grazing_weights_fall_from_one_at_60_deg_to_nothing_at_85():
    deg = np.array([0.0, 30.0, 59.9, 60.0, 72.0, 80.0, 85.0, 88.0])
    w = grazing_weights(np.cos(np.radians(deg)))
    np.testing.assert_allclose(w[:4], 1.0, atol=1.01e-3)
    np.testing.assert_allclose(w[6:], 0.0, atol=1.01e-3)
    assert np.all(np.diff(w) <= 0) and w[4] > w[5] > w[6]
    # linear in cos between: half weight half way in cos
    mid = 0.5 * (np.cos(np.radians(60)) + np.cos(np.radians(85)))
    assert abs(float(grazing_weights(mid)) - 0.5) < 2e-3
