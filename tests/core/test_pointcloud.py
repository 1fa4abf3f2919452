"""Point cloud: the depth map's points in the camera frame and the binary PLY, read back by independent
readers (trimesh, and a numpy parse of the header and body written from the PLY specification)."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.pointcloud import depth_to_points, write_ply


def _depth_and_rays(rng, shape=(6, 9)):
    h, w = shape
    x, y = np.meshgrid(np.linspace(-0.3, 0.3, w), np.linspace(-0.2, 0.25, h))
    depth = rng.uniform(0.5, 1.8, shape)
    depth[1, 2] = np.nan
    depth[4, 0] = np.nan
    depth[3, 7] = 0.0            # no depth: excluded like NaN
    return depth, x, y


def _parse_ply(data: bytes) -> tuple[list[str], np.ndarray]:
    """Header lines and the (N, k) float32 body of a binary little-endian PLY with float properties only."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    n = int(next(line for line in header if line.startswith("element vertex")).split()[2])
    props = [line.split()[2] for line in header if line.startswith("property float ")]
    body = np.frombuffer(data[end:], dtype="<f4")
    assert body.size == n * len(props)
    return header, body.reshape(n, len(props))


def test_points_are_depth_times_ray_and_skip_missing_depth(rng):
    depth, x, y = _depth_and_rays(rng)
    pts, ok = depth_to_points(depth, x, y)
    assert ok.sum() == depth.size - 3 and not ok[1, 2] and not ok[4, 0] and not ok[3, 7]
    i, j = 2, 5
    k = int(np.flatnonzero(ok.ravel()).tolist().index(i * depth.shape[1] + j))
    np.testing.assert_allclose(pts[k], depth[i, j] * np.array([x[i, j], y[i, j], 1.0]))


def test_binary_ply_round_trip_with_normals(tmp_path, rng):
    depth, x, y = _depth_and_rays(rng)
    pts, ok = depth_to_points(depth, x, y)
    nrm = rng.normal(size=(ok.sum(), 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    write_ply(tmp_path / "c.ply", pts, normals=nrm, comment="camera frame\nmetres")
    header, body = _parse_ply((tmp_path / "c.ply").read_bytes())
    assert [line.split()[2] for line in header if line.startswith("property")] == ["x", "y", "z", "nx", "ny", "nz"]
    assert "comment camera frame" in header and "comment metres" in header
    np.testing.assert_array_equal(body[:, :3], pts.astype(np.float32))
    np.testing.assert_array_equal(body[:, 3:], nrm.astype(np.float32))
    assert np.isfinite(body).all()           # the NaN depths are not in the cloud

    trimesh = pytest.importorskip("trimesh")
    cloud = trimesh.load(tmp_path / "c.ply", process=False)
    np.testing.assert_array_equal(np.asarray(cloud.vertices, dtype=np.float32), pts.astype(np.float32))
    props = cloud.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(np.stack([props["nx"], props["ny"], props["nz"]], axis=1), nrm.astype(np.float32))


def test_binary_ply_without_normals_and_empty(tmp_path, rng):
    pts = rng.normal(size=(5, 3))
    write_ply(tmp_path / "p.ply", pts)
    header, body = _parse_ply((tmp_path / "p.ply").read_bytes())
    assert "element vertex 5" in header and not any("nx" in line for line in header)
    np.testing.assert_array_equal(body, pts.astype(np.float32))
    write_ply(tmp_path / "e.ply", np.empty((0, 3)), normals=np.empty((0, 3)))
    header, body = _parse_ply((tmp_path / "e.ply").read_bytes())
    assert "element vertex 0" in header and body.shape == (0, 6)
