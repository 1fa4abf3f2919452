"""Diffraction depth cue: the DH rotation in overlapping sub-images, mapped to depth by the calibration.

Paper, Supplementary Section 5 (Fig. S12d): the power cepstrum of each sub-image gives the rotation
angle of the double-helix PSF (:mod:`em3d_core.cepstrum`, the estimator the calibration uses too), the
calibration turns it into an absolute depth, and sub-images whose confidence is below the threshold
are voids of the raw depth map.

Intensity. The cepstrum must not see the polarizer mosaic (its period-2 pattern would add spectral
lines). We use the *sliding 2x2 sum* of the raw frame: every 2x2 neighbourhood holds each polarizer
angle once, so the sum is ``(k1 + k2) S0`` whatever the polarization (exact where the light is
locally uniform over the 2x2 block), at full sensor resolution. Its centre lies half a pixel down
and right of the top-left pixel of the block; the window centres below account for that.

Coordinates: pixel (row v, col u) of the frame (the camera window), centres in pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from em3d_core.camera import Calibration, Camera, CueSettings, Sensor, depth_from_angle
from em3d_core.cepstrum import cepstrum_rotation_batch, pool_neighbours, power_spectra
from em3d_core.runtime import SharedWork, map_parallel

__all__ = ["DepthCue", "frame_gain_e_per_count", "s0_sliding_sum", "window_starts", "window_sums", "texture_snr",
           "texture_snr_grid", "diffraction_depth"]

_CHUNK = 512  # windows per batch of FFTs (bounds memory: 512 x 96 x 96 float32 ~ 19 MB per buffer)
_SHARED_BATCHES = 16  # at least this many batches when they are shared with another branch


@dataclass(frozen=True)
class DepthCue:
    """Raw absolute depth on the grid of sub-image centres.

    Attributes
    ----------
    depth_m : (gv, gu) float64, metres; NaN in voids (confidence below threshold, or an angle
        outside the calibrated span).
    raw_depth_m : (gv, gu) depth of every window regardless of confidence (NaN outside the span).
    confidence : (gv, gu) cepstrum confidence in [0, 1] (:func:`em3d_core.cepstrum.cepstrum_rotation_batch`).
    texture_snr : (gv, gu) texture-to-noise variance ratio of each window (:func:`texture_snr`);
        windows below ``CueSettings.min_texture_snr`` are voids whatever their confidence.
    angle_rad : (gv, gu) DH rotation angle in [0, pi).
    separation_px : (gv, gu) lobe separation (pixels).
    centres_v, centres_u : (gv,), (gu,) window centres in frame pixel coordinates (row, col).
    window_px, stride_px : sub-image size and step (pixels).
    threshold : the confidence threshold applied.
    pooled : whether each window's power spectrum was averaged with its neighbours' before the
        cepstrum (:func:`em3d_core.cepstrum.pool_neighbours`).
    estimator : "cepstrum" (this module), "likelihood" (:mod:`em3d_core.likelihood_cue`) or "script" (the
        paper method's, :func:`em3d_core.reconstruct.cue.script_cue`).
    sigma_m : (gv, gu) standard deviation of raw_depth_m (m), from the likelihood's curvature; None
        for the cepstrum, which has none.
    llr : (gv, gu) log-likelihood ratio of "DH signal" against "no DH signal" (the null test); None
        for the cepstrum.
    """

    depth_m: np.ndarray
    raw_depth_m: np.ndarray
    confidence: np.ndarray
    texture_snr: np.ndarray
    angle_rad: np.ndarray
    separation_px: np.ndarray
    centres_v: np.ndarray
    centres_u: np.ndarray
    window_px: int
    stride_px: int
    threshold: float
    pooled: bool = False
    estimator: str = "cepstrum"
    sigma_m: np.ndarray | None = None
    llr: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        """(gv, gu) bool: windows with a depth."""
        return np.isfinite(self.depth_m)

    @property
    def coverage(self) -> float:
        """Share of windows with a depth."""
        return float(np.mean(self.valid)) if self.depth_m.size else 0.0


def s0_sliding_sum(raw: np.ndarray, *, dark: float = 0.0) -> np.ndarray:
    """Polarization-free intensity at full resolution: the sliding 2x2 sum of the raw mosaic.

    Parameters
    ----------
    raw : (H, W) array_like, ADC counts.
    dark : float, dark offset (counts) removed from each pixel.

    Returns
    -------
    (H - 1, W - 1) float32, counts; element [i, j] sums raw[i:i+2, j:j+2] (centre at i + 0.5, j + 0.5).
    """
    r = np.asarray(raw, dtype=np.float32)
    s = r[:-1, :-1] + r[1:, :-1]
    s += r[:-1, 1:]
    s += r[1:, 1:]
    if dark:
        s -= np.float32(4 * dark)
    return s


def frame_gain_e_per_count(sensor: Sensor, counts_8bit: bool) -> float:
    """Electrons per count of a frame of ``sensor``: an 8-bit frame of a deeper sensor carries counts
    scaled by 255 / max_count, so each of its counts holds max_count / 255 of the sensor's."""
    return sensor.gain_e_per_count * (sensor.max_count / 255.0 if counts_8bit else 1.0)


def window_starts(n: int, window: int, stride: int) -> np.ndarray:
    """Start indices of windows of ``window`` px every ``stride`` px, centred on ``n`` samples."""
    if n < window:
        return np.zeros(0, dtype=int)
    count = (n - window) // stride + 1
    first = ((n - window) - (count - 1) * stride) // 2
    return first + stride * np.arange(count)


def texture_snr(patches: np.ndarray, *, gain_e_per_count: float, read_noise_e: float,
                pixels_summed: int = 4) -> np.ndarray:
    """Texture-to-noise variance ratio of each patch of a sliding-sum intensity.

    Parameters
    ----------
    patches : (N, h, w) array_like, sliding sums of ``pixels_summed`` raw pixels (counts above dark).
    gain_e_per_count, read_noise_e : sensor conversion gain (e-/count) and read noise (e-).
    pixels_summed : raw pixels in each sample (4 for :func:`s0_sliding_sum`).

    Returns
    -------
    (N,) float: ``var(d) / (2 var_noise) - 1`` with ``d`` the differences of samples two columns
    apart (which share no raw pixel, so their noise is independent) and ``var_noise`` the shot +
    read noise of a sample at the patch's mean level. ~0 for a textureless patch, large for texture.
    """
    x = np.asarray(patches, dtype=np.float32)
    d = x[:, :, 2:] - x[:, :, :-2]
    var_d = d.var(axis=(1, 2), dtype=np.float64)
    mean = np.maximum(x.mean(axis=(1, 2), dtype=np.float64), 0.0)
    g = float(gain_e_per_count)
    var_noise = mean / g + pixels_summed * (read_noise_e / g) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = var_d / (2 * var_noise) - 1.0
    return np.where(var_noise > 0, snr, np.inf)


def _row_block_sums(a: np.ndarray, bounds: np.ndarray, *, square: bool = False) -> np.ndarray:
    """float64 sums of the rows ``[bounds[i], bounds[i + 1])`` of ``a`` (or of its squares, in float64)."""
    step = np.diff(bounds)
    if step.size and np.all(step == step[0]):             # regular window grid: one reshape
        blk = a[bounds[0]:bounds[-1]].reshape(step.size, int(step[0]), a.shape[1])
        if square:
            return np.einsum("ijk,ijk->ik", blk, blk, dtype=np.float64)
        return blk.sum(axis=1, dtype=np.float64)
    sub = a[bounds[0]:bounds[-1]]
    if square:
        sub = np.square(sub, dtype=np.float64)
    return np.add.reduceat(sub, bounds[:-1] - bounds[0], axis=0, dtype=np.float64)


def _window_sums(blocks: np.ndarray, bounds: np.ndarray, starts: np.ndarray, win: int, axis: int) -> np.ndarray:
    """Sums over ``[s, s + win)`` (for each s of ``starts``) from the sums ``blocks`` over the
    intervals between consecutive ``bounds`` along ``axis`` (differences of their running sum)."""
    zero = np.zeros_like(np.take(blocks, [0], axis=axis))
    run = np.concatenate([zero, np.cumsum(blocks, axis=axis)], axis=axis)
    return (np.take(run, np.searchsorted(bounds, starts + win), axis=axis)
            - np.take(run, np.searchsorted(bounds, starts), axis=axis))


def window_sums(a: np.ndarray, starts_v: np.ndarray, starts_u: np.ndarray, win: int, *, width: int | None = None,
                square: bool = False) -> np.ndarray:
    """(gv, gu) float64 sums of ``a`` (or of its squares) over the windows of ``win`` rows and ``width``
    (default ``win``) columns starting at ``starts_v`` x ``starts_u``: block sums between the windows'
    bounds, then differences of their running sums, so every sample is read once, not once per
    overlapping window."""
    width = win if width is None else int(width)
    bv = np.unique(np.concatenate([starts_v, starts_v + win]))
    bu = np.unique(np.concatenate([starts_u, starts_u + width]))
    rows = _row_block_sums(a, bv, square=square)                                      # (nb, W)
    cols = np.add.reduceat(rows[:, bu[0]:bu[-1]], bu[:-1] - bu[0], axis=1)
    cols = _window_sums(cols, bu, starts_u, width, 1)                                 # (nb, gu)
    return _window_sums(cols, bv, starts_v, win, 0)                                   # (gv, gu)


def texture_snr_grid(img: np.ndarray, starts_v: np.ndarray, starts_u: np.ndarray, win: int, *,
                     gain_e_per_count: float, read_noise_e: float, pixels_summed: int = 4) -> np.ndarray:
    """:func:`texture_snr` of every ``win`` x ``win`` window of ``img`` at the given starts, (gv, gu).

    The same statistic (to rounding: one-pass float64 sums instead of numpy's two-pass variance;
    exact sums for integer-valued frames) from window sums of the samples, of the two-column
    differences and of their squares: every sample is read once, not once per overlapping window.
    """
    x = np.asarray(img, dtype=np.float32)
    d = x[:, 2:] - x[:, :-2]                               # float32, as in texture_snr
    n_x, n_d = float(win * win), float(win * (win - 2))
    mean = np.maximum(window_sums(x, starts_v, starts_u, win) / n_x, 0.0)
    md = window_sums(d, starts_v, starts_u, win, width=win - 2) / n_d
    var_d = np.maximum(window_sums(d, starts_v, starts_u, win, width=win - 2, square=True) / n_d - md ** 2, 0.0)
    g = float(gain_e_per_count)
    var_noise = mean / g + pixels_summed * (read_noise_e / g) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = var_d / (2 * var_noise) - 1.0
    return np.where(var_noise > 0, snr, np.inf)


def _ring(cal: Calibration, settings: CueSettings) -> tuple[float, float]:
    sep = float(cal.lobe_separation_px)
    return settings.ring_min_factor * sep, settings.ring_max_factor * sep


def diffraction_depth(intensity: np.ndarray, camera: Camera, *, offset_px: float = 0.5,
                      counts_8bit: bool = False, settings: CueSettings | None = None,
                      workers: int | None = None, pool: bool = False,
                      share: Callable[[SharedWork], None] | None = None) -> DepthCue:
    """Raw depth map from the cepstrum of overlapping windows of ``intensity``.

    Parameters
    ----------
    intensity : (h, w) array_like
        Polarization-free intensity at sensor resolution (e.g. :func:`s0_sliding_sum`).
    camera : Camera
        Needs ``calibration`` (rotation -> depth, lobe separation for the ring) and the
        ``reconstruction.cue`` settings (window, stride, ring factors, smoothing, threshold).
    offset_px : float
        Position of ``intensity[0, 0]`` in frame pixel coordinates (0.5 for the sliding 2x2 sum).
    counts_8bit : bool
        The frame is an 8-bit frame of a deeper sensor (for the noise model of :func:`texture_snr`).
    settings : CueSettings, optional
        Overrides ``camera.reconstruction.cue``.
    workers : int, optional
        Threads (each window batch runs on one thread with single-threaded FFTs); default:
        :func:`em3d_core.runtime.max_threads` (one per core).
    pool : bool
        Average each window's power spectrum with its 3 x 3 neighbours' (binomial weights,
        :func:`em3d_core.cepstrum.pool_neighbours`) before the cepstrum: the improved method's cue. The
        paper takes every sub-image alone (``False``).
    share : callable, optional
        Handed the window batches as a :class:`em3d_core.runtime.SharedWork` before they run (on this
        thread alone), so that a branch of work beside the cue can take batches when it is done; the
        result does not change. Default: the batches on :func:`em3d_core.runtime.map_parallel`.

    Returns
    -------
    DepthCue
    """
    if camera.calibration is None:
        raise ValueError("the camera has no [calibration]; run `em3d psf` or use a calibrated camera file")
    cfg = settings or camera.reconstruction.cue
    cal = camera.calibration
    img = np.asarray(intensity, dtype=np.float32)
    win, stride = int(cfg.window_px), int(cfg.stride_px)
    sv = window_starts(img.shape[0], win, stride)
    su = window_starts(img.shape[1], win, stride)
    gv, gu = sv.size, su.size
    r_min, r_max = _ring(cal, cfg)
    n = gv * gu
    ang = np.full(n, np.nan)
    sep = np.full(n, np.nan)
    conf = np.zeros(n)
    snr = np.zeros(n)
    sensor = camera.sensor
    if n:
        gain = frame_gain_e_per_count(sensor, counts_8bit)
        view = np.lib.stride_tricks.sliding_window_view(img, (win, win))
        vv, uu = np.meshgrid(sv, su, indexing="ij")
        vv, uu = vv.ravel(), uu.ravel()
        # batches of whole window rows (pooling needs the rows above and below: one halo row each side,
        # so that every batch pools exactly as the whole grid would)
        rows = max(1, _CHUNK // gu)
        if share is not None:            # finer batches, so that a helper finds some left to take
            rows = max(1, min(rows, -(-gv // _SHARED_BATCHES)))

        def chunk(r0: int) -> None:
            r1 = min(gv, r0 + rows)
            a, b = r0 * gu, r1 * gu
            power = None
            if pool:
                h0, h1 = max(0, r0 - 1), min(gv, r1 + 1)
                grid = power_spectra(view[vv[h0 * gu:h1 * gu], uu[h0 * gu:h1 * gu]], workers=1)
                grid = pool_neighbours(grid.reshape(h1 - h0, gu, *grid.shape[1:]))
                power = grid[r0 - h0:r1 - h0].reshape(b - a, *grid.shape[2:])
            pk = cepstrum_rotation_batch(view[vv[a:b], uu[a:b]], sep_min_px=r_min, sep_max_px=r_max,
                                         smooth_sigma_px=cfg.cepstrum_smooth_px, workers=1, power=power)
            ang[a:b], sep[a:b], conf[a:b] = pk.angle_rad, pk.separation_px, pk.confidence

        # chunks on parallel threads, one FFT thread each: numpy and the FFTs release the GIL, so the
        # whole per-window pipeline runs on every core (not only the transforms)
        if share is not None:
            work = SharedWork(chunk, range(0, gv, rows))
            share(work)
            work.run()
            work.wait()
        else:
            map_parallel(chunk, range(0, gv, rows), threads=None if workers is None or workers < 0 else workers)
    raw_depth = depth_from_angle(ang, cal).reshape(gv, gu) if n else np.zeros((gv, gu))
    conf = conf.reshape(gv, gu)
    if n:
        snr = texture_snr_grid(img, sv, su, win, gain_e_per_count=gain, read_noise_e=sensor.read_noise_e)
    else:
        snr = snr.reshape(gv, gu)
    ok = (conf >= cfg.confidence_threshold) & (snr >= cfg.min_texture_snr)
    depth = np.where(ok, raw_depth, np.nan)
    centre = (win - 1) / 2 + offset_px
    return DepthCue(depth_m=depth, raw_depth_m=raw_depth, confidence=conf, texture_snr=snr,
                    angle_rad=ang.reshape(gv, gu), separation_px=sep.reshape(gv, gu),
                    centres_v=sv + centre, centres_u=su + centre, window_px=win, stride_px=stride,
                    threshold=float(cfg.confidence_threshold), pooled=bool(pool))
