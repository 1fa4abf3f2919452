"""The multi-stage fusion (paper, Fig. 2 and Supplementary Section 5, Fig. S12): one raw frame and its
camera file in, absolute depth, normals and per-object surface index out.

The stages, in order (names as in :attr:`ReconstructionResult.timings_s`), each a module of this
package with one entry that takes arrays and small dataclasses and returns a dataclass:

1. ``polarimetry``    :func:`~.polarimetry.polarization_branch` -- Stokes, DoLP, AoLP, signal, raw
   zenith, and the cue-independent part of stage 3 (DoLP continuity test, watershed edge map).
2. ``depth_cue``      :func:`~.cue.cue_branch` -- the cepstrum depth cue (and, optionally, the pooled cue);
   "paper": :func:`~.cue.script_cue`, the authors' released script's.
3. ``continuity``     :func:`~.segmentation.segment_frame` -- GDOLP/DCD verdict, segments; improved:
   :func:`~.cue.rescue_sparse_segments` in texture-starved segments.
4. ``completion``     :func:`~.completion.complete_segments` -- each segment's completed depth ("paper":
   :func:`~.completion.script_complete_segments`, the script's completion of the lobe angles).
5. ``disambiguation`` :func:`~.azimuth.paper_azimuth` (Eq. S21) or :func:`~.azimuth.improved_azimuth`.
6. ``surface_index``  :func:`~.surface_index.script_surface_index` ("paper", Eq. S22 as the script solves
   it), :func:`~.surface_index.paper_surface_index` ("paper-text", Eq. S22) or
   :func:`~.surface_index.improved_surface_index` (the relief test) -- n_s per segment and the normals.
7. ``integration``    :func:`~.integration.integrate_paper` (Frankot-Chellappa + Eq. S23) or
   :func:`~.integration.integrate_improved` (+ :func:`~.integration.relevel`; with the likelihood cue
   no depth in :func:`~.segmentation.depth_edge_band`).
8. ``material``       :func:`~.material.segment_results`.

One pipeline with a per-stage strategy, not two pipelines: both methods run the same eight stages of
Fig. S12 in the same order on the same intermediate results, so one driver that reads top to bottom
shows both. Where the methods do different things the driver calls different stage functions (stages
5 and 7); where they differ in options of one algorithm (the superpixel polarimetry, the cue's outlier
rejection, the relief fit against Eq. S22) the stage function takes ``improved``.

Methods: "paper" is the paper's method as its authors' released script runs it (github
THUMetaOptics/EM3D, ``EM3D_experiment.m``) wherever the paper's text is silent (its constants:
``[reconstruction.paper]``, :class:`~em3d_core.camera.PaperScriptSettings`); "paper-text" is the paper's
text alone, as this package read it before the script was; "improved" is this package's method
(docs/design.md).

Output grid ("working grid"): full resolution for "paper-text", the superpixel grid (H/2 x W/2) for
"paper" and "improved"; :attr:`ReconstructionResult.binning` says which (:mod:`~.grid`).

Threads (``python -m benchmark.speed.reconstruct``): the schedule is here. The depth cue (stage 2, which
reads only the raw frame) runs beside the polarimetry and the cue-independent part of stage 3; the
polarimetry's thread then takes the cue's remaining window batches (:class:`em3d_core.runtime.
SharedWork`). The times of stages 1-3 therefore overlap (their sum exceeds the elapsed time; ``total``
is the elapsed time). Within a stage, independent work (segments, window batches, the joint solve's
two families, separate filters, row strips) fans out with :func:`em3d_core.runtime.map_parallel`, with
the results of the serial loop; stages pass results, never a shared array that threads write.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from em3d_core.camera import METHODS, Camera
from em3d_core.errors import InputError
from em3d_core.reconstruct.azimuth import improved_azimuth, paper_azimuth
from em3d_core.reconstruct.completion import complete_segments, script_complete_segments
from em3d_core.reconstruct.cue import cue_branch, rescue_sparse_segments, script_cue
from em3d_core.reconstruct.grid import cell_coords, cell_fractions, nearest_cells
from em3d_core.reconstruct.inputs import check_frame
from em3d_core.reconstruct.integration import integrate_improved, integrate_paper, relevel
from em3d_core.reconstruct.material import segment_results
from em3d_core.reconstruct.polarimetry import PolarBranch, polarization_branch
from em3d_core.reconstruct.result import STAGES, ReconstructionResult
from em3d_core.reconstruct.segmentation import depth_edge_band, edge_band_half_width, segment_frame
from em3d_core.reconstruct.surface_index import improved_surface_index, paper_surface_index, script_surface_index
from em3d_core.runtime import SharedWork, map_parallel

__all__ = ["reconstruct"]


class _StageClock:
    """Stage times (s) for :attr:`ReconstructionResult.timings_s`, and the optional progress bar."""

    def __init__(self, progress: bool) -> None:
        self.timings: dict[str, float] = {}
        self.start = self._last = time.perf_counter()
        self._bar = None
        if progress:
            from em3d_core.progress import progress_bar
            self._bar = progress_bar(total=len(STAGES), desc="reconstruct", unit="stage")

    def lap(self, name: str, seconds: float | None = None) -> None:
        """Close stage ``name``: the time since the previous lap, or ``seconds`` (a stage that ran beside
        another; the next lap then counts from now)."""
        now = time.perf_counter()
        self.timings[name] = now - self._last if seconds is None else seconds
        self._last = now
        if self._bar is not None:
            self._bar.set_postfix_str(name)
            self._bar.update(1)

    def since_lap(self) -> float:
        return time.perf_counter() - self._last

    def close(self) -> dict[str, float]:
        self.timings["total"] = time.perf_counter() - self.start
        if self._bar is not None:
            self._bar.close()
        return self.timings


def reconstruct(raw: np.ndarray, camera: Camera, *, mask: np.ndarray | None = None,
                method: str | None = None, progress: bool = False) -> ReconstructionResult:
    """Reconstruct absolute depth, normals and surface indices from one raw frame.

    Parameters
    ----------
    raw : (H, W) array_like
        The mosaicked frame (ADC counts) of ``camera``'s window.
    camera : Camera
        Sensor, optics, calibration and :class:`~em3d_core.camera.Reconstruction` settings.
    mask : (H, W) array_like, optional
        User segmentation at frame (or working-grid) resolution: non-zero = object; several distinct
        values or connected components = several objects.
    method : {"paper", "paper-text", "improved"}, optional
        Default ``camera.reconstruction.method``.
    progress : bool
        Show a progress bar over the stages (on a terminal).

    Returns
    -------
    ReconstructionResult

    Raises
    ------
    InputError
        A frame that does not fit the camera, a black or saturated frame, a camera without calibration.
    """
    cfg = camera.reconstruction
    method = method or cfg.method
    if method not in METHODS:
        raise InputError(f"must be one of {', '.join(map(repr, METHODS))}, got {method!r}", field="--method")
    raw = np.asarray(raw)
    check_frame(raw, camera)
    clock = _StageClock(progress)
    improved = method == "improved"
    script = method == "paper"

    # 1, 2 -------------------------------------------------- polarimetry beside the depth cue
    cue_work: list[SharedWork] = []

    def polarimetry_then_cue() -> PolarBranch:
        out = polarization_branch(raw, camera, method, cfg, edges=improved and mask is None, pol_vec=improved)
        for work in list(cue_work):        # the cue's remaining window batches
            work.run()
        return out

    def script_cue_branch():        # (check_frame has refused a camera without a calibration)
        t0 = time.perf_counter()
        return script_cue(raw, camera), None, time.perf_counter() - t0

    pol, (cue, cue_level, t_cue) = map_parallel(lambda branch: branch(), [
        polarimetry_then_cue,
        script_cue_branch if script else
        lambda: cue_branch(raw, camera, pooled=improved and cfg.cue.cue_level_pooled, share=cue_work.append,
                           likelihood=improved and cfg.cue.estimator == "likelihood")])
    b, shape = pol.binning, pol.dolp.shape
    rv, ru = cell_coords(cue, shape, b)
    clock.lap("polarimetry", pol.polarimetry_s)
    clock.lap("depth_cue", t_cue)

    # 3 ------------------------------------------------------ continuity, segmentation
    seg = segment_frame(pol.signal, pol.dolp, pol.s0, pol.continuity, pol.factor, cue, camera, b, cfg,
                        improved=improved, mask=mask, edges=pol.edges)
    if improved and cfg.cue.cue_rescue_floor > 0 and cue.estimator == "cepstrum":
        cue = rescue_sparse_segments(cue, seg.regions, cfg)
    clock.lap("continuity", clock.since_lap() + pol.continuity_s)

    # 4 ------------------------------------------------------ completion per segment
    if script:
        completion = script_complete_segments(seg, cue, rv, ru, camera.calibration, cfg.paper)
    else:
        completion = complete_segments(seg, cue, rv, ru, b, cfg, improved=improved)
    clock.lap("completion")

    # 5 ------------------------------------------------------ azimuth
    if improved:
        azimuth = improved_azimuth(pol.aolp, pol.dolp, seg.labels, completion.depth, cue, camera, b, cfg,
                                   pol_vec=pol.pol_vec)
    else:
        azimuth = paper_azimuth(pol.aolp, completion.depth, seg.labels, pol.x, pol.y, pol.rays)
    clock.lap("disambiguation")

    # 6 ------------------------------------------------------ surface index, normals
    if improved:
        index = improved_surface_index(azimuth, seg.labels, pol.dolp, pol.aolp, pol.theta_raw, cue, camera, b, cfg,
                                       s0=pol.s0, rv=rv, ru=ru)
    elif script:
        index = script_surface_index(azimuth, seg.labels, pol.dolp, pol.theta_raw, cue, completion.cells, camera, b,
                                     cfg, rays=pol.rays)
    else:
        index = paper_surface_index(azimuth, seg.labels, pol.dolp, pol.theta_raw, cue, camera, b, cfg, rv=rv, ru=ru,
                                    rays=pol.rays)
    clock.lap("surface_index")

    # 7 ------------------------------------------------------ integration, absolute depth
    depth = np.full(shape, np.nan)
    solvable = np.isfinite(index.theta) & np.isfinite(index.phi) & np.isfinite(completion.depth)
    if improved and solvable.any():
        lam = np.broadcast_to(float(cfg.integration.prior_weight), shape)      # (read at the solve grid's cells only)
        depth = integrate_improved(index.normals, completion.depth, seg.labels, solvable, camera, b, cfg, lam)
        if cue_level is not None:
            depth = relevel(depth, seg.labels, cue_level, b, cfg)
    elif solvable.any():
        levels = ({k: c.level_m for k, c in completion.cells.items() if np.isfinite(c.level_m)} if script
                  else None)
        depth = integrate_paper(index.normals, completion.depth, seg.labels, solvable, camera, b, levels)
    if improved and mask is None and camera.calibration is not None:
        # the pixels beside a depth discontinuity whose side the DH blur hides get no depth, not a wrong one
        half = edge_band_half_width(camera.calibration.lobe_separation_px, b)
        depth[depth_edge_band(seg, completion.depth, cue, half)] = np.nan
    clock.lap("integration")

    # 8 ------------------------------------------------------ material identification
    segments = segment_results(seg.labels, depth, index, completion.windows, cfg, azimuth.resolved())
    clock.lap("material")
    timings = clock.close()

    signal_cells = cell_fractions(pol.signal, cue, b, 0.5) > 0.5
    coverage = float(np.mean(cue.valid[signal_cells])) if signal_cells.any() else 0.0
    maps = {"dolp": pol.dolp, "aolp": pol.aolp, "theta_raw": np.where(pol.signal, pol.theta_raw, np.nan),
            "phi_raw": np.where(seg.labels > 0, pol.aolp + np.pi / 2, np.nan),    # the blind choice of Fig. S12c
            "raw_depth": cue.depth_m, "raw_confidence": cue.confidence, "gdolp": pol.continuity.gdolp,
            "completed_depth": completion.depth, "theta": index.theta, "phi": index.phi,
            "theta_depth": azimuth.theta_depth, "phi_depth": azimuth.phi_depth, "s0": pol.s0}
    if script:          # the script's cell maps, in its angle convention (degrees; em3d_core.script_cepstrum)
        from em3d_core.script_cepstrum import from_package_angle_rad
        trimmed, completed_deg = np.full(cue.angle_rad.shape, np.nan), np.full(cue.angle_rad.shape, np.nan)
        for k, c in completion.cells.items():
            region = seg.regions[k - 1]
            trimmed[region] = c.trimmed_deg[region]
            completed_deg[region] = c.completed_deg[region]
        maps["script_angle_deg"] = np.where(cue.valid, from_package_angle_rad(cue.angle_rad), np.nan)
        maps["script_angle_trimmed_deg"] = trimmed
        maps["script_angle_completed_deg"] = completed_deg
    if cue.sigma_m is not None:
        maps["raw_sigma_pct"] = 100 * cue.sigma_m / cue.raw_depth_m
        maps["raw_llr"] = cue.llr
    return ReconstructionResult(
        depth=depth, confidence=nearest_cells(cue.confidence, rv, ru), normals=index.normals, labels=seg.labels,
        segments=segments, dcd=pol.continuity.dcd, continuous=pol.continuity.continuous, coverage=coverage,
        timings_s=timings, maps=maps, method=method, binning=b,
        settings=dataclasses.asdict(dataclasses.replace(cfg, method=method)), cue=cue, camera=camera)
