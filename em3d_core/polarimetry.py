"""Polarimetry of one raw frame: demosaic, Stokes S0/S1/S2, DoLP and AoLP, corrected for the sensor.

The pipeline (paper, Supplementary Section 5, with the extinction correction added):
dark offset removed -> demosaicked (bilinear, or Newton polynomial) -> Stokes from the four channels
-> divided by the partial-polarizer response of ``camera.sensor`` (:func:`stokes.correct_extinction`)
-> DoLP, AoLP. All maps are at full frame resolution, in the docs/design.md image frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from em3d_core import stokes as st
from em3d_core.camera import Camera
from em3d_core.demosaic import METHODS, bilinear_rows, demosaic, run_strips
from em3d_core.errors import InputError
from em3d_core.mosaic import split_mosaic


@dataclass(frozen=True)
class Polarimetry:
    """Full-resolution polarization maps of one frame, each (H, W) float64 (float32 on request).

    Attributes
    ----------
    s0, s1, s2 : Stokes parameters of the light reaching the polarizer array, in ADC counts above the
        dark level as an ideal (lossless, fully extinguishing) polarizer pair would see them.
    dolp : degree of linear polarization, in [0, 1] (0 where ``s0 <= 0``).
    aolp : angle of linear polarization phi0, radians in [0, pi), from +u toward +v.
    method : the demosaicking method used.
    """

    s0: np.ndarray
    s1: np.ndarray
    s2: np.ndarray
    dolp: np.ndarray
    aolp: np.ndarray
    method: str = "bilinear"

    @property
    def stokes(self) -> np.ndarray:
        """(3, H, W) stack of S0, S1, S2."""
        return np.stack([self.s0, self.s1, self.s2])


def check_raw(raw: np.ndarray, camera: Camera, *, path: str | None = None) -> None:
    """Check that ``raw`` is a frame of ``camera``; raise :class:`InputError` naming the field if not.

    Accepted: a 2-D array of the window's shape (``camera.frame_shape``) holding finite,
    non-negative counts not above ``2**sensor.bit_depth - 1``; or a uint8 frame (a real camera's
    8-bit mode), whatever the sensor's bit depth.
    """
    raw = np.asarray(raw)
    if raw.ndim != 2:
        raise InputError(f"expected a 2-D single-channel mosaic, got shape {raw.shape}", path=path)
    if raw.shape != camera.frame_shape:
        h, w = camera.frame_shape
        raise InputError(f"frame is {raw.shape[1]}x{raw.shape[0]} pixels but the camera window is {w}x{h}",
                         path=path, field="sensor.roi")
    if raw.dtype.kind not in "uif":
        raise InputError(f"unsupported sample type {raw.dtype}; expected counts", path=path)
    if raw.dtype.kind == "f" and not np.all(np.isfinite(raw)):
        raise InputError("contains NaN or infinite values", path=path)
    if raw.size and raw.min() < 0:
        raise InputError("contains negative values; raw counts are non-negative", path=path)
    if raw.dtype != np.uint8 and raw.size:
        top = float(raw.max())
        if top > camera.sensor.max_count:
            raise InputError(f"holds counts up to {top:g}, above 2^{camera.sensor.bit_depth} - 1 = "
                             f"{camera.sensor.max_count}: wrong bit depth for this sensor",
                             path=path, field="sensor.bit_depth")


def dark_level(raw: np.ndarray, camera: Camera) -> float:
    """The dark offset in the frame's own counts (scaled for 8-bit frames of a deeper sensor)."""
    s = camera.sensor
    if np.asarray(raw).dtype == np.uint8 and s.bit_depth > 8:
        return s.dark_offset_counts * 255.0 / s.max_count
    return float(s.dark_offset_counts)


def polarimetry(raw: np.ndarray, camera: Camera, *, method: str = "bilinear",
                dtype: type = np.float64, path: str | None = None) -> Polarimetry:
    """Stokes parameters, DoLP and AoLP of a raw mosaic frame.

    Parameters
    ----------
    raw : (H, W) array_like
        Mosaicked frame in ADC counts (uint16 holding ``sensor.bit_depth`` bits, uint8, or float
        counts), of the camera window's shape.
    camera : Camera
        Supplies ``sensor.mosaic``, ``dark_offset_counts``, ``bit_depth``, ``polarizer_transmission``
        and ``extinction_ratio``.
    method : {"bilinear", "newton", "newton_ratio"}
        Demosaicking (:mod:`em3d_core.demosaic`); ``"bilinear"`` is the paper's.
    dtype : numpy float type
        Type of the returned maps: float64 (default) or float32 (what the EXR stores; half the
        memory, faster). The bilinear path computes in float32 either way.
    path : str, optional
        Where ``raw`` came from, for error messages.

    Returns
    -------
    Polarimetry
        (H, W) maps of ``dtype``; S in counts above the dark level, corrected for the polarizers.

    Raises
    ------
    InputError
        Wrong frame shape (``sensor.roi``), counts above the bit depth (``sensor.bit_depth``),
        non-finite or negative samples, unknown method.
    """
    if method not in METHODS:
        raise InputError(f"unknown demosaicking method {method!r}; choose one of {', '.join(METHODS)}",
                         field="method")
    check_raw(raw, camera, path=path)
    sensor = camera.sensor
    dark = dark_level(raw, camera)
    k1, k2 = st.principal_transmittances(transmission=sensor.polarizer_transmission,
                                         extinction_ratio=sensor.extinction_ratio)
    if method == "bilinear":
        return _bilinear_polarimetry(np.asarray(raw), sensor.mosaic, dark, k1, k2, dtype)
    intens = demosaic(np.asarray(raw, dtype=np.float64) - dark, sensor.mosaic, method=method)
    s = st.correct_extinction(st.stokes_from_intensities(intens), transmission=sensor.polarizer_transmission,
                              extinction_ratio=sensor.extinction_ratio)
    s0, s1, s2, dolp, aolp = (m.astype(dtype, copy=False) for m in (s[0], s[1], s[2], st.dolp(s), st.aolp(s)))
    below_pi = np.nextafter(np.asarray(np.pi, dtype=aolp.dtype), 0)
    aolp = np.minimum(aolp, below_pi, out=aolp)      # a float64 angle just below pi may round up to pi
    return Polarimetry(s0, s1, s2, dolp, aolp, method=method)


_STRIP = 32   # superpixel rows per strip: the float32 temporaries of a strip stay in cache


def _bilinear_polarimetry(raw: np.ndarray, mosaic, dark: float, k1: float, k2: float,
                          dtype: type) -> Polarimetry:
    """Bilinear path, fused per strip and row parity in float32 (intensities never stored whole).

    Equal to ``stokes_from_intensities(demosaic(raw - dark, mosaic))`` corrected for the polarizers,
    to float32 rounding: the interpolation and the Stokes sums are linear, DoLP and AoLP pointwise.
    The frame is cut into strips of ``_STRIP`` superpixel rows, each read with a one-row halo (the
    bilinear support), so that every temporary stays small; strips run on up to 4 threads (disjoint
    outputs: the bytes do not depend on the strips or the threads).
    """
    h2, w2 = raw.shape[0] // 2, raw.shape[1] // 2
    out = {name: np.empty((2 * h2, 2 * w2), dtype=dtype) for name in ("s0", "s1", "s2", "dolp", "aolp")}
    c0 = np.float32(0.5 / (k1 + k2))
    c12 = np.float32(1.0 / (k1 - k2))

    def strip(i0: int) -> None:
        i1 = min(i0 + _STRIP, h2)
        lo, hi = max(i0 - 1, 0), min(i1 + 1, h2)
        core = slice(i0 - lo, i1 - lo)
        planes = split_mosaic(raw[2 * lo:2 * hi], mosaic, dtype=np.float32)
        if dark:
            planes -= np.float32(dark)
        for dy, chans in bilinear_rows(planes, mosaic):
            i_0, i_45, i_90, i_135 = (c[core] for c in chans)
            s0 = i_0 + i_45
            s0 += i_90
            s0 += i_135
            s0 *= c0
            s1 = np.subtract(i_0, i_90)
            s1 *= c12
            s2 = np.subtract(i_45, i_135)
            s2 *= c12
            rows = slice(2 * i0 + dy, 2 * i1, 2)
            out["s0"][rows], out["s1"][rows], out["s2"][rows] = s0, s1, s2
            st.dolp((s0, s1, s2), out=out["dolp"][rows])
            st.aolp((s0, s1, s2), out=out["aolp"][rows])

    run_strips(strip, range(0, h2, _STRIP))
    return Polarimetry(**out, method="bilinear")


# ----------------------------------------------------------------------------------- synthetic field
def synthetic_stokes_field(shape: tuple[int, int], *, seed: int = 0, texture_contrast: float = 0.3,
                           texture_sigma_px: float = 1.5) -> np.ndarray:
    """A known smooth-plus-textured Stokes field, for tests, benchmarks and the demo.

    Parameters
    ----------
    shape : (H, W)
    seed : int
        Seed of the texture noise (same seed, same field).
    texture_contrast : float
        Relative amplitude of the S0 texture.
    texture_sigma_px : float
        Gaussian correlation length (pixels) of the texture: the detail demosaicking must keep.

    Returns
    -------
    S : (3, H, W) float64
        S0 in [~200, ~3000] counts: a smooth shading times (1 + textured noise) with a sharp-edged
        disk; DoLP smooth in [0.1, 0.6] (rising toward a limb, like the diffuse DoLP of a sphere); AoLP
        the azimuth about the frame centre (what a sphere's diffuse polarization looks like), mod pi.
    """
    from scipy.ndimage import gaussian_filter

    h, w = shape
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cy, cx = (h - 1) / 2, (w - 1) / 2
    r = np.hypot((u - cx) / (0.5 * w), (v - cy) / (0.5 * h))
    shade = 1500 + 800 * np.cos(2 * np.pi * u / (0.9 * w)) * np.cos(2 * np.pi * v / (1.1 * h))
    tex = gaussian_filter(rng.standard_normal((h, w)), texture_sigma_px)
    tex *= texture_contrast / max(tex.std(), 1e-12)
    disk = np.hypot(u - 0.3 * w, v - 0.35 * h) < 0.12 * min(h, w)
    s0 = np.clip(shade * (1 + tex) * np.where(disk, 1.4, 1.0), 200, 3000)
    dolp = 0.1 + 0.5 * np.clip(r, 0, 1) ** 2
    aolp = np.mod(np.arctan2(v - cy, u - cx), np.pi)
    return np.stack([s0, s0 * dolp * np.cos(2 * aolp), s0 * dolp * np.sin(2 * aolp)])
