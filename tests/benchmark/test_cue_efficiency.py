"""The short version of ``python -m benchmark.cue_efficiency`` (issue 14's checks): on planes of fine
texture through the preset's PSF stack and the simulator's sensor, the likelihood cue's windows are
valid, scatter within 1.5x the blind (Whittle, leakage included) bound with honest sigmas, and the
frames without a DH signal are voids."""
from __future__ import annotations

import pytest

from benchmark.cue_efficiency import QUICK, run
from em3d_core.camera import preset_camera


@pytest.fixture(scope="module")
def result(psf_stack):
    return run(QUICK, preset_camera("em3d-prototype"), psf_stack, progress=False)


def test_planes_reach_the_bound_with_honest_sigma(result):
    for r in result["planes"]:
        assert r["coverage"] >= 0.8, r
        assert r["ratio"] <= 1.5, r                       # SD / blind bound
        assert 0.6 <= r["zscore_sd"] <= 1.4, r            # 25 windows: the z-score SD's own spread is ~0.15
        assert r["known_pct"] < r["blind_periodic_pct"] < r["blind_pct"]


def test_frames_without_a_dh_signal_are_voids(result):
    assert {r["frame"] for r in result["null"]} == set(QUICK.null_frames)
    for r in result["null"]:
        assert r["void_share"] == 1.0, r


def test_slanted_plane_is_unbiased_within_its_scatter(result):
    """A plane turned by 60 deg at 0.6 m: the windows' median error against the depth at their centres
    is within 3 standard errors of zero (a slope bias of the size the cepstrum has, 1-2 mm on the S18
    boxes' faces, would stand far outside)."""
    (r,) = result["slopes"]
    assert r["coverage"] >= 0.8, r
    se = 1.25 * r["sd_mm"] / r["valid"] ** 0.5                  # the median's standard error
    assert abs(r["bias_median_mm"]) < 3 * se and se < 0.6, r


def test_pooled_plane_is_within_its_predicted_sigma(result):
    """Each plane's sigma-weighted mean over its windows lies within 3 of its predicted sigmas (the
    windows' overlap counted) of the truth, and that sigma is within 2x the bound pooled alike."""
    for r in result["planes"]:
        assert abs(r["pooled_error_pct"]) < 3 * r["pooled_sigma_pct"], r
        assert r["pooled_sigma_pct"] < 2 * r["pooled_bound_pct"], r
