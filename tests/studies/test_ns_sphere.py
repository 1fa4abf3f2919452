"""End to end n_s on a simulated diffuse_polarized sphere (studies.ns_sphere): the claim is
honest where the cue cannot carry the index."""
from __future__ import annotations

import pytest

from conftest import HAS_MITSUBA


@pytest.mark.skipif(not HAS_MITSUBA, reason="mitsuba not installed (pip install 'em3d[sim]')")
@pytest.mark.parametrize("n_true", [1.6, 1.8])
def test_simulated_sphere_index_is_within_its_uncertainty_and_never_claimed_wrong(tmp_path, psf_stack, n_true):
    """The study's 15 mm sphere at 0.52 m, 1024 px, 4 spp (Mitsuba, DH-PSF layers, sensor noise):
    the simulated cue's ~2.3 mm per-window noise over ~130 windows leaves n_s undetermined (sigma
    0.06-0.11, measured); the relief fit must still be within 3 sigma of the truth, and a claimed
    index within 0.03 (gates n_s_wrong). Before the robust start of the relief fit its squared
    misfit, flat under a few wrong cepstrum peaks, gave 1.403 for 1.6 and 1.440 for 1.8 with sigma
    0.03 (6 and 13 sigma off)."""
    from studies.ns_sphere import SphereSetup, measure, simulated

    m = measure(simulated(SphereSetup(), n_true, tmp_path, psf_stack=psf_stack), n_true)
    n_fit, sigma, _ = m["fit"]
    assert abs(n_fit - n_true) <= 3 * sigma, m["fit"]
    assert not m["determined"] or abs(m["error"]) < 0.03, m
