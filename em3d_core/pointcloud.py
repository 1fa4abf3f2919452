"""Point cloud of a depth map, written as a binary little-endian PLY (no dependency beyond numpy)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from em3d_core.io import atomic_path

__all__ = ["depth_to_points", "ply_header", "write_ply"]


def depth_to_points(depth: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (N, 3) in the camera frame (metres) of the finite pixels of ``depth``, and their mask.

    ``x, y`` are the normalized image coordinates (X/Z, Y/Z) of the pixel centres: ``P = Z (x, y, 1)``.
    """
    ok = np.isfinite(depth) & (depth > 0)
    z = depth[ok]
    return np.stack([x[ok] * z, y[ok] * z, z], axis=1), ok


#: PLY property names of the vertex columns, with and without normals
_COLUMNS = ("x", "y", "z")
_NORMAL_COLUMNS = ("nx", "ny", "nz")


def ply_header(n: int, *, normals: bool, comment: str = "") -> bytes:
    """The ASCII header of a binary little-endian PLY of ``n`` float32 vertices [with normals]."""
    lines = ["ply", "format binary_little_endian 1.0"]
    if comment:
        lines += [f"comment {line}" for line in comment.splitlines()]
    lines.append(f"element vertex {n}")
    lines += [f"property float {name}" for name in _COLUMNS + (_NORMAL_COLUMNS if normals else ())]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply(path: str | Path, points: np.ndarray, *, normals: np.ndarray | None = None,
              comment: str = "") -> None:
    """Write ``points`` (N, 3) [and ``normals`` (N, 3)] as float32 binary PLY, atomically.

    The body is one (N, 3 or 6) little-endian float32 array (a vertex per row, x y z [nx ny nz]),
    written with one call.
    """
    points = np.asarray(points)
    cols = 3 if normals is None else 6
    body = np.empty((points.shape[0], cols), dtype="<f4")
    body[:, :3] = points
    if normals is not None:
        body[:, 3:] = normals
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(ply_header(points.shape[0], normals=normals is not None, comment=comment))
            fh.write(body.data)                   # C-contiguous: its bytes, without a copy
