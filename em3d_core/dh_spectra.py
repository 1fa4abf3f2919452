"""Expected power spectra of a window seen through the double-helix PSF stack: the shared model of the
likelihood depth cue (:mod:`em3d_core.dh_likelihood`) and of its Cramer-Rao bounds
(:mod:`em3d_core.cue_bound`).

Image model. A window of the polarization-free intensity (the sliding 2 x 2 sum of the raw mosaic,
:func:`em3d_core.depth_cue.s0_sliding_sum`) of a fronto-parallel textured surface at depth z is

    y = b * h_z * t + n,

with ``t`` the texture (radiance per raw pixel, in counts), ``h_z`` the PSF of depth z (a kernel of
the stack, linearly interpolated in 1/z between its depths like :meth:`PSFStack.kernel_at`), ``b``
the 2 x 2 box of the sliding sum and ``n`` the sum of four independent raw pixels' shot, read and
quantization noise (variance ``sigma2`` each; its autocorrelation is ``sigma2 * (b (x) b)``).

For a texture whose power spectrum S varies slowly over a few frequency bins, the expected
periodogram of the window tapered by ``w`` is (the autocorrelation theorem)

    E |FFT(w y)|^2 (k) = S(k) G_z(k) + sigma2 G_n(k),
    G_z = DFT[ fold( a_w . a_{b h_z} ) ],   G_n = DFT[ fold( a_w . a_b ) ],

with ``a_f`` the autocorrelation of f and ``fold`` the sum over lags congruent modulo the window size:
the autocorrelation of the PSF times that of the window -- the window's leakage included. Between two
stack depths (weight t of the farther one) the PSF is ``(1 - t) h_0 + t h_1``, so

    G(t) = (1 - t)^2 G_00 + t^2 G_11 + 2 t (1 - t) G_01

with ``G_01`` the (symmetrized) cross term; it is exact for the stack's own interpolation.

Without a taper (a negative ``taper_alpha``) the same code gives the field's spectrum itself sampled on the
window's frequency grid (``a_w = 1``): ``S |H_z B|^2 + sigma2 |B|^2``, the model of the bounds.

Frequencies are cycles per pixel on the ``(n, n // 2 + 1)`` grid of ``scipy.fft.rfft2``; only one
bin of each conjugate pair is kept (:func:`half_plane_bins`), without the DC and the lowest
``min_radius_bins`` rings (the window mean's removal and the texture's leakage live there).
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from em3d_core.psf_stack import PSFStack

__all__ = ["WindowSpectra", "window_spectra", "half_plane_bins", "taper_2d", "texture_basis"]


def taper_2d(n: int, alpha: float) -> np.ndarray:
    """(n, n) separable Tukey taper of cosine fraction ``alpha`` (1: the Hann window, 0: none), float64."""
    from scipy.signal.windows import tukey

    w = tukey(n, alpha, sym=True) if alpha > 0 else np.ones(n)
    return np.outer(w, w)


def half_plane_bins(n: int, *, min_radius_bins: float, max_freq: float = 0.5) -> np.ndarray:
    """Flat indices into the ``(n, n // 2 + 1)`` rfft2 grid of one bin per conjugate pair, with
    ``min_radius_bins <= |k| n`` and ``|k| <= max_freq`` (cycles/pixel); the Nyquist row and column,
    which hold self-conjugate bins, are left out."""
    kv = sfft.fftfreq(n)[:, None]
    ku = sfft.rfftfreq(n)[None, :]
    r = np.hypot(kv, ku)
    keep = (r * n >= min_radius_bins) & (r <= max_freq) & (np.abs(kv) < 0.5) & (ku < 0.5)
    keep &= (ku > 0) | (kv > 0)               # column 0 holds k and -k: keep its upper half
    return np.flatnonzero(keep.ravel())


def texture_basis(kv: np.ndarray, ku: np.ndarray, *, radial: int, angular: int) -> np.ndarray:
    """(M, p) basis of a texture's log power spectrum at frequencies (kv, ku) (cycles/pixel).

    Columns: ``rho**j`` for j = 0..radial with ``rho = log(|k| / 0.1)`` (a smooth radial profile: a
    power law for radial = 1), ``(|k| / 0.1)**2`` (the Gaussian fall of a blurred, coarse texture),
    then ``cos(2 m phi)``, ``sin(2 m phi)`` for m = 1..angular (directional texture, e.g. a grain). Smooth in k on purpose: the DH code is the fine fringe pattern
    ``cos^2(pi k . d)``, which such a basis cannot mimic (a free radial profile can: see
    :mod:`em3d_core.dh_likelihood`).
    """
    r = np.hypot(kv, ku)
    rho = np.log(r / 0.1)
    phi = np.arctan2(kv, ku)
    cols = [rho ** j for j in range(radial + 1)] + [(r / 0.1) ** 2]
    for m in range(1, angular + 1):
        cols += [np.cos(2 * m * phi), np.sin(2 * m * phi)]
    return np.stack(cols, axis=1)


@dataclass(frozen=True)
class WindowSpectra:
    """The expected periodograms of one window size over the stack's depths, at the kept bins.

    Attributes
    ----------
    window_px : the window side (pixels of the sliding-sum intensity).
    grid_px : n, the side of its prewhitened part (:data:`PREWHITEN`'s valid samples), the periodogram's grid.
    bins : (M,) flat indices into the (n, n // 2 + 1) rfft2 grid of the prewhitened window.
    kv, ku : (M,) frequencies of the bins (cycles/pixel).
    inv_depths : (K,) 1/z of the stack's depths (1/m), decreasing.
    g_self : (K, M) ``G_kk``: the signal transfer at each stack depth (per unit texture spectrum).
    g_cross : (K - 1, M) ``G_k,k+1``: the symmetrized cross term of neighbouring depths.
    g_noise : (M,) ``G_n``: the noise transfer per unit raw-pixel noise variance; also the transfer of
        an in-focus lens without the DOE (the box ``b`` alone), :attr:`g_focus`.
    taper_alpha : the Tukey fraction of the taper (-1: none, the field spectrum).
    dof_factor : ``nu = n^2 sum w^4 / (sum w^2)^2``: a tapered periodogram's bins are correlated, and a
        sum over them carries the information of ``1 / nu`` as many independent bins (1 without a taper).
    taper : (n, n) the taper (ones without one).
    group_starts, counts : with grouping (:func:`window_spectra`'s ``group_above``), ``bins`` is sorted
        by group, each entry of the arrays above is one group (its bins' mean transfer), starting at
        ``group_starts`` in ``bins`` and holding ``counts`` bins. The noise-dominated high frequencies
        are grouped so, where the DH's fine fringes are gone (the transfer is below 1e-4 of its peak
        above 0.25 cycles/pixel): the likelihood of a group of n exponential bins of nearly one mean is
        ``n (log lambda + mean P / lambda)``, at a ninth of the cost.
    """

    window_px: int
    grid_px: int
    bins: np.ndarray
    kv: np.ndarray
    ku: np.ndarray
    inv_depths: np.ndarray
    g_self: np.ndarray
    g_cross: np.ndarray
    g_noise: np.ndarray
    taper_alpha: float
    dof_factor: float
    taper: np.ndarray
    group_starts: np.ndarray | None = None
    counts: np.ndarray | None = None

    @property
    def g_focus(self) -> np.ndarray:
        """(M,) the transfer of an in-focus lens without the DOE, the null model's: the box's alone, which
        is the noise's transfer (:attr:`g_noise`)."""
        return self.g_noise

    @functools.cached_property
    def transfer_poly(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C), each (K - 1, M) float32: ``G(t) = A + B t + C t^2`` on each interval between stack depths,
        ``A = G_00``, ``B = 2 (G_01 - G_00)``, ``C = G_00 + G_11 - 2 G_01`` (computed in float64; once per
        stack and window size)."""
        g0, g1, gx = (np.asarray(x, dtype=np.float64) for x in (self.g_self[:-1], self.g_self[1:], self.g_cross))
        return tuple(x.astype(np.float32) for x in (g0, 2.0 * (gx - g0), g0 + g1 - 2.0 * gx))

    @functools.cached_property
    def log_g_self(self) -> np.ndarray:
        """(K, M) float32 ``log G_kk`` (floored at 1e-30): the log-spectrum regressions' offsets, computed once
        per stack and window size."""
        return np.log(np.maximum(self.g_self, 1e-30))

    @property
    def n_bins(self) -> np.ndarray:
        """(M,) bins in each entry: 1 for single bins, the group's size for grouped ones."""
        return np.ones(self.kv.size, np.float32) if self.counts is None else self.counts

    def aggregate(self, power: np.ndarray) -> np.ndarray:
        """(N, M) the means over each entry's bins of the periodograms ``power`` (N, bins.size)."""
        if self.group_starts is None:
            return power
        # the single bins lead (a group's key sorts after every single bin's): copied, the groups summed
        ns = int(np.argmax(self.counts > 1)) if np.any(self.counts > 1) else self.counts.size
        out = np.empty((power.shape[0], self.counts.size), np.result_type(power.dtype, self.counts.dtype))
        out[:, :ns] = power[:, :ns]
        if ns < self.counts.size:
            first = self.group_starts[ns]
            np.divide(np.add.reduceat(power[:, first:], self.group_starts[ns:] - first, axis=1), self.counts[ns:],
                      out=out[:, ns:])
        return out

    @property
    def n_depths(self) -> int:
        return int(self.inv_depths.size)

    def transfer(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``G`` and ``dG/ds`` (each (N, M)) at fractional stack positions ``s`` (N,) in [0, K - 1]
        (s = k + t: the weight t of depth k + 1)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.n_depths - 1)
        k0 = np.minimum(np.floor(s).astype(int), self.n_depths - 2)
        t = (s - k0)[:, None].astype(np.float32)
        # G = A + t (B + t C) and dG/dt = B + 2 t C, from the interval's tables (:attr:`transfer_poly`)
        a, bq, cq = (np.take(x, k0, axis=0) for x in self.transfer_poly)
        cq *= t
        bq += cq
        dg = np.add(bq, cq)
        bq *= t
        a += bq
        return a, dg

    def depth_of(self, s: np.ndarray) -> np.ndarray:
        """Depth (m) at fractional stack positions ``s`` (linear in 1/z between the stack's depths)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.n_depths - 1)
        return 1.0 / np.interp(s, np.arange(self.n_depths), self.inv_depths)

    def position_of(self, z_m: np.ndarray) -> np.ndarray:
        """Fractional stack position of depths ``z_m`` (m) (clamped to the stack)."""
        inv = 1.0 / np.asarray(z_m, dtype=np.float64)
        return np.interp(-inv, -self.inv_depths, np.arange(self.n_depths))

    @property
    def inv_step(self) -> float:
        """|d(1/z)/ds| (1/m): the stack's step in 1/z (uniform)."""
        return float(abs(self.inv_depths[1] - self.inv_depths[0]))


def _fold_dft(lag: np.ndarray, n: int) -> np.ndarray:
    """Real DFT, on the (n, n // 2 + 1) grid, of the lags ``lag`` (..., L, L) (circular indices,
    L >= 2 n) with |lag| < n, folded modulo n (the lags a window of n samples holds)."""
    big = lag.shape[-1]
    idx = np.r_[0:n, big - n + 1:big]                        # lags 0..n-1, then -(n-1)..-1
    sub = lag[..., idx, :][..., idx]
    rows = sub[..., :n, :].copy()
    rows[..., 1:, :] += sub[..., n:, :]                      # lag -j is index n - j
    out = rows[..., :n].copy()
    out[..., 1:] += rows[..., n:]
    return sfft.rfft2(out).real


def _sampled_transfer(kernels: np.ndarray, box: np.ndarray, n: int) -> np.ndarray:
    """The transfer ``H B`` of each kernel (K, h, w) through ``box``, sampled at the (n, n // 2 + 1)
    rfft2 frequencies of a window of n (a matrix DFT: the kernels may be larger than the window)."""
    k = np.stack([np.pad(kk, ((0, box.shape[0] - 1), (0, box.shape[1] - 1))) for kk in kernels])
    k = np.stack([sfft.ifft2(sfft.fft2(kk) * sfft.fft2(box, s=kk.shape)).real for kk in k])
    h, w = k.shape[1:]
    ev = np.exp(-2j * np.pi * sfft.fftfreq(n)[:, None] * np.arange(h)[None, :])
    eu = np.exp(-2j * np.pi * sfft.rfftfreq(n)[:, None] * np.arange(w)[None, :])
    return np.einsum("vy,kyx,ux->kvu", ev, k, eu, optimize=True)


def _autocorr_taper(w: np.ndarray, big: int) -> np.ndarray:
    """Autocorrelation of the taper on a (big, big) circular lag grid."""
    f = sfft.rfft2(w, s=(big, big))
    return sfft.irfft2(f * np.conj(f), s=(big, big))


@functools.lru_cache(maxsize=8)
def _cached(stack_id: int, n: int, taper_alpha: float, min_radius_bins: float, max_freq: float,
            group_above: float) -> WindowSpectra:
    return _grouped(_build(_STACKS[stack_id], n, taper_alpha, min_radius_bins, max_freq), group_above)


#: side of the blocks of the frequency grid that :func:`window_spectra` groups above ``group_above``
GROUP_PX = 3


def _grouped(sp: WindowSpectra, group_above: float) -> WindowSpectra:
    """``sp`` with its bins above ``group_above`` cycles/pixel grouped in GROUP_PX x GROUP_PX blocks of the
    grid: each group's transfers and frequencies are its bins' means, its count their number."""
    if group_above <= 0:
        return sp
    n = sp.grid_px
    iv, iu = np.divmod(sp.bins, n // 2 + 1)
    single = np.hypot(sp.kv, sp.ku) <= group_above
    block = (iv // GROUP_PX) * (n // 2 + 1) + iu // GROUP_PX
    key = np.where(single, sp.bins, n * (n // 2 + 1) + block)   # singles keep their own bin's key
    order = np.argsort(key, kind="stable")
    _, starts, counts = np.unique(key[order], return_index=True, return_counts=True)

    def mean(a: np.ndarray) -> np.ndarray:
        return (np.add.reduceat(np.asarray(a, dtype=np.float64)[..., order], starts, axis=-1) / counts).astype(a.dtype)

    return dataclasses.replace(sp, bins=sp.bins[order], kv=mean(sp.kv), ku=mean(sp.ku), g_self=mean(sp.g_self),
                               g_cross=mean(sp.g_cross), g_noise=mean(sp.g_noise), group_starts=starts, counts=counts.astype(np.float32))


_STACKS: dict[int, PSFStack] = {}


def window_spectra(stack: PSFStack, window_px: int, *, taper_alpha: float = 1.0, min_radius_bins: float = 2.5,
                   max_freq: float = 0.5, group_above: float = 0.0) -> WindowSpectra:
    """The :class:`WindowSpectra` of ``stack`` for windows of ``window_px`` (cached per stack object).

    ``taper_alpha``: Tukey fraction of the estimator's taper (1: Hann); a negative value gives the
    untapered field spectrum (the bounds' model). ``group_above`` > 0: bins above this frequency
    (cycles/pixel) are grouped in 3 x 3 blocks of the grid (see :class:`WindowSpectra`).
    """
    _STACKS[id(stack)] = stack
    return _cached(id(stack), int(window_px), float(taper_alpha), float(min_radius_bins), float(max_freq),
                   float(group_above))


#: the prewhitening filter (a discrete Laplacian) applied to every window before its periodogram
PREWHITEN = np.array([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]])


def _build(stack: PSFStack, n: int, taper_alpha: float, min_radius_bins: float, max_freq: float) -> WindowSpectra:
    from scipy.signal import convolve2d

    window_px, n = n, n - (PREWHITEN.shape[0] - 1)      # the prewhitened window's valid samples
    psf = np.asarray(stack.psf, dtype=np.float64)
    k_depths, kh, kw = psf.shape
    box = convolve2d(np.ones((2, 2)), PREWHITEN)
    bins = half_plane_bins(n, min_radius_bins=min_radius_bins, max_freq=max_freq)
    if taper_alpha < 0:
        # the field's own spectrum sampled on the window's frequencies (every lag, no window)
        w, nu = np.ones((n, n)), 1.0
        flat = _sampled_transfer(psf, box, n).reshape(k_depths, -1)[:, bins]      # (K, M)
        bk = _sampled_transfer(np.ones((1, 1, 1)), box, n).ravel()[bins]
        g_self = np.abs(flat) ** 2
        g_cross = (flat[:-1] * np.conj(flat[1:])).real
        g_noise = np.abs(bk) ** 2
    else:
        w = taper_2d(n, taper_alpha)
        nu = float(n * n * np.sum(w ** 4) / np.sum(w ** 2) ** 2)
        big = int(sfft.next_fast_len(max(2 * n, kh + box.shape[0] - 1 + n), real=True))
        aw = _autocorr_taper(w, big)
        # the PSFs through the sliding sum's box, transformed once on the lag grid
        hb = sfft.rfft2(psf, s=(big, big)) * sfft.rfft2(box, s=(big, big))[None]

        def spectrum(lag: np.ndarray) -> np.ndarray:
            return _fold_dft(aw * lag, n).ravel()[bins]

        g_self = np.stack([spectrum(sfft.irfft2(np.abs(hb[k]) ** 2, s=(big, big))) for k in range(k_depths)])
        g_cross = np.stack([spectrum(sfft.irfft2((hb[k] * np.conj(hb[k + 1])).real, s=(big, big)))
                            for k in range(k_depths - 1)])
        g_noise = spectrum(sfft.irfft2(np.abs(sfft.rfft2(box, s=(big, big))) ** 2, s=(big, big)))
    kv = np.broadcast_to(sfft.fftfreq(n)[:, None], (n, n // 2 + 1)).ravel()[bins]
    ku = np.broadcast_to(sfft.rfftfreq(n)[None, :], (n, n // 2 + 1)).ravel()[bins]
    return WindowSpectra(window_px=window_px, grid_px=n, bins=bins, kv=kv, ku=ku, inv_depths=1.0 / np.asarray(stack.depths_m, float),
                         g_self=g_self.astype(np.float32), g_cross=g_cross.astype(np.float32),
                         g_noise=g_noise.astype(np.float32), taper_alpha=float(taper_alpha), dof_factor=nu, taper=w)
