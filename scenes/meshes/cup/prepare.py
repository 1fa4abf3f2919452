"""Make ``cup.ply`` beside this file: a plain cylindrical cup (no handle), a closed solid of revolution.

    .venv/bin/python scenes/meshes/cup/prepare.py

Profile (metres): outer radius 40 mm, height 95 mm, wall 3 mm, base 6 mm, a flat rim. Revolved about
its axis in 96 sections (trimesh.creation.revolve), then turned so that the axis is the y axis of the
scene frame with the opening toward -y (up in the image: the camera frame's y points down), centred on
its bounding box like every mesh of the scene loader. Deterministic: the same bytes on every run.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

R_OUT, HEIGHT, WALL, BASE = 0.040, 0.095, 0.003, 0.006
SECTIONS = 96


def cup_mesh() -> trimesh.Trimesh:
    """The cup, watertight, axis along y, opening toward -y, metres."""
    r_in = R_OUT - WALL
    # (radius, height) around the closed cross-section, counter-clockwise, from the axis at the bottom
    profile = np.array([[0.0, 0.0], [R_OUT, 0.0], [R_OUT, HEIGHT], [r_in, HEIGHT], [r_in, BASE], [0.0, BASE]])
    m = trimesh.creation.revolve(profile, sections=SECTIONS)       # axis along z, the bottom at z = 0
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]))   # z -> -y: opening up
    lo, hi = m.bounds
    m.apply_translation(-(lo + hi) / 2)
    return m


if __name__ == "__main__":
    mesh = cup_mesh()
    assert mesh.is_watertight and mesh.volume > 0, "the cup must be a closed solid"
    out = Path(__file__).with_name("cup.ply")
    out.write_bytes(mesh.export(file_type="ply"))
    print(f"{out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, bounds {mesh.bounds.tolist()}")
