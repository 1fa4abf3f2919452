"""Polarized rendering: Eq. 2 on a diffuse sphere, the Stokes frame, truth depth, the window."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.sfp import dolp_diffuse
from em3d_core.stokes import aolp, dolp
from em3d_sim.mitsuba_scene import Window
from em3d_sim.scene import scene_from_dict

from sim_helpers import small_camera_table

pytestmark = pytest.mark.usefixtures("mi")


def _render(objects, *, width=128, height=128, focal=0.0018, roi=None, margin=0, spp=16, lights=None, seed=0):
    from em3d_sim.render import render

    cam_t = small_camera_table(width, height, focal_length_m=focal)
    if roi is not None:
        cam_t["roi"] = list(roi)
    sc = scene_from_dict({"name": "t", "camera": cam_t, "lights": lights or [{"kind": "ambient"}],
                          "objects": objects})
    cam = sc.build_camera()
    win = Window(roi=cam.sensor.roi, margin=margin, full_size=(width, height), focal_px=cam.focal_px)
    return render(sc, win, spp=spp, seed=seed), cam


def _rays(cam):
    u, v = cam.pixel_rays()
    d = np.stack([u, v, np.ones_like(u)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def sphere():
    n = 1.6
    r, cam = _render([{"name": "s", "shape": "sphere", "radius": 0.1, "position": [0.0, 0.0, 1.0],
                       "material": {"model": "diffuse_polarized", "ior": n, "albedo": 0.5}}], spp=256)
    return r, cam, n


def test_diffuse_sphere_dolp_follows_eq2(sphere):
    """DoLP of the ideal Stokes = Eq. 2 (em3d_core.sfp.dolp_diffuse) for zenith 10-80 deg, within 2 %.

    Each pixel averages its samples over its footprint, so the render's DoLP carries a little
    Monte Carlo spread around Eq. 2 at the centre ray (~0.4 % at 256 spp); no bias.
    """
    r, cam, n = sphere
    theta = np.arccos(np.clip(np.sum(r.normals * -_rays(cam), -1), -1, 1))
    sel = (r.object_id == 0) & ~r.mixed & (theta > np.radians(10)) & (theta < np.radians(80))
    assert sel.sum() > 3000
    rel = dolp(r.stokes)[sel] / dolp_diffuse(theta[sel], n) - 1
    assert np.max(np.abs(rel)) < 0.02, np.percentile(np.abs(rel), [50, 99, 100])
    assert abs(np.median(rel)) < 0.002


def test_aolp_equals_normal_azimuth_in_design_frame(sphere):
    """Proves the Stokes frame conversion: diffuse AoLP = azimuth of the normal mod pi (docs/design.md)."""
    r, cam, _ = sphere
    phi = np.arctan2(r.normals[..., 1], r.normals[..., 0])
    theta = np.arccos(np.clip(np.sum(r.normals * -_rays(cam), -1), -1, 1))
    sel = (r.object_id == 0) & ~r.mixed & (theta > np.radians(10)) & (theta < np.radians(80))
    diff = np.angle(np.exp(2j * (aolp(r.stokes) - phi))) / 2
    assert np.degrees(np.max(np.abs(diff[sel]))) < 2.0
    # and the frame is the image's: a pixel right of the centre sees a normal along +u, so AoLP ~ 0;
    # one below the centre (+v) sees AoLP ~ 90 deg
    cu, cv = (int(round(c)) for c in cam.principal_point_px)
    a = np.degrees(aolp(r.stokes))
    assert min(a[cv, cu + 40], 180 - a[cv, cu + 40]) < 2 and abs(a[cv + 40, cu] - 90) < 2


def test_sphere_truth_depth_is_the_analytic_surface(sphere):
    r, cam, _ = sphere
    d = _rays(cam)
    c = np.array([0.0, 0.0, 1.0])
    b = d @ c
    disc = b**2 - (c @ c - 0.1**2)
    t = b - np.sqrt(np.maximum(disc, 0))
    z_true = t * d[..., 2]
    sel = (r.object_id == 0) & ~r.mixed & (disc > 0.2 * 0.1**2)
    assert np.max(np.abs(r.z[sel] - z_true[sel])) < 2e-5 * 1.0
    # normals: the sphere's, toward the camera
    p = t[..., None] * d
    n_true = (p - c) / 0.1
    ang = np.degrees(np.arccos(np.clip(np.sum(r.normals * n_true, -1), -1, 1)))
    assert np.max(ang[sel]) < 0.5
    assert np.all(r.normals[r.object_id == 0][..., 2] < 0.05)
    assert np.all(r.object_id[disc < -1e-4] == -1)


def test_fronto_parallel_plane_depth_equals_distance_off_centre_window():
    roi = (64, 32, 48, 40)              # a window away from the sensor's centre
    objects = [{"name": "p", "shape": "plane", "size": [4.0, 4.0], "position": [0.0, 0.0, 1.25],
                "material": "backdrop"}]
    r, cam = _render(objects, width=160, height=128, roi=roi, spp=4)
    assert r.z.shape == (40, 48)
    assert np.all(r.object_id == 0) and not r.mixed.any()
    assert np.allclose(r.z, 1.25, atol=1e-6)
    assert np.allclose(r.normals, [0, 0, -1], atol=1e-6)


def test_window_keeps_the_principal_point():
    # a small sphere on the optical axis: in a window off-centre it appears where the full frame has it
    objects = [{"name": "s", "shape": "sphere", "radius": 0.01, "position": [0.0, 0.0, 0.5], "material": "wood"},
               {"name": "w", "shape": "plane", "size": [4.0, 4.0], "position": [0.0, 0.0, 1.0], "material": "backdrop"}]
    full, _ = _render(objects, width=160, height=128, spp=2)
    roi = (40, 30, 64, 48)
    win, cam = _render(objects, width=160, height=128, roi=roi, spp=2)
    crop = full.object_id[roi[1]:roi[1] + roi[3], roi[0]:roi[0] + roi[2]]
    assert np.array_equal(win.object_id, crop)
    assert (win.object_id == 0).sum() > 50
    # the on-axis sphere is centred on the camera file's principal point (window coordinates)
    rows, cols = np.nonzero(win.object_id == 0)
    assert np.allclose([cols.mean(), rows.mean()], cam.principal_point_px, atol=0.05)
    assert np.allclose(win.z, full.z[roi[1]:roi[1] + roi[3], roi[0]:roi[0] + roi[2]], atol=1e-4)


def test_mitsuba_to_design_stokes_flips_s2_only():
    from em3d_sim.render import mitsuba_to_design_stokes

    s = np.array([[1.0], [0.3], [0.4]])
    out = mitsuba_to_design_stokes(s)
    assert out.tolist() == [[1.0], [0.3], [-0.4]] and s[2, 0] == 0.4


@pytest.mark.parametrize("lights", [[{"kind": "floodlight", "intensity": 0.2}, {"kind": "ambient", "intensity": 0.1}],
                                    [{"kind": "ambient"}],
                                    [{"kind": "sun", "direction": [1.0, 0.0, 1.0], "sky_intensity": 0.0}]])
def test_every_material_model_under_every_light(lights):
    """Four spheres (diffuse_polarized, plastic, conductor, dielectric) render physically sane Stokes."""
    mats = ["cardboard", "plastic", "iron", "glass"]
    objects = [{"name": m, "shape": "sphere", "radius": 0.05, "position": [x, 0.0, 1.0], "material": m}
               for m, x in zip(mats, (-0.18, -0.06, 0.06, 0.18))]
    objects.append({"name": "wall", "shape": "plane", "size": [3.0, 3.0], "position": [0.0, 0.0, 1.4],
                    "material": "backdrop"})
    r, cam = _render(objects, width=96, height=32, focal=0.0008, spp=8, lights=lights)
    s = r.stokes
    assert np.all(np.isfinite(s)) and s[0].min() >= 0
    lit = s[0] > 1e-6
    assert np.all(np.hypot(s[1], s[2])[lit] <= s[0][lit] * (1 + 1e-3))
    for k in range(4):
        assert (r.object_id == k).sum() > 50
        assert s[0][r.object_id == k].mean() > 0
    if lights[0]["kind"] == "sun":
        # sunlight travelling toward +x lights the spheres' left (image -u) sides
        cu = np.arange(s.shape[2])[None, :]
        ball = r.object_id == 0
        centre = np.mean(np.nonzero(ball)[1])
        assert s[0][ball & (cu < centre)].mean() > 3 * s[0][ball & (cu > centre)].mean()
