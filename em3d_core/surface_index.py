"""Surface index n_s: the index that makes the polarization zenith agree with the depth (Eq. S22).

``n_s = argmin sum |theta_pol(n_s, DoLP) - theta_diff|`` over confident pixels, ``theta_pol`` the
diffuse inversion of Eq. 2 (:func:`em3d_core.sfp.zenith_from_dolp_diffuse`).

* method "grid": the authors' search, steps 0.1, then 0.01, then 0.001 around the best value.
* method "bounded": :func:`scipy.optimize.minimize_scalar` (bounded Brent) to ``xatol``, with
  weights (the improved method weighs each pixel by how strongly its zenith depends on n_s, so that
  near-frontal pixels, whose zenith hardly depends on it, do not drown the fit).

Eq. S22 compares the DoLP's zenith with the zenith of the *completed* depth, a surface smoothed at
the cue's window scale (96 px windows, Gaussian completion): its slopes are the differentiated cue
noise near the apex (zenith biased high) and flattened near the limb (biased low), so Eq. S22's
index carries both biases. The improved method's relief fit (:func:`fit_relief_index`) compares
depth *values* at the cue's own scale instead (a documented improvement, the paper's Eq. S22 stays
the paper method):

* the relief integrated from the polarization normals is averaged over each cue window with the
  cepstrum's weight (the power spectrum of a Hann-windowed patch weighs each pixel by the window
  squared times its texture energy, ~ the squared intensity S0^2: a window across a shading
  gradient, as near a limb, reads the depth of its brighter part; :func:`window_average_matrix`)
  before it is compared with that window's depth;
* the DoLP is debiased for noise (:func:`debias_dolp`): the magnitude of noisy Stokes components
  is biased up (Rice), which near a frontal apex (true DoLP ~0.001, measured ~0.015) makes the
  zenith 20-30 deg too steep and the fitted index high;
* windows whose residual is an outlier (a wrong cepstrum peak: tens of mm) are dropped (MAD clip);
* "determined" is a statistical statement: the 1-sigma uncertainty of n_s from the misfit's
  curvature, the residual variance and the effective number of independent windows (overlapping
  windows correlate, :func:`window_correlation`) must be at most ``sigma_max``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import ndimage
from scipy.optimize import minimize_scalar

from em3d_core.completion import median_inplace
from em3d_core.integration import PoissonSystem, log_depth_gradients_of
from em3d_core.sfp import normals_from_angles, zenith_from_dolp_diffuse

__all__ = ["descend_index", "fit_surface_index", "index_sensitivity", "fit_index_by_relief", "relief_misfit", "ReliefFit",
           "fit_relief_index", "window_average_matrix", "window_correlation", "stokes_noise_sigma",
           "debias_dolp", "polarization_relief"]

_MAX_SAMPLES = 200_000


def _subsample(*arrays: np.ndarray, limit: int = _MAX_SAMPLES) -> list[np.ndarray]:
    n = arrays[0].size
    step = max(1, int(np.ceil(n / limit)))
    return [a[::step] for a in arrays]


def index_sensitivity(dolp: np.ndarray, n: float, *, dn: float = 0.01) -> np.ndarray:
    """``|d theta_pol / d n_s|`` (rad per unit index) of each pixel at index ``n``."""
    lo = zenith_from_dolp_diffuse(dolp, max(n - dn, 1.0 + 1e-6))
    hi = zenith_from_dolp_diffuse(dolp, n + dn)
    return np.abs(hi - lo) / (2 * dn)


def fit_surface_index(dolp: np.ndarray, theta_ref: np.ndarray, *, weights: np.ndarray | None = None,
                      ns_min: float = 1.2, ns_max: float = 2.5, method: str = "bounded",
                      xatol: float = 1e-4) -> float:
    """Fit n_s (Eq. S22).

    Parameters
    ----------
    dolp : (N,) or any shape, DoLP of the selected pixels.
    theta_ref : same shape, zenith from the depth (rad).
    weights : same shape, optional, >= 0.
    ns_min, ns_max : search interval.
    method : "grid" (the authors' 0.1 / 0.01 / 0.001 steps) or "bounded" (Brent, to ``xatol``).

    Returns
    -------
    n_s : float (NaN if no pixel).
    """
    d = np.asarray(dolp, dtype=np.float64).ravel()
    t = np.asarray(theta_ref, dtype=np.float64).ravel()
    w = np.ones_like(d) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    ok = np.isfinite(d) & np.isfinite(t) & np.isfinite(w) & (w > 0)
    d, t, w = _subsample(d[ok], t[ok], w[ok])
    if d.size == 0:
        return float("nan")
    wsum = w.sum()

    def cost(n: float) -> float:
        return float(np.sum(w * np.abs(zenith_from_dolp_diffuse(d, n) - t)) / wsum)

    if method == "grid":
        best = ns_min
        lo, hi, step = ns_min, ns_max, 0.1
        for _ in range(3):
            grid = np.arange(lo, hi + step / 2, step)
            grid = grid[(grid > 1.0) & (grid <= ns_max + 1e-9)]
            costs = [cost(g) for g in grid]
            best = float(grid[int(np.argmin(costs))])
            lo, hi, step = max(ns_min, best - step), min(ns_max, best + step), step / 10
        return round(best, 3)
    if method != "bounded":
        raise ValueError(f"method must be 'grid' or 'bounded', got {method!r}")
    # coarse scan first (the L1 cost can have flat stretches), then Brent in the best bracket
    grid = np.linspace(ns_min, ns_max, 27)
    costs = np.array([cost(g) for g in grid])
    k = int(np.argmin(costs))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(cost, bounds=(a, b), method="bounded", options={"xatol": xatol})
    return float(res.x)


def fit_index_by_relief(cost_of_index, *, ns_min: float, ns_max: float, xatol: float = 1e-3,
                        n_scan: int = 9) -> float:
    """Minimize ``cost_of_index(n)`` over [ns_min, ns_max]: a scan, then bounded Brent to ``xatol``.

    Used by the improved method with the relief misfit of :func:`relief_misfit`, which compares the
    surface integrated from the polarization normals (zenith from Eq. 2 with index n) with the raw
    absolute depth of the diffraction cue: depths are compared, not depth *gradients*, so the
    cue's per-window noise averages out instead of being differentiated (the local slopes of the
    coarse depth, which Eq. S22 uses, are dominated by that noise on small objects).
    """
    grid = np.linspace(ns_min, ns_max, n_scan)
    costs = np.array([cost_of_index(g) for g in grid])
    if not np.any(np.isfinite(costs)):
        return float("nan")
    k = int(np.nanargmin(costs))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(cost_of_index, bounds=(a, b), method="bounded", options={"xatol": xatol})
    return float(res.x)


def relief_misfit(relief: np.ndarray, cue_log_depth: np.ndarray, weights: np.ndarray) -> float:
    """Weighted mean squared difference of log depths after removing the best offset.

    Parameters
    ----------
    relief : (K,) relative log depth of the integrated surface at the depth-cue windows.
    cue_log_depth : (K,) log of the raw cue depth there.
    weights : (K,) >= 0.
    """
    ok = np.isfinite(relief) & np.isfinite(cue_log_depth) & (weights > 0)
    if ok.sum() < 3:
        return float("nan")
    w = weights[ok]
    d = cue_log_depth[ok] - relief[ok]
    c = np.sum(w * d) / np.sum(w)
    return float(np.sum(w * (d - c) ** 2) / np.sum(w))


# ------------------------------------------------------------------ relief fit at the cue's scale
def _cepstrum_weight_1d(window_px: float, spacing_px: float, offsets: np.ndarray) -> np.ndarray:
    """Squared Hann window of ``window_px`` pixels at ``offsets`` (grid cells of ``spacing_px``) from its centre."""
    t = np.asarray(offsets, float) * spacing_px / max(window_px - 1.0, 1.0)       # -0.5 .. 0.5 inside
    return np.where(np.abs(t) < 0.5, (0.5 * (1.0 + np.cos(2 * np.pi * t))) ** 2, 0.0)


def window_average_matrix(rv: np.ndarray, ru: np.ndarray, shape: tuple[int, int], *, window_px: float,
                          spacing_px: float, cell_weights: np.ndarray | None = None):
    """Sparse (K, H*W) matrix: row k averages a grid map over cue window k with the cepstrum's weight.

    Parameters
    ----------
    rv, ru : (K,) window centres in (fractional) cells of the grid (row, col).
    shape : (H, W) of the grid.
    window_px : the sub-image size on the sensor (pixels); spacing_px : sensor pixels per grid cell.
    cell_weights : (H, W) >= 0, optional: each cell's share of the window's spectral energy besides
        the window (the squared intensity: texture fluctuations scale with the shading).

    Notes
    -----
    The cue's depth of a window is the DH rotation of its Hann-windowed power spectrum, in which each
    pixel counts with the window squared times its texture energy: the spectra of the window's parts
    add, so to first order the cepstrum's angle is their energy-weighted mean (checked against the
    cepstrum on two-shade patches, tests/core/test_surface_index.py; for angle spreads beyond ~0.03
    rad the log spectrum favours the stronger part still more). The energy is the squared local
    intensity times the texture's contrast, whose random part is not modelled. The weights are
    normalized to sum to 1 per row over the cells inside the grid.
    """
    from scipy import sparse

    rv = np.asarray(rv, float)
    ru = np.asarray(ru, float)
    h, w = shape
    half = int(np.ceil(0.5 * window_px / spacing_px)) + 1
    off = np.arange(-half, half + 1)
    cv = np.floor(rv).astype(int)[:, None] + off                     # (K, S) cell rows
    cu = np.floor(ru).astype(int)[:, None] + off
    wv = _cepstrum_weight_1d(window_px, spacing_px, cv - rv[:, None]) * ((cv >= 0) & (cv < h))
    wu = _cepstrum_weight_1d(window_px, spacing_px, cu - ru[:, None]) * ((cu >= 0) & (cu < w))
    wgt = wv[:, :, None] * wu[:, None, :]                             # (K, S, S)
    cols = np.clip(cv, 0, h - 1)[:, :, None] * w + np.clip(cu, 0, w - 1)[:, None, :]
    if cell_weights is not None:
        wgt = wgt * np.nan_to_num(np.asarray(cell_weights, float)).ravel()[cols]
    wgt /= np.maximum(wgt.sum(axis=(1, 2), keepdims=True), 1e-300)
    rows = np.broadcast_to(np.arange(rv.size)[:, None, None], wgt.shape)
    keep = wgt > 0
    return sparse.csr_matrix((wgt[keep], (rows[keep], cols[keep])), shape=(rv.size, h * w))


def window_correlation(window_px: float, stride_px: float) -> float:
    """Variance inflation of a mean over a grid of overlapping cue windows (1 = independent).

    The noise of two windows ``s`` apart correlates like their squared-Hann weights overlap
    (``rho(s) = sum w(t) w(t + s) / sum w(t)^2``, the correlation of two such averages of white
    noise); over a 2-D grid of stride ``stride_px`` the factor is ``(sum_k rho(k stride))^2``, and
    ``K / factor`` is the effective number of independent windows.
    """
    t = np.arange(-int(window_px), int(window_px) + 1, dtype=float)
    wt = _cepstrum_weight_1d(window_px, 1.0, t)
    e = np.sum(wt * wt)
    total = 0.0
    for k in range(-int(np.ceil(window_px / stride_px)), int(np.ceil(window_px / stride_px)) + 1):
        s = int(round(k * stride_px))
        total += float(np.sum(wt * np.roll(wt, s)) / e) if abs(s) < wt.size else 0.0
    return total ** 2


def stokes_noise_sigma(q: np.ndarray, u: np.ndarray, mask: np.ndarray, *, smooth_px: float = 0.0,
                       block: int = 1) -> float:
    """Noise (standard deviation per component) of the normalized Stokes ``q = S1/S0``, ``u = S2/S0``.

    From the high-pass residual (each value minus its 3x3 mean) over the segment's interior, robustly
    (MAD: the limb's curvature is a minority), scaled by the response of the residual filter to
    white noise that was first smoothed by a Gaussian of ``smooth_px`` (the improved polarimetry's
    Stokes smoothing; 0 = none). ``block`` > 1: the noise of the mean of ``block`` x ``block``
    blocks of that grid instead (neighbours are correlated by the smoothing).
    """
    imp = np.zeros((41, 41))
    imp[20, 20] = 1.0
    g = ndimage.gaussian_filter(imp, smooth_px) if smooth_px > 0 else imp

    def hp(a):
        return a - ndimage.uniform_filter(a, 3, mode="nearest")

    gb = ndimage.uniform_filter(g, block, mode="constant") if block > 1 else g
    gain = float(np.sqrt(np.sum(gb ** 2) / np.sum(hp(g) ** 2)))
    m = np.asarray(mask, bool) & np.isfinite(q) & np.isfinite(u)
    inner = np.flatnonzero(ndimage.binary_erosion(m, iterations=2))
    if inner.size < 50:
        return float("nan")
    inner = inner[::max(1, inner.size // _MAX_SAMPLES)]         # the MAD needs no more samples
    r = np.concatenate([hp(np.where(m, q, 0.0)).ravel()[inner], hp(np.where(m, u, 0.0)).ravel()[inner]])
    # (the medians reorder r, a temporary: the deviations are the same values in another order)
    med = median_inplace(r)
    return gain * 1.4826 * float(median_inplace(np.abs(r - med)))


def debias_dolp(dolp: np.ndarray, sigma: float, *, mask: np.ndarray | None = None, size: int = 1) -> np.ndarray:
    """DoLP with the noise bias of its magnitude removed: ``sqrt(max(<DoLP^2> - 2 sigma^2, 0))``.

    ``sigma`` is the noise of each normalized Stokes component (:func:`stokes_noise_sigma`, scaled to
    the grid of ``dolp``); ``E[DoLP_measured^2] = DoLP^2 + 2 sigma^2`` for Gaussian component noise.
    ``<.>`` is the mean over ``size`` x ``size`` neighbours inside ``mask`` (``size`` 1: none): the
    subtraction then acts on a less noisy estimate of DoLP^2, so that fewer values are clipped at 0
    (a per-pixel subtraction overcorrects where DoLP ~ sigma: the square root of a clipped noisy
    difference is biased).
    """
    d = np.asarray(dolp, float)
    if not np.isfinite(sigma) or sigma <= 0:
        return d
    p2 = d * d
    if size > 1:
        m = np.isfinite(p2) if mask is None else (np.asarray(mask, bool) & np.isfinite(p2))
        num = ndimage.uniform_filter(np.where(m, p2, 0.0), size, mode="constant")
        den = ndimage.uniform_filter(m.astype(float), size, mode="constant")
        p2 = np.where(m, num / np.maximum(den, 1e-12), p2)
    return np.sqrt(np.maximum(p2 - 2.0 * sigma * sigma, 0.0))


@dataclass(frozen=True)
class ReliefFit:
    """Result of :func:`fit_relief_index`.

    n_s : the fitted index (NaN: too few windows); sigma : its 1-sigma uncertainty (inf: the misfit
    has no curvature); determined : ``sigma <= sigma_max`` and not on the search bounds;
    misfit : weighted mean squared log-depth residual at n_s; windows, rejected : cue windows used and
    dropped as outliers; split : the indices of the less and the more n-sensitive half of the windows
    (the consistency test).
    """

    n_s: float
    sigma: float
    determined: bool
    misfit: float
    windows: int
    rejected: int
    split: tuple[float, float] = (float("nan"), float("nan"))


def fit_relief_index(relief_of_index: Callable[[float], np.ndarray], target: np.ndarray, *, ns_min: float,
                     ns_max: float, weights: np.ndarray | None = None, correlation: float = 1.0,
                     sigma_max: float = 0.015, clip: float = 3.5, xatol: float = 1e-3, step: float = 0.02
                     ) -> ReliefFit:
    """n_s whose polarization relief best matches the cue's log depths, with its uncertainty.

    Parameters
    ----------
    relief_of_index : n -> (K,) relative log depth of the integrated surface at the K cue windows
        (window-averaged as the cue sees it), for index n.
    target : (K,) log of the cue depths.
    weights : (K,) >= 0, optional.
    correlation : variance inflation of overlapping windows (:func:`window_correlation`).
    sigma_max : largest 1-sigma uncertainty of a *determined* index.
    clip : windows with a residual beyond ``clip`` robust standard deviations at the first fit are
        dropped (wrong cepstrum peaks), then the index is refitted.
    step : half-width (index units) of the finite difference of the misfit's curvature.

    Notes
    -----
    The start minimizes the residuals' robust scale (their median absolute deviation; unweighted)
    on the scan grid over the whole range, so that wrong cepstrum peaks cannot place it; the windows beyond ``clip``
    robust deviations there are left out, and ``c(n)``, the weighted mean squared residual after
    the best offset (:func:`relief_misfit`), is minimized by a scan and Brent
    (:func:`fit_index_by_relief`) over the whole range, then again without the outliers of that fit. About the minimum the relief is linearized, ``relief_i(n) ~ relief_i(n_s) + J_i dn``
    (``J`` by central differences ``step`` away); with the residual variance ``s^2`` (K windows, two
    parameters: offset and index) and ``K_eff = K / correlation`` independent windows the
    statistical uncertainty is ``s / sqrt(K_eff mean((J - mean J)^2))`` (Gauss-Newton,
    ``Delta chi^2 = 1``). The same linear fit on the half of the windows most sensitive to n (the
    limb's) and on the other half (the apex's) gives two indices; their difference beyond its
    noise is added in quadrature as a systematic error (the cue's slope-dependent bias, the DoLP's
    blur near the limb), and a difference above 3 combined sigma, or more than 5 % of the windows
    (at least 3) dropped as outliers, makes the index undetermined: the relief model does not
    describe the segment (two objects in one segment, a depth step). Within ``2 step`` of a search
    bound the index is undetermined as well.
    """
    t = np.asarray(target, float)
    w0 = np.ones(t.size) if weights is None else np.asarray(weights, float)
    ok = np.isfinite(t) & (w0 > 0)
    nan = ReliefFit(float("nan"), float("inf"), False, float("nan"), int(ok.sum()), 0)
    if ok.sum() < 6:
        return nan

    def cost_with(w):
        return lambda n: relief_misfit(relief_of_index(float(n)), t, w)

    def robust_scale(n: float) -> float:
        """MAD of the residuals about their median: wrong cepstrum peaks (tens of % off) do not move it."""
        r = t - relief_of_index(float(n))
        f = ok & np.isfinite(r)
        if f.sum() < 6:
            return float("nan")
        return float(np.median(np.abs(r[f] - np.median(r[f]))))

    def inliers(n: float) -> tuple[np.ndarray, np.ndarray]:
        r = t - relief_of_index(float(n))
        f = ok & np.isfinite(r)
        med = np.median(r[f])
        mad = 1.4826 * np.median(np.abs(r[f] - med))
        return f, f & (np.abs(r - med) <= clip * max(mad, 1e-12))

    # the start is robust: a handful of gross outliers dominate a squared misfit over a small relief
    # (the simulated 15 mm sphere: rms 10-18 % against a 2 mm MAD; the squared misfit was flat in n
    # and its minimum, searched only 0.2 around, landed 0.36 off), then the squared misfit over the
    # whole range on the inliers of that start, then the inliers of that fit. The start is the best
    # of the squared misfit's own scan grid (the reliefs are memoized: no extra integrations); it
    # only has to tell the inliers
    grid = np.linspace(ns_min, ns_max, 9)
    scales = np.array([robust_scale(g) for g in grid])
    if not np.any(np.isfinite(scales)):
        return nan
    n0 = float(grid[int(np.nanargmin(scales))])
    _, keep0 = inliers(n0)
    if keep0.sum() < 6:
        return nan
    n1 = fit_index_by_relief(cost_with(np.where(keep0, w0, 0.0)), ns_min=ns_min, ns_max=ns_max, xatol=xatol)
    if not np.isfinite(n1):
        return nan
    fin, keep = inliers(n1)
    w = np.where(keep, w0, 0.0)
    k = int(keep.sum())
    if k < 6:
        return nan
    cost = cost_with(w)
    lo, hi = max(ns_min, n1 - 0.2), min(ns_max, n1 + 0.2)
    n2 = float(minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": xatol}).x)
    c0 = cost(n2)
    # Gauss-Newton about n2: residual r_i = t_i - c - relief_i(n2) - J_i dn, J = d relief / dn
    na, nb = max(n2 - step, ns_min + 1e-6), min(n2 + step, ns_max)
    jac = (relief_of_index(nb) - relief_of_index(na)) / (nb - na)
    r0 = t - relief_of_index(n2)

    def linear_fit(sel):
        ws = np.where(sel, w, 0.0)
        if np.count_nonzero(ws) < 3:
            return float("nan"), float("inf")
        jc = jac - np.sum(ws * jac) / ws.sum()
        rc = r0 - np.sum(ws * r0) / ws.sum()
        info = np.sum(ws * jc * jc)
        kk = np.count_nonzero(ws)
        keff = (ws.sum() ** 2 / np.sum(ws * ws)) / max(correlation, 1.0)
        s2 = np.sum(ws * (rc - jc * (np.sum(ws * jc * rc) / info if info > 0 else 0.0)) ** 2) / ws.sum() * kk / max(kk - 2, 1)
        if not info > 0 or not s2 > 0:
            return float("nan"), float("inf")
        # info / sum(w) is the weighted mean square of J; K_eff independent windows
        return (float(n2 + np.sum(ws * jc * rc) / info),
                float(np.sqrt(s2 / (keff * info / ws.sum()))))

    n_lin, sigma = linear_fit(keep)
    # consistency: the windows most and least sensitive to n_s (the limb's and the apex's) must agree
    sens = np.abs(jac - np.median(jac[keep]))
    split = keep & (sens > np.median(sens[keep]))
    n_hi, s_hi = linear_fit(split)
    n_lo, s_lo = linear_fit(keep & ~split)
    consistent = bool(np.isfinite(n_hi) and np.isfinite(n_lo)
                      and abs(n_hi - n_lo) <= 3.0 * np.hypot(s_hi, s_lo))
    if np.isfinite(n_hi) and np.isfinite(n_lo):
        # their difference beyond its noise is a systematic error (the cue's slope-dependent bias, the
        # DoLP's blur near the limb) that the full fit, led by the limb's windows, carries as a whole
        sigma = float(np.sqrt(sigma ** 2 + max(0.0, (n_hi - n_lo) ** 2 - s_hi ** 2 - s_lo ** 2)))
    else:
        sigma = float("inf")
    on_bound = min(n2 - ns_min, ns_max - n2) < 2 * step
    rejected = int(fin.sum()) - k
    # Gaussian residuals pass a 3.5-sigma clip but for ~0.05 %; many more outliers mean the relief
    # model does not describe the segment (two objects in one segment, a depth step), so no claim
    adequate = rejected <= max(2, int(0.05 * fin.sum())) and consistent
    return ReliefFit(n2, sigma, bool(sigma <= sigma_max and not on_bound and adequate), float(c0), k, rejected,
                     (n_lo, n_hi))


def polarization_relief(dolp: np.ndarray, phi: np.ndarray, mask: np.ndarray, x: np.ndarray, y: np.ndarray,
                        rays: np.ndarray, focal_px: float, average, *, weights: np.ndarray | None = None
                        ) -> Callable[[float], Callable[[float], np.ndarray]]:
    """The relief test's model: log depth integrated from the polarization normals, seen by the cue.

    Parameters
    ----------
    dolp, phi : (H, W) DoLP and azimuth (rad) on the solve grid; mask : (H, W) bool, pixels integrated.
    x, y : (H, W) normalized image coordinates; rays : (H, W, 3) unit view rays; focal_px : focal
        length in cells of this grid.
    average : (K, H*W) sparse window averages (:func:`window_average_matrix`).
    weights : (H, W) integration weights (:class:`~em3d_core.integration.PoissonSystem`).

    Returns
    -------
    make(shift) -> relief(n): for an azimuth shift (rad; pi = the flipped field, +-pi/2 = specular) a
    function of the index giving the (K,) relative log depths at the windows (memoized: the scans and
    Brent searches revisit indices). Normals ``sin(theta) (cos(phi) e1 + sin(phi) e2) + cos(theta) e3``
    about each ray, theta from Eq. 2 (:func:`~em3d_core.sfp.zenith_from_dolp_diffuse`); integrated
    by weighted least squares (zero mean: the offset is free), extended outside ``mask`` by the
    nearest value so that windows reaching past it read the surface's edge.
    """
    dolp = np.asarray(dolp, float)
    system = PoissonSystem(mask, weights=weights)
    _, (iy, ix) = ndimage.distance_transform_edt(~mask, return_indices=True)
    # the integration reads the gradients on the solved cells only: the normals are evaluated there,
    # component by component (the same values as the (N, 3) arithmetic), and the surface is gathered
    # from the solved cells directly (each cell's nearest one: ``solve(p, q)[iy, ix]``)
    m = system.mask
    near = system.idx[iy, ix].ravel()
    rays_m = rays[m]
    zero = np.zeros(rays_m.shape[0])
    e1 = normals_from_angles(zero + np.pi / 2, zero, view_dirs=rays_m)
    e2 = normals_from_angles(zero + np.pi / 2, zero + np.pi / 2, view_dirs=rays_m)
    e3 = [np.ascontiguousarray(c) for c in normals_from_angles(zero, zero, view_dirs=rays_m).T]
    dolp_m, phi_m, x_m, y_m = dolp[m], phi[m], x[m], y[m]

    def make(shift: float) -> Callable[[float], np.ndarray]:
        a_vec = np.cos(phi_m + shift)[:, None] * e1 + np.sin(phi_m + shift)[:, None] * e2
        a = [np.ascontiguousarray(c) for c in a_vec.T]
        memo: dict[float, np.ndarray] = {}

        def relief(n: float) -> np.ndarray:
            key = float(n)
            if key not in memo:
                theta = zenith_from_dolp_diffuse(dolp_m, n)
                st, ct = np.sin(theta), np.cos(theta)
                pm, qm = log_depth_gradients_of(*(st * a[k] + ct * e3[k] for k in range(3)), x_m, y_m, focal_px)
                memo[key] = average @ system.solve_on_mask(pm, qm)[near]
            return memo[key]
        return relief
    return make


def descend_index(cost, start: float, steps: tuple[float, ...], counts: tuple[int, ...]) -> float:
    """The authors' released script's index search: from ``start``, step up by ``steps[0]`` while
    ``cost`` does not rise (at most ``counts[0]`` evaluations); where it rises, step back to the last
    value; then, from one step below that, the same with the next, finer step; the last stage's value is
    the result. ``cost``: a function of the index. A greedy descent, not a grid minimum: it stops at the
    first rise of the cost."""
    n = float(start)
    for s, (step, count) in enumerate(zip(steps, counts)):
        prev = None
        for _ in range(int(count)):
            c = float(cost(n))
            if prev is not None and c > prev:
                n -= step
                break
            prev = c
            n += step
        if s < len(steps) - 1:
            n -= step
    return round(n, 6)
