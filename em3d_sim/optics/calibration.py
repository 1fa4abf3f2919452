"""Rotation-to-depth calibration of the DH PSF (Methods): angle(z) = a - b / z.

Point-source images over the design range (the stack's kernels at its grid depths inside
``optics.depth_min_m .. depth_max_m``) are measured in two ways:

* lobe centroids on the PSF itself (:func:`em3d_sim.optics.lobes.find_lobes`);
* the core's power-cepstrum estimator (:func:`em3d_core.cepstrum.cepstrum_rotation`) on a seeded
  random texture convolved with the PSF -- the same estimator that the depth map applies to scenes,
  so calibration and reconstruction share its biases.

The calibration keeps the centroid table by default: it is the physical rotation (0.14 deg RMS
about a - b/z on em3d-prototype), and on the core's simulated test scenes (tilted plane, cylinder)
it gave a smaller depth bias (-0.3 / -2.0 mm) than the cepstrum table (-1.4 / -3.0 mm). The Methods'
choice -- the scene estimator's own table -- is ``estimator="cepstrum"``; both tables are always
measured (the cepstrum with the depth map's window, ring and smoothing from
``camera.reconstruction``). On em3d-prototype the cepstrum reads 152.5 deg where the centroids
read 156.0 deg, and deviates from a - b/z by up to 1.7 deg near 0 and 180 deg.
Angles are unwrapped (continuous), and ``a``, ``b`` are the least-squares fit of
``angle = a - b / z`` to them.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass

import numpy as np

from em3d_core.camera import Calibration, Camera
from em3d_sim.optics.lobes import find_lobes
from em3d_core.psf_import import unwrap_axis_angles
from em3d_core.psf_stack import PSFStack


@dataclass(frozen=True)
class RotationTable:
    """Measured rotation over depth.

    depths_m : (K,) depths (m), increasing.
    angles_rad : (K,) unwrapped lobe-axis angles (rad); ``angles_rad mod pi`` is the raw measurement.
    separation_px : (K,) lobe separation (pixels).
    """

    depths_m: np.ndarray
    angles_rad: np.ndarray
    separation_px: np.ndarray


def centroid_table(kernels: np.ndarray, depths_m: np.ndarray, *, min_radius_px: float = 0.0) -> RotationTable:
    """Rotation table from the lobe centroids of ``kernels`` (K, H, W) at ``depths_m`` (K,).

    ``min_radius_px``: pixels this close to the optical axis are not searched for lobes.
    """
    lobes = [find_lobes(k, min_radius=min_radius_px) for k in kernels]
    return RotationTable(depths_m=np.asarray(depths_m, dtype=float),
                         angles_rad=unwrap_axis_angles([lb.angle_rad for lb in lobes]),
                         separation_px=np.array([lb.separation for lb in lobes]))


def textured_patch_images(kernels: np.ndarray, *, size_px: int = 128, seed: int = 0) -> np.ndarray:
    """Images (K, size, size) of one seeded random texture convolved with each kernel.

    The texture is white noise (uniform in [0, 1), fixed ``seed``): flat-spectrum, the best case for
    the cepstrum and free of the texture's own structure. The convolution is circular (FFT) on a
    patch at least as large as the kernel support, so no border artefacts enter the estimate.
    """
    import scipy.fft as sfft

    k, h, w = kernels.shape
    n = max(size_px, h, w)
    tex = np.random.default_rng(seed).random((n, n))
    pad = np.zeros((k, n, n))
    pad[:, :h, :w] = kernels
    pad = np.roll(pad, (-(h // 2), -(w // 2)), axis=(1, 2))          # optical axis to (0, 0)
    img = sfft.irfft2(sfft.rfft2(tex)[None] * sfft.rfft2(pad, axes=(1, 2)), s=(n, n), axes=(1, 2))
    return img[:, :size_px, :size_px]


def cepstrum_available() -> bool:
    """Whether the core's cepstrum estimator (em3d_core.cepstrum) is installed."""
    return importlib.util.find_spec("em3d_core.cepstrum") is not None


def cepstrum_table(kernels: np.ndarray, depths_m: np.ndarray, *, sep_min_px: float, sep_max_px: float,
                   size_px: int = 128, n_textures: int = 16, seed: int = 0,
                   smooth_sigma_px: float = 1.0) -> RotationTable:
    """Rotation table from the core's cepstrum estimator on textured patches through ``kernels``.

    Each depth is measured on ``n_textures`` independent random textures (seeds ``seed ..``); the
    table holds the median of their axis angles (about their circular mean) and the median
    separation, which removes the texture-dependent scatter and the odd failed patch.
    """
    from em3d_core.cepstrum import cepstrum_rotation_batch

    k = len(kernels)
    imgs = np.concatenate([textured_patch_images(kernels, size_px=size_px, seed=seed + i)
                           for i in range(n_textures)])                     # (n_textures * K, s, s)
    peaks = cepstrum_rotation_batch(imgs, sep_min_px=sep_min_px, sep_max_px=sep_max_px,
                                    smooth_sigma_px=smooth_sigma_px)
    ang = np.asarray(peaks.angle_rad, dtype=float).reshape(n_textures, k)
    sep = np.asarray(peaks.separation_px, dtype=float).reshape(n_textures, k)
    # robust average of axis angles: the median of the deviations from the circular mean (a window
    # that locks onto a texture peak instead of the lobe pair must not pull the table)
    mean_ang = 0.5 * np.angle(np.nanmean(np.exp(2j * ang), axis=0))
    dev = np.angle(np.exp(2j * (ang - mean_ang))) / 2.0
    med_ang = np.mod(mean_ang + np.nanmedian(dev, axis=0), np.pi)
    return RotationTable(depths_m=np.asarray(depths_m, dtype=float), angles_rad=unwrap_axis_angles(med_ang),
                         separation_px=np.nanmedian(sep, axis=0))


def fit_rotation(depths_m: np.ndarray, angles_rad: np.ndarray) -> tuple[float, float, float]:
    """Least-squares ``angle = a - b / z``; returns (a_rad, b_rad_m, residual_rms_rad)."""
    z = np.asarray(depths_m, dtype=float)
    a_mat = np.stack([np.ones_like(z), -1.0 / z], axis=1)
    coef, *_ = np.linalg.lstsq(a_mat, np.asarray(angles_rad, dtype=float), rcond=None)
    res = angles_rad - a_mat @ coef
    return float(coef[0]), float(coef[1]), float(np.sqrt(np.mean(res ** 2)))


def calibration_kernels(camera: Camera, stack: PSFStack) -> tuple[np.ndarray, np.ndarray]:
    """The stack's grid depths inside the design range and their kernels: (depths (K,), psf (K, H, W))."""
    o = camera.optics
    d = np.asarray(stack.depths_m)
    sel = (d >= o.depth_min_m * (1 - 1e-9)) & (d <= o.depth_max_m * (1 + 1e-9))
    return d[sel], np.asarray(stack.psf)[sel]


def calibrate(camera: Camera, stack: PSFStack, *, estimator: str = "lobe_centroid",
              tables: dict[str, RotationTable] | None = None) -> Calibration:
    """DH calibration of ``camera`` from its PSF ``stack`` (Methods).

    Parameters
    ----------
    camera : the camera whose optics made ``stack`` (its design range selects the depths).
    stack : :class:`PSFStack` from :func:`em3d_sim.optics.build_psf_stack`.
    estimator : ``"lobe_centroid"`` (default), ``"cepstrum"`` (the depth map's estimator, as in the
        Methods) or ``"auto"`` (the cepstrum when the core provides it). The cepstrum table is
        measured whenever the core provides the estimator, whichever is kept.
    tables : optional dict filled with the measured :class:`RotationTable` of every estimator run
        (keys ``"lobe_centroid"`` and, when run, ``"cepstrum"``).

    Returns
    -------
    Calibration with the chosen estimator's unwrapped table, the fit ``a - b / z``, its residual and
    the lobe separation (median of the centroid measurement, pixels).
    """
    if estimator not in ("auto", "cepstrum", "lobe_centroid"):
        raise ValueError(f"estimator must be 'auto', 'cepstrum' or 'lobe_centroid', got {estimator!r}")
    depths, kernels = calibration_kernels(camera, stack)
    o = camera.optics
    # skip the axis: the undiffracted light focuses there near z_f; 2x the Airy first-zero radius
    airy_px = 1.22 * o.design_wavelength_m * o.image_distance_m / o.aperture_diameter_m / stack.pixel_pitch_m
    cent = centroid_table(kernels, depths, min_radius_px=2.0 * airy_px)
    out = {"lobe_centroid": cent}
    if estimator == "cepstrum" or cepstrum_available():
        # the depth map's own window, ring and smoothing (camera.reconstruction.cue)
        rec = camera.reconstruction.cue
        sep = float(np.median(cent.separation_px))
        cep = cepstrum_table(kernels, depths, sep_min_px=rec.ring_min_factor * sep,
                             sep_max_px=rec.ring_max_factor * sep,
                             size_px=int(rec.window_px),
                             smooth_sigma_px=float(rec.cepstrum_smooth_px))
        # the cepstrum's angle is that of the lobe vector, the same axis as the centroid line: put
        # the unwrapped table on the centroid table's branch so the two are comparable
        out["cepstrum"] = RotationTable(depths, cep.angles_rad + np.pi * np.round(
            (cent.angles_rad[0] - cep.angles_rad[0]) / np.pi), cep.separation_px)
    if tables is not None:
        tables.update(out)
    fits = {name: fit_rotation(depths, t.angles_rad) for name, t in out.items()}
    use = estimator if estimator != "auto" else ("cepstrum" if "cepstrum" in out else "lobe_centroid")
    ang = out[use].angles_rad
    a, b, rms = fits[use]
    return Calibration(a_rad=a, b_rad_m=b, depths_m=tuple(float(x) for x in depths),
                       angles_rad=tuple(float(x) for x in ang),
                       lobe_separation_px=float(np.median(cent.separation_px)),
                       residual_rms_rad=rms, estimator=use)
