"""simulate_scene end to end on a small virtual sensor: files, determinism, windows."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from em3d_core.camera import load_camera
from em3d_core.errors import InputError
from em3d_core.io import read_exr, read_json, read_raw

from sim_helpers import DATA, synthetic_dh_stack

pytestmark = pytest.mark.usefixtures("mi")
SCENE = DATA / "small_scene.toml"


@pytest.fixture(scope="module")
def stack():
    return synthetic_dh_stack()


@pytest.fixture(scope="module")
def full(tmp_path_factory, stack):
    from em3d_sim.simulate import simulate_scene

    out = tmp_path_factory.mktemp("full")
    meta = simulate_scene(SCENE, out, psf_stack=stack, progress=False)
    return out, meta


def test_outputs_channels_and_meta(full):
    out, meta = full
    raw = read_raw(out / "raw.png")
    assert raw.shape == (128, 160) and raw.dtype == np.uint16 and raw.max() <= 4095
    truth = read_exr(out / "truth.exr", required=("Z", "N.X", "N.Y", "N.Z", "ior", "material", "mask"))
    stokes = read_exr(out / "stokes.exr", required=("S0", "S1", "S2", "S0_blur", "S1_blur", "S2_blur"))
    assert truth["Z"].shape == stokes["S0"].shape == raw.shape
    ids = truth["material"]
    names = [o["name"] for o in meta["objects"]]
    assert names == ["ball", "crate", "can", "coin", "tetra", "wall"]
    for o in meta["objects"]:
        px = ids == o["id"]
        assert px.sum() > 30, o["name"]                        # every object is in view
        assert np.allclose(truth["ior"][px], o["ior"])
        assert o["score"] == (o["name"] != "wall")
        assert not o["score"] or np.any(truth["mask"][px] == 1)
    wall = names.index("wall")
    assert not np.any(truth["mask"][ids == wall])
    n = np.stack([truth["N.X"], truth["N.Y"], truth["N.Z"]], -1)[ids >= 0]
    assert np.allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-5)
    assert np.all(np.isfinite(truth["Z"][ids >= 0]))
    cam = load_camera(out / "camera.toml")
    assert cam.sensor.roi == (0, 0, 160, 128) and cam.sensor.width_px == 160
    m = read_json(out / "meta.json")
    assert m["settings"]["seed"] == 3 and m["settings"]["spp"] == 8
    assert m["versions"]["mitsuba"] and "timings" not in m and "scene_file" not in m
    assert read_json(out / "timings.json")["timings"]["render_s"] > 0                 # wall-clock: its own file
    assert read_json(out / "provenance.json")["scene_file"]["absolute"] == str(Path(SCENE).resolve())
    assert m["settings"]["variant"].endswith("polarized")
    # blur conserves light away from the frame's edges (normalized kernels)
    mgn = 12
    inner = (slice(mgn, -mgn), slice(mgn, -mgn))
    assert stokes["S0_blur"][inner].mean() == pytest.approx(stokes["S0"][inner].mean(), rel=0.03)


def test_same_seed_same_bytes_other_seed_differs(full, tmp_path, stack):
    from em3d_sim.simulate import simulate_scene

    out, _ = full
    simulate_scene(SCENE, tmp_path / "again", psf_stack=stack, progress=False)
    assert (tmp_path / "again" / "raw.png").read_bytes() == (out / "raw.png").read_bytes()
    simulate_scene(SCENE, tmp_path / "other", psf_stack=stack, seed=4, progress=False)
    a, b = read_raw(out / "raw.png"), read_raw(tmp_path / "other" / "raw.png")
    assert not np.array_equal(a, b)
    with pytest.raises(InputError, match="--force"):
        simulate_scene(SCENE, tmp_path / "other", psf_stack=stack, seed=4, progress=False)


def test_window_equals_the_crop_of_the_full_frame(full, tmp_path, stack):
    from em3d_sim.simulate import simulate_scene

    out, _ = full
    roi = (48, 32, 64, 48)
    meta = simulate_scene(SCENE, tmp_path / "roi", psf_stack=stack, roi=roi, progress=False)
    assert meta["settings"]["roi"] == list(roi)
    cam = load_camera(tmp_path / "roi" / "camera.toml")
    assert cam.sensor.roi == roi and cam.frame_shape == (48, 64)
    x, y, w, h = roi
    crop = (slice(y, y + h), slice(x, x + w))
    t_full, t_roi = read_exr(out / "truth.exr"), read_exr(tmp_path / "roi" / "truth.exr")
    assert np.array_equal(t_roi["material"], t_full["material"][crop])
    assert np.allclose(t_roi["Z"], t_full["Z"][crop], atol=1e-6, equal_nan=True)
    s_full, s_roi = read_exr(out / "stokes.exr"), read_exr(tmp_path / "roi" / "stokes.exr")
    a, b = s_roi["S0_blur"], s_full["S0_blur"][crop]
    # same light up to Monte Carlo noise (8 spp): means agree, and the pixel spread is noise-sized
    assert a.mean() == pytest.approx(b.mean(), rel=0.02)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95
    ra, rb = read_raw(tmp_path / "roi" / "raw.png").astype(float), read_raw(out / "raw.png")[crop].astype(float)
    assert ra.mean() == pytest.approx(rb.mean(), rel=0.02)


def test_raw_frame_reads_back_through_the_core_polarimetry(tmp_path):
    """The whole chain in the raw domain: mosaic, extinction, noise and the core's demosaic/Stokes
    recover the diffuse sphere's AoLP = normal azimuth and its Eq. 2 DoLP (pinhole: 1-pixel PSF)."""
    from em3d_core.polarimetry import polarimetry
    from em3d_core.sfp import dolp_diffuse
    from em3d_core.psf_stack import PSFStack
    from em3d_sim.scene import scene_from_dict
    from em3d_sim.simulate import simulate_scene

    from sim_helpers import small_camera_table

    delta = PSFStack(depths_m=np.array([0.5, 2.0]), psf=np.ones((2, 1, 1)), pixel_pitch_m=3.45e-6,
                     wavelengths_m=np.array([800e-9]))
    sc = scene_from_dict({"name": "ball", "camera": small_camera_table(96, 96, focal_length_m=0.0018),
                          "render": {"spp": 64, "seed": 1}, "lights": [{"kind": "ambient"}],
                          "objects": [{"name": "s", "shape": "sphere", "radius": 0.1, "position": [0, 0, 1.0],
                                       "material": {"model": "diffuse_polarized", "ior": 1.8, "albedo": 0.8}}]})
    simulate_scene(sc, tmp_path, psf_stack=delta, progress=False)
    cam = load_camera(tmp_path / "camera.toml")
    pol = polarimetry(read_raw(tmp_path / "raw.png"), cam)
    t = read_exr(tmp_path / "truth.exr")
    n = np.stack([t["N.X"], t["N.Y"], t["N.Z"]], -1)
    u, v = cam.pixel_rays()
    d = np.stack([u, v, np.ones_like(u)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    theta = np.arccos(np.clip(np.sum(n * -d, -1), -1, 1))
    phi = np.arctan2(n[..., 1], n[..., 0])
    sel = (t["mask"] > 0) & (theta > np.radians(45)) & (theta < np.radians(75))
    err = np.degrees(np.abs(np.angle(np.exp(2j * (pol.aolp - phi))) / 2))[sel]
    # shot noise at DoLP 0.06-0.2 spreads AoLP by a few degrees (median ~2.7 deg here); a wrong frame
    # (mirrored S2, a swapped mosaic) would put the median near 45 deg
    assert np.median(err) < 5.0, np.median(err)
    ratio = pol.dolp[sel] / dolp_diffuse(theta[sel], 1.8)
    assert abs(np.median(ratio) - 1) < 0.1
