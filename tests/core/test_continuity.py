"""GDOLP / DCD (Eq. S20) and the block means (the segmentation helpers: test_segmentation.py)."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.continuity import block_mean, dolp_continuity


def test_block_mean_ignores_invalid_pixels():
    a = np.arange(16.0).reshape(4, 4)
    valid = np.ones((4, 4), bool)
    valid[0, 0] = False
    m = block_mean(a, 2, valid=valid)
    assert m.shape == (2, 2)
    assert m[0, 0] == (1 + 4 + 5) / 3 and m[1, 1] == (10 + 11 + 14 + 15) / 4


def test_smooth_dolp_is_continuous_and_a_step_is_not(rng):
    v, u = np.mgrid[0:400, 0:400]
    smooth = 0.05 + 0.1 * (u / 400) ** 2 + rng.normal(0, 0.003, (400, 400))
    c = dolp_continuity(smooth, factor=10)
    assert c.continuous and c.dcd < 50
    step = smooth.copy()
    step[(u - 200) ** 2 + (v - 200) ** 2 < 120 ** 2] += 0.4      # an object edge: DoLP jumps
    c2 = dolp_continuity(step, factor=10)
    assert not c2.continuous and c2.dcd >= 50
    assert c2.discontinuity.any()


@pytest.mark.parametrize("factor", [1, 2, 3, 4, 6, 9])
def test_block_share_and_block_mean_agree_with_a_plain_reshape(factor):
    from em3d_core.continuity import block_share

    rng = np.random.default_rng(factor)
    m = rng.random((103, 97)) > 0.4
    a = rng.random((103, 97))
    h, w = 103 // factor, 97 // factor
    ref_m = m[:h * factor, :w * factor].reshape(h, factor, w, factor).mean(axis=(1, 3))
    ref_a = a[:h * factor, :w * factor].reshape(h, factor, w, factor).mean(axis=(1, 3))
    np.testing.assert_allclose(block_share(m, factor), ref_m, rtol=0, atol=1e-15)
    np.testing.assert_allclose(block_mean(a, factor), ref_a, rtol=1e-14)
