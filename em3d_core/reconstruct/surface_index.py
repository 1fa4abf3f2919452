"""Stage 6, the surface index n_s per segment, and the normals it gives.

"paper": Eq. S22 as the authors' released script solves it (:func:`script_surface_index`: on the cue's cells,
the summed signed zenith difference, a greedy 0.1/0.01/0.001 descent from 1.0). "paper-text": Eq. S22 per
pixel with the 0.1/0.01/0.001 grid steps. "improved": the relief test
(:func:`relief_index`) -- the polarization normals are integrated for trial indices and compared with
the raw cue depths (values, not their noisy local slopes); without the joint solve, four azimuth
hypotheses (as chosen, flipped, specular +-90 deg) are tried and replace the stage-5 choice only when
clearly better. The comparison is at the cue's scale (:func:`em3d_core.surface_index.fit_relief_index`:
squared-Hann window averages of the relief weighted by the texture energy ~S0^2, noise-debiased DoLP, the
PSF-blurred limb band left out, outlier windows dropped) and gives the index's uncertainty
``n_s_sigma``. An index the misfit does not pin (on the search bounds, too many outlier windows, apex
and limb windows inconsistent, or, with ``ns_max_sigma`` > 0, a sigma above it, or with ``ns_min_chi2``
> 0 a chi-square rise below it 0.05 away) is reported undetermined (the assumed 1.5, ``n_s_resolved``
false, material unknown) and 1.5 is used for shading. Segments too small for the relief fit fall back
to Eq. S22, weighted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from em3d_core.camera import Camera, Reconstruction
from em3d_core.continuity import block_mean
from em3d_core.depth_cue import DepthCue
from em3d_core.disambiguation import wrap_angle
from em3d_core.reconstruct.azimuth import RELIEF_DECISIVE, Azimuth
from em3d_core.reconstruct.cue import relative_precision
from em3d_core.reconstruct.grid import (bbox, cos_sin32, grid_rays, inside_cells, nearest_cells, normals_about_rays,
                                        segment_block_means, solve_grid, zenith_into)
from em3d_core.reconstruct.integration import grazing_weights
from em3d_core.runtime import map_parallel
from em3d_core.sfp import zenith_from_dolp_diffuse
from em3d_core.surface_index import (debias_dolp, descend_index, fit_relief_index, fit_surface_index, index_sensitivity,
                                     polarization_relief, relief_misfit, stokes_noise_sigma, window_average_matrix,
                                     window_correlation)

__all__ = ["HYPOTHESES", "RELIEF_MAX_CELLS", "ReliefFit", "SurfaceIndex", "debiased_dolp", "improved_surface_index",
           "paper_surface_index", "relief_index", "script_cell_dolp", "script_cell_zeniths", "script_surface_index",
           "stokes_noise"]


@dataclass(frozen=True)
class ReliefFit:
    """The relief test of one segment (:func:`relief_index`).

    n_s : the fitted index (NaN: too few cue windows); shift (rad) and family : the azimuth hypothesis
    kept (the shift to add to the stage-5 azimuth); margin : best misfit / second best (< 1);
    determined : whether the cue determines n_s (1-sigma uncertainty at most
    ``SurfaceIndexSettings.ns_max_sigma``, off the search bounds, and, with ``ns_min_chi2`` > 0, a chi-square
    rise ``(0.05 / sigma)^2`` of at least that); sigma : that 1-sigma uncertainty.
    """

    n_s: float
    shift: float
    family: str
    margin: float
    determined: bool
    sigma: float


#: the relief fit's solve grid holds at most ~this many cells per segment
RELIEF_MAX_CELLS = 10000.0


#: azimuth hypotheses of the relief test: (shift of the relaxed diffuse azimuth field, family)
HYPOTHESES = ((0.0, "diffuse"), (np.pi, "diffuse"), (np.pi / 2, "specular"), (-np.pi / 2, "specular"))


def relief_index(k: int, labels: np.ndarray, dolp: np.ndarray, phi: np.ndarray, cue: DepthCue,
                  camera: Camera, b: int, cfg: Reconstruction, *, hypotheses=HYPOTHESES,
                  s0: np.ndarray | None = None) -> ReliefFit:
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
    ReliefFit (n_s NaN when the segment has too few cue windows or solve cells).
    """
    nan = ReliefFit(float("nan"), 0.0, "diffuse", float("nan"), False, float("inf"))
    seg = (labels == k) & np.isfinite(phi) & np.isfinite(dolp)
    inside = inside_cells(seg, cue, b)
    good = inside & cue.valid
    if good.sum() < 6:
        return nan
    d = max(int(cfg.integration.integration_downsample), int(np.ceil(np.sqrt(seg.sum() / RELIEF_MAX_CELLS))))
    # normalized Stokes (q, u) averaged before the magnitude, then debiased for noise (the magnitude of
    # noisy components is biased up: a frontal apex would look 20-30 deg steep)
    def stokes_and_direction(bx):
        # float32(2 phi) is 2 float32(phi) exactly: the doubling in float32, on the one conversion
        p32 = np.asarray(phi[bx], dtype=np.float32)
        c2, s2 = cos_sin32(p32 * np.float32(2))
        d32 = np.asarray(dolp[bx], dtype=np.float32)
        return (d32 * c2, d32 * s2) + cos_sin32(p32)

    # the block means and the noise level are independent: side by side (the largest segment's fit
    # ends the stage, when the other segments' threads have finished)
    (seg_s, (qs, us, cx, cy)), noise = map_parallel(lambda job: job(), [
        lambda: segment_block_means(seg, d, stokes_and_direction), lambda: stokes_noise(seg, dolp, phi, cfg, b, block=d)])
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
    xs, ys, rays_s, f_s = solve_grid(labels.shape, b, d, camera)
    off = (b * d - 1) / 2
    gi, gj = np.nonzero(good)
    rv = (cue.centres_v[gi] - off) / (b * d)
    ru = (cue.centres_u[gj] - off) / (b * d)
    target = np.log(cue.depth_m[gi, gj])
    # a likelihood cue's windows weigh by their own log-depth variance (sigma / z)^-2; the cepstrum's alike
    wts = np.ones(target.size) if cue.sigma_m is None else relative_precision(cue, gi, gj, cue.depth_m[gi, gj])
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
        weights=grazing_weights(np.cos(zenith_from_dolp_diffuse(dolp_c, cfg.surface_index.initial_ns))))

    scan = np.linspace(cfg.surface_index.ns_min, cfg.surface_index.ns_max, 5)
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
    fit = fit_relief_index(best[3], target, ns_min=cfg.surface_index.ns_min, ns_max=cfg.surface_index.ns_max, weights=wts,
                           correlation=window_correlation(cue.window_px, cue.stride_px),
                           sigma_max=cfg.surface_index.ns_max_sigma if cfg.surface_index.ns_max_sigma > 0 else float("inf"))
    determined = fit.determined and (cfg.surface_index.ns_min_chi2 <= 0 or (0.05 / fit.sigma) ** 2 >= cfg.surface_index.ns_min_chi2)
    return ReliefFit(fit.n_s, best[1], best[2], margin, determined, fit.sigma)


def stokes_noise(seg: np.ndarray, dolp: np.ndarray, angle: np.ndarray, cfg: Reconstruction, b: int, *,
                  block: int = 1) -> float:
    """Noise per normalized Stokes component on segment ``seg`` (:func:`~em3d_core.surface_index.
    stokes_noise_sigma`), from the central (at most 512 x 512) part of its box: enough samples.
    ``angle``: the AoLP or the azimuth (the same ``cos 2a``, ``sin 2a`` up to sign)."""
    def central(sl: slice) -> slice:
        c = (sl.start + sl.stop - 1) // 2
        return slice(max(sl.start, c - 256), min(sl.stop, c + 256))

    box = tuple(central(sl) for sl in bbox(seg))
    return stokes_noise_sigma(dolp[box] * np.cos(2 * angle[box]), dolp[box] * np.sin(2 * angle[box]), seg[box],
                              smooth_px=cfg.polarimetry.stokes_sigma_px if b > 1 else 0.0, block=block)


def debiased_dolp(dolp: np.ndarray, aolp: np.ndarray, labels: np.ndarray, segments, cfg: Reconstruction,
                   b: int) -> np.ndarray:
    """The DoLP with its noise bias removed per segment (:func:`~em3d_core.surface_index.debias_dolp`,
    3 x 3 mean of DoLP^2 within the segment): a frontal surface's DoLP is mostly noise, and read as
    it is, its zenith comes out tens of degrees steep. Pixels outside the segments keep their DoLP."""
    out = np.array(dolp, dtype=np.float32, copy=True)
    for k in segments:
        seg = labels == k
        box = bbox(seg)
        if box is None:
            continue
        sigma = stokes_noise(seg, dolp, aolp, cfg, b)
        sb = seg[box]
        out[box][sb] = debias_dolp(dolp[box], sigma, mask=sb, size=3)[sb]
    return out



@dataclass
class SurfaceIndex:
    """Stage 6's result: per segment label its index ``n_s`` (the assumed ``initial_ns`` where
    ``unresolved``), its 1-sigma ``sigma`` (relief fits only) and ``families`` (family, score) after the
    relief test; on the working grid the zenith ``theta`` (rad) at that index, the final azimuth ``phi``
    and the unit ``normals`` (h, w, 3) toward the camera (NaN where either angle is missing)."""

    n_s: dict[int, float]
    sigma: dict[int, float]
    unresolved: set[int]
    families: dict[int, tuple[str, float]]
    theta: np.ndarray
    phi: np.ndarray
    normals: np.ndarray


def paper_surface_index(azimuth: Azimuth, labels: np.ndarray, dolp: np.ndarray, theta_raw: np.ndarray,
                        cue: DepthCue, camera: Camera, b: int, cfg: Reconstruction, *, rv: np.ndarray,
                        ru: np.ndarray, rays: np.ndarray | None = None) -> SurfaceIndex:
    """Eq. S22 per segment with the authors' 0.1/0.01/0.001 grid steps, on the pixels off the segments'
    borders under a valid cue window, against the completed depth's zeniths; then the normals.

    ``theta_raw``: stage 1's zeniths at ``initial_ns``; ``rv``, ``ru``: the working grid's cue-cell
    coordinates; ``rays``: the working grid's unit rays.
    """
    sc = cfg.surface_index
    usable = _s22_pixels(labels, cue, azimuth, dolp, rv, ru)
    ns: dict[int, float] = {}
    for k in sorted(azimuth.families):
        sel = (labels == k) & usable()
        nk = fit_surface_index(dolp[sel], azimuth.theta_depth[sel], ns_min=sc.ns_min, ns_max=sc.ns_max, method="grid")
        ns[k] = nk if np.isfinite(nk) else sc.initial_ns
    return _with_normals(ns, {}, set(), dict(azimuth.families), azimuth.phi.copy(), labels, dolp, dolp, theta_raw,
                         camera, b, cfg, rays)


def script_cell_zeniths(depth_cells: np.ndarray, stride_px: int, camera: Camera) -> np.ndarray:
    """Zenith (rad) of the completed depth on the cue's cell grid (gv, gu), as the script takes it: the
    depth's gradient between neighbouring cells over the cells' footprint on the object
    (``stride_px`` sensor pixels at the cell's depth), orthographic; 0 along an axis of one cell."""
    z = np.asarray(depth_cells, dtype=np.float64)
    grads = [np.gradient(z, axis=a) if z.shape[a] > 1 else np.zeros_like(z) for a in (0, 1)]
    footprint = stride_px * camera.sensor.pixel_pitch_m * z / camera.optics.image_distance_m
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.arctan(np.hypot(*grads) / footprint)


def script_cell_dolp(dolp: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The working grid's DoLP shrunk to the cue's cell grid ``shape`` (gv, gu) as the script does it,
    ``imresize(DoP, [fx, fy])``: the WHOLE grid cut into gv x gu tiles, each tile's mean (MATLAB's
    antialiased bicubic read as an area mean). The tiles are not the windows: the windows' centres
    span the frame less half a window, the tiles all of it (the script's misregistration, kept).
    NaN where a tile has no finite DoLP."""
    h, w = dolp.shape
    bv = np.round(np.linspace(0, h, shape[0] + 1)).astype(int)
    bu = np.round(np.linspace(0, w, shape[1] + 1)).astype(int)
    ok = np.isfinite(dolp)

    def tiles(a: np.ndarray) -> np.ndarray:
        return np.add.reduceat(np.add.reduceat(a, bv[:-1], axis=0), bu[:-1], axis=1)

    tot, cnt = tiles(np.where(ok, dolp, 0.0)), tiles(ok.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, tot / cnt, np.nan)


def _zeniths(dolp: np.ndarray, n: float) -> np.ndarray:
    """Diffuse zeniths (rad) of ``dolp`` at index ``n``; at ``n <= 1`` (where the script's search starts)
    pi/2: every DoLP is above that index's maximum, 0 (the limit of :func:`zenith_from_dolp_diffuse`)."""
    return np.full(dolp.shape, np.pi / 2) if n <= 1.0 + 1e-12 else zenith_from_dolp_diffuse(dolp, n)


def script_surface_index(azimuth: Azimuth, labels: np.ndarray, dolp: np.ndarray, theta_raw: np.ndarray,
                         cue: DepthCue, cells: dict, camera: Camera, b: int, cfg: Reconstruction, *,
                         rays: np.ndarray | None = None) -> SurfaceIndex:
    """Eq. S22 as the authors' released script solves it, per segment: on the cue's cell grid, over the
    segment's confident cells (``cells``: :class:`~em3d_core.reconstruct.completion.ScriptCells` per
    label), the index whose diffuse zeniths of the cells' DoLP (:func:`script_cell_dolp`) make the
    absolute value of the SUMMED signed difference to the completed depth's zeniths
    (:func:`script_cell_zeniths`) smallest, by :func:`~em3d_core.surface_index.descend_index` from
    ``paper.ns_start`` with ``paper.ns_steps``; then the normals. A segment without a confident cell
    keeps ``initial_ns``."""
    ps, sc = cfg.paper, cfg.surface_index
    d_cells = script_cell_dolp(dolp, cue.angle_rad.shape)
    ns: dict[int, float] = {}
    for k in sorted(azimuth.families):
        c = cells.get(k)
        if c is None:
            ns[k] = sc.initial_ns
            continue
        theta_d = script_cell_zeniths(c.depth_m, cue.stride_px, camera)
        sel = c.confident & np.isfinite(theta_d) & np.isfinite(d_cells)
        if not sel.any():
            ns[k] = sc.initial_ns
            continue
        d, t = np.clip(d_cells[sel], 0.0, 1.0), theta_d[sel]
        ns[k] = descend_index(lambda n: abs(float(np.sum(_zeniths(d, n) - t))), ps.ns_start, ps.ns_steps,
                              ps.ns_step_counts)
    return _with_normals(ns, {}, set(), dict(azimuth.families), azimuth.phi.copy(), labels, dolp, dolp, theta_raw,
                         camera, b, cfg, rays)


def improved_surface_index(azimuth: Azimuth, labels: np.ndarray, dolp: np.ndarray, aolp: np.ndarray,
                           theta_raw: np.ndarray, cue: DepthCue, camera: Camera, b: int, cfg: Reconstruction, *,
                           s0: np.ndarray | None, rv: np.ndarray, ru: np.ndarray) -> SurfaceIndex:
    """The relief test per segment (:func:`relief_index`; the weighted Eq. S22 where a segment is too
    small for it), with its azimuth hypotheses applied where no joint solve fixed the azimuth, and
    each index judged determined or not; then the normals (see the module docstring).

    ``theta_raw``: stage 1's zeniths at ``initial_ns``; ``s0``: the working grid's S0 (the relief fit's
    texture-energy weights); ``rv``, ``ru``: the working grid's cue-cell coordinates.
    """
    sc = cfg.surface_index
    families = dict(azimuth.families)
    phi = azimuth.phi.copy()
    # the segments' relief fits are independent: side by side, the largest (label 1) first
    members = list(families)
    fits = map_parallel(lambda k: relief_index(k, labels, dolp, azimuth.phi, cue, camera, b, cfg, s0=s0,
                                               hypotheses=HYPOTHESES[:1] if k in azimuth.joint else HYPOTHESES),
                        members)
    relief = dict(zip(members, fits))
    usable = _s22_pixels(labels, cue, azimuth, dolp, rv, ru)
    ns: dict[int, float] = {}
    sigmas: dict[int, float] = {}
    unresolved: set[int] = set()
    for k in sorted(families):
        seg = labels == k
        fit = relief[k]
        nk, sigmas[k] = fit.n_s, fit.sigma
        if np.isfinite(nk):
            if k not in azimuth.joint:       # (the joint solve already fixed the azimuth and family)
                phi[seg] = wrap_angle(phi[seg] + fit.shift)
                families[k] = (fit.family, fit.margin)
            if not fit.determined:
                unresolved.add(k)
        else:                        # too few windows on the segment: Eq. S22, weighted
            sel = seg & usable() & (dolp > cfg.polarimetry.min_dolp)
            wts = index_sensitivity(dolp[sel], sc.initial_ns)
            nk = fit_surface_index(dolp[sel], azimuth.theta_depth[sel], weights=wts, ns_min=sc.ns_min,
                                   ns_max=sc.ns_max, method="bounded", xatol=1e-4)
            if sc.ns_max_sigma > 0:     # an index without an uncertainty cannot meet the bound on it
                unresolved.add(k)
        # an index on the search bounds means the cue's relief did not determine it: use and
        # report the assumed index (the paper's initial 1.5), flagged n_s_resolved = false
        if not np.isfinite(nk) or min(nk - sc.ns_min, sc.ns_max - nk) < 0.02:
            unresolved.add(k)
        ns[k] = sc.initial_ns if k in unresolved or not np.isfinite(nk) else nk
    # optionally the zeniths from the noise-debiased DoLP (the relief fit reads it so)
    dolp_z = debiased_dolp(dolp, aolp, labels, members, cfg, b) if sc.zenith_debiased_dolp else dolp
    return _with_normals(ns, sigmas, unresolved, families, phi, labels, dolp_z, dolp, theta_raw, camera, b, cfg)


def _s22_pixels(labels: np.ndarray, cue: DepthCue, azimuth: Azimuth, dolp: np.ndarray, rv: np.ndarray,
                ru: np.ndarray):
    """A function giving the pixels usable by Eq. S22 -- off the segments' borders (2 px), under a valid
    cue window, with a depth zenith and a DoLP -- built on its first call only (where Eq. S22 runs)."""
    cache: list[np.ndarray] = []

    def usable() -> np.ndarray:
        if not cache:
            edge = (ndimage.binary_erosion(labels > 0, iterations=2) if labels.max() > 0
                    else np.zeros(labels.shape, bool))
            cue_valid_px = nearest_cells(cue.valid, rv, ru)
            cache.append(edge & cue_valid_px & np.isfinite(azimuth.theta_depth) & np.isfinite(dolp))
        return cache[0]

    return usable


def _with_normals(ns: dict[int, float], sigmas: dict[int, float], unresolved: set[int],
                  families: dict[int, tuple[str, float]], phi: np.ndarray, labels: np.ndarray, dolp_z: np.ndarray,
                  dolp: np.ndarray, theta_raw: np.ndarray, camera: Camera, b: int, cfg: Reconstruction,
                  rays: np.ndarray | None = None) -> SurfaceIndex:
    """The :class:`SurfaceIndex` of the indices ``ns``: each segment's zeniths from ``dolp_z`` at its
    index (stage 1's ``theta_raw`` where that is the initial index of the undebiased DoLP) and the
    normals of (theta, phi) about each pixel's ray (``rays``, or built strip by strip)."""
    shape = labels.shape
    theta = np.full(shape, np.nan)
    for k in sorted(ns):
        seg = labels == k
        if dolp_z is dolp and ns[k] == cfg.surface_index.initial_ns:
            np.copyto(theta, theta_raw, where=seg)      # stage 1's zeniths are those of the initial index
        else:
            zenith_into(theta, dolp_z, ns[k], seg)
    normals = normals_about_rays(theta, phi, rays if rays is not None else
                                 (lambda rows: grid_rays(camera, shape, b, rows=rows)[2]))
    have = np.isfinite(theta) & np.isfinite(phi)
    if not have.all():
        normals[~have] = np.nan
    return SurfaceIndex(ns, sigmas, unresolved, families, theta, phi, normals)
