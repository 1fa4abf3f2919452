"""Depth-trend continuity from the DoLP (paper, Supplementary Section 5, Eq. S20, Fig. S12e / S13).

The DoLP image is downsampled ``factor`` times (block means), its Laplacian is GDOLP (Eq. S20), and
the discontinuity-of-DoLP DCD is the pixel count of the largest 8-connected region with GDOLP above
the threshold (0.15). DCD below 50 means continuous depth: the voids of the raw depth map may be
filled across the whole region.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["Continuity", "block_mean", "block_share", "block_count", "block_mean_over", "dolp_continuity"]

_EIGHT = np.ones((3, 3), bool)


@dataclass(frozen=True)
class Continuity:
    """Result of the DoLP continuity test.

    Attributes
    ----------
    dolp_small : (h, w) DoLP block means on the downsampled grid (NaN where no signal).
    gdolp : (h, w) its Laplacian (Eq. S20), 0 where no signal.
    discontinuity : (h, w) bool, pixels with ``|GDOLP|`` above the threshold (segmentation barriers).
    dcd : int, pixel count of the largest 8-connected region with ``GDOLP > threshold`` (the paper's DCD).
    continuous : bool, ``dcd < dcd_threshold``.
    factor : int, downsampling factor relative to the DoLP map given.
    """

    dolp_small: np.ndarray
    gdolp: np.ndarray
    discontinuity: np.ndarray
    dcd: int
    continuous: bool
    factor: int


def block_mean(img: np.ndarray, factor: int, *, valid: np.ndarray | None = None) -> np.ndarray:
    """Mean over ``factor`` x ``factor`` blocks (the edge remainder is dropped); NaN where no valid pixel.

    Parameters
    ----------
    img : (H, W) array_like.
    factor : int >= 1.
    valid : (H, W) bool, optional: pixels that count.

    Returns
    -------
    (H // factor, W // factor) float64.
    """
    a = np.asarray(img)
    if a.dtype.kind != "f":
        a = a.astype(np.float64)
    f = int(factor)
    h, w = a.shape[0] // f, a.shape[1] // f
    a = a[:h * f, :w * f]
    if valid is None and np.isfinite(a.sum()):
        return _block_sum(a, f) / (f * f)
    ok = np.isfinite(a) if valid is None else (np.asarray(valid, bool)[:h * f, :w * f] & np.isfinite(a))
    return block_mean_over(a, ok, block_count(ok, f), f)


def block_count(mask: np.ndarray, factor: int) -> np.ndarray:
    """float64 number of ``mask`` pixels in each ``factor`` x ``factor`` block (the edge remainder is
    dropped), from the counts of the uint8 view (no float copy of the mask)."""
    m = np.asarray(mask, bool)
    f = int(factor)
    h, w = m.shape[0] // f, m.shape[1] // f
    return _block_sum(m[:h * f, :w * f].view(np.uint8), f)


def block_mean_over(img: np.ndarray, mask: np.ndarray, count: np.ndarray, factor: int) -> np.ndarray:
    """Mean of ``img`` over the ``mask`` pixels of each block, NaN where a block has none.

    ``img`` and ``mask`` are (H, W) with H, W multiples of ``factor``, ``img`` finite on ``mask``;
    ``count`` is :func:`block_count` of ``mask`` (computed once for several maps over one mask).
    """
    s = _block_sum(np.where(mask, img, 0.0), int(factor))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, s / np.maximum(count, 1), np.nan)


def block_share(mask: np.ndarray, factor: int) -> np.ndarray:
    """``block_mean(mask.astype(float), factor)`` of a boolean mask (the same values), without the
    float64 copy of the full mask: counts of the uint8 view."""
    f = int(factor)
    return block_count(mask, f) / (f * f)


def _block_sum(a: np.ndarray, f: int) -> np.ndarray:
    """float64 sums over the f x f blocks of ``a`` (shape a multiple of f).

    The f rows of each block are added as whole rows first (contiguous), then the f columns: several
    times faster than one reduction over a (h, f, w, f) view, whose inner loop is short and strided.
    """
    h, w = a.shape[0] // f, a.shape[1] // f
    if f == 1:
        return a.astype(np.float64)
    rows = a.reshape(h, f, w * f).sum(axis=1, dtype=np.float64)            # (h, w f)
    if f <= 4:
        r3 = rows.reshape(h, w, f)
        out = r3[:, :, 0].copy()
        for j in range(1, f):
            out += r3[:, :, j]
        return out
    return np.add.reduceat(rows, np.arange(0, w * f, f), axis=1)


def dolp_continuity(dolp: np.ndarray, *, factor: int = 10, threshold: float = 0.15,
                    dcd_threshold: int = 50, valid: np.ndarray | None = None) -> Continuity:
    """GDOLP, DCD and the continuity verdict of a DoLP map.

    Parameters
    ----------
    dolp : (H, W) array_like, DoLP in [0, 1].
    factor : int, downsampling (10 on the full-resolution sensor grid in the paper).
    threshold : float, GDOLP level of a discontinuity (0.15).
    dcd_threshold : int, DCD below which the depth is continuous (50).
    valid : (H, W) bool, optional: pixels with signal; blocks without any are left out (their
        values are filled from the nearest valid block before the Laplacian, so that the edge of the
        signal is not itself a discontinuity).
    """
    small = block_mean(dolp, factor, valid=valid)
    ok = np.isfinite(small)
    if not ok.any():
        z = np.zeros(small.shape)
        return Continuity(small, z, np.zeros(small.shape, bool), 0, True, int(factor))
    if not ok.all():
        _, (iy, ix) = ndimage.distance_transform_edt(~ok, return_indices=True)
        filled = small[iy, ix]
    else:
        filled = small
    g = ndimage.laplace(filled, mode="nearest")
    g = np.where(ok, g, 0.0)
    over = g > threshold
    lab, n = ndimage.label(over, structure=_EIGHT)
    dcd = int(np.bincount(lab.ravel())[1:].max()) if n else 0
    return Continuity(dolp_small=small, gdolp=g, discontinuity=np.abs(g) > threshold, dcd=dcd,
                      continuous=dcd < dcd_threshold, factor=int(factor))
