"""Synthetic inputs for the reconstruction tests: an analytic two-lobe DH PSF with a synthetic
calibration, textured images through it, and analytic Stokes fields mosaicked by the sensor model.

Everything here is independent of the code under test: the PSF is two Gaussians at a known angle,
the calibration a known ``a - b / z`` law, the polarization Eq. 2 (A's ``dolp_diffuse``) with the
docs/design.md conventions (AoLP = azimuth mod pi for diffuse reflection).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.fft as sfft
from scipy import ndimage

from em3d_core.camera import Calibration, Camera, angle_from_depth
from em3d_core.mosaic import merge_mosaic
from em3d_core.sfp import dolp_diffuse
from em3d_core.stokes import polarizer_intensities

SEP_PX = 33.0
A_RAD, B_RAD_M = 4.0, 1.9          # angle(z) = a - b / z: 0.2 rad at 0.5 m, 2.94 rad at 1.8 m


def synthetic_calibration(sep_px: float = SEP_PX) -> Calibration:
    depths = np.geomspace(0.5, 1.8, 24)
    return Calibration(a_rad=A_RAD, b_rad_m=B_RAD_M, depths_m=tuple(depths),
                       angles_rad=tuple(A_RAD - B_RAD_M / depths), lobe_separation_px=sep_px,
                       estimator="synthetic")


def synthetic_camera(shape: tuple[int, int], **recon) -> Camera:
    """The default (prototype) camera reading a centred window of ``shape`` (rows, cols), synthetic
    calibration (independent of the shipped preset's calibration, which the optics may change)."""
    cam = Camera()
    h, w = shape
    x0 = (cam.sensor.width_px - w) // 2 // 2 * 2
    y0 = (cam.sensor.height_px - h) // 2 // 2 * 2
    cam = cam.with_roi((x0, y0, w, h))
    rec = cam.reconstruction.updated(**recon)
    return dataclasses.replace(cam, calibration=synthetic_calibration(), reconstruction=rec)


def two_lobe_psf(angle_rad: float, *, sep_px: float = SEP_PX, sigma_px: float = 2.0, size: int = 61) -> np.ndarray:
    v, u = np.mgrid[:size, :size] - size // 2
    du, dv = 0.5 * sep_px * np.cos(angle_rad), 0.5 * sep_px * np.sin(angle_rad)
    p = (np.exp(-((u - du) ** 2 + (v - dv) ** 2) / (2 * sigma_px ** 2))
         + np.exp(-((u + du) ** 2 + (v + dv) ** 2) / (2 * sigma_px ** 2)))
    return p / p.sum()


def texture(rng: np.random.Generator, shape: tuple[int, int], *, contrast: float = 0.3,
            sigma_px: float = 1.0) -> np.ndarray:
    """Albedo-like texture: 1 + contrast * (smoothed noise with unit std)."""
    t = ndimage.gaussian_filter(rng.standard_normal(shape), sigma_px)
    return 1.0 + contrast * t / t.std()


def blur_by_depth(img: np.ndarray, z: np.ndarray, *, n_layers: int = 24) -> np.ndarray:
    """Convolve ``img`` with the two-lobe PSF of the local depth (layers uniform in 1/z, blended)."""
    inv = 1.0 / z
    lo, hi = inv.min(), inv.max()
    if hi - lo < 1e-9:
        return _fftconv(img, two_lobe_psf(float(angle_from_depth(z.flat[0], synthetic_calibration()))))
    levels = np.linspace(lo, hi, n_layers)
    out = np.zeros_like(img)
    wsum = np.zeros_like(img)
    step = levels[1] - levels[0]
    for lv in levels:
        w = np.clip(1 - np.abs(inv - lv) / step, 0, 1)
        if not w.any():
            continue
        k = two_lobe_psf(float(angle_from_depth(1.0 / lv, synthetic_calibration())))
        out += _fftconv(img * w, k)
        wsum += _fftconv(w, k)
    return out / np.maximum(wsum, 1e-12)


def _fftconv(img: np.ndarray, k: np.ndarray) -> np.ndarray:
    h, w = img.shape
    kh, kw = k.shape
    pad = np.zeros((h + kh, w + kw))
    pad[:h, :w] = img
    kp = np.zeros_like(pad)
    kp[:kh, :kw] = k
    kp = np.roll(kp, (-(kh // 2), -(kw // 2)), axis=(0, 1))
    return sfft.irfft2(sfft.rfft2(pad) * sfft.rfft2(kp), s=pad.shape)[:h, :w]


def raw_from_stokes(stokes: np.ndarray, camera: Camera, *, peak_counts: float = 3000.0,
                    rng: np.random.Generator | None = None) -> np.ndarray:
    """Mosaicked uint16 frame of a full-resolution Stokes field (3, H, W) with shot + read noise."""
    s = camera.sensor
    inten = polarizer_intensities(stokes, transmission=s.polarizer_transmission,
                                  extinction_ratio=s.extinction_ratio)
    # each pixel keeps its own channel: merge the channel planes of the mosaic positions
    h, w = stokes.shape[1:]
    from em3d_core.mosaic import channel_offsets
    planes = np.empty((4, h // 2, w // 2))
    for c, (dy, dx) in enumerate(channel_offsets(s.mosaic)):
        planes[c] = inten[c, dy::2, dx::2]
    raw = merge_mosaic(planes, s.mosaic)
    raw = raw / raw.max() * peak_counts
    if rng is not None:
        gain = s.gain_e_per_count
        e = rng.poisson(np.clip(raw * gain, 0, None)) + rng.normal(0, s.read_noise_e, raw.shape)
        raw = e / gain
    return np.clip(np.rint(raw), 0, s.max_count).astype(np.uint16)


def diffuse_stokes(s0: np.ndarray, normals: np.ndarray, n_s: float, view_dirs: np.ndarray | None = None) -> np.ndarray:
    """Stokes (3, H, W) of diffuse polarization: DoLP = Eq. 2 of the zenith, AoLP = azimuth mod pi."""
    from em3d_core.sfp import angles_from_normals
    theta, phi = angles_from_normals(normals, view_dirs=view_dirs)
    p = dolp_diffuse(np.clip(theta, 0, np.pi / 2 - 1e-6), n_s)
    return np.stack([s0, s0 * p * np.cos(2 * phi), s0 * p * np.sin(2 * phi)])


def ray_grid(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalized coordinates x, y and unit rays (H, W, 3) of every frame pixel."""
    x, y = camera.pixel_rays()
    d = np.stack([x, y, np.ones_like(x)], axis=-1)
    return x, y, d / np.linalg.norm(d, axis=-1, keepdims=True)


def sphere_scene(camera: Camera, *, radius_m: float, centre_m: tuple[float, float, float],
                 wall_z_m: float | None, n_s: float = 1.5, rng: np.random.Generator,
                 contrast: float = 0.3, peak_counts: float = 3000.0) -> dict:
    """Raw frame and truth of a diffuse-polarizing textured sphere (optionally before a wall)."""
    x, y, d = ray_grid(camera)
    c = np.asarray(centre_m, float)
    b = d @ c
    disc = b ** 2 - (c @ c - radius_m ** 2)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0)), np.nan)
    P = d * t[..., None]
    z = P[..., 2]
    n = (P - c) / radius_m
    if wall_z_m is not None:
        zw = np.full(z.shape, wall_z_m)
        nw = np.broadcast_to(np.array([0.0, 0.0, -1.0]), n.shape)
        n = np.where(hit[..., None], n, nw)
        z = np.where(hit, z, zw)
    obj = hit.astype(np.int32) - (0 if wall_z_m is not None else 1) * (~hit)
    s0 = texture(rng, z.shape, contrast=contrast) * np.clip(-np.sum(n * d, axis=-1), 0.05, 1)
    stokes = diffuse_stokes(s0, np.nan_to_num(n), n_s, view_dirs=d)
    valid = np.isfinite(z)
    if not valid.all():
        stokes = np.where(valid, stokes, 0.0)
        z = np.where(valid, z, wall_z_m or 1.0)
    blurred = np.stack([blur_by_depth(s, z) for s in stokes])
    raw = raw_from_stokes(blurred, camera, peak_counts=peak_counts, rng=rng)
    return {"raw": raw, "z": np.where(valid, z, np.nan), "normals": n, "mask": hit, "object": obj}


def plane_scene(camera: Camera, *, z0_m: float, tilt_rad: float, n_s: float = 1.5,
                rng: np.random.Generator, contrast: float = 0.3, peak_counts: float = 3000.0) -> dict:
    """Raw frame and truth of a textured diffuse-polarizing plane through (0, 0, z0) tilted about y."""
    x, y, d = ray_grid(camera)
    nrm = np.array([np.sin(tilt_rad), 0.0, -np.cos(tilt_rad)])
    # plane: nrm . (P - (0, 0, z0)) = 0, P = z (x, y, 1)
    z = (nrm[2] * z0_m) / (nrm[0] * x + nrm[1] * y + nrm[2])
    n = np.broadcast_to(nrm, d.shape)
    s0 = texture(rng, z.shape, contrast=contrast)
    stokes = diffuse_stokes(s0, n, n_s, view_dirs=d)
    blurred = np.stack([blur_by_depth(s, z) for s in stokes])
    raw = raw_from_stokes(blurred, camera, peak_counts=peak_counts, rng=rng)
    return {"raw": raw, "z": z, "normals": np.array(n), "mask": np.ones(z.shape, bool)}


def tilted_plane_normal(tilt_rad: float, azimuth_rad: float) -> np.ndarray:
    """Unit normal (toward the camera) of a plane tilted by ``tilt_rad`` from fronto-parallel, its
    orthographic azimuth ``azimuth_rad`` (from +x toward +y)."""
    return np.array([np.sin(tilt_rad) * np.cos(azimuth_rad), np.sin(tilt_rad) * np.sin(azimuth_rad),
                     -np.cos(tilt_rad)])


def plane_depth(normal: np.ndarray, z0_m: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Depth (m) along the rays (x, y, 1) of the plane through (0, 0, z0) with ``normal``."""
    return normal[2] * z0_m / (normal[0] * x + normal[1] * y + normal[2])


def cue_windows(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Centres (rows, cols; frame pixels) of the depth cue's windows on ``camera``'s frame, as the cue
    places them: windows of ``window_px`` every ``stride_px`` on the (H - 1, W - 1) sliding 2 x 2 sum
    (:func:`em3d_core.depth_cue.window_starts`), the sum's sample (i, j) at frame pixel (i + 0.5, j + 0.5)."""
    from em3d_core.depth_cue import window_starts
    cfg = camera.reconstruction.cue
    win, stride = cfg.window_px, cfg.stride_px
    return tuple(window_starts(n - 1, win, stride) + (win - 1) / 2 + 0.5 for n in camera.frame_shape)


def synthetic_cue(camera: Camera, depth_m: np.ndarray, *, raw_depth_m: np.ndarray | None = None,
                  confidence: np.ndarray | float = 1.0, texture_snr: np.ndarray | float = 10.0):
    """A :class:`em3d_core.depth_cue.DepthCue` on ``camera``'s window grid (:func:`cue_windows`) with
    the given depths (NaN = void), raw depths (default: ``depth_m``), confidences and texture SNRs."""
    from em3d_core.depth_cue import DepthCue
    cv, cu = cue_windows(camera)
    depth_m = np.asarray(depth_m, dtype=np.float64)
    assert depth_m.shape == (cv.size, cu.size), (depth_m.shape, (cv.size, cu.size))
    full = np.ones(depth_m.shape)
    cfg = camera.reconstruction.cue
    return DepthCue(depth_m=depth_m, raw_depth_m=depth_m.copy() if raw_depth_m is None else np.asarray(raw_depth_m, float),
                    confidence=confidence * full, texture_snr=texture_snr * full, angle_rad=0 * full,
                    separation_px=SEP_PX * full, centres_v=cv, centres_u=cu, window_px=cfg.window_px,
                    stride_px=cfg.stride_px, threshold=cfg.confidence_threshold)
