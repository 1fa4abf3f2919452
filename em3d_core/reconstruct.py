"""The multi-stage fusion (paper, Fig. 2 and Supplementary Section 5, Fig. S12): one raw frame and its
camera file in, absolute depth, normals and per-object surface index out.

Stages (names as in :attr:`ReconstructionResult.timings_s`):

1. ``polarimetry``  -- Stokes, DoLP, AoLP. "paper": bilinear demosaicking at full resolution
   (:func:`em3d_core.polarimetry.polarimetry`), median filter of DoLP and AoLP. "improved": the 2x2
   superpixels (each holds the four polarizer angles: no interpolation), Gaussian smoothing of the
   Stokes components before DoLP/AoLP (less noise bias than filtering the DoLP).
2. ``depth_cue``    -- cepstrum of overlapping windows of the sliding 2x2 S0 sum, depth through the
   calibration, voids below the confidence / texture thresholds (:mod:`em3d_core.depth_cue`).
3. ``continuity``   -- GDOLP and DCD (:mod:`em3d_core.continuity`), segmentation
   (:mod:`em3d_core.segmentation`) or the user's mask. "paper": cut along the DoLP discontinuities
   when DCD >= 50. "improved": depth levels of the raw cue (clusters of continuous depth; where the
   DoLP says continuous only steps of 3x ``depth_jump_rel``) seed a watershed on DoLP/log-S0 edges.
   Segments without any cue window are merged into their neighbour.
4. ``completion``   -- void filling and Gaussian smoothing inside each segment
   (:mod:`em3d_core.completion`); "improved" first drops isolated outliers and uses only windows
   lying wholly inside the segment.
5. ``disambiguation`` -- normals of the completed depth (perspective), azimuth choice: "paper" per
   pixel (Eq. S21). "improved": first against the smoothed in-plane reference of the depth, relaxed
   into a spatially consistent field weighted by the DoLP's reliability
   (:mod:`em3d_core.disambiguation`, 4x coarser grid); then, on every segment with at least
   ``min_joint_windows`` cue windows, replaced by the joint solve of
   :mod:`em3d_core.polarization_depth` (``joint_azimuth``): log depth and a relaxed azimuth sign
   solved together from the polarization (the sign-free linear constraint of Smith et al., ECCV 2016
   / TPAMI 2019, with the DoLP's zenith) and the raw cue windows as prior, with the
   occluding-contour condition; the family (diffuse / specular) is the one whose hard-signed normals
   integrate, specular only when decisively better; each pixel then keeps the candidate nearer the
   reliability-smoothed signed field. The per-pixel Eq. S21 against the gradient of the completed
   depth cannot work where the cue's noise is of the order of the object's relief (a 15 mm sphere:
   ~5 mm per window); used over the whole segment the polarization fixes the shape up to one sign.
6. ``surface_index`` -- n_s per segment. "paper": Eq. S22 with the authors' 0.1/0.01/0.001 steps.
   "improved": the relief test -- the polarization normals are integrated for trial indices and
   compared with the raw cue depths (values, not their noisy local slopes); without the joint solve,
   four azimuth hypotheses (as chosen, flipped, specular +-90 deg) are tried and replace the step-5
   choice only when clearly better. The comparison is at the cue's scale
   (:func:`em3d_core.surface_index.fit_relief_index`: squared-Hann window averages of the relief
   weighted by the texture energy ~S0^2,
   noise-debiased DoLP, the PSF-blurred limb band left out, outlier windows dropped) and gives the
   index's uncertainty ``n_s_sigma``. An index the misfit does not pin (on the search bounds, too
   many outlier windows, apex and limb windows inconsistent, or, with ``ns_max_sigma`` > 0, a sigma
   above it, or with ``ns_min_chi2`` > 0 a chi-square rise below it 0.05 away) is reported
   undetermined (the assumed 1.5, ``n_s_resolved`` false, material unknown) and 1.5 is used for shading.
7. ``integration``  -- "paper": Frankot-Chellappa of the orthographic slopes per segment, then Eq. S23;
   "improved": weighted least squares of the perspective log-depth gradients with the completed depth
   as a weak prior (``prior_weight``: it sets the level, the normals the shape; grazing normals
   down-weighted), on a coarser solve grid (at most ~40k unknowns, sparse LU), upsampled bilinearly.
8. ``material``     -- material per segment from n_s (:mod:`em3d_core.material_id`).

Output grid ("working grid"): full resolution for "paper", the superpixel grid (H/2 x W/2) for
"improved"; :attr:`ReconstructionResult.binning` says which. Pixel (i, j) of the working grid is
centred at frame pixel ``(b i + (b - 1)/2, b j + (b - 1)/2)`` with ``b`` the binning.

Speed (``python -m benchmark.speed_reconstruct``). Per-pixel full-grid arithmetic runs in row strips
(:data:`STRIP_ROWS`: temporaries stay in cache and in the allocator's heap; first touches of fresh
pages are expensive in the project's VMs, see :mod:`em3d_core.runtime`); sines and cosines of
float32 data (AoLP, DoLP) in float32; independent work (depth-cue window batches, the segments of
the joint solve and of the relief fit, the joint solve's two families, separate filters, strips) on
up to :func:`em3d_core.runtime.max_threads` threads, with the results of the serial loop. The depth
cue (stage 2, which reads only the raw frame) runs beside the polarimetry and the cue-independent
part of stage 3 (DoLP continuity test, watershed edge map): the times of stages 1-3 in
:attr:`ReconstructionResult.timings_s` then overlap (their sum exceeds the elapsed time; ``total``
is the elapsed time). Each segment's joint solve and its relief fit run as one chain (largest segment
first) beside the other segments' chains and the depth-referenced choice of step 5; the stage time
of the disambiguation ends with the slowest azimuth solve, the rest of the chains counts as the
surface index.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy import ndimage

from em3d_core import stokes as st
from em3d_core.camera import Camera, Reconstruction
from em3d_core.completion import (complete_depth, median_inplace, reject_far_from_median, reject_outliers,
                                  rescue_agreeing)
from em3d_core.continuity import (Continuity, block_count, block_mean, block_mean_over, block_share,
                                  dolp_continuity)
from em3d_core.depth_cue import DepthCue, diffraction_depth, s0_sliding_sum
from em3d_core.disambiguation import (choose_family, depth_normals, reference_angles, reference_vector,
                                      resolve_azimuth, wrap_angle)
from em3d_core.errors import InputError
from em3d_core.integration import frankot_chellappa, log_depth_gradients, poisson_integrate, slope_gradients
from em3d_core.material_id import identify_material, load_materials
from em3d_core.mosaic import split_mosaic
from em3d_core.polarimetry import check_raw, dark_level, polarimetry
from em3d_core.runtime import SharedWork
from em3d_core.segmentation import (depth_clusters, segment, segments_from_mask, upsample_nearest,
                                    watershed_segments)
from em3d_core.sfp import zenith_from_dolp_diffuse
from em3d_core.surface_index import fit_surface_index, index_sensitivity

__all__ = ["SegmentResult", "ReconstructionResult", "reconstruct", "save_result", "check_frame", "STAGES"]

STAGES = ("polarimetry", "depth_cue", "continuity", "completion", "disambiguation", "surface_index",
          "integration", "material")


@dataclass(frozen=True)
class SegmentResult:
    """One reconstructed object: its label in ``labels``, n_s, material guess and size."""

    label: int
    n_s: float
    material: str
    pixels: int
    family: str = "diffuse"
    family_score: float = 0.0
    raw_depth_windows: int = 0
    mean_depth_m: float = float("nan")
    n_s_resolved: bool = True
    n_s_sigma: float = float("nan")      # improved: 1-sigma uncertainty of n_s from the relief fit

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class ReconstructionResult:
    """Everything :func:`reconstruct` produces.

    Attributes
    ----------
    depth : (h, w) float64, metres, NaN where none (working grid).
    confidence : (h, w) cepstrum confidence of the nearest depth-cue window.
    normals : (h, w, 3) unit normals toward the camera (NaN where none).
    labels : (h, w) int32 segments (0 = none).
    segments : per-segment results.
    dcd : int, discontinuity of DoLP (paper's DCD) and ``continuous`` its verdict.
    coverage : share of depth-cue windows with a raw depth (over windows with signal).
    timings_s : seconds per stage (:data:`STAGES`; stages 1-3 overlap, see the module docstring) and
        ``total`` (elapsed).
    maps : intermediate maps for figures (DoLP, AoLP, raw zenith/azimuth, raw depth, GDOLP, completed
        depth, corrected zenith/azimuth).
    method, binning, settings : what produced it.
    cue : the raw :class:`~em3d_core.depth_cue.DepthCue`; camera : the camera used.
    """

    depth: np.ndarray
    confidence: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    segments: list[SegmentResult]
    dcd: int
    continuous: bool
    coverage: float
    timings_s: dict[str, float]
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    method: str = "improved"
    binning: int = 2
    settings: dict[str, Any] = field(default_factory=dict)
    cue: DepthCue | None = None
    camera: Camera | None = None

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (``result.json``)."""
        return {
            "method": self.method,
            "grid": {"shape": list(self.depth.shape), "binning": self.binning},
            "segments": [s.to_dict() for s in self.segments],
            "dcd": self.dcd,
            "continuous": self.continuous,
            "raw_depth_coverage": self.coverage,
            "depth_coverage": float(np.mean(np.isfinite(self.depth))),
            "timings_s": self.timings_s,
            "settings": self.settings,
        }


# ------------------------------------------------------------------------------------------ checks
def check_frame(raw: np.ndarray, camera: Camera, *, path: str | None = None) -> None:
    """Reject frames that cannot be reconstructed, with one clear message (:class:`InputError`).

    Shape / bit depth / finiteness (:func:`em3d_core.polarimetry.check_raw`), a camera without
    calibration, a black frame (99.9th percentile within 1 % of the range above the dark level) and
    a saturated one (more than half the pixels at the top code).
    """
    check_raw(raw, camera, path=path)
    if camera.calibration is None:
        raise InputError("the camera file has no [calibration] table (run `em3d psf` or use a calibrated "
                         "camera file)", field="calibration")
    r = np.asarray(raw)
    top = 255 if r.dtype == np.uint8 else camera.sensor.max_count
    dark = dark_level(r, camera)
    sample = r[::4, ::4]
    if np.percentile(sample, 99.9) - dark < 0.01 * (top - dark):
        raise InputError("the frame is black (no signal above the dark level): check exposure and "
                         "illumination", path=path)
    if np.mean(sample >= top) > 0.5:
        raise InputError(f"the frame is saturated (more than half the pixels at {top}): reduce the exposure",
                         path=path)


# ------------------------------------------------------------------------------------------ helpers
def _grid_rays(camera: Camera, shape: tuple[int, int], binning: int, *, rows: slice | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalized coordinates x, y (h, w) of the working-grid pixel centres and unit rays (h, w, 3).

    The rays are a (h, w, 3) view of a (3, h, w) array: each component is contiguous (the per-pixel
    arithmetic on them runs on whole planes). Same values as ``stack([x, y, 1]) / norm``.
    ``rows``: only those rows of the grid (the same values as the full grid's rows).
    """
    cu, cv = camera.principal_point_px
    f = camera.focal_px
    off = (binning - 1) / 2
    u = (binning * np.arange(shape[1]) + off - cu) / f
    v = (binning * np.arange(shape[0]) + off - cv) / f
    x, y = np.meshgrid(u, v if rows is None else v[rows])
    planes = np.empty((3,) + x.shape)
    nrm = np.sqrt(x * x + y * y + 1.0)          # np.linalg.norm's sum order: same bits
    np.divide(x, nrm, out=planes[0])
    np.divide(y, nrm, out=planes[1])
    np.divide(1.0, nrm, out=planes[2])
    return x, y, np.moveaxis(planes, 0, -1)


def _seg_means(seg: np.ndarray, d: int, make) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """Share of each ``d`` x ``d`` block in ``seg`` (0 elsewhere) and the means over the block's ``seg``
    pixels of the maps ``make(box)`` returns (NaN where none), computed only on the blocks that meet
    ``seg`` (one count pass for all maps): a segment's coarse maps without full-frame passes.

    ``make(box)`` builds the (cropped) maps from a pair of slices of the working grid; the box is
    aligned to the ``d`` blocks, so every computed block holds the same pixels as on the full grid.
    """
    h, w = seg.shape
    hs, ws = h // d, w // d
    rows = np.flatnonzero(seg.any(axis=1)[:hs * d])
    cols = np.flatnonzero(seg.any(axis=0)[:ws * d])
    share = np.zeros((hs, ws))
    if rows.size == 0 or cols.size == 0:
        return share, tuple(np.full((hs, ws), np.nan) for _ in make((slice(0, 0), slice(0, 0))))
    r0, r1 = rows[0] // d, rows[-1] // d + 1
    c0, c1 = cols[0] // d, cols[-1] // d + 1
    box = (slice(r0 * d, r1 * d), slice(c0 * d, c1 * d))
    sb = seg[box]
    cnt = block_count(sb, d)
    share[r0:r1, c0:c1] = cnt / (d * d)
    means = []
    for m in make(box):
        out = np.full((hs, ws), np.nan)
        out[r0:r1, c0:c1] = block_mean_over(m, sb, cnt, d)
        means.append(out)
    return share, tuple(means)


def _normals_about_rays(theta: np.ndarray, phi: np.ndarray, rays: np.ndarray | Callable[[slice], np.ndarray], *,
                        strip_rows: int = 64) -> np.ndarray:
    """``sfp.normals_from_angles(theta, phi, view_dirs=rays)``, NaN angles taken as 0.

    Component by component on contiguous planes, in strips of ``strip_rows`` rows (the temporaries
    stay in cache and never need fresh pages; only the (h, w, 3) output is full size), the sines
    and cosines in float32 (:func:`_cos_sin32`): the same normals to ~1e-7. ``rays``: (h, w, 3)
    unit rays, or a function of a row slice giving those rows' rays (built strip by strip: no
    full-grid ray array).
    """
    out = np.empty(np.shape(theta) + (3,))

    def strip(r0: int) -> None:
        sl = slice(r0, min(r0 + strip_rows, out.shape[0]))
        _normals_strip(np.nan_to_num(theta[sl]), np.nan_to_num(phi[sl]), rays(sl) if callable(rays) else rays[sl],
                       out[sl])

    _map_parallel(strip, list(range(0, out.shape[0], strip_rows)))      # disjoint rows
    return out


def _normals_strip(theta: np.ndarray, phi: np.ndarray, rays: np.ndarray, out: np.ndarray) -> None:
    """:func:`_normals_about_rays` of one strip, into ``out`` (same arithmetic as sfp.ray_frame)."""
    r = [rays[..., i] for i in range(3)]
    nrm = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])          # np.linalg.norm's sum order
    dx, dy, dz = r[0] / nrm, r[1] / nrm, r[2] / nrm
    if np.any(dz <= -1 + 1e-12):
        raise ValueError("view directions must point forward (d_z > -1)")
    q = 1 / (1 + dz)
    ct, st = _cos_sin32(theta)
    cp, sp = _cos_sin32(phi)
    a, b = st * cp, st * sp
    a, b, ct = a.astype(np.float64), b.astype(np.float64), ct.astype(np.float64)
    # a (1 - dx dx q) + b (-dx dy q) + ct (-dx) etc., written with exact negations (same bits)
    xyq = dx * dy
    xyq *= q
    bxy = b * xyq
    axy = a * xyq
    t = dx * dx
    t *= q
    np.subtract(1, t, out=t)
    t *= a
    t -= bxy
    t -= ct * dx
    out[..., 0] = t
    t = dy * dy
    t *= q
    np.subtract(1, t, out=t)
    t *= b
    np.subtract(t, axy, out=t)
    t -= ct * dy
    out[..., 1] = t
    np.multiply(a, dx, out=t)
    np.negative(t, out=t)
    t -= b * dy
    t -= ct * dz
    out[..., 2] = t


def _cos_sin32(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of an angle map, evaluated in float32 (float32 arrays).

    numpy's float32 sin/cos are vectorized, ~15x faster than float64 on a full frame; their error
    (~1e-7) is that of the float32 AoLP/DoLP they are applied to.
    """
    a32 = np.asarray(a, dtype=np.float32)
    return np.cos(a32), np.sin(a32)


def _dolp_vector(dolp: np.ndarray, aolp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(dolp cos 2 aolp, dolp sin 2 aolp)`` (float32): the normalized linear Stokes vector, whose
    block means give a coarse grid's DoLP-weighted AoLP."""
    c, s = _cos_sin32(2 * np.asarray(aolp, dtype=np.float32))
    d = np.asarray(dolp, dtype=np.float32)
    c *= d
    s *= d
    return c, s


def _polarization(raw: np.ndarray, camera: Camera, method: str, cfg: Reconstruction
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, np.ndarray]:
    """s0, dolp, aolp on the working grid, binning, and the saturation mask."""
    sensor = camera.sensor
    top = 255 if np.asarray(raw).dtype == np.uint8 else sensor.max_count
    if method == "paper":
        pol = polarimetry(raw, camera, method="bilinear")
        dolp, aolp = pol.dolp, pol.aolp
        if cfg.median_size_px > 1:
            dolp = ndimage.median_filter(dolp.astype(np.float32), cfg.median_size_px).astype(np.float64)
            aolp = ndimage.median_filter(aolp.astype(np.float32), cfg.median_size_px).astype(np.float64)
        sat = ndimage.maximum_filter(np.asarray(raw) >= top, size=3)
        return pol.s0, dolp, aolp, 1, sat
    planes = split_mosaic(raw, sensor.mosaic, dtype=np.float32)
    sat = np.any(planes >= top, axis=0)
    dark = dark_level(raw, camera)
    if dark:
        planes -= np.float32(dark)
    s = st.correct_extinction(st.stokes_from_intensities(planes), transmission=sensor.polarizer_transmission,
                              extinction_ratio=sensor.extinction_ratio)
    if cfg.stokes_sigma_px > 0:
        s = np.stack(_map_parallel(lambda c: ndimage.gaussian_filter(c, cfg.stokes_sigma_px), list(s)))
    dolp = st.dolp(s).astype(np.float64)
    aolp = st.aolp(s).astype(np.float64)
    return s[0].astype(np.float64), dolp, aolp, 2, sat


@dataclass
class _PolarBranch:
    """What the cue-independent branch of stages 1 and 3 produces (:func:`_polarization_branch`)."""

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


def _polarization_branch(raw: np.ndarray, camera: Camera, method: str, cfg: Reconstruction, *,
                         edges: bool, pol_vec: bool) -> _PolarBranch:
    """Stage 1 and the parts of stage 3 that need no depth cue: Stokes, DoLP, AoLP, signal mask, rays
    (paper method) and raw zenith; the DoLP continuity test (``dcd_downsample`` sensor pixels per
    block); with ``edges`` the watershed's edge map (:func:`_edge_strength`; used only when the cue
    finds several depth levels, but built here, beside the cue, where a free core hides it; on the
    2 x 2 blocks the watershed floods where the grid exceeds ``WATERSHED_BLOCK_PX``); with
    ``pol_vec`` :func:`_dolp_vector` of (DoLP, AoLP). Runs beside :func:`_cue_branch`; times in s."""
    t0 = time.perf_counter()
    s0, dolp, aolp, b, sat = _polarization(raw, camera, method, cfg)
    shape = dolp.shape
    level = float(np.percentile(s0[::4, ::4], 99.9))
    signal = (s0 > cfg.dark_fraction * level) & ~sat & np.isfinite(dolp)
    # the paper method's depth normals need the full-grid coordinates and rays; the improved method's
    # normals build their rays strip by strip
    x, y, rays = _grid_rays(camera, shape, b) if method == "paper" else (None, None, None)
    theta_raw = np.empty(shape)
    _zenith_into(theta_raw, dolp, cfg.initial_ns)
    t1 = time.perf_counter()
    factor = max(1, int(round(cfg.dcd_downsample / b)))
    cont = dolp_continuity(dolp, factor=factor, threshold=cfg.gdolp_threshold,
                           dcd_threshold=cfg.dcd_threshold_px, valid=signal)
    edge_map = _watershed_edges(dolp, s0, signal) if edges else None
    vec = _dolp_vector(dolp, aolp) if pol_vec else None
    return _PolarBranch(s0, dolp, aolp, b, signal, x, y, rays, theta_raw, cont, factor, edge_map, vec,
                        polarimetry_s=t1 - t0, continuity_s=time.perf_counter() - t1)


def _cue_branch(raw: np.ndarray, camera: Camera, *, pooled: bool, share=None
                ) -> tuple[DepthCue, DepthCue | None, float]:
    """Stage 2: the raw depth cue and, with ``pooled``, the pooled-spectra cue; and its time (s).
    Reads only the raw frame and the camera (runs beside :func:`_polarization_branch`, which takes
    window batches handed to ``share`` once it is done: :func:`em3d_core.depth_cue.diffraction_depth`)."""
    t0 = time.perf_counter()
    s0_sum = s0_sliding_sum(raw, dark=dark_level(raw, camera))
    eight_bit = raw.dtype == np.uint8 and camera.sensor.bit_depth > 8
    cue = diffraction_depth(s0_sum, camera, counts_8bit=eight_bit, share=share)
    # improved: a second cue from pooled spectra (fewer voids, less noise) sets each segment's level
    cue_level = diffraction_depth(s0_sum, camera, counts_8bit=eight_bit, pool=True, share=share) if pooled else None
    return cue, cue_level, time.perf_counter() - t0


def _cell_coords(cue: DepthCue, shape: tuple[int, int], binning: int) -> tuple[np.ndarray, np.ndarray]:
    """Fractional depth-cue cell coordinates (rows, cols) of every working-grid pixel centre."""
    off = (binning - 1) / 2
    pv = binning * np.arange(shape[0]) + off
    pu = binning * np.arange(shape[1]) + off
    rv = (pv - cue.centres_v[0]) / cue.stride_px if cue.centres_v.size else np.zeros(shape[0])
    ru = (pu - cue.centres_u[0]) / cue.stride_px if cue.centres_u.size else np.zeros(shape[1])
    return rv, ru


def _to_grid(cells: np.ndarray, rv: np.ndarray, ru: np.ndarray, *, order: int = 1) -> np.ndarray:
    """Interpolate a cell map (gv, gu) at fractional coordinates (bilinear, edge values beyond)."""
    V, U = np.meshgrid(rv, ru, indexing="ij")
    return ndimage.map_coordinates(np.asarray(cells, dtype=np.float64), [V, U], order=order, mode="nearest")


def _lerp_axis(a: np.ndarray, c: np.ndarray, axis: int) -> np.ndarray:
    """Linear interpolation of ``a`` along ``axis`` at fractional indices ``c`` (clamped to the ends)."""
    n = a.shape[axis]
    if n == 1:
        return np.repeat(a, c.size, axis=axis)
    c = np.clip(np.asarray(c, dtype=np.float64), 0, n - 1)
    i0 = np.minimum(c.astype(np.intp), n - 2)              # c >= 0: truncation is floor
    f = (c - i0).astype(a.dtype)
    a0, a1 = np.take(a, i0, axis=axis), np.take(a, i0 + 1, axis=axis)
    f = f[:, None] if axis == 0 else f
    return a0 + f * (a1 - a0)


def _bilinear_grid(a: np.ndarray, rv: np.ndarray, ru: np.ndarray, *, dtype=np.float64) -> np.ndarray:
    """``a`` (gv, gu) bilinearly at every (rv[i], ru[j]): (rv.size, ru.size), edge values beyond.

    The same values as ``ndimage.map_coordinates(a, meshgrid(rv, ru), order=1, mode="nearest")``
    (to rounding), separably: along the columns on the coarse rows, then along the rows -- a few
    passes over the output instead of a general per-point interpolation. ``dtype``: of the arithmetic
    and the result (float32 where only signs of the result are used).
    """
    a = np.asarray(a, dtype=dtype)
    rv, ru = np.asarray(rv, dtype=np.float64), np.asarray(ru, dtype=np.float64)
    if rv.size == 0 or ru.size == 0:
        return np.zeros((rv.size, ru.size), dtype=dtype)
    # only the coarse rows the output reaches
    lo = int(np.clip(np.floor(rv.min()), 0, a.shape[0] - 1))
    hi = int(np.clip(np.ceil(rv.max()), 0, a.shape[0] - 1)) + 1
    cols = _lerp_axis(a[lo:hi], ru, 1)
    return _lerp_axis(cols, rv - lo, 0)


def _bbox(mask: np.ndarray) -> tuple[slice, slice] | None:
    """The (rows, cols) slices of the bounding box of ``mask``'s true pixels; None where it has none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def _fill_box(out: np.ndarray, seg: np.ndarray, cells: np.ndarray, rv: np.ndarray, ru: np.ndarray) -> None:
    """``out[seg] = cells`` bilinearly at (rv, ru) (the working grid's cell coordinates), in place.

    Only the bounding box of ``seg`` is interpolated.
    """
    box = _bbox(seg)
    if box is None:
        return
    c0, c1 = box[1].start, box[1].stop
    for r0, r1 in _strips(box[0].start, box[0].stop):
        np.copyto(out[r0:r1, c0:c1], _bilinear_grid(cells, rv[r0:r1], ru[c0:c1]), where=seg[r0:r1, c0:c1])


#: rows per strip of the full-grid per-pixel stages: their temporaries (a few MB) stay in cache and
#: in the allocator's heap (fresh pages cost ~10 us each to touch in these VMs)
STRIP_ROWS = 64


def _strips(r0: int, r1: int, rows: int = STRIP_ROWS):
    """(start, stop) row ranges of at most ``rows`` rows covering [r0, r1)."""
    return ((a, min(a + rows, r1)) for a in range(r0, r1, rows))


def _stokes_noise(seg: np.ndarray, dolp: np.ndarray, angle: np.ndarray, cfg: Reconstruction, b: int, *,
                  block: int = 1) -> float:
    """Noise per normalized Stokes component on segment ``seg`` (:func:`~em3d_core.surface_index.
    stokes_noise_sigma`), from the central (at most 512 x 512) part of its box: enough samples.
    ``angle``: the AoLP or the azimuth (the same ``cos 2a``, ``sin 2a`` up to sign)."""
    from em3d_core.surface_index import stokes_noise_sigma

    def central(sl: slice) -> slice:
        c = (sl.start + sl.stop - 1) // 2
        return slice(max(sl.start, c - 256), min(sl.stop, c + 256))

    box = tuple(central(sl) for sl in _bbox(seg))
    return stokes_noise_sigma(dolp[box] * np.cos(2 * angle[box]), dolp[box] * np.sin(2 * angle[box]), seg[box],
                              smooth_px=cfg.stokes_sigma_px if b > 1 else 0.0, block=block)


def _debiased_dolp(dolp: np.ndarray, aolp: np.ndarray, labels: np.ndarray, segments, cfg: Reconstruction,
                   b: int) -> np.ndarray:
    """The DoLP with its noise bias removed per segment (:func:`~em3d_core.surface_index.debias_dolp`,
    3 x 3 mean of DoLP^2 within the segment): a frontal surface's DoLP is mostly noise, and read as
    it is, its zenith comes out tens of degrees steep. Pixels outside the segments keep their DoLP."""
    from em3d_core.surface_index import debias_dolp

    out = np.array(dolp, dtype=np.float32, copy=True)
    for k in segments:
        seg = labels == k
        box = _bbox(seg)
        if box is None:
            continue
        sigma = _stokes_noise(seg, dolp, aolp, cfg, b)
        sb = seg[box]
        out[box][sb] = debias_dolp(dolp[box], sigma, mask=sb, size=3)[sb]
    return out


def _zenith_into(theta: np.ndarray, dolp: np.ndarray, n_s: float, mask: np.ndarray | None = None) -> None:
    """``theta[mask] = zenith_from_dolp_diffuse(clip(dolp, 0, 1), n_s)[mask]`` (all pixels without
    ``mask``), strip by strip (the same values)."""
    rows = np.flatnonzero(mask.any(axis=1)) if mask is not None else np.arange(theta.shape[0])
    if rows.size == 0:
        return

    def strip(r: tuple[int, int]) -> None:
        r0, r1 = r
        if mask is None:
            theta[r0:r1] = zenith_from_dolp_diffuse(np.clip(dolp[r0:r1], 0, 1), n_s)
        else:
            m = mask[r0:r1]
            theta[r0:r1][m] = zenith_from_dolp_diffuse(np.clip(dolp[r0:r1][m], 0, 1), n_s)

    _map_parallel(strip, list(_strips(rows[0], rows[-1] + 1)))          # disjoint rows


def _nearest_cells(cells: np.ndarray, rv: np.ndarray, ru: np.ndarray) -> np.ndarray:
    """The value of the nearest cell at every working-grid pixel (cells (gv, gu) -> (h, w))."""
    a = np.asarray(cells)
    if a.size == 0:
        return np.zeros((rv.size, ru.size), dtype=a.dtype)
    iv = np.clip(np.rint(rv).astype(int), 0, a.shape[0] - 1)
    iu = np.clip(np.rint(ru).astype(int), 0, a.shape[1] - 1)
    return a[np.ix_(iv, iu)]


def _inside_cells(seg: np.ndarray, cue: DepthCue, binning: int) -> np.ndarray:
    """(gv, gu) bool: cue windows lying on ``seg`` but for 10 %; for a pooled cue, the share is pooled
    with the spectra's weights (a window near a limb must not borrow the background's spectrum)."""
    frac = _cell_fractions(seg, cue, binning, 1.0)
    if cue.pooled:
        from em3d_core.cepstrum import pool_neighbours
        frac = pool_neighbours(frac)
    return frac > 0.9


def _cell_fractions(mask: np.ndarray, cue: DepthCue, binning: int, frac: float) -> np.ndarray:
    """Share of each depth-cue window's central ``frac`` x ``frac`` part inside ``mask`` (gv, gu).

    The part is the ``size`` x ``size`` square (``size = round(window_px frac / binning)`` working
    pixels) that ``ndimage.uniform_filter(mask, size, mode="constant")`` averages at the working-grid
    pixel nearest the window centre (rows ``i - size // 2`` to ``i - size // 2 + size - 1``; outside
    the grid counts as outside the mask). Exact pixel counts from running sums: one pass over the
    mask, not a full-grid box filter sampled at the window centres.
    """
    size = max(1, int(round(cue.window_px * frac / binning)))
    h, w = mask.shape
    off = (binning - 1) / 2
    iv = np.clip(np.rint((cue.centres_v - off) / binning).astype(int), 0, h - 1)
    iu = np.clip(np.rint((cue.centres_u - off) / binning).astype(int), 0, w - 1)
    r0, r1 = np.clip(iv - size // 2, 0, h), np.clip(iv - size // 2 + size, 0, h)
    c0, c1 = np.clip(iu - size // 2, 0, w), np.clip(iu - size // 2 + size, 0, w)
    # column sums between consecutive window bounds (one pass), running sums to window sums, then
    # the same along the rows of that small (h, gu) array
    cb = np.unique(np.concatenate([c0, c1]))
    m8 = np.asarray(mask, bool).view(np.uint8)
    blocks = np.add.reduceat(m8[:, cb[0]:cb[-1]], cb[:-1] - cb[0], axis=1, dtype=np.int32) if cb.size > 1 \
        else np.zeros((h, 0), np.int32)
    run = np.zeros((h, cb.size), np.int32)
    np.cumsum(blocks, axis=1, out=run[:, 1:])
    cols = run[:, np.searchsorted(cb, c1)] - run[:, np.searchsorted(cb, c0)]          # (h, gu)
    run_r = np.zeros((h + 1, cols.shape[1]), np.int32)
    np.cumsum(cols, axis=0, out=run_r[1:])
    counts = run_r[r1] - run_r[r0]
    return (counts / float(size * size)).astype(np.float32)


def _merge_segments_without_cue(labels: np.ndarray, cue: DepthCue, b: int) -> np.ndarray:
    """Give each segment without a valid depth-cue window to the neighbour it borders most.

    Such a segment could not be completed (no absolute depth); its neighbour's depth is the best
    guess, and the DoLP/depth cut that isolated it was then probably spurious.
    """
    from em3d_core.segmentation import _relabel_by_size

    lab = labels.copy()
    for _ in range(int(lab.max())):
        n = int(lab.max())
        if n <= 1:
            break
        counts = [int((cue.valid & (_cell_fractions(lab == k, cue, b, 0.25) > 0.5)).sum()) for k in range(1, n + 1)]
        empty = [k for k, c in zip(range(1, n + 1), counts) if c == 0]
        if not empty:
            break
        k = empty[0]
        seg = lab == k
        ring = ndimage.binary_dilation(seg, iterations=2) & ~seg & (lab > 0)
        if ring.any():
            lab[seg] = np.bincount(lab[ring]).argmax()
        else:
            lab[seg] = 0
        lab = _relabel_by_size(lab, 1)
    return lab


def _depth_markers(cue: DepthCue, shape: tuple[int, int], b: int, cfg: Reconstruction,
                   jump_rel: float) -> np.ndarray:
    """Watershed seeds on the working grid from the depth clusters of the raw depth cue.

    Cells whose valid 4-neighbours all belong to their own cluster (interior cells) of clusters with
    at least 2 cells, at a depth level (clusters within ``depth_jump_rel`` of each other) holding at
    least 4 cells and 10 % of the valid cells, each mark a square of half a stride around their centre.
    """
    clusters = depth_clusters(cue.depth_m, rel=jump_rel)
    counts = np.bincount(clusters.ravel())
    # a cluster seeds a segment only if it is more than a few stray windows (wrong cepstrum peaks
    # next to each other would otherwise cut a continuous surface)
    # (clusters at one depth level -- a wall seen around an object in several pieces -- count together)
    n_cl = counts.size
    med = np.array([np.median(cue.depth_m[clusters == i]) if i and counts[i] else np.nan for i in range(n_cl)])
    level_size = np.array([counts[1:][np.abs(med[1:] - med[i]) < jump_rel * med[i]].sum()
                           if i and counts[i] else 0 for i in range(n_cl)])
    big = (counts >= 2) & (level_size >= max(4, int(np.ceil(0.1 * cue.valid.sum()))))
    big[0] = False
    lab = np.where(big[clusters], clusters, 0)
    pad = np.pad(lab, 1, mode="edge")
    interior = lab > 0
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = pad[1 + dv:1 + dv + lab.shape[0], 1 + du:1 + du + lab.shape[1]]
        interior &= (nb == lab) | (nb == 0)
    markers = np.zeros(shape, np.int32)
    half = max(1, int(cue.stride_px / (4 * b)))
    off = (b - 1) / 2
    for (i, j) in zip(*np.nonzero(interior)):
        ci = int(round((cue.centres_v[i] - off) / b))
        cj = int(round((cue.centres_u[j] - off) / b))
        markers[max(ci - half, 0):ci + half + 1, max(cj - half, 0):cj + half + 1] = lab[i, j]
    # one marker label per depth level: pieces of one surface at one depth do not cut each other
    # (pieces apart in the image still end up as separate connected regions of that label)
    level = np.zeros(n_cl, np.int32)
    order = [i for i in np.argsort(np.nan_to_num(med, nan=np.inf)) if i and big[i]]
    current, ref = 0, None
    for i in order:
        if ref is None or med[i] > ref * (1 + jump_rel):
            current += 1
            ref = med[i]
        level[i] = current
    return level[markers]


def _edge_strength(dolp: np.ndarray, s0: np.ndarray, signal: np.ndarray, *, sigma_px: float = 2.0) -> np.ndarray:
    """Edge map for the watershed: gradient magnitudes of DoLP and log S0 (Gaussian derivatives of
    ``sigma_px`` grid pixels), each scaled by its median.

    float32 (the DoLP and S0 are float32 data; the map only orders the watershed's flooding). On 2 x 2
    block means ``sigma_px = 1`` gives the smoothing of the working grid's 2 px after the block mean
    (variance 1/4 + 4 working pixels^2 either way); the median scaling removes the factor 2 of the
    coarser derivatives.
    """
    top = 1e-6 * max(float(np.max(s0)), 1e-30)

    def scaled(img: np.ndarray) -> np.ndarray:
        g = ndimage.gaussian_gradient_magnitude(img, sigma_px)
        scale = float(median_inplace(g[signal])) if signal.any() else 1.0
        g /= np.float32(scale if scale > 0 else 1.0)
        return g

    # the two maps on parallel threads (scipy.ndimage and numpy release the GIL)
    g_dolp, g_s0 = _map_parallel(scaled, [lambda: np.nan_to_num(dolp.astype(np.float32)),
                                          lambda: np.log(np.maximum(s0.astype(np.float32), np.float32(top)))],
                                 call=True)
    out = np.zeros(dolp.shape, np.float32)
    out += g_dolp
    out += g_s0
    return out


def _watershed_edges(dolp: np.ndarray, s0: np.ndarray, signal: np.ndarray) -> np.ndarray:
    """The watershed's edge map (:func:`_edge_strength`) on the grid it floods: the working grid, or
    its 2 x 2 blocks where the grid exceeds ``WATERSHED_BLOCK_PX`` (a full frame)."""
    if signal.size <= WATERSHED_BLOCK_PX:
        return _edge_strength(dolp, s0, signal)
    return _edge_strength(block_mean(dolp, 2), block_mean(s0, 2), block_share(signal, 2) > 0.5, sigma_px=1.0)


def _resize_mask(mask: np.ndarray, shape: tuple[int, int], frame_shape: tuple[int, int], binning: int) -> np.ndarray:
    m = np.asarray(mask)
    if m.ndim == 3:
        m = m[..., 0]
    if m.shape == shape:
        return m
    if m.shape == frame_shape:
        off = (binning - 1) // 2 if binning > 1 else 0
        return m[off::binning, off::binning][:shape[0], :shape[1]]
    raise InputError(f"mask is {m.shape[1]}x{m.shape[0]} pixels; expected the frame's "
                     f"{frame_shape[1]}x{frame_shape[0]}", field="--mask")


# ---------------------------------------------------------------------------------------- pipeline
def reconstruct(raw: np.ndarray, camera: Camera, *, mask: np.ndarray | None = None,
                method: str | None = None, progress: bool = False) -> ReconstructionResult:
    """Reconstruct absolute depth, normals and surface indices from one raw frame.

    Parameters
    ----------
    raw : (H, W) array_like
        The mosaicked frame (ADC counts) of ``camera``'s window.
    camera : Camera
        Sensor, optics, calibration and :class:`~em3d_core.camera.Reconstruction` settings.
    mask : (H, W) array_like, optional
        User segmentation at frame (or working-grid) resolution: non-zero = object; several distinct
        values or connected components = several objects.
    method : {"paper", "improved"}, optional
        Default ``camera.reconstruction.method``.
    progress : bool
        Show a progress bar over the stages.

    Returns
    -------
    ReconstructionResult

    Raises
    ------
    InputError
        A frame that does not fit the camera, a black or saturated frame, a camera without calibration.
    """
    cfg = camera.reconstruction
    method = method or cfg.method
    if method not in ("paper", "improved"):
        raise InputError(f"must be 'paper' or 'improved', got {method!r}", field="--method")
    raw = np.asarray(raw)
    check_frame(raw, camera)
    timings: dict[str, float] = {}
    bar = None
    if progress:
        from em3d_core.progress import progress_bar
        bar = progress_bar(total=len(STAGES), desc="reconstruct", unit="stage")
    t_start = time.perf_counter()
    clock = [t_start]

    def lap(name: str, seconds: float | None = None) -> None:
        """Close stage ``name``: the time since the previous lap, or ``seconds`` (a stage that ran
        beside another; the next lap then counts from now)."""
        now = time.perf_counter()
        timings[name] = now - clock[0] if seconds is None else seconds
        clock[0] = now
        if bar is not None:
            bar.set_postfix_str(name)
            bar.update(1)

    improved = method == "improved"
    # 1-3: the depth cue reads only the raw frame, the polarimetry and the DoLP's continuity tests only
    # the Stokes components: the two branches run side by side (their stage times overlap)
    # (the cue is the longer branch: the polarimetry's thread then takes cue window batches)
    cue_work: list[SharedWork] = []

    def polarimetry_then_cue() -> _PolarBranch:
        out = _polarization_branch(raw, camera, method, cfg, edges=improved and mask is None, pol_vec=improved)
        for work in list(cue_work):
            work.run()
        return out

    pol, (cue, cue_level, t_cue) = _map_parallel(
        lambda branch: branch(), [
            polarimetry_then_cue,
            lambda: _cue_branch(raw, camera, pooled=improved and cfg.cue_level_pooled, share=cue_work.append)])
    s0, dolp, aolp, b, signal, factor = pol.s0, pol.dolp, pol.aolp, pol.binning, pol.signal, pol.factor
    x, y, rays, theta_raw, cont = pol.x, pol.y, pol.rays, pol.theta_raw, pol.continuity
    shape = dolp.shape
    rv, ru = _cell_coords(cue, shape, b)
    lap("polarimetry", pol.polarimetry_s)
    lap("depth_cue", t_cue)

    # 3 ---------------------------------------------------------------- continuity, segmentation
    # the DoLP says continuous (the paper's test): only a strong depth step (3x the jump) may still cut
    jump = cfg.depth_jump_rel * (3.0 if cont.continuous else 1.0)
    markers = _depth_markers(cue, shape, b, cfg, jump) if (improved and mask is None) else None
    if mask is not None:
        labels = segments_from_mask(_resize_mask(mask, shape, camera.frame_shape, b), min_px=1)
        labels = np.where(signal, labels, 0).astype(np.int32)
    elif markers is not None and markers.max() > 1:
        edges = pol.edges if pol.edges is not None else _watershed_edges(dolp, s0, signal)
        if signal.size > WATERSHED_BLOCK_PX:   # a full frame: the watershed on 2x2 blocks, labels repeated back
            if not cont.continuous:
                edges = edges + block_mean(upsample_nearest(cont.discontinuity, factor, shape), 2)
            mk = markers[::2, ::2]
            lab2 = watershed_segments(mk, edges, block_share(signal, 2) > 0.5,
                                      min_px=max(1, cfg.min_segment_px // 4))
            labels = np.where(signal, upsample_nearest(lab2, 2, shape), 0).astype(np.int32)
        else:
            if not cont.continuous:
                edges = edges + upsample_nearest(cont.discontinuity, factor, shape)
            labels = watershed_segments(markers, edges, signal, min_px=cfg.min_segment_px)
    elif cont.continuous:
        labels = segment(signal, np.zeros(shape, bool), min_px=cfg.min_segment_px)
    else:
        barrier = upsample_nearest(cont.discontinuity, factor, shape)
        labels = segment(signal, barrier, min_px=cfg.min_segment_px, regrow_px=factor)
    if mask is None:
        labels = _merge_segments_without_cue(labels, cue, b)
    n_seg = int(labels.max())
    # each segment's cue cells: windows centred in it
    regions = [_cell_fractions(labels == k, cue, b, 0.25) > 0.5 for k in range(1, n_seg + 1)]
    if improved and cfg.cue_rescue_floor > 0:
        cue = _rescue_sparse_segments(cue, regions, cfg)
    lap("continuity", (time.perf_counter() - clock[0]) + pol.continuity_s)

    # 4 ---------------------------------------------------------------- completion per segment
    completed = np.full(shape, np.nan)
    seg_windows: dict[int, int] = {}

    def complete(k: int) -> None:
        """Segment k's completed depth (writes only its pixels of ``completed``) and window count."""
        seg = labels == k
        region_cells = regions[k - 1]
        vals = cue.depth_m.copy()
        if improved:
            inside = _inside_cells(seg, cue, b)             # whole window on the object
            if np.any(inside & region_cells & cue.valid):                # (else: windows centred on it)
                vals = np.where(inside, vals, np.nan)
            vals = reject_outliers(vals, region_cells)
            vals = reject_far_from_median(np.where(region_cells, vals, np.nan), rel_floor=cfg.cue_sigma_rel)
        vals = np.where(region_cells, vals, np.nan)
        seg_windows[k] = int(np.isfinite(vals).sum())
        if seg_windows[k] == 0:
            # no window above the threshold (very weak texture): rather than no depth at all, the
            # median of the segment's most confident textured windows (within 85 % of the best)
            # as a constant depth; flagged by raw_depth_windows = 0 in the result
            cand = region_cells & np.isfinite(cue.raw_depth_m) & (cue.texture_snr >= cfg.min_texture_snr)
            if not cand.any():
                return
            top = cue.confidence >= 0.85 * np.max(cue.confidence[cand])
            z0 = float(np.median(cue.raw_depth_m[cand & top]))
            completed[seg] = z0
            return
        filled = complete_depth(vals, region_cells, sigma=cfg.completion_sigma_px)
        # extend beyond the segment's cells (nearest) so that interpolation at its border stays its own
        ok = np.isfinite(filled)
        _, (iy, ix) = ndimage.distance_transform_edt(~ok, return_indices=True)
        _fill_box(completed, seg, filled[iy, ix], rv, ru)

    _map_parallel(complete, list(range(1, n_seg + 1)))      # segments are independent
    lap("completion")

    # 5 ---------------------------------------------------------------- normals of the depth, azimuth
    # (improved: each segment's joint solve and then, on the same thread, its relief fit of stage 6 --
    # a segment's fit waits only for its own azimuths -- beside the depth-referenced choice, which
    # only the segments without a joint solve need)
    joint: dict[int, float] = {}
    relief: dict[int, tuple] = {}
    if improved:
        pol_vec = pol.pol_vec
        phi = np.full(shape, np.nan)
        members = [k for k in range(1, n_seg + 1) if np.any((labels == k) & np.isfinite(completed))]
        joint_families: dict[int, tuple[str, float]] = {}
        solve_joint = (_joint_solver(aolp, dolp, labels, phi, joint_families, set(members), cue, camera, b, cfg,
                                     pol_vec=pol_vec) if cfg.joint_azimuth else None)
        ref: list = []

        def reference() -> tuple[None, None, float]:
            """The depth-referenced family and relaxation (:func:`_disambiguate_improved`); its end."""
            ref.extend(_disambiguate_improved(aolp, dolp, labels, completed, camera, b, cfg, cue.stride_px,
                                              pol_vec=pol_vec, phi=phi, members=members))
            return None, None, time.perf_counter()

        def joint_and_index(k: int) -> tuple[float | None, tuple | None, float]:
            """Segment k's joint solve (writes its pixels of phi) and, if solved, its relief fit; the
            solve's end."""
            misfit = solve_joint(k)
            t_end = time.perf_counter()
            fit = (_relief_index(k, labels, dolp, phi, cue, camera, b, cfg, s0=s0, hypotheses=HYPOTHESES[:1])
                   if misfit is not None else None)
            return misfit, fit, t_end

        # segments are independent (each writes only its own pixels of phi and its own families entry);
        # the largest segment (label 1) first: its solve and fit are the longest
        chains = [(lambda k=k: joint_and_index(k)) for k in members] if solve_joint is not None else []
        done = _map_parallel(lambda job: job(), chains[:1] + [reference] + chains[1:])
        done = done[1:2] + done[:1] + done[2:]                       # reference first, then the members
        _, families, theta_diff, phi_diff, relax = ref
        families.update(joint_families)
        for k, (misfit, fit, _) in zip(members, done[1:]):
            if misfit is not None:
                joint[k], relief[k] = misfit, fit
        t_solved = max(r[2] for r in done) - clock[0]

        def relax_and_index(k: int) -> tuple[tuple, float]:
            """Segment k's relaxed choice (no joint solve) and relief fit; the relaxation's time."""
            t0 = time.perf_counter()
            relax(k)
            t_relax = time.perf_counter() - t0
            return _relief_index(k, labels, dolp, phi, cue, camera, b, cfg, s0=s0, hypotheses=HYPOTHESES), t_relax

        rest = [k for k in members if k not in joint]
        for k, (fit, _) in zip(rest, rest_out := _map_parallel(relax_and_index, rest)):
            relief[k] = fit
        t_azimuth = t_solved + max((r[1] for r in rest_out), default=0.0)
    else:
        n_diff = depth_normals(completed, x, y)
        theta_diff, phi_diff = reference_angles(n_diff, rays)
        phi = np.full(shape, np.nan)
        families = {}
        for k in range(1, n_seg + 1):
            seg = labels == k
            if not np.any(np.isfinite(completed[seg])):
                continue
            phi[seg] = resolve_azimuth(aolp, phi_diff, family="diffuse")[seg]
            families[k] = ("diffuse", float("nan"))
        t_azimuth = None
    phi_raw = np.where(labels > 0, aolp + np.pi / 2, np.nan)        # the blind choice of Fig. S12c
    if t_azimuth is None:
        lap("disambiguation")
    else:                                # stage 6 counts from the end of the slowest azimuth solve
        start5 = clock[0]
        lap("disambiguation", t_azimuth)
        clock[0] = start5 + t_azimuth

    # 6 ---------------------------------------------------------------- surface index per segment
    ns = {}
    sigmas: dict[int, float] = {}
    unresolved: set[int] = set()
    theta = np.full(shape, np.nan)
    s22_cache: list[np.ndarray] = []

    def s22() -> np.ndarray:
        """Pixels usable by Eq. S22 (built once, only where Eq. S22 runs)."""
        if not s22_cache:
            edge = ndimage.binary_erosion(labels > 0, iterations=2) if n_seg else np.zeros(shape, bool)
            cue_valid_px = _nearest_cells(cue.valid, rv, ru)
            s22_cache.append(edge & cue_valid_px & np.isfinite(theta_diff) & np.isfinite(dolp))
        return s22_cache[0]

    # improved, optionally: the zeniths from the noise-debiased DoLP (the relief fit reads it so)
    dolp_z = (_debiased_dolp(dolp, aolp, labels, list(families), cfg, b)
              if improved and cfg.zenith_debiased_dolp else dolp)
    for k in range(1, n_seg + 1):
        seg = labels == k
        if k not in families:
            continue
        if improved:
            nk, shift, fam, margin, determined, sigmas[k] = relief[k]
            if np.isfinite(nk):
                if k not in joint:       # (the joint solve already fixed the azimuth and family)
                    phi[seg] = wrap_angle(phi[seg] + shift)
                    families[k] = (fam, margin)
                if not determined:
                    unresolved.add(k)
            else:                        # too few windows on the segment: Eq. S22, weighted
                sel = seg & s22() & (dolp > cfg.min_dolp)
                wts = index_sensitivity(dolp[sel], cfg.initial_ns)
                nk = fit_surface_index(dolp[sel], theta_diff[sel], weights=wts, ns_min=cfg.ns_min,
                                       ns_max=cfg.ns_max, method="bounded", xatol=1e-4)
                if cfg.ns_max_sigma > 0:     # an index without an uncertainty cannot meet the bound on it
                    unresolved.add(k)
            # an index on the search bounds means the cue's relief did not determine it: use and
            # report the assumed index (the paper's initial 1.5), flagged n_s_resolved = false
            if not np.isfinite(nk) or min(nk - cfg.ns_min, cfg.ns_max - nk) < 0.02:
                unresolved.add(k)
        else:
            sel = seg & s22()
            nk = fit_surface_index(dolp[sel], theta_diff[sel], ns_min=cfg.ns_min, ns_max=cfg.ns_max,
                                   method="grid")
        if not np.isfinite(nk):
            nk = cfg.initial_ns
        ns[k] = cfg.initial_ns if k in unresolved else nk
        n_use = cfg.initial_ns if k in unresolved else nk
        if dolp_z is dolp and n_use == cfg.initial_ns:
            np.copyto(theta, theta_raw, where=seg)      # stage 1's zeniths are those of the initial index
        else:
            _zenith_into(theta, dolp_z, n_use, seg)
    normals = _normals_about_rays(theta, phi, rays if rays is not None else
                                  (lambda rows: _grid_rays(camera, shape, b, rows=rows)[2]))
    have = np.isfinite(theta) & np.isfinite(phi)
    if not have.all():
        normals[~have] = np.nan
    lap("surface_index")

    # 7, 8 ---------------------------------------------------------- integration + absolute depth
    depth = np.full(shape, np.nan)
    solvable = have & np.isfinite(completed)
    if improved and solvable.any():
        lam = np.broadcast_to(float(cfg.prior_weight), shape)      # (read at the solve grid's cells only)
        depth = _integrate_improved(normals, completed, labels, solvable, camera, b, cfg, lam)
        if cue_level is not None:
            depth = _relevel(depth, labels, cue_level, b, cfg)
    elif solvable.any():
        depth = integrate_paper(normals, completed, labels, solvable, camera, b)
    lap("integration")

    # 9 ---------------------------------------------------------------- material identification
    table = load_materials(tolerance=cfg.material_tolerance)
    segments = []
    for k in range(1, n_seg + 1):
        seg = labels == k
        nk = ns.get(k, float("nan"))
        fam, score = families.get(k, ("diffuse", float("nan")))
        zk = depth[seg]
        segments.append(SegmentResult(
            label=k, n_s=float(nk), material=identify_material(nk, table) if k not in unresolved else "unknown",
            pixels=int(seg.sum()),
            family=fam, family_score=float(score), raw_depth_windows=seg_windows.get(k, 0),
            n_s_resolved=k not in unresolved, n_s_sigma=float(sigmas.get(k, float("nan"))),
            mean_depth_m=float(np.nanmean(zk)) if np.isfinite(zk).any() else float("nan")))
    lap("material")
    timings["total"] = time.perf_counter() - t_start
    if bar is not None:
        bar.close()

    signal_cells = _cell_fractions(signal, cue, b, 0.5) > 0.5
    coverage = float(np.mean(cue.valid[signal_cells])) if signal_cells.any() else 0.0
    conf_px = _nearest_cells(cue.confidence, rv, ru)
    maps = {"dolp": dolp, "aolp": aolp, "theta_raw": np.where(signal, theta_raw, np.nan),
            "phi_raw": phi_raw, "raw_depth": cue.depth_m, "raw_confidence": cue.confidence,
            "gdolp": cont.gdolp, "completed_depth": completed, "theta": theta, "phi": phi,
            "theta_diff": theta_diff, "phi_diff": phi_diff, "s0": s0}
    return ReconstructionResult(
        depth=depth, confidence=conf_px, normals=normals, labels=labels, segments=segments,
        dcd=cont.dcd, continuous=cont.continuous, coverage=coverage, timings_s=timings, maps=maps,
        method=method, binning=b, settings=dataclasses.asdict(dataclasses.replace(cfg, method=method)),
        cue=cue, camera=camera)


def _disambiguate_improved(aolp: np.ndarray, dolp: np.ndarray, labels: np.ndarray, completed: np.ndarray,
                           camera: Camera, b: int, cfg: Reconstruction, stride_px: int,
                           pol_vec: tuple[np.ndarray, np.ndarray] | None = None, phi: np.ndarray | None = None,
                           members: list[int] | None = None):
    """Azimuth per pixel (family per segment, smoothed depth reference, DoLP-weighted relaxation).

    The smooth fields (depth normals, reference vector, relaxation averages) live on a grid
    ``c = 4`` times coarser than the working grid; only the final choice between each pixel's two
    candidates is made at full resolution.

    Returns
    -------
    phi (h, w), all NaN until ``relax(k)`` fills segment k; families {label: (family, score)};
    theta_diff and phi_diff (h, w, nearest-upsampled); ``relax``, the relaxation of one segment
    (deferred: a segment the joint solve takes over needs none). ``pol_vec``: :func:`_dolp_vector`
    of (dolp, aolp) if already computed; ``phi``: the (h, w) array ``relax`` writes (else a new one);
    ``members``: the segments with a completed depth, if already known (the others get no family).
    """
    from em3d_core.sfp import azimuth_candidates

    c = 4
    h, w = labels.shape
    hc, wc = h // c, w // c
    comp_c = block_mean(completed, c)
    xc, yc, rays_c = _grid_rays(camera, (hc, wc), b * c)
    td_c, pd_c = reference_angles(depth_normals(comp_c, xc, yc), rays_c)
    dolp_c = block_mean(dolp, c)
    dcos, dsin = _dolp_vector(dolp, aolp) if pol_vec is None else pol_vec
    aolp_c = np.mod(0.5 * np.arctan2(block_mean(dsin, c), block_mean(dcos, c)), np.pi)
    sigma_ref = max(1.5, stride_px / (b * c))
    sigma_relax = max(1.0, stride_px / (4 * b * c))
    noise = 0.005
    phi = np.full((h, w), np.nan) if phi is None else phi
    families: dict[int, tuple[str, float]] = {}
    seg_cs: dict[int, np.ndarray] = {}
    for k in range(1, int(labels.max()) + 1):
        seg = labels == k
        if not (k in members if members is not None else np.any(seg & np.isfinite(completed))):
            continue
        seg_c = block_share(seg, c) > 0.5
        wfam = np.where(seg_c & (dolp_c > cfg.min_dolp), np.sin(np.nan_to_num(td_c)) ** 2, 0.0)
        families[k] = choose_family(aolp_c, pd_c, wfam)
        seg_cs[k] = seg_c

    def relax(k: int) -> None:
        """The relaxed azimuth choice of segment k (in ``phi``, of the family in ``families[k]``)."""
        fam = families[k][0]
        seg, seg_c = labels == k, seg_cs[k]
        gx, gy = reference_vector(td_c, pd_c, seg_c & np.isfinite(td_c), sigma_px=sigma_ref)
        rows, cols = np.nonzero(seg)
        r0, r1 = rows.min() // c * c, min(h, (rows.max() // c + 1) * c)
        c0, c1 = cols.min() // c * c, min(w, (cols.max() // c + 1) * c)
        box = (slice(r0, r1), slice(c0, c1))
        cbox = (slice(r0 // c, -(-r1 // c)), slice(c0 // c, -(-c1 // c)))
        bh, bw = r1 - r0, c1 - c0
        cand = azimuth_candidates(aolp[box], family=fam)
        ux, uy = np.cos(cand[0]).astype(np.float32), np.sin(cand[0]).astype(np.float32)
        gxb = upsample_nearest(gx[cbox], c, (bh, bw))
        gyb = upsample_nearest(gy[cbox], c, (bh, bw))
        sign = np.where(ux * gxb + uy * gyb >= 0, np.float32(1), np.float32(-1))
        sb = seg[box]
        dd = dolp[box].astype(np.float32)
        wgt = np.where(sb, dd ** 2 / (dd ** 2 + np.float32(noise ** 2)), np.float32(0))
        wc_ = block_mean(wgt, c)
        nrm = np.maximum(ndimage.gaussian_filter(np.nan_to_num(wc_), sigma_relax), 1e-9)
        for _ in range(3):
            fx = ndimage.gaussian_filter(np.nan_to_num(block_mean(wgt * sign * ux, c)), sigma_relax) / nrm
            fy = ndimage.gaussian_filter(np.nan_to_num(block_mean(wgt * sign * uy, c)), sigma_relax) / nrm
            sign = np.where(ux * upsample_nearest(fx.astype(np.float32), c, (bh, bw))
                            + uy * upsample_nearest(fy.astype(np.float32), c, (bh, bw)) >= 0,
                            np.float32(1), np.float32(-1))
        choice = np.where(sign > 0, cand[0], cand[1])
        np.copyto(phi[box], choice, where=sb)      # only its own pixels: other segments run beside it
    theta_diff = upsample_nearest(td_c, c, (h, w))
    phi_diff = upsample_nearest(pd_c, c, (h, w))
    return phi, families, theta_diff, phi_diff, relax


def _prior_windows(seg: np.ndarray, cue: DepthCue, b: int, cfg: Reconstruction
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The raw cue windows lying wholly on a segment, outliers dropped: (rows, cols, depth_m) of each.

    Outliers: isolated wrong cepstrum peaks (:func:`~em3d_core.completion.reject_outliers`), then
    windows farther than ``4 * cue_sigma_rel`` (robust, from the median absolute deviation) from the
    segment's median depth -- an object's relief is small against its distance.
    """
    inside = _inside_cells(seg, cue, b)
    vals = reject_outliers(np.where(inside & cue.valid, cue.depth_m, np.nan), inside)
    vals = reject_far_from_median(vals, rel_floor=cfg.cue_sigma_rel)
    gi, gj = np.nonzero(np.isfinite(vals))
    return gi, gj, vals[gi, gj]


def _joint_solver(aolp: np.ndarray, dolp: np.ndarray, labels: np.ndarray, phi: np.ndarray,
                  families: dict[int, tuple[str, float]], members: set[int], cue: DepthCue, camera: Camera,
                  b: int, cfg: Reconstruction, pol_vec: tuple[np.ndarray, np.ndarray] | None = None):
    """Azimuth sign per segment from the joint polarization / cue-depth solve (improved method).

    For each segment with at least ``min_joint_windows`` cue windows on it, the log depth and the
    relaxed azimuth sign are solved together on a coarse grid (:func:`em3d_core.polarization_depth.
    solve_signed_depth`, zenith at the initial index); the signed AoLP direction ``s a`` of the
    solve grid, upsampled bilinearly, then picks each working-grid pixel's azimuth between its two
    candidates (of the segment's family).

    Returns
    -------
    ``solve(k)``: the joint solve of segment k (one of ``members``, the segments with a completed
    depth), which updates ``phi`` on the segment's pixels and sets ``families[k]`` (family, score) and
    returns the prior misfit, or None where the segment is not so solved (it keeps the step-5
    choice). Segments are independent: ``solve`` may run on several threads at once (each writes
    only its own pixels and entry). ``pol_vec``: :func:`_dolp_vector` of (dolp, aolp) if already
    computed.
    """
    from em3d_core.polarization_depth import (coherent_regions, dolp_noise_floor, dolp_reliability, reference_field,
                                              solve_signed_depth)

    h, w = labels.shape
    pol_cache: dict[int, tuple] = {}
    dcos, dsin = pol_vec if pol_vec is not None else _dolp_vector(dolp, aolp)

    def polarization(d: int):
        """DoLP, AoLP and the solve grid's coordinates at ``d`` (the same for every segment: once per d)."""
        if d not in pol_cache:
            pol_cache[d] = (block_mean(dolp, d), 0.5 * np.arctan2(block_mean(dsin, d), block_mean(dcos, d)),
                            _solve_grid(labels.shape, b, d, camera))
        return pol_cache[d]

    def one(k: int) -> float | None:
        """The joint solve of segment k (writes phi on its pixels and families[k]): its prior misfit."""
        if k not in members:
            return None
        seg = (labels == k) & np.isfinite(dolp) & np.isfinite(aolp)
        gi, gj, zc = _prior_windows(seg, cue, b, cfg)
        if zc.size < cfg.min_joint_windows:
            return None
        def grid(d: int):
            seg_s = _seg_means(seg, d, lambda bx: ())[0] > 0.99
            # polarization of every pixel (the occluding-contour condition looks across the segment's edge)
            dolp_s, aolp_s, (xs, ys, _, f_s) = polarization(d)
            seg_s &= np.isfinite(dolp_s) & np.isfinite(aolp_s)
            off = (b * d - 1) / 2
            noise = dolp_noise_floor(dolp_s, seg_s)
            # optical blur of the polarization: half the DH lobe separation and the Stokes smoothing
            blur = (0.5 * camera.calibration.lobe_separation_px + 2 * b * cfg.stokes_sigma_px) / (b * d) + 1
            return seg_s, dolp_s, aolp_s, noise, dict(
                x=xs, y=ys, focal_px=f_s, n_s=cfg.initial_ns,
                prior_rc=((cue.centres_v[gi] - off) / (b * d), (cue.centres_u[gj] - off) / (b * d)),
                prior_log_depth=np.log(zc), prior_weight=np.full(zc.size, 1.0 / cfg.cue_sigma_rel ** 2),
                sign_smoothness=cfg.sign_smoothness, convexity_weight=cfg.convexity_weight,
                contour_weight=cfg.contour_weight, blur_px=blur, dolp_noise=noise)

        # the family, on a coarser grid: the one whose signed normals integrate (a wrong family's
        # field has no potential); a plane's or a cylinder's field integrates in both families,
        # there the prior's misfit, in units of the cue's variance, tells them apart
        d = max(int(cfg.integration_downsample), int(np.ceil(np.sqrt(seg.sum() / cfg.joint_max_unknowns))))
        d_f = max(d, int(np.ceil(np.sqrt(seg.sum() / cfg.joint_family_unknowns))))
        seg_s, dolp_s, aolp_s, noise, opts = grid(d_f)
        if seg_s.sum() < 16:
            return None
        cost = {}
        # (the two families are independent solves: in parallel too)
        fams = ("diffuse", "specular")
        for fam, r in zip(fams, _map_parallel(
                lambda f: solve_signed_depth(seg_s, dolp_s, aolp_s + (np.pi / 2 if f == "specular" else 0.0), **opts),
                list(fams))):
            cost[fam] = r.integrability + r.misfit / cfg.cue_sigma_rel ** 2
        # diffuse (the paper's single model) unless specular fits decisively better
        fam = "specular" if cost["specular"] < RELIEF_DECISIVE * cost["diffuse"] else "diffuse"
        other = cost["specular" if fam == "diffuse" else "diffuse"]
        score = 1.0 - cost[fam] / other if other > 0 else 0.0
        families[k] = (fam, float(score if fam == "diffuse" else -score))
        if d != d_f:
            seg_s, dolp_s, aolp_s, noise, opts = grid(d)
        phi0_s = aolp_s + (np.pi / 2 if fam == "specular" else 0.0)
        res = solve_signed_depth(seg_s, dolp_s, phi0_s, **opts, integrability=False)
        # reference: the signed polarization slopes, smoothed where the polarization is reliable (a
        # patch of noise -- around a frontal apex -- follows its reliable surroundings)
        good = seg_s & np.isfinite(res.sign)
        hard = np.where(np.nan_to_num(res.sign) >= 0, 1.0, -1.0)
        tan_t = np.tan(np.minimum(zenith_from_dolp_diffuse(np.clip(np.nan_to_num(dolp_s), 0, 1), cfg.initial_ns),
                                  np.radians(80.0)))
        gx_s = np.where(good, hard * tan_t * np.cos(phi0_s), 0.0)
        gy_s = np.where(good, hard * tan_t * np.sin(phi0_s), 0.0)
        # (a face that turns against a differently steep neighbour -- a box's ridge between a weakly
        # and a strongly polarized face -- is smoothed on its own: the strong face's slopes outweighed
        # the weak one's over the largest scale and flipped a band of it, ~290 px on a full frame)
        faces = coherent_regions(gx_s, gy_s, good, min_cells=max(16, int(FACE_MIN_SHARE * good.sum())))
        rx, ry = reference_field(gx_s, gy_s, np.where(good, dolp_reliability(dolp_s, noise=noise), 0.0),
                                 regions=faces)
        rx, ry = rx * seg_s, ry * seg_s
        # fill beyond the solved cells (nearest), then bilinear to the working grid
        _, (iy, ix) = ndimage.distance_transform_edt(~seg_s, return_indices=True)
        box = _bbox(seg)
        # (float32: only the sign of the dot product below is used), strip by strip
        rx, ry = rx[iy, ix], ry[iy, ix]
        ru_b = (np.arange(w)[box[1]] - (d - 1) / 2) / d
        for r0, r1 in _strips(box[0].start, box[0].stop):
            sb = (slice(r0, r1), box[1])
            rv_b = (np.arange(r0, r1) - (d - 1) / 2) / d
            gx = _bilinear_grid(rx, rv_b, ru_b, dtype=np.float32)
            gy = _bilinear_grid(ry, rv_b, ru_b, dtype=np.float32)
            # azimuth_candidates(aolp [+ pi/2], family="diffuse") without its (2, N) stack (the same
            # values: mod(a, 2 pi) for a in [0, 4 pi) is a or a - 2 pi, both exact)
            a_pi = (aolp[sb] + (np.pi / 2 if fam == "specular" else 0.0)) + np.pi
            cand0 = _wrap_shifted(a_pi)
            a_pi += np.pi
            cand1 = _wrap_shifted(a_pi)
            c0, s0 = _cos_sin32(cand0)
            c0 *= gx
            s0 *= gy
            c0 += s0
            np.copyto(cand0, cand1, where=c0 < 0)
            np.copyto(phi[sb], cand0, where=seg[sb])
        return res.misfit

    return one


#: joint solve's reference field: the smallest face (share of the segment's solve cells) smoothed on
#: its own (:func:`em3d_core.polarization_depth.coherent_regions`)
FACE_MIN_SHARE = 0.05


def _map_parallel(fn, items: list, *, call: bool = False) -> list:
    """:func:`em3d_core.runtime.map_parallel` of ``fn`` (of ``fn(x())`` with ``call``) over ``items``.

    For per-segment solves (each writes only its own pixels) and separate image filters; the results
    are those of the serial loop.
    """
    from em3d_core.runtime import map_parallel

    return map_parallel((lambda x: fn(x())) if call else fn, items)


def _wrap_shifted(a: np.ndarray) -> np.ndarray:
    """``np.mod(a, 2 pi) - pi`` for ``a`` in [0, 4 pi) (the same bits: the mod is ``a`` or the exact
    ``a - 2 pi``), without numpy's slow float mod."""
    two_pi = 2 * np.pi
    out = a.copy()
    np.subtract(a, two_pi, out=out, where=a >= two_pi)
    out -= np.pi
    return out


def _solve_grid(shape: tuple[int, int], b: int, d: int, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Normalized coordinates and rays of a grid ``d`` times coarser than the working grid, and its focal (px)."""
    hs, ws = shape[0] // d, shape[1] // d
    x, y, rays = _grid_rays(camera, (hs, ws), b * d)
    return x, y, rays, camera.focal_px / (b * d)


#: the relief fit's solve grid holds at most ~this many cells per segment
RELIEF_MAX_CELLS = 10000.0
#: the improved integration's solve grid holds at most ~this many cells (all segments)
INTEGRATION_MAX_CELLS = 40000.0
#: a hypothesis replaces the depth-referenced azimuth choice only if its relief misfit is below this
#: fraction of the latter's
RELIEF_DECISIVE = 0.7
#: azimuth hypotheses of the relief test: (shift of the relaxed diffuse azimuth field, family)
HYPOTHESES = ((0.0, "diffuse"), (np.pi, "diffuse"), (np.pi / 2, "specular"), (-np.pi / 2, "specular"))


def _relief_index(k: int, labels: np.ndarray, dolp: np.ndarray, phi: np.ndarray, cue: DepthCue,
                  camera: Camera, b: int, cfg: Reconstruction, *, hypotheses=HYPOTHESES,
                  s0: np.ndarray | None = None) -> tuple[float, float, str, float, bool, float]:
    """n_s of segment k by matching the integrated polarization relief to the raw cue depth.

    The relaxed azimuth field is consistent but its global sense (and the polarization family) can
    still be wrong where the coarse depth's slopes are noise; four hypotheses (diffuse, flipped,
    specular +- pi/2) are tried, each on a short n_s scan, and the one whose relief matches the cue
    depth best is kept -- a decision that uses the depth values of the whole segment rather than
    their local derivatives. The index is then fitted by :func:`em3d_core.surface_index.fit_relief_index`
    at the cue's own scale: noise-debiased DoLP, the limb band the PSF blurs (half the lobe
    separation) left out of the integration, the relief averaged over each cue window as the
    cepstrum weighs it (the squared Hann window times, with ``s0`` -- the working grid's S0 -- the
    texture energy, ~S0^2: a window across a shading gradient reads the depth of its brighter part,
    :func:`em3d_core.surface_index.window_average_matrix`), outlier windows dropped.

    Returns
    -------
    n_s (NaN when the segment has too few cue windows), the azimuth shift to apply, the family, the
    hypothesis margin (best misfit / second best, < 1), whether the cue determines n_s (its 1-sigma
    uncertainty at most ``Reconstruction.ns_max_sigma``, off the search bounds, and, with
    ``ns_min_chi2`` > 0, a chi-square rise ``(0.05 / sigma)^2`` of at least that), and that sigma.
    """
    from em3d_core.surface_index import (debias_dolp, fit_relief_index, polarization_relief, relief_misfit,
                                         window_average_matrix, window_correlation)

    nan = (float("nan"), 0.0, "diffuse", float("nan"), False, float("inf"))
    seg = (labels == k) & np.isfinite(phi) & np.isfinite(dolp)
    inside = _inside_cells(seg, cue, b)
    good = inside & cue.valid
    if good.sum() < 6:
        return nan
    d = max(int(cfg.integration_downsample), int(np.ceil(np.sqrt(seg.sum() / RELIEF_MAX_CELLS))))
    # normalized Stokes (q, u) averaged before the magnitude, then debiased for noise (the magnitude of
    # noisy components is biased up: a frontal apex would look 20-30 deg steep)
    def stokes_and_direction(bx):
        # float32(2 phi) is 2 float32(phi) exactly: the doubling in float32, on the one conversion
        p32 = np.asarray(phi[bx], dtype=np.float32)
        c2, s2 = _cos_sin32(p32 * np.float32(2))
        d32 = np.asarray(dolp[bx], dtype=np.float32)
        return (d32 * c2, d32 * s2) + _cos_sin32(p32)

    # the block means and the noise level are independent: side by side (the largest segment's fit
    # ends the stage, when the other segments' threads have finished)
    (seg_s, (qs, us, cx, cy)), noise = _map_parallel(lambda job: job(), [
        lambda: _seg_means(seg, d, stokes_and_direction), lambda: _stokes_noise(seg, dolp, phi, cfg, b, block=d)])
    seg_s = seg_s > 0.99
    dolp_s = debias_dolp(np.hypot(qs, us), noise, mask=seg_s, size=3)
    phi_s = np.arctan2(cy, cx)
    seg_s &= np.isfinite(dolp_s) & np.isfinite(phi_s)
    # the limb band within half the lobe separation is blurred with the background (DoLP far too low)
    sep = camera.calibration.lobe_separation_px if camera.calibration is not None else 0.0
    core = ndimage.binary_erosion(seg_s, iterations=max(1, int(round(0.5 * sep / (b * d)))))
    if core.sum() >= 16:
        seg_s = core
    if seg_s.sum() < 16:
        return nan
    xs, ys, rays_s, f_s = _solve_grid(labels.shape, b, d, camera)
    off = (b * d - 1) / 2
    gi, gj = np.nonzero(good)
    rv = (cue.centres_v[gi] - off) / (b * d)
    ru = (cue.centres_u[gj] - off) / (b * d)
    target = np.log(cue.depth_m[gi, gj])
    wts = np.ones(target.size)
    energy = None
    if s0 is not None:          # the texture's spectral energy scales with the squared shading
        energy = np.square(np.nan_to_num(block_mean(np.asarray(s0, np.float32), d), nan=0.0))
        energy = energy[:seg_s.shape[0], :seg_s.shape[1]]
    avg = window_average_matrix(rv, ru, seg_s.shape, window_px=cue.window_px, spacing_px=b * d,
                                cell_weights=energy)
    dolp_c = np.clip(np.nan_to_num(dolp_s), 0, 1)
    # grazing pixels (limbs) carry huge, unreliable slopes: weights from the zenith at the initial index
    make_relief = polarization_relief(
        dolp_c, np.nan_to_num(phi_s), seg_s, xs, ys, rays_s, f_s, avg,
        weights=_grazing_weights(np.cos(zenith_from_dolp_diffuse(dolp_c, cfg.initial_ns))))

    scan = np.linspace(cfg.ns_min, cfg.ns_max, 5)
    results = []
    for shift, fam in hypotheses:
        relief = make_relief(shift)
        vals = [relief_misfit(relief(n), target, wts) for n in scan]
        results.append((np.nanmin(vals) if np.any(np.isfinite(vals)) else np.inf, shift, fam, relief))
    # the depth-referenced choice (hypothesis 0) stands unless another fits clearly better: where the
    # cue's relief is within its noise all four fit alike and the test must not flip a good choice
    default = results[0]
    ranked = sorted(results, key=lambda r: r[0])
    best = ranked[0] if ranked[0][0] < RELIEF_DECISIVE * default[0] else default
    others = [r for r in results if r is not best]
    second = min(others, key=lambda r: r[0]) if others else None
    margin = (float(best[0] / second[0]) if second is not None and second[0] > 0 and np.isfinite(second[0])
              else float("nan"))
    fit = fit_relief_index(best[3], target, ns_min=cfg.ns_min, ns_max=cfg.ns_max, weights=wts,
                           correlation=window_correlation(cue.window_px, cue.stride_px),
                           sigma_max=cfg.ns_max_sigma if cfg.ns_max_sigma > 0 else float("inf"))
    determined = fit.determined and (cfg.ns_min_chi2 <= 0 or (0.05 / fit.sigma) ** 2 >= cfg.ns_min_chi2)
    return fit.n_s, best[1], best[2], margin, determined, fit.sigma


#: working grids of more pixels than this (a full frame) are segmented on 2 x 2 blocks: the watershed
#: and its edge map (both single-threaded) at a quarter of the cost
WATERSHED_BLOCK_PX = 300_000

#: improved cue rescue (:func:`_rescue_sparse_segments`): agreeing windows differ by at most this
#: (relative), and the rescue runs only where fewer than this share of the textured windows pass
RESCUE_AGREE_REL = 0.02
RESCUE_BELOW_SHARE = 0.4


def _rescue_sparse_segments(cue: DepthCue, regions: list[np.ndarray], cfg: Reconstruction) -> DepthCue:
    """The cue with, in every texture-starved segment, the windows that a neighbour confirms.

    A segment (``regions``: its cue cells) is texture-starved when fewer than
    :data:`RESCUE_BELOW_SHARE` of its textured windows pass the confidence threshold; there the one
    or two windows that pass are as likely a wrong cepstrum peak as the surface (a cardboard corner
    at 0.6 m: two windows pass, at 1.15 and 0.94 m, while five below the threshold agree on 0.60 m),
    and :func:`em3d_core.completion.rescue_agreeing` adds the windows of confidence
    ``>= cue_rescue_floor`` that agree with a neighbour. Elsewhere the threshold alone decides.
    """
    usable = (cue.texture_snr >= cfg.min_texture_snr) & np.isfinite(cue.raw_depth_m)
    rescued = rescue_agreeing(cue.raw_depth_m, cue.confidence, usable, threshold=cfg.confidence_threshold,
                              floor=cfg.cue_rescue_floor, rel_agree=RESCUE_AGREE_REL)
    depth = cue.depth_m.copy()
    for region in regions:
        if np.sum(region & cue.valid) < RESCUE_BELOW_SHARE * np.sum(region & usable):
            depth[region] = rescued[region]
    return dataclasses.replace(cue, depth_m=depth)


def _relevel(depth: np.ndarray, labels: np.ndarray, cue: DepthCue, b: int, cfg: Reconstruction) -> np.ndarray:
    """Each segment's absolute level from a (pooled) cue: its depth scaled so that the median log ratio
    of the cue windows lying on it (:func:`_prior_windows`) to the surface at their centres is zero.

    The shape (relative depth) stays that of the integration; only Eq. S23's absolute level moves.
    Segments with fewer than three such windows keep their level.
    """
    out = depth.copy()
    h, w = labels.shape
    off = (b - 1) / 2
    for k in range(1, int(labels.max()) + 1):
        seg = (labels == k) & np.isfinite(depth)
        if not seg.any():
            continue
        gi, gj, zc = _prior_windows(seg, cue, b, cfg)
        iv = np.clip(np.rint((cue.centres_v[gi] - off) / b).astype(int), 0, h - 1)
        iu = np.clip(np.rint((cue.centres_u[gj] - off) / b).astype(int), 0, w - 1)
        on = seg[iv, iu]
        if on.sum() < 3:
            continue
        shift = float(np.median(np.log(zc[on]) - np.log(depth[iv[on], iu[on]])))
        out[seg] = depth[seg] * np.exp(shift)
    return out


def _grazing_weights(cos_theta: np.ndarray) -> np.ndarray:
    """Integration weight of a normal: 1 up to 60 deg of zenith, falling linearly (in cos) to 0 at 85 deg."""
    lo, hi = np.cos(np.radians(85)), np.cos(np.radians(60))
    return np.clip((np.asarray(cos_theta) - lo) / (hi - lo), 0.0, 1.0) + 1e-3


def integrate_paper(normals: np.ndarray, completed: np.ndarray, labels: np.ndarray, solvable: np.ndarray,
                    camera: Camera, b: int) -> np.ndarray:
    """The paper's final stage: Frankot-Chellappa per segment and Eq. S23 to absolute depth.

    Parameters
    ----------
    normals : (H, W, 3) unit normals on the working grid (camera frame, toward the camera).
    completed : (H, W) completed absolute depth (m) on the same grid.
    labels : (H, W) int segment labels (0 = none); solvable : (H, W) bool pixels to integrate.
    camera : the camera file; b : int, working-grid binning (sensor pixels per grid pixel).

    Returns
    -------
    (H, W) absolute depth (m), NaN outside the solvable segments. Each segment is integrated on its
    bounding box with slopes 0 outside it; Eq. S23 scales it with the per-pixel field of view
    ``PFOV = b * pitch / image distance`` and ``PWC = 1`` and shifts it to the completed depth's mean.
    Public so the benchmark's SfP-only baseline uses exactly this stage.
    """
    depth = np.full(labels.shape, np.nan)
    pfov = b * camera.sensor.pixel_pitch_m / camera.optics.image_distance_m   # rad per working pixel
    pwc = 1.0                                                                # integration pixel width
    for k in range(1, int(labels.max()) + 1):
        seg = (labels == k) & solvable
        if not seg.any():
            continue
        rows, cols = np.nonzero(seg)
        sl = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
        p, q = slope_gradients(np.nan_to_num(normals[sl], nan=0.0) + np.array([0, 0, -1e-9]))
        inside = seg[sl]
        z_r = frankot_chellappa(np.where(inside, p * pwc, 0.0), np.where(inside, q * pwc, 0.0))
        avr = float(np.mean(z_r[inside]))
        ava = float(np.mean(completed[sl][inside]))
        z_a = (z_r - avr) * ava * pfov / pwc + ava                            # Eq. S23
        depth[sl] = np.where(inside, z_a, depth[sl])
    return depth


def _integrate_improved(normals, completed, labels, solvable, camera: Camera, b: int,
                        cfg: Reconstruction, lam: np.ndarray) -> np.ndarray:
    """Weighted least squares of log-depth gradients with the completed depth as prior."""
    d = max(1, int(cfg.integration_downsample), int(np.ceil(np.sqrt(solvable.sum() / INTEGRATION_MAX_CELLS))))
    h, w = labels.shape
    hs, ws = h // d, w // d
    if d > 1:
        # block means over the solvable pixels (one count for all maps)
        crop = (slice(0, hs * d), slice(0, ws * d))
        sol = solvable[crop]
        cnt = block_count(sol, d)
        lab_s = labels[d // 2::d, d // 2::d][:hs, :ws]
        ok_s = cnt / (d * d) > 0.99

        def mean_on_solvable(a: np.ndarray) -> np.ndarray:
            return block_mean_over(a, sol, cnt, d)

        def log_prior() -> np.ndarray:
            with np.errstate(invalid="ignore", divide="ignore"):
                return mean_on_solvable(np.log(np.where(sol, completed[crop], 1.0)))

        def purity() -> np.ndarray:
            """Block labels must be pure: 99 % of the block carries the label of its centre pixel."""
            same = labels[crop].reshape(hs, d, ws, d) == lab_s[:, None, :, None]
            return block_share(same.reshape(hs * d, ws * d), d) >= 0.99

        # the five full-grid reductions are independent: side by side
        *comps, prior_s, pure = _map_parallel(lambda job: job(), [
            *[(lambda i=i: mean_on_solvable(normals[crop][..., i])) for i in range(3)], log_prior, purity])
        n_s = np.stack(comps, axis=-1)
        n_s /= np.linalg.norm(n_s, axis=-1, keepdims=True)
        ok_s &= pure & (lab_s > 0)
    else:
        lab_s, ok_s, n_s = labels, solvable & (labels > 0), normals
        prior_s = np.log(np.where(solvable, completed, np.nan))
    cam_f = camera.focal_px / (b * d)
    cu, cv = camera.principal_point_px
    off = (b * d - 1) / 2
    us = (b * d * np.arange(ws) + off - cu) / camera.focal_px
    vs = (b * d * np.arange(hs) + off - cv) / camera.focal_px
    xs, ys = np.meshgrid(us, vs)
    nn = np.nan_to_num(n_s, nan=0.0) + np.array([0, 0, -1e-9])
    p, q = log_depth_gradients(nn, xs, ys, cam_f)
    # grazing normals (the limb of a curved object, DoLP beyond the model) carry huge, unreliable
    # slopes: full weight up to 60 deg of zenith, falling to 0 at 85 deg
    ray = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
    wts = _grazing_weights(-np.sum(nn * ray, axis=-1) / np.linalg.norm(ray, axis=-1))
    lam_s = lam[d // 2::d, d // 2::d][:hs, :ws] if d > 1 else lam
    logz = poisson_integrate(p, q, ok_s, labels=lab_s, weights=wts, prior=prior_s,
                             prior_weight=lam_s, rtol=1e-6, maxiter=300)
    if d > 1:
        # bilinear back to the working grid (fill the unsolved cells from the nearest solved one first)
        good = np.isfinite(logz)
        if not good.any():
            return np.full(labels.shape, np.nan)
        out = np.full(labels.shape, np.nan)
        rv = (np.arange(h) - (d - 1) / 2) / d
        ru = (np.arange(w) - (d - 1) / 2) / d

        def fill(k: int) -> None:
            gk = good & (lab_s == k)
            if not gk.any():
                return
            _, (iy, ix) = ndimage.distance_transform_edt(~gk, return_indices=True)
            _fill_box(out, (labels == k) & solvable, logz[iy, ix], rv, ru)

        _map_parallel(fill, list(range(1, int(labels.max()) + 1)))      # each writes its own pixels
        return np.exp(out)
    return np.exp(logz)


# ------------------------------------------------------------------------------------------ output
OUTPUT_FILES = ("depth.exr", "normals.exr", "result.json", "pointcloud.ply", "figures")


def save_result(result: ReconstructionResult, out_dir, *, force: bool = False, figures: bool = True,
                extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``depth.exr`` (Z, confidence, segment), ``normals.exr``, ``result.json``,
    ``pointcloud.ply`` and the stage figures (``figures/``) into ``out_dir``.

    The EXR files are uncompressed (lossless, like any EXR compression; ~4x faster to write than
    ZIP). They and the point cloud are written on two threads while the figures are drawn.
    Refuses to overwrite existing outputs unless ``force``. Returns the ``result.json`` content.
    """
    import json
    from concurrent.futures import ThreadPoolExecutor

    from em3d_core.io import prepare_out_dir, write_exr, write_json
    from em3d_core.pointcloud import depth_to_points, write_ply

    if result.camera is None:
        raise ValueError("result.camera is needed to place the points (set by reconstruct)")
    out = prepare_out_dir(out_dir, list(OUTPUT_FILES), force=force)
    summary = result.summary()
    if extra:
        summary.update(extra)
    attrs = {"em3d_settings": json.dumps(summary["settings"], sort_keys=True), "em3d_method": result.method,
             "em3d_binning": str(result.binning)}

    n = result.normals

    def write_maps() -> None:
        write_exr(out / "depth.exr", {"Z": result.depth, "confidence": result.confidence,
                                      "segment": result.labels.astype(np.float32)},
                  attributes=attrs, compression="none")
        write_exr(out / "normals.exr", {"N.X": n[..., 0], "N.Y": n[..., 1], "N.Z": n[..., 2]},
                  attributes=attrs, compression="none")

    def write_points() -> None:
        x, y, _ = _grid_rays(result.camera, result.depth.shape, result.binning)
        pts, ok = depth_to_points(result.depth, x, y)
        write_ply(out / "pointcloud.ply", pts, normals=np.nan_to_num(n[ok], nan=0.0),
                  comment=f"em3d reconstruct, method {result.method}, camera frame (OpenCV), metres")

    with ThreadPoolExecutor(max_workers=2) as pool:
        files = [pool.submit(write_maps), pool.submit(write_points)]
        if figures:
            from em3d_core.recon_figures import save_stage_figures
            summary["figures"] = [str(p.relative_to(out)) for p in save_stage_figures(result, out / "figures")]
        for f in files:
            f.result()
    write_json(out / "result.json", summary)
    return summary
