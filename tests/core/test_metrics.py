"""Metrics against analytic cases: known depth offsets, rotated normals, flipped azimuths, area averages."""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from em3d_core.cli import main
from em3d_core.errors import InputError
from em3d_core.io import write_exr, write_json
from em3d_core.metrics import (Recon, Truth, azimuth_accuracy, depth_metrics, flat_metrics, normal_metrics,
                               paper_section_error,
                               relief_metrics, resample_area, resample_truth, score, score_arrays)


def _tilted_normals(shape, tilt_rad, azimuth_rad):
    """Unit normals toward the camera with zenith ``tilt_rad`` about the optical axis and azimuth."""
    n = np.empty(shape + (3,))
    n[..., 0] = np.sin(tilt_rad) * np.cos(azimuth_rad)
    n[..., 1] = np.sin(tilt_rad) * np.sin(azimuth_rad)
    n[..., 2] = -np.cos(tilt_rad)
    return n


def _turn(n, angle):
    """Each normal turned by ``angle`` within the plane it spans with the x axis."""
    t = np.cross(n, [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    return np.cos(angle) * n + np.sin(angle) * t


def _rotate_x(n, angle):
    c, s = np.cos(angle), np.sin(angle)
    out = n.copy()
    out[..., 1] = c * n[..., 1] - s * n[..., 2]
    out[..., 2] = s * n[..., 1] + c * n[..., 2]
    return out


# ------------------------------------------------------------------------------------------ depth
def test_depth_metrics_of_a_relative_offset():
    zt = np.full((20, 30), 0.6)
    mask = np.ones_like(zt, bool)
    m = depth_metrics(zt * 1.002, zt, mask)
    assert m["normalized_error"] == pytest.approx(0.002)
    assert m["abs_rel"] == pytest.approx(0.002)
    assert m["rmse_mm"] == pytest.approx(1.2)
    assert m["bias_mm"] == pytest.approx(1.2)
    assert m["completeness"] == 1.0 and m["n_scored"] == 600


def test_depth_metrics_normalized_error_differs_from_absrel_on_a_slope():
    # constant 1 mm error over depths 0.5 and 1.5: Delta z / z = 1e-3 / 1.0, AbsRel = mean(1e-3 / z)
    zt = np.array([[0.5, 1.5]])
    m = depth_metrics(zt + 1e-3, zt, np.ones_like(zt, bool))
    assert m["normalized_error"] == pytest.approx(1e-3)
    assert m["abs_rel"] == pytest.approx(0.5 * (1e-3 / 0.5 + 1e-3 / 1.5))


def test_depth_metrics_completeness_and_mask():
    zt = np.full((10, 10), 1.0)
    z = zt.copy()
    z[:, :3] = np.nan                      # 30 % voids
    z[9, 9] = 5.0                          # a gross error outside the mask
    mask = np.ones_like(zt, bool)
    mask[9, 9] = False
    m = depth_metrics(z, zt, mask)
    assert m["completeness"] == pytest.approx(69 / 99)
    assert m["normalized_error"] == 0.0
    empty = depth_metrics(np.full_like(zt, np.nan), zt, mask)
    assert empty["completeness"] == 0.0 and np.isnan(empty["rmse_mm"])


# ----------------------------------------------------------------------------------------- normals
def test_normal_error_of_a_known_rotation():
    rng = np.random.default_rng(3)
    nt = _tilted_normals((16, 16), rng.uniform(0, 0.6, (16, 16)), rng.uniform(-np.pi, np.pi, (16, 16)))
    angle = np.radians(15.0)
    m = normal_metrics(_turn(nt, angle), nt, np.ones((16, 16), bool))
    assert m["mean_deg"] == pytest.approx(15.0, abs=1e-6)
    assert m["median_deg"] == pytest.approx(15.0, abs=1e-6)
    assert m["within_11.25_deg"] == 0.0 and m["within_22.5_deg"] == 1.0 and m["within_30_deg"] == 1.0


def test_normal_shares_and_missing_normals():
    nt = _tilted_normals((1, 4), np.zeros((1, 4)), np.zeros((1, 4)))
    n = np.stack([_rotate_x(nt[:, :1], np.radians(a))[0, 0] for a in (5, 20, 25, 40)])[None]
    n[0, 3] = np.nan
    m = normal_metrics(n, nt, np.ones((1, 4), bool))
    assert m["n"] == 3
    assert m["within_11.25_deg"] == pytest.approx(1 / 3)
    assert m["within_22.5_deg"] == pytest.approx(2 / 3)
    assert m["mean_deg"] == pytest.approx(50 / 3)


def test_azimuth_accuracy_counts_flips_and_skips_frontal_pixels():
    tilt = np.full((10, 10), 0.5)
    tilt[:, 0] = 0.01                      # nearly frontal: azimuth undefined, skipped
    nt = _tilted_normals((10, 10), tilt, np.linspace(-3, 3, 100).reshape(10, 10))
    n = nt.copy()
    n[:3, :, :2] *= -1                     # the pi ambiguity resolved wrongly on 3 rows
    m = azimuth_accuracy(n, nt, np.ones((10, 10), bool))
    assert m["n"] == 90
    assert m["accuracy"] == pytest.approx(63 / 90)


# -------------------------------------------------------------------------------------- resampling
def test_resample_area_integer_factor_is_block_mean(rng):
    a = rng.normal(size=(12, 18))
    out, cov = resample_area(a, (4, 6))
    np.testing.assert_allclose(out, a.reshape(4, 3, 6, 3).mean(axis=(1, 3)))
    np.testing.assert_allclose(cov, 1.0)


def test_resample_area_fractional_factor_by_hand(rng):
    # 3 -> 2 pixels: output 0 covers input 0 and half of input 1, output 1 the other half and input 2
    a = np.array([[1.0, 4.0, 10.0]])
    out, cov = resample_area(a, (1, 2))
    np.testing.assert_allclose(out, [[(1.0 + 0.5 * 4.0) / 1.5, (0.5 * 4.0 + 10.0) / 1.5]])
    np.testing.assert_allclose(cov, 1.0)
    # the area average conserves the integral on any ratio
    b = rng.normal(size=(35, 50))
    out, _ = resample_area(b, (15, 20))
    assert out.mean() == pytest.approx(b.mean())


def test_resample_area_weights_and_nan():
    a = np.ones((4, 4))
    a[0, 0] = np.nan
    w = np.ones((4, 4))
    w[0, 1] = 0
    out, cov = resample_area(a * 2.0, (2, 2), weights=w)
    np.testing.assert_allclose(out, 2.0)
    assert cov[0, 0] == pytest.approx(0.5) and cov[1, 1] == 1.0


def test_resample_truth_drops_mixed_footprints():
    z = np.full((8, 8), 0.6)
    z[:, 4:] = 0.9
    ids = np.zeros((8, 8), int)
    ids[:, 4:] = 1
    ids[:, 3] = 1                          # column 3 is object 1 at the near depth
    t = Truth(z=z, normals=_tilted_normals((8, 8), np.zeros((8, 8)), np.zeros((8, 8))), object_id=ids,
              mask=np.ones((8, 8), bool), objects=[])
    r = resample_truth(t, (4, 4))
    assert r.mask[:, 0].all() and not r.mask[:, 1].any() and r.mask[:, 2:].all()
    assert (r.object_id[:, 2:] == 1).all() and (r.object_id[:, 1] == -1).all()
    np.testing.assert_allclose(r.z[:, 2:], 0.9)
    np.testing.assert_allclose(np.linalg.norm(r.normals, axis=-1), 1.0)


# ---------------------------------------------------------------------------------- objects, files
def _two_object_truth():
    shape = (20, 40)
    z = np.full(shape, 0.6)
    ids = np.zeros(shape, int)
    ids[:, 20:] = 1
    ids[:2] = -1                           # background row band, not scored
    mask = ids >= 0
    objects = [{"id": 0, "name": "iron_box", "material": "iron", "ior": 2.9, "score": True},
                {"id": 1, "name": "plastic_box", "material": "abs_plastic", "ior": 1.55, "score": True}]
    n = _tilted_normals(shape, np.full(shape, 0.3), np.full(shape, 0.5))
    return Truth(z=z, normals=n, object_id=ids, mask=mask, objects=objects)


def test_object_metrics_match_segments_by_label():
    t = _two_object_truth()
    labels = np.where(t.object_id >= 0, 7 + t.object_id, -1)
    labels[5, 5] = 8                       # a stray pixel does not move the vote
    segs = [{"label": 7, "n_s": 2.7, "material": "iron", "pixels": 360},
            {"label": 8, "n_s": 1.56, "material": "ceramic", "pixels": 360}]
    m = score_arrays(Recon(z=t.z * 1.001, normals=t.normals, segments=segs, labels=labels), t)
    o = {r["name"]: r for r in m["objects"]}
    assert o["iron_box"]["n_s_error"] == pytest.approx(0.2)
    assert o["plastic_box"]["n_s"] == pytest.approx(1.56) and o["plastic_box"]["n_s_error"] == pytest.approx(0.01)
    assert o["iron_box"]["material_verdict"] == "correct" and o["plastic_box"]["material_verdict"] == "wrong"
    assert m["material_accuracy"] == 0.5
    assert m["depth"]["normalized_error"] == pytest.approx(1e-3)
    assert m["normals"]["mean_deg"] == pytest.approx(0.0, abs=1e-4) and m["azimuth"]["accuracy"] == 1.0
    flat = flat_metrics(m)
    assert flat["objects.plastic_box.n_s"] == pytest.approx(1.56) and "depth.rmse_mm" in flat


def test_score_reads_directories_and_resamples(tmp_path):
    t = _two_object_truth()
    sim, rec = tmp_path / "sim", tmp_path / "rec"
    write_exr(sim / "truth.exr", {"Z": t.z, "N.X": t.normals[..., 0], "N.Y": t.normals[..., 1],
                                  "N.Z": t.normals[..., 2], "ior": np.zeros(t.z.shape),
                                  "material": t.object_id.astype(float), "mask": t.mask.astype(float)})
    write_json(sim / "meta.json", {"objects": t.objects})
    z = np.full((10, 20), 0.603)           # half resolution, 0.5 % too far
    write_exr(rec / "depth.exr", {"Z": z, "confidence": np.ones_like(z)})
    n = t.normals[::2, ::2]
    write_exr(rec / "normals.exr", {"N.X": n[..., 0], "N.Y": n[..., 1], "N.Z": n[..., 2]})
    write_json(rec / "result.json", {"segments": []})
    m = score(rec, sim)
    assert m["grid"]["resampled"] and m["grid"]["recon_shape"] == [10, 20]
    assert m["depth"]["n_scored"] == 9 * 20
    assert m["depth"]["normalized_error"] == pytest.approx(0.005, rel=1e-4)  # float32 files

    runner = CliRunner()
    res = runner.invoke(main, ["score", str(rec), "--truth", str(sim)])
    assert res.exit_code == 0, res.output
    assert "normalized error 0.500 %" in res.output
    assert json.loads((rec / "metrics.json").read_text())["depth"]["n_valid"] == 180
    again = runner.invoke(main, ["score", str(rec), "--truth", str(sim)])
    assert again.exit_code == 2 and "--force" in again.output
    missing = runner.invoke(main, ["score", str(tmp_path / "nope"), "--truth", str(sim)])
    assert missing.exit_code == 2 and "nope" in missing.output


def test_score_refuses_a_truth_of_another_window(tmp_path):
    """A 128 px reconstruction scored against a 256 px simulation's truth was resampled onto it and
    scored (0.391 % where its own truth gives 0.605 %): the windows (result.json's window.roi,
    meta.json's settings.roi) must be the same, else exit 2 naming both."""
    t = _two_object_truth()
    sim, rec = tmp_path / "sim", tmp_path / "rec"
    write_exr(sim / "truth.exr", {"Z": t.z, "N.X": t.normals[..., 0], "N.Y": t.normals[..., 1],
                                  "N.Z": t.normals[..., 2], "ior": np.zeros(t.z.shape),
                                  "material": t.object_id.astype(float), "mask": t.mask.astype(float)})
    write_json(sim / "meta.json", {"objects": t.objects, "settings": {"roi": [1096, 896, 40, 20]}})
    z = np.full((10, 20), 0.603)
    write_exr(rec / "depth.exr", {"Z": z})
    write_json(rec / "result.json", {"segments": [], "window": {"roi": [1116, 906, 20, 10]}})
    with pytest.raises(InputError, match=r"window \[1116, 906, 20, 10\].*\[1096, 896, 40, 20\]"):
        score(rec, sim)
    res = CliRunner().invoke(main, ["score", str(rec), "--truth", str(sim)])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1, res.output
    assert "[1116, 906, 20, 10]" in res.stderr and "[1096, 896, 40, 20]" in res.stderr
    assert not (rec / "metrics.json").exists()

    write_json(rec / "result.json", {"segments": [], "window": {"roi": [1096, 896, 40, 20]}})
    assert score(rec, sim)["depth"]["normalized_error"] == pytest.approx(0.005, rel=1e-4)   # same window
    write_json(rec / "result.json", {"segments": []})                # written before windows were recorded
    assert score(rec, sim)["depth"]["normalized_error"] == pytest.approx(0.005, rel=1e-4)


def test_a_segment_spanning_object_and_background_gives_the_object_its_index():
    # one segment over a small scored disc and a larger unscored wall (a continuous scene)
    shape = (40, 40)
    v, u = np.mgrid[:40, :40]
    disc = (v - 20) ** 2 + (u - 20) ** 2 < 12 ** 2          # 452 of 1600 pixels
    ids = np.where(disc, 0, 1)
    objects = [{"id": 0, "name": "sphere", "material": "inline", "ior": 1.5, "score": True},
               {"id": 1, "name": "wall", "material": "backdrop", "ior": 1.49, "score": False}]
    t = Truth(z=np.full(shape, 0.6), normals=_tilted_normals(shape, np.zeros(shape), np.zeros(shape)),
              object_id=ids, mask=disc, objects=objects)
    segs = [{"label": 1, "n_s": 1.47, "material": "unknown", "pixels": 1600}]
    m = score_arrays(Recon(z=t.z, labels=np.ones(shape, int), segments=segs), t)
    rows = {o["name"]: o for o in m["objects"]}
    assert rows["sphere"]["n_s"] == pytest.approx(1.47) and rows["sphere"]["n_s_error"] == pytest.approx(0.03)
    assert rows["sphere"]["material_verdict"] == "n/a" and np.isnan(rows["wall"]["n_s"])


def test_an_unresolved_index_is_no_estimate():
    t = _two_object_truth()
    labels = np.where(t.object_id >= 0, t.object_id + 1, 0)
    segs = [{"label": 1, "n_s": 1.5, "n_s_resolved": False, "material": "unknown", "pixels": 360},
            {"label": 2, "n_s": 1.56, "n_s_resolved": True, "material": "abs_plastic", "pixels": 360}]
    rows = {o["name"]: o for o in score_arrays(Recon(z=t.z, labels=labels, segments=segs), t)["objects"]}
    assert np.isnan(rows["iron_box"]["n_s"]) and not rows["iron_box"]["n_s_resolved"]
    assert rows["plastic_box"]["n_s"] == pytest.approx(1.56) and rows["plastic_box"]["material_verdict"] == "correct"


def test_a_wrong_index_is_flagged_and_declining_is_not():
    """n_s_wrong: 1 for a claimed index off the truth by more than a material's tolerance (0.03), 0 for
    a close claim or none at all."""
    t = _two_object_truth()
    labels = np.where(t.object_id >= 0, t.object_id + 1, 0)
    ior = {o["name"]: float(o["ior"]) for o in t.objects}
    for claim, resolved, wrong in ((ior["plastic_box"] + 0.2, True, 1.0), (ior["plastic_box"] + 0.01, True, 0.0),
                                   (ior["plastic_box"] + 0.2, False, 0.0)):
        segs = [{"label": 1, "n_s": 1.5, "n_s_resolved": False, "pixels": 360},
                {"label": 2, "n_s": claim, "n_s_resolved": resolved, "pixels": 360}]
        m = score_arrays(Recon(z=t.z, labels=labels, segments=segs), t)
        rows = {o["name"]: o for o in m["objects"]}
        assert rows["plastic_box"]["n_s_wrong"] == wrong and rows["iron_box"]["n_s_wrong"] == 0.0
        assert flat_metrics(m)["objects.plastic_box.n_s_wrong"] == wrong


@pytest.mark.parametrize("n_true", [1.3, 1.52, 1.8])
def test_dolp_index_recovers_the_index_of_an_eq2_field(rng, n_true):
    """The index a DoLP field holds at known zeniths (Eq. 2 least squares, zeniths 20-75 deg); too few
    usable pixels give NaN."""
    from em3d_core.metrics import dolp_index
    from em3d_core.sfp import dolp_diffuse

    theta = np.radians(rng.uniform(0.0, 85.0, 5000))
    assert dolp_index(dolp_diffuse(theta, n_true), theta) == pytest.approx(n_true, abs=2e-4)
    assert np.isnan(dolp_index(dolp_diffuse(theta[:150], n_true), np.radians(np.full(150, 10.0))))


def test_score_reports_the_index_the_simulated_dolp_holds(tmp_path):
    """With the simulation's stokes.exr and camera.toml beside truth.exr, each object gets n_s_dolp (Eq. 2
    of its pinhole DoLP at the true zeniths about the camera's rays, perspective) and n_s_error_dolp."""
    from em3d_core.camera import camera_to_toml, preset_camera
    from em3d_core.sfp import dolp_diffuse

    cam = preset_camera("em3d-prototype").with_roi((1096, 896, 64, 48))
    h, w = cam.frame_shape
    x, y = cam.pixel_rays()
    d = np.stack([x, y, np.ones_like(x)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    # a plane tilted 40 deg about the vertical axis: zeniths about the rays differ from 40 deg off axis
    n = np.broadcast_to(np.array([np.sin(np.radians(40.0)), 0.0, -np.cos(np.radians(40.0))]), (h, w, 3))
    theta = np.arccos(np.clip(-np.sum(n * d, axis=-1), -1, 1))
    s0 = np.ones((h, w))
    rho = dolp_diffuse(theta, 1.62)
    sim, rec = tmp_path / "sim", tmp_path / "rec"
    write_exr(sim / "truth.exr", {"Z": np.full((h, w), 0.6), "N.X": n[..., 0], "N.Y": n[..., 1], "N.Z": n[..., 2],
                                  "ior": np.full((h, w), 1.5), "material": np.zeros((h, w)), "mask": np.ones((h, w))})
    write_exr(sim / "stokes.exr", {"S0": s0, "S1": rho * s0, "S2": np.zeros((h, w))})
    (sim / "camera.toml").write_text(camera_to_toml(cam))
    write_json(sim / "meta.json", {"objects": [{"id": 0, "name": "plane", "material": "inline", "ior": 1.5,
                                                "score": True}]})
    write_exr(rec / "depth.exr", {"Z": np.full((h, w), 0.6)})
    write_json(rec / "result.json", {"segments": [{"label": 1, "n_s": 1.60, "pixels": h * w}]})
    o = score(rec, sim)["objects"][0]
    assert o["n_s_dolp"] == pytest.approx(1.62, abs=1e-3)
    assert o["n_s_error"] == pytest.approx(0.10, abs=1e-6) and o["n_s_error_dolp"] == pytest.approx(0.02, abs=1e-3)


# ------------------------------------------------------------------------------------------ shape
def _sphere_cap_truth(shape=(48, 64), z0=0.6, r=0.02, px_m=1e-3):
    """A sphere of radius r (m) seen from the front, its centre 0.6 m + r away: Z and normals by hand."""
    v, u = np.mgrid[: shape[0], : shape[1]].astype(float)
    x, y = (u - shape[1] / 2) * px_m * 0.5, (v - shape[0] / 2) * px_m * 0.5
    rho2 = x * x + y * y
    inside = rho2 < (0.9 * r) ** 2
    z = np.where(inside, z0 + r - np.sqrt(np.clip(r * r - rho2, 0, None)), np.nan)
    nz = -np.sqrt(np.clip(r * r - rho2, 0, None)) / r
    n = np.stack([x / r, y / r, nz], axis=-1)
    n[~inside] = np.nan
    ids = np.where(inside, 0, -1)
    objects = [{"id": 0, "name": "sphere", "material": "inline", "ior": 1.5, "score": True}]
    return Truth(z=z, normals=n, object_id=ids, mask=inside, objects=objects)


def test_a_flat_plane_at_the_true_mean_scores_the_truths_own_relief():
    """The relief error of a flat answer at the right level is the standard deviation of the true depth
    (what the headline Delta z / z cannot see), and a shifted copy of the truth has no relief error."""
    t = _sphere_cap_truth()
    level = float(np.mean(t.z[t.mask]))
    flat = score_arrays(Recon(z=np.full(t.z.shape, level), normals=None), t)
    own = float(np.std(t.z[t.mask])) * 1e3
    assert flat["shape"]["relief_error_mm"] == pytest.approx(own, rel=1e-9) and own > 1.0
    lo, hi = np.percentile(t.z[t.mask], [1, 99])
    assert flat["shape"]["relief_error_rel"] == pytest.approx(own / ((hi - lo) * 1e3), rel=1e-9)
    shifted = score_arrays(Recon(z=t.z + 0.005, normals=t.normals), t)
    assert shifted["shape"]["relief_error_mm"] == pytest.approx(0.0, abs=1e-9)
    assert shifted["depth"]["normalized_error"] == pytest.approx(0.005 / np.mean(t.z[t.mask]), rel=1e-9)
    assert shifted["shape"]["normal_error_median_deg"] == pytest.approx(0.0, abs=1e-4)
    assert shifted["shape"]["normal_within_11.25_deg"] == 1.0


def test_relief_removes_each_objects_own_offset():
    t = _two_object_truth()
    z = t.z + np.where(t.object_id == 1, 0.01, -0.004)      # two levels, no shape error
    rel = relief_metrics(z, t.z, t.object_id, t.mask)
    assert rel["relief_error_mm"] == pytest.approx(0.0, abs=1e-9)
    ramp = t.z + 1e-3 * (np.arange(40)[None, :] % 20 - 9.5)     # a ramp of +-9.5 mm on each object
    rel = relief_metrics(ramp, t.z, t.object_id, t.mask)
    assert rel["objects"][0]["relief_error_mm"] == pytest.approx(np.std(np.arange(20) - 9.5), rel=1e-9)
    assert rel["objects"][0]["relief_error_rel"] == float("inf")        # a fronto-parallel truth has no range
    assert np.isnan(relief_metrics(np.full(t.z.shape, np.nan), t.z, t.object_id, t.mask)["relief_error_mm"])


def test_the_azimuth_claim_is_scored_on_the_claimed_segments_only():
    """Pixels of a segment flagged azimuth_resolved count in azimuth_claimed / azimuth_accuracy_claimed;
    the other object's flipped azimuths lower only the overall accuracy."""
    t = _two_object_truth()
    n = t.normals.copy()
    flip = t.object_id == 1
    n[flip, 0] *= -1
    n[flip, 1] *= -1
    labels = np.where(t.object_id >= 0, 1 + t.object_id, 0)
    segs = [{"label": 1, "n_s": 1.5, "pixels": 360, "azimuth_resolved": True},
            {"label": 2, "n_s": 1.5, "pixels": 360, "azimuth_resolved": False}]
    m = score_arrays(Recon(z=t.z, normals=n, segments=segs, labels=labels), t)
    assert m["shape"]["azimuth_accuracy"] == pytest.approx(0.5)
    assert m["shape"]["azimuth_claimed"] == pytest.approx(0.5)
    assert m["shape"]["azimuth_accuracy_claimed"] == 1.0
    o = {r["name"]: r for r in m["objects"]}
    assert o["plastic_box"]["azimuth_claimed"] == 0.0 and np.isnan(o["plastic_box"]["azimuth_accuracy_claimed"])
    unclaimed = score_arrays(Recon(z=t.z, normals=n), t)
    assert unclaimed["shape"]["azimuth_claimed"] == 0.0 and np.isnan(unclaimed["shape"]["azimuth_accuracy_claimed"])
    flat = flat_metrics(m)
    assert flat["shape.azimuth_claimed"] == pytest.approx(0.5) and "objects.iron_box.relief_error_mm" in flat


def test_em3d_score_reports_the_flat_planes_relief(tmp_path):
    """em3d score on a flat plane at the true mean depth: relief error = the truth's own relief RMS."""
    t = _sphere_cap_truth()
    sim, rec = tmp_path / "sim", tmp_path / "rec"
    write_exr(sim / "truth.exr", {"Z": np.nan_to_num(t.z, nan=0.0), "N.X": np.nan_to_num(t.normals[..., 0]),
                                  "N.Y": np.nan_to_num(t.normals[..., 1]), "N.Z": np.nan_to_num(t.normals[..., 2]),
                                  "material": t.object_id.astype(float), "mask": t.mask.astype(float)})
    write_json(sim / "meta.json", {"objects": t.objects})
    z32 = np.asarray(t.z, np.float32).astype(float)          # what the file holds
    level = float(np.mean(z32[t.mask]))
    write_exr(rec / "depth.exr", {"Z": np.full(t.z.shape, level)})
    res = CliRunner().invoke(main, ["score", str(rec), "--truth", str(sim)])
    assert res.exit_code == 0, res.output
    m = json.loads((rec / "metrics.json").read_text())
    own = float(np.std(z32[t.mask])) * 1e3
    assert m["shape"]["relief_error_mm"] == pytest.approx(own, rel=1e-4)
    assert f"relief error {own:.2f} mm" in res.output


# ------------------------------------------------------------------------------------------ boundaries
def _block_before_wall_truth(shape=(40, 64), edge=30, scored=(True, True)):
    """A block (id 0, 0.6 m, columns < ``edge``) 10 cm before a wall (id 1, 0.7 m), the top rows nothing."""
    z = np.where(np.arange(shape[1])[None, :] < edge, 0.6, 0.7) * np.ones((shape[0], 1))
    ids = np.where(np.arange(shape[1])[None, :] < edge, 0, 1) * np.ones((shape[0], 1), int)
    z[:4], ids[:4] = np.nan, -1
    objects = [{"id": 0, "name": "block", "score": scored[0]}, {"id": 1, "name": "wall", "score": scored[1]}]
    n = _tilted_normals(shape, np.zeros(shape), np.zeros(shape))
    return Truth(z=z, normals=n, object_id=ids, mask=ids >= 0, objects=objects)


def test_score_arrays_scores_the_label_boundaries_at_the_truth_and_binned_grids():
    t = _block_before_wall_truth()
    labels = np.where(t.object_id >= 0, t.object_id + 1, 0)      # the segments are the objects
    m = score_arrays(Recon(z=t.z, labels=labels), t)
    b = m["boundaries"]
    assert b["precision"] == 1.0 and b["recall"] == 1.0 and b["f_score"] == 1.0
    assert b["n_truth_px"] == 2 * 36 and b["n_detected_px"] == 2 * 36     # the step line, both sides
    assert flat_metrics(m)["boundaries.f_score"] == 1.0
    # a reconstruction on 2 x 2 bins: the truth map is carried to its grid, the labels still match
    m2 = score_arrays(Recon(z=t.z[::2, ::2], labels=labels[::2, ::2]), t)
    assert m2["grid"]["resampled"] and m2["boundaries"]["f_score"] == 1.0
    # the label edge 2 sensor pixels (one bin) off is within the 2 px tolerance, 6 (three bins) beyond it
    for shift, f_score in ((2, 1.0), (6, 0.0)):
        off = np.where(t.object_id >= 0, np.where(np.arange(64)[None, :] < 30 + shift, 1, 2), 0)[::2, ::2]
        assert score_arrays(Recon(z=t.z[::2, ::2], labels=off), t)["boundaries"]["f_score"] == f_score


def test_boundaries_count_only_where_an_object_is_scored_and_need_labels():
    t = _block_before_wall_truth(scored=(False, False))
    labels = np.where(t.object_id >= 0, t.object_id + 1, 0)
    b = score_arrays(Recon(z=t.z, labels=labels), t)["boundaries"]
    assert b["n_truth_px"] == 0 and b["n_detected_px"] == 0 and np.isnan(b["recall"])
    one = score_arrays(Recon(z=t.z, labels=labels), _block_before_wall_truth(scored=(False, True)))
    assert one["boundaries"]["f_score"] == 1.0                    # the wall scored: the block's contour counts
    none = score_arrays(Recon(z=t.z), t)["boundaries"]
    assert all(np.isnan(v) for v in none.values())                # no label map: nothing to score


def test_em3d_score_reads_the_segment_channel_and_reports_the_boundaries(tmp_path):
    t = _block_before_wall_truth()
    sim, rec = tmp_path / "sim", tmp_path / "rec"
    write_exr(sim / "truth.exr", {"Z": np.nan_to_num(t.z, nan=np.inf), "N.X": t.normals[..., 0],
                                  "N.Y": t.normals[..., 1], "N.Z": t.normals[..., 2], "ior": np.zeros(t.z.shape),
                                  "material": t.object_id.astype(float), "mask": t.mask.astype(float)})
    write_json(sim / "meta.json", {"objects": t.objects})
    labels = np.where(t.object_id >= 0, t.object_id + 1, 0)[::2, ::2]     # 2 x 2 bins, 0 = none
    write_exr(rec / "depth.exr", {"Z": np.full(labels.shape, 0.65), "segment": labels.astype(np.float32)})
    res = CliRunner().invoke(main, ["score", str(rec), "--truth", str(sim)])
    assert res.exit_code == 0, res.output
    assert "depth discontinuities: precision 100.0 %  recall 100.0 %  F 100.0 %" in res.output
    b = json.loads((rec / "metrics.json").read_text())["boundaries"]
    assert b["f_score"] == 1.0 and b["n_truth_px"] == b["n_detected_px"] == 2 * 18


# ------------------------------------------------------------------------------ the paper's section
def _cylinder_truth(shape=(160, 240), z0=0.62, radius_px=100.0, radius_m=0.035, top=30):
    """A vertical cylinder (axis along the rows) seen from the front, rows ``top`` down scored.

    Column u lies at x = (u - centre) * radius_m / radius_px; the depth is z0 - sqrt(R^2 - x^2) inside
    the silhouette, NaN outside it and above ``top``.
    """
    u = np.arange(shape[1]) - (shape[1] - 1) / 2
    x = u * radius_m / radius_px
    inside = np.abs(x) < radius_m
    col = np.where(inside, z0 - np.sqrt(np.clip(radius_m ** 2 - x ** 2, 0, None)), np.nan)
    z = np.repeat(col[None, :], shape[0], axis=0)
    z[:top] = np.nan
    return z, np.isfinite(z)


def test_paper_section_of_the_truth_itself_and_of_a_plane_at_the_right_depth_is_zero():
    z_true, mask = _cylinder_truth()
    assert paper_section_error(z_true, z_true, mask).error == 0.0
    plane = np.full((50, 80), 0.7)
    s = paper_section_error(plane.copy(), plane, np.ones(plane.shape, bool))
    assert s.error == 0.0 and s.rows == (0, 49) and len(s.cols) == 80   # 50 rows: shorter than the band


def test_paper_section_of_a_bias_and_of_a_scaled_relief_is_known():
    z0, r = 0.62, 0.035
    z_true, mask = _cylinder_truth(z0=z0, radius_m=r, radius_px=100.0)
    s = paper_section_error(z_true + 0.003, z_true, mask)
    assert s.error == pytest.approx(0.003 / np.nanmean(z_true[mask]), rel=1e-9)
    # half the relief: |zc - zg| = sqrt(R^2 - x^2) / 2, whose mean over the silhouette is pi R / 8 and the
    # truth's mean z0 - pi R / 4 (continuous averages; 199 sampled columns)
    half = z0 - 0.5 * (z0 - z_true)
    want = (np.pi * r / 8) / (z0 - np.pi * r / 4)
    assert paper_section_error(half, z_true, mask).error == pytest.approx(want, rel=2e-3)


def test_paper_section_band_is_centred_on_the_object_and_ignores_the_rest():
    z_true, mask = _cylinder_truth(shape=(300, 240), top=40)      # rows 40..299: centroid row 170
    z = z_true + 0.002
    s = paper_section_error(z, z_true, mask)
    assert s.rows == (120, 220)                                    # 101 rows, as the script's band
    outside = z.copy()
    outside[:120] += 0.05                                          # anything outside the band
    outside[221:] -= 0.05
    outside[10, 10] = 5.0
    assert paper_section_error(outside, z_true, mask).error == pytest.approx(s.error, rel=1e-12)
    inside = z.copy()
    inside[150, 120] = np.nan                                      # a hole: its column averages the rest
    assert paper_section_error(inside, z_true, mask).error == pytest.approx(s.error, rel=1e-12)
    assert paper_section_error(z, z_true, mask, half_rows=10).rows == (160, 180)


def test_paper_section_is_invariant_to_scale_and_column_order_and_picks_the_largest_object(rng):
    z_true, mask = _cylinder_truth()
    z = z_true * (1 + 0.01 * rng.standard_normal(z_true.shape))
    s = paper_section_error(z, z_true, mask)
    assert 0 < s.error < 0.01
    assert paper_section_error(3 * z, 3 * z_true, mask).error == pytest.approx(s.error, rel=1e-12)
    perm = rng.permutation(z.shape[1])
    assert paper_section_error(z[:, perm], z_true[:, perm], mask[:, perm]).error == pytest.approx(s.error,
                                                                                                   rel=1e-12)
    # a second, smaller scored object far off in depth takes no part in the section
    ids = np.where(mask, 0, -1)
    z2, zt2, m2 = z.copy(), z_true.copy(), mask.copy()
    z2[:20, :30], zt2[:20, :30], m2[:20, :30], ids[:20, :30] = 0.9, 1.0, True, 1
    assert paper_section_error(z2, zt2, m2, object_id=ids).error == pytest.approx(s.error, rel=1e-12)
    nothing = paper_section_error(z, z_true, np.zeros_like(mask))
    assert np.isnan(nothing.error) and nothing.rows == (-1, -1)


def test_score_reports_the_paper_section_error_on_the_superpixel_grid():
    z_true, mask = _cylinder_truth(shape=(320, 240), top=0)
    ids = np.where(mask, 0, -1)
    t = Truth(z=z_true, normals=_tilted_normals(z_true.shape, np.zeros(z_true.shape), np.zeros(z_true.shape)),
              object_id=ids, mask=mask, objects=[{"id": 0, "name": "cyl", "score": True}])
    binned = resample_truth(t, (160, 120))
    m = score_arrays(Recon(z=binned.z + 0.001), t)
    want = paper_section_error(binned.z + 0.001, binned.z, binned.mask, object_id=binned.object_id)
    assert want.rows == (30, 130)                                  # 101 superpixel rows about row 79.5 -> 80
    assert m["depth"]["paper_section_error"] == pytest.approx(want.error, rel=1e-12)
    assert flat_metrics(m)["depth.paper_section_error"] == m["depth"]["paper_section_error"]
    full = score_arrays(Recon(z=z_true + 0.001), t)                # a full-resolution grid: 201 rows
    assert full["depth"]["paper_section_error"] == pytest.approx(0.001 / np.nanmean(
        z_true[60:261][mask[60:261]]), rel=1e-9)
