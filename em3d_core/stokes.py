"""Linear Stokes parameters, DoLP and AoLP, and the forward model of a partial polarizer.

Conventions (docs/design.md): polarizer angles and the angle of linear polarization (AoLP, phi0) are
measured in the image plane from +u (image right, camera +x) toward +v (image down, camera +y);
``S1 = I0 - I90``, ``S2 = I45 - I135``, ``S0 = (I0 + I45 + I90 + I135) / 2``,
``DoLP = sqrt(S1^2 + S2^2) / S0``, ``AoLP = atan2(S2, S1) / 2 mod pi``. Stokes arrays carry the
parameter on their leading axis: ``S[0] = S0``, ``S[1] = S1``, ``S[2] = S2`` (a fourth, S3, is
accepted and ignored where only the linear part matters).
"""
from __future__ import annotations

import numpy as np

#: the polarizer angles (rad) of the four channels, in the order every array here uses
CHANNEL_ANGLES_RAD: tuple[float, float, float, float] = (0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4)
#: the same in degrees, for people and for ``sensor.mosaic``
CHANNEL_ANGLES_DEG: tuple[int, int, int, int] = (0, 45, 90, 135)


def stokes_from_intensities(intensities: np.ndarray) -> np.ndarray:
    """Linear Stokes parameters from the four polarizer channels.

    Parameters
    ----------
    intensities : (4, ...) array_like
        Intensities behind ideal polarizers at 0, 45, 90 and 135 degrees (any unit, e.g. counts).

    Returns
    -------
    S : (3, ...) ndarray
        ``S0 = (I0 + I45 + I90 + I135) / 2``, ``S1 = I0 - I90``, ``S2 = I45 - I135``, in the unit of
        the input; float64 unless the input is float32 (kept, for speed on full frames).

    Notes
    -----
    With ideal polarizers ``I(a) = (S0 + S1 cos 2a + S2 sin 2a) / 2``, so the mean of the two
    orthogonal pairs is used for S0 (the paper's Eq. 3 uses ``I0 + I90`` only; averaging both pairs
    halves the noise variance of S0).
    """
    i = np.asarray(intensities)
    if i.shape[:1] != (4,):
        raise ValueError(f"intensities must have 4 channels on axis 0, got shape {i.shape}")
    if i.dtype != np.float32:
        i = i.astype(np.float64, copy=False)
    i0, i45, i90, i135 = i
    return np.stack([0.5 * (i0 + i45 + i90 + i135), i0 - i90, i45 - i135])


def _components(stokes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S0, S1, S2 of a (3+, ...) array or of a sequence of three arrays (not stacked: no copy)."""
    if isinstance(stokes, (tuple, list)):
        parts = [np.asarray(x) for x in stokes[:3]]
    else:
        s = np.asarray(stokes)
        parts = [s[0], s[1], s[2]]
    return tuple(p if p.dtype.kind == "f" else p.astype(np.float64) for p in parts)  # type: ignore


def dolp(stokes: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Degree of linear polarization ``sqrt(S1^2 + S2^2) / S0``, in [0, 1].

    Parameters
    ----------
    stokes : (3, ...) or (4, ...) array_like, or a sequence (S0, S1, S2) of arrays
        Stokes parameters S0, S1, S2 (, S3) on axis 0.
    out : ndarray, optional
        Where to write the result (any float type and strides; e.g. a slice of a larger map).

    Returns
    -------
    dolp : (...) ndarray, dimensionless, in [0, 1]
        0 where ``S0 <= 0`` (no light: the polarization is undefined); noise can push the ratio above
        1 on dim pixels, where it is set to 1 (the physical bound).
    """
    s0, s1, s2 = _components(stokes)
    lin = np.asarray(s1 * s1)
    lin += s2 * s2
    np.sqrt(lin, out=lin)
    s0p = np.asarray(np.maximum(s0, 0))
    np.minimum(lin, s0p, out=lin)                 # <= S0: DoLP <= 1; and 0 where S0 <= 0
    np.maximum(s0p, np.finfo(s0p.dtype).tiny, out=s0p)
    return np.divide(lin, s0p, out=lin if out is None else out)


def aolp(stokes: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Angle of linear polarization ``phi0 = atan2(S2, S1) / 2`` in [0, pi) radians.

    Parameters
    ----------
    stokes : (3, ...) or (4, ...) array_like, or a sequence (S0, S1, S2) of arrays
        Stokes parameters on axis 0.
    out : ndarray, optional
        Where to write the result (any float type and strides).

    Returns
    -------
    aolp : (...) ndarray, radians in [0, pi), measured in the image plane from +u toward +v.
        Where ``S1 = S2 = 0`` it is 0 (undefined there).

    Notes
    -----
    Computed as ``(atan2(-S2, -S1) + pi) / 2`` (range [0, pi]); adding +0.0 to S2 first turns a -0.0
    into +0.0 so that ``S2 = 0, S1 >= 0`` gives exactly 0; a value that rounding lifts to pi (true
    angle within one rounding step below pi) becomes the largest float below pi.
    """
    _, s1, s2 = _components(stokes)
    y = np.asarray(np.add(s2, 0.0))
    np.negative(y, out=y)
    a = np.asarray(np.arctan2(y, np.negative(s1)))
    a += np.pi
    a *= 0.5
    return np.minimum(a, np.nextafter(np.asarray(np.pi, dtype=a.dtype), 0), out=a if out is None else out)


def principal_transmittances(*, transmission: float, extinction_ratio: float) -> tuple[float, float]:
    """Principal intensity transmittances ``(k1, k2) = (T, T / ER)`` of a partial linear polarizer.

    Parameters
    ----------
    transmission : float
        T, intensity transmittance for light polarized along the pass axis, in (0, 1].
    extinction_ratio : float
        ER = k1 / k2 >= 1 (``inf`` for an ideal polarizer).
    """
    if not (0 < transmission <= 1):
        raise ValueError(f"transmission must be in (0, 1], got {transmission}")
    if not extinction_ratio >= 1:
        raise ValueError(f"extinction_ratio must be >= 1, got {extinction_ratio}")
    return float(transmission), float(transmission) / float(extinction_ratio)


def polarizer_intensities(stokes: np.ndarray, angles_rad: np.ndarray | tuple[float, ...] = CHANNEL_ANGLES_RAD,
                          *, transmission: float = 1.0, extinction_ratio: float = np.inf) -> np.ndarray:
    """Intensity behind partial linear polarizers at ``angles_rad`` (the sensor's forward model).

    Parameters
    ----------
    stokes : (3, ...) or (4, ...) array_like
        Incident Stokes parameters S0, S1, S2 (radiance, or any linear unit) on axis 0.
    angles_rad : (K,) array_like
        Pass-axis angles (rad) in the image plane, from +u toward +v. Default: 0, 45, 90, 135 deg.
    transmission : float
        Pass-axis intensity transmittance T = k1 (1 = ideal).
    extinction_ratio : float
        k1 / k2 (``inf`` = ideal polarizer).

    Returns
    -------
    I : (K, ...) ndarray, float64, same unit as ``stokes``.

    Notes
    -----
    A partial polarizer with principal transmittances ``k1 = T``, ``k2 = T / ER`` has the Mueller
    first row ``[(k1 + k2)/2, (k1 - k2)/2 cos 2a, (k1 - k2)/2 sin 2a]``, so
    ``I(a) = (k1 + k2)/2 S0 + (k1 - k2)/2 (S1 cos 2a + S2 sin 2a)``. With ``k1 = 1, k2 = 0`` this is
    Malus's law for the ideal polarizer, ``I(a) = (S0 + S1 cos 2a + S2 sin 2a) / 2``.

    Examples
    --------
    >>> polarizer_intensities([1.0, 1.0, 0.0], [0.0, np.pi / 2]).tolist()   # fully polarized along +u
    [1.0, 0.0]
    """
    s = np.asarray(stokes, dtype=np.float64)
    k1, k2 = principal_transmittances(transmission=transmission, extinction_ratio=extinction_ratio)
    a = np.asarray(angles_rad, dtype=np.float64).reshape((-1,) + (1,) * (s.ndim - 1))
    return 0.5 * (k1 + k2) * s[0] + 0.5 * (k1 - k2) * (s[1] * np.cos(2 * a) + s[2] * np.sin(2 * a))


def correct_extinction(stokes_measured: np.ndarray, *, transmission: float = 1.0,
                       extinction_ratio: float = np.inf) -> np.ndarray:
    """Invert :func:`polarizer_intensities`: incident Stokes from those measured behind partial polarizers.

    Parameters
    ----------
    stokes_measured : (3, ...) array_like
        :func:`stokes_from_intensities` of the four channels measured behind polarizers with
        transmission T and extinction ratio ER (at 0, 45, 90, 135 deg).
    transmission, extinction_ratio : float
        As in :func:`polarizer_intensities`.

    Returns
    -------
    S : (3, ...) ndarray
        The incident Stokes parameters: ``S0 = S0' / (k1 + k2)``, ``S1,2 = S1,2' / (k1 - k2)``.

    Notes
    -----
    From the forward model, the four-channel estimates give ``S0' = (k1 + k2) S0`` and
    ``S1' = (k1 - k2) S1``, ``S2' = (k1 - k2) S2``; the DoLP is thus reduced by the factor
    ``(ER - 1) / (ER + 1)`` and the AoLP is unchanged.
    """
    s = np.asarray(stokes_measured)
    if s.dtype != np.float32:
        s = s.astype(np.float64, copy=False)
    k1, k2 = principal_transmittances(transmission=transmission, extinction_ratio=extinction_ratio)
    if k1 == k2:
        raise ValueError("extinction_ratio 1 does not polarize: the linear Stokes part cannot be recovered")
    scale = np.array([1 / (k1 + k2), 1 / (k1 - k2), 1 / (k1 - k2)], dtype=s.dtype)
    return s[:3] * scale.reshape((3,) + (1,) * (s.ndim - 1))
