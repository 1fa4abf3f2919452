"""Make ``face.ply`` from the ICT-FaceKit generic neutral mesh (run once; the result is committed).

Keeps the faces of the ``M_Face`` and ``M_BackHead`` material groups only (the inner mouth, teeth,
eyes, eye-blend, occlusion and eyelash strips are open or hidden surfaces), splits quads into two
triangles, drops unreferenced vertices, closes the eye and mouth openings (trimesh's hole filling, then a fan
cap on every remaining boundary loop) so the surface is watertight,
converts centimetres to metres and writes a binary PLY::

    .venv/bin/python scenes/meshes/ict-face/prepare.py /work/shared/data/meshes/ict-face/generic_neutral_mesh.obj

The mesh keeps the ICT frame (x to the face's left, y up, z out of the face); the scene file turns it
into the camera frame with ``rotation_deg``.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import trimesh

KEEP = ("M_Face", "M_BackHead")


def read_groups(path: Path, keep: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) in the file's units and triangles (M, 3) of the faces in the ``keep`` groups."""
    verts, tris, current = [], [], None
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(t) for t in line.split()[1:4]])
        elif line.startswith("usemtl"):
            current = line.split()[1]
        elif line.startswith("f ") and current in keep:
            idx = [int(t.split("/")[0]) - 1 for t in line.split()[1:]]
            tris.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))  # fan split
    return np.asarray(verts), np.asarray(tris, dtype=np.int64)


def cap_boundary_loops(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Close every boundary loop (edges used by one triangle) with a fan around the loop's centroid."""
    edges = mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)          # directed, as the faces wind
    key = np.sort(edges, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = edges[cnt[inv.ravel()] == 1]
    nxt = {int(a): int(b) for a, b in boundary}
    verts, faces, seen = [mesh.vertices], [mesh.faces], set()
    n = len(mesh.vertices)
    for start in list(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        centre = mesh.vertices[loop].mean(axis=0)
        verts.append(centre[None])
        # the cap's triangles run against the boundary's direction so the orientation stays consistent
        faces.append(np.array([[n, loop[(k + 1) % len(loop)], loop[k]] for k in range(len(loop))]))
        n += 1
    return trimesh.Trimesh(vertices=np.vstack(verts), faces=np.vstack(faces), process=True)


def main(src: str) -> None:
    v, f = read_groups(Path(src), KEEP)
    mesh = trimesh.Trimesh(vertices=v * 0.01, faces=f, process=True)  # cm -> m, merges duplicates
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fill_holes(mesh)
    mesh = cap_boundary_loops(mesh)
    trimesh.repair.fix_normals(mesh)
    out = Path(__file__).with_name("face.ply")
    mesh.export(out, file_type="ply", encoding="binary")
    print(f"{out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} triangles, "
          f"watertight={mesh.is_watertight}, bounds (m) {mesh.bounds.tolist()}")


if __name__ == "__main__":
    main(sys.argv[1])
