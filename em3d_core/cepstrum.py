"""Power-cepstrum estimate of the double-helix rotation angle in an image patch.

The image of a textured surface through the double-helix (DH) PSF is the texture convolved with two
lobes a vector ``d`` apart. The log power spectrum then carries the additive term
``log cos^2(pi k . d)``, periodic in frequency, whose inverse transform (the power cepstrum) has a pair
of mirrored peaks at ``+d`` and ``-d`` (paper, main text and Supplementary Section 5, refs. 18 and 34).
The angle of ``d`` (mod pi) gives the depth through the calibration; its length is the lobe
separation.

This module is THE estimator: the calibration (``em3d_sim.optics``) and the depth map
(:mod:`em3d_core.depth_cue`) both call :func:`cepstrum_rotation_batch`, so their angles agree.

Conventions: patches are ``[row, col]`` = ``[v, u]``; the angle is measured from +u toward +v, in
[0, pi), like the AoLP (docs/design.md).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

__all__ = ["CepstrumPeak", "CepstrumPeaks", "power_cepstrum", "power_spectra", "pool_neighbours", "cepstrum_rotation",
           "cepstrum_rotation_batch"]


@dataclass(frozen=True)
class CepstrumPeak:
    """The DH lobe pair found in one patch's power cepstrum.

    Attributes
    ----------
    angle_rad : float
        Angle of the lobe axis in [0, pi), from +u toward +v (radians). NaN if no peak in the ring.
    separation_px : float
        Lobe separation |d| (pixels of the patch), sub-pixel.
    confidence : float
        ``1 - P_other / P_pair`` in [0, 1] (see :func:`cepstrum_rotation_batch`); 0 for a constant
        patch (whose angle is NaN) and where the ring's maximum is not a local maximum.
    du_px, dv_px : float
        The peak vector d (pixels) in the half-plane chosen so that the angle lies in [0, pi).
    peak : float
        Smoothed power cepstrum at the pair, ``P_pair``.
    other : float
        Strongest smoothed power cepstrum value in the ring outside the pair's neighbourhood, ``P_other``.
    """

    angle_rad: float
    separation_px: float
    confidence: float
    du_px: float
    dv_px: float
    peak: float
    other: float


@dataclass(frozen=True)
class CepstrumPeaks:
    """:class:`CepstrumPeak` for a stack of N patches: every attribute is an (N,) float array."""

    angle_rad: np.ndarray
    separation_px: np.ndarray
    confidence: np.ndarray
    du_px: np.ndarray
    dv_px: np.ndarray
    peak: np.ndarray
    other: np.ndarray

    def __len__(self) -> int:
        return int(self.angle_rad.shape[0])

    def __getitem__(self, i: int) -> CepstrumPeak:
        return CepstrumPeak(*(float(getattr(self, f)[i]) for f in
                              ("angle_rad", "separation_px", "confidence", "du_px", "dv_px", "peak", "other")))


def _hann2(h: int, w: int, dtype: type) -> np.ndarray:
    """Separable periodic-free (symmetric) Hann window, (h, w)."""
    return np.outer(np.hanning(h), np.hanning(w)).astype(dtype)


def power_spectra(patches: np.ndarray, *, window: bool = True, workers: int | None = None) -> np.ndarray:
    """``|rFFT(w (x - mean))|^2`` of each patch, (..., h, w // 2 + 1) float32 (``w``: 2-D Hann window).

    The spectra whose logarithm the cepstrum transforms; :func:`pool_neighbours` averages neighbouring
    sub-images' spectra before that logarithm.
    """
    x = np.asarray(patches, dtype=np.float32)
    h, w = x.shape[-2:]
    x = x - x.mean(axis=(-2, -1), keepdims=True)
    if window:
        x *= _hann2(h, w, np.float32)
    spec = sfft.rfft2(x, workers=workers or -1, overwrite_x=True)
    p = np.square(spec.real)
    p += np.square(spec.imag)
    return p


def pool_neighbours(power_grid: np.ndarray) -> np.ndarray:
    """Average the power spectra of neighbouring sub-images (Bartlett's method), binomial 3 x 3 weights.

    Parameters
    ----------
    power_grid : (gv, gu, ...) array
        Power spectra (:func:`power_spectra`, (gv, gu, h, k)) of a regular grid of overlapping
        sub-images, or any per-window quantity to be pooled alike (e.g. (gv, gu) shares of a mask).

    Returns
    -------
    float32 array of the same shape: at each cell ``sum w_ab P[i + a, j + b]`` with
    ``w = (1 2 1)^T (1 2 1) / 16`` (edges repeat the border cell).

    Notes
    -----
    A texture's periodogram fluctuates like a chi-square of two degrees of freedom at every frequency
    (speckle), and its logarithm fills the cepstrum with random peaks; through the blurred DH PSF at
    the sensor's noise most single 96 px windows then fall below the confidence threshold. The DH
    modulation ``cos^2(pi k . d)`` is the same in neighbouring windows (their depths differ little), the
    speckle is not: averaging P before the log keeps the modulation and lowers the speckle variance
    (about 4x for these weights with windows overlapping by half). The price is a coarser cue: each
    estimate rests on about two strides around its window.
    """
    from scipy import ndimage

    k = np.array([0.25, 0.5, 0.25], dtype=np.float32)
    p = ndimage.correlate1d(np.asarray(power_grid, dtype=np.float32), k, axis=0, mode="nearest")
    return ndimage.correlate1d(p, k, axis=1, mode="nearest")


def _log_power(p: np.ndarray, h: int, w: int, *, eps_rel: float, noise_floor: float = 0.0) -> np.ndarray:
    """``log(p + floor)`` in place (float32): ``floor`` = ``eps_rel`` x the spectrum's mean, or
    ``noise_floor`` x its mean above 0.4 cycles/pixel where that is larger."""
    # means over the spectrum and over its outer band as dot products with weight vectors (einsum:
    # no gathered copy, and faster than BLAS for this shape)
    flat = p.reshape(-1, p.shape[-2] * p.shape[-1])
    w_all, w_outer = _band_weights(h, w)
    lead = p.shape[:-2] + (1, 1)
    floor = eps_rel * np.einsum("ij,j->i", flat, w_all).reshape(lead) + np.float32(1e-30)
    if noise_floor > 0:
        floor = np.maximum(floor, np.float32(noise_floor) * np.einsum("ij,j->i", flat, w_outer).reshape(lead))
    p += floor.astype(np.float32)
    return np.log(p, out=p)


def _log_spectrum(patches: np.ndarray, *, eps_rel: float, window: bool, workers: int | None,
                  noise_floor: float = 0.0) -> np.ndarray:
    """``log(|rFFT(w (x - mean))|^2 + eps)`` of each patch, (..., h, w // 2 + 1) float32."""
    h, w = np.shape(patches)[-2:]
    return _log_power(power_spectra(patches, window=window, workers=workers), h, w, eps_rel=eps_rel,
                      noise_floor=noise_floor)


@functools.lru_cache(maxsize=16)
def _band_weights(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Weights (float32, h (w // 2 + 1) each) of the mean over the rfft2 grid and over its outer band."""
    outer = _outer_band(h, w).ravel()
    return (np.full(outer.size, 1.0 / outer.size, dtype=np.float32),
            (outer / outer.sum()).astype(np.float32))


@functools.lru_cache(maxsize=16)
def _outer_band(h: int, w: int) -> np.ndarray:
    """(h, w // 2 + 1) bool: rfft2 frequencies above 0.4 cycles/pixel (noise-dominated through a DH PSF)."""
    return np.hypot(sfft.fftfreq(h)[:, None], sfft.rfftfreq(w)[None, :]) > 0.4


def _gaussian_transfer(h: int, w: int, sigma_px: float) -> np.ndarray:
    """Transfer function (h, w // 2 + 1) of a Gaussian of ``sigma_px`` on the rfft2 grid."""
    kv = sfft.fftfreq(h)[:, None]
    ku = sfft.rfftfreq(w)[None, :]
    return np.exp(-2.0 * np.pi ** 2 * sigma_px ** 2 * (kv ** 2 + ku ** 2)).astype(np.float32)


def power_cepstrum(patches: np.ndarray, *, smooth_sigma_px: float = 0.0, eps_rel: float = 1e-6,
                   window: bool = True, workers: int | None = None) -> np.ndarray:
    """Power cepstrum of each patch, origin at the centre (fftshifted).

    Parameters
    ----------
    patches : (..., h, w) array_like of float
        Intensity patches (any linear unit). The mean is removed and a Hann window applied first.
    smooth_sigma_px : float
        Gaussian smoothing (pixels) of the cepstrum before squaring (0: none), see
        :func:`cepstrum_rotation_batch`.
    eps_rel : float
        Floor added to the power spectrum, relative to its mean, before the logarithm (keeps the log
        finite where the spectrum vanishes; a textureless patch gives a flat, peak-free cepstrum).
    window : bool
        Apply the 2-D Hann window (without it the patch edges put strong lines on the axes).
    workers : int, optional
        Threads for :mod:`scipy.fft` (default: all cores).

    Returns
    -------
    (..., h, w) ndarray of float32
        ``|IFFT(log(|FFT(w x)|^2 + eps))|^2``, with quefrency (0, 0) at index ``(h // 2, w // 2)``.
    """
    x = np.asarray(patches)
    h, w = x.shape[-2:]
    logp = _log_spectrum(x, eps_rel=eps_rel, window=window, workers=workers)
    if smooth_sigma_px > 0:
        logp *= _gaussian_transfer(h, w, smooth_sigma_px)
    cep = sfft.irfft2(logp, s=(h, w), workers=workers or -1)
    cep *= cep
    return sfft.fftshift(cep, axes=(-2, -1))


def cepstrum_rotation(patch: np.ndarray, *, sep_min_px: float, sep_max_px: float,
                      smooth_sigma_px: float = 1.0, exclusion_px: float | None = None,
                      suppress_axes: bool = True, eps_rel: float = 1e-6,
                      noise_floor: float = 10.0) -> CepstrumPeak:
    """DH rotation angle and lobe separation of one patch from its power cepstrum.

    Parameters
    ----------
    patch : (h, w) array_like of float
        Intensity sub-image (a polarization-independent intensity such as S0, not the raw mosaic).
    sep_min_px, sep_max_px : float
        Ring of expected lobe separations (pixels). Keep ``sep_max_px < 2 * sep_min_px`` so that the
        second harmonic (at 2d) stays outside, and ``sep_max_px + 3 < min(h, w) / 2``.
    smooth_sigma_px, exclusion_px, suppress_axes, eps_rel, noise_floor
        See :func:`cepstrum_rotation_batch`.

    Returns
    -------
    CepstrumPeak

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> tex = rng.random((96, 96))
    >>> img = np.roll(tex, (5, 10), axis=(0, 1)) + np.roll(tex, (-5, -10), axis=(0, 1))
    >>> pk = cepstrum_rotation(img, sep_min_px=16, sep_max_px=29)
    >>> bool(abs(np.degrees(pk.angle_rad) - 26.57) < 1.0), round(pk.separation_px)   # truth: 26.57 deg, 22.36 px
    (True, 22)
    """
    p = np.asarray(patch)
    if p.ndim != 2:
        raise ValueError(f"patch must be 2-D, got shape {p.shape}")
    return cepstrum_rotation_batch(p[None], sep_min_px=sep_min_px, sep_max_px=sep_max_px,
                                   smooth_sigma_px=smooth_sigma_px, exclusion_px=exclusion_px,
                                   suppress_axes=suppress_axes, eps_rel=eps_rel, noise_floor=noise_floor)[0]


def cepstrum_rotation_batch(patches: np.ndarray, *, sep_min_px: float, sep_max_px: float,
                            smooth_sigma_px: float = 1.0, exclusion_px: float | None = None,
                            suppress_axes: bool = True, eps_rel: float = 1e-6, noise_floor: float = 10.0,
                            workers: int | None = None, power: np.ndarray | None = None) -> CepstrumPeaks:
    """DH rotation angle, lobe separation and confidence of each patch of a stack.

    Parameters
    ----------
    patches : (N, h, w) array_like of float
        Intensity sub-images (e.g. overlapping windows of S0).
    sep_min_px, sep_max_px : float
        Ring of expected lobe separations |d| (pixels): only quefrencies with
        ``sep_min_px <= |q| <= sep_max_px`` are searched.
    smooth_sigma_px : float
        Gaussian smoothing (standard deviation, pixels) of the cepstrum, applied before squaring as
        the product of the log spectrum with the Gaussian's transfer function. Smoothing the
        band-limited cepstrum itself (rather than the sampled power cepstrum) keeps the peak centred
        on the true quefrency: the squared peak is then a Gaussian, which the sub-pixel step fits
        exactly (smoothing the sampled power cepstrum pulls the peak toward the nearest pixel,
        ~0.25 deg of bias for 64 px windows).
    exclusion_px : float, optional
        Radius (pixels) of the neighbourhood of +d and -d left out when looking for the strongest
        other peak. Default ``max(2.5, 4 * smooth_sigma_px)``.
    suppress_axes : bool
        Subtract from the row and the column through the origin their median (the level of a line
        along them) before squaring: line artifacts (window edges, row/column patterns of a sensor,
        separable spectral envelopes) live exactly there and are removed, while a lobe peak that
        sits on an axis (DH angle 0 or pi/2) stands above the line's level and survives.
    eps_rel : float
        See :func:`power_cepstrum`.
    noise_floor : float
        The power spectrum is floored at ``noise_floor`` times its mean above 0.4 cycles/pixel
        (where the DH PSF passes almost nothing but sensor noise) before the logarithm: the log of
        pure noise would otherwise fill the cepstrum with random peaks. 0 disables it.
    workers : int, optional
        Threads for the FFTs.
    power : (N, h, w // 2 + 1) array, optional
        Power spectra to use instead of those of ``patches`` (e.g. :func:`pool_neighbours` of theirs);
        ``patches`` then only flags constant patches.

    Returns
    -------
    CepstrumPeaks
        Arrays of length N. The angle of ``d`` is taken mod pi (the pair is centro-symmetric).

    Notes
    -----
    Sub-pixel location: separable three-point Gaussian (log-parabola) interpolation around the
    integer maximum, exact for a Gaussian-shaped peak.

    Confidence. The paper's ``CL = (P2 + P3) / P1`` (Eq. S19) counts the three largest peaks; in a
    power cepstrum the two largest are always the mirrored pair (+d, -d) with equal value, so that
    ratio carries no information. We define instead

        ``confidence = 1 - P_other / P_pair``

    with ``P_pair`` the smoothed cepstrum at the pair and ``P_other`` the largest smoothed value in
    the ring outside discs of radius ``exclusion_px`` around +d and -d. It is 0 when a competing
    peak is as strong as the pair (no texture, or ambiguous), and tends to 1 for a clean pair.
    Windows below a threshold (``CueSettings.confidence_threshold``, chosen from simulated
    data) are voids of the raw depth map.
    """
    x = np.asarray(patches, dtype=np.float32)
    if x.ndim != 3:
        raise ValueError(f"patches must be (N, h, w), got shape {x.shape}")
    n, h, w = x.shape
    if not 0 < sep_min_px < sep_max_px:
        raise ValueError(f"need 0 < sep_min_px < sep_max_px, got {sep_min_px}, {sep_max_px}")
    r_crop = int(np.ceil(sep_max_px)) + 2
    if r_crop + 1 > min(h, w) // 2:
        raise ValueError(f"patch {h}x{w} too small for separations up to {sep_max_px} px; "
                         f"need at least {2 * (r_crop + 1) + 2} px")
    excl = max(2.5, 4.0 * smooth_sigma_px) if exclusion_px is None else float(exclusion_px)
    if n == 0:
        e = np.zeros(0)
        return CepstrumPeaks(e, e, e, e, e, e, e)

    if power is None:
        logp = _log_spectrum(x, eps_rel=eps_rel, window=True, workers=workers, noise_floor=noise_floor)
    else:
        if np.shape(power) != (n, h, w // 2 + 1):
            raise ValueError(f"power must be {(n, h, w // 2 + 1)}, got {np.shape(power)}")
        logp = _log_power(np.array(power, dtype=np.float32), h, w, eps_rel=eps_rel, noise_floor=noise_floor)
    if smooth_sigma_px > 0:
        logp *= _gaussian_transfer(h, w, smooth_sigma_px)
    # real "complex cepstrum", origin at [0, 0]: irfft2 as its two 1-D passes, in place on one complex
    # copy (half the time of scipy's irfft2 on these stacks; the same transform)
    tmp = sfft.ifft(logp.astype(np.complex64), axis=-2, workers=workers or -1, overwrite_x=True)
    del logp
    cep = sfft.irfft(tmp, n=w, axis=-1, workers=workers or -1, overwrite_x=True)
    del tmp
    if suppress_axes:
        centre = cep[:, 0, 0].copy()
        cep[:, 0, :] -= np.median(cep[:, 0, 1:], axis=1)[:, None]
        cep[:, :, 0] -= np.median(cep[:, 1:, 0], axis=1)[:, None]
        cep[:, 0, 0] = centre
    flat = cep.reshape(n, -1)
    ring = _ring(h, w, sep_min_px, sep_max_px)
    # search one half-plane only (the other is its mirror): v > 0, or v == 0 and u > 0
    cand = np.take(flat, ring.half_idx, axis=1)         # (C-contiguous, unlike flat[:, idx])
    cand *= cand
    j = np.argmax(cand, axis=1)
    rows = np.arange(n)
    p0 = cand[rows, j]
    pv = ring.v[ring.half][j]
    pu = ring.u[ring.half][j]

    def power_at(dv: int, du: int) -> np.ndarray:
        val = flat[rows, ((pv + dv) % h) * w + (pu + du) % w]
        return val * val

    def _offset(a: np.ndarray, b: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Vertex of the parabola through (-1, a), (0, b), (1, d) in log space (Gaussian fit)."""
        tiny = np.float32(1e-30)
        la, lb, ld = np.log(np.maximum(a, tiny)), np.log(np.maximum(b, tiny)), np.log(np.maximum(d, tiny))
        den = la - 2 * lb + ld
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(den < 0, 0.5 * (la - ld) / den, 0.0)
        return np.clip(off, -0.5, 0.5)

    nb = {(a, b): power_at(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if a or b}
    off_v = _offset(nb[(-1, 0)], p0, nb[(1, 0)])
    off_u = _offset(nb[(0, -1)], p0, nb[(0, 1)])
    dv = (pv + off_v).astype(np.float32)
    du = (pu + off_u).astype(np.float32)
    sep = np.hypot(du, dv)
    ang = np.mod(np.arctan2(dv, du), np.pi)
    # a genuine peak is a local maximum (not the ring's edge on the slope of the central blob)
    local_max = np.all(p0[None] >= np.stack(list(nb.values())), axis=0)

    # strongest other peak: the ring minus discs around +d and -d. The cepstrum of the (real, even)
    # log spectrum is centro-symmetric, so the searched half plane holds every value of the ring
    # once (the other half mirrors it, and a pixel q is near +-d exactly when -q is)
    rv, ru = ring.vf[ring.half][None, :], ring.uf[ring.half][None, :]
    e2 = np.float32(excl ** 2)
    near = (((rv - dv[:, None]) ** 2 + (ru - du[:, None]) ** 2) <= e2) | \
           (((rv + dv[:, None]) ** 2 + (ru + du[:, None]) ** 2) <= e2)
    cand[near] = 0.0
    other = cand.max(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        conf = np.where(p0 > 0, 1.0 - other / p0, 0.0)
    conf = np.clip(conf, 0.0, 1.0)
    xf = x.reshape(n, -1)
    hi, lo = xf.max(axis=1), xf.min(axis=1)           # (ptp and max |x| from two reductions, not four passes)
    flat_patch = hi - lo <= 1e-6 * np.maximum(np.abs(hi), np.abs(lo))
    valid = np.isfinite(p0) & (p0 > 0) & ~flat_patch
    conf = np.where(local_max, conf, 0.0)
    ang = np.where(ang >= np.pi, 0.0, ang)
    nan = np.float64(np.nan)
    return CepstrumPeaks(
        angle_rad=np.where(valid, ang, nan).astype(np.float64),
        separation_px=np.where(valid, sep, nan).astype(np.float64),
        confidence=np.where(valid, conf, 0.0).astype(np.float64),
        du_px=np.where(valid, du, nan).astype(np.float64),
        dv_px=np.where(valid, dv, nan).astype(np.float64),
        peak=p0.astype(np.float64),
        other=other.astype(np.float64),
    )


@dataclass(frozen=True)
class _Ring:
    """Quefrency ring on an (h, w) grid with the origin at [0, 0]: coordinates and flat indices."""

    v: np.ndarray          # (K,) signed row quefrency of each ring pixel (int)
    u: np.ndarray          # (K,) signed column quefrency (int)
    vf: np.ndarray         # the same as float32
    uf: np.ndarray
    half: np.ndarray       # (K,) bool: in the searched half-plane
    full_idx: np.ndarray   # (K,) flat indices into an (h, w) array
    half_idx: np.ndarray   # flat indices of the half-plane part


@functools.lru_cache(maxsize=16)
def _ring(h: int, w: int, r_min: float, r_max: float) -> _Ring:
    r = int(np.ceil(r_max))
    vv, uu = np.mgrid[-r:r + 1, -r:r + 1]
    rr = np.hypot(vv, uu)
    sel = (rr >= r_min) & (rr <= r_max)
    v, u = vv[sel], uu[sel]
    half = (v > 0) | ((v == 0) & (u > 0))
    idx = (v % h) * w + (u % w)
    return _Ring(v=v, u=u, vf=v.astype(np.float32), uf=u.astype(np.float32), half=half,
                 full_idx=idx, half_idx=idx[half])
