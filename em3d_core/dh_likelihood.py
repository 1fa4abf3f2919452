"""The likelihood depth cue: each window's depth by maximum likelihood against the DH PSF stack, with
its standard deviation and a test of whether the window holds a double-helix signal at all.

This is the coded-aperture depth estimator of Levin, Fergus, Durand and Freeman (SIGGRAPH 2007) and of
Zhou, Lin and Nayar (ICCV 2009), applied to the DH stack: the texture is unknown, so each window's
periodogram ``P(k)`` is taken as exponentially distributed about its expectation
``lambda(k) = S(k) G_z(k) + sigma2 G_n(k)`` (:mod:`em3d_core.dh_spectra`: the autocorrelation of the PSF
times that of the window; the texture spectrum S a nuisance), and the Whittle likelihood

    -log L(z, c) = sum_k log lambda(k) + P(k) / lambda(k)

is maximized over the depth (continuous, between the stack's depths) and the texture's log spectrum
``log S = B c`` (:func:`em3d_core.dh_spectra.texture_basis`: a smooth radial profile and a directional
term, 5 numbers by default).

The texture nuisance must be constrained. A free radial profile (S = the ring mean of P / G_z) absorbs
the radial shape of every depth's transfer and leaves only its angular structure; on a 0.55 m plane
every window then fell at 1.475 m, a deeper spurious minimum (found by trying, issue 14). A smooth
low-order ``log S`` cannot mimic the DH's fringes ``cos^2(pi k . d)`` (period ~1 / 33 cycles/pixel),
and the true depth whitens ``P / G_z``.

Steps, batched over windows (no per-window Python loops):

1. *Coarse*: every stack depth ranked by a log-spectrum regression (``log(P - noise) = log G_z + B c``
   in weighted least squares, each bin weighted by its squared share of signal: a few matrix products
   for all windows and depths, :func:`_coarse_rss`), then the Whittle likelihood, profiled over the
   texture, compared at the best ``coarse_candidates`` depths. It sees only ``|k| <= coarse_max_freq``,
   where the likelihood changes slowly enough from one stack depth to the next.
2. *Refinement*: Fisher scoring of the exact Whittle likelihood (noise included, all bins) in the
   stack position s and c, from the coarse minimum.
3. *Uncertainty*: ``sigma_s^2 = nu [F^-1]_ss`` with F the Fisher information at the estimate (the
   texture nuisance profiled out: the blind bound at the estimated spectrum) and ``nu`` the taper's
   correlation of neighbouring bins (:attr:`~em3d_core.dh_spectra.WindowSpectra.dof_factor`);
   ``sigma_z = z^2 sigma_(1/z)``.
4. *Null test*: the same window explained without the DOE -- the same texture family seen through an
   in-focus lens (``lambda_0 = exp(B c_0) G_focus + sigma2 G_n``; its Gaussian term absorbs a smooth
   blur) -- and ``llr = (NLL_0 - NLL) / nu``, about chi-square distributed with the depth's one degree
   of freedom (plus the search over depths) where there is no DH signal.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from em3d_core.dh_spectra import WindowSpectra, texture_basis

__all__ = ["LikelihoodSettings", "WindowFits", "fit_windows", "periodograms"]



@dataclass(frozen=True)
class LikelihoodSettings:
    """Numerical settings of the likelihood cue (not physics).

    radial, angular : orders of the texture's log-spectrum basis (:func:`texture_basis`).
    coarse_max_freq : highest frequency (cycles/pixel) of the coarse depth search.
    iterations : Fisher-scoring steps of the refinement (and of the null fit).
    coarse_iterations : Fisher-scoring steps of the texture fit at each candidate depth of the coarse search.
    coarse_candidates : stack depths, ranked by the log-spectrum regression, whose likelihood is compared.
    max_step : largest change of the stack position per refinement step (stack depths).
    """

    radial: int = 1
    angular: int = 1
    coarse_max_freq: float = 0.15
    iterations: int = 6
    coarse_iterations: int = 4
    coarse_candidates: int = 4
    max_step: float = 0.5


@dataclass(frozen=True)
class WindowFits:
    """Per-window results of :func:`fit_windows`, each (N,).

    position : fractional stack position s of the maximum (0 .. K - 1).
    depth_m : depth at s (m).
    sigma_m : standard deviation of depth_m (m), from the likelihood's curvature.
    llr : log-likelihood ratio of "DH signal" against "no DH signal" (per effective bin: /nu).
    nll : the Whittle negative log-likelihood at the maximum (per effective bin).
    coarse_position : the coarse search's stack position.
    """

    position: np.ndarray
    depth_m: np.ndarray
    sigma_m: np.ndarray
    llr: np.ndarray
    nll: np.ndarray
    coarse_position: np.ndarray


def periodograms(patches: np.ndarray, spectra: WindowSpectra, *, workers: int = 1) -> np.ndarray:
    """(N, M) float32 ``|FFT(w D x)|^2`` of each patch (N, n, n) at the model's bins (``D`` the
    prewhitening Laplacian; grouped bins: their mean)."""
    x = np.asarray(patches, dtype=np.float32)
    # prewhitened: the Laplacian's valid part (n - 2 samples; the model's lags see the same kernel),
    # summed in place in the order a + b + c + d - 4 e
    y = np.add(x[:, :-2, 1:-1], x[:, 2:, 1:-1])
    y += x[:, 1:-1, :-2]
    y += x[:, 1:-1, 2:]
    y -= 4 * x[:, 1:-1, 1:-1]
    y *= spectra.taper.astype(np.float32)
    f = sfft.rfft2(y, workers=workers, overwrite_x=True).reshape(y.shape[0], -1)[:, spectra.bins]
    p = np.square(f.real)
    p += np.square(f.imag)
    return spectra.aggregate(p)


def _basis(spectra: WindowSpectra, settings: LikelihoodSettings) -> np.ndarray:
    return texture_basis(spectra.kv, spectra.ku, radial=settings.radial, angular=settings.angular).astype(np.float32)


def _falling(settings: LikelihoodSettings) -> np.ndarray:
    """Upper bounds of the texture coefficients: every radial term but the level falls with |k| (a
    texture's spectrum does not rise toward high frequencies; without this bound a texture that rises
    there undoes the DH's falling transfer, and a sharp image without DH blur fits some depth)."""
    top = np.full(settings.radial + 2 + 2 * settings.angular, np.inf)
    top[1:settings.radial + 2] = 0.0
    return top


def _gram(w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, p, p) float64 ``B' W B`` of every window (weights ``w`` (N, M), basis ``b`` (M, p)): one matrix
    product with the basis's column products."""
    p = b.shape[1]
    return (w @ (b[:, :, None] * b[:, None, :]).reshape(-1, p * p)).reshape(-1, p, p).astype(np.float64)


def _smooth_fit(logp: np.ndarray, base: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least squares ``logp - base ~ b c`` per window (weights ``w`` (N, M)): c (N, p)."""
    r = logp - base
    a = _gram(w, b)
    rhs = (w * r) @ b
    return np.linalg.solve(a + 1e-9 * np.eye(b.shape[1]), rhs.astype(np.float64)[..., None])[..., 0]


def _coarse_rss(logs: np.ndarray, w: np.ndarray, logg: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Residual sums of squares (N, J) of the weighted log-spectrum regression ``logs ~ logg_j + b c``
    of every window at every candidate transfer j, c profiled out: matrix products only.

    ``logs`` (N, M), ``w`` (N, M) weights, ``logg`` (J, M), ``b`` (M, p).
    RSS_j = sum w (l - g_j)^2 - r_j' A^-1 r_j with A = B' W B (per window), r_j = B' W (l - g_j).
    """
    wl = w * logs
    s_ll = np.einsum("nm,nm->n", wl, logs, dtype=np.float64)
    s_lg = wl @ logg.T                                            # (N, J)
    s_gg = w @ (logg * logg).T                                     # (N, J)
    p = b.shape[1]
    a = _gram(w, b)
    a += 1e-6 * np.eye(p) * (np.trace(a, axis1=1, axis2=2)[:, None, None] / p + 1e-30)
    r = (wl @ b)[:, :, None] - np.stack([(w * b[:, i]) @ logg.T for i in range(p)], axis=1)   # (N, p, J)
    r = r.astype(np.float64)
    quad = np.einsum("npj,npj->nj", r, np.linalg.solve(a, r))
    return s_ll[:, None] - 2 * s_lg + s_gg - quad


def _scoring(p: np.ndarray, noise: np.ndarray, b: np.ndarray, c: np.ndarray, g_fn, s: np.ndarray | None,
             iterations: int, max_step: float, s_max: float, c_max: np.ndarray, nb: np.ndarray
             ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray | None]:
    """Damped Fisher scoring (Levenberg-Marquardt, per window) of the Whittle likelihood of
    ``lambda = exp(b c) G(s) + noise``: a step is kept only where it lowers the window's NLL.

    ``g_fn(s)`` gives (G, dG/ds) (N, M); ``s`` None fits c alone with G = g_fn(None)[0]; ``c_max``
    (p,) upper bounds of c (the projection of each step onto them); ``nb`` (M,) the bins in each entry
    (a group of n bins counts n times). Returns (s, c, nll (N,), F (N, q, q)) at the best point found;
    a fit of c alone returns None for F (its callers read c and the NLL; the last evaluation then
    skips the derivatives).

    The element-wise work runs in place in six (N, M) float32 buffers (``lambda``, its reciprocal, the
    score's residual ``P / lambda - 1``, ...; no fresh temporary per operation); the counts nb are in the
    basis's products ``nb b_i`` and ``nb b_i b_j`` (i <= j: F is symmetric), not in each window's terms."""
    pp = b.shape[1]
    n_win = p.shape[0]
    iu, ju = np.triu_indices(pp)
    bw = b * nb[:, None]                                       # (M, p) the basis, each entry counted nb times
    bbw = b[:, iu] * bw[:, ju]                                 # (M, p (p + 1) / 2) its distinct column products
    theta = c.astype(np.float64) if s is None else np.concatenate([s[:, None], c], axis=1).astype(np.float64)
    q = theta.shape[1]
    o = q - pp                                                 # c's first index in theta
    mu = np.full(n_win, 1e-3)
    best = None
    tex, sig, lam, inv, res, tmp = (np.empty(p.shape, np.float32) for _ in range(6))
    for it in range(iterations + 1):
        s_cur = None if s is None else theta[:, 0]
        c_cur = theta if s is None else theta[:, 1:]
        g, dg = g_fn(s_cur)
        np.matmul(c_cur.astype(np.float32), b.T, out=tex)
        np.clip(tex, -60, 60, out=tex)
        np.exp(tex, out=tex)                                   # (N, M) the texture's spectrum
        np.multiply(tex, g, out=sig)
        np.add(sig, noise, out=lam)
        np.divide(1.0, lam, out=inv)
        np.multiply(p, inv, out=res)                           # P / lambda
        np.log(lam, out=lam)
        lam += res
        nll = (lam @ nb).astype(np.float64)                    # sum nb (log lambda + P / lambda)
        nll = np.where(np.isfinite(nll), nll, np.inf)
        if it == iterations and s is None:                     # the NLL alone: F is not returned
            if best is None:
                return None, theta, nll, None
            better = nll < best[1]
            best[0][better], best[1][better] = theta[better], nll[better]
            break
        # d log lambda / d c_i = b_i dc and d log lambda / d s = ds: the Fisher information and the score
        # as matrix products with the basis, each entry's count nb in it (no (N, q, M) stack of derivatives)
        dc = np.multiply(sig, inv, out=sig)
        res -= 1.0                                             # P / lambda - 1
        f = np.empty((n_win, q, q))
        u = np.empty((n_win, q))
        f_cc = np.multiply(dc, dc, out=lam) @ bbw              # the distinct entries of the symmetric F_cc
        f[:, o + iu, o + ju] = f_cc
        f[:, o + ju, o + iu] = f_cc
        u[:, o:] = np.multiply(res, dc, out=tmp) @ bw
        if s is not None:
            ds = np.multiply(tex, dg, out=tex)
            ds *= inv
            f[:, 0, 1:] = f[:, 1:, 0] = np.multiply(dc, ds, out=tmp) @ bw
            f[:, 0, 0] = np.multiply(ds, ds, out=tmp) @ nb
            u[:, 0] = np.multiply(res, ds, out=tmp) @ nb
        if best is None:
            best = [theta.copy(), nll, f, u]
        else:
            better = nll < best[1]
            for slot, val in zip(best, (theta, nll, f, u)):
                slot[better] = val[better]
            mu = np.where(better, mu / 3.0, mu * 4.0)
        if it == iterations:
            break
        bf, bu = best[2], best[3]
        diag = np.einsum("nii->ni", bf)
        f_reg = bf + (mu[:, None] * diag + 1e-12 * diag.max(axis=1, keepdims=True))[:, :, None] * np.eye(q)
        step = np.linalg.solve(f_reg, bu[..., None])[..., 0]
        step = np.where(np.isfinite(step), step, 0.0)
        if s is not None:
            step[:, 0] = np.clip(step[:, 0], -max_step, max_step)
            step[:, 1:] = np.clip(step[:, 1:], -20.0, 20.0)
        else:
            step = np.clip(step, -20.0, 20.0)
        theta = best[0] + step
        if s is not None:
            theta[:, 0] = np.clip(theta[:, 0], 0.0, s_max)
        theta[:, o:] = np.minimum(theta[:, o:], c_max)
    th = best[0]
    if s is None:
        return None, th, best[1], None
    return th[:, 0], th[:, 1:], best[1], best[2]


def fit_windows(patches: np.ndarray, spectra: WindowSpectra, noise_var: np.ndarray,
                settings: LikelihoodSettings = LikelihoodSettings(), *, workers: int = 1) -> WindowFits:
    """Maximum-likelihood depth, its sigma and the null test of each window (see the module notes).

    Parameters
    ----------
    patches : (N, n, n) windows of the sliding-sum intensity (counts above dark), n = spectra.window_px.
    spectra : the stack's :class:`WindowSpectra` for this window size.
    noise_var : (N,) variance (counts^2) of one raw pixel's noise in each window (shot at the window's
        mean level, read noise, quantization).
    """
    n_win = patches.shape[0]
    if n_win == 0:
        e = np.zeros(0)
        return WindowFits(e, e, e, e, e, e)
    p = periodograms(patches, spectra, workers=workers)
    noise = (np.asarray(noise_var, dtype=np.float32)[:, None] * spectra.g_noise[None, :])
    # starts from the log of the noise-subtracted periodogram (a textureless window starts textureless)
    logs = np.subtract(p, noise)
    np.maximum(logs, np.float32(0.1) * noise, out=logs)
    logs += np.float32(1e-30)
    np.log(logs, out=logs)
    nb = spectra.n_bins
    # each bin's share of signal, squared, times its count: the weights of the log-spectrum regressions
    w = np.maximum(p, np.float32(1e-30))
    np.divide(noise, w, out=w)
    np.subtract(1.0, w, out=w)
    np.clip(w, 0.0, 1.0, out=w)
    np.square(w, out=w)
    w *= nb
    b = _basis(spectra, settings)
    c_max = _falling(settings)
    # 1. coarse search. Every stack depth ranked by a weighted log-spectrum regression (matrix products
    #    over all windows and depths at once), then the Whittle likelihood profiled over the texture at
    #    the best few, at low frequencies (where it changes slowly from one stack depth to the next)
    k = spectra.n_depths
    low = np.flatnonzero(np.hypot(spectra.kv, spectra.ku) <= settings.coarse_max_freq)
    bl = b[low]
    # the low bins' columns, C-ordered (a boolean column index gives Fortran order, which slows every
    # element-wise product with the C-ordered model arrays)
    p_l, noise_l, logs_l, w_l = (np.take(a, low, axis=1) for a in (p, noise, logs, w))
    log_g_l = np.take(spectra.log_g_self, low, axis=1)
    rss = _coarse_rss(logs_l, w_l, log_g_l, bl)
    top = np.argsort(rss, axis=1)[:, :settings.coarse_candidates]                       # (N, C)
    n_c = top.shape[1]
    rows = np.repeat(np.arange(n_win), n_c)
    g_c = np.take(spectra.g_self, low, axis=1)[top.ravel()]                             # (N C, M_low)
    c_start = np.minimum(_smooth_fit(logs_l[rows], log_g_l[top.ravel()], bl, w_l[rows]), c_max)
    _, _, nll_c, _ = _scoring(p_l[rows], noise_l[rows], bl, c_start, lambda _s: (g_c, None), None,
                              settings.coarse_iterations, 0.0, 0.0, c_max, nb[low])
    nll_c = nll_c.reshape(n_win, n_c)
    best_c = np.argmin(nll_c, axis=1)
    j = top[np.arange(n_win), best_c]
    s0 = j.astype(np.float64)
    # the texture at the chosen depth over all bins (the low bins' fit does not extrapolate), then both
    g_0 = spectra.g_self[j]
    c_start = np.minimum(_smooth_fit(logs, spectra.log_g_self[j], b, w), c_max)
    _, c_coarse, _, _ = _scoring(p, noise, b, c_start, lambda _s: (g_0, None), None, settings.coarse_iterations,
                                 0.0, 0.0, c_max, nb)
    # 2. refinement: Whittle likelihood, all bins, noise included
    s_max = float(k - 1)
    s, c, nll, f = _scoring(p, noise, b, c_coarse, lambda s_: spectra.transfer(s_), s0,
                            settings.iterations, settings.max_step, s_max, c_max, nb)
    # 3. sigma of the stack position, the texture profiled out, bins' correlation by the taper
    nu = spectra.dof_factor
    # a window without any information (all zero: an unlit part of the frame) has a zero or undefined
    # Fisher matrix; it gets no sigma instead of stopping the whole batch's inversion
    tr = np.trace(f, axis1=1, axis2=2)
    blank = ~(np.isfinite(tr) & (tr > 0))
    eye = np.eye(f.shape[1])
    with np.errstate(invalid="ignore"):
        cov = np.linalg.inv(np.where(blank[:, None, None], eye, f) + 1e-12 * eye * np.where(blank, 1.0, tr)[:, None, None])
    cov[blank] = np.nan
    sigma_s = np.sqrt(np.maximum(nu * cov[:, 0, 0], 0.0))
    z = spectra.depth_of(s)
    sigma_z = z * z * spectra.inv_step * sigma_s
    # 4. null test: no DOE, a smooth texture through an in-focus lens
    g_focus = np.broadcast_to(spectra.g_focus[None, :], p.shape)
    c0 = np.minimum(_smooth_fit(logs, np.log(spectra.g_focus)[None, :], b, w), c_max)
    _, _, nll0, _ = _scoring(p, noise, b, c0, lambda _s: (g_focus, None), None, settings.iterations, 0.0, 0.0, c_max,
                             nb)
    return WindowFits(position=s, depth_m=z, sigma_m=sigma_z, llr=(nll0 - nll) / nu, nll=nll / nu,
                      coarse_position=s0)
