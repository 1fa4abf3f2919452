"""Zenith from DoLP (diffuse closed form, specular branches), azimuth candidates, normals."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst
from scipy.optimize import brentq

from em3d_core import sfp


def test_diffuse_closed_form_round_trip():
    """theta -> DoLP (Eq. 2) -> theta within 1e-7 rad over 0-89 deg and n_s in 1.2-2.5."""
    theta = np.radians(np.linspace(0, 89, 891))[:, None]
    n = np.linspace(1.2, 2.5, 27)[None, :]
    back = sfp.zenith_from_dolp_diffuse(sfp.dolp_diffuse(theta, n), n)
    assert np.abs(back - theta).max() < 1e-7


def test_diffuse_inversion_matches_a_numerical_root():
    """Independent check: scipy's brentq on Eq. 2 itself."""
    for n in (1.3, 1.5, 2.2):
        for r in (1e-4, 0.05, 0.2, 0.9 * sfp.dolp_diffuse_max(n)):
            ref = brentq(lambda t: sfp.dolp_diffuse(t, n) - r, 0, np.pi / 2, xtol=1e-15)
            assert sfp.zenith_from_dolp_diffuse(r, n) == pytest.approx(ref, abs=1e-9)


def test_diffuse_limits_and_clamping():
    n = 1.5
    assert sfp.dolp_diffuse(np.pi / 2, n) == pytest.approx((n**2 - 1) / (n**2 + 1))
    assert sfp.zenith_from_dolp_diffuse(0.0, n) == 0.0
    np.testing.assert_array_equal(sfp.zenith_from_dolp_diffuse([0.5, 0.99, 1.0], n), np.pi / 2)
    assert sfp.zenith_from_dolp_diffuse(-0.1, n) == 0.0
    with pytest.raises(ValueError):
        sfp.zenith_from_dolp_diffuse(0.1, 1.0)


def test_diffuse_dolp_is_eq2_literally():
    """Eq. 2 typed in from the paper, once, as the reference."""
    t, n = 0.7, 1.7
    s = np.sin(t)
    ref = ((n - 1 / n) ** 2 * s**2) / (2 + 2 * n**2 - (n + 1 / n) ** 2 * s**2 + 4 * np.cos(t) * np.sqrt(n**2 - s**2))
    assert sfp.dolp_diffuse(t, n) == pytest.approx(ref, rel=1e-14)


def test_specular_model_both_branches():
    n = np.linspace(1.2, 2.5, 14)[None, :]
    tb = np.arctan(n)
    assert np.allclose(sfp.dolp_specular(tb, n), 1.0)
    theta = np.radians(np.linspace(0.5, 89.5, 179))[:, None]
    r = sfp.dolp_specular(theta, n)
    low, high = sfp.zenith_from_dolp_specular(r, n)
    assert np.all(low <= tb + 1e-12) and np.all(high >= tb - 1e-12)
    np.testing.assert_allclose(sfp.dolp_specular(low, n), r, atol=1e-12)
    np.testing.assert_allclose(sfp.dolp_specular(high, n), r, atol=1e-12)
    truth_branch = np.where(theta <= tb, low, high)
    away = np.abs(theta - tb) > np.radians(1)        # square-root sensitivity at the Brewster angle
    assert np.abs(truth_branch - theta)[away].max() < 1e-9


def test_specular_model_matches_fresnel():
    """S14 equals (Rs - Rp)/(Rs + Rp) from the Fresnel coefficients S9-S10 (n1 = 1)."""
    t, n = np.radians(np.linspace(1, 89, 50)), 1.6
    tt = np.arcsin(np.sin(t) / n)
    rs = (np.cos(t) - n * np.cos(tt)) / (np.cos(t) + n * np.cos(tt))
    rp = (n * np.cos(t) - np.cos(tt)) / (np.cos(tt) + n * np.cos(t))
    np.testing.assert_allclose(sfp.dolp_specular(t, n), (rs**2 - rp**2) / (rs**2 + rp**2), rtol=1e-12)


def test_specular_endpoints():
    low, high = sfp.zenith_from_dolp_specular([0.0, 1.0], 1.5)
    assert low[0] == 0.0 and high[0] == pytest.approx(np.pi / 2)
    assert low[1] == pytest.approx(np.arctan(1.5), abs=1e-6) and high[1] == pytest.approx(np.arctan(1.5), abs=1e-6)


@settings(max_examples=100, deadline=None)
@given(hst.floats(-0.5, 1.5, allow_nan=False), hst.floats(1.01, 3.0))
def test_zenith_properties(r, n):
    t = sfp.zenith_from_dolp_diffuse(r, n)
    assert np.isfinite(t) and 0 <= t <= np.pi / 2
    low, high = sfp.zenith_from_dolp_specular(r, n)
    assert 0 <= low <= np.arctan(n) + 1e-12 <= high + 2e-12 <= np.pi / 2 + 2e-12


def test_azimuth_candidates():
    a = np.array([0.0, 0.5, 3.0])
    d = sfp.azimuth_candidates(a, family="diffuse")
    s = sfp.azimuth_candidates(a, family="specular")
    def same(x, y):
        return np.allclose(np.cos(x - y), 1)
    assert same(d[0], a) and same(d[1], a + np.pi)
    assert same(s[0], a + np.pi / 2) and same(s[1], a - np.pi / 2)
    assert np.all((d >= -np.pi) & (d < np.pi)) and np.all((s >= -np.pi) & (s < np.pi))
    with pytest.raises(ValueError):
        sfp.azimuth_candidates(a, family="glossy")


def test_normals_orthographic_frame(rng):
    theta, phi = rng.uniform(0, np.pi / 2 - 0.01, 100), rng.uniform(-np.pi, np.pi, 100)
    nrm = sfp.normals_from_angles(theta, phi)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1)
    assert np.all(nrm[:, 2] < 0)                                     # toward the camera
    np.testing.assert_allclose(np.arccos(-nrm[:, 2]), theta, atol=1e-12)
    np.testing.assert_allclose(np.arctan2(nrm[:, 1], nrm[:, 0]), phi, atol=1e-12)   # docs/design.md azimuth
    t2, p2 = sfp.angles_from_normals(nrm)
    np.testing.assert_allclose(t2, theta, atol=1e-12)
    np.testing.assert_allclose(p2, phi, atol=1e-12)
    # a wall facing the camera
    np.testing.assert_allclose(sfp.normals_from_angles(0.0, 1.0), [0, 0, -1], atol=1e-15)


def test_normals_perspective_frame(rng):
    d = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), np.ones(50)])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    theta, phi = rng.uniform(0, 1.4, 50), rng.uniform(-np.pi, np.pi, 50)
    nrm = sfp.normals_from_angles(theta, phi, view_dirs=d)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1)
    # theta is the angle to the direction toward the camera, -d
    np.testing.assert_allclose(np.arccos(np.sum(nrm * -d, axis=-1)), theta, atol=1e-10)
    t2, p2 = sfp.angles_from_normals(nrm, view_dirs=d)
    np.testing.assert_allclose(t2, theta, atol=1e-10)
    np.testing.assert_allclose(np.cos(p2 - phi), 1, atol=1e-12)
    # on the optical axis the perspective frame is the orthographic one
    axis = np.tile([0.0, 0.0, 1.0], (50, 1))
    np.testing.assert_allclose(sfp.normals_from_angles(theta, phi, view_dirs=axis),
                               sfp.normals_from_angles(theta, phi), atol=1e-15)
    e1, e2, e3 = sfp.ray_frame(d)
    for a, b in ((e1, e2), (e1, e3), (e2, e3)):
        np.testing.assert_allclose(np.sum(a * b, axis=-1), 0, atol=1e-12)


def test_image_angle_to_ray_angle(rng):
    """A transverse direction at angle p about the ray, seen in the image plane, maps back to p."""
    d = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.4, 0.4, 200), np.ones(200)])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    p = rng.uniform(0, np.pi, 200)
    e1, e2, _ = sfp.ray_frame(d)
    e = np.cos(p)[:, None] * e1 + np.sin(p)[:, None] * e2
    seen = np.mod(np.arctan2(e[:, 1], e[:, 0]), np.pi)
    back = sfp.ray_angle_from_image_angle(seen, d)
    np.testing.assert_allclose(np.sin(back - p), 0, atol=1e-12)
    on_axis = sfp.ray_angle_from_image_angle(seen, np.tile([0.0, 0.0, 1.0], (200, 1)))
    np.testing.assert_allclose(np.sin(on_axis - seen), 0, atol=1e-12)


def test_specular_one_index_matches_per_pixel_indices(rng):
    """The tabulated path (one n) and the bisection path (n per pixel) find the same roots."""
    r = rng.uniform(0, 1, 500)
    for n in (1.3, 1.9):
        a_low, a_high = sfp.zenith_from_dolp_specular(r, n)
        b_low, b_high = sfp.zenith_from_dolp_specular(r, np.full_like(r, n))
        tb = np.arctan(n)
        far = (np.abs(a_low - tb) > np.radians(1)) & (a_low > np.radians(1))
        np.testing.assert_allclose(a_low[far], b_low[far], atol=1e-10)
        far = np.abs(a_high - tb) > np.radians(1)
        np.testing.assert_allclose(a_high[far], b_high[far], atol=1e-10)
