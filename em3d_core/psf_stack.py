"""The PSF stack: depth-dependent DH kernels on a depth grid uniform in 1/z, and its file format."""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from em3d_core.camera import Camera


@dataclass(frozen=True)
class PSFStack:
    """Depth-dependent, polychromatic, pixel-integrated PSF kernels.

    Attributes
    ----------
    depths_m : (K,) ndarray, metres, strictly increasing; uniform in 1/z.
    psf : (K, H, W) ndarray of float64, each kernel sums to 1; the optical axis (geometric image point)
        falls on pixel (H // 2, W // 2). ``psf[k]`` is the image of a point at depth ``depths_m[k]``.
    pixel_pitch_m : float, sensor pixel pitch (m) of the kernels' sampling.
    wavelengths_m : (M,) ndarray, the spectral samples integrated over (m).
    key : str, the cache key of the optics that made it (:func:`em3d_sim.optics.build_psf_stack`);
        empty when unknown (e.g. a stack read from a user's file).
    """

    depths_m: np.ndarray
    psf: np.ndarray
    pixel_pitch_m: float
    wavelengths_m: np.ndarray
    key: str = ""

    def interpolation_weights(self, z_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Neighbouring kernel indices and weights for depths ``z_m``, linear in 1/z.

        Returns
        -------
        k0, k1 : int ndarrays shaped like ``z_m``, kernel indices (``k1 = k0 + 1``).
        t : float ndarray, weight of ``k1`` (``1 - t`` of ``k0``). Depths outside the grid clamp to
            the end kernels.
        """
        inv = 1.0 / np.asarray(self.depths_m, dtype=float)       # decreasing with k
        x = 1.0 / np.asarray(z_m, dtype=float)
        # position on the (increasing) -inv axis
        k0 = np.clip(np.searchsorted(-inv, -x, side="right") - 1, 0, len(inv) - 2)
        t = np.clip((inv[k0] - x) / (inv[k0] - inv[k0 + 1]), 0.0, 1.0)
        return k0, k0 + 1, t

    def kernel_at(self, z_m: float) -> np.ndarray:
        """PSF (H, W) at depth ``z_m`` (m), linearly interpolated in 1/z between the neighbouring
        kernels (clamped to the end kernels outside the grid); sums to 1."""
        k0, k1, t = self.interpolation_weights(float(z_m))
        k = (1.0 - float(t)) * self.psf[int(k0)] + float(t) * self.psf[int(k1)]
        return k / k.sum()

    def kernels_at(self, z_m: np.ndarray) -> np.ndarray:
        """PSFs (N, H, W) at depths ``z_m`` (N,) (m), as :meth:`kernel_at` for each."""
        k0, k1, t = self.interpolation_weights(np.atleast_1d(np.asarray(z_m, dtype=float)))
        k = (1.0 - t)[:, None, None] * self.psf[k0] + t[:, None, None] * self.psf[k1]
        return k / k.sum(axis=(1, 2), keepdims=True)

    def save(self, path: str | Path) -> None:
        """Write ``psf_stack.npz`` (arrays ``depths_m``, ``psf``, ``pixel_pitch_m``, ``wavelengths_m``;
        ``key`` too when set)."""
        from em3d_core.io import atomic_path

        extra = {"key": np.str_(self.key)} if self.key else {}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, depths_m=self.depths_m, psf=self.psf,
                                    pixel_pitch_m=np.float64(self.pixel_pitch_m), wavelengths_m=self.wavelengths_m,
                                    **extra)

    @classmethod
    def load(cls, path: str | Path) -> "PSFStack":
        """Read a stack written by :meth:`save`."""
        with np.load(path) as z:
            return cls(depths_m=z["depths_m"], psf=z["psf"], pixel_pitch_m=float(z["pixel_pitch_m"]),
                       wavelengths_m=z["wavelengths_m"], key=str(z["key"]) if "key" in z.files else "")


def read_psf_stack(path: str | Path, *, field: str | None = None) -> PSFStack:
    """A ``psf_stack.npz`` (:meth:`PSFStack.save`: ``em3d psf``'s, ``em3d psf import``'s), read once per
    file version; a missing, unreadable or malformed file is an :class:`~em3d_core.errors.InputError`
    naming it (and ``field``)."""
    from em3d_core.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError("no such PSF stack file", path=path, field=field)
    try:
        stack = _load_cached(str(path.resolve()), path.stat().st_mtime_ns)
    except (OSError, KeyError, ValueError, EOFError) as exc:
        raise InputError(f"not a PSF stack file (psf_stack.npz with depths_m, psf, pixel_pitch_m): {exc}",
                         path=path, field=field) from None
    z, psf = np.asarray(stack.depths_m, float), np.asarray(stack.psf)
    if psf.ndim != 3 or z.ndim != 1 or z.size < 2 or psf.shape[0] != z.size:
        raise InputError(f"needs (K,) depths and (K, H, W) kernels, K >= 2; got {z.shape} and {psf.shape}",
                         path=path, field=field)
    if not (np.all(np.isfinite(z)) and np.all(z > 0) and np.all(np.diff(z) > 0) and np.all(np.isfinite(psf))):
        raise InputError("depths must be positive and increasing, the kernels finite", path=path, field=field)
    return stack


def check_stack(stack: PSFStack, camera: "Camera", *, path: str | Path | None = None,
                field: str = "calibration.psf_stack") -> None:
    """Raise :class:`~em3d_core.errors.InputError` where ``stack`` does not fit ``camera``: sampled at
    another pixel pitch than the sensor's, or its depths not spanning the calibration's range."""
    from em3d_core.errors import InputError

    pitch = camera.sensor.pixel_pitch_m
    if abs(stack.pixel_pitch_m - pitch) > 1e-3 * pitch:
        raise InputError(f"sampled at {stack.pixel_pitch_m} m pixels, the sensor's are {pitch} m", path=path,
                         field=field)
    cal = camera.calibration
    z = np.asarray(stack.depths_m)
    if cal is not None and (z[0] > cal.z_min_m * (1 + 1e-6) or z[-1] < cal.z_max_m * (1 - 1e-6)):
        raise InputError(f"spans {z[0]:.3f}-{z[-1]:.3f} m, the calibration {cal.z_min_m:.3f}-{cal.z_max_m:.3f} m",
                         path=path, field=field)


def camera_psf_stack(camera: "Camera") -> PSFStack | None:
    """The PSF stack that ``camera``'s ``[calibration].psf_stack`` names (None when it names none).

    Raises :class:`~em3d_core.errors.InputError` (field ``calibration.psf_stack``) for a missing or
    unreadable file (:func:`read_psf_stack`), or a stack that does not fit the camera
    (:func:`check_stack`).
    """
    cal = camera.calibration
    if cal is None or not cal.psf_stack:
        return None
    stack = read_psf_stack(cal.psf_stack, field="calibration.psf_stack")
    check_stack(stack, camera, path=cal.psf_stack)
    return stack


@functools.lru_cache(maxsize=4)
def _load_cached(path: str, mtime_ns: int) -> PSFStack:
    return PSFStack.load(path)
