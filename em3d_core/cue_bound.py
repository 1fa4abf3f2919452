"""Cramer-Rao bounds on the depth of one window of the DH depth cue.

Two bounds, both for a fronto-parallel textured window of n x n samples of the sliding-sum intensity
at depth z, through the camera's PSF stack (:mod:`em3d_core.dh_spectra` for the image model), with
the sensor's noise (shot noise at the window's mean level, read noise, quantization: ``sigma2`` per
raw pixel):

* **Known texture.** The texture t is known; the image's mean ``b * h_z * t`` changes with z and the
  noise limits how well that is seen. For a Gaussian texture ensemble of spectrum S, the expected
  Fisher information (Parseval) is

      I_known(z) = sum_k S(k) |dH_z(k)/dz|^2 / sigma2

  over the full frequency plane but DC (the sliding sum's box cancels: it filters signal and noise
  alike).
  A single snapshot cannot reach it: it needs the sharp texture.
* **Blind** (texture unknown, the target). The texture is a Gaussian field of known spectrum S (the
  window's, estimated), so the window is Gaussian with spectrum ``lambda_z = S |H_z B|^2 + sigma2
  |B|^2``, and the Whittle approximation of its Fisher information is

      I_blind(z) = sum_k (d log lambda_z(k) / dz)^2

  over one half of the frequency plane (each conjugate pair once), DC and the lowest rings left out
  like the estimator does. With ``lambda_z`` the *expected periodogram of the window* (the PSF's
  autocorrelation times the window's: the leakage included, :mod:`em3d_core.dh_spectra`) this is
  what a window of n x n samples holds for an estimator of its periodogram, and the target of
  :mod:`em3d_core.dh_likelihood`. With the field's own spectrum instead (the window taken as one
  period of a periodic field) it is larger: an optimistic limit, reported beside it. The two
  differ by ~2x in sigma for 96 px windows, because the DH's spectral fringes (period ~3 bins)
  are blurred by the window's own transform.

Both give ``sigma_z = 1 / sqrt(I)`` in metres. Derivatives in z follow the stack's interpolation,
linear in 1/z between its depths.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from em3d_core.dh_spectra import WindowSpectra, window_spectra
from em3d_core.psf_stack import PSFStack

__all__ = ["TextureModel", "DepthBounds", "texture_spectrum", "depth_bounds", "raw_noise_var"]


@dataclass(frozen=True)
class TextureModel:
    """A Gaussian texture: white noise low-passed by a Gaussian of ``feature_px / 2`` pixels (sigma;
    1 px: white), with standard deviation ``contrast`` x ``mean_counts`` per raw pixel."""

    feature_px: float
    contrast: float
    mean_counts: float


def texture_spectrum(tex: TextureModel, kv: np.ndarray, ku: np.ndarray) -> np.ndarray:
    """Power spectrum S(k) (counts^2 per unit bandwidth) of :class:`TextureModel` at (kv, ku) cycles/px,
    normalized so that its mean over the frequency square is the texture's variance."""
    var = (tex.contrast * tex.mean_counts) ** 2
    if tex.feature_px <= 1:
        return np.full(np.shape(kv), var)
    s2 = (tex.feature_px / 2) ** 2
    f = np.linspace(-0.5, 0.5, 400, endpoint=False)         # one period of the frequency axis
    mean = np.mean(np.exp(-4 * np.pi ** 2 * s2 * f ** 2)) ** 2
    return var * np.exp(-4 * np.pi ** 2 * s2 * (np.asarray(kv) ** 2 + np.asarray(ku) ** 2)) / mean


def raw_noise_var(mean_counts: np.ndarray | float, gain_e_per_count: float, read_noise_e: float) -> np.ndarray:
    """Noise variance (counts^2) of one raw pixel at ``mean_counts``: shot + read + quantization (1/12)."""
    g = float(gain_e_per_count)
    return np.maximum(np.asarray(mean_counts, dtype=float), 0.0) / g + (read_noise_e / g) ** 2 + 1.0 / 12.0


@dataclass(frozen=True)
class DepthBounds:
    """Cramer-Rao bounds (m) on one window's depth, each (Z,) over the depths asked for.

    blind_m : texture unknown, Gaussian of known spectrum, the window's leakage included (the
        Whittle information of the window's expected periodogram): the target of a blind estimator.
    blind_periodic_m : the same without leakage (the window taken as one period of a periodic
        field): an optimistic limit that no estimator of a finite window reaches on the DH's fine
        spectral fringes (period ~3 frequency bins of a 96 px window).
    known_m : texture known (the information of the image's mean).
    """

    blind_m: np.ndarray
    blind_periodic_m: np.ndarray
    known_m: np.ndarray


def _blind_information(sp: WindowSpectra, s: np.ndarray, sig: np.ndarray, noise_var: float) -> np.ndarray:
    g, dg = sp.transfer(s)
    lam = sig * g + float(noise_var) * sp.g_noise.astype(float)[None, :]
    return np.sum((sig * dg / lam) ** 2, axis=1) / sp.dof_factor


def depth_bounds(stack: PSFStack, z_m: np.ndarray, window_px: int, spectrum: TextureModel,
                 noise_var: float) -> DepthBounds:
    """The Cramer-Rao bounds (m) on the depth of a window of ``window_px`` at depths ``z_m`` (m); NaN
    outside the stack's depths.

    ``spectrum``: the texture (:class:`TextureModel`). ``noise_var``: one raw pixel's noise variance
    (counts^2), e.g. :func:`raw_noise_var`. The blind bound with leakage uses the untapered window
    (the estimator's model, :func:`em3d_core.dh_spectra.window_spectra` with ``taper_alpha=0``).
    """
    z = np.atleast_1d(np.asarray(z_m, dtype=float))
    out = []
    for alpha in (0.0, -1.0):
        sp = window_spectra(stack, window_px, taper_alpha=alpha)
        s = sp.position_of(z)
        sig = texture_spectrum(spectrum, sp.kv, sp.ku)[None, :]
        out.append(z * z * sp.inv_step / np.sqrt(_blind_information(sp, s, sig, noise_var)))
    # the known texture: every bin but DC (its information sits at the lowest frequencies for a coarse
    # texture, which the blind estimator's bins leave out); |dH/ds|^2 = G_00 + G_11 - 2 G_01 (the stack's
    # linear interpolation), the box's |B|^2 = G_n divided out
    sp = window_spectra(stack, window_px, taper_alpha=-1.0, min_radius_bins=0.5)
    s = sp.position_of(z)
    sig = texture_spectrum(spectrum, sp.kv, sp.ku)[None, :]
    k0 = np.minimum(np.floor(s).astype(int), sp.n_depths - 2)
    dh2 = (sp.g_self[k0] + sp.g_self[k0 + 1] - 2 * sp.g_cross[k0]).astype(float) / sp.g_noise.astype(float)[None, :]
    i_known = 2.0 * np.sum(sig * np.maximum(dh2, 0.0), axis=1) / float(noise_var)
    known = z * z * sp.inv_step / np.sqrt(i_known)
    outside = (z < np.min(stack.depths_m)) | (z > np.max(stack.depths_m))     # no kernel there: no bound
    out = [np.where(outside, np.nan, b) for b in out]
    return DepthBounds(blind_m=out[0], blind_periodic_m=out[1], known_m=np.where(outside, np.nan, known))
