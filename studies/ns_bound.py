"""Lower bound on the 1-sigma uncertainty of n_s from the relief fit, given only the cue's noise.

The improved method fits the surface index n_s of a segment by matching the relief integrated from
the polarization normals (zenith from Eq. 2 with index n) to the diffraction cue's window depths
(:func:`em3d_core.reconstruct.surface_index.relief_index`, :func:`em3d_core.surface_index.fit_relief_index`).
This module asks how well that can work at best: an ideal sphere, perfect polarization (DoLP of
Eq. 2 and the azimuth exact at every cell of the solve grid, no PSF blur, no sensor noise), and
cue windows that are unbiased with independent-per-window noise ``sigma_w`` on their log depth.
The only information on n_s is then the change of the windows' relief with n, and the
Cramer-Rao bound of the Gaussian linear model (offset free) is

    ``sigma_n = sigma_w / sqrt(K_eff mean((J - mean J)^2))``,  ``J_i = d relief_i / d n``,

with ``K_eff = valid_share K / window_correlation(window_px, stride_px)`` (the overlapping windows'
variance inflation, :func:`em3d_core.surface_index.window_correlation`): exactly the Gauss-Newton
sigma that :func:`~em3d_core.surface_index.fit_relief_index` reports, evaluated at the truth with
the residual scale replaced by the cue's noise. Any real fit (DoLP noise and blur, the cue's
slope-dependent bias, outliers, the consistency split) can only do worse.

Geometry, as the reconstruction sees it (the em3d-prototype camera, whose sensor and optics are the
:class:`~em3d_core.camera.Camera` defaults: 3.45 um pixels, 55 mm lens focused at 0.78 m, focal
length 17151 px): a sphere of radius R whose nearest point is ``front_m`` away on the optical axis,
in a centred square sensor window of ``size_px`` (or the full 2448 x 2048 sensor). The working
grid is the frame binned by 2 (the improved polarimetry's superpixels); the segment is the working
pixels whose centre ray meets the sphere; the relief's solve grid is ``d`` times coarser (``d`` as
``relief_index`` picks it, :data:`em3d_core.reconstruct.surface_index.RELIEF_MAX_CELLS`), its cells those wholly
in the segment, eroded by half the DH lobe separation (the PSF-blurred limb band), and the normals
are ray-traced at the cells' centres (perspective, the pixel rays of ``solve_grid``). The cue
windows are those of the cepstrum (96 px every 48 px over the sliding 2x2 sum of the frame) that
``relief_index`` takes (``inside_cells``: at least 90 % of the window on the segment), their
relief modelled with the plain squared-Hann weights
(:func:`~em3d_core.surface_index.window_average_matrix`, no texture-energy weight), integrated with
the same grazing weights (:func:`em3d_core.reconstruct.integration.grazing_weights` at the initial index).

The default noise ``sigma_w = 0.0044`` is the simulated cue's per-window spread on the 15 mm sphere
at 0.52 m, ~2.3 mm (0.44 % of 0.52 m): the robust spread of cue minus truth window depth that
``python -m studies.ns_sphere --diagnose`` prints, quoted in README.md ("the cue's ~2.3 mm
per window ... limits the index"). ``valid_share = 0.47`` is the share of the sphere's windows with
a confident depth in those simulations; the bound scales the number of windows by it as if the
valid windows were a random subset (on real frames the voids gather where the texture is weak).

Each row also gives the relief itself (the span of the windows' true depths, apex window to the
deepest one, mm), the rms change of the windows' relief for dn = 0.01 (offset removed, mm), and
the per-window noise that would give sigma_n = 0.01: so that a reader sees why the cue carries, or
does not carry, the index.

At the defaults (0.52 m, sigma_w 0.0044, valid share 0.47) the bound is 0.28-0.69 for a 7.5 mm
sphere and 0.044-0.106 for a 15 mm one in 1024 px (n 1.4-1.8; the simulated fits report 0.05-0.14:
the fit is within ~1.3x of what the cue allows), 0.009-0.022 for a 30 mm sphere on the full sensor.
A dn of 0.01 moves the 15 mm sphere's windows by 0.02-0.05 mm rms against 2.3 mm of noise each;
0.01 there needs a cue of 0.2-0.5 mm per window. Two approximations, both checked by
tests/studies/test_ns_bound.py: the valid windows are taken as a random subset (were they the
apex-most 47 %, the bound would be ~3x larger; the limb-most, ~1.5x), and the overlap factor
``window_correlation`` is that of a plain mean, ~4 % conservative for the fit's J-weighted
combination (linearized fits of 20000 draws of overlapping-window noise).

Usage::

    python -m studies.ns_bound [--radius 0.0075 0.015 0.03] [--front 0.52] [--n 1.4 1.5 1.6 1.7 1.8]
        [--sigma-window 0.0044] [--valid-share 0.47] [--size 1024|full] [--out FILE] [--force]

A few seconds per radius on 2 cores (one sparse factorization per index, three solves).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy import ndimage

from studies.ns_sphere import FULL_H, FULL_W, centred_roi
from em3d_core.camera import Camera
from em3d_core.errors import InputError

__all__ = ["BoundSetup", "SphereCase", "BoundRow", "sphere_roi", "bound_camera", "trace_sphere",
           "sphere_case", "relief_jacobian", "index_bound", "bound_table", "format_table", "main"]

#: finite-difference step of J = d relief / d n (index units, central differences)
DN = 0.01


@dataclass(frozen=True)
class BoundSetup:
    """One bound: the sphere and what the cue delivers.

    radius_m : sphere radius (m); front_m : distance of its nearest point on the optical axis (m).
    size_px : side of the centred square sensor window (pixels, even); None = the full sensor.
    sigma_window : 1-sigma noise of each cue window's log depth (dimensionless; 0.0044 = 2.3 mm at
        0.52 m, the simulated cue, see the module docstring).
    valid_share : share of the windows on the sphere that carry a depth (0 < share <= 1).
    """

    radius_m: float = 0.015
    front_m: float = 0.52
    size_px: int | None = 1024
    sigma_window: float = 0.0044
    valid_share: float = 0.47

    def validate(self) -> None:
        """Raise :class:`InputError` naming the argument for unphysical values."""
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise InputError(f"must be a positive radius in metres, got {self.radius_m}", field="--radius")
        if not (np.isfinite(self.front_m) and self.front_m > 0):
            raise InputError(f"must be a positive distance in metres, got {self.front_m}", field="--front")
        if self.size_px is not None and (self.size_px < 96 or self.size_px % 2 or self.size_px > FULL_H):
            raise InputError(f"must be an even window side of 96-{FULL_H} px or 'full', got {self.size_px}",
                             field="--size")
        if not (np.isfinite(self.sigma_window) and self.sigma_window > 0):
            raise InputError(f"must be positive, got {self.sigma_window}", field="--sigma-window")
        if not (0 < self.valid_share <= 1):
            raise InputError(f"must be in (0, 1], got {self.valid_share}", field="--valid-share")


def sphere_roi(size_px: int | None) -> tuple[int, int, int, int]:
    """Sensor window (x, y, w, h): the centred ``size_px`` square (even origin, as
    :class:`studies.ns_sphere.SphereSetup` places it), or the full sensor for None."""
    return (0, 0, FULL_W, FULL_H) if size_px is None else centred_roi(size_px)


def bound_camera(size_px: int | None) -> Camera:
    """The em3d-prototype camera (its calibration gives the lobe separation) reading :func:`sphere_roi`."""
    from em3d_core.camera import preset_camera

    return preset_camera("em3d-prototype").with_roi(sphere_roi(size_px))


def trace_sphere(rays: np.ndarray, centre: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First intersection of unit rays from the camera centre with a sphere.

    Parameters
    ----------
    rays : (..., 3) unit view rays (camera frame, OpenCV).
    centre : (3,) sphere centre (m); radius : m.

    Returns
    -------
    hit : (...) bool; z : (...) depth (z coordinate, m; NaN where no hit); normals : (..., 3) unit
    outward normals (toward the camera on the visible cap; NaN where no hit).
    """
    c = np.asarray(centre, float)
    b = rays @ c
    disc = b * b - (c @ c - radius * radius)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), np.nan)
    p = rays * t[..., None]
    return hit, p[..., 2], (p - c) / radius


@dataclass
class SphereCase:
    """The relief model of one sphere and index, as ``relief_index`` builds it (see the module docstring).

    relief : n -> (K,) relative log depth of the integrated polarization relief at the K windows.
    log_depth : (K,) log of the true depth averaged over each window with the same weights (what an
        unbiased, noiseless cue reads; the relief at the true index matches it up to an offset and
        the integration's discretization).
    n_true : the index of the DoLP; windows : K; centres_v, centres_u : (K,) the windows' centres
    (frame pixels, row and column); cells : solve-grid cells integrated; d : the solve grid's
    coarsening of the working grid; camera, setup : what produced it.
    """

    relief: Callable[[float], np.ndarray]
    log_depth: np.ndarray
    n_true: float
    centres_v: np.ndarray
    centres_u: np.ndarray
    windows: int
    cells: int
    d: int
    camera: Camera
    setup: BoundSetup


def sphere_case(setup: BoundSetup, n_true: float) -> SphereCase:
    """Ray-trace the sphere, build its cue windows and the polarization relief model (perfect DoLP of
    Eq. 2 with index ``n_true``, exact azimuth)."""
    from em3d_core.continuity import block_mean
    from em3d_core.depth_cue import DepthCue, window_starts
    from em3d_core.reconstruct.grid import grid_rays, inside_cells, solve_grid
    from em3d_core.reconstruct.integration import grazing_weights
    from em3d_core.reconstruct.surface_index import RELIEF_MAX_CELLS
    from em3d_core.sfp import angles_from_normals, dolp_diffuse, zenith_from_dolp_diffuse
    from em3d_core.surface_index import polarization_relief, window_average_matrix

    setup.validate()
    camera = bound_camera(setup.size_px)
    cfg = camera.reconstruction
    h, w = camera.frame_shape
    b = 2                                            # the improved polarimetry's superpixels
    shape = (h // b, w // b)
    centre = np.array([0.0, 0.0, setup.front_m + setup.radius_m])
    _, _, rays_w = grid_rays(camera, shape, b)
    seg, _, _ = trace_sphere(rays_w, centre, setup.radius_m)
    if not seg.any():
        raise InputError("the sphere is not in the sensor window", field="--radius")
    # the cue's windows over the sliding 2x2 sum of the frame (centres at start + (win - 1)/2 + 0.5)
    win, stride = int(cfg.cue.window_px), int(cfg.cue.stride_px)
    cen = (win - 1) / 2 + 0.5
    cv, cu = window_starts(h - 1, win, stride) + cen, window_starts(w - 1, win, stride) + cen
    empty = np.zeros((cv.size, cu.size))
    cue = DepthCue(depth_m=empty, raw_depth_m=empty, confidence=empty, texture_snr=empty, angle_rad=empty,
                   separation_px=empty, centres_v=cv, centres_u=cu, window_px=win, stride_px=stride,
                   threshold=float(cfg.cue.confidence_threshold), pooled=False)
    gi, gj = np.nonzero(inside_cells(seg, cue, b))
    if gi.size < 6:
        raise InputError(f"only {gi.size} cue windows lie on the sphere (need 6): a larger radius or a "
                         "closer sphere", field="--radius")
    # the solve grid, its cells wholly in the segment, the limb band eroded (as relief_index)
    d = max(int(cfg.integration.integration_downsample), int(np.ceil(np.sqrt(seg.sum() / RELIEF_MAX_CELLS))))
    seg_s = block_mean(seg.astype(float), d) > 0.99
    sep = camera.calibration.lobe_separation_px if camera.calibration is not None else 0.0
    core = ndimage.binary_erosion(seg_s, iterations=max(1, int(round(0.5 * sep / (b * d)))))
    if core.sum() >= 16:
        seg_s = core
    xs, ys, rays_s, f_s = solve_grid(shape, b, d, camera)
    seg_s = seg_s[:xs.shape[0], :xs.shape[1]]
    hit_s, z_s, nrm_s = trace_sphere(rays_s, centre, setup.radius_m)
    seg_s &= hit_s
    theta, phi = angles_from_normals(np.where(hit_s[..., None], nrm_s, [0.0, 0.0, -1.0]), view_dirs=rays_s)
    dolp = np.where(seg_s, dolp_diffuse(np.clip(theta, 0.0, np.pi / 2), n_true), 0.0)
    phi = np.where(seg_s, phi, 0.0)
    off = (b * d - 1) / 2
    rv, ru = (cv[gi] - off) / (b * d), (cu[gj] - off) / (b * d)
    avg = window_average_matrix(rv, ru, seg_s.shape, window_px=win, spacing_px=b * d)
    make = polarization_relief(dolp, phi, seg_s, xs, ys, rays_s, f_s, avg,
                               weights=grazing_weights(np.cos(zenith_from_dolp_diffuse(dolp, cfg.surface_index.initial_ns))))
    # the truth the windows would read: log of the window-averaged depth, the surface extended past
    # the integrated cells by the nearest one (as the relief is)
    _, (iy, ix) = ndimage.distance_transform_edt(~seg_s, return_indices=True)
    log_depth = np.log(avg @ z_s[iy, ix].ravel())
    return SphereCase(relief=make(0.0), log_depth=log_depth, n_true=float(n_true), centres_v=cv[gi],
                      centres_u=cu[gj], windows=int(gi.size),
                      cells=int(seg_s.sum()), d=d, camera=camera, setup=setup)


def relief_jacobian(case: SphereCase, *, dn: float = DN) -> np.ndarray:
    """(K,) ``d relief_i / d n`` at the true index, by central differences ``dn`` away."""
    n = case.n_true
    return (case.relief(n + dn) - case.relief(n - dn)) / (2 * dn)


@dataclass(frozen=True)
class BoundRow:
    """One line of the table (see :func:`index_bound`)."""

    radius_m: float
    n: float
    windows: int
    windows_used: float
    k_eff: float
    relief_span_mm: float
    d_relief_rms_mm: float
    sigma_n: float
    sigma_window_for_001: float
    model_rms_mm: float
    cells: int
    solve_coarsening: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def index_bound(case: SphereCase, *, sigma_window: float | None = None, valid_share: float | None = None,
                correlation: float | None = None, dn: float = DN) -> BoundRow:
    """The Cramer-Rao bound on n_s of one case.

    ``sigma_n = sigma_w / sqrt(K_eff mean((J - mean J)^2))`` with ``K_eff = valid_share K / c``,
    ``c = window_correlation(window_px, stride_px)``; the offset is free (J's mean removed).
    ``sigma_window``, ``valid_share``: default the case's setup; ``correlation``: default ``c`` (1 =
    independent windows).

    Returns
    -------
    BoundRow: windows K, ``valid_share K``, K_eff, the span of the windows' true depths (mm), the rms
    change of the windows' depth for dn = 0.01 with the offset removed (mm), sigma_n, the per-window
    log-depth noise that would give sigma_n = 0.01, and the rms difference (mm) between the relief
    at the true index and the true window depths after the offset (the model's own error: the
    integration's discretization; it should be far below the cue's noise).
    """
    from em3d_core.surface_index import window_correlation

    s = case.setup
    sw = s.sigma_window if sigma_window is None else float(sigma_window)
    share = s.valid_share if valid_share is None else float(valid_share)
    cfg = case.camera.reconstruction
    jac = relief_jacobian(case, dn=dn)
    jc = jac - jac.mean()
    k_used = share * case.windows
    corr = window_correlation(cfg.cue.window_px, cfg.cue.stride_px) if correlation is None else float(correlation)
    k_eff = k_used / corr
    info = k_eff * float(np.mean(jc * jc))
    sigma_n = sw / np.sqrt(info) if info > 0 else float("inf")
    z = np.exp(case.log_depth)
    r0 = case.relief(case.n_true)
    resid = case.log_depth - r0
    resid -= resid.mean()
    return BoundRow(radius_m=s.radius_m, n=case.n_true, windows=case.windows, windows_used=k_used, k_eff=k_eff,
                    relief_span_mm=1e3 * float(z.max() - z.min()),
                    d_relief_rms_mm=1e3 * float(np.sqrt(np.mean((z * jc * 0.01) ** 2))),
                    sigma_n=float(sigma_n), sigma_window_for_001=float(sw * 0.01 / sigma_n),
                    model_rms_mm=1e3 * float(np.sqrt(np.mean((z * resid) ** 2))), cells=case.cells,
                    solve_coarsening=case.d)


def bound_table(radii: list[float], indices: list[float], *, front_m: float = 0.52,
                size_px: int | None = 1024, sigma_window: float = 0.0044, valid_share: float = 0.47) -> list[BoundRow]:
    """:func:`index_bound` for every radius and index, in the window ``size_px`` (None = full sensor)."""
    rows = []
    for r in radii:
        setup = BoundSetup(radius_m=r, front_m=front_m, size_px=size_px,
                           sigma_window=sigma_window, valid_share=valid_share)
        for n in indices:
            rows.append(index_bound(sphere_case(setup, n)))
    return rows


def format_table(rows: list[BoundRow], *, sigma_window: float, front_m: float) -> str:
    """The rows as a fixed-width table for people (mm, index units)."""
    head = (f"sigma_w {sigma_window:.4f} (log depth; {1e3 * sigma_window * front_m:.2f} mm at {front_m} m), "
            "K_eff = valid share x K / window correlation\n"
            " radius mm     n      K   K_eff  span mm  d-relief/0.01 mm  sigma_n  sigma_w for 0.01")
    lines = [head]
    for r in rows:
        lines.append(f"{1e3 * r.radius_m:9.1f}  {r.n:4.2f}  {r.windows:5d}  {r.k_eff:6.1f}  {r.relief_span_mm:7.2f}"
                     f"  {r.d_relief_rms_mm:16.4f}  {r.sigma_n:7.4f}  {r.sigma_window_for_001:16.5f}")
    return "\n".join(lines)


def _size(text: str) -> int | None:
    if text.strip().lower() == "full":
        return None
    try:
        return int(text)
    except ValueError:
        raise InputError(f"must be a window side in pixels or 'full', got {text!r}", field="--size") from None


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are InputErrors (one line, exit status 2, as every other error here)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError(message)


def main(argv: list[str] | None = None) -> int:
    ap = _Parser(prog="python -m studies.ns_bound", description=__doc__.splitlines()[0])
    ap.add_argument("--radius", type=float, nargs="+", default=[0.0075, 0.015, 0.03], help="sphere radii (m)")
    ap.add_argument("--front", type=float, default=0.52, help="distance of the nearest point (m)")
    ap.add_argument("--n", type=float, nargs="+", default=[1.4, 1.5, 1.6, 1.7, 1.8], help="true indices")
    ap.add_argument("--sigma-window", type=float, default=0.0044, help="cue noise per window (log depth)")
    ap.add_argument("--valid-share", type=float, default=0.47, help="share of the windows with a depth")
    ap.add_argument("--size", default="1024", help="sensor window side (px) or 'full'")
    ap.add_argument("--out", type=Path, default=None, help="write the table and settings as JSON")
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    try:
        a = ap.parse_args(argv)
        size = _size(a.size)
        for n in a.n:
            if not (np.isfinite(n) and 1.0 < n < 3.0):
                raise InputError(f"indices must lie in (1, 3), got {n}", field="--n")
        if a.out is not None and a.out.exists() and not a.force:
            raise InputError("exists; pass --force to replace it", path=a.out)
        if a.out is not None and a.out.is_dir():
            raise InputError("is a directory; --out names a JSON file", path=a.out)
        rows = bound_table(a.radius, a.n, front_m=a.front, size_px=size,
                           sigma_window=a.sigma_window, valid_share=a.valid_share)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(rows, sigma_window=a.sigma_window, front_m=a.front))
    if a.out is not None:
        from em3d_core.io import write_json
        from em3d_core.surface_index import window_correlation

        cfg = bound_camera(size).reconstruction
        write_json(a.out, {
            "settings": {"radius_m": a.radius, "front_m": a.front, "n": a.n, "sigma_window": a.sigma_window,
                         "valid_share": a.valid_share, "size_px": size if size is not None else "full",
                         "window_px": cfg.cue.window_px, "stride_px": cfg.cue.stride_px,
                         "window_correlation": window_correlation(cfg.cue.window_px, cfg.cue.stride_px),
                         "dn": DN, "binning": 2, "camera": "em3d-prototype",
                         "weights": "plain squared Hann (no texture energy)"},
            "rows": [r.to_dict() for r in rows]})
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
