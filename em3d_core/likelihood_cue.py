"""The likelihood depth cue on a frame: every window of the sliding-sum intensity fitted against the
camera's PSF stack (:func:`em3d_core.dh_likelihood.fit_windows`), with its sigma and null test, on
the same window grid as the cepstrum cue (:mod:`em3d_core.depth_cue`).

A window is valid (has a depth) when its null test passes (``llr > CueSettings.llr_threshold``: the
DH pair is there), its depth lies within 3 sigma of the calibrated range (``[calibration]``
depths), away from the stack's margin depths beyond it (where the estimates of windows that hold
little collect), and the window fits the model's premise, a texture over the whole window: at
least :data:`MIN_LIT_SHARE` of it lit (:data:`LIT_NOISE_SIGMAS` times the read noise of the sliding
2 x 2 sum: light, not noise; a threshold relative to the frame's brightest pixels would call a dim
diffuse plane beside a specular highlight dark). (The cepstrum's texture-SNR floor is not applied: on
1 px texture through the DH the two-column differences it measures fall below it on windows the fit
reads honestly, ``benchmark.cue_efficiency``: coverage 0.86 to 0 at 1.4 m, contrast 0.3.) A frame
without any valid window has no DH signal: :func:`require_dh_signal` says so.
"""
from __future__ import annotations

import functools

import numpy as np

from em3d_core.camera import Camera, CueSettings
from em3d_core.cue_bound import raw_noise_var
from em3d_core.depth_cue import DepthCue, frame_gain_e_per_count, texture_snr_grid, window_starts, window_sums
from em3d_core.dh_likelihood import LikelihoodSettings, fit_windows
from em3d_core.dh_spectra import window_spectra
from em3d_core.errors import InputError
from em3d_core.psf_stack import PSFStack, check_stack
from em3d_core.runtime import map_parallel

__all__ = ["likelihood_depth", "lit_share", "require_dh_signal", "LIT_NOISE_SIGMAS", "MIN_LIT_SHARE", "NO_DH_SIGNAL",
           "OUT_OF_RANGE"]

_CHUNK = 128  # windows per batch (bounds memory: 128 x 6 x 1.3k float32 per Fisher stack)

#: highest frequency (cycles/pixel) the estimator fits. Above 0.3 the DH transfer is below 1e-5 of its
#: peak, yet those bins pin the tail of the texture's spectrum: fitting only up to 0.3 or 0.4 lets the
#: null model (a smooth spectrum through an in-focus lens) mimic a blurred texture through the DH, and
#: the null test then voids most windows of a 4 px-feature texture (benchmark.cue_efficiency --quick:
#: coverage 100 % at 0.5, 28 % / 4 % at 0.4, 0 % at 0.3)
MAX_FREQ = 0.5
#: above this frequency (cycles/pixel) the estimator groups the bins (3 x 3 blocks of the grid,
#: :func:`em3d_core.dh_spectra.window_spectra`): the DH transfer is below 1e-4 of its peak there
GROUP_ABOVE = 0.25

#: least share of a window's pixels that must be lit for its fit to count. Windows over an empty
#: background (read noise clipped at 0: less variance than the noise model, texture SNR ~ -0.7) or
#: over an object's edge against it (a bright part beside a dark one: not a stationary texture)
#: passed the null test with wrong depths, 52 and 7 of the 59 valid windows of generalization run
#: gen1001-008 (a small textureless plane on nothing), z-scores 5-300
MIN_LIT_SHARE = 0.95
#: a pixel of the sliding 2 x 2 sum is lit above this many standard deviations of its read noise
#: (gen1001-008's empty background: a median of 2 counts, the noise 2.3; S13's dim screw plane: 170)
LIT_NOISE_SIGMAS = 10.0


@functools.lru_cache(maxsize=1)
def _blas_controller():
    """threadpoolctl's controller of the loaded BLAS libraries, built once (``threadpool_limits`` looks
    them up again on every call: ~1.5 ms a frame)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


NO_DH_SIGNAL = ("no double-helix signal in this frame (every depth-cue window fails the null test): "
                "is the camera file's PSF stack right, and does the frame come through the DH lens?")


def likelihood_depth(intensity: np.ndarray, camera: Camera, stack: PSFStack, *, offset_px: float = 0.5,
                     counts_8bit: bool = False, settings: CueSettings | None = None,
                     workers: int | None = None) -> DepthCue:
    """Per-window maximum-likelihood depth of ``intensity`` against ``stack`` (see the module notes).

    Parameters
    ----------
    intensity : (h, w) polarization-free intensity at sensor resolution (counts above dark), e.g.
        :func:`em3d_core.depth_cue.s0_sliding_sum`.
    camera : the sensor's noise model and ``reconstruction.cue`` (window, stride, threshold, taper).
    stack : the PSF stack the camera file names (:func:`em3d_core.psf_stack.check_stack`: the sensor's
        pixel pitch, the calibration's depths).
    offset_px : position of ``intensity[0, 0]`` in frame pixels (0.5 for the sliding 2 x 2 sum).
    counts_8bit : the frame is an 8-bit frame of a deeper sensor (noise model in 8-bit counts).

    Returns
    -------
    DepthCue with ``estimator="likelihood"``, ``sigma_m`` and ``llr``; ``confidence`` is
    ``llr / (llr + llr_threshold)`` clipped to [0, 1] (0.5 at the threshold).
    """
    cfg = settings or camera.reconstruction.cue
    sensor = camera.sensor
    check_stack(stack, camera)
    img = np.asarray(intensity, dtype=np.float32)
    win, stride = int(cfg.window_px), int(cfg.stride_px)
    sv, su = window_starts(img.shape[0], win, stride), window_starts(img.shape[1], win, stride)
    gv, gu = sv.size, su.size
    spectra = window_spectra(stack, win, taper_alpha=cfg.likelihood_taper, max_freq=MAX_FREQ, group_above=GROUP_ABOVE)
    gain = frame_gain_e_per_count(sensor, counts_8bit)
    n = gv * gu
    fields = ("position", "depth_m", "sigma_m", "llr")
    out = {f: np.full(n, np.nan) for f in fields}
    if n:
        view = np.lib.stride_tricks.sliding_window_view(img, (win, win))
        vv, uu = np.meshgrid(sv, su, indexing="ij")
        vv, uu = vv.ravel(), uu.ravel()

        def chunk(a: int) -> None:
            b = min(n, a + _CHUNK)
            patches = view[vv[a:b], uu[a:b]]
            mean_raw = patches.mean(axis=(1, 2), dtype=np.float64) / 4.0
            fit = fit_windows(patches, spectra, raw_noise_var(mean_raw, gain, sensor.read_noise_e),
                              LikelihoodSettings())
            for f in fields:
                out[f][a:b] = getattr(fit, f)

        # one BLAS thread per batch: the batches run on every core already, and OpenBLAS's own threads on
        # top of them cost 2.7x on a full frame (2 cores: 2.18 s against 0.82 s)
        with _blas_controller().limit(limits=1, user_api="blas"):
            map_parallel(chunk, range(0, n, _CHUNK), threads=None if workers is None or workers < 0 else workers)
    pos = out["position"].reshape(gv, gu)
    raw = out["depth_m"].reshape(gv, gu)
    llr = out["llr"].reshape(gv, gu)
    sigma = out["sigma_m"].reshape(gv, gu)
    # inside the calibrated range (the stack's margin depths beyond it attract the estimates of windows
    # that hold little: far walls read 0.497 m on the generalization suite), and not clamped at an end
    cal = camera.calibration
    lo, hi = (cal.z_min_m, cal.z_max_m) if cal is not None else (-np.inf, np.inf)
    reach = 3.0 * np.nan_to_num(sigma, nan=0.0)          # (a plane at the range's end stays whole)
    inside = (pos > 0.5) & (pos < spectra.n_depths - 1.5) & (raw + reach >= lo) & (raw - reach <= hi)
    snr = texture_snr_grid(img, sv, su, win, gain_e_per_count=gain, read_noise_e=sensor.read_noise_e) if n \
        else np.zeros((gv, gu))
    lit = lit_share(img, sv, su, win, LIT_NOISE_SIGMAS * 2.0 * sensor.read_noise_e / gain) if n else np.zeros((gv, gu))
    ok = inside & (llr > cfg.llr_threshold) & np.isfinite(sigma) & (sigma > 0) & (lit >= MIN_LIT_SHARE)
    conf = np.clip(np.where(llr > 0, llr / (llr + cfg.llr_threshold), 0.0), 0.0, 1.0)
    centre = (win - 1) / 2 + offset_px
    nan = np.full((gv, gu), np.nan)
    return DepthCue(depth_m=np.where(ok, raw, np.nan), raw_depth_m=np.where(inside, raw, np.nan),
                    confidence=np.nan_to_num(conf), texture_snr=snr, angle_rad=nan, separation_px=nan,
                    centres_v=sv + centre, centres_u=su + centre, window_px=win, stride_px=stride,
                    threshold=float(cfg.llr_threshold), estimator="likelihood",
                    sigma_m=np.where(inside, sigma, np.nan), llr=llr)


def lit_share(img: np.ndarray, starts_v: np.ndarray, starts_u: np.ndarray, win: int, level: float) -> np.ndarray:
    """(gv, gu) share of each ``win`` x ``win`` window's pixels above ``level`` (counts)."""
    lit = (np.asarray(img) > level).astype(np.float32)
    return window_sums(lit, starts_v, starts_u, win) / float(win * win)


OUT_OF_RANGE = ("every depth-cue window that holds a double-helix signal lies at an end of the PSF stack's "
                "depths: the scene is nearer or farther than the camera measures")


def require_dh_signal(cue: DepthCue) -> None:
    """Raise :class:`InputError` when no window of a likelihood cue is valid: :data:`OUT_OF_RANGE` where
    windows pass the null test but sit at an end of the stack, :data:`NO_DH_SIGNAL` otherwise."""
    if cue.estimator != "likelihood" or not cue.depth_m.size or np.any(cue.valid):
        return
    passed = (cue.llr > cue.threshold) & ~np.isfinite(cue.raw_depth_m)
    raise InputError(OUT_OF_RANGE if passed.any() else NO_DH_SIGNAL, field="frame")
