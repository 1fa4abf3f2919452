"""Stage 5, disambiguation (em3d_core.reconstruct.azimuth), on analytic tilted planes: the AoLP is the
true azimuth (about each pixel's ray) modulo pi, so only one of its two candidates is right, and a
stage that ignored the depth would pick the wrong one on about half the planes."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.disambiguation import wrap_angle
from em3d_core.reconstruct import azimuth as A
from em3d_core.reconstruct.grid import dolp_vector, grid_rays
from em3d_core.sfp import angles_from_normals, dolp_diffuse
from recon_synth import cue_windows, plane_depth, synthetic_camera, synthetic_cue, tilted_plane_normal

#: true azimuths: in (-pi, 0) the AoLP's first candidate (the AoLP itself) is the wrong one
AZIMUTHS = (2.3, -2.0, -0.7, 0.4)
TILT = np.radians(30)
Z0 = 0.8


def _plane(cam, shape, b, azimuth, tilt=TILT):
    """Depth, true zenith and azimuth of a tilted plane on the grid (shape, b), and the grid's geometry."""
    n = tilted_plane_normal(tilt, azimuth)
    x, y, rays = grid_rays(cam, shape, b)
    theta, phi = angles_from_normals(np.broadcast_to(n, rays.shape), view_dirs=rays)
    return plane_depth(n, Z0, x, y), theta, phi, x, y, rays


def _plane_cue(cam, azimuth, tilt=TILT):
    """A cue whose windows hold the plane's depth at their centres."""
    cv, cu = cue_windows(cam)
    (cx, cy), f = cam.principal_point_px, cam.focal_px
    x, y = np.meshgrid((cu - cx) / f, (cv - cy) / f)
    return synthetic_cue(cam, plane_depth(tilted_plane_normal(tilt, azimuth), Z0, x, y))


def _right(phi, truth):
    """Pixels whose azimuth equals the truth modulo 2 pi (NaN: not right)."""
    with np.errstate(invalid="ignore"):
        return np.abs(wrap_angle(phi - truth)) < 1e-6


# -------------------------------------------------------------------------------------- assemble
def test_assemble_writes_disjoint_patches_and_leaves_nan_elsewhere(rng):
    shape = (40, 50)
    owner = np.zeros(shape, int)                 # which patch holds each pixel (0: none)
    patches = []
    for k, (r0, r1, c0, c1) in enumerate([(0, 12, 0, 20), (5, 30, 22, 50), (15, 40, 3, 21)], start=1):
        box = (slice(r0, r1), slice(c0, c1))
        mask = (rng.random((r1 - r0, c1 - c0)) > 0.4) & (owner[box] == 0)     # disjoint
        owner[box][mask] = k
        patches.append(A.AzimuthPatch(box, mask, rng.uniform(-np.pi, np.pi, mask.shape)))
    phi = A.assemble(shape, patches[:1] + [None] + patches[1:])
    for i in range(shape[0]):
        for j in range(shape[1]):
            k = owner[i, j]
            if k == 0:
                assert np.isnan(phi[i, j])
            else:
                p = patches[k - 1]
                assert phi[i, j] == p.values[i - p.box[0].start, j - p.box[1].start]
    # disjoint: the order does not matter
    np.testing.assert_array_equal(A.assemble(shape, patches[::-1]), phi)
    assert np.isnan(A.assemble(shape, [])).all()


# ------------------------------------------------------------------------------------------ paper
@pytest.mark.parametrize("azimuth", AZIMUTHS)
def test_paper_azimuth_is_the_true_one_on_a_tilted_plane(azimuth):
    """Eq. S21 against the completed depth of a known plane: the normals of the depth are the plane's
    (chords between points of a plane lie in it), so every pixel with a reference gets its true azimuth."""
    cam = synthetic_camera((96, 128))
    shape = cam.frame_shape
    z, theta, phi_true, x, y, rays = _plane(cam, shape, 1, azimuth)
    aolp = np.mod(phi_true, np.pi)
    labels = np.zeros(shape, np.int32)
    labels[10:80, 8:70] = 1
    labels[20:90, 80:120] = 2                    # no completed depth: left alone
    completed = np.where(labels == 1, z, np.nan)
    az = A.paper_azimuth(aolp, completed, labels, x, y, rays)
    seg = labels == 1
    ref = seg & np.isfinite(az.theta_depth)
    assert ref.sum() >= 0.9 * seg.sum()          # all but the segment's border (one-sided NaN gradient)
    np.testing.assert_allclose(az.theta_depth[ref], theta[ref], atol=1e-7)
    assert _right(az.phi, phi_true)[ref].all()
    assert np.isfinite(az.phi[seg]).all() and np.isnan(az.phi[labels != 1]).all()
    assert set(az.families) == {1} and az.families[1][0] == "diffuse" and az.joint == {}
    # the depth decides: the mirrored plane's depth (azimuth + pi) picks the other candidate everywhere
    z_m, *_ = _plane(cam, shape, 1, azimuth + np.pi)
    flipped = A.paper_azimuth(aolp, np.where(seg, z_m, np.nan), labels, x, y, rays)
    assert _right(flipped.phi, phi_true + np.pi)[ref].all()


# --------------------------------------------------------------------------------------- improved
@pytest.fixture(scope="module")
def cam384():
    return synthetic_camera((384, 384))


def _improved_inputs(cam, azimuth, depth_azimuth=None):
    b = 2
    shape = (cam.frame_shape[0] // b, cam.frame_shape[1] // b)
    _, theta, phi_true, *_ = _plane(cam, shape, b, azimuth)
    z, *_ = _plane(cam, shape, b, azimuth if depth_azimuth is None else depth_azimuth)
    aolp = np.mod(phi_true, np.pi)
    dolp = dolp_diffuse(theta, 1.5)              # Eq. 2
    v, u = np.mgrid[:shape[0], :shape[1]]
    labels = (((v - 90) ** 2 + (u - 100) ** 2) < 80 ** 2).astype(np.int32)     # a disc on the plane
    return b, shape, aolp, dolp, labels, np.where(labels == 1, z, np.nan), phi_true


@pytest.mark.parametrize("azimuth", AZIMUTHS)
def test_relaxed_depth_referenced_choice_is_the_true_sense(cam384, azimuth):
    cam = cam384
    cfg = cam.reconstruction
    b, shape, aolp, dolp, labels, completed, phi_true = _improved_inputs(cam, azimuth)
    seg = labels == 1
    ref = A.depth_reference(aolp, dolp, labels, completed, cam, b, cfg, cfg.cue.stride_px,
                            dolp_vector(dolp, aolp), [1])
    fam, score = ref.families[1]
    assert fam == "diffuse" and score > 0.99     # the depth's azimuth lies along the AoLP's axis
    patch = A.relax_segment(1, ref, labels, aolp, dolp, fam)
    phi = A.assemble(shape, [patch])
    assert _right(phi, phi_true)[seg].mean() >= 0.99
    assert np.isnan(phi[~seg]).all()
    # the mirrored plane's depth reverses the sense
    *_, completed_m, _ = _improved_inputs(cam, azimuth, depth_azimuth=azimuth + np.pi)
    ref_m = A.depth_reference(aolp, dolp, labels, completed_m, cam, b, cfg, cfg.cue.stride_px,
                              dolp_vector(dolp, aolp), [1])
    phi_m = A.assemble(shape, [A.relax_segment(1, ref_m, labels, aolp, dolp, ref_m.families[1][0])])
    assert _right(phi_m, phi_true + np.pi)[seg].mean() >= 0.99


@pytest.mark.parametrize("setting, joint", [({"joint_azimuth": True}, True), ({"joint_azimuth": False}, False),
                                            ({"min_joint_windows": 1000}, False)])
@pytest.mark.parametrize("azimuth", AZIMUTHS[::3])
def test_improved_azimuth_follows_a_cue_consistent_depth(cam384, azimuth, setting, joint):
    """The whole stage on a plane whose cue windows and completed depth agree: the true sense on
    >= 99 % of the segment. Which input decides: the joint solve (on, with enough cue windows) takes its
    sign from the cue windows' depths, the relaxation (joint solve off, or too few windows for it) from
    the completed depth; each alone mirrored (azimuth + pi) gives the other sense."""
    cam = cam384
    cfg = cam.reconstruction.updated(**setting)
    b, shape, aolp, dolp, labels, completed, phi_true = _improved_inputs(cam, azimuth)
    *_, completed_m, _ = _improved_inputs(cam, azimuth, depth_azimuth=azimuth + np.pi)
    cue, cue_m = _plane_cue(cam, azimuth), _plane_cue(cam, azimuth + np.pi)
    seg = labels == 1
    az = A.improved_azimuth(aolp, dolp, labels, completed, cue, cam, b, cfg)
    assert _right(az.phi, phi_true)[seg].mean() >= 0.99
    assert np.isnan(az.phi[~seg]).all()
    assert az.families[1][0] == "diffuse"
    assert (1 in az.joint) == joint
    deciding = (completed, cue_m) if joint else (completed_m, cue)
    ignored = (completed_m, cue) if joint else (completed, cue_m)
    flipped = A.improved_azimuth(aolp, dolp, labels, *deciding, cam, b, cfg)
    assert _right(flipped.phi, phi_true + np.pi)[seg].mean() >= 0.99
    kept = A.improved_azimuth(aolp, dolp, labels, *ignored, cam, b, cfg)
    assert _right(kept.phi, phi_true)[seg].mean() >= 0.99
