"""Integrators against analytic surfaces on rectangular and non-rectangular masks."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.integration import (frankot_chellappa, log_depth_gradients, poisson_integrate,
                                   slope_gradients)

H, W = 72, 96
V, U = np.mgrid[0:H, 0:W].astype(float)


def sphere_cap():
    r, cv, cu = 150.0, H / 2, W / 2
    z = -np.sqrt(r ** 2 - (U - cu) ** 2 - (V - cv) ** 2)          # bulging toward the camera
    p = (U - cu) / -z                                             # dz/du
    q = (V - cv) / -z
    return z, p, q


def tilted_plane():
    z = 0.3 * U - 0.2 * V
    return z, np.full((H, W), 0.3), np.full((H, W), -0.2)


def sinusoid():
    ku, kv = 2 * np.pi * 2 / W, 2 * np.pi * 1 / H                 # periodic on the frame
    z = 3.0 * np.sin(ku * U) * np.cos(kv * V)
    return z, 3.0 * ku * np.cos(ku * U) * np.cos(kv * V), -3.0 * kv * np.sin(ku * U) * np.sin(kv * V)


def disk_mask():
    return (U - 40) ** 2 + (V - 30) ** 2 < 28 ** 2


def l_mask():
    m = np.zeros((H, W), bool)
    m[5:65, 5:30] = True
    m[45:65, 5:90] = True
    return m


SURFACES = {"sphere_cap": sphere_cap, "tilted_plane": tilted_plane, "sinusoid": sinusoid}


def _rms_after_offset(z, truth, m):
    d = (z - truth)[m]
    return np.sqrt(np.mean((d - d.mean()) ** 2))


@pytest.mark.parametrize("name", sorted(SURFACES))
@pytest.mark.parametrize("mask_name", ["rect", "disk", "L"])
def test_poisson_reproduces_analytic_surfaces(name, mask_name):
    truth, p, q = SURFACES[name]()
    m = {"rect": np.ones((H, W), bool), "disk": disk_mask(), "L": l_mask()}[mask_name]
    z = poisson_integrate(p, q, m)
    assert np.all(np.isnan(z[~m])) and np.all(np.isfinite(z[m]))
    span = np.ptp(truth[m])
    # the mean-of-gradients edge rule is second order: errors well below 1 % of the relief
    assert _rms_after_offset(z, truth, m) < 2e-3 * span


@pytest.mark.parametrize("name", sorted(SURFACES))
def test_frankot_chellappa_reproduces_analytic_surfaces_on_the_rectangle(name):
    truth, p, q = SURFACES[name]()
    z = frankot_chellappa(p, q)
    tol = 2e-2 if name == "sphere_cap" else 5e-3                  # curved, non-periodic: edge ringing
    assert _rms_after_offset(z, truth, np.ones((H, W), bool)) < tol * np.ptp(truth)


def test_plain_periodic_frankot_chellappa_flattens_a_plane():
    """Why the mirror extension: the periodic method loses a constant slope."""
    truth, p, q = tilted_plane()
    flat = frankot_chellappa(p, q, mirror=False)
    assert np.ptp(flat) < 0.05 * np.ptp(truth)


def test_prior_sets_the_absolute_level_and_gradients_the_shape():
    truth, p, q = sphere_cap()
    m = disk_mask()
    prior = truth + 5.0 + np.random.default_rng(0).normal(0, 2.0, truth.shape)   # offset and noisy
    z = poisson_integrate(p, q, m, prior=prior - 5.0, prior_weight=1e-3)
    assert abs(np.mean((z - truth)[m])) < 0.3               # level from the prior's mean
    assert _rms_after_offset(z, truth, m) < 0.3              # shape from the gradients, not the noise


def test_weights_ignore_corrupted_gradients():
    truth, p, q = tilted_plane()
    bad = np.zeros((H, W), bool)
    bad[20:30, 40:60] = True
    p2, q2 = p.copy(), q.copy()
    p2[bad], q2[bad] = 5.0, -5.0
    wts = np.where(bad, 0.0, 1.0)
    z = poisson_integrate(p2, q2, ~bad | True, weights=wts + 1e-6)
    assert _rms_after_offset(z, truth, ~bad) < 0.05


def test_log_depth_gradients_of_a_perspective_plane():
    """A tilted plane in 3-D: the integrated log-depth gradients give back its depth up to scale."""
    f = 800.0
    x, y = (U - W / 2) / f, (V - H / 2) / f
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    d = 1.0                                                  # plane n . P = -d
    Z = -d / (n[0] * x + n[1] * y + n[2])
    p, q = log_depth_gradients(np.broadcast_to(n, (H, W, 3)), x, y, f)
    logz = poisson_integrate(p, q)
    ratio = np.exp(logz) / Z
    assert np.ptp(ratio) / ratio.mean() < 1e-4


def test_slope_gradients_of_a_plane():
    n = np.array([0.3, -0.2, -1.0]) / np.linalg.norm([0.3, -0.2, -1.0])
    p, q = slope_gradients(np.broadcast_to(n, (4, 4, 3)))
    assert np.allclose(p, 0.3) and np.allclose(q, -0.2)


def _normal_equations(mask, weights, lam, p, q, prior):
    """The least-squares problem of :class:`PoissonSystem` written out independently: one row per pair of
    4-neighbours on the mask, weighed by the smaller pixel weight, with the mean of the two ends' gradient;
    returns (A, b) of ``A z = b`` on the mask's pixels (row-major)."""
    from scipy import sparse

    h, w = mask.shape
    idx = -np.ones((h, w), int)
    idx[mask] = np.arange(mask.sum())
    rows, cols, vals, wts, g = [], [], [], [], []
    for v in range(h):
        for u in range(w):
            for dv, du, grad in ((0, 1, p), (1, 0, q)):
                v2, u2 = v + dv, u + du
                if v2 < h and u2 < w and mask[v, u] and mask[v2, u2]:
                    r = len(wts)
                    rows += [r, r]
                    cols += [idx[v, u], idx[v2, u2]]
                    vals += [-1.0, 1.0]
                    wts.append(min(weights[v, u], weights[v2, u2]))
                    g.append(0.5 * (grad[v, u] + grad[v2, u2]))
    D = sparse.csr_matrix((vals, (rows, cols)), shape=(len(wts), int(mask.sum())))
    W = sparse.diags(wts)
    L = sparse.diags(np.full(int(mask.sum()), lam))
    b = D.T @ (W @ np.array(g))
    if lam:
        b = b + lam * prior[mask]
    return (D.T @ W @ D + L).tocsr(), b


def test_poisson_system_solves_its_normal_equations(rng):
    """PoissonSystem's solution satisfies the weighted least-squares normal equations built here from
    the definition (with and without a prior); without one it has zero mean; and ``solve_on_mask``
    gives ``solve``'s values on the mask bit for bit."""
    from em3d_core.integration import PoissonSystem

    h, w = 40, 50
    mask = np.hypot(*np.mgrid[:h, :w] - np.array([[[20]], [[24]]])) < 18
    wts = rng.uniform(0.1, 1.0, (h, w))
    for lam in (0.0, 1e-3):
        system = PoissonSystem(mask, weights=wts, prior_weight=lam)
        p, q = rng.normal(size=(2, h, w))
        prior = rng.normal(size=(h, w)) if lam else None
        z = system.solve(p, q, prior=prior)
        assert np.isfinite(z[mask]).all() and np.isnan(z[~mask]).all()
        A, b = _normal_equations(mask, wts, lam, p, q, prior)
        assert np.linalg.norm(A @ z[mask] - b) < 1e-8 * np.linalg.norm(b)
        if not lam:
            assert abs(z[mask].mean()) < 1e-12
            np.testing.assert_array_equal(system.solve_on_mask(p[mask], q[mask]), z[mask])
