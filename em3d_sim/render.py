"""Polarized rendering with Mitsuba 3: ideal Stokes images and per-pixel truth.

The integrator is ``stokes(aov(path))`` (docs/design.md): Stokes outermost, the ``aov`` integrator adding
the pixel-averaged ``position`` and shading-normal AOVs. Truth depth is the z coordinate of the
surface (the ``position`` AOV), never Mitsuba's ``depth`` AOV (a ray length from the near clip).
One extra ray per pixel, through its centre, gives the truth: the object it sees (ids stay integers
at occlusion boundaries), the z of the hit point and its shading normal, exactly. A pixel whose
pixel-averaged ``position`` AOV disagrees with its centre ray's is *mixed* (it straddles an
occlusion boundary or the silhouette) and is left out of the scoring mask.

Stokes frame: Mitsuba expresses the camera's Stokes vector with x toward image-right and y toward
image-*up*, so its AoLP runs counter-clockwise on the image; docs/design.md measures from +u toward +v
(image *down*). Mirroring y flips the sign of S2 and nothing else: :func:`mitsuba_to_design_stokes`,
applied once here (proved by tests/sim/test_render.py: on a diffuse sphere AoLP = normal azimuth).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from em3d_sim.mitsuba_scene import Window, build_scene_dict
from em3d_sim.scene import Scene

#: luminance weights that turn RGB Stokes channels into one (the spectral fallback variant; in the
#: mono variant all three channels are equal and this is the identity)
_LUMA = (0.2126, 0.7152, 0.0722)
#: a pixel is mixed when its averaged depth departs from its centre ray's by more than this fraction
MIXED_DEPTH_TOL = 2e-3


@dataclass(frozen=True)
class RenderResult:
    """Ideal images on the (padded) window.

    Attributes
    ----------
    stokes : (3, H, W) float32, S0, S1, S2 in radiance units, docs/design.md frame.
    z : (H, W) float64, metres, z of the first visible surface; inf where nothing is hit.
    normals : (H, W, 3) float64, unit shading normals toward the camera (n_z < 0); 0 where no hit.
    object_id : (H, W) int32, object id seen through the pixel centre, -1 for the background.
    mixed : (H, W) bool, pixels that straddle a depth discontinuity (left out of the mask).
    seconds : float, render wall time.
    variant : str, the Mitsuba variant used.
    """

    stokes: np.ndarray
    z: np.ndarray
    normals: np.ndarray
    object_id: np.ndarray
    mixed: np.ndarray
    seconds: float
    variant: str


def mitsuba_to_design_stokes(s: np.ndarray) -> np.ndarray:
    """Stokes (3, ...) in Mitsuba's camera frame (y up) -> docs/design.md's (y down): S2 -> -S2."""
    out = np.array(s, copy=True)
    out[2] = -out[2]
    return out


def to_mitsuba(mi: Any, d: Any) -> Any:
    """Turn the numpy placeholders of a :mod:`em3d_sim.mitsuba_scene` dict into Mitsuba objects."""
    if isinstance(d, dict):
        if d.get("type") == "em3d_mesh":
            return _mesh(mi, d)
        out = {}
        for k, v in d.items():
            if k == "to_world" and isinstance(v, np.ndarray):
                out[k] = mi.ScalarTransform4f(v.tolist())
            elif k == "to_uv" and isinstance(v, np.ndarray):
                out[k] = mi.ScalarTransform3f(v.tolist())
            elif k == "data" and isinstance(v, np.ndarray):
                out[k] = mi.TensorXf(np.ascontiguousarray(v[..., None] if v.ndim == 2 else v))
            else:
                out[k] = to_mitsuba(mi, v)
        return out
    return d


def _mesh(mi: Any, d: dict[str, Any]) -> Any:
    import drjit as dr

    v, f, n, uv = d["vertices"], d["faces"], d["normals"], d["uv"]
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(to_mitsuba(mi, d["bsdf"]))
    mesh = mi.Mesh("em3d_mesh", vertex_count=len(v), face_count=len(f), props=props,
                   has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = dr.ravel(mi.Point3f(*[mi.Float(np.ascontiguousarray(c)) for c in v.T]))
    params["faces"] = dr.ravel(mi.Vector3u(*[mi.UInt32(np.ascontiguousarray(c)) for c in f.T]))
    params["vertex_normals"] = dr.ravel(mi.Normal3f(*[mi.Float(np.ascontiguousarray(c)) for c in n.T]))
    params["vertex_texcoords"] = dr.ravel(mi.Point2f(*[mi.Float(np.ascontiguousarray(c)) for c in uv.T]))
    params.update()
    return mesh


def _channels(mi: Any, image: Any, sensor: Any) -> dict[str, np.ndarray]:
    bm = sensor.film().bitmap(raw=False)
    names = [bm.struct_()[i].name for i in range(len(bm.struct_()))]
    arr = np.asarray(image)
    return {n: arr[..., i] for i, n in enumerate(names)}


def _luma(ch: dict[str, np.ndarray], base: str) -> np.ndarray:
    if base in ch:
        return ch[base].astype(np.float64)
    parts = [ch[f"{base}.{c}"].astype(np.float64) for c in "RGB" if f"{base}.{c}" in ch]
    if len(parts) == 3:
        return sum(w * p for w, p in zip(_LUMA, parts))
    if len(parts) == 1:
        return parts[0]
    raise RuntimeError(f"render output has no {base} channel (got {sorted(ch)})")


def _centre_rays(mi: Any, mscene: Any, sensor: Any, shape: tuple[int, int], owner: dict[str, int]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Hit flag, point (H, W, 3), shading normal (H, W, 3) and object id (-1 = none) of the ray
    through every pixel centre of the (cropped) film."""
    h, w = shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    u = ((jj.ravel() + 0.5) / w).astype(np.float32)
    v = ((ii.ravel() + 0.5) / h).astype(np.float32)
    if not mi.variant().startswith("scalar"):
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(u, v), mi.Point2f(0.5, 0.5))
        si = mscene.ray_intersect(ray)
        hit = np.asarray(si.is_valid())
        p = np.asarray(si.p).T.astype(np.float64)
        n = np.asarray(si.sh_frame.n).T.astype(np.float64)
        oid = np.full(h * w, -1, np.int32)
        for sh in mscene.shapes():
            if sh.id() in owner:
                oid[np.asarray(si.shape == mi.ShapePtr(sh))] = owner[sh.id()]
    else:
        # the scalar fallback variant traces one ray per call: slow, but only where LLVM is missing
        ids = {sh.id(): owner.get(sh.id(), -1) for sh in mscene.shapes()}
        hit = np.zeros(h * w, bool)
        p = np.zeros((h * w, 3))
        n = np.zeros((h * w, 3))
        oid = np.full(h * w, -1, np.int32)
        for i in range(h * w):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(float(u[i]), float(v[i])), mi.Point2f(0.5, 0.5))
            si = mscene.ray_intersect(ray)
            if si.is_valid():
                hit[i] = True
                p[i] = np.asarray(si.p)
                n[i] = np.asarray(si.sh_frame.n)
                oid[i] = ids.get(si.shape.id(), -1)
    return hit.reshape(h, w), p.reshape(h, w, 3), n.reshape(h, w, 3), oid.reshape(h, w)


def render(scene: Scene, window: Window, *, spp: int, seed: int, threads: int | None = None) -> RenderResult:
    """Render ``scene`` through ``window`` (padded by its margin) with ``spp`` samples per pixel.

    Returns
    -------
    RenderResult on the padded window ``(h + 2 margin, w + 2 margin)``.
    """
    from em3d_sim.backend import mitsuba

    mi = mitsuba(threads=threads)
    d, owner = build_scene_dict(scene, window, spp=spp, seed=seed)
    t0 = time.perf_counter()
    mscene = mi.load_dict(to_mitsuba(mi, d))
    sensor = mscene.sensors()[0]
    image = mi.render(mscene, spp=spp, seed=seed)
    ch = _channels(mi, image, sensor)
    s_mi = np.stack([_luma(ch, "S0"), _luma(ch, "S1"), _luma(ch, "S2")])
    stokes = mitsuba_to_design_stokes(s_mi).astype(np.float32)
    pos_avg = np.stack([ch["pos.X"], ch["pos.Y"], ch["pos.Z"]], -1).astype(np.float64)

    # centre rays: object ids, depth and normal at each pixel centre
    h, w = window.padded_shape
    hit, p_c, n_c, oid = _centre_rays(mi, mscene, sensor, (h, w), owner)
    hit &= oid >= 0
    seconds = time.perf_counter() - t0

    z_c = np.where(hit, p_c[..., 2], np.inf)
    z_avg = pos_avg[..., 2]
    with np.errstate(invalid="ignore"):
        mixed = hit & ~(np.abs(z_avg - z_c) <= MIXED_DEPTH_TOL * z_c)
    # truth values are the centre ray's (exact and deterministic); the pixel average only flags
    # the pixels that straddle a depth discontinuity
    z = z_c
    n = n_c
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
    # toward the camera: the point's position is the viewing ray direction (camera at the origin)
    p_dir = np.where(hit[..., None], p_c, 0.0)
    flip = np.sum(n * p_dir, axis=-1) > 0
    n[flip] *= -1
    n[~hit] = 0.0
    return RenderResult(stokes=stokes, z=z, normals=n, object_id=oid, mixed=mixed, seconds=seconds,
                        variant=str(mi.variant()))
