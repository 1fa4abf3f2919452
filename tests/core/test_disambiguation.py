"""Normals of a depth map, Eq. S21 azimuth choice, family choice (docs/design.md conventions)."""
from __future__ import annotations

import numpy as np

from em3d_core.disambiguation import (choose_family, depth_normals, reference_angles, reference_vector,
                                      resolve_azimuth, wrap_angle)
from em3d_core.sfp import angles_from_normals


def test_depth_normals_of_a_perspective_sphere():
    h = w = 81
    f = 400.0
    v, u = np.mgrid[0:h, 0:w]
    x, y = (u - 40) / f, (v - 40) / f
    d = np.stack([x, y, np.ones_like(x)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, 1.0])
    r = 0.09
    b = d @ c
    disc = b ** 2 - (c @ c - r ** 2)
    t = np.where(disc > 0, b - np.sqrt(np.abs(disc)), np.nan)
    P = d * t[..., None]
    n_true = (P - c) / r
    n = depth_normals(P[..., 2], x, y)
    inner = (u - 40) ** 2 + (v - 40) ** 2 < 25 ** 2
    cosang = np.sum(n * n_true, axis=-1)[inner]
    assert np.all(n[inner][:, 2] < 0) and np.degrees(np.arccos(np.clip(cosang, -1, 1))).max() < 0.5
    theta, phi = reference_angles(n, d)
    t2, p2 = angles_from_normals(n_true, view_dirs=d)
    assert np.nanmax(np.abs(theta - t2)[inner]) < 0.01


def test_eq_s21_keeps_the_azimuth_nearer_the_reference(rng):
    phi_true = rng.uniform(-np.pi, np.pi, 1000)
    aolp = np.mod(phi_true, np.pi)
    ref = phi_true + rng.normal(0, 0.5, 1000)            # a noisy but unbiased depth reference
    phi = resolve_azimuth(aolp, ref)
    assert np.mean(np.abs(wrap_angle(phi - phi_true)) < 1e-9) > 0.99


def test_family_choice_follows_the_depth():
    phi_ref = np.linspace(-3, 3, 200)
    w = np.ones(200)
    assert choose_family(np.mod(phi_ref, np.pi), phi_ref, w)[0] == "diffuse"
    assert choose_family(np.mod(phi_ref + np.pi / 2, np.pi), phi_ref, w)[0] == "specular"


def test_reference_vector_smooths_inside_the_region():
    theta = np.full((30, 30), 0.5)
    phi = np.zeros((30, 30))
    phi[10, 10] = np.pi                                  # one flipped, unreliable reference
    region = np.ones((30, 30), bool)
    gx, gy = reference_vector(theta, phi, region, sigma_px=3)
    assert gx[10, 10] > 0 and np.allclose(gy, 0, atol=1e-9)
