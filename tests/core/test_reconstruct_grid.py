"""The reconstruction's fast grid helpers against the plain library formulations they replace."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage

from em3d_core.reconstruct import grid as R
from em3d_core.sfp import normals_from_angles
from recon_synth import synthetic_camera


@pytest.mark.parametrize("window_px, frac", [(96, 0.25), (96, 1.0), (64, 0.5), (48, 1.0)])
def test_cell_fractions_equal_the_box_filter_at_the_window_centres(rng, window_px, frac):
    h, w, b = 131, 157, 2
    mask = ndimage.gaussian_filter(rng.random((h, w)), 4) > 0.5
    cue = SimpleNamespace(window_px=window_px, centres_v=np.sort(rng.uniform(-20, 2 * h + 20, 9)),
                          centres_u=np.sort(rng.uniform(-20, 2 * w + 20, 11)))
    size = max(1, int(round(window_px * frac / b)))
    box = ndimage.uniform_filter(mask.astype(np.float64), size=size, mode="constant")
    iv = np.clip(np.rint((cue.centres_v - 0.5) / b).astype(int), 0, h - 1)
    iu = np.clip(np.rint((cue.centres_u - 0.5) / b).astype(int), 0, w - 1)
    np.testing.assert_allclose(R.cell_fractions(mask, cue, b, frac), box[np.ix_(iv, iu)], atol=1e-6)


def test_bilinear_grid_equals_map_coordinates(rng):
    a = rng.standard_normal((13, 17))
    rv = np.linspace(-2.0, 14.5, 41)           # beyond both edges: edge values
    ru = np.linspace(-1.3, 18.0, 37)
    V, U = np.meshgrid(rv, ru, indexing="ij")
    ref = ndimage.map_coordinates(a, [V, U], order=1, mode="nearest")
    np.testing.assert_allclose(R.bilinear_grid(a, rv, ru), ref, atol=1e-12)
    out = np.full((41, 37), np.nan)
    seg = rng.random((41, 37)) > 0.5
    R.fill_box(out, seg, a, rv, ru)
    np.testing.assert_allclose(out[seg], ref[seg], atol=1e-12)
    assert np.all(np.isnan(out[~seg]))


def test_grid_rays_and_normals_about_rays_match_sfp(rng):
    cam = synthetic_camera((64, 96))
    x, y, rays = R.grid_rays(cam, (32, 48), 2)
    ref = np.stack([x, y, np.ones_like(x)], axis=-1)
    np.testing.assert_array_equal(rays, ref / np.linalg.norm(ref, axis=-1, keepdims=True))
    theta = rng.uniform(0, np.pi / 2, x.shape)
    phi = rng.uniform(-np.pi, np.pi, x.shape)
    np.testing.assert_allclose(R.normals_about_rays(theta, phi, rays),
                               normals_from_angles(theta, phi, view_dirs=rays), atol=1e-6)
