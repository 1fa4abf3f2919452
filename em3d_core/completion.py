"""Completion of the raw depth map inside a continuous region (paper, Supplementary Section 5, Fig. S12f).

"The interpolation is performed by filling in the average of nearby non-vacant pixel values; this is
followed by a Gaussian filtering to smooth out noisy fluctuations." Both steps are restricted to the
region: values never leak across a segment's border.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["trim_around_mean", "moving_mean_fill", "fill_voids", "masked_gaussian", "complete_depth", "reject_outliers", "reject_far_from_median",
           "median_inplace"]


def fill_voids(values: np.ndarray, region: np.ndarray, *, max_iter: int = 10000) -> np.ndarray:
    """Fill NaN cells of ``region`` with the average of their non-vacant 8-neighbours, ring by ring.

    Parameters
    ----------
    values : (h, w) float, NaN = void.
    region : (h, w) bool, cells to complete; values outside are ignored.

    Returns
    -------
    (h, w) float64: every region cell filled (if the region holds at least one value), NaN elsewhere.
    """
    z = np.where(region & np.isfinite(values), values, np.nan).astype(np.float64)
    k = np.ones((3, 3))
    for _ in range(max_iter):
        void = region & np.isnan(z)
        if not void.any():
            break
        ok = np.isfinite(z)
        s = ndimage.convolve(np.where(ok, z, 0.0), k, mode="constant")
        c = ndimage.convolve(ok.astype(float), k, mode="constant")
        new = void & (c > 0)
        if not new.any():
            break
        z[new] = s[new] / c[new]
    return z


def masked_gaussian(values: np.ndarray, region: np.ndarray, sigma: float,
                    weights: np.ndarray | None = None) -> np.ndarray:
    """Gaussian smoothing inside ``region`` only (normalized convolution, each cell weighted by
    ``weights`` where given: e.g. 1 / variance); NaN outside."""
    ok = region & np.isfinite(values)
    if sigma <= 0:
        return np.where(ok, values, np.nan)
    w = ok.astype(float) if weights is None else np.where(ok, np.nan_to_num(weights), 0.0)
    s = ndimage.gaussian_filter(np.where(ok, values, 0.0) * w, sigma, mode="nearest")
    c = ndimage.gaussian_filter(w, sigma, mode="nearest")
    with np.errstate(invalid="ignore", divide="ignore"):
        out = s / c
    return np.where(ok, out, np.nan)


def _shifted(a: np.ndarray, fill: float, size: int = 3, *, centre: bool = True) -> list[np.ndarray]:
    """Views of the (h, w) grid ``a`` at every offset of a ``size`` x ``size`` neighbourhood, row by
    row (``fill`` beyond the border); without the zero offset unless ``centre``."""
    r = size // 2
    h, w = a.shape
    pad = np.pad(a, r, mode="constant", constant_values=fill)
    return [pad[dv:dv + h, du:du + w] for dv in range(size) for du in range(size)
            if centre or not dv == du == r]


def reject_outliers(values: np.ndarray, region: np.ndarray, *, rel: float = 0.03, size: int = 3) -> np.ndarray:
    """Drop cells that differ from the median of their valid neighbours by more than ``rel`` (relative).

    A wrong cepstrum peak gives an isolated depth far from its neighbours; the paper's Gaussian
    filtering would smear it, so the improved method removes it first.
    """
    z = np.where(region & np.isfinite(values), values, np.nan)
    stack = np.stack(_shifted(z, np.nan, size))
    med = _nanmedian0(stack)
    bad = np.isfinite(z) & np.isfinite(med) & (np.abs(z - med) > rel * np.abs(med))
    return np.where(bad, np.nan, z)


def reject_far_from_median(values: np.ndarray, *, rel_floor: float, k: float = 4.0, rel_agree: float = 0.03,
                           min_support: int = 2) -> np.ndarray:
    """Drop cells far from the median of all finite cells that no neighbour supports.

    "Far": more than ``k`` robust deviations, ``max(1.4826 MAD, rel_floor * median)``, from the median.
    "Supported": at least ``min_support`` finite 8-neighbours within ``rel_agree`` (relative) of the
    cell. An object's relief is small against its distance, so an unsupported far window is a wrong
    cepstrum peak even when it has no valid neighbour for :func:`reject_outliers` to compare with; a
    cluster of windows that agree with one another is a surface (another object the segmentation
    left in, or a real step) and stays. Needs at least three finite cells (else nothing is dropped).

    Parameters
    ----------
    values : (gv, gu) array of depths on the cue grid (metres; NaN = void).
    rel_floor : float, the smallest deviation, relative to the median (e.g. the cue's per-window noise).
    k : float, the rejection threshold in robust deviations.
    rel_agree, min_support : what makes a neighbour agree, and how many must.
    """
    z = np.asarray(values, dtype=float)
    fin = np.isfinite(z)
    if fin.sum() < 3:
        return z
    med = float(np.median(z[fin]))
    mad = 1.4826 * float(np.median(np.abs(z[fin] - med)))
    far = fin & (np.abs(z - med) > k * max(mad, rel_floor * abs(med)))
    if not far.any():
        return z
    support = np.zeros(z.shape, int)
    with np.errstate(invalid="ignore"):
        for nb in _shifted(z, np.nan, centre=False):
            support += np.abs(nb - z) <= rel_agree * np.abs(z)
    return np.where(far & (support < min_support), np.nan, z)


def rescue_agreeing(raw_depth: np.ndarray, confidence: np.ndarray, usable: np.ndarray, *, threshold: float,
                    floor: float, rel_agree: float = 0.02) -> np.ndarray:
    """Cue windows above ``threshold``, plus those between ``floor`` and it that a neighbour confirms.

    A wrong cepstrum peak lands at a random depth; two neighbouring windows (which overlap by half)
    whose peaks agree within ``rel_agree`` are the DH pair of one surface, even where the texture is
    too faint for either peak to stand out alone. A window of confidence ``floor <= c < threshold`` is
    kept when its 8-neighbours of confidence ``>= floor`` within ``rel_agree`` of its depth add up,
    with it, to ``threshold``.

    Parameters
    ----------
    raw_depth, confidence : (gv, gu) the cue's depth of every window (m; NaN outside the calibrated
        span) and its confidence.
    usable : (gv, gu) bool, windows with texture above the noise (the others are voids regardless).
    threshold, floor : confidences; ``rel_agree`` : relative depth difference of agreeing windows.

    Returns
    -------
    (gv, gu) depths (m), NaN in voids.
    """
    z = np.where(usable & (confidence >= floor) & np.isfinite(raw_depth), raw_depth, np.nan)
    c = np.where(np.isfinite(z), confidence, 0.0)
    agree = np.zeros(z.shape)
    with np.errstate(invalid="ignore"):
        for zn, cn in zip(_shifted(z, np.nan, centre=False), _shifted(c, 0.0, centre=False)):
            agree += np.where(np.abs(zn - z) <= rel_agree * np.abs(z), cn, 0.0)
    keep = np.isfinite(z) & ((c >= threshold) | ((agree > 0) & (c + agree >= threshold)))
    return np.where(keep, raw_depth, np.nan)


def median_inplace(values: np.ndarray):
    """``np.median(values)`` of a flat float array, reordering ``values`` in place (pass a temporary).

    The same value and type, bit for bit: one ``partition`` at the middle, the lower middle value the
    maximum of the left part, their float mean as ``np.mean`` forms it (NaN if any value is NaN).
    ``np.median`` partitions at three positions (both middles and the end, for its NaN check):
    ~8x slower on a full frame's 1.25 M float32 values (13 ms -> 1.7 ms with the copy).
    """
    a = np.asarray(values)
    if a.ndim != 1 or a.dtype.kind != "f" or a.size == 0:
        return np.median(a)
    h = a.size // 2
    a.partition(h)
    hi = a[h]
    if np.isnan(a[h:].max()):                       # NaNs sort last: any NaN is in the right part
        return a.dtype.type(np.nan)
    if a.size % 2:
        return hi
    return (a[:h].max() + hi) / 2


def _nanmedian0(stack: np.ndarray) -> np.ndarray:
    """``np.nanmedian(stack, axis=0)`` (NaN where a column has no finite value), without its
    all-NaN warning: ``warnings.catch_warnings`` is not thread-safe, and segments are solved on
    parallel threads."""
    cnt = np.isfinite(stack).sum(axis=0)
    srt = np.sort(stack, axis=0)                       # NaNs last
    lo = np.take_along_axis(srt, np.maximum(cnt - 1, 0)[None] // 2, axis=0)[0]
    hi = np.take_along_axis(srt, (cnt // 2)[None], axis=0)[0] if srt.shape[0] else lo
    with np.errstate(invalid="ignore"):
        return np.where(cnt > 0, (lo + hi) / 2, np.nan)


def complete_depth(values: np.ndarray, region: np.ndarray, *, sigma: float = 1.0,
                   weights: np.ndarray | None = None) -> np.ndarray:
    """Void filling then Gaussian smoothing, both inside ``region`` (coarse depth-cue grid).

    ``weights`` (e.g. each window's 1 / sigma^2): the smoothing's weight of each measured cell; the
    filled voids weigh the measured cells' mean weight."""
    filled = fill_voids(values, region)
    if weights is not None:
        measured = region & np.isfinite(values) & np.isfinite(weights)
        mean_w = float(np.mean(weights[measured])) if measured.any() else 1.0
        weights = np.where(measured, weights, mean_w)
    return masked_gaussian(filled, region, sigma, weights)


def trim_around_mean(values: np.ndarray, limits: tuple[float, ...]) -> np.ndarray:
    """``values`` with, for each limit in turn, the entries farther than it from the mean of those left
    set to NaN (the authors' released script: 12 then 8 degrees around the mean lobe angle). NaN stays
    NaN; where none is left the result is all NaN."""
    out = np.array(values, dtype=np.float64)
    for lim in limits:
        ok = np.isfinite(out)
        if not ok.any():
            break
        mean = float(out[ok].mean())
        out[ok & (np.abs(out - mean) > lim)] = np.nan
    return out


def moving_mean_fill(values: np.ndarray, width: int, *, axis: int = 0) -> np.ndarray:
    """NaN entries of ``values`` replaced by the mean of the finite entries within a moving window of
    ``width`` along ``axis`` (MATLAB's ``fillmissing(A, 'movmean', width)``: the window is centred, for
    an even ``width`` it reaches ``width / 2`` back and ``width / 2 - 1`` ahead, and it is cut at the
    ends); entries whose window holds no finite value stay NaN; finite entries are kept."""
    a = np.moveaxis(np.array(values, dtype=np.float64), axis, 0)
    n = a.shape[0]
    ok = np.isfinite(a)
    csum = np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(np.where(ok, a, 0.0), axis=0)])
    ccnt = np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(ok, axis=0)])
    back, ahead = (width // 2, width // 2 - 1) if width % 2 == 0 else ((width - 1) // 2, (width - 1) // 2)
    i = np.arange(n)
    lo, hi = np.clip(i - back, 0, n), np.clip(i + ahead + 1, 0, n)
    tot, cnt = csum[hi] - csum[lo], ccnt[hi] - ccnt[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)
    return np.moveaxis(np.where(ok, a, mean), 0, axis)
