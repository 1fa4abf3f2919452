"""Geometry of the reconstruction's grids and the per-pixel helpers every stage shares.

Grids (docs/design.md): the *working grid* is the frame at binning ``b`` (1 for the paper method's
full-resolution demosaicking, 2 for the improved method's 2 x 2 superpixels); pixel (i, j) is centred at
frame pixel ``(b i + (b - 1)/2, b j + (b - 1)/2)``. The depth cue's windows form a coarser *cell* grid
(``DepthCue.centres_v``/``centres_u``, stride ``stride_px`` sensor pixels); *solve grids* are the
working grid in ``d`` x ``d`` blocks. Coordinates are normalized image coordinates ``x = (u - cu) / f``,
``y = (v - cv) / f`` (OpenCV camera frame, x right, y down, z forward); rays are unit vectors.

Full-grid per-pixel arithmetic runs in row strips (:data:`STRIP_ROWS`: the temporaries stay in cache
and in the allocator's heap; first touches of fresh pages are expensive in the project's VMs, see
:mod:`em3d_core.runtime`), sines and cosines of float32 data in float32 (:func:`cos_sin32`).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from em3d_core.camera import Camera
from em3d_core.continuity import block_count, block_mean_over
from em3d_core.depth_cue import DepthCue
from em3d_core.runtime import map_parallel
from em3d_core.sfp import zenith_from_dolp_diffuse

__all__ = ["STRIP_ROWS", "bbox", "bilinear_grid", "cell_coords", "cell_fractions", "cos_sin32", "dolp_vector",
           "fill_box", "grid_rays", "inside_cells", "nearest_cells", "normals_about_rays", "segment_block_means",
           "solve_grid", "strips", "zenith_into"]


#: rows per strip of the full-grid per-pixel stages: their temporaries (a few MB) stay in cache and
#: in the allocator's heap (fresh pages cost ~10 us each to touch in these VMs)
STRIP_ROWS = 64


def strips(r0: int, r1: int, rows: int = STRIP_ROWS):
    """(start, stop) row ranges of at most ``rows`` rows covering [r0, r1)."""
    return ((a, min(a + rows, r1)) for a in range(r0, r1, rows))


def grid_rays(camera: Camera, shape: tuple[int, int], binning: int, *, rows: slice | None = None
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


def solve_grid(shape: tuple[int, int], b: int, d: int, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Normalized coordinates and rays of a grid ``d`` times coarser than the working grid, and its focal (px)."""
    hs, ws = shape[0] // d, shape[1] // d
    x, y, rays = grid_rays(camera, (hs, ws), b * d)
    return x, y, rays, camera.focal_px / (b * d)


def cell_coords(cue: DepthCue, shape: tuple[int, int], binning: int) -> tuple[np.ndarray, np.ndarray]:
    """Fractional depth-cue cell coordinates (rows, cols) of every working-grid pixel centre."""
    off = (binning - 1) / 2
    pv = binning * np.arange(shape[0]) + off
    pu = binning * np.arange(shape[1]) + off
    rv = (pv - cue.centres_v[0]) / cue.stride_px if cue.centres_v.size else np.zeros(shape[0])
    ru = (pu - cue.centres_u[0]) / cue.stride_px if cue.centres_u.size else np.zeros(shape[1])
    return rv, ru


def cell_fractions(mask: np.ndarray, cue: DepthCue, binning: int, frac: float) -> np.ndarray:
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


def inside_cells(seg: np.ndarray, cue: DepthCue, binning: int) -> np.ndarray:
    """(gv, gu) bool: cue windows lying on ``seg`` but for 10 %; for a pooled cue, the share is pooled
    with the spectra's weights (a window near a limb must not borrow the background's spectrum)."""
    frac = cell_fractions(seg, cue, binning, 1.0)
    if cue.pooled:
        from em3d_core.cepstrum import pool_neighbours
        frac = pool_neighbours(frac)
    return frac > 0.9


def nearest_cells(cells: np.ndarray, rv: np.ndarray, ru: np.ndarray) -> np.ndarray:
    """The value of the nearest cell at every working-grid pixel (cells (gv, gu) -> (h, w))."""
    a = np.asarray(cells)
    if a.size == 0:
        return np.zeros((rv.size, ru.size), dtype=a.dtype)
    iv = np.clip(np.rint(rv).astype(int), 0, a.shape[0] - 1)
    iu = np.clip(np.rint(ru).astype(int), 0, a.shape[1] - 1)
    return a[np.ix_(iv, iu)]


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


def bilinear_grid(a: np.ndarray, rv: np.ndarray, ru: np.ndarray, *, dtype=np.float64) -> np.ndarray:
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


def bbox(mask: np.ndarray) -> tuple[slice, slice] | None:
    """The (rows, cols) slices of the bounding box of ``mask``'s true pixels; None where it has none."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


def fill_box(out: np.ndarray, seg: np.ndarray, cells: np.ndarray, rv: np.ndarray, ru: np.ndarray) -> None:
    """``out[seg] = cells`` bilinearly at (rv, ru) (the working grid's cell coordinates), in place.

    Only the bounding box of ``seg`` is interpolated.
    """
    box = bbox(seg)
    if box is None:
        return
    c0, c1 = box[1].start, box[1].stop
    for r0, r1 in strips(box[0].start, box[0].stop):
        np.copyto(out[r0:r1, c0:c1], bilinear_grid(cells, rv[r0:r1], ru[c0:c1]), where=seg[r0:r1, c0:c1])


def segment_block_means(seg: np.ndarray, d: int, make) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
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


def cos_sin32(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of an angle map, evaluated in float32 (float32 arrays).

    numpy's float32 sin/cos are vectorized, ~15x faster than float64 on a full frame; their error
    (~1e-7) is that of the float32 AoLP/DoLP they are applied to.
    """
    a32 = np.asarray(a, dtype=np.float32)
    return np.cos(a32), np.sin(a32)


def dolp_vector(dolp: np.ndarray, aolp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(dolp cos 2 aolp, dolp sin 2 aolp)`` (float32): the normalized linear Stokes vector, whose
    block means give a coarse grid's DoLP-weighted AoLP."""
    c, s = cos_sin32(2 * np.asarray(aolp, dtype=np.float32))
    d = np.asarray(dolp, dtype=np.float32)
    c *= d
    s *= d
    return c, s


def zenith_into(theta: np.ndarray, dolp: np.ndarray, n_s: float, mask: np.ndarray | None = None) -> None:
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

    map_parallel(strip, list(strips(rows[0], rows[-1] + 1)))          # disjoint rows


def normals_about_rays(theta: np.ndarray, phi: np.ndarray, rays: np.ndarray | Callable[[slice], np.ndarray], *,
                        strip_rows: int = 64) -> np.ndarray:
    """``sfp.normals_from_angles(theta, phi, view_dirs=rays)``, NaN angles taken as 0.

    Component by component on contiguous planes, in strips of ``strip_rows`` rows (the temporaries
    stay in cache and never need fresh pages; only the (h, w, 3) output is full size), the sines
    and cosines in float32 (:func:`cos_sin32`): the same normals to ~1e-7. ``rays``: (h, w, 3)
    unit rays, or a function of a row slice giving those rows' rays (built strip by strip: no
    full-grid ray array).
    """
    out = np.empty(np.shape(theta) + (3,))

    def strip(r0: int) -> None:
        sl = slice(r0, min(r0 + strip_rows, out.shape[0]))
        _normals_strip(np.nan_to_num(theta[sl]), np.nan_to_num(phi[sl]), rays(sl) if callable(rays) else rays[sl],
                       out[sl])

    map_parallel(strip, list(range(0, out.shape[0], strip_rows)))      # disjoint rows
    return out


def _normals_strip(theta: np.ndarray, phi: np.ndarray, rays: np.ndarray, out: np.ndarray) -> None:
    """:func:`normals_about_rays` of one strip, into ``out`` (same arithmetic as sfp.ray_frame)."""
    r = [rays[..., i] for i in range(3)]
    nrm = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])          # np.linalg.norm's sum order
    dx, dy, dz = r[0] / nrm, r[1] / nrm, r[2] / nrm
    if np.any(dz <= -1 + 1e-12):
        raise ValueError("view directions must point forward (d_z > -1)")
    q = 1 / (1 + dz)
    ct, st = cos_sin32(theta)
    cp, sp = cos_sin32(phi)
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

