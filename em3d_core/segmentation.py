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

__all__ = ["segment", "segments_from_mask", "upsample_nearest", "depth_clusters", "depth_levels",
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


def depth_clusters(depth: np.ndarray, *, rel: float = 0.06) -> np.ndarray:
    """Group the valid cells of a coarse depth map into clusters of continuous depth.

    Two 4-neighbouring valid cells are linked when their depths differ by less than ``rel`` of their
    mean; clusters are the connected components of that graph.

    Returns
    -------
    (gv, gu) int32, 0 = void cell, 1..K clusters (largest first).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    z = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(z)
    gv, gu = z.shape
    idx = np.arange(gv * gu).reshape(gv, gu)
    rows, cols = [], []
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        za, zb = z[a], z[b]
        link = ok[a] & ok[b] & (np.abs(za - zb) < rel * 0.5 * (za + zb))
        rows.append(idx[a][link])
        cols.append(idx[b][link])
    r = np.concatenate(rows) if rows else np.zeros(0, int)
    c = np.concatenate(cols) if cols else np.zeros(0, int)
    graph = coo_matrix((np.ones(r.size), (r, c)), shape=(gv * gu, gv * gu))
    _, comp = connected_components(graph, directed=False)
    lab = np.where(ok.ravel(), comp + 1, 0).reshape(gv, gu)
    return relabel_by_size(lab, 1)


def depth_levels(depth: np.ndarray, sigma: np.ndarray, *, k_sigma: float = 5.0, min_cells: int = 2) -> np.ndarray:
    """Depth levels of a coarse depth map with per-cell uncertainties: the valid cells' log depths,
    sorted, are cut wherever two consecutive ones differ by more than ``k_sigma`` times their combined
    relative sigma (a gap no noise explains); each run between cuts is a level.

    A continuous surface, however slanted or curved, fills its range of depths with cells and is never
    cut; two surfaces whose depths differ far beyond their cells' noise are, wherever they lie in the
    image. Levels of fewer than ``min_cells`` cells (a stray reading in a gap) are none.

    Parameters
    ----------
    depth, sigma : (gv, gu) metres (NaN = void).

    Returns
    -------
    (gv, gu) int32, 0 = void or in no level, 1..L levels from the nearest.
    """
    z = np.asarray(depth, dtype=np.float64)
    sg = np.asarray(sigma, dtype=np.float64)
    ok = np.isfinite(z) & (z > 0) & np.isfinite(sg) & (sg > 0)
    out = np.zeros(z.shape, np.int32)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    lz, rel = np.log(z.flat[idx]), sg.flat[idx] / z.flat[idx]
    order = np.argsort(lz, kind="stable")
    lz, rel = lz[order], rel[order]
    cut = np.diff(lz) > k_sigma * np.hypot(rel[:-1], rel[1:])
    run = np.concatenate([[0], np.cumsum(cut)])
    keep = np.bincount(run)[run] >= min_cells
    level = np.zeros(run.size, np.int32)
    level[keep] = np.unique(run[keep], return_inverse=True)[1] + 1
    out.flat[idx[order]] = level
    return out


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
