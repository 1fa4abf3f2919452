"""Depth- and wavelength-dependent PSF kernels of the hybrid lens, sampled on the sensor's pixels.

Pupil function at wavelength lambda for a point at depth z (Supplementary Section 2):

    P(x, y) = A(x, y) * exp(i [psi(x, y) * lambda_d / lambda + zeta(z, lambda) * rho**2])

``A`` the clear aperture, ``psi`` the DOE phase at the design wavelength (a diffractive element's
phase delay scales as 1/lambda), ``zeta`` the defocus of Eq. S3. The sensor field is its Fraunhofer
transform (:mod:`em3d_sim.optics.propagation`), evaluated with a separable matrix DFT directly at
``pixel_pitch / oversample`` around the optical axis, squared, box-summed over each pixel,
weighted over the LED spectrum. The undiffracted share ``1 - eta`` of the light (eta the diffraction
efficiency) forms the DOE-free defocused image of the same lens and is mixed in.

The refractive lens is taken as ideal and achromatic over the 60 nm LED band (its dispersion is
not modelled); the pupil is on-axis and the PSF shift-invariant across the field.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from em3d_sim.optics.propagation import (PupilGrid, defocus_zeta, dft_matrix, pixel_integrate,
                                         sensor_coords)


@dataclass(frozen=True)
class PSFSettings:
    """Numerical sampling of the PSF computation (not physics; part of the cache key).

    kernel_px : kernel side (pixels), odd so the optical axis pixel ``kernel_px // 2`` is central.
    oversample : sub-samples per pixel side for the pixel-area integration.
    pupil_samples : pupil grid samples across the DOE diameter (resolves the outer zones: the
        outermost ring of the [2, 12, 0.8] design is 6.7 % of the radius = 8.6 samples at 256).
    clear_pupil_samples : pupil samples for the smooth DOE-free (undiffracted) PSF.
    margin_steps : the stack's 1/z grid extends this many steps beyond each end of the design range.
    design_pad_factor : FFT grid of the DOE optimization = this x pupil_samples (3: target Gaussians
        of ~3 samples sigma; 2 leaves a +-0.5 deg wiggle in the rotation).
    design_margin_steps : the DOE's design depths (``optics.optimize_depths`` over the design range)
        extend this many of their steps beyond each end, so the range's ends are not the
        optimization's edge (calibration residual on em3d-prototype: 0.21, 0.14, 0.18, 0.24 deg RMS
        for 0, 1, 2, 4).
    """

    kernel_px: int = 129
    oversample: int = 2
    pupil_samples: int = 256
    clear_pupil_samples: int = 128
    margin_steps: int = 2
    design_pad_factor: int = 3
    design_margin_steps: int = 1


def stack_depths(z_min_m: float, z_max_m: float, n_depths: int, *, margin_steps: int = 0) -> np.ndarray:
    """(n_depths,) depths (m), increasing, uniform in 1/z, with z_min and z_max on the grid.

    ``margin_steps`` grid steps extend the range beyond each end (so that every depth of
    [z_min, z_max] interpolates between computed kernels and the design range's ends are exact
    grid points); the design range holds ``n_depths - 2 * margin_steps`` of them.
    """
    inner = n_depths - 2 * margin_steps
    if inner < 2:
        raise ValueError(f"n_depths={n_depths} leaves fewer than 2 depths inside the range")
    a, b = 1.0 / z_min_m, 1.0 / z_max_m
    step = (a - b) / (inner - 1)
    inv = a - (np.arange(n_depths) - margin_steps) * step
    return 1.0 / inv


def monochromatic_psfs(pupil: np.ndarray, grid: PupilGrid, depths_m: np.ndarray, *, wavelength_m: float,
                       focus_distance_m: float, image_distance_m: float, pixel_pitch_m: float,
                       kernel_px: int, oversample: int) -> np.ndarray:
    """Pixel-integrated intensity (K, H, W) of ``pupil`` at each depth, as a share of the pupil energy.

    Parameters
    ----------
    pupil : (n, n) complex ndarray, depth-independent pupil transmission (aperture x DOE) at this
        wavelength, on ``grid``.
    depths_m : (K,) object depths (m).
    wavelength_m, focus_distance_m, image_distance_m, pixel_pitch_m : metres.
    kernel_px, oversample : output pixels per side and sub-samples per pixel.

    Returns
    -------
    I : (K, kernel_px, kernel_px) float64. ``I.sum()`` per kernel is the share of the light that
    falls inside the window (Parseval; tends to 1 for a large window).

    Notes
    -----
    The defocus ``exp(i zeta rho**2)`` is separable in x and y, so it is folded into the two DFT
    matrices: ``U_k = (E q_k) P (E q_k)^T``; the first product of all depths is one GEMM.
    complex64 throughout the products (relative error ~1e-6 of the peak), float64 intensities.
    """
    x = grid.coords_m
    u = sensor_coords(kernel_px, pixel_pitch_m=pixel_pitch_m, oversample=oversample)
    e = dft_matrix(x, u, wavelength_m=wavelength_m, image_distance_m=image_distance_m)      # (m, n)
    zeta = defocus_zeta(depths_m, focus_distance_m=focus_distance_m, wavelength_m=wavelength_m,
                        pupil_radius_m=grid.diameter_m / 2)
    xr2 = (x / (grid.diameter_m / 2)) ** 2
    q = np.exp(1j * zeta[:, None] * xr2[None, :]).astype(np.complex64)                      # (K, n)
    eq = e[None, :, :] * q[:, None, :]                                                     # (K, m, n)
    k, m, n = eq.shape
    p = np.ascontiguousarray(pupil, dtype=np.complex64)
    # A_k = (E q_k) @ P for all k in one GEMM: (K*m, n) @ (n, n)
    a = (eq.reshape(k * m, n) @ p).reshape(k, m, n)
    field = np.empty((m, m), dtype=np.complex64)
    inten = np.empty((k, kernel_px, kernel_px))
    for j in range(k):                # one BLAS GEMM per depth (numpy's stacked matmul is ~10x slower)
        np.matmul(a[j], eq[j].T, out=field)                                                # U_k (m, m)
        inten[j] = pixel_integrate(field.real.astype(np.float64) ** 2 + field.imag.astype(np.float64) ** 2,
                                   oversample)
    delta = pixel_pitch_m / oversample
    energy = float(np.sum(np.abs(p) ** 2)) * (wavelength_m * image_distance_m / grid.dx_m) ** 2
    return inten * (delta ** 2 / energy)


def polychromatic_psfs(psi: np.ndarray, grid: PupilGrid, depths_m: np.ndarray, *, wavelengths_m: np.ndarray,
                       weights: np.ndarray, design_wavelength_m: float, focus_distance_m: float,
                       image_distance_m: float, pixel_pitch_m: float, diffraction_efficiency: float = 1.0,
                       settings: PSFSettings = PSFSettings(), progress: bool = False) -> tuple[np.ndarray, dict]:
    """Energy-normalized polychromatic kernels (K, H, W) of the DOE phase ``psi`` at ``depths_m``.

    Parameters
    ----------
    psi : (n, n) DOE phase (rad) at the design wavelength on ``grid``.
    depths_m : (K,) depths (m).
    wavelengths_m, weights : (M,) spectral samples (m) and their weights (sum 1).
    diffraction_efficiency : eta; the share ``1 - eta`` forms the DOE-free defocused image.
    settings : :class:`PSFSettings` (kernel size, oversampling, clear-pupil sampling).

    Returns
    -------
    psf : (K, H, W) float64, each kernel summing to 1, optical axis at (H // 2, W // 2).
    info : dict with ``captured`` (K,) the share of the light inside the window before
        normalization.
    """
    from em3d_core.progress import progress_bar

    aperture = grid.aperture().astype(np.float32)
    cgrid = PupilGrid(settings.clear_pupil_samples, grid.diameter_m)
    caperture = cgrid.aperture().astype(np.complex64)
    eta = float(diffraction_efficiency)
    kw = dict(focus_distance_m=focus_distance_m, image_distance_m=image_distance_m,
              pixel_pitch_m=pixel_pitch_m, kernel_px=settings.kernel_px, oversample=settings.oversample)
    total = np.zeros((len(depths_m), settings.kernel_px, settings.kernel_px))
    for lam, wgt in progress_bar(list(zip(np.asarray(wavelengths_m), np.asarray(weights))), desc="PSF wavelengths",
                                 progress=progress, leave=False):
        pupil = aperture * np.exp(1j * (psi * (design_wavelength_m / lam))).astype(np.complex64)
        mono = monochromatic_psfs(pupil, grid, depths_m, wavelength_m=lam, **kw)
        if eta < 1.0:
            clear = monochromatic_psfs(caperture, cgrid, depths_m, wavelength_m=lam, **kw)
            mono = eta * mono + (1.0 - eta) * clear
        total += wgt * mono
    captured = total.sum(axis=(1, 2))
    return total / captured[:, None, None], {"captured": captured}
