"""What the reconstruction accepts: a frame that fits its camera, and a user's mask on the working grid."""
from __future__ import annotations

import numpy as np

from em3d_core.camera import Camera
from em3d_core.errors import InputError
from em3d_core.polarimetry import check_raw, dark_level

__all__ = ["check_frame", "resize_mask"]


def check_frame(raw: np.ndarray, camera: Camera, *, path: str | None = None) -> None:
    """Reject frames that cannot be reconstructed, with one clear message (:class:`InputError`).

    Shape / bit depth / finiteness (:func:`em3d_core.polarimetry.check_raw`), a camera without
    calibration, a black frame (99.9th percentile within 1 % of the range above the dark level), a
    saturated one (more than half the pixels at the top code) and a constant one (every pixel the same:
    no texture, so no depth cue).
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
    if r.min() == r.max():
        raise InputError(f"the frame is constant (every pixel {r.flat[0]} counts): it holds no texture, so no "
                         "depth cue", path=path)


def resize_mask(mask: np.ndarray, shape: tuple[int, int], frame_shape: tuple[int, int], binning: int) -> np.ndarray:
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

