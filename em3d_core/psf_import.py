"""A measured PSF stack: point-source frames at known distances -> :class:`~em3d_core.psf_stack.PSFStack`.

The paper measures the assembled camera's PSF with a 30 um pinhole lit by the 800 nm LED, moved along
the optical axis while the image distance stays fixed (Methods, "PSF and diffraction efficiency
measurement"; Supplementary Fig. S5). This module turns one raw frame per distance into the stack that
the simulator would have written (:func:`import_psf_stack`):

1. intensity (:func:`point_source_intensity`): the polarizer mosaic must not imprint on the kernel.
   Each of the four 2x2-mosaic sub-lattices is scaled to the same energy: a point source has one
   polarization state, so behind each polarizer the image is the same PSF times that polarizer's
   transmission for the state, and the balance removes it exactly, at full resolution. (The sliding
   2x2 sum of :func:`em3d_core.depth_cue.s0_sliding_sum` would blur the kernel by its 2 x 2 box,
   which :mod:`em3d_core.dh_spectra` applies itself: the stack holds the pixel PSF, as simulated.)
2. background (:func:`border_background`): median and MAD noise of the frame's border;
3. the PSF (:func:`measure_psf`): threshold at ``threshold`` of the smoothed peak around the brightest
   spot (the two DH lobes); the centre is the intensity centroid of the thresholded pair (the lobes'
   midpoint, where the simulated stack puts the optical axis), the lobe-axis angle the orientation of
   its second moments, from +u toward +v in [0, pi);
4. the kernel (:func:`cut_kernel`): ``kernel_px`` square, its centre pixel ``(kernel_px // 2,
   kernel_px // 2)`` on the measured centre to a sub-pixel shift (Fourier shift), summing to 1;
5. the angles, sorted by depth and unwrapped, must turn one way (:func:`check_rotation`): a mislabelled
   frame turns them back;
6. resampling (:func:`resample_stack`) onto depths uniform in 1/z over the measured span, linear in 1/z
   between the measured neighbours (the convention of :meth:`PSFStack.kernels_at`).

Units: metres and radians; pixel positions (row v, column u) of the frame as read, pixel centres at
integers. Errors are :class:`~em3d_core.errors.InputError` naming the frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from em3d_core.errors import InputError
from em3d_core.psf_stack import PSFStack

#: the simulator's kernel size (em3d_sim.optics.psf.PSFSettings.kernel_px), the default here
DEFAULT_KERNEL_PX = 129


@dataclass(frozen=True)
class ImportSettings:
    """How frames become kernels.

    Attributes
    ----------
    kernel_px : odd kernel size (pixels); None: :data:`DEFAULT_KERNEL_PX`, or the largest odd size that
        fits every frame around its PSF when that is smaller.
    n_depths : depths of the output stack (uniform in 1/z over the measured span).
    threshold : fraction of the smoothed peak above which pixels belong to the lobes.
    smooth_px : Gaussian sigma (pixels) of the smoothing used to find the peak and the lobes.
    min_snr : the smoothed peak must stand this many noise sigmas above the background.
    border_px : width (pixels) of the frame border that gives the background and its noise.
    max_step_rad : largest rotation between measured neighbours that unwraps reliably (an axis angle
        is known modulo pi, so steps near pi/2 are ambiguous).
    tolerance_rad : a step against the rotation's sense by at most this much is noise, not an error.
    """

    kernel_px: int | None = None
    n_depths: int = 64
    threshold: float = 0.3
    smooth_px: float = 1.0
    min_snr: float = 10.0
    border_px: int = 8
    max_step_rad: float = float(np.radians(60.0))
    tolerance_rad: float = float(np.radians(0.5))

    def validate(self) -> None:
        if self.kernel_px is not None and (self.kernel_px < 3 or self.kernel_px % 2 == 0):
            raise InputError(f"must be an odd number >= 3, got {self.kernel_px}", field="--kernel-px")
        if self.n_depths < 2:
            raise InputError(f"must be at least 2, got {self.n_depths}", field="--n-depths")
        if not 0 < self.threshold < 1:
            raise InputError(f"must be in (0, 1), got {self.threshold}", field="threshold")


@dataclass(frozen=True)
class PSFMeasurement:
    """What one frame's PSF measured.

    Attributes
    ----------
    centre_px : (v, u) of the PSF centre (the lobes' midpoint) in frame pixels.
    angle_rad : lobe-axis angle in [0, pi), from +u toward +v.
    separation_px : lobe separation from the second moments (``2 sqrt(l_max - l_min)``; exact for two
        round lobes).
    background : background level of the intensity image (counts per pixel of that image).
    noise : background noise sigma (same unit).
    peak_snr : smoothed peak above the background, in smoothed-noise sigmas.
    extent_px : distance (px) from the centre to the farthest pixel of the thresholded lobes.
    channel_gains : (2, 2) the factors that balanced the mosaic's sub-lattices.
    """

    centre_px: tuple[float, float]
    angle_rad: float
    separation_px: float
    background: float
    noise: float
    peak_snr: float
    extent_px: float
    channel_gains: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 1.0), (1.0, 1.0))


# ------------------------------------------------------------------------------------ per frame
def border_background(img: np.ndarray, border_px: int) -> tuple[float, float]:
    """Background level and noise sigma of ``img`` from its border of ``border_px`` pixels: the median
    and 1.4826 x the median absolute deviation (robust to a PSF that reaches the border)."""
    b = max(1, min(int(border_px), min(img.shape) // 4))
    vals = np.concatenate([img[:b].ravel(), img[-b:].ravel(), img[b:-b, :b].ravel(), img[b:-b, -b:].ravel()])
    med = float(np.median(vals))
    return med, float(1.4826 * np.median(np.abs(vals - med)))


def _lobe_weights(img: np.ndarray, *, threshold: float, smooth_px: float) -> np.ndarray:
    """Thresholded weights ``max(S - threshold * max S, 0)`` of the smoothed, background-free image S."""
    from scipy.ndimage import gaussian_filter

    s = gaussian_filter(img, smooth_px) if smooth_px > 0 else img
    return np.clip(s - threshold * float(s.max()), 0.0, None)


def _smoothed_noise(noise: float, smooth_px: float) -> float:
    """Sigma of white noise of ``noise`` per pixel after a Gaussian of ``smooth_px`` (its kernel's norm)."""
    return noise / (2.0 * np.sqrt(np.pi) * smooth_px) if smooth_px > 0 else noise


def point_source_intensity(raw: np.ndarray, *,
                           settings: ImportSettings) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Background-free intensity image of a point-source frame, its polarizer mosaic balanced.

    Each 2x2 sub-lattice (one polarizer angle, whatever the layout) loses its own border background,
    then is scaled so that its energy near the PSF (the thresholded lobes, dilated) is the mean of the
    four: exact for one polarization state over the PSF (a point source through scalar optics).

    Parameters
    ----------
    raw : (H, W) array_like, ADC counts, H and W even.
    settings : :class:`ImportSettings` (border, smoothing, threshold).

    Returns
    -------
    img : (H, W) float64 intensity, background subtracted (counts).
    background, noise : the background level and noise sigma removed / measured (counts of ``img``).
    gains : (2, 2) sub-lattice gains applied, at (row % 2, col % 2).
    """
    r = np.asarray(raw, dtype=np.float64)
    gains = np.ones((2, 2))
    img = np.empty_like(r)
    bgs, noises = np.empty((2, 2)), np.empty((2, 2))
    for i in range(2):
        for j in range(2):
            bgs[i, j], noises[i, j] = border_background(r[i::2, j::2], max(1, settings.border_px // 2))
            img[i::2, j::2] = r[i::2, j::2] - bgs[i, j]
    # energy of each sub-lattice in the PSF's neighbourhood (the thresholded lobes, dilated)
    w = _lobe_weights(img, threshold=settings.threshold, smooth_px=max(settings.smooth_px, 1.0))
    if not np.any(w > 0):
        return img, float(bgs.mean()), float(noises.mean()), gains
    from scipy.ndimage import binary_dilation

    near = binary_dilation(w > 0, iterations=max(4, int(np.ceil(4 * settings.smooth_px))))
    sums = np.array([[img[i::2, j::2][near[i::2, j::2]].sum() for j in range(2)] for i in range(2)])
    if np.all(sums > 0):
        gains = sums.mean() / sums
        for i in range(2):
            for j in range(2):
                img[i::2, j::2] *= gains[i, j]
    return img, float((bgs * gains).mean()), float((noises * gains).mean()), gains


def measure_psf(img: np.ndarray, noise: float, *, settings: ImportSettings, name: str = "",
                window_px: int | None = None) -> tuple[tuple[float, float], float, float, float, float]:
    """Centre, lobe-axis angle, separation and peak SNR of the PSF in a background-free image.

    The lobes are the pixels above ``threshold`` of the smoothed peak inside a square of ``window_px``
    (default :data:`DEFAULT_KERNEL_PX`; it must hold both lobes) around the peak; their weights
    ``max(S - threshold * peak, 0)`` give the centroid (the lobes' midpoint) and the second moments (the
    axis orientation).

    Returns
    -------
    (v, u) centre in ``img`` pixels, angle (rad, [0, pi), from +u toward +v), separation (px), peak SNR,
    extent (px from the centre to the farthest thresholded pixel).

    Raises
    ------
    InputError
        No PSF: the smoothed peak is not ``min_snr`` noise sigmas above the background.
    """
    from scipy.ndimage import gaussian_filter

    s = gaussian_filter(img, settings.smooth_px) if settings.smooth_px > 0 else img
    pv, pu = np.unravel_index(int(np.argmax(s)), s.shape)
    peak = float(s[pv, pu])
    sig = _smoothed_noise(noise, settings.smooth_px)
    snr = peak / sig if sig > 0 else (np.inf if peak > 0 else 0.0)
    if not snr >= settings.min_snr:
        raise InputError(f"no point-source image: the brightest spot is {snr:.1f} noise sigmas above the "
                         f"background (at least {settings.min_snr:g} needed); is the pinhole in view?",
                         path=name or None)
    half = (window_px or DEFAULT_KERNEL_PX) // 2
    v0, v1 = max(0, pv - half), min(s.shape[0], pv + half + 1)
    u0, u1 = max(0, pu - half), min(s.shape[1], pu + half + 1)
    win = s[v0:v1, u0:u1]
    w = np.clip(win - settings.threshold * peak, 0.0, None)
    vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
    tot = w.sum()
    cv, cu = float((w * vv).sum() / tot), float((w * uu).sum() / tot)
    dv, du = vv - cv, uu - cu
    m_uu, m_vv, m_uv = (w * du * du).sum() / tot, (w * dv * dv).sum() / tot, (w * du * dv).sum() / tot
    angle = float(np.mod(0.5 * np.arctan2(2.0 * m_uv, m_uu - m_vv), np.pi))
    spread = np.hypot(0.5 * (m_uu - m_vv), m_uv)          # (l_max - l_min) / 2
    extent = float(np.sqrt((dv ** 2 + du ** 2)[w > 0].max()))
    return (cv, cu), angle, float(2.0 * np.sqrt(2.0 * spread)), float(snr), extent


def largest_kernel_px(shape: tuple[int, int], centre_px: tuple[float, float]) -> int:
    """Largest odd kernel size that :func:`cut_kernel` can cut from ``shape`` around ``centre_px``."""
    cv, cu = (int(np.rint(c)) for c in centre_px)
    half = min(cv, cu, shape[0] - 1 - cv, shape[1] - 1 - cu) - 1          # one pixel for the sub-pixel shift
    return max(2 * half + 1, 0)


def cut_kernel(img: np.ndarray, centre_px: tuple[float, float], kernel_px: int, *, name: str = "") -> np.ndarray:
    """``kernel_px`` square kernel of ``img`` with ``centre_px`` (v, u) on its centre pixel, summing to 1.

    A window one pixel wider on each side is cut around the nearest pixel, shifted by the sub-pixel
    remainder in the Fourier domain (exact for a band-limited image; the wrap-around falls on the
    margin) and cropped.

    Raises
    ------
    InputError
        The kernel does not fit in the frame around the centre; the kernel holds no energy.
    """
    cv, cu = centre_px
    iv, iu = int(np.rint(cv)), int(np.rint(cu))
    half = kernel_px // 2 + 1
    if iv - half < 0 or iu - half < 0 or iv + half >= img.shape[0] or iu + half >= img.shape[1]:
        raise InputError(f"a {kernel_px} px kernel around the PSF at (v, u) = ({cv:.1f}, {cu:.1f}) does not fit "
                         f"in the {img.shape[1]}x{img.shape[0]} frame (largest: "
                         f"{largest_kernel_px(img.shape, centre_px)} px); choose a smaller --kernel-px or "
                         "centre the pinhole", path=name or None)
    win = img[iv - half:iv + half + 1, iu - half:iu + half + 1]
    fv = np.fft.fftfreq(win.shape[0])[:, None]
    fu = np.fft.fftfreq(win.shape[1])[None, :]
    # move the centre (cv, cu) onto the window's centre: shift by -(cv - iv), -(cu - iu)
    phase = np.exp(2j * np.pi * (fv * (cv - iv) + fu * (cu - iu)))
    shifted = np.fft.ifft2(np.fft.fft2(win) * phase).real[1:-1, 1:-1]
    total = shifted.sum()
    if not total > 0:
        raise InputError("the kernel around the PSF holds no energy above the background", path=name or None)
    return shifted / total


def check_saturation(raw: np.ndarray, max_count: float | None, *, name: str = "") -> None:
    """InputError when a pixel of ``raw`` reaches ``max_count`` (the largest ADC code): a clipped PSF.

    ``max_count`` None: the largest value of an integer frame's type (255 for 8 bits)."""
    r = np.asarray(raw)
    top = np.iinfo(r.dtype).max if r.dtype.kind in "ui" else np.inf
    limit = min(float(max_count), top) if max_count is not None else top
    n = int(np.count_nonzero(r >= limit))
    if n:
        raise InputError(f"{n} pixel(s) at or above the maximum code {limit:g}: the PSF is clipped (shorten the "
                         "exposure), or the frame's bit depth is not the camera's sensor.bit_depth", path=name or None)


def measure_frame(raw: np.ndarray, *, settings: ImportSettings, window_px: int = DEFAULT_KERNEL_PX,
                  name: str = "") -> tuple[np.ndarray, PSFMeasurement]:
    """Intensity image and :class:`PSFMeasurement` of one point-source frame
    (:func:`point_source_intensity` then :func:`measure_psf` in a ``window_px`` square)."""
    img, bg, noise, gains = point_source_intensity(raw, settings=settings)
    centre, angle, sep, snr, extent = measure_psf(img, noise, settings=settings, name=name, window_px=window_px)
    meas = PSFMeasurement(centre_px=centre, angle_rad=angle, separation_px=sep,
                          background=bg, noise=noise, peak_snr=snr, extent_px=extent,
                          channel_gains=tuple(tuple(float(g) for g in row) for row in gains))
    return img, meas


def frame_kernel(img: np.ndarray, meas: PSFMeasurement, kernel_px: int, *,
                 name: str = "") -> np.ndarray:
    """The ``kernel_px`` kernel of a measured frame (:func:`measure_frame`), summing to 1; InputError
    when it would cut the lobes or does not fit in the frame."""
    if meas.extent_px + 2 > kernel_px // 2:
        raise InputError(f"the PSF's lobes reach {meas.extent_px:.0f} px from its centre: a {kernel_px} px kernel "
                         "would cut them (a larger frame, or a larger --kernel-px)", path=name or None)
    return cut_kernel(img, meas.centre_px, kernel_px, name=name)


def import_frame(raw: np.ndarray, *, settings: ImportSettings, kernel_px: int,
                 name: str = "") -> tuple[np.ndarray, PSFMeasurement]:
    """Kernel (kernel_px, kernel_px) summing to 1 and :class:`PSFMeasurement` of one point-source frame."""
    img, meas = measure_frame(raw, settings=settings, window_px=max(kernel_px, DEFAULT_KERNEL_PX), name=name)
    return frame_kernel(img, meas, kernel_px, name=name), meas


# ------------------------------------------------------------------------------------ over depth
def unwrap_axis_angles(angles_rad: np.ndarray) -> np.ndarray:
    """Unwrap angles known modulo pi (axis angles) into a continuous sequence starting in [0, pi)."""
    return np.unwrap(2.0 * np.asarray(angles_rad, dtype=float)) / 2.0


def check_rotation(depths_m: np.ndarray, angles_rad: np.ndarray, names: Sequence[str], *,
                   settings: ImportSettings) -> np.ndarray:
    """Unwrapped lobe-axis angles over increasing depth, checked to turn one way.

    Parameters
    ----------
    depths_m : (N,) increasing depths (m).
    angles_rad : (N,) axis angles in [0, pi) at those depths.
    names : (N,) the frames' files, for the error.

    Returns
    -------
    (N,) unwrapped angles (rad).

    Raises
    ------
    InputError
        A step between neighbours is larger than ``max_step_rad`` (too far apart to unwrap, or a
        mislabelled frame), or turns against the overall sense by more than ``tolerance_rad``; the
        message names the frames on either side of each offending step.
    """
    ang = unwrap_axis_angles(angles_rad)
    steps = np.diff(ang)
    sense = np.sign(steps.sum()) or 1.0
    big = np.abs(steps) > settings.max_step_rad
    back = sense * steps < -settings.tolerance_rad
    for bad, what in ((big, f"more than {np.degrees(settings.max_step_rad):.0f} deg apart"),
                      (back, "turning back")):
        if np.any(bad):
            pairs = [f"{names[i]} ({depths_m[i]:.4g} m, {np.degrees(np.mod(angles_rad[i], np.pi)):.1f} deg) -> "
                     f"{names[i + 1]} ({depths_m[i + 1]:.4g} m, {np.degrees(np.mod(angles_rad[i + 1], np.pi)):.1f} deg)"
                     for i in np.flatnonzero(bad)]
            raise InputError(f"the DH rotation is not monotonic over depth ({what}): {'; '.join(pairs)}; "
                             "check these frames' distances (a mislabelled file) and that each shows the "
                             "pinhole", field="rotation")
    return ang


def uniform_inverse_depths(z_min_m: float, z_max_m: float, n: int) -> np.ndarray:
    """(n,) depths (m) increasing from ``z_min_m`` to ``z_max_m`` (both exact), uniform in 1/z."""
    d = 1.0 / np.linspace(1.0 / z_min_m, 1.0 / z_max_m, n)
    d[0], d[-1] = z_min_m, z_max_m
    return d


def resample_stack(depths_m: np.ndarray, kernels: np.ndarray, n_depths: int) -> tuple[np.ndarray, np.ndarray]:
    """Kernels at ``n_depths`` depths uniform in 1/z over ``depths_m``'s span, linear in 1/z between the
    measured neighbours (:meth:`PSFStack.kernels_at`).

    Returns (depths (n_depths,) m, psf (n_depths, H, W) each summing to 1).
    """
    measured = PSFStack(depths_m=np.asarray(depths_m, dtype=float), psf=np.asarray(kernels), pixel_pitch_m=1.0,
                        wavelengths_m=np.zeros(1))
    grid = uniform_inverse_depths(float(depths_m[0]), float(depths_m[-1]), n_depths)
    return grid, measured.kernels_at(grid)


@dataclass(frozen=True)
class ImportResult:
    """The imported stack and what was measured.

    stack : the resampled :class:`PSFStack`.
    names : (N,) frames, sorted by depth; depths_m (N,) their depths (m).
    kernels : (N, k, k) the measured kernels at ``depths_m``, each summing to 1.
    measurements : (N,) :class:`PSFMeasurement`.
    angles_rad : (N,) unwrapped lobe-axis angles (rad) at ``depths_m``.
    kernel_px : the kernel size used.
    """

    stack: PSFStack
    names: tuple[str, ...]
    depths_m: np.ndarray
    kernels: np.ndarray
    measurements: tuple[PSFMeasurement, ...]
    angles_rad: np.ndarray
    kernel_px: int


def import_psf_stack(frames: Sequence[tuple[str, float, np.ndarray]], *, pixel_pitch_m: float,
                     wavelengths_m: np.ndarray, max_count: float | None = None,
                     settings: ImportSettings = ImportSettings()) -> ImportResult:
    """A :class:`PSFStack` from point-source frames at known distances.

    Parameters
    ----------
    frames : (name, depth_m, raw) per distance: the file (for errors), the pinhole's distance (m,
        along the optical axis from the entrance pupil) and the (H, W) raw frame in ADC counts.
    pixel_pitch_m : the sensor's pixel pitch (m), recorded in the stack.
    wavelengths_m : the source's spectral samples (m), recorded in the stack.
    max_count : the sensor's largest ADC code (``sensor.max_count``); a frame reaching it is clipped.
    settings : :class:`ImportSettings`.

    Returns
    -------
    ImportResult

    Raises
    ------
    InputError
        Fewer than two frames, duplicate or non-positive distances, a saturated frame, a frame without a
        PSF or too small for the kernel, a rotation that does not turn one way over depth.
    """
    settings.validate()
    if len(frames) < 2:
        raise InputError(f"needs frames at 2 or more distances, got {len(frames)}", field="frames")
    order = sorted(range(len(frames)), key=lambda i: float(frames[i][1]))
    names = tuple(str(frames[i][0]) for i in order)
    depths = np.array([float(frames[i][1]) for i in order])
    for n, z in zip(names, depths):
        if not (np.isfinite(z) and z > 0):
            raise InputError(f"distance must be positive, got {z} m", path=n, field="depth_m")
    dup = np.flatnonzero(np.diff(depths) < 1e-6)
    if dup.size:
        i = int(dup[0])
        raise InputError(f"{names[i]} and {names[i + 1]} have the same distance {depths[i]:.6g} m", field="depth_m")
    raws = [np.asarray(frames[i][2]) for i in order]
    for n, r in zip(names, raws):
        if r.ndim != 2:
            raise InputError(f"expected a 2-D single-channel frame, got shape {r.shape}", path=n)
        check_saturation(r, max_count, name=n)
    window = max(settings.kernel_px or DEFAULT_KERNEL_PX, DEFAULT_KERNEL_PX)
    measured = [measure_frame(r, settings=settings, window_px=window, name=n) for n, r in zip(names, raws)]
    kernel_px = settings.kernel_px
    if kernel_px is None:           # the default size, or the largest that fits every frame around its PSF
        kernel_px = max(3, min([DEFAULT_KERNEL_PX] + [largest_kernel_px(img.shape, m.centre_px) for img, m in measured]))
    kernels = [frame_kernel(img, m, kernel_px, name=n) for n, (img, m) in zip(names, measured)]
    meas = [m for _, m in measured]
    kern = np.stack(kernels)
    angles = check_rotation(depths, np.array([m.angle_rad for m in meas]), names, settings=settings)
    grid, psf = resample_stack(depths, kern, settings.n_depths)
    stack = PSFStack(depths_m=grid, psf=psf, pixel_pitch_m=float(pixel_pitch_m),
                     wavelengths_m=np.asarray(wavelengths_m, dtype=float))
    return ImportResult(stack=stack, names=names, depths_m=depths, kernels=kern, measurements=tuple(meas),
                        angles_rad=angles, kernel_px=int(kernel_px))
