"""The Cramer-Rao bound on the relief fit's n_s (studies.ns_bound): its model, its formula against the
real estimator on noisy draws, its invariants and its command line."""
from __future__ import annotations

import json

import numpy as np
import pytest

from studies.ns_bound import BoundSetup, index_bound, main, relief_jacobian, sphere_case
from em3d_core.surface_index import fit_relief_index, window_average_matrix, window_correlation

#: a 7.5 mm sphere at 0.52 m is ~486 px across: it fills the 512 px window (60 cue windows on it)
SMALL = BoundSetup(radius_m=0.0075, front_m=0.52, size_px=512, sigma_window=0.0044, valid_share=1.0)
DRAWS = 200


@pytest.fixture(scope="module")
def case():
    return sphere_case(SMALL, 1.6)


def test_relief_at_the_true_index_is_the_true_window_depth(case):
    """Ray-traced normals about each ray (the reconstruction's azimuth frame), Eq. 2 and back, integrated
    and window-averaged, give the true window depths up to the offset: the model the bound differentiates
    is the surface (a wrong azimuth frame or sign would miss by millimetres over a 3.3 mm span)."""
    row = index_bound(case)
    assert case.windows == 60 and row.relief_span_mm > 3.0
    assert row.model_rms_mm < 0.005
    # the limb's windows are the most sensitive: a higher index flattens the relief (smaller zenith)
    jac = relief_jacobian(case)
    deep = case.log_depth > np.median(case.log_depth)
    assert np.mean(jac[deep]) < np.mean(jac[~deep])


def _fitted_indices(case, target_noise: np.ndarray, correlation: float) -> np.ndarray:
    return np.array([fit_relief_index(case.relief, case.log_depth + e, ns_min=1.2, ns_max=2.5,
                                      correlation=correlation).n_s for e in target_noise])


@pytest.mark.slow         # 200 relief fits (~6 s): the study tool, run by make test-all
def test_bound_matches_the_relief_fit_on_independent_window_noise(case):
    """200 draws of independent Gaussian noise on the K window log depths, each fitted by
    fit_relief_index (the reconstruction's estimator, ~20 ms a fit): the spread of the fitted n_s is
    the bound sigma_w / sqrt(K mean((J - mean J)^2)) (here with no window correlation), within 25 %
    (the spread of a 200-draw standard deviation is ~5 %)."""
    sigma_w = 0.0004            # a small noise: sigma_n ~0.02, well inside the search range, linear regime
    bound = index_bound(case, sigma_window=sigma_w, correlation=1.0).sigma_n
    assert 0.01 < bound < 0.04
    rng = np.random.default_rng(7)
    n_fit = _fitted_indices(case, rng.normal(0.0, sigma_w, (DRAWS, case.windows)), 1.0)
    assert np.all(np.isfinite(n_fit))
    assert abs(np.std(n_fit, ddof=1) / bound - 1) < 0.25, (np.std(n_fit, ddof=1), bound)
    assert abs(np.mean(n_fit) - case.n_true) < 4 * bound / np.sqrt(DRAWS)


@pytest.mark.slow         # 200 relief fits (~6 s): the study tool, run by make test-all
def test_bound_matches_the_relief_fit_on_overlapping_window_noise(case):
    """The windows overlap (96 px every 48 px): noise drawn as each window's squared-Hann average of a
    white field (4 px cells), scaled to sigma_w per window, correlates neighbours as window_correlation
    assumes; the fitted n_s then spreads as the bound with K_eff = K / window_correlation, within 25 %."""
    sigma_w = 0.0004
    cell = 4.0
    h, w = case.camera.frame_shape
    off = (cell - 1) / 2
    avg = window_average_matrix((case.centres_v - off) / cell, (case.centres_u - off) / cell,
                                (int(h // cell), int(w // cell)), window_px=96, spacing_px=cell)
    gain = np.sqrt(np.asarray(avg.multiply(avg).sum(axis=1)).ravel())          # sd of a window of unit white noise
    rng = np.random.default_rng(11)
    white = rng.normal(0.0, 1.0, (avg.shape[1], DRAWS))
    noise = ((avg @ white) / gain[:, None] * sigma_w).T                          # (DRAWS, K)
    corr = window_correlation(96, 48)
    # the generated neighbours correlate as the formula's rho(48 px)
    right = np.isclose(case.centres_v[:, None], case.centres_v[None, :]) & np.isclose(
        case.centres_u[None, :] - case.centres_u[:, None], 48)
    i, j = np.nonzero(right)
    rho = np.mean([np.corrcoef(noise[:, a], noise[:, b])[0, 1] for a, b in zip(i, j)])
    assert (1 + 2 * rho) ** 2 == pytest.approx(corr, abs=0.05)
    bound = index_bound(case, sigma_window=sigma_w).sigma_n
    n_fit = _fitted_indices(case, noise, corr)
    assert abs(np.std(n_fit, ddof=1) / bound - 1) < 0.25, (np.std(n_fit, ddof=1), bound)


def test_bound_is_linear_in_the_cue_noise_and_falls_with_the_radius_and_the_windows(case):
    one = index_bound(case, sigma_window=0.0044)
    two = index_bound(case, sigma_window=0.0088)
    assert two.sigma_n == pytest.approx(2 * one.sigma_n, rel=1e-12)
    assert one.sigma_window_for_001 == pytest.approx(0.0044 * 0.01 / one.sigma_n, rel=1e-12)
    quarter = index_bound(case, valid_share=0.25)
    assert quarter.sigma_n == pytest.approx(2 * one.sigma_n, rel=1e-12)
    assert quarter.k_eff == pytest.approx(one.k_eff / 4)
    sigmas = [index_bound(sphere_case(BoundSetup(radius_m=r, size_px=512, valid_share=1.0), 1.6)).sigma_n
              for r in (0.004, 0.0055, 0.0075)]
    assert sigmas[0] > sigmas[1] > sigmas[2]


def test_bound_grows_with_the_index(case):
    """Eq. 2's zenith depends less on n at a higher index: the relief changes less, sigma_n grows."""
    high = index_bound(sphere_case(SMALL, 1.8))
    assert high.sigma_n > index_bound(case).sigma_n
    assert high.d_relief_rms_mm < index_bound(case).d_relief_rms_mm


def test_cli_prints_the_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "bound.json"
    assert main(["--radius", "0.0075", "--n", "1.5", "--size", "512", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sigma_n" in text and "7.5  1.50" in text
    data = json.loads(out.read_text())
    assert data["settings"]["sigma_window"] == 0.0044 and data["settings"]["valid_share"] == 0.47
    assert data["settings"]["size_px"] == 512
    (row,) = data["rows"]
    assert row["n"] == 1.5 and row["windows"] == 60 and row["sigma_n"] > 0
    # never overwrite without --force
    assert main(["--radius", "0.0075", "--n", "1.5", "--size", "512", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["--radius", "0.0075", "--n", "1.5", "--size", "512", "--out", str(out), "--force"]) == 0


@pytest.mark.parametrize("args, word", [
    (["--size", "huge"], "--size"), (["--size", "513"], "--size"), (["--valid-share", "0"], "--valid-share"),
    (["--sigma-window", "-1"], "--sigma-window"), (["--radius", "-0.01"], "--radius"), (["--n", "0.9"], "--n"),
    (["--radius", "0.0002", "--size", "512"], "--radius"), (["--bogus"], "unrecognized"),
    (["--front", "abc"], "--front")])
def test_cli_bad_arguments_exit_2_with_one_line(capsys, args, word):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:") and word in err
