"""Polarization demosaicking: four full-resolution channels (0, 45, 90, 135 deg) from one mosaic frame.

Three methods:

``"bilinear"``
    What the paper uses (Supplementary Section 5): each channel is interpolated bilinearly from its
    own samples, which sit on a 2x2-periodic lattice offset by the channel's place in the superpixel.
    Borders replicate the nearest sample (the normalized-convolution result for a missing
    neighbour). Implemented on the quarter-resolution planes with slicing arithmetic.
``"newton"``
    Newton's polynomial interpolation with the polarization difference model, after
    N. Li, Y. Zhao, Q. Pan, S. G. Kong, "Demosaicking DoFP images using Newton's polynomial
    interpolation and polarization difference model", Opt. Express 27(2), 1376-1391 (2019).
    Along every row, column and diagonal of a 2x2 mosaic the channels alternate, so a 7-tap
    third-order Newton interpolator through the neighbouring channel's samples (odd offsets),
    corrected by the second differences of the centre channel (even offsets; the model that the
    difference between two channels varies slowly), estimates the neighbouring channel at each
    pixel. Stage one estimates the diagonal channel (two diagonal estimates fused by an edge
    classifier and gradient weights) and provisional horizontal/vertical ones; stage two
    re-estimates the horizontal and vertical channels along the orthogonal direction using the
    stage-one diagonal estimates and fuses both directions the same way. Vectorized (this module's
    own implementation: mirror-padded frame, float32, row strips with halos on up to 4 threads);
    ``tau = 5.8`` is the paper's classifier threshold.
``"newton_ratio"`` (the recommended better method; ``"bilinear"`` stays the default, as in the paper)
    The same interpolator applied to ``log(I + c)``: the polarization *ratio* model instead of the
    difference model (the ratio idea of colour demosaicking, D. R. Cok, "Signal processing method
    and apparatus for producing interpolated chrominance values in a sampled color image signal",
    US patent 4,642,678 (1987); R. Kimmel, "Demosaicing: image reconstruction from color CCD
    samples", IEEE Trans. Image Process. 8(9), 1221-1228 (1999)). Behind ideal polarizers
    ``I_k = S0 (1 + DoLP cos(2 a_k - 2 AoLP)) / 2``, so where the polarization varies slowly and S0
    carries the texture, the log-differences between channels are smooth even though the plain
    differences are not; the difference model of ``"newton"`` then holds exactly in the log
    domain. ``c = 0.01 * mean(I)`` (plus a tiny floor) keeps the logarithm well-conditioned on dark,
    noisy pixels and keeps the method exposure-invariant. Measured on the known smooth-plus-textured
    field (``benchmark/speed/polarimetry.py``), it beats bilinear on S0, DoLP and AoLP, whereas the
    plain ``"newton"`` beats bilinear on S0 and AoLP but not on DoLP.

All three return float64 (4, H, W) intensities at full resolution and registered: each channel's
measured samples stay at their true pixel positions, unchanged.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from em3d_core.mosaic import Mosaic, channel_index_map, channel_offsets, split_mosaic

METHODS: tuple[str, ...] = ("bilinear", "newton", "newton_ratio")

#: Newton interpolator along a line, offsets -3..3: odd offsets sample the neighbouring channel,
#: even offsets the centre channel (Li et al. 2019, their Eqs. 14-17 in simplified form).
_NEWTON_TAPS = np.array([1 / 16, -1 / 4, 7 / 16, 1 / 2, 7 / 16, -1 / 4, 1 / 16])
_TAU = 5.8
_PAD = 16   # mirror padding: wider than the zero bands the stages leave (3 per step, <= 5 steps)


def demosaic(raw: np.ndarray, mosaic: Mosaic, *, method: str = "bilinear") -> np.ndarray:
    """Full-resolution polarizer channels from a mosaic frame.

    Parameters
    ----------
    raw : (H, W) array_like
        Mosaicked frame (counts, dark offset already removed or not: the methods are linear in
        the data, up to the edge classifier of ``"newton"``), H and W even.
    mosaic : 2x2 sequence of int
        ``sensor.mosaic``: degrees at (row, col) of each superpixel.
    method : {"bilinear", "newton", "newton_ratio"}
        See the module docstring.

    Returns
    -------
    intensities : (4, H, W) ndarray of float64
        Channels at 0, 45, 90, 135 deg; ``intensities[k]`` equals ``raw`` where channel k was sampled.
    """
    raw = np.asarray(raw)
    if raw.ndim != 2 or raw.shape[0] % 2 or raw.shape[1] % 2:
        raise ValueError(f"raw must be a 2-D frame with even height and width, got shape {raw.shape}")
    if method == "bilinear":
        return bilinear(raw, mosaic)
    if method == "newton":
        return newton(raw, mosaic)
    if method == "newton_ratio":
        return newton_ratio(raw, mosaic)
    raise ValueError(f"unknown demosaicking method {method!r}; choose one of {', '.join(METHODS)}")


# ----------------------------------------------------------------------------------------- bilinear
def _half_pairs(p: np.ndarray, axis: int, first: bool, out: np.ndarray | None = None) -> np.ndarray:
    """Averages of neighbouring samples along ``axis``, as seen from the in-between pixels.

    With ``first`` the in-between pixel follows each sample (offset +1: the last one replicates
    the last sample); otherwise it precedes it (offset -1: the first replicates the first sample).
    """
    out = np.empty_like(p) if out is None else out
    a = np.moveaxis(p, axis, 0)
    o = np.moveaxis(out, axis, 0)
    if first:
        np.add(a[:-1], a[1:], out=o[:-1])
        o[:-1] *= 0.5
        o[-1] = a[-1]
    else:
        np.add(a[:-1], a[1:], out=o[1:])
        o[1:] *= 0.5
        o[0] = a[0]
    return out


def bilinear_rows(planes: np.ndarray, mosaic: Mosaic) -> list[tuple[int, list[np.ndarray]]]:
    """Bilinear channel values on the even and the odd pixel rows, at full width.

    Parameters
    ----------
    planes : (4, h, w) ndarray
        Quarter-resolution channels (:func:`~em3d_core.mosaic.split_mosaic`), any float type.
    mosaic : 2x2 sequence of int

    Returns
    -------
    list of (dy, values) : int, list of four (h, 2 w) ndarrays
        The channels (0, 45, 90, 135 deg) on the full-resolution rows ``2 i + dy``: each row is
        contiguous, so that maps built from it are written row by row (what makes the fused
        polarimetry fast).

    Notes
    -----
    For the channel sampled at offset (r, c), a row ``dy == r`` holds its samples (else it lies
    half-way between two sample rows: their average), and along the row every other pixel is a
    sample column, the rest the average of the two beside it. At the last (first) row or column
    beyond a channel's last (first) sample, the nearest sample is replicated.
    """
    offs = channel_offsets(mosaic)
    _, h, w = planes.shape
    rows: dict[int, list[np.ndarray]] = {0: [], 1: []}
    for k, (r, c) in enumerate(offs):
        p = planes[k]
        for dy in (0, 1):
            v = p if dy == r else _half_pairs(p, 0, first=(r == 0))
            full = np.empty((h, 2 * w), dtype=p.dtype)
            full[:, c::2] = v
            _half_pairs(v, 1, first=(c == 0), out=full[:, 1 - c::2])
            rows[dy].append(full)
    return [(0, rows[0]), (1, rows[1])]


def bilinear(raw: np.ndarray, mosaic: Mosaic, *, dtype: type = np.float64) -> np.ndarray:
    """Bilinear demosaicking (the paper's); see :func:`demosaic`. ``dtype`` sets the output type."""
    planes = split_mosaic(raw, mosaic, dtype=dtype)
    _, h, w = planes.shape
    out = np.empty((4, 2 * h, 2 * w), dtype=dtype)
    for dy, vals in bilinear_rows(planes, mosaic):
        out[:, dy::2] = vals
    return out


# ------------------------------------------------------------------------------------------- newton
class _Padded:
    """Arrays on a mirror-padded grid; numerics run on the inner region ``[m, size - m)`` only.

    Shifted operands are views (no copies). Each stage leaves a band of zeros at its border; with
    the padding wider than the summed supports of all stages, that band never reaches the frame.
    """

    def __init__(self, shape: tuple[int, int], margin: int):
        self.shape, self.m = shape, margin

    def at(self, a: np.ndarray, dy: int, dx: int) -> np.ndarray:
        """View of ``a`` shifted so that element [i, j] is ``a[i + dy, j + dx]`` on the inner region."""
        m, (h, w) = self.m, self.shape
        return a[m + dy:h - m + dy, m + dx:w - m + dx]

    def new(self) -> tuple[np.ndarray, np.ndarray]:
        out = np.zeros(self.shape, dtype=np.float32)
        return out, self.at(out, 0, 0)


def _line(g: _Padded, a_even: np.ndarray, a_odd: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """The Newton interpolator along direction (dy, dx): even taps from ``a_even``, odd from ``a_odd``."""
    out, o = g.new()
    t = _NEWTON_TAPS
    np.multiply(g.at(a_even, 0, 0), t[3], out=o)
    for k in (1, 2, 3):
        src = a_odd if k % 2 else a_even
        pair = g.at(src, -k * dy, -k * dx) + g.at(src, k * dy, k * dx)
        pair *= t[3 + k]
        o += pair
    return out


def _box_same_channel(g: _Padded, a: np.ndarray) -> np.ndarray:
    """Sum over the 3x3 same-channel neighbourhood (offsets -2, 0, 2 in rows and columns)."""
    rows, r = g.new()
    np.add(g.at(a, -2, 0), g.at(a, 2, 0), out=r)
    r += g.at(a, 0, 0)
    out, o = g.new()
    np.add(g.at(rows, 0, -2), g.at(rows, 0, 2), out=o)
    o += r
    return out


def _gradient(g: _Padded, a: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """Directional activity ``|a(-1) - a(+1)| + |2 a(0) - a(-2) - a(+2)|`` along (dy, dx)."""
    out, o = g.new()
    np.subtract(g.at(a, -dy, -dx), g.at(a, dy, dx), out=o)
    np.abs(o, out=o)
    second = 2 * g.at(a, 0, 0) - g.at(a, -2 * dy, -2 * dx)
    second -= g.at(a, 2 * dy, 2 * dx)
    o += np.abs(second, out=second)
    return out


def _fuse(g: _Padded, est1: np.ndarray, est2: np.ndarray, raw: np.ndarray, grad1: np.ndarray,
          grad2: np.ndarray, eps: float) -> np.ndarray:
    """Li et al.'s fusion: the edge classifier picks one estimate, else inverse-gradient weights.

    ``pha_k`` sums ``|est_k - raw|`` (the polarization difference) over the same-channel 3x3
    neighbourhood; an estimate whose difference is ``tau`` times the other's is rejected.
    """
    pha1 = _box_same_channel(g, np.abs(est1 - raw))
    pha2 = _box_same_channel(g, np.abs(est2 - raw))
    w1 = 1 / (grad1 + eps)
    w2 = 1 / (grad2 + eps)
    mixed = (w1 * est1 + w2 * est2) / (w1 + w2)
    return np.where(pha1 > _TAU * pha2, est2, np.where(pha2 > _TAU * pha1, est1, mixed))


_STRIP_ROWS = 128   # rows per strip: arrays of a few MB stay in cache and in malloc's heap


def newton(raw: np.ndarray, mosaic: Mosaic) -> np.ndarray:
    """Newton polynomial demosaicking (Li et al. 2019); see the module docstring and :func:`demosaic`.

    The frame is mirror-padded once and processed in strips of ``_STRIP_ROWS`` rows, each with its
    ``_PAD``-row halo of real (or mirrored) neighbours: the method is local, so the result is the
    same as on the whole frame at once, with far less memory traffic; strips run on up to 4 threads.
    The interpolation runs in float32 (relative rounding ~1e-7, far below any sensor noise; 2.4x
    less CPU than float64); the measured samples are returned exactly, as float64.
    """
    raw = np.asarray(raw, dtype=np.float64)
    h, w = raw.shape
    p = _PAD
    img = np.pad(raw.astype(np.float32), p, mode="reflect")   # mirror, edge not repeated: keeps the parity
    eps = 1e-7 * max(float(np.abs(raw).max()), 1.0)
    label = channel_index_map(mosaic, (h, w))
    labels = (label, np.roll(label, -1, axis=1), np.roll(label, -1, axis=0))   # own, right, below
    out = np.empty((4, h, w))

    def strip(y0: int) -> None:
        y1 = min(y0 + _STRIP_ROWS, h)
        _, horiz, vert, diag = _newton_estimates(img[y0:y1 + 2 * p], eps)
        own = raw[y0:y1]
        lab, lab_h, lab_v = (lb[y0:y1] for lb in labels)
        for k in range(4):
            out[k, y0:y1] = np.where(lab == k, own, np.where(lab_h == k, horiz, np.where(lab_v == k, vert, diag)))

    run_strips(strip, range(0, h, _STRIP_ROWS))     # even starts: strips keep the mosaic's row parity
    return out


def run_strips(work: Callable[[int], None], starts: range) -> None:
    """Call ``work(start)`` for every strip start, on up to 4 threads (numpy releases the GIL;
    :func:`em3d_core.runtime.map_parallel`, bounded by ``EM3D_THREADS`` too).

    ``work`` must write disjoint parts of its output, so that the result is independent of the
    number of threads.
    """
    from em3d_core.runtime import map_parallel, max_threads

    map_parallel(work, starts, threads=min(4, max_threads()))


def _newton_estimates(img: np.ndarray, eps: float) -> tuple[np.ndarray, ...]:
    """(own, right-neighbour, lower-neighbour, diagonal-neighbour channel) on the inner region of a
    block padded by ``_PAD`` on every side."""
    p = _PAD
    g = _Padded(img.shape, 3)              # the largest single shift of any step

    # stage one: horizontal, vertical and (fused) diagonal neighbour channels at every pixel
    est_h1 = _line(g, img, img, 0, 1)
    est_v1 = _line(g, img, img, 1, 0)
    diag = _fuse(g, _line(g, img, img, 1, 1), _line(g, img, img, 1, -1), img,
                 _gradient(g, img, 1, 1), _gradient(g, img, 1, -1), eps)

    # stage two: each orthogonal direction again, now through the stage-one diagonal estimates
    est_h2 = _line(g, img, diag, 1, 0)     # horizontal neighbour's channel, along the column
    est_v2 = _line(g, img, diag, 0, 1)     # vertical neighbour's channel, along the row
    g_h, g_v = _gradient(g, img, 0, 1), _gradient(g, img, 1, 0)
    horiz = _fuse(g, est_h1, est_h2, img, g_h, g_v, eps)
    vert = _fuse(g, est_v2, est_v1, img, g_h, g_v, eps)
    sl = (slice(p, img.shape[0] - p), slice(p, img.shape[1] - p))
    return img[sl], horiz[sl], vert[sl], diag[sl]


def newton_ratio(raw: np.ndarray, mosaic: Mosaic) -> np.ndarray:
    """Newton polynomial demosaicking under the polarization ratio model (log domain); see :func:`demosaic`.

    Negative samples (dark-subtracted noise) are treated as 0 before the logarithm; the measured
    samples are returned unchanged.
    """
    raw = np.asarray(raw, dtype=np.float64)
    pos = np.maximum(raw, 0.0)
    c = 0.01 * float(pos.mean()) + 1e-12 * max(float(pos.max()), 1.0) + 1e-300
    out = np.exp(newton(np.log(pos + c), mosaic)) - c
    label = channel_index_map(mosaic, raw.shape)
    for k in range(4):
        np.copyto(out[k], raw, where=label == k)
    return out
