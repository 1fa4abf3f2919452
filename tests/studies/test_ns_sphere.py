"""End to end n_s on a simulated diffuse_polarized sphere (studies.ns_sphere): the polarization side and
the relief fit recover the index when the cue is exact, the fit's uncertainty is honest and no tighter
than the cue allows, and the claim is never wrong."""
from __future__ import annotations

import pytest

from conftest import HAS_MITSUBA

# Measured (seeds 0-3 of the study's setup, this estimator; n_true 1.6 | 1.8), the bounds below:
# - refit with the truth cue (energy-weighted truth window depths): error +0.013 +0.005 +0.007 +0.018 |
#   +0.018 +0.019 +0.016 +0.018, sigma 0.0026-0.0101 | 0.0027-0.0162: at most 0.019 off, bound 0.04;
# - the same with the pinhole DoLP too (the estimator's own floor): error -0.009 -0.009 -0.012 -0.004 |
#   -0.004 -0.006 -0.001 -0.003: at most 0.012 off, bound 0.025;
# - the real fit's sigma over the Cramer-Rao bound of studies.ns_bound (0.072 | 0.106 at the defaults):
#   1.52 6.51 1.19 1.13 | 1.41 11.95 1.85 1.08, never below 1.08, bound 0.9; its error in sigmas
#   0.80 0.74 0.04 0.54 | 0.97 0.36 -0.48 0.86, bound 3.
# What a broken estimator gives (seed 0, truth cue): the DoLP 10 % low or high (a zenith model off by
# that much) 1.546 / 1.669 for 1.6 and 1.723 / 1.872 for 1.8, outside 0.04; a relief of the wrong sign
# (the cue mirrored about its median) 2.499, the search's edge. Before the robust start of the relief
# fit its squared misfit, flat under a few wrong cepstrum peaks, gave 1.403 for 1.6 and 1.440 for 1.8
# with the real cue (6 and 13 of its sigmas off).
TRUTH_CUE_TOL = 0.04
PINHOLE_TOL = 0.025
BOUND_FACTOR = 0.9


@pytest.mark.slow         # two sphere simulations end to end (~40 s): a study, run by make test-all
@pytest.mark.skipif(not HAS_MITSUBA, reason="mitsuba not installed (pip install 'em3d[sim]')")
@pytest.mark.parametrize("n_true", [1.6, 1.8])
def test_simulated_sphere_index_is_recovered_from_an_exact_cue_and_never_claimed_wrong(tmp_path, psf_stack, n_true):
    """The study's 15 mm sphere at 0.52 m, 1024 px, 4 spp (Mitsuba, DH-PSF layers, sensor noise).

    With the cue's window depths replaced by the truth's, the same segment, windows and fit must give
    the true index within 0.04 and a sigma under 0.03 (the polarization side carries the index), and
    also with the pinhole DoLP within 0.025. With the real cue (~2.3 mm per window, ~130 windows) the
    index is undetermined: the fit must still be within 3 sigma of the truth, its sigma no smaller than
    0.9 x the Cramer-Rao bound of the cue's noise alone (a fit claiming more than the cue carries is
    overconfident), and a claimed index within 0.03 (gates n_s_wrong)."""
    from studies.ns_bound import BoundSetup, index_bound, sphere_case
    from studies.ns_sphere import SphereSetup, measure, refit, simulated, stokes_dolp, truth_cue_depths

    sim = simulated(SphereSetup(), n_true, tmp_path, psf_stack=psf_stack)
    m = measure(sim, n_true)

    z_truth = truth_cue_depths(sim, m)
    n_t, sigma_t, _ = refit(m, cue_depth=z_truth)
    assert abs(n_t - n_true) <= TRUTH_CUE_TOL and sigma_t < 0.03, (n_t, sigma_t)
    n_p, _, _ = refit(m, cue_depth=z_truth, dolp=stokes_dolp(sim, m["result"].binning, blurred=False))
    assert abs(n_p - n_true) <= PINHOLE_TOL, n_p

    n_fit, sigma, _ = m["fit"]
    bound = index_bound(sphere_case(BoundSetup(), n_true)).sigma_n
    assert abs(n_fit - n_true) <= 3 * sigma, m["fit"]
    assert sigma >= BOUND_FACTOR * bound, (sigma, bound)
    assert not m["determined"] or abs(m["error"]) < 0.03, m
