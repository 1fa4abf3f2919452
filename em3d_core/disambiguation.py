"""Normals of the completed depth and the resolution of the polarization azimuth ambiguity.

Paper, Supplementary Section 5 (Fig. S12g, Eq. S21): the completed absolute depth gives reference
angles ``theta_diff``, ``phi_diff``; of the two azimuths a diffuse AoLP allows (``phi0``,
``phi0 + pi``) each pixel keeps the one nearer ``phi_diff``.

Improvements (method "improved"):

* the specular family (``phi0 +- pi/2``) is considered too: per segment, the family whose axis
  agrees with the depth is chosen (:func:`choose_family`);
* the choice is regularized where the coarse depth is unreliable: instead of each pixel's own
  ``phi_diff``, the reference is the in-plane normal vector ``sin(theta_diff) (cos phi_diff,
  sin phi_diff)`` smoothed over the segment (:func:`reference_vector`), so that near-frontal pixels
  (tiny, noisy reference) follow their neighbourhood.

Angles follow docs/design.md and :mod:`em3d_core.sfp` (perspective: about each pixel's ray).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from em3d_core.sfp import angles_from_normals, azimuth_candidates

__all__ = ["depth_normals", "resolve_azimuth", "reference_vector", "choose_family", "wrap_angle",
           "reference_angles"]


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle wrapped into [-pi, pi)."""
    return np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi


def depth_normals(z: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Unit normals (toward the camera) of a depth map seen by a perspective camera.

    Parameters
    ----------
    z : (H, W) depth (m), NaN where none.
    x, y : (H, W) normalized image coordinates (X/Z, Y/Z) of the pixel centres.

    Returns
    -------
    (H, W, 3) float64, camera frame, ``n_z < 0``; NaN where ``z`` or a neighbour is NaN.
    """
    P = np.stack([z * x, z * y, z], axis=-1)
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(dv, du)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / norm


def resolve_azimuth(aolp: np.ndarray, phi_ref: np.ndarray, *, family: str = "diffuse") -> np.ndarray:
    """Eq. S21: of the two azimuths of ``family``, the one nearer ``phi_ref`` (per pixel), in [-pi, pi)."""
    cand = azimuth_candidates(aolp, family=family)
    d0 = np.abs(wrap_angle(cand[0] - phi_ref))
    d1 = np.abs(wrap_angle(cand[1] - phi_ref))
    return np.where(d1 < d0, cand[1], cand[0])


def reference_vector(theta_ref: np.ndarray, phi_ref: np.ndarray, region: np.ndarray, *,
                     sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """In-plane normal direction of the depth, ``sin(theta) (cos phi, sin phi)``, smoothed in ``region``.

    Returns
    -------
    gx, gy : (H, W) components (normalized convolution inside ``region``; 0 outside).
    """
    ok = region & np.isfinite(theta_ref) & np.isfinite(phi_ref)
    s = np.where(ok, np.sin(theta_ref), 0.0)
    gx = s * np.cos(np.where(ok, phi_ref, 0.0))
    gy = s * np.sin(np.where(ok, phi_ref, 0.0))
    if sigma_px > 0:
        c = ndimage.gaussian_filter(ok.astype(float), sigma_px)
        c = np.maximum(c, 1e-6)
        gx = ndimage.gaussian_filter(gx, sigma_px) / c
        gy = ndimage.gaussian_filter(gy, sigma_px) / c
    return np.where(region, gx, 0.0), np.where(region, gy, 0.0)


def choose_family(aolp: np.ndarray, phi_ref: np.ndarray, weights: np.ndarray) -> tuple[str, float]:
    """Polarization family whose axis agrees with the reference azimuths.

    The diffuse axis is ``phi0``, the specular one ``phi0 + pi/2``; with ``d = phi0 - phi_ref``,
    ``score = sum w cos(2 d) / sum w`` is +1 for a perfect diffuse match and -1 for a perfect
    specular one.

    Returns
    -------
    family : "diffuse" or "specular"
    score : float in [-1, 1] (0 when there is no weight).
    """
    w = np.where(np.isfinite(phi_ref) & np.isfinite(aolp), np.nan_to_num(weights), 0.0)
    tot = float(w.sum())
    if tot <= 0:
        return "diffuse", 0.0
    score = float(np.sum(w * np.cos(2 * (np.nan_to_num(aolp) - np.nan_to_num(phi_ref)))) / tot)
    return ("diffuse" if score >= 0 else "specular"), score


def reference_angles(normals: np.ndarray, view_dirs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """theta_diff, phi_diff of depth normals (about each pixel's ray); NaN where the normal is NaN."""
    bad = ~np.all(np.isfinite(normals), axis=-1)
    n = np.where(bad[..., None], np.array([0.0, 0.0, -1.0]), normals)
    theta, phi = angles_from_normals(n, view_dirs=view_dirs)
    return np.where(bad, np.nan, theta), np.where(bad, np.nan, phi)

