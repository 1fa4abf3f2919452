"""Shape from polarization: zenith from DoLP (diffuse and specular models), azimuth candidates, normals.

Frames (docs/design.md): OpenCV camera frame (x right, y down, z forward); normals are unit vectors toward
the camera (visible surfaces have ``n_z < 0``); the zenith theta is the angle between the normal and
the direction to the camera; the azimuth ``phi = atan2(n_y, n_x)`` is measured in the image plane
from +u toward +v, like the AoLP.
"""
from __future__ import annotations

import numpy as np

_BISECTION_STEPS = 20   # bracket width (pi/2) / 2**20 ~ 1.5e-6 rad before Newton polishing
_TABLE_POINTS = 4097    # per branch, for one index: linear-interpolation start within ~1e-7 rad
_NEWTON_STEPS = 3


def _check_index(n: np.ndarray) -> np.ndarray:
    n = np.asarray(n, dtype=np.float64)
    if np.any(~(n > 1)):
        raise ValueError("the surface index n must be > 1 (a denser medium than air)")
    return n


# ------------------------------------------------------------------------------------------ diffuse
def dolp_diffuse(theta: np.ndarray, n: np.ndarray | float) -> np.ndarray:
    """DoLP of diffusely reflected (sub-surface scattered, refracted out) light: Eq. 2 / Eq. S15.

    Parameters
    ----------
    theta : array_like
        Zenith angle (rad) in [0, pi/2], between the normal and the direction to the camera.
    n : array_like or float
        Refractive (surface) index n_s > 1, broadcast against ``theta``.

    Returns
    -------
    dolp : ndarray, dimensionless, in [0, (n^2 - 1) / (n^2 + 1)]

    Notes
    -----
    ``DoLP = (n - 1/n)^2 sin^2 t / (2 + 2 n^2 - (n + 1/n)^2 sin^2 t + 4 cos t sqrt(n^2 - sin^2 t))``,
    increasing from 0 at normal view to ``(n^2 - 1)/(n^2 + 1)`` at grazing view.
    """
    n = _check_index(n)
    s2 = np.sin(theta) ** 2
    c = np.cos(theta)
    num = (n - 1 / n) ** 2 * s2
    den = 2 + 2 * n**2 - (n + 1 / n) ** 2 * s2 + 4 * c * np.sqrt(n**2 - s2)
    return num / den


def dolp_diffuse_max(n: np.ndarray | float) -> np.ndarray:
    """Largest diffuse DoLP (at theta = 90 deg): ``(n^2 - 1) / (n^2 + 1)``."""
    n = _check_index(n)
    return (n**2 - 1) / (n**2 + 1)


def zenith_from_dolp_diffuse(dolp: np.ndarray, n: np.ndarray | float) -> np.ndarray:
    """Invert Eq. 2 in closed form: zenith (rad) from a diffuse DoLP and a surface index.

    Parameters
    ----------
    dolp : array_like
        Degree of linear polarization in [0, 1]. Values above the model's maximum
        ``(n^2 - 1)/(n^2 + 1)`` (reached at grazing view) give pi/2; negative values give 0.
    n : array_like or float
        Surface index n_s > 1, broadcast against ``dolp``.

    Returns
    -------
    theta : ndarray, radians in [0, pi/2]

    Notes
    -----
    Write ``a = (n - 1/n)^2``, ``b = (n + 1/n)^2 = a + 4``, ``x = sin^2 theta`` and ``r`` the DoLP.
    Isolating the root in Eq. 2, ``4 r cos t sqrt(n^2 - x) = x (a + r b) - 2 r (1 + n^2)``; squaring
    gives a quadratic in x whose coefficients share the factor ``a (1 + r)``. Its discriminant
    reduces to ``64 r^2 n^2 (1 - r)/(1 + r)`` and the two roots are

        ``x = 2 r [(1 + n^2) +- 2 n sqrt((1 - r)/(1 + r))] / (a (1 + r) + 8 r)``.

    The ``+`` root is the physical one: it matches the small-angle limit ``r ~ a x / (2 (n + 1)^2)``
    and gives ``x = 1`` exactly at ``r = (n^2 - 1)/(n^2 + 1)``; the ``-`` root gives ``2 (n - 1)^2 r / a``
    near 0 and belongs to the spurious sign of the squared root. Both terms of the ``+`` root are
    positive, so there is no cancellation: the inversion is accurate to rounding over all of
    [0, pi/2).
    """
    n = _check_index(n)
    r = np.asarray(dolp, dtype=np.float64)
    r = np.clip(r, 0.0, dolp_diffuse_max(n))
    a = (n - 1 / n) ** 2
    root = np.sqrt((1 - r) / (1 + r))
    den = a * (1 + r) + 8 * r
    x = 2 * r * ((1 + n**2) + 2 * n * root) / den
    x = np.clip(x, 0.0, 1.0)
    return np.arcsin(np.sqrt(x))


# ----------------------------------------------------------------------------------------- specular
def dolp_specular(theta: np.ndarray, n: np.ndarray | float) -> np.ndarray:
    """DoLP of specularly reflected light: Eq. S14.

    Parameters
    ----------
    theta : array_like
        Zenith (= angle of incidence and reflection, rad) in [0, pi/2].
    n : array_like or float
        Refractive index n > 1.

    Returns
    -------
    dolp : ndarray in [0, 1]; 1 at the Brewster angle ``arctan(n)``, 0 at 0 and pi/2.

    Notes
    -----
    ``DoLP = 2 sin^2 t cos t sqrt(n^2 - sin^2 t) / (sin^4 t + cos^2 t (n^2 - sin^2 t))``
    (S14 with the square root taken, cos t >= 0).
    """
    n = _check_index(n)
    s2 = np.sin(theta) ** 2
    c = np.cos(theta)
    root = np.sqrt(n**2 - s2)
    return 2 * s2 * c * root / (s2**2 + c**2 * (n**2 - s2))


def brewster_angle(n: np.ndarray | float) -> np.ndarray:
    """Brewster angle ``arctan(n)`` (rad), where the specular DoLP is 1."""
    return np.arctan(_check_index(n))


def zenith_from_dolp_specular(dolp: np.ndarray, n: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Both zeniths (rad) with a given specular DoLP (Eq. S14): below and above the Brewster angle.

    Parameters
    ----------
    dolp : array_like
        Degree of linear polarization; clipped to [0, 1] (1 gives the Brewster angle twice).
    n : array_like or float
        Refractive index n > 1, broadcast against ``dolp``.

    Returns
    -------
    low : ndarray, radians in [0, arctan n]
    high : ndarray, radians in [arctan n, pi/2]

    Notes
    -----
    S14 rises monotonically from 0 at theta = 0 to 1 at the Brewster angle and falls back to 0 at
    pi/2, so each branch has one root on its bracket. With one index for all pixels (scalar n) the
    start is read from a 4097-point table of each branch (``np.interp``); with an index per pixel,
    from 20 vectorized halvings of the bracket. Either start is polished by 3 Newton steps with a
    central-difference slope, kept inside the bracket. Near the Brewster angle the slope vanishes
    and theta depends on DoLP like a square root: there DoLP noise, not the solver, limits the
    accuracy.
    """
    n = _check_index(n)
    r = np.clip(np.asarray(dolp, dtype=np.float64), 0.0, 1.0)
    if n.size == 1:
        nn = float(n.reshape(()))
        tb = float(np.arctan(nn))
        r = np.broadcast_to(r, np.broadcast_shapes(r.shape, n.shape))
        low = _tabulated_root(r, nn, 0.0, tb)
        high = _tabulated_root(r, nn, tb, np.pi / 2)
    else:
        r, n = np.broadcast_arrays(r, n)
        tb = np.arctan(n)
        low = _bracketed_root(r, n, np.zeros_like(tb), tb, rising=True)
        high = _bracketed_root(r, n, tb, np.full_like(tb, np.pi / 2), rising=False)
    unpolarized = r == 0          # the end points exactly (the slope vanishes at theta = 0)
    return np.where(unpolarized, 0.0, low), np.where(unpolarized, np.pi / 2, high)


def _tabulated_root(r: np.ndarray, n: float, lo: float, hi: float) -> np.ndarray:
    """Root of ``dolp_specular(t, n) = r`` on the monotonic branch [lo, hi], one index n."""
    grid = np.linspace(lo, hi, _TABLE_POINTS)
    f = dolp_specular(grid, n)
    if f[-1] < f[0]:                        # the falling branch: np.interp wants increasing abscissae
        grid, f = grid[::-1], f[::-1]
    t = np.interp(r, f, grid)
    return _newton_polish(t, r, n, lo, hi)


def _bracketed_root(r: np.ndarray, n: np.ndarray, lo: np.ndarray, hi: np.ndarray, *,
                    rising: bool) -> np.ndarray:
    """Root of ``dolp_specular(t, n) = r`` on [lo, hi], where the function is monotonic."""
    lo, hi = lo.copy(), hi.copy()
    sign = 1.0 if rising else -1.0
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        above = sign * (dolp_specular(mid, n) - r) > 0
        hi = np.where(above, mid, hi)
        lo = np.where(above, lo, mid)
    return _newton_polish(0.5 * (lo + hi), r, n, lo, hi)


def _newton_polish(t: np.ndarray, r: np.ndarray, n, lo, hi) -> np.ndarray:
    """A few Newton steps on ``dolp_specular(t, n) = r``, each clipped to [lo, hi]."""
    h = 1e-7
    for _ in range(_NEWTON_STEPS):
        f = dolp_specular(t, n) - r
        slope = (dolp_specular(t + h, n) - dolp_specular(t - h, n)) / (2 * h)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(np.abs(slope) > 1e-12, f / slope, 0.0)
        t = np.clip(t - step, lo, hi)
    return t


# ------------------------------------------------------------------------------------------ azimuth
def azimuth_candidates(aolp: np.ndarray, *, family: str = "diffuse") -> np.ndarray:
    """The two azimuths (rad) compatible with an AoLP.

    Parameters
    ----------
    aolp : array_like
        Angle of linear polarization phi0 (rad) in [0, pi).
    family : {"diffuse", "specular"}
        Diffuse polarization lies in the plane of incidence: ``phi in {phi0, phi0 + pi}``; specular
        polarization is perpendicular to it: ``phi in {phi0 + pi/2, phi0 - pi/2}``.

    Returns
    -------
    phi : (2, ...) ndarray, radians wrapped into [-pi, pi) (the range of ``atan2(n_y, n_x)``, whose
        +pi maps to -pi here: compare azimuths modulo 2 pi).
        ``phi[0]`` is phi0 (diffuse) or phi0 + pi/2 (specular); ``phi[1]`` is the other one, pi away.
    """
    a = np.asarray(aolp, dtype=np.float64)
    if family == "diffuse":
        first = a
    elif family == "specular":
        first = a + np.pi / 2
    else:
        raise ValueError(f"family must be 'diffuse' or 'specular', got {family!r}")
    both = np.stack([first, first + np.pi])
    return np.mod(both + np.pi, 2 * np.pi) - np.pi


# ------------------------------------------------------------------------------------------ normals
def ray_frame(view_dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal frame (e1, e2, e3) per pixel for perspective shape from polarization.

    Parameters
    ----------
    view_dirs : (..., 3) array_like
        Unit rays from the camera centre to the surface point (camera frame, ``d_z > 0``); they are
        normalized here.

    Returns
    -------
    e1, e2, e3 : (..., 3) ndarrays
        ``e3 = -d`` points toward the camera; ``e1``, ``e2`` span the plane perpendicular to the ray.

    Notes
    -----
    ``(e1, e2, -e3)`` is the image of the camera axes ``(x, y, z)`` under the smallest rotation that
    takes +z onto the ray d (Rodrigues' formula about the axis ``z x d``):
    ``e1 = (1 - dx^2/(1+dz), -dx dy/(1+dz), -dx)``, ``e2 = (-dx dy/(1+dz), 1 - dy^2/(1+dz), -dy)``.
    On the optical axis this is the camera's own x, y; off axis e1 and e2 project onto the image
    plane within second order in the ray angle of +u and +v, so the azimuth measured about the ray
    keeps the AoLP's meaning (from +u toward +v).
    """
    d = np.asarray(view_dirs, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    if np.any(dz <= -1 + 1e-12):
        raise ValueError("view directions must point forward (d_z > -1)")
    q = 1 / (1 + dz)
    e1 = np.stack([1 - dx * dx * q, -dx * dy * q, -dx], axis=-1)
    e2 = np.stack([-dx * dy * q, 1 - dy * dy * q, -dy], axis=-1)
    return e1, e2, -d


def ray_angle_from_image_angle(angle: np.ndarray, view_dirs: np.ndarray) -> np.ndarray:
    """An image-plane line angle (e.g. the AoLP) as the angle about the ray in :func:`ray_frame`.

    Parameters
    ----------
    angle : (...) array_like
        Angle (rad) of a direction in the image plane, from +u toward +v, known modulo pi (AoLP).
    view_dirs : (..., 3) array_like
        Unit rays from the camera to the surface points.

    Returns
    -------
    angle_ray : (...) ndarray, radians in [0, pi)
        The angle ``p`` of the transverse direction ``cos p e1 + sin p e2`` whose (x, y) components
        point along ``angle``: the polarization a pixel measures on the chief ray d, which a thin
        lens does not deviate. On the optical axis it equals ``angle``; off axis it differs at second
        order in the ray angle. Feed it to :func:`azimuth_candidates` and
        :func:`normals_from_angles` with the same ``view_dirs``.

    Notes
    -----
    The (x, y) part of ``cos p e1 + sin p e2`` is ``M (cos p, sin p)`` with the symmetric
    ``M = [[1 - dx^2 q, -dx dy q], [-dx dy q, 1 - dy^2 q]]``, ``q = 1/(1 + dz)``; so
    ``(cos p, sin p) ~ M^-1 (cos a, sin a)``, and ``M^-1 ~ adj(M)`` up to the positive factor det M.
    """
    a = np.asarray(angle, dtype=np.float64)
    d = np.asarray(view_dirs, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    q = 1 / (1 + dz)
    m11, m12, m22 = 1 - dx * dx * q, -dx * dy * q, 1 - dy * dy * q
    ca, sa = np.cos(a), np.sin(a)
    return np.mod(np.arctan2(-m12 * ca + m11 * sa, m22 * ca - m12 * sa), np.pi)


def normals_from_angles(theta: np.ndarray, phi: np.ndarray, *,
                        view_dirs: np.ndarray | None = None) -> np.ndarray:
    """Unit normals toward the camera from zenith and azimuth.

    Parameters
    ----------
    theta : array_like
        Zenith (rad): angle between the normal and the direction to the camera.
    phi : array_like
        Azimuth (rad), from +u toward +v (broadcast against ``theta``).
    view_dirs : (..., 3) array_like, optional
        Unit rays from the camera to each surface point (perspective). Without it the view is
        orthographic along +z: ``n = (sin t cos p, sin t sin p, -cos t)``. With it
        ``n = sin t (cos p e1 + sin p e2) + cos t e3`` in the frame of :func:`ray_frame`.

    Returns
    -------
    normals : (..., 3) ndarray, unit vectors in the OpenCV camera frame.
    """
    theta = np.asarray(theta, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
    theta, phi = np.broadcast_arrays(theta, phi)
    st, ct = np.sin(theta), np.cos(theta)
    a, b = st * np.cos(phi), st * np.sin(phi)
    if view_dirs is None:
        return np.stack([a, b, -ct], axis=-1)
    e1, e2, e3 = ray_frame(view_dirs)
    return a[..., None] * e1 + b[..., None] * e2 + ct[..., None] * e3


def angles_from_normals(normals: np.ndarray, *,
                        view_dirs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Zenith and azimuth (rad) of unit normals: the inverse of :func:`normals_from_angles`.

    Parameters
    ----------
    normals : (..., 3) array_like
        Normals in the camera frame (normalized here).
    view_dirs : (..., 3) array_like, optional
        As in :func:`normals_from_angles`.

    Returns
    -------
    theta : ndarray, radians in [0, pi] (<= pi/2 for normals facing the camera)
    phi : ndarray, radians in (-pi, pi], ``atan2`` of the components along e2 and e1 (n_y, n_x
        orthographically); 0 where theta = 0.
    """
    nv = np.asarray(normals, dtype=np.float64)
    nv = nv / np.linalg.norm(nv, axis=-1, keepdims=True)
    if view_dirs is None:
        a, b, c = nv[..., 0], nv[..., 1], -nv[..., 2]
    else:
        e1, e2, e3 = ray_frame(view_dirs)
        a, b, c = (np.sum(nv * e, axis=-1) for e in (e1, e2, e3))
    theta = np.arctan2(np.hypot(a, b), c)
    return theta, np.arctan2(b, a)
