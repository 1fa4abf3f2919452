"""Stage 2, the diffraction depth cue: the cepstrum of overlapping windows of the sliding 2 x 2 S0 sum,
depth through the calibration, voids below the confidence / texture thresholds
(:mod:`em3d_core.depth_cue`, :mod:`em3d_core.cepstrum`); and what the later stages take from it: the
improved method's rescue of texture-starved segments and each segment's outlier-free windows.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from scipy import signal

from em3d_core.camera import Camera, Reconstruction, depth_from_angle
from em3d_core.completion import reject_far_from_median, reject_outliers, rescue_agreeing
from em3d_core.depth_cue import (DepthCue, diffraction_depth, frame_gain_e_per_count, s0_sliding_sum,
                                 texture_snr_grid, window_starts)
from em3d_core.script_cepstrum import script_angles_deg, to_package_angle_rad
from em3d_core.polarimetry import dark_level
from em3d_core.reconstruct.grid import inside_cells

__all__ = ["RESCUE_AGREE_REL", "RESCUE_BELOW_SHARE", "cue_branch", "prior_windows", "prior_weights",
           "relative_precision", "rescue_sparse_segments", "script_cue"]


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


def script_cue(raw: np.ndarray, camera: Camera) -> DepthCue:
    """The paper method's depth cue as the authors' released script computes it
    (:mod:`em3d_core.script_cepstrum`; settings ``camera.reconstruction.paper``): sub-images of the
    median-filtered raw frame (``medfilt2``: zeros beyond the edges), each read by the two-spot rule.

    The sub-image is ``cepstrum_window_px`` (the script's 400 px on a 2000 x 1600 crop), shrunk to the
    frame's shorter side (even) where the frame is smaller: a benchmark window cut from a sensor frame
    keeps one sub-image rather than none. ``confidence`` is ``1 - third / (1 + second)`` against the
    threshold ``1 - third_peak_ratio``, so that ``valid`` is the script's test; ``angle_rad`` is in
    this package's convention (the script's angle is :func:`~em3d_core.script_cepstrum.
    from_package_angle_rad` of it) and the depth is the camera's calibration of it.
    """
    if camera.calibration is None:
        raise ValueError("the camera has no [calibration]; run `em3d psf` or use a calibrated camera file")
    ps, cal, sensor = camera.reconstruction.paper, camera.calibration, camera.sensor
    img = np.asarray(raw, dtype=np.float32)
    if ps.raw_median_px > 1:
        img = signal.medfilt2d(img, ps.raw_median_px)      # (ndimage's median, the same values, is slower)
    win = min(int(ps.cepstrum_window_px), 2 * (min(img.shape) // 2))
    sv = window_starts(img.shape[0], win, ps.cepstrum_stride_px)
    su = window_starts(img.shape[1], win, ps.cepstrum_stride_px)
    sep = cal.lobe_separation_px
    spots = script_angles_deg(img, sv, su, win, ring_min_px=ps.ring_min * sep, ring_max_px=ps.ring_max * sep,
                              sigma_px=ps.cepstrum_sigma_px, spot_radius_px=ps.spot_radius_px,
                              noise_factor=ps.noise_factor, third_peak_ratio=ps.third_peak_ratio)
    shape = (sv.size, su.size)
    ang = to_package_angle_rad(spots.angle_deg).reshape(shape)
    raw_depth = depth_from_angle(ang, cal)
    conf = (1.0 - spots.third / (1.0 + spots.second)).reshape(shape) if spots.valid.size else np.zeros(shape)
    valid = spots.valid.reshape(shape) & np.isfinite(raw_depth)
    gain = frame_gain_e_per_count(sensor, raw.dtype == np.uint8 and sensor.bit_depth > 8)
    snr = (texture_snr_grid(img, sv, su, win, gain_e_per_count=gain, read_noise_e=sensor.read_noise_e)
           if sv.size and su.size else np.zeros(shape))
    sep_px = np.hypot(spots.du_px, spots.dv_px).reshape(shape) / 2.0      # the two spots are +d and -d
    centre = (win - 1) / 2
    return DepthCue(depth_m=np.where(valid, raw_depth, np.nan), raw_depth_m=raw_depth, confidence=conf,
                    texture_snr=snr, angle_rad=ang, separation_px=sep_px, centres_v=sv + centre,
                    centres_u=su + centre, window_px=win, stride_px=int(ps.cepstrum_stride_px),
                    threshold=1.0 - float(ps.third_peak_ratio), estimator="script")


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
