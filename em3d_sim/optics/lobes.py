"""Measurements on a double-helix PSF image: the two main lobes, their axis angle, width and contrast.

Angles follow docs/design.md: the angle of the line through the two lobes, in [0, pi), measured in the
image plane from +u (columns, rightward) toward +v (rows, downward). Positions are (row, col) pixels
(or samples) of the array given.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Lobes:
    """The two main lobes of one DH PSF image.

    Attributes
    ----------
    peaks : (2, 2) ndarray, (row, col) of the two intensity maxima (samples); ``peaks[0]`` the higher.
    centroids : (2, 2) ndarray, (row, col) intensity centroids of the lobe cores (see ``threshold``).
    angle_rad : float in [0, pi), axis angle of the centroid line from +u toward +v.
    separation : float, distance between the centroids (samples).
    sigma : float, Gaussian-equivalent lobe width from its half-maximum area (samples).
    peak_values : (2,) ndarray, the two peak intensities.
    """

    peaks: np.ndarray
    centroids: np.ndarray
    angle_rad: float
    separation: float
    sigma: float
    peak_values: np.ndarray


def find_lobes(intensity: np.ndarray, *, min_separation: float = 3.0, min_radius: float = 0.0,
               threshold: float = 0.3) -> Lobes:
    """Locate the two main lobes of a DH PSF.

    Parameters
    ----------
    intensity : (H, W) ndarray, non-negative.
    min_separation : float, the second lobe is the maximum farther than this many samples from the
        first and farther than the first is from the array centre (the lobes sit on either side of
        the optical axis, which :mod:`em3d_sim.optics` puts at ``(H // 2, W // 2)``).
    min_radius : float, samples within this distance of the axis are not searched for peaks (the
        undiffracted light's in-focus spot sits on the axis, the DH lobes beside it).
    threshold : float, a lobe's centroid weighs ``max(I - threshold * peak, 0)`` within 0.35 of the
        peak separation from its peak: the lobe core, without the side rings and background. (The
        calibration residual of the em3d-prototype stack depends on it: 0.19, 0.14, 0.14, 0.18,
        0.26 deg RMS at 0.2, 0.3, 0.35, 0.5, 0.7; the DOE optimization uses the default too.)

    Returns
    -------
    Lobes
    """
    img = np.asarray(intensity, dtype=float)
    h, w = img.shape
    rr, cc = np.ogrid[0:h, 0:w]
    search = np.where(np.hypot(rr - h // 2, cc - w // 2) >= min_radius, img, -np.inf)
    p1 = np.array(np.unravel_index(np.argmax(search), img.shape), dtype=float)
    r1 = float(np.hypot(p1[0] - h // 2, p1[1] - w // 2))
    excl = max(min_separation, r1)
    d1 = np.hypot(rr - p1[0], cc - p1[1])
    masked = np.where(d1 > excl, search, -np.inf)
    p2 = np.array(np.unravel_index(np.argmax(masked), img.shape), dtype=float)
    sep_peaks = float(np.hypot(*(p2 - p1)))
    radius = max(1.5, 0.35 * sep_peaks)
    cents, areas, vals = [], [], []
    for p in (p1, p2):
        v = img[int(p[0]), int(p[1])]
        near = np.hypot(rr - p[0], cc - p[1]) <= radius
        wgt = np.where(near, np.clip(img - threshold * v, 0.0, None), 0.0)
        s = wgt.sum()
        cents.append([float((wgt * rr).sum() / s), float((wgt * cc).sum() / s)] if s > 0 else list(p))
        areas.append(float(np.count_nonzero(near & (img >= 0.5 * v))))
        vals.append(v)
    cents_a = np.asarray(cents)
    d = cents_a[1] - cents_a[0]
    angle = float(np.mod(np.arctan2(d[0], d[1]), np.pi))
    fwhm = 2.0 * np.sqrt(np.mean(areas) / np.pi)
    return Lobes(peaks=np.stack([p1, p2]), centroids=cents_a, angle_rad=angle,
                 separation=float(np.hypot(*d)), sigma=float(fwhm / (2 * np.sqrt(2 * np.log(2)))),
                 peak_values=np.asarray(vals))


def main_lobe_mask(shape: tuple[int, int], peaks: np.ndarray, radius: float) -> np.ndarray:
    """Boolean (H, W) mask of the discs of ``radius`` samples around each of ``peaks`` (row, col)."""
    rr, cc = np.ogrid[0:shape[0], 0:shape[1]]
    m = np.zeros(shape, dtype=bool)
    for p in np.atleast_2d(peaks):
        m |= np.hypot(rr - p[0], cc - p[1]) <= radius
    return m


def cutoff_radius(sigma: float, cutoff: float = 0.05) -> float:
    """Radius at which a Gaussian intensity ``exp(-d**2 / (2 sigma**2))`` falls to ``cutoff`` of its peak."""
    return float(sigma * np.sqrt(2.0 * np.log(1.0 / cutoff)))


@dataclass(frozen=True)
class LobeQuality:
    """Figures of merit of one normalized PSF (energy 1) given its main lobes.

    peak : mean of the two main-lobe peak intensities (fraction of the total energy per sample).
    contrast : mean main-lobe peak / highest intensity outside the main-lobe discs.
    main_energy : fraction of the energy inside the main-lobe discs.
    """

    peak: float
    contrast: float
    main_energy: float


def lobe_quality(intensity: np.ndarray, lobes: Lobes, radius: float) -> LobeQuality:
    """Peak, main/side-lobe contrast and main-lobe energy of ``intensity`` with main-lobe discs of ``radius``."""
    img = np.asarray(intensity, dtype=float) / float(np.sum(intensity))
    mask = main_lobe_mask(img.shape, lobes.peaks, radius)
    peak = float(np.mean([img[int(p[0]), int(p[1])] for p in lobes.peaks]))
    side = float(img[~mask].max()) if np.any(~mask) else 0.0
    return LobeQuality(peak=peak, contrast=peak / side if side > 0 else np.inf,
                       main_energy=float(img[mask].sum()))
