"""Stage 6, the surface index (em3d_core.reconstruct.surface_index), on analytic diffuse surfaces: the DoLP
is Eq. 2 of the true zenith (about each pixel's ray) at a known index, the completed depth's zenith is
the true one, the azimuth is the true one. Eq. S22 then recovers the index to its grid step, the
improved method's relief test recovers a plane's index and azimuth sense from exact cue windows, its
fallback (too few cue windows for the relief test) flags the index unresolved, and the normals are
those of (theta, phi) about the rays."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.disambiguation import wrap_angle
from em3d_core.reconstruct.azimuth import Azimuth
from em3d_core.reconstruct.grid import cell_coords, grid_rays
from em3d_core.reconstruct.surface_index import improved_surface_index, paper_surface_index
from em3d_core.sfp import angles_from_normals, dolp_diffuse, normals_from_angles, zenith_from_dolp_diffuse
from recon_synth import cue_windows, plane_depth, synthetic_camera, synthetic_cue, tilted_plane_normal

FRAME = (256, 256)


@pytest.fixture(scope="module")
def cam():
    return synthetic_camera(FRAME)


def _sphere_normals(rays: np.ndarray, radius_m: float, centre_m) -> np.ndarray:
    """Unit normals (outward: toward the camera on the visible cap) where the rays hit the sphere, NaN elsewhere."""
    c = np.asarray(centre_m, float)
    bq = rays @ c
    disc = bq ** 2 - (c @ c - radius_m ** 2)
    t = np.where(disc > 0, bq - np.sqrt(np.abs(disc)), np.nan)
    return (rays * t[..., None] - c) / radius_m


def _scene(cam, b: int, n_true: dict[int, float]):
    """Two segments on the working grid of binning ``b``: 1, a 40 deg tilted plane (left half), 2, a
    sphere (right half, its whole visible
    cap: zeniths from 0 to ~87 deg at the limb), each with its own index; DoLP from Eq. 2."""
    shape = (FRAME[0] // b, FRAME[1] // b)
    x, y, rays = grid_rays(cam, shape, b)
    n_plane = np.broadcast_to(tilted_plane_normal(np.radians(40), 2.2), rays.shape)
    # the sphere: centred on the ray through the right half's middle, radius ~40 % of the half's width
    j = 3 * shape[1] // 4
    z0 = 0.8
    centre = rays[shape[0] // 2, j] / rays[shape[0] // 2, j, 2] * z0
    radius = 0.8 * z0 * (x[0, -1] - x[0, shape[1] // 2]) / 2
    n_sphere = _sphere_normals(rays, radius, centre)
    labels = np.zeros(shape, np.int32)
    labels[:, 4:shape[1] // 2 - 4] = 1
    labels[np.isfinite(n_sphere[..., 0]) & (np.arange(shape[1]) > shape[1] // 2)] = 2
    normals = np.where((labels == 1)[..., None], n_plane, n_sphere)
    normals[labels == 0] = np.nan
    theta, phi = angles_from_normals(normals, view_dirs=rays)
    idx = np.zeros(shape)
    for k, n in n_true.items():
        idx[labels == k] = n
    with np.errstate(invalid="ignore"):
        dolp = np.where(labels > 0, dolp_diffuse(np.nan_to_num(theta), np.where(labels > 0, idx, 1.5)), np.nan)
    return labels, dolp, theta, phi, normals, rays


def _azimuth(labels, theta, phi):
    """Stage 5's result as the truth: the true azimuth and the completed depth's (= the true) zenith."""
    on = labels > 0
    return Azimuth(phi=np.where(on, phi, np.nan), families={k: ("diffuse", 1.0) for k in np.unique(labels[on])},
                   theta_depth=np.where(on, theta, np.nan), phi_depth=np.where(on, phi, np.nan), joint={})


def _cue(cam, valid=None):
    cv, cu = cue_windows(cam)
    depth = np.full((cv.size, cu.size), 0.8)
    if valid is not None:
        depth[~valid] = np.nan
    return synthetic_cue(cam, depth)


def _check_normals(index, rays):
    """Unit, those of (theta, phi) about each ray, NaN where either angle is."""
    ok = np.isfinite(index.theta) & np.isfinite(index.phi)
    assert ok.any() and np.isnan(index.normals[~ok]).all()
    np.testing.assert_allclose(np.linalg.norm(index.normals[ok], axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(index.normals[ok], normals_from_angles(index.theta[ok], index.phi[ok],
                                                                      view_dirs=rays[ok]), atol=1e-6)


@pytest.mark.parametrize("n_true", [{1: 1.537, 2: 1.712}, {1: 1.4483, 2: 2.0127}])
def test_paper_eq_s22_recovers_each_segments_index_to_the_grid_step(cam, n_true):
    """The 0.1/0.01/0.001 grid on a noise-free DoLP against the true zeniths: within 0.001 of the truth
    (exactly the truth where it lies on the grid) for the plane and the sphere cap, each segment its own;
    the normals are then the true ones (on the grid) or within the zenith error of 0.001 in n."""
    labels, dolp, theta, phi, normals, rays = _scene(cam, 1, n_true)
    cue = _cue(cam)
    rv, ru = cell_coords(cue, labels.shape, 1)
    cfg = cam.reconstruction
    theta_raw = zenith_from_dolp_diffuse(np.clip(np.nan_to_num(dolp), 0, 1), cfg.surface_index.initial_ns)
    out = paper_surface_index(_azimuth(labels, theta, phi), labels, dolp, theta_raw, cue, cam, 1, cfg,
                              rv=rv, ru=ru, rays=rays)
    for k, n in n_true.items():
        assert abs(out.n_s[k] - n) <= 0.001 + 1e-12, (k, out.n_s[k], n)
    assert out.unresolved == set() and out.sigma == {}
    _check_normals(out, rays)
    on = labels > 0
    np.testing.assert_array_equal(out.phi[on], phi[on])
    for k in n_true:
        seg = labels == k
        np.testing.assert_array_equal(out.theta[seg], zenith_from_dolp_diffuse(dolp[seg], out.n_s[k]))
        err = np.linalg.norm(out.normals[seg] - normals[seg], axis=-1)       # ~ the angle (rad)
        on_grid = round(n_true[k], 3) == n_true[k]
        assert err.max() < (1e-6 if on_grid else 1e-3), (k, err.max())      # off the grid: measured 2.5e-4


def test_paper_index_at_the_initial_value_reuses_the_raw_zeniths(cam):
    """A segment whose fitted index is the initial one gets stage 1's zeniths (Eq. 2 at initial_ns)."""
    cfg = cam.reconstruction
    n0 = cfg.surface_index.initial_ns
    labels, dolp, theta, phi, normals, rays = _scene(cam, 1, {1: n0, 2: 1.8})
    cue = _cue(cam)
    rv, ru = cell_coords(cue, labels.shape, 1)
    theta_raw = zenith_from_dolp_diffuse(np.clip(np.nan_to_num(dolp), 0, 1), n0)
    out = paper_surface_index(_azimuth(labels, theta, phi), labels, dolp, theta_raw, cue, cam, 1, cfg,
                              rv=rv, ru=ru, rays=rays)
    assert out.n_s == {1: n0, 2: 1.8}
    np.testing.assert_array_equal(out.theta[labels == 1], theta_raw[labels == 1])
    np.testing.assert_allclose(out.theta[labels == 1], theta[labels == 1], atol=1e-9)      # the truth
    assert np.isnan(out.theta[labels == 0]).all()


@pytest.mark.parametrize("max_sigma", [0.015, 0.0])
def test_improved_without_enough_cue_windows_falls_back_to_eq_s22(cam, max_sigma):
    """Fewer than 6 valid cue windows on a segment: no relief test (sigma infinite, azimuth untouched);
    the weighted Eq. S22 fit instead, which recovers the index of a noise-free DoLP -- but it has no
    uncertainty, so with ``ns_max_sigma`` > 0 the segment is unresolved: the initial index and stage 1's
    zeniths; with 0, its fitted index."""
    b = 2
    n_true = {1: 1.61, 2: 1.83}
    cfg = cam.reconstruction.updated(ns_max_sigma=max_sigma)
    n0 = cfg.surface_index.initial_ns
    labels, dolp, theta, phi, normals, rays = _scene(cam, b, n_true)
    cv, cu = cue_windows(cam)
    valid = np.zeros((cv.size, cu.size), bool)
    valid[:3, 0] = valid[:2, -1] = True                  # 3 windows on the plane, 2 on the sphere's side
    cue = _cue(cam, valid)
    rv, ru = cell_coords(cue, labels.shape, b)
    theta_raw = zenith_from_dolp_diffuse(np.clip(np.nan_to_num(dolp), 0, 1), n0)
    az = _azimuth(labels, theta, phi)
    aolp = np.mod(phi, np.pi)
    out = improved_surface_index(az, labels, dolp, aolp, theta_raw, cue, cam, b, cfg, s0=None, rv=rv, ru=ru)
    assert out.sigma == {1: np.inf, 2: np.inf}
    on = labels > 0
    np.testing.assert_array_equal(out.phi[on], az.phi[on])
    assert out.families == az.families
    if max_sigma > 0:
        assert out.unresolved == {1, 2} and out.n_s == {1: n0, 2: n0}
        np.testing.assert_array_equal(out.theta[on], theta_raw[on])
    else:
        assert out.unresolved == set()
        for k, n in n_true.items():
            assert abs(out.n_s[k] - n) < 5e-4, (k, out.n_s[k])      # measured: 1.61001, 1.82999
            seg = labels == k
            np.testing.assert_array_equal(out.theta[seg], zenith_from_dolp_diffuse(dolp[seg], out.n_s[k]))
    _check_normals(out, grid_rays(cam, labels.shape, b)[2])


@pytest.mark.parametrize("tilt_deg, azimuth, n_true", [(30.0, 0.5, 1.7), (45.0, 2.0, 1.4)])
def test_improved_relief_test_recovers_a_planes_index_and_azimuth_sense(tilt_deg, azimuth, n_true):
    """A tilted plane filling a 384 px frame, its cue windows holding its depth (36, all valid): the
    relief the polarization normals integrate to matches the cue's only at the true index (measured:
    within 6e-5, sigma ~1e-8 without noise), which is then resolved; with the stage-5 azimuth reversed
    (no joint solve), the relief test's flipped hypothesis fits and the azimuth comes back true."""
    cam = synthetic_camera((384, 384))
    b, shape = 2, (192, 192)
    cfg = cam.reconstruction
    x, y, rays = grid_rays(cam, shape, b)
    nrm = tilted_plane_normal(np.radians(tilt_deg), azimuth)
    theta, phi = angles_from_normals(np.broadcast_to(nrm, rays.shape), view_dirs=rays)
    dolp = dolp_diffuse(theta, n_true)
    labels = np.ones(shape, np.int32)
    cv, cu = cue_windows(cam)
    (cx, cy), f = cam.principal_point_px, cam.focal_px
    xc, yc = np.meshgrid((cu - cx) / f, (cv - cy) / f)
    cue = synthetic_cue(cam, plane_depth(nrm, 0.8, xc, yc))
    rv, ru = cell_coords(cue, shape, b)
    theta_raw = zenith_from_dolp_diffuse(dolp, cfg.surface_index.initial_ns)
    for phi_in in (phi, wrap_angle(phi + np.pi)):
        az = Azimuth(phi=phi_in, families={1: ("diffuse", 1.0)}, theta_depth=theta, phi_depth=phi, joint={})
        out = improved_surface_index(az, labels, dolp, np.mod(phi, np.pi), theta_raw, cue, cam, b, cfg,
                                     s0=None, rv=rv, ru=ru)
        assert abs(out.n_s[1] - n_true) < 1e-3 and out.unresolved == set(), out.n_s
        assert out.sigma[1] < cfg.surface_index.ns_max_sigma
        assert np.all(np.abs(wrap_angle(out.phi - phi)) < 1e-9)
        fam, margin = out.families[1]
        assert fam == "diffuse" and margin < 0.1                # the other hypotheses fit far worse
        np.testing.assert_allclose(out.normals, np.broadcast_to(nrm, rays.shape), atol=1e-4)
        _check_normals(out, rays)
