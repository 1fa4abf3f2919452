"""The depth cue as the authors' released script computes it (github THUMetaOptics/EM3D,
``EM3D_experiment.m`` and ``rotation_f.m``): where the paper's text is silent on the sub-images and
on how the two cepstrum spots become an angle, the script decides, and this module follows it.

Per sub-image of the median-filtered raw frame (``window_px`` square, every ``stride_px``):

1. a contrast stretch to [0, 1] between the sub-image's 1st and 99th percentiles (MATLAB's
   ``imadjust`` default, whose limits ``stretchlim`` reads off a 256-bin histogram: here the exact
   percentiles, a difference below one bin);
2. the script's Hann window ``(1 - cos(2 pi i / (L - 1))) (1 - cos(2 pi j / (L - 1))) / 4``,
   ``i, j = 1..L``;
3. the power cepstrum ``|IFFT(log |FFT|^2)|``, kept on the ring of radii ``ring_min .. ring_max``
   lobe separations, with the centre row and column set to 0 (the axes), then a Gaussian of
   ``cepstrum_sigma_px`` (``imgaussfilt``: a kernel of ``2 ceil(2 sigma) + 1`` taps, edge values
   replicated);
4. the two strongest spots (normalized to the strongest; each cleared over a ``2 r + 1`` square,
   ``r = spot_radius_px``, before the next is found): for the centro-symmetric cepstrum these are
   ``+d`` and ``-d``. A floor, ``noise_factor`` times the mean of what is left non-zero, is
   subtracted (clipped at 0) and each spot's centroid is taken over its square;
5. the angle ``atan(du / dv)`` of the vector between the centroids (``u`` column, ``v`` row), in
   degrees in [0, 180): the script's convention, ``90 deg`` minus this package's (the lobe axis from
   +u toward +v, :mod:`em3d_core.cepstrum`);
6. the confidence test: the window is void where the third spot exceeds
   ``third_peak_ratio * (1 + second spot)`` (the script's test; the paper's Eq. S19 writes a
   different one).

Units: pixels of the frame, degrees where the names say so. Pure numerics; no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft
from scipy import ndimage

__all__ = ["ScriptSpots", "imgaussfilt", "script_hann", "stretch_contrast", "script_cepstra", "two_spot_angles",
           "script_angles_deg", "to_package_angle_rad", "from_package_angle_rad"]

#: windows per FFT batch (memory: a batch of 400 px windows is ~10 MB per window in complex64)
_BATCH = 8


@dataclass(frozen=True)
class ScriptSpots:
    """The two-spot reading of N cepstra (every attribute an (N,) float array).

    Attributes
    ----------
    angle_deg : the script's angle in [0, 180) degrees, whether or not the window passes (NaN: blank)
    valid : bool, the window passes the confidence test (step 6)
    second, third : the second and third spot heights, relative to the first (1)
    du_px, dv_px : the vector from the first spot's centroid to the second's (columns, rows; pixels)
    """

    angle_deg: np.ndarray
    valid: np.ndarray
    second: np.ndarray
    third: np.ndarray
    du_px: np.ndarray
    dv_px: np.ndarray


def imgaussfilt(a: np.ndarray, sigma: tuple[float, ...]) -> np.ndarray:
    """MATLAB's ``imgaussfilt(a, sigma)`` along the last ``len(sigma)`` axes (earlier axes untouched): a
    Gaussian of ``sigma`` (rows, cols) cut at ``ceil(2 sigma)`` taps each side (MATLAB's default filter
    size ``2 ceil(2 sigma) + 1``), edge values replicated."""
    full = (0.0,) * (a.ndim - len(sigma)) + tuple(float(s) for s in sigma)
    radius = [int(np.ceil(2 * s)) if s > 0 else 0 for s in full]
    return ndimage.gaussian_filter(a, full, mode="nearest", radius=radius)


def script_hann(n: int) -> np.ndarray:
    """The script's (n, n) Hann window: ``(1 - cos(2 pi i/(n - 1)))(1 - cos(2 pi j/(n - 1))) / 4``, i, j = 1..n."""
    h = 0.5 * (1.0 - np.cos(2.0 * np.pi * np.arange(1, n + 1) / (n - 1)))
    return np.outer(h, h)


def stretch_contrast(patches: np.ndarray, *, low: float = 0.01, high: float = 0.99) -> np.ndarray:
    """Each (n, n) patch of ``patches`` (N, n, n) stretched to [0, 1] between its ``low`` and ``high``
    quantiles (clipped beyond), as ``imadjust`` does by default; a patch whose quantiles coincide is
    left as it is (``stretchlim`` then returns [0, 1])."""
    p = np.asarray(patches, dtype=np.float64)
    flat = p.reshape(p.shape[0], -1)
    lo, hi = np.quantile(flat, [low, high], axis=1)
    span = hi - lo
    flat_ok = span > 0
    lo = np.where(flat_ok, lo, 0.0)[:, None, None]
    span = np.where(flat_ok, span, 1.0)[:, None, None]
    out = np.clip((p - lo) / span, 0.0, 1.0)
    return np.where(flat_ok[:, None, None], out, p)


def script_cepstra(patches: np.ndarray, *, ring_min_px: float, ring_max_px: float, sigma_px: float,
                   axis_halfwidth: int = 1, workers: int | None = None) -> np.ndarray:
    """Steps 1-3 of the module docstring for (N, n, n) patches: the smoothed, masked |power cepstrum|,
    float64, centred (zero quefrency at index ``m // 2`` of each side ``m``) and cropped to the ring plus
    the Gaussian's reach (beyond it every value is 0, so the crop changes no value and no spot).

    The log power spectrum of a real patch is real and even, so its inverse transform is real: the
    half-spectrum transforms (``rfft2``/``irfft2``) give the script's ``|ifft2(log |fft2|^2)|`` exactly.
    """
    p = stretch_contrast(patches)
    n = p.shape[-1]
    power = np.abs(sfft.rfft2(p * script_hann(n), workers=workers)) ** 2
    tiny = np.finfo(np.float64).tiny
    cep = sfft.irfft2(np.log(np.maximum(power, tiny)), s=(n, n), workers=workers)
    c = n // 2
    reach = int(np.ceil(ring_max_px)) + (2 * int(np.ceil(2 * sigma_px)) + 1 if sigma_px > 0 else 1)   # ring + 2 taps
    half = min(c, reach)
    idx = (np.arange(c - half, min(n, c + half + 1)) - c) % n        # the centred crop of the unshifted cepstrum
    cep = np.abs(cep[:, idx][:, :, idx])
    off = np.arange(idx.size) - half
    r = np.hypot(*np.meshgrid(off, off, indexing="ij"))
    keep = (r >= ring_min_px) & (r <= ring_max_px)
    # the script zeroes rows m with m1/2 - w + 1 < m < m1/2 + w + 1 (1-based): the centre row for w = 1
    band = np.abs(off) < axis_halfwidth
    keep &= ~band[:, None] & ~band[None, :]
    cep *= keep
    if sigma_px > 0:
        cep = imgaussfilt(cep, (sigma_px, sigma_px))
    return cep


def _clear_square(a: np.ndarray, flat_idx: np.ndarray, radius: int) -> None:
    """Set the (2 radius + 1)^2 square around each image's ``flat_idx`` to 0, in place (clipped at the edges)."""
    n_img, h, w = a.shape
    rv, ru = np.divmod(flat_idx, w)
    off = np.arange(-radius, radius + 1)
    vv = np.clip(rv[:, None, None] + off[None, :, None], 0, h - 1)
    uu = np.clip(ru[:, None, None] + off[None, None, :], 0, w - 1)
    a[np.arange(n_img)[:, None, None], vv, uu] = 0.0


def _centroid(b: np.ndarray, flat_idx: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted centroid (rows, cols) of each image's (2 radius + 1)^2 square around ``flat_idx``."""
    n_img, h, w = b.shape
    rv, ru = np.divmod(flat_idx, w)
    off = np.arange(-radius, radius + 1)
    vv = np.clip(rv[:, None, None] + off[None, :, None], 0, h - 1)
    uu = np.clip(ru[:, None, None] + off[None, None, :], 0, w - 1)
    sq = b[np.arange(n_img)[:, None, None], vv, uu]
    eps = np.finfo(np.float64).eps
    tot = sq.sum(axis=(1, 2)) + eps
    cv = (sq * off[None, :, None]).sum(axis=(1, 2)) / tot + rv
    cu = (sq * off[None, None, :]).sum(axis=(1, 2)) / tot + ru
    return cv, cu


def two_spot_angles(cepstra: np.ndarray, *, spot_radius_px: int = 2, noise_factor: float = 1.5,
                    third_peak_ratio: float = 0.44) -> ScriptSpots:
    """Steps 4-6 of the module docstring (``rotation_f.m``) for (N, n, n) smoothed cepstra."""
    a = np.array(cepstra, dtype=np.float64)
    n_img = a.shape[0]
    top = a.reshape(n_img, -1).max(axis=1)
    blank = ~(top > 0)
    a /= np.where(blank, 1.0, top)[:, None, None]
    b = a.copy()
    flat = a.reshape(n_img, -1)
    i1 = np.argmax(flat, axis=1)                 # first in row-major order, as find() on the transpose
    _clear_square(a, i1, spot_radius_px)
    i2 = np.argmax(flat, axis=1)
    f2 = flat[np.arange(n_img), i2]
    _clear_square(a, i2, spot_radius_px)
    f3 = flat.max(axis=1)
    left = flat > 0
    noise = np.where(left.any(axis=1), flat.sum(axis=1) / np.maximum(left.sum(axis=1), 1), 0.0) * noise_factor
    b = np.maximum(b - noise[:, None, None], 0.0)
    v1, u1 = _centroid(b, i1, spot_radius_px)
    v2, u2 = _centroid(b, i2, spot_radius_px)
    du, dv = u2 - u1, v2 - v1
    eps = np.finfo(np.float64).eps
    ang = np.degrees(np.arctan(du / (dv + eps)))
    ang = np.where(ang < 0, ang + 180.0, ang)
    fail = (f3 > third_peak_ratio * (1.0 + f2)) | blank
    return ScriptSpots(angle_deg=np.where(blank, np.nan, ang), valid=~fail, second=f2, third=f3, du_px=du, dv_px=dv)


def script_angles_deg(img: np.ndarray, starts_v: np.ndarray, starts_u: np.ndarray, window_px: int, *,
                      ring_min_px: float, ring_max_px: float, sigma_px: float, spot_radius_px: int,
                      noise_factor: float, third_peak_ratio: float) -> ScriptSpots:
    """The script's reading of every window of ``img`` (its top-left corners ``starts_v`` x ``starts_u``),
    as (gv * gu,) arrays in row-major order; batches of windows (vectorized within a batch) on parallel
    threads (:func:`em3d_core.runtime.map_parallel`, one FFT thread each), with the serial loop's values."""
    from em3d_core.runtime import map_parallel

    view = np.lib.stride_tricks.sliding_window_view(np.asarray(img, dtype=np.float64), (window_px, window_px))
    vv, uu = (g.ravel() for g in np.meshgrid(starts_v, starts_u, indexing="ij"))

    def batch(a: int) -> ScriptSpots:
        cep = script_cepstra(view[vv[a:a + _BATCH], uu[a:a + _BATCH]], ring_min_px=ring_min_px,
                             ring_max_px=ring_max_px, sigma_px=sigma_px, workers=1)
        return two_spot_angles(cep, spot_radius_px=spot_radius_px, noise_factor=noise_factor,
                               third_peak_ratio=third_peak_ratio)

    parts = map_parallel(batch, list(range(0, vv.size, _BATCH)))
    if not parts:
        empty = np.zeros(0)
        return ScriptSpots(empty, np.zeros(0, dtype=bool), empty, empty, empty, empty)
    return ScriptSpots(*(np.concatenate([getattr(p, f) for p in parts])
                         for f in ("angle_deg", "valid", "second", "third", "du_px", "dv_px")))


def to_package_angle_rad(script_deg: np.ndarray | float) -> np.ndarray:
    """The script's angle (degrees, from +v toward +u) as this package's lobe angle (radians in [0, pi),
    from +u toward +v, :mod:`em3d_core.cepstrum`): ``90 deg - script`` modulo 180 deg."""
    return np.radians(np.mod(90.0 - np.asarray(script_deg, dtype=np.float64), 180.0))


def from_package_angle_rad(angle_rad: np.ndarray | float) -> np.ndarray:
    """This package's lobe angle (radians) in the script's convention (degrees in [0, 180))."""
    return np.mod(90.0 - np.degrees(np.asarray(angle_rad, dtype=np.float64)), 180.0)
