"""Stage 1, polarimetry (and the cue-independent part of stage 3): Stokes, DoLP, AoLP on the working
grid, the signal mask, the raw zenith, the DoLP continuity test and the watershed's edge map.

"paper" (as the authors' released script does it): the 2 x 2 superpixels, DoLP and AoLP from the four
channels as they are (no extinction correction), a ``median_size_px`` median filter of each (``medfilt2``:
zeros beyond the edges; the AoLP filtered as a number), then ``dolp_dark_offset`` subtracted from the
DoLP. "paper-text": bilinear demosaicking at full resolution (:func:`em3d_core.polarimetry.polarimetry`),
median filter of DoLP and AoLP. "improved": the 2 x 2 superpixels (each holds the four polarizer angles: no
interpolation), Gaussian smoothing of the Stokes components before DoLP/AoLP (less noise bias than
filtering the DoLP). The numerics live in :mod:`em3d_core.stokes`, :mod:`em3d_core.polarimetry` and
:mod:`em3d_core.continuity`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, signal

from em3d_core import stokes as st
from em3d_core.camera import Camera, Reconstruction
from em3d_core.continuity import Continuity, dolp_continuity
from em3d_core.mosaic import split_mosaic
from em3d_core.polarimetry import dark_level, polarimetry
from em3d_core.reconstruct.grid import dolp_vector, grid_rays, zenith_into
from em3d_core.reconstruct.segmentation import watershed_edges
from em3d_core.runtime import map_parallel

__all__ = ["PolarBranch", "polarization", "polarization_branch"]


def polarization(raw: np.ndarray, camera: Camera, method: str, cfg: Reconstruction
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
    """s0, dolp, aolp on the working grid, binning, and the saturation mask."""
    sensor = camera.sensor
    top = 255 if np.asarray(raw).dtype == np.uint8 else sensor.max_count
    if method == "paper":
        s, sat = _superpixel_stokes(raw, camera, top)
        dolp, aolp = st.dolp(s), st.aolp(s)
        m = cfg.polarimetry.median_size_px
        if m > 1:
            # (signal.medfilt2d: ndimage's values with zeros beyond the edge, in less time), side by side
            dolp, aolp = map_parallel(lambda a: signal.medfilt2d(a.astype(np.float32), m), [dolp, aolp])
        dolp = dolp.astype(np.float64) - cfg.paper.dolp_dark_offset
        return s[0].astype(np.float64), dolp, aolp.astype(np.float64), 2, sat
    if method == "paper-text":
        pol = polarimetry(raw, camera, method="bilinear")
        dolp, aolp = pol.dolp, pol.aolp
        if cfg.polarimetry.median_size_px > 1:
            dolp = ndimage.median_filter(dolp.astype(np.float32), cfg.polarimetry.median_size_px).astype(np.float64)
            aolp = ndimage.median_filter(aolp.astype(np.float32), cfg.polarimetry.median_size_px).astype(np.float64)
        sat = ndimage.maximum_filter(np.asarray(raw) >= top, size=3)
        return pol.s0, dolp, aolp, 1, sat
    s, sat = _superpixel_stokes(raw, camera, top)
    s = st.correct_extinction(s, transmission=sensor.polarizer_transmission, extinction_ratio=sensor.extinction_ratio)
    if cfg.polarimetry.stokes_sigma_px > 0:
        s = np.stack(map_parallel(lambda c: ndimage.gaussian_filter(c, cfg.polarimetry.stokes_sigma_px), list(s)))
    dolp = st.dolp(s).astype(np.float64)
    aolp = st.aolp(s).astype(np.float64)
    return s[0].astype(np.float64), dolp, aolp, 2, sat


def _superpixel_stokes(raw: np.ndarray, camera: Camera, top: float) -> tuple[np.ndarray, np.ndarray]:
    """Stokes (3, H/2, W/2) float32 of the 2 x 2 superpixels, dark level off, channels as they are (no
    extinction correction), and the superpixels holding a sample at ``top`` (saturated)."""
    planes = split_mosaic(raw, camera.sensor.mosaic, dtype=np.float32)
    sat = np.any(planes >= top, axis=0)
    dark = dark_level(raw, camera)
    if dark:
        planes -= np.float32(dark)
    return st.stokes_from_intensities(planes), sat


@dataclass
class PolarBranch:
    """What the cue-independent branch of stages 1 and 3 produces (:func:`polarization_branch`)."""

    s0: np.ndarray
    dolp: np.ndarray
    aolp: np.ndarray
    binning: int
    signal: np.ndarray
    x: np.ndarray | None                # coordinates and rays of the working grid (paper method only)
    y: np.ndarray | None
    rays: np.ndarray | None
    theta_raw: np.ndarray
    continuity: Continuity
    factor: int                         # the continuity test's downsampling of the working grid
    edges: np.ndarray | None
    pol_vec: tuple[np.ndarray, np.ndarray] | None
    polarimetry_s: float
    continuity_s: float


def polarization_branch(raw: np.ndarray, camera: Camera, method: str, cfg: Reconstruction, *,
                         edges: bool, pol_vec: bool) -> PolarBranch:
    """Stage 1 and the parts of stage 3 that need no depth cue: Stokes, DoLP, AoLP, signal mask, rays
    (paper method) and raw zenith; the DoLP continuity test (``dcd_downsample`` sensor pixels per
    block); with ``edges`` the watershed's edge map (:func:`edge_strength`; used only when the cue
    finds several depth levels, but built here, beside the cue, where a free core hides it; on the
    2 x 2 blocks the watershed floods where the grid exceeds ``WATERSHED_BLOCK_PX``); with
    ``pol_vec`` :func:`dolp_vector` of (DoLP, AoLP). Runs beside :func:`cue_branch`; times in s."""
    t0 = time.perf_counter()
    s0, dolp, aolp, b, sat = polarization(raw, camera, method, cfg)
    shape = dolp.shape
    level = float(np.percentile(s0[::4, ::4], 99.9))
    signal = (s0 > cfg.polarimetry.dark_fraction * level) & ~sat & np.isfinite(dolp)
    # the paper method's depth normals need the full-grid coordinates and rays; the improved method's
    # normals build their rays strip by strip
    x, y, rays = grid_rays(camera, shape, b) if method != "improved" else (None, None, None)
    theta_raw = np.empty(shape)
    zenith_into(theta_raw, dolp, cfg.surface_index.initial_ns)
    t1 = time.perf_counter()
    factor = max(1, int(round(cfg.segmentation.dcd_downsample / b)))
    cont = dolp_continuity(dolp, factor=factor, threshold=cfg.segmentation.gdolp_threshold,
                           dcd_threshold=cfg.segmentation.dcd_threshold_px, valid=signal)
    edge_map = watershed_edges(dolp, s0, signal) if edges else None
    vec = dolp_vector(dolp, aolp) if pol_vec else None
    return PolarBranch(s0, dolp, aolp, b, signal, x, y, rays, theta_raw, cont, factor, edge_map, vec,
                        polarimetry_s=t1 - t0, continuity_s=time.perf_counter() - t1)

