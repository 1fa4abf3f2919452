"""n_s fit (Eq. S22) and the relief fit of the improved method (material identification: test_material_id.py)."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.sfp import dolp_diffuse
from em3d_core.surface_index import fit_index_by_relief, fit_surface_index, index_sensitivity


@pytest.mark.parametrize("n_true", [1.4, 1.55, 1.7, 1.8])
@pytest.mark.parametrize("method", ["grid", "bounded"])
def test_fit_recovers_the_index(rng, n_true, method):
    theta = rng.uniform(np.radians(10), np.radians(70), 20000)
    dolp = dolp_diffuse(theta, n_true) + rng.normal(0, 0.003, theta.size)     # sensor noise
    theta_ref = theta + rng.normal(0, np.radians(2.0), theta.size)           # depth-derived zenith
    w = index_sensitivity(np.clip(dolp, 0, 1), 1.5) if method == "bounded" else None
    n = fit_surface_index(dolp, theta_ref, weights=w, ns_min=1.2, ns_max=2.5, method=method)
    assert abs(n - n_true) < 0.01


def test_grid_search_resolves_a_thousandth():
    theta = np.linspace(0.2, 1.2, 500)
    n = fit_surface_index(dolp_diffuse(theta, 1.637), theta, method="grid")
    assert n == pytest.approx(1.637, abs=1e-3)


def test_relief_fit_minimizes_a_cost():
    n = fit_index_by_relief(lambda x: (x - 1.613) ** 2, ns_min=1.2, ns_max=2.5)
    assert n == pytest.approx(1.613, abs=1e-3)


# ------------------------------------------------------------- relief fit (improved method's n_s)
F_PX = 17151.4          # the prototype camera's focal length (pixels)
WINDOW_PX, STRIDE_PX = 96, 48


def _sphere_relief(rng, *, n_true, radius_m, front_m, cell_px, cue_noise_rel, dolp_noise=0.002):
    """A diffuse sphere on a solve grid of ``cell_px`` sensor pixels per cell: noisy Eq. 2 DoLP (noise on
    the normalized Stokes components, so its magnitude is biased up as measured), the true azimuth, and
    cue windows (96 px, stride 48 px, wholly on the sphere) whose log depth is the squared-Hann average
    of the true depth (the cepstrum's weighting) plus Gaussian noise of ``cue_noise_rel``."""
    from em3d_core.sfp import angles_from_normals, dolp_diffuse

    f = F_PX / cell_px
    r_cells = f * radius_m / front_m
    n = 2 * int(np.ceil(r_cells)) + 16
    v, u = np.mgrid[:n, :n] - (n - 1) / 2
    x, y = u / f, v / f
    d = np.stack([x, y, np.ones_like(x)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, front_m + radius_m])
    b = d @ c
    disc = b ** 2 - (c @ c - radius_m ** 2)
    hit = disc > 0
    t = b - np.sqrt(np.where(hit, disc, 0.0))
    P = d * t[..., None]
    z = np.where(hit, P[..., 2], np.nan)
    nrm = np.where(hit[..., None], (P - c) / radius_m, np.array([0.0, 0.0, -1.0]))
    theta, phi = angles_from_normals(nrm, view_dirs=d)
    p = dolp_diffuse(np.clip(theta, 0, np.pi / 2 - 1e-6), n_true)
    q = p * np.cos(2 * phi) + rng.normal(0, dolp_noise, p.shape)
    s = p * np.sin(2 * phi) + rng.normal(0, dolp_noise, p.shape)
    dolp = np.hypot(q, s)
    # cue windows wholly on the sphere, truth by direct squared-Hann sums over the cells
    half = WINDOW_PX / 2 / cell_px
    centres = np.arange(-(n // 2), n // 2 + 1) * (STRIDE_PX / cell_px) + (n - 1) / 2
    centres = centres[(centres > half) & (centres < n - 1 - half)]
    cv, cu = [a.ravel() for a in np.meshgrid(centres, centres, indexing="ij")]
    off = np.arange(-int(half) - 1, int(half) + 2)
    target, rv, ru = [], [], []
    for a, bb in zip(cv, cu):
        iv, iu = np.floor(a).astype(int) + off, np.floor(bb).astype(int) + off
        wv = np.cos(np.pi * np.clip((iv - a) * cell_px / (WINDOW_PX - 1), -0.5, 0.5)) ** 4
        wu = np.cos(np.pi * np.clip((iu - bb) * cell_px / (WINDOW_PX - 1), -0.5, 0.5)) ** 4
        ww = np.outer(wv, wu)
        zz = z[np.ix_(np.clip(iv, 0, n - 1), np.clip(iu, 0, n - 1))]
        if np.isfinite(zz[ww > 1e-3]).all():
            target.append(np.log(np.sum(ww * np.nan_to_num(zz)) / ww.sum()))
            rv.append(a)
            ru.append(bb)
    target = np.array(target) + rng.normal(0, cue_noise_rel, len(target))
    return dict(dolp=dolp, phi=phi, mask=hit, x=x, y=y, rays=d, f=f, rv=np.array(rv), ru=np.array(ru),
                target=target, q=q, s=s, dolp_noise=dolp_noise)


def _fit(pr, cell_px):
    from scipy import ndimage

    from em3d_core.surface_index import (debias_dolp, fit_relief_index, polarization_relief, stokes_noise_sigma,
                                         window_average_matrix, window_correlation)

    mask = ndimage.binary_erosion(pr["mask"], iterations=2)
    sigma = stokes_noise_sigma(pr["q"], pr["s"], mask)
    dolp = debias_dolp(pr["dolp"], sigma)
    avg = window_average_matrix(pr["rv"], pr["ru"], mask.shape, window_px=WINDOW_PX, spacing_px=cell_px)
    relief = polarization_relief(dolp, pr["phi"], mask, pr["x"], pr["y"], pr["rays"], pr["f"], avg)(0.0)
    return sigma, fit_relief_index(relief, pr["target"], ns_min=1.2, ns_max=2.5,
                                   correlation=window_correlation(WINDOW_PX, STRIDE_PX))


def test_stokes_noise_estimate_and_debiased_dolp(rng):
    """The noise of the normalized Stokes components is recovered from the data, and the debiased DoLP
    of a frontal (true DoLP ~0) area is far below the raw one."""
    pr = _sphere_relief(rng, n_true=1.5, radius_m=0.03, front_m=0.9, cell_px=16, cue_noise_rel=0.0,
                        dolp_noise=0.004)
    from em3d_core.surface_index import debias_dolp, stokes_noise_sigma

    s = stokes_noise_sigma(pr["q"], pr["s"], pr["mask"])
    assert s == pytest.approx(0.004, rel=0.15)
    apex = pr["mask"] & (np.hypot(pr["x"], pr["y"]) * F_PX < 100)          # zenith < ~5 deg
    assert np.mean(pr["dolp"][apex]) > 0.004
    assert np.mean(debias_dolp(pr["dolp"], s)[apex]) < 0.5 * np.mean(pr["dolp"][apex])


@pytest.mark.parametrize("n_true", [1.4, 1.6, 1.8])
def test_relief_fit_recovers_the_index_where_the_cue_supports_it(rng, n_true):
    """n_s within 0.01, and claimed (determined), for indices across 1.4-1.8.

    Geometry: a 6 cm sphere at 0.9 m (the speed benchmark's sphere, 2140 px across: it fills the
    sensor's height), cue windows 0.1 % precise. The index's information is ~ relief^2 x windows /
    cue noise^2: the relief changes by ~1.3 % per 0.01 of index, so 0.01 needs a relief of several
    centimetres over ~1000 windows known to ~1 mm. The simulated DH cue (recon_synth) is ~0.4 % at
    0.9 m and, on steep slopes, biased by 1-2 mm: end to end it does not support 0.01 (the sphere
    test in test_reconstruct only asks for an honest flag); this test checks the estimator where
    the information is there: the window-scale comparison, the DoLP debias and the uncertainty.
    """
    pr = _sphere_relief(rng, n_true=n_true, radius_m=0.06, front_m=0.9, cell_px=16, cue_noise_rel=0.001)
    _, fit = _fit(pr, 16)
    assert fit.determined, fit
    assert abs(fit.n_s - n_true) < 0.01, fit
    assert fit.sigma < 0.005


def test_relief_fit_flags_a_small_sphere_undetermined(rng):
    """The 15 mm calibration sphere at 0.6 m with the simulated cue's noise (~0.3 % per window): its
    7.5 mm relief is a few times the per-window noise, the index is not determined and must say so."""
    pr = _sphere_relief(rng, n_true=1.6, radius_m=0.0075, front_m=0.6, cell_px=4, cue_noise_rel=0.003)
    _, fit = _fit(pr, 4)
    assert not fit.determined, fit
    assert fit.sigma > 0.015


def test_relief_fit_does_not_claim_an_index_across_a_depth_step(rng):
    """Two objects in one segment (a sphere and, 20 cm behind it, the windows of a flat wall): no
    relief of the sphere's normals explains the step, the apex and limb halves of the windows (or
    the outliers) disagree, so no index is claimed however large the sphere."""
    pr = _sphere_relief(rng, n_true=1.5, radius_m=0.06, front_m=0.9, cell_px=16, cue_noise_rel=0.001)
    from em3d_core.surface_index import (fit_relief_index, polarization_relief, window_average_matrix,
                                         window_correlation)

    # wall windows at the grid's corners: the whole square is one segment, the wall's DoLP ~0
    n = pr["mask"].shape[0]
    corner = np.array([[4.0, 4.0], [4.0, n - 5.0], [n - 5.0, 4.0], [n - 5.0, n - 5.0]])
    rv = np.concatenate([pr["rv"], np.repeat(corner[:, 0], 40) + rng.uniform(-3, 3, 160)])
    ru = np.concatenate([pr["ru"], np.repeat(corner[:, 1], 40) + rng.uniform(-3, 3, 160)])
    target = np.concatenate([pr["target"], np.full(160, np.log(0.9 + 0.06 + 0.2)) + rng.normal(0, 0.001, 160)])
    dolp = np.where(pr["mask"], pr["dolp"], 0.0)
    mask = np.ones_like(pr["mask"])
    avg = window_average_matrix(rv, ru, mask.shape, window_px=WINDOW_PX, spacing_px=16)
    relief = polarization_relief(dolp, pr["phi"], mask, pr["x"], pr["y"], pr["rays"], pr["f"], avg)(0.0)
    fit = fit_relief_index(relief, target, ns_min=1.2, ns_max=2.5, correlation=window_correlation(WINDOW_PX, STRIDE_PX))
    assert not fit.determined, fit


def test_window_model_weighs_the_texture_energy_like_the_cepstrum(rng):
    """What the cue reads on a window that spans a shading step: the cepstrum's angle (independent
    truth: :func:`~em3d_core.cepstrum.cepstrum_rotation_batch` on textured patches through two-lobe
    PSFs) is the squared-Hann average of the local angles weighted by the texture energy, ~ the
    squared intensity (the power spectrum adds the parts' spectra), not the plain squared-Hann
    average: :func:`window_average_matrix` with ``cell_weights = S0^2`` predicts it. Left half at
    rotation 0.5 rad and intensity 1, right half 0.015 rad further and intensity 0.25 (a limb
    window's shading; 160 patches, this seed: measured 0.4999, energy-weighted 0.5009, plain 0.5075)."""
    from scipy import ndimage, signal

    from em3d_core.cepstrum import cepstrum_rotation_batch
    from em3d_core.surface_index import window_average_matrix
    from recon_synth import two_lobe_psf

    n, pad, a1, da, dark = 96, 32, 0.5, 0.015, 0.25
    big = n + 2 * pad
    left = np.zeros((big, big), bool)
    left[:, :big // 2] = True
    shade = np.where(left, 1.0, dark)
    k1, k2 = two_lobe_psf(a1), two_lobe_psf(a1 + da)
    patches = []
    for _ in range(160):
        t = ndimage.gaussian_filter(rng.standard_normal((big, big)), 1.0)
        scene = shade * (1 + 0.5 * t / t.std())
        img = (signal.fftconvolve(np.where(left, scene, 0.0), k1, mode="same")
               + signal.fftconvolve(np.where(left, 0.0, scene), k2, mode="same"))
        patches.append(img[pad:pad + n, pad:pad + n])
    measured = float(np.median(cepstrum_rotation_batch(np.array(patches, np.float32), sep_min_px=25,
                                                       sep_max_px=40).angle_rad))
    angle = np.where(left, a1, a1 + da)[pad:pad + n, pad:pad + n].ravel()
    c = np.array([(n - 1) / 2])

    def model(weights):
        return float((window_average_matrix(c, c, (n, n), window_px=n, spacing_px=1.0, cell_weights=weights) @ angle)[0])

    weighted, plain = model(shade[pad:pad + n, pad:pad + n] ** 2), model(None)
    # the cepstrum sits at (or a little beyond: the log spectrum favours the stronger part) the
    # energy-weighted average, far from the plain one
    assert abs(measured - weighted) < 0.3 * abs(measured - plain), (measured, weighted, plain)


@pytest.mark.parametrize("n_true", [1.4, 1.8])
def test_gross_outlier_windows_do_not_move_the_relief_fit(n_true):
    """Wrong cepstrum peaks (3 % of the windows 30-100 % too far: the simulated cue has ~5 % such
    windows) dominate a squared misfit over a small relief. On the 15 mm sphere at 0.52 m (12-cell
    windows, 0.1 % cue noise) the fit with them equals the fit without (the start is the residuals'
    robust scale); before, the squared misfit's start, refined only 0.2 around, claimed 1.724 for
    1.8 (sigma 0.013, 0.076 off) where the clean windows give 1.79."""
    rng = np.random.default_rng(8)
    pr = _sphere_relief(rng, n_true=n_true, radius_m=0.015, front_m=0.52, cell_px=8, cue_noise_rel=0.001)
    _, clean = _fit(pr, 8)
    k = pr["target"].size
    bad = rng.choice(k, int(0.03 * k), replace=False)
    pr["target"] = pr["target"].copy()
    pr["target"][bad] += np.log(rng.uniform(1.3, 2.0, bad.size))
    _, fit = _fit(pr, 8)
    assert fit.rejected >= bad.size
    assert abs(fit.n_s - clean.n_s) < 0.003, (fit, clean)
    assert not fit.determined or abs(fit.n_s - n_true) < 0.03, fit


def test_polarization_relief_equals_the_straightforward_integration(rng):
    """The relief model's fast path (normals and gradients component by component on the solved cells,
    :meth:`PoissonSystem.solve_on_mask`, the surface gathered from the solved cells) gives bit for bit
    the relief of the plain computation: (N, 3) normals, full-grid gradients, ``solve(p, q)[iy, ix]``."""
    from scipy import ndimage

    from em3d_core.integration import PoissonSystem, log_depth_gradients
    from em3d_core.sfp import normals_from_angles, zenith_from_dolp_diffuse
    from em3d_core.surface_index import polarization_relief, window_average_matrix

    pr = _sphere_relief(rng, n_true=1.5, radius_m=0.06, front_m=0.9, cell_px=16, cue_noise_rel=0.001)
    mask = ndimage.binary_erosion(pr["mask"], iterations=2)
    dolp = np.clip(np.nan_to_num(pr["dolp"]), 0, 1)
    avg = window_average_matrix(pr["rv"], pr["ru"], mask.shape, window_px=WINDOW_PX, spacing_px=16)
    wts = rng.uniform(0.2, 1.0, mask.shape)
    make = polarization_relief(dolp, pr["phi"], mask, pr["x"], pr["y"], pr["rays"], pr["f"], avg, weights=wts)

    system = PoissonSystem(mask, weights=wts)
    _, (iy, ix) = ndimage.distance_transform_edt(~mask, return_indices=True)
    rays_m = pr["rays"][mask]
    zero = np.zeros(rays_m.shape[0])
    e1 = normals_from_angles(zero + np.pi / 2, zero, view_dirs=rays_m)
    e2 = normals_from_angles(zero + np.pi / 2, zero + np.pi / 2, view_dirs=rays_m)
    e3 = normals_from_angles(zero, zero, view_dirs=rays_m)
    for shift in (0.0, np.pi / 2):
        relief = make(shift)
        a_vec = np.cos(pr["phi"][mask] + shift)[:, None] * e1 + np.sin(pr["phi"][mask] + shift)[:, None] * e2
        for n in (1.3, 1.5, 1.9):
            theta = zenith_from_dolp_diffuse(dolp[mask], n)[:, None]
            pm, qm = log_depth_gradients(np.sin(theta) * a_vec + np.cos(theta) * e3, pr["x"][mask], pr["y"][mask],
                                         pr["f"])
            p, q = np.zeros(mask.shape), np.zeros(mask.shape)
            p[mask], q[mask] = pm, qm
            z = system.solve(p, q)
            np.testing.assert_array_equal(system.solve_on_mask(pm, qm), z[mask])
            np.testing.assert_array_equal(relief(n), avg @ z[iy, ix].ravel())
