"""The polarization sensor: mosaic of partial polarizers, photo-electrons, noise, ADC.

Forward model per pixel (window coordinates, the mosaic's 2x2 pattern starting at window pixel (0, 0),
which the even window origin keeps in phase with the full sensor)::

    I      = polarizer_intensities(S, a_pixel, transmission=T, extinction_ratio=ER)   (em3d_core.stokes)
    e_mean = QE * exposure * I                                  mean photo-electrons
    e      = min(Poisson(e_mean), full_well) + Normal(0, read_noise)
    counts = clip(round(e / gain + dark_offset), 0, 2**bit_depth - 1),  gain = full_well / max_count

``exposure`` converts the Stokes images' radiance unit into photons reaching a pixel during the
exposure. ``"auto"`` sets it so that the ``percentile`` of the noiseless electrons reaches
``fill x full_well`` (a camera's auto exposure on the frame it reads); a number fixes it.
Randomness comes only from the ``numpy.random.Generator`` passed in.
"""
from __future__ import annotations

import numpy as np

from em3d_core.camera import Sensor
from em3d_core.stokes import polarizer_intensities


def mosaic_angle_map(sensor: Sensor, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) pass-axis angle (rad) of every pixel of a frame of ``shape`` (rows, cols)."""
    h, w = shape
    a = np.deg2rad(np.asarray(sensor.mosaic, dtype=float))
    return np.tile(a, (h // 2 + 1, w // 2 + 1))[:h, :w]


def mean_electrons(stokes: np.ndarray, sensor: Sensor, *, exposure: float) -> np.ndarray:
    """Noiseless photo-electrons (H, W) of each pixel behind its polarizer.

    Parameters
    ----------
    stokes : (3, H, W) ndarray, S0, S1, S2 at the sensor (radiance unit of the render), docs/design.md frame.
    sensor : Sensor (mosaic, polarizer_transmission, extinction_ratio, quantum_efficiency)
    exposure : float, photons per pixel per unit radiance.
    """
    s = np.asarray(stokes)
    h, w = s.shape[1:]
    out = np.empty((h, w), np.float64)
    for r in range(2):
        for c in range(2):
            a = np.deg2rad(float(sensor.mosaic[r][c]))
            out[r::2, c::2] = polarizer_intensities(s[:, r::2, c::2], [a], transmission=sensor.polarizer_transmission,
                                                    extinction_ratio=sensor.extinction_ratio)[0]
    out *= sensor.quantum_efficiency * float(exposure)
    return out


def auto_exposure(stokes: np.ndarray, sensor: Sensor, *, percentile: float = 99.5, fill: float = 0.7,
                  mask: np.ndarray | None = None) -> float:
    """Exposure (photons per unit radiance) putting the ``percentile`` of the noiseless electrons at
    ``fill x full_well``; pixels outside ``mask`` (if given) are ignored."""
    e1 = mean_electrons(stokes, sensor, exposure=1.0)
    vals = e1[mask] if mask is not None else e1.ravel()
    vals = vals[np.isfinite(vals)]
    ref = float(np.percentile(vals, percentile)) if vals.size else 0.0
    if not ref > 0:
        return 1.0
    return fill * sensor.full_well_e / ref


def expose(stokes: np.ndarray, sensor: Sensor, *, exposure: float, rng: np.random.Generator) -> np.ndarray:
    """Raw mosaic frame (H, W) of uint16 ADC counts from the Stokes images at the sensor.

    Parameters
    ----------
    stokes : (3, H, W) ndarray, S0, S1, S2 (radiance unit of the render), docs/design.md frame.
    sensor : Sensor
    exposure : float, photons per pixel per unit radiance (see :func:`auto_exposure`).
    rng : numpy.random.Generator, the only source of noise.

    Returns
    -------
    (H, W) ndarray of uint16, counts in [0, 2**bit_depth - 1].
    """
    e_mean = np.maximum(mean_electrons(stokes, sensor, exposure=exposure), 0.0)
    electrons = np.minimum(rng.poisson(e_mean).astype(np.float64), sensor.full_well_e)
    if sensor.read_noise_e > 0:
        electrons += rng.normal(0.0, sensor.read_noise_e, size=electrons.shape)
    counts = np.rint(electrons / sensor.gain_e_per_count + sensor.dark_offset_counts)
    return np.clip(counts, 0, sensor.max_count).astype(np.uint16)
