"""The driver (em3d_core.reconstruct.pipeline.reconstruct): its method check, its stage clock, and both
methods end to end on a synthetic textured plane (recon_synth: analytic two-lobe PSF and calibration,
Eq. 2 polarization, shot and read noise) against the plane's true depth."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from em3d_core.continuity import block_mean
from em3d_core.errors import InputError
from em3d_core.reconstruct import reconstruct
from em3d_core.reconstruct.result import STAGES
from recon_synth import plane_scene, synthetic_camera

Z0, TILT_DEG, N_S = 1.0, 20.0, 1.6


@pytest.fixture(scope="module")
def plane():
    """A 320 px frame of a 20 deg textured plane through (0, 0, 1 m), n_s 1.6 (another plane than
    test_reconstruct's 30 deg one at 0.8 m)."""
    cam = synthetic_camera((320, 320))
    return cam, plane_scene(cam, z0_m=Z0, tilt_rad=np.radians(TILT_DEG), n_s=N_S, rng=np.random.default_rng(7))


@pytest.mark.parametrize("method", ["fast", "Paper", " "])
def test_unknown_method_is_one_input_error_naming_the_option(plane, method):
    cam, sc = plane
    with pytest.raises(InputError) as exc:
        reconstruct(sc["raw"], cam, method=method)
    assert exc.value.field == "--method" and str(exc.value).startswith("--method: ")
    assert "'paper', 'paper-text', 'improved'" in str(exc.value) and "\n" not in str(exc.value)
    # before the frame is looked at: a frame of the wrong shape still gets the method's error
    with pytest.raises(InputError, match="--method"):
        reconstruct(sc["raw"][:, :-2], cam, method=method)


# measured (320 px frame, seed 7): mean |error| / truth paper-text 0.079 %, improved 0.043 %, paper
# 0.59 %; 99th percentile 0.29 % / 0.19 % / 1.0 %; every working-grid pixel has a depth (one segment).
# "paper" (the authors' script) has one 320 px sub-image here: a flat completed depth, so its index
# search finds no zenith to match and ends at its top (2.11), which flattens the 20 deg plane
@pytest.mark.parametrize("method, mean_bound, p99_bound", [("paper-text", 0.0025, 0.008), ("improved", 0.0015, 0.006),
                                                           ("paper", 0.01, 0.015)])
def test_both_methods_give_the_planes_depth(plane, method, mean_bound, p99_bound):
    cam, sc = plane
    res = reconstruct(sc["raw"], cam, method=method)
    assert res.method == method and res.binning == (1 if method == "paper-text" else 2)
    truth = sc["z"] if res.binning == 1 else block_mean(sc["z"], 2)
    assert res.depth.shape == truth.shape
    ok = np.isfinite(res.depth)
    assert ok.mean() > 0.95 and res.labels.max() == 1 and len(res.segments) == 1
    rel = np.abs(res.depth[ok] - truth[ok]) / truth[ok]
    assert rel.mean() < mean_bound and np.percentile(rel, 99) < p99_bound, (rel.mean(), np.percentile(rel, 99))
    # the normals face the camera and are unit where there is a depth
    n = res.normals[ok]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
    assert np.all(n[:, 2] < 0)
    # every stage of Fig. S12 is timed, and the whole
    assert list(res.timings_s) == list(STAGES) + ["total"]
    assert all(np.isfinite(t) and t >= 0 for t in res.timings_s.values())
    # the settings recorded are the camera's, with the method run
    assert res.settings == dataclasses.asdict(dataclasses.replace(cam.reconstruction, method=method))


def test_method_defaults_to_the_cameras(plane):
    cam, sc = plane
    paper_cam = dataclasses.replace(cam, reconstruction=cam.reconstruction.updated(method="paper-text"))
    res = reconstruct(sc["raw"], paper_cam)
    assert res.method == "paper-text" and res.binning == 1
    np.testing.assert_array_equal(res.depth, reconstruct(sc["raw"], cam, method="paper-text").depth)
