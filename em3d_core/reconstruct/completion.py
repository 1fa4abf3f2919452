"""Stage 4, completion: each segment's absolute depth from its cue windows -- void filling and Gaussian
smoothing on the cue's cell grid (:func:`em3d_core.completion.complete_depth`), interpolated to the
working grid.

"paper" (as the authors' released script does it, :func:`script_complete_segments`): on each segment's
cells the lobe angles, not depths, are completed: outlier removal around their mean, a moving-mean fill
along columns then rows, an anisotropic Gaussian; the completed angles then become depth.

"improved" first keeps only the windows lying wholly on the segment (where it has any) and drops
isolated outliers and windows far from the segment's median (:mod:`em3d_core.completion`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from em3d_core.camera import Calibration, PaperScriptSettings, Reconstruction, depth_from_angle
from em3d_core.completion import complete_depth, moving_mean_fill, reject_far_from_median, reject_outliers, trim_around_mean
from em3d_core.depth_cue import DepthCue
from em3d_core.reconstruct.grid import fill_box, inside_cells
from em3d_core.reconstruct.segmentation import Segmentation
from em3d_core.runtime import map_parallel

__all__ = ["Completion", "ScriptCells", "complete_segments", "script_complete_segments"]


@dataclass
class Completion:
    """Stage 4's result: ``depth`` (h, w) metres on the working grid (NaN where none) and, per segment
    label, the number of cue windows it was completed from (0: a constant depth from the most confident
    sub-threshold windows, or none)."""

    depth: np.ndarray
    windows: dict[int, int]
    cells: dict[int, "ScriptCells"] | None = None      # method "paper": each segment's cue-cell maps


@dataclass
class ScriptCells:
    """One segment's cue-cell maps of the script's completion (gv, gu), angles in the script's convention
    (degrees, :mod:`em3d_core.script_cepstrum`): ``trimmed_deg`` (the windows kept by the outlier
    removal, NaN elsewhere: the script's ``anglec``), ``completed_deg`` (``anglecf``), ``depth_m``
    (the completed depth) and ``confident`` (the cells of ``trimmed_deg``: the script's ``CM``)."""

    trimmed_deg: np.ndarray
    completed_deg: np.ndarray
    depth_m: np.ndarray
    confident: np.ndarray

    @property
    def level_m(self) -> float:
        """The completed depth's mean over the confident cells (m; the script's ``AVD2``, its final
        level); NaN where none has a depth."""
        z = self.depth_m[self.confident]
        z = z[np.isfinite(z)]
        return float(z.mean()) if z.size else float("nan")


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
    _fill_segment(completed, seg, filled, rv, ru)
    return n


def _fill_segment(completed: np.ndarray, seg: np.ndarray, cells: np.ndarray, rv: np.ndarray, ru: np.ndarray) -> None:
    """``completed[seg]`` from the completed cue cells ``cells`` (gv, gu), bilinearly at the working grid's
    cell coordinates ``rv``, ``ru``; the cells without a depth first take their nearest cell's, so that
    interpolation at the segment's border stays its own. Nothing where no cell has a depth."""
    ok = np.isfinite(cells)
    if not ok.any():
        return
    _, (iy, ix) = ndimage.distance_transform_edt(~ok, return_indices=True)
    fill_box(completed, seg, cells[iy, ix], rv, ru)


def script_complete_segments(seg: Segmentation, cue: DepthCue, rv: np.ndarray, ru: np.ndarray, cal: Calibration,
                             ps: PaperScriptSettings) -> Completion:
    """Stage 4 as the authors' released script does it, per segment: on the segment's cue cells the
    passing windows' angles (the script's convention, degrees), :func:`~em3d_core.completion.
    trim_around_mean` by ``ps.trim_deg`` in turn, :func:`~em3d_core.completion.moving_mean_fill` of
    ``ps.fill_cells[0]`` cells along columns and then ``ps.fill_cells[1]`` along rows (``fillmissing``
    with ``movmean``), cells still void set to the mean of the kept ones (the script has none left on
    its single object), a Gaussian of ``ps.smooth_sigma_cells`` (rows, cols; :func:`~em3d_core.
    script_cepstrum.imgaussfilt`), and the calibration's depth of the completed
    angle, interpolated to the working grid as in :func:`complete_segments`.

    The script treats one object and its whole crop; on a frame of several segments each segment is
    that object. The completed angle map of the script is the completed depth's through a monotonic
    map, so its gradient's direction (the script's azimuth reference) is the completed depth's."""
    from em3d_core.script_cepstrum import from_package_angle_rad, imgaussfilt, to_package_angle_rad

    labels = seg.labels
    completed = np.full(labels.shape, np.nan)
    script_deg = from_package_angle_rad(cue.angle_rad)
    counts: dict[int, int] = {}
    cells: dict[int, ScriptCells] = {}
    for k in range(1, seg.count + 1):
        region = seg.regions[k - 1]
        vals = np.where(region & cue.valid, script_deg, np.nan)
        trimmed = trim_around_mean(vals, ps.trim_deg)
        n = int(np.isfinite(trimmed).sum())
        counts[k] = n
        if n == 0:
            continue
        filled = moving_mean_fill(trimmed, ps.fill_cells[0], axis=0)
        filled = moving_mean_fill(filled, ps.fill_cells[1], axis=1)
        filled = np.where(np.isfinite(filled), filled, np.nanmean(trimmed))
        smooth = imgaussfilt(filled, ps.smooth_sigma_cells)
        depth_cells = depth_from_angle(to_package_angle_rad(smooth), cal)
        cells[k] = ScriptCells(trimmed, smooth, depth_cells, np.isfinite(trimmed))
        _fill_segment(completed, labels == k, depth_cells, rv, ru)
    return Completion(completed, counts, cells)
