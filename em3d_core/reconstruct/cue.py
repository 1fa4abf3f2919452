"""Stage 2, the diffraction depth cue: the cepstrum of overlapping windows of the sliding 2 x 2 S0 sum,
depth through the calibration, voids below the confidence / texture thresholds
(:mod:`em3d_core.depth_cue`, :mod:`em3d_core.cepstrum`); and what the later stages take from it: the
improved method's rescue of texture-starved segments and each segment's outlier-free windows.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from em3d_core.camera import Camera, Reconstruction
from em3d_core.completion import reject_far_from_median, reject_outliers, rescue_agreeing
from em3d_core.depth_cue import DepthCue, diffraction_depth, s0_sliding_sum
from em3d_core.polarimetry import dark_level
from em3d_core.reconstruct.grid import inside_cells

__all__ = ["RESCUE_AGREE_REL", "RESCUE_BELOW_SHARE", "cue_branch", "prior_windows", "prior_weights",
           "relative_precision", "rescue_sparse_segments"]


def cue_branch(raw: np.ndarray, camera: Camera, *, pooled: bool, share=None, likelihood: bool = False
                ) -> tuple[DepthCue, DepthCue | None, float]:
    """Stage 2: the raw depth cue and, with ``pooled``, the pooled-spectra cue; and its time (s).
    Reads only the raw frame and the camera (runs beside :func:`polarization_branch`, which takes
    window batches handed to ``share`` once it is done: :func:`em3d_core.depth_cue.diffraction_depth`).

    With ``likelihood`` the cue is the likelihood estimator's against the camera's PSF stack
    (:func:`em3d_core.likelihood_cue.likelihood_depth`; no pooled cue): a frame where no window holds
    a DH signal is an :class:`~em3d_core.errors.InputError`."""
    t0 = time.perf_counter()
    s0_sum = s0_sliding_sum(raw, dark=dark_level(raw, camera))
    eight_bit = raw.dtype == np.uint8 and camera.sensor.bit_depth > 8
    if likelihood:
        from em3d_core.errors import InputError
        from em3d_core.likelihood_cue import likelihood_depth, require_dh_signal
        from em3d_core.psf_stack import camera_psf_stack

        stack = camera_psf_stack(camera)
        if stack is None:
            raise InputError("the likelihood cue fits the camera's PSF stack, and the camera file names none "
                             "(write psf_stack = \"psf_stack.npz\" of `em3d psf` or `em3d psf import`, or set "
                             "[reconstruction.cue] estimator = \"cepstrum\")", field="calibration.psf_stack")
        cue = likelihood_depth(s0_sum, camera, stack, counts_8bit=eight_bit)
        require_dh_signal(cue)
        return cue, None, time.perf_counter() - t0
    cue = diffraction_depth(s0_sum, camera, counts_8bit=eight_bit, share=share)
    # improved: a second cue from pooled spectra (fewer voids, less noise) sets each segment's level
    cue_level = diffraction_depth(s0_sum, camera, counts_8bit=eight_bit, pool=True, share=share) if pooled else None
    return cue, cue_level, time.perf_counter() - t0


#: improved cue rescue (:func:`rescue_sparse_segments`): agreeing windows differ by at most this
#: (relative), and the rescue runs only where fewer than this share of the textured windows pass
RESCUE_AGREE_REL = 0.02


RESCUE_BELOW_SHARE = 0.4


def rescue_sparse_segments(cue: DepthCue, regions: list[np.ndarray], cfg: Reconstruction) -> DepthCue:
    """The cue with, in every texture-starved segment, the windows that a neighbour confirms.

    A segment (``regions``: its cue cells) is texture-starved when fewer than
    :data:`RESCUE_BELOW_SHARE` of its textured windows pass the confidence threshold; there the one
    or two windows that pass are as likely a wrong cepstrum peak as the surface (a cardboard corner
    at 0.6 m: two windows pass, at 1.15 and 0.94 m, while five below the threshold agree on 0.60 m),
    and :func:`em3d_core.completion.rescue_agreeing` adds the windows of confidence
    ``>= cue_rescue_floor`` that agree with a neighbour. Elsewhere the threshold alone decides.
    """
    usable = (cue.texture_snr >= cfg.cue.min_texture_snr) & np.isfinite(cue.raw_depth_m)
    rescued = rescue_agreeing(cue.raw_depth_m, cue.confidence, usable, threshold=cfg.cue.confidence_threshold,
                              floor=cfg.cue.cue_rescue_floor, rel_agree=RESCUE_AGREE_REL)
    depth = cue.depth_m.copy()
    for region in regions:
        if np.sum(region & cue.valid) < RESCUE_BELOW_SHARE * np.sum(region & usable):
            depth[region] = rescued[region]
    return dataclasses.replace(cue, depth_m=depth)


def prior_windows(seg: np.ndarray, cue: DepthCue, b: int, cfg: Reconstruction
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The raw cue windows lying wholly on a segment, outliers dropped: (rows, cols, depth_m) of each.

    Outliers: isolated wrong cepstrum peaks (:func:`~em3d_core.completion.reject_outliers`), then
    windows farther than ``4 * cue_sigma_rel`` (robust, from the median absolute deviation) from the
    segment's median depth -- an object's relief is small against its distance.
    """
    inside = inside_cells(seg, cue, b)
    vals = reject_outliers(np.where(inside & cue.valid, cue.depth_m, np.nan), inside)
    vals = reject_far_from_median(vals, rel_floor=cfg.cue.cue_sigma_rel)
    gi, gj = np.nonzero(np.isfinite(vals))
    return gi, gj, vals[gi, gj]



def prior_weights(cue: DepthCue, gi: np.ndarray, gj: np.ndarray, zc: np.ndarray, cfg: Reconstruction) -> np.ndarray:
    """Weights (1 / relative variance) of the prior windows (rows ``gi``, cols ``gj``, depths ``zc``):
    each window's own ``(sigma_m / z)^-2`` for a likelihood cue, ``cue_sigma_rel^-2`` for all of them
    for the cepstrum (which reports no sigma)."""
    if cue.sigma_m is None:
        return np.full(zc.size, 1.0 / cfg.cue.cue_sigma_rel ** 2)
    return relative_precision(cue, gi, gj, zc)


def relative_precision(cue: DepthCue, gi: np.ndarray, gj: np.ndarray, zc: np.ndarray) -> np.ndarray:
    """``(sigma_m / z)^-2`` of a likelihood cue's windows (rows ``gi``, cols ``gj``, depths ``zc`` in m),
    the relative sigma floored at 1e-4: the weight of a window's log depth."""
    return 1.0 / np.maximum(cue.sigma_m[gi, gj] / zc, 1e-4) ** 2
