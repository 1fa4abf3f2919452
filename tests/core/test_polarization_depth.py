"""Joint log depth and azimuth sign from polarization with a sparse, noisy depth prior (analytic surfaces)."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.polarization_depth import solve_signed_depth
from em3d_core.sfp import angles_from_normals, dolp_diffuse


def _grid(h=96, w=96, f=900.0):
    v, u = np.mgrid[0:h, 0:w]
    x, y = (u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f
    d = np.stack([x, y, np.ones_like(x)], -1)
    return x, y, d / np.linalg.norm(d, axis=-1, keepdims=True), f


def _sphere(x, y, d, centre=(0.0, 0.0, 1.0), radius=0.04):
    c = np.array(centre)
    b = d @ c
    disc = b ** 2 - (c @ c - radius ** 2)
    t = np.where(disc > 0, b - np.sqrt(np.abs(disc)), np.nan)
    P = d * t[..., None]
    return P[..., 2], (P - c) / radius, disc > 0


def _prior(z, rng, step=12, noise=0.002):
    r, c = np.mgrid[6:z.shape[0]:step, 6:z.shape[1]:step]
    r, c = r.ravel(), c.ravel()
    ok = np.isfinite(z[r, c])
    r, c = r[ok], c[ok]
    zz = z[r, c] * (1 + rng.normal(0, noise, r.size))
    return (r.astype(float), c.astype(float)), np.log(zz), np.full(r.size, 1 / noise ** 2)


def _polarization(n, d, n_s):
    theta, phi = angles_from_normals(n, view_dirs=d)
    return dolp_diffuse(np.clip(theta, 0, np.radians(89)), n_s), np.mod(phi, np.pi), theta, phi


@pytest.mark.parametrize("convexity", [0.0, 0.1])
def test_sphere_sign_and_shape(rng, convexity):
    x, y, d, f = _grid()
    z, n, hit = _sphere(x, y, d)
    inner = hit & (np.hypot(x, y) < 0.8 * 0.04)          # the limb (grazing, clipped zenith) aside
    dolp, aolp, theta, phi = _polarization(np.where(hit[..., None], n, [0, 0, -1]), d, 1.5)
    rc, lz, wt = _prior(np.where(inner, z, np.nan), rng)
    res = solve_signed_depth(inner, dolp, aolp, x, y, f, n_s=1.5, prior_rc=rc, prior_log_depth=lz,
                             prior_weight=wt, convexity_weight=convexity)
    sel = inner & (theta > np.radians(5))
    chosen = np.where(res.sign > 0, aolp, aolp + np.pi)
    assert np.mean(np.cos(chosen - phi)[sel] > 0) > 0.99
    err = np.abs(np.exp(res.log_depth) - z)[inner]
    assert np.mean(err) < 0.1 * (np.nanmax(z[inner]) - np.nanmin(z[inner]))
    # the wrong (specular) family has no potential: its signed field integrates far worse
    spec = solve_signed_depth(inner, dolp, aolp + np.pi / 2, x, y, f, n_s=1.5, prior_rc=rc,
                              prior_log_depth=lz, prior_weight=wt)
    assert res.integrability < 0.2 * spec.integrability


def test_tilted_plane_sign_from_the_prior(rng):
    x, y, d, f = _grid()
    nrm = np.array([np.sin(0.5), 0.0, -np.cos(0.5)])
    z = -np.cos(0.5) * 1.0 / (nrm[0] * x + nrm[2])       # plane through (0, 0, 1)
    n = np.broadcast_to(nrm, d.shape)
    dolp, aolp, theta, phi = _polarization(n, d, 1.5)
    rc, lz, wt = _prior(z, rng)
    mask = np.ones(z.shape, bool)
    res = solve_signed_depth(mask, dolp, aolp, x, y, f, n_s=1.5, prior_rc=rc, prior_log_depth=lz,
                             prior_weight=wt, convexity_weight=0.1)
    chosen = np.where(res.sign > 0, aolp, aolp + np.pi)
    assert np.mean(np.cos(chosen - phi) > 0) > 0.99
    assert np.mean(np.abs(np.exp(res.log_depth) - z)) / np.mean(z) < 0.002


def test_occluding_contour_alone_makes_the_sphere_convex():
    """No depth prior at all: the contour condition (normal out of the object at the grazing rim)
    picks the convex sign."""
    x, y, d, f = _grid()
    z, n, hit = _sphere(x, y, d)
    dolp, aolp, theta, phi = _polarization(np.where(hit[..., None], n, [0, 0, -1]), d, 1.5)
    dolp = np.where(hit, dolp, 0.0)
    none = (np.zeros(0), np.zeros(0))
    res = solve_signed_depth(hit, dolp, aolp, x, y, f, n_s=1.5, prior_rc=none, prior_log_depth=np.zeros(0),
                             prior_weight=np.zeros(0), contour_weight=1.0)
    sel = hit & (theta > np.radians(5))
    chosen = np.where(res.sign > 0, aolp, aolp + np.pi)
    assert np.mean(np.cos(chosen - phi)[sel] > 0) > 0.97


def _ridge(h=40, w=60, crease=40, weak=(-0.58, 0.25), strong=(2.0, 0.9)):
    """Signed slope field (x components) and reliabilities of a ridge along a column: a weakly
    polarized face (slope -tan 30 deg, low weight) left of ``crease``, a strongly polarized one
    (slope tan 63 deg, high weight) right of it; the polarization axis is the same on both."""
    gx = np.where(np.arange(w) < crease, weak[0], strong[0]) * np.ones((h, 1))
    wt = np.where(np.arange(w) < crease, weak[1], strong[1]) * np.ones((h, 1))
    return gx, np.zeros((h, w)), wt


def test_reference_field_keeps_a_ridge_between_unequal_faces_where_it_is():
    """The weak face's low reliability sends its smoothing to the largest scale; smoothed with the
    strong face there, a band of it turned to the strong face's direction (the full-frame S18 boxes:
    ~290 px of the front face flipped, azimuth accuracy 0.77). Smoothed face by face it is not."""
    from em3d_core.polarization_depth import coherent_regions, reference_field

    gx, gy, wt = _ridge()
    mask = np.ones(gx.shape, bool)
    faces = coherent_regions(gx, gy, mask, min_cells=50)
    assert set(np.unique(faces)) == {1, 2}
    assert np.all(faces[:, :40] == faces[0, 0]) and np.all(faces[:, 40:] == faces[0, -1])
    rx, _ = reference_field(gx, gy, wt, regions=faces)
    assert np.all(rx[:, :40] < 0) and np.all(rx[:, 40:] > 0)
    old, _ = reference_field(gx, gy, wt)                     # all cells smoothed together
    flipped = np.flatnonzero(np.all(old[:, :40] > 0, axis=0))
    assert flipped.size >= 10                                # the band the regions prevent


@pytest.mark.parametrize("case", ["symmetric ridge", "wrong patch"])
def test_coherent_regions_leave_equal_neighbours_to_the_common_smoothing(case):
    """Neighbours of about equal steepness are no faces: across a symmetric ridge the common smoothing
    turns at the ridge anyway, and a patch of the wrong sign inside one face (the solve's noise) must
    still be outvoted by its surroundings."""
    from em3d_core.polarization_depth import coherent_regions, reference_field

    if case == "symmetric ridge":
        gx, gy, wt = _ridge(weak=(-1.0, 0.9), strong=(1.0, 0.9), crease=30)
    else:
        gx, gy, wt = np.ones((40, 60)), np.zeros((40, 60)), np.full((40, 60), 0.3)
        gx[10:22, 20:32] = -1.0                              # 144 cells, a large patch
    faces = coherent_regions(gx, gy, np.ones(gx.shape, bool), min_cells=50)
    assert not faces.any()
    rx, _ = reference_field(gx, gy, wt, regions=faces)
    if case == "symmetric ridge":
        assert np.all(rx[:, :29] < 0) and np.all(rx[:, 31:] > 0)
    else:
        assert np.all(rx[13:19, 23:29] > 0)                  # the patch's core follows the face


def test_coherent_regions_cut_a_ridge_between_different_polarization_axes():
    """Faces whose AoLP axes differ (S17's box at 35 deg: 0.5 rad) turn their signed slopes by pi - 0.5
    across the ridge; the blurred cells along it point anywhere, and with any positive dot product
    as the link they chained the two faces into one region (full-frame S17 plastic, pose 1:
    azimuth 0.82). Links need the vectors within 60 deg."""
    from em3d_core.polarization_depth import coherent_regions

    rng = np.random.default_rng(0)
    h, w, c = 40, 60, 40
    ang = np.broadcast_to(np.where(np.arange(w) < c, 2.5 + np.pi, 3.0), (h, w)).copy()
    mag = np.broadcast_to(np.where(np.arange(w) < c, 0.8, 1.5), (h, w)).copy()
    ang[:, c - 1:c + 1] = rng.uniform(0, 2 * np.pi, (h, 2))      # the ridge's blurred cells
    mag[:, c - 1:c + 1] = 0.3
    gx, gy = mag * np.cos(ang), mag * np.sin(ang)
    mask = np.ones((h, w), bool)
    assert not coherent_regions(gx, gy, mask, min_cells=50, min_cos=0.0).any()
    faces = coherent_regions(gx, gy, mask, min_cells=50)
    assert np.all(faces[:, :c - 2] == faces[0, 0]) and np.all(faces[:, c + 2:] == faces[0, -1])
    assert faces[0, 0] != faces[0, -1] and faces[0, 0] > 0 and faces[0, -1] > 0


@pytest.mark.parametrize("noise", [0.002, 0.2])
def test_the_sign_evidence_is_the_cues_preference_of_the_solved_signs(rng, noise):
    """A tilted plane's two mirror-image sign fields are two planes tilted opposite ways: the cue's
    depths tell them apart by a chi-square that grows with the plane's relief over the cue's noise.
    With a precise cue the evidence is decisive (and for the right signs); with a cue whose noise
    swamps the plane's +-2.4 % relief it is not."""
    x, y, d, f = _grid()
    nrm = np.array([np.sin(0.5), 0.0, -np.cos(0.5)])
    z = -np.cos(0.5) * 1.0 / (nrm[0] * x + nrm[2])
    dolp, aolp, theta, phi = _polarization(np.broadcast_to(nrm, d.shape), d, 1.5)
    rc, lz, wt = _prior(z, rng, noise=noise)
    res = solve_signed_depth(np.ones(z.shape, bool), dolp, aolp, x, y, f, n_s=1.5, prior_rc=rc,
                             prior_log_depth=lz, prior_weight=wt, integrability=False, sign_test=True)
    # the expected chi-square of the mirror plane: its log depth departs from the truth by ~2 x the slope
    mirror = np.sum(wt * (2 * (lz - lz.mean())) ** 2)
    if noise < 0.01:
        chosen = np.where(res.sign > 0, aolp, aolp + np.pi)
        assert np.mean(np.cos(chosen - phi) > 0) > 0.99
        assert res.sign_evidence > 100 and res.sign_evidence == pytest.approx(mirror, rel=0.5)
    else:
        assert abs(res.sign_evidence) < 9            # below the 3-sigma claim of CLAIM_MIN_EVIDENCE
    plain = solve_signed_depth(np.ones(z.shape, bool), dolp, aolp, x, y, f, n_s=1.5, prior_rc=rc,
                               prior_log_depth=lz, prior_weight=wt, integrability=False)
    assert np.isnan(plain.sign_evidence) and np.array_equal(plain.sign, res.sign)
