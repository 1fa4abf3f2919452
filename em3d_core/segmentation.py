"""Segmentation into continuous objects, so that each is completed and fitted on its own.

The paper segments "the continuous object region" when it does not fill the frame or when several
objects are present (Supplementary Section 5, Figs. 3d, 4, S15) without saying how. Here: the pixels
with signal, cut along the DoLP discontinuities (``|GDOLP|`` above threshold, upsampled from the
continuity grid), split into connected regions; regions smaller than ``min_px`` are dropped and the
cut pixels are given back to the nearest region. A user mask replaces all of this: each of its
connected components (or each distinct non-zero value) is one segment.

Improved method: the raw depth cue separates objects too. Valid depth-cue cells are grouped into
clusters of continuous depth (:func:`depth_clusters`); cells deep inside each cluster seed a
watershed on the edges of DoLP and log S0 (:func:`watershed_segments`), so that the boundary
between two depth clusters falls on the image edge between them, at pixel precision, not on the
coarse cell grid.

Labels: 0 = no segment, 1..K segments, on the working grid.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["segment", "segments_from_mask", "upsample_nearest", "continuous_depths", "depth_clusters",
           "watershed_segments"]


def upsample_nearest(small: np.ndarray, factor: int, shape: tuple[int, int]) -> np.ndarray:
    """Repeat each cell ``factor`` x ``factor`` times and pad (edge values) to ``shape``."""
    big = np.repeat(np.repeat(np.asarray(small), factor, axis=0), factor, axis=1)
    big = big[:shape[0], :shape[1]]
    ph, pw = shape[0] - big.shape[0], shape[1] - big.shape[1]
    if ph or pw:
        big = np.pad(big, ((0, ph), (0, pw)), mode="edge")
    return big


def relabel_by_size(lab: np.ndarray, min_px: int) -> np.ndarray:
    counts = np.bincount(lab.ravel())
    keep = np.flatnonzero(counts >= min_px)
    keep = keep[keep > 0]
    keep = keep[np.argsort(-counts[keep], kind="stable")]          # largest first: label 1
    lut = np.zeros(counts.size, dtype=np.int32)
    lut[keep] = np.arange(1, keep.size + 1)
    return lut[lab]


def segments_from_mask(mask: np.ndarray, *, min_px: int = 1) -> np.ndarray:
    """Segments of a user mask: distinct non-zero values if there are several, else 8-connected components."""
    m = np.asarray(mask)
    values = np.unique(m[m > 0])
    if values.size > 1:
        lab = np.searchsorted(values, m) + 1
        lab = np.where(m > 0, lab, 0).astype(np.int32)
    else:
        lab, _ = ndimage.label(m > 0, structure=np.ones((3, 3), bool))
    return relabel_by_size(lab, min_px)


def segment(signal: np.ndarray, barrier: np.ndarray, *, min_px: int = 400, regrow_px: int = 12) -> np.ndarray:
    """Split the pixels with signal into continuous regions separated by ``barrier``.

    Parameters
    ----------
    signal : (H, W) bool, pixels with usable intensity.
    barrier : (H, W) bool, discontinuities (e.g. upsampled ``|GDOLP| > 0.15``).
    min_px : int, smallest segment kept.
    regrow_px : int, barrier pixels within this distance of a region are given back to the nearest one.

    Returns
    -------
    (H, W) int32 labels, 0 = none, 1 = largest segment.
    """
    sig = np.asarray(signal, bool)
    core = sig & ~np.asarray(barrier, bool)
    lab, _ = ndimage.label(core)
    lab = relabel_by_size(lab, min_px)
    if not lab.any():
        return lab
    dist, (iy, ix) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
    grown = lab[iy, ix]
    back = sig & (lab == 0) & (dist <= regrow_px)
    return np.where(back, grown, lab).astype(np.int32)


def continuous_depths(za: np.ndarray, zb: np.ndarray, *, rel: float, sigma_a: np.ndarray | None = None,
                      sigma_b: np.ndarray | None = None, k_sigma: float = 5.0, slope_rel: float = 0.0) -> np.ndarray:
    """Whether two depths (m) may lie on one continuous surface: they differ by less than ``rel`` of
    their mean, and, with their 1-sigma uncertainties (m), also by less than the larger of ``k_sigma``
    combined sigmas (the noise) and ``slope_rel`` of their mean (what a steep surface between them
    allows; e.g. ``tan(80 deg)`` times the lateral distance over the depth).

    Without sigmas the relative test alone decides (a cue that reports none: its wrong peaks must not
    cut a surface); with them a step far above the noise is a discontinuity even where ``rel`` would
    bridge it."""
    za, zb = np.asarray(za, float), np.asarray(zb, float)
    mean = 0.5 * (za + zb)
    diff = np.abs(za - zb)
    ok = diff < rel * mean
    if sigma_a is not None and sigma_b is not None:
        ok &= diff < np.maximum(k_sigma * np.hypot(sigma_a, sigma_b), slope_rel * mean)
    return ok


def depth_clusters(depth: np.ndarray, *, rel: float = 0.06, sigma: np.ndarray | None = None,
                   k_sigma: float = 5.0, slope_rel: float = 0.0) -> np.ndarray:
    """Group the valid cells of a coarse depth map into clusters of continuous depth.

    Two 4-neighbouring valid cells are linked when :func:`continuous_depths` says they may lie on one
    surface (their depths differ by less than ``rel`` of their mean; with per-cell ``sigma`` (m), also
    by less than ``k_sigma`` combined sigmas or ``slope_rel`` of their mean); clusters are the connected
    components of that graph.

    Returns
    -------
    (gv, gu) int32, 0 = void cell, 1..K clusters (largest first).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    z = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(z)
    sg = None if sigma is None else np.asarray(sigma, dtype=np.float64)
    gv, gu = z.shape
    idx = np.arange(gv * gu).reshape(gv, gu)
    rows, cols = [], []
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        link = ok[a] & ok[b] & continuous_depths(z[a], z[b], rel=rel, sigma_a=None if sg is None else sg[a],
                                                 sigma_b=None if sg is None else sg[b], k_sigma=k_sigma,
                                                 slope_rel=slope_rel)
        rows.append(idx[a][link])
        cols.append(idx[b][link])
    r = np.concatenate(rows) if rows else np.zeros(0, int)
    c = np.concatenate(cols) if cols else np.zeros(0, int)
    graph = coo_matrix((np.ones(r.size), (r, c)), shape=(gv * gu, gv * gu))
    _, comp = connected_components(graph, directed=False)
    lab = np.where(ok.ravel(), comp + 1, 0).reshape(gv, gu)
    return relabel_by_size(lab, 1)


def watershed_segments(markers: np.ndarray, edges: np.ndarray, signal: np.ndarray, *,
                       min_px: int = 400) -> np.ndarray:
    """Grow labelled ``markers`` over ``signal`` pixels, boundaries along the ridges of ``edges``.

    Parameters
    ----------
    markers : (H, W) int, seeds (0 = unlabelled).
    edges : (H, W) float, edge strength (e.g. gradient magnitude of DoLP and log S0).
    signal : (H, W) bool, pixels to label.
    """
    from skimage.segmentation import watershed

    lab = watershed(np.asarray(edges, dtype=np.float64), markers=np.asarray(markers, np.int32),
                    mask=np.asarray(signal, bool))
    return relabel_by_size(lab.astype(np.int32), min_px)
