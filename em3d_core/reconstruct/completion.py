"""Stage 4, completion: each segment's absolute depth from its cue windows -- void filling and Gaussian
smoothing on the cue's cell grid (:func:`em3d_core.completion.complete_depth`), interpolated to the
working grid.

"improved" first keeps only the windows lying wholly on the segment (where it has any) and drops
isolated outliers and windows far from the segment's median (:mod:`em3d_core.completion`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from em3d_core.camera import Reconstruction
from em3d_core.completion import complete_depth, reject_far_from_median, reject_outliers
from em3d_core.depth_cue import DepthCue
from em3d_core.reconstruct.grid import fill_box, inside_cells
from em3d_core.reconstruct.segmentation import Segmentation
from em3d_core.runtime import map_parallel

__all__ = ["Completion", "complete_segments"]


@dataclass
class Completion:
    """Stage 4's result: ``depth`` (h, w) metres on the working grid (NaN where none) and, per segment
    label, the number of cue windows it was completed from (0: a constant depth from the most confident
    sub-threshold windows, or none)."""

    depth: np.ndarray
    windows: dict[int, int]


def complete_segments(seg: Segmentation, cue: DepthCue, rv: np.ndarray, ru: np.ndarray, b: int,
                      cfg: Reconstruction, *, improved: bool) -> Completion:
    """Every segment's completed depth (``rv``, ``ru``: the working grid's fractional cue-cell
    coordinates, :func:`~em3d_core.reconstruct.grid.cell_coords`). Segments are independent: they run
    on parallel threads, each writing only its own pixels of the stage's output."""
    labels = seg.labels
    completed = np.full(labels.shape, np.nan)
    counts = map_parallel(lambda k: _complete_one(k, completed, labels, seg.regions[k - 1], cue, rv, ru, b, cfg,
                                                  improved=improved),
                          list(range(1, seg.count + 1)))
    return Completion(completed, dict(zip(range(1, seg.count + 1), counts)))


def _complete_one(k: int, completed: np.ndarray, labels: np.ndarray, region_cells: np.ndarray, cue: DepthCue,
                  rv: np.ndarray, ru: np.ndarray, b: int, cfg: Reconstruction, *, improved: bool) -> int:
    """Segment k's completed depth into its pixels of ``completed``; its number of cue windows."""
    seg = labels == k
    vals = cue.depth_m.copy()
    if improved:
        inside = inside_cells(seg, cue, b)              # whole window on the object
        if np.any(inside & region_cells & cue.valid):                # (else: windows centred on it)
            vals = np.where(inside, vals, np.nan)
        vals = reject_outliers(vals, region_cells)
        vals = reject_far_from_median(np.where(region_cells, vals, np.nan), rel_floor=cfg.cue.cue_sigma_rel)
    vals = np.where(region_cells, vals, np.nan)
    n = int(np.isfinite(vals).sum())
    if n == 0:
        # no window above the threshold (very weak texture): rather than no depth at all, the
        # median of the segment's most confident textured windows (within 85 % of the best)
        # as a constant depth; flagged by raw_depth_windows = 0 in the result
        cand = region_cells & np.isfinite(cue.raw_depth_m) & (cue.texture_snr >= cfg.cue.min_texture_snr)
        if not cand.any():
            return 0
        top = cue.confidence >= 0.85 * np.max(cue.confidence[cand])
        completed[seg] = float(np.median(cue.raw_depth_m[cand & top]))
        return 0
    # the likelihood cue's windows weigh 1 / sigma^2 in the smoothing (the cepstrum's alike)
    weights = None
    if improved and cue.sigma_m is not None:
        with np.errstate(invalid="ignore"):
            weights = 1.0 / np.square(np.maximum(cue.sigma_m, 1e-4 * cue.raw_depth_m))
    filled = complete_depth(vals, region_cells, sigma=cfg.completion.completion_sigma_px, weights=weights)
    # extend beyond the segment's cells (nearest) so that interpolation at its border stays its own
    ok = np.isfinite(filled)
    _, (iy, ix) = ndimage.distance_transform_edt(~ok, return_indices=True)
    fill_box(completed, seg, filled[iy, ix], rv, ru)
    return n
