"""Pure dict factory: a :class:`~em3d_sim.scene.Scene` and a camera window -> the Mitsuba scene dict.

Nothing here imports Mitsuba, so tests inspect the dict without rendering (the cornell_box style of
mitsuba3's ``util.py``). Placeholders that need Mitsuba types are plain numpy values, converted by
:func:`em3d_sim.render.to_mitsuba`: 4x4 ``to_world`` matrices, 3x3 ``to_uv`` matrices, bitmap ``data``
arrays, and triangle meshes as ``{"type": "em3d_mesh", "vertices", "faces", "normals", "uv", "bsdf"}``.

World frame = the OpenCV camera frame (x right, y down, z forward), camera at the origin. Mitsuba's
camera looks along its local +z with +x to the image *left* and +y image *up*, so its ``to_world`` is
``diag(-1, -1, 1, 1)``. The film is the full sensor plus a margin on every side (for the PSF's reach),
cropped to the window plus margin: the principal point stays at the full sensor's centre.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from em3d_sim.materials import Material, Texture, bsdf_dict
from em3d_sim.scene import MESH_UNITS, Light, Scene, SceneObject

#: Mitsuba sensor to_world for the OpenCV frame: image right = +x, image down = +y, forward = +z
CAMERA_TO_WORLD = np.diag([-1.0, -1.0, 1.0, 1.0])
#: texels per noise feature and features per tile of the tileable noise patch
_NOISE_TEXELS, _NOISE_FEATURES = 8, 64


@dataclass(frozen=True)
class Window:
    """The rendered pixel window: ``roi`` = (x, y, w, h) on the full sensor, ``margin`` px around it."""

    roi: tuple[int, int, int, int]
    margin: int
    full_size: tuple[int, int]      # (width, height) of the full sensor
    focal_px: float

    @property
    def padded_shape(self) -> tuple[int, int]:
        return self.roi[3] + 2 * self.margin, self.roi[2] + 2 * self.margin


# ------------------------------------------------------------------------------------- transforms
def translate(v) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = v
    return m


def scale(v) -> np.ndarray:
    return np.diag([*np.broadcast_to(np.asarray(v, float), (3,)), 1.0])


def rotate(axis: str, deg: float) -> np.ndarray:
    """4x4 rotation by ``deg`` degrees about camera axis ``axis`` (right-handed)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m = np.eye(4)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def object_rotation(rotation_deg) -> np.ndarray:
    """First x, then y, then z, about the camera-frame axes: ``Rz @ Ry @ Rx``."""
    rx, ry, rz = rotation_deg
    return rotate("z", rz) @ rotate("y", ry) @ rotate("x", rx)


# --------------------------------------------------------------------------------------- textures
def texture_patch(texture: Texture, rng: np.random.Generator) -> tuple[np.ndarray, float, str]:
    """A tileable modulation patch ``t`` of one period, its period (m) and the filter to sample it.

    ``t`` lies in [-1, 1] for noise and checker (albedo x (1 + contrast t)); for an image it is the
    greyscale image scaled to mean 1 (albedo x (1 + contrast (t - 1))).
    """
    from scipy.ndimage import gaussian_filter

    if texture.kind == "noise":
        n = _NOISE_TEXELS * _NOISE_FEATURES
        w = gaussian_filter(rng.standard_normal((n, n)), sigma=_NOISE_TEXELS / 2, mode="wrap")
        t = np.clip(w / (2.5 * w.std()), -1.0, 1.0)
        return t, texture.scale_m * _NOISE_FEATURES, "bilinear"
    if texture.kind == "checker":
        k = 16
        i = np.arange(2 * k) // k
        return np.where((i[:, None] + i[None, :]) % 2 == 0, 1.0, -1.0), 2 * texture.scale_m, "nearest"
    import imageio.v3 as iio

    img = np.asarray(iio.imread(texture.path), dtype=float)
    if img.ndim == 3:
        img = img[..., :3].mean(-1)
    mean = img.mean()
    return (img / mean if mean > 0 else np.ones_like(img)), texture.scale_m, "bilinear"


def albedo_texture(material: Material, extent_uv_m: tuple[float, float], rng: np.random.Generator
                   ) -> dict[str, Any] | None:
    """Bitmap texture dict of the albedo over a surface whose UV square spans ``extent_uv_m`` metres."""
    tex = material.texture
    if tex is None or material.model not in ("diffuse_polarized", "plastic"):
        return None
    t, period, filt = texture_patch(tex, rng)
    if tex.kind == "image":
        alb = material.albedo * (1 + tex.contrast * (t - 1))
    else:
        alb = material.albedo * (1 + tex.contrast * t)
    to_uv = np.diag([extent_uv_m[0] / period, extent_uv_m[1] / period, 1.0])
    return {"type": "bitmap", "data": np.clip(alb, 0.0, 1.0).astype(np.float32), "raw": True,
            "filter_type": filt, "wrap_mode": "repeat", "to_uv": to_uv}


def _bsdf(material: Material, extent_uv_m: tuple[float, float], rng: np.random.Generator) -> dict[str, Any]:
    d = bsdf_dict(material)
    tex = albedo_texture(material, extent_uv_m, rng)
    if tex is not None:
        d["bsdf"]["diffuse_reflectance"] = tex
    return d


# ----------------------------------------------------------------------------------------- shapes
def shape_dicts(obj: SceneObject, rng: np.random.Generator) -> dict[str, dict[str, Any]]:
    """Mitsuba shape dicts of one object, keyed ``obj{id:03d}_{part}`` (a box or cylinder has parts)."""
    place = translate(obj.position) @ object_rotation(obj.rotation_deg)
    key = f"obj{obj.id:03d}"
    m = obj.material
    if obj.shape == "sphere":
        r = obj.radius
        # poles (where the lat-long UV map pinches) on the vertical axis, not facing the camera
        return {f"{key}_sphere": {"type": "sphere", "to_world": place @ rotate("x", 90) @ scale(r),
                                  "bsdf": _bsdf(m, (2 * math.pi * r, math.pi * r), rng)}}
    if obj.shape in ("plane", "disk"):
        # Mitsuba's rectangle/disk face +z; turned half a turn about x they face the camera (normal -z)
        if obj.shape == "plane":
            w, h = obj.size
            return {f"{key}_plane": {"type": "rectangle", "to_world": place @ rotate("x", 180) @ scale((w / 2, h / 2, 1)),
                                     "bsdf": _bsdf(m, (w, h), rng)}}
        r = obj.radius
        return {f"{key}_disk": {"type": "disk", "to_world": place @ rotate("x", 180) @ scale((r, r, 1)),
                                "bsdf": _bsdf(m, (r, 2 * math.pi * r), rng)}}
    if obj.shape == "box":
        sx, sy, sz = obj.size
        side = float(np.mean(obj.size))
        return {f"{key}_box": {"type": "cube", "to_world": place @ scale((sx / 2, sy / 2, sz / 2)),
                               "bsdf": _bsdf(m, (side, side), rng)}}
    if obj.shape == "cylinder":
        r, h = obj.radius, obj.height
        # Mitsuba's cylinder runs along local z from 0 to 1; turn local z onto camera +y (down)
        axis_y = rotate("x", -90)
        bsdf = _bsdf(m, (2 * math.pi * r, h), rng)
        cap_bsdf = _bsdf(m, (r, 2 * math.pi * r), rng)
        return {
            f"{key}_tube": {"type": "cylinder", "to_world": place @ axis_y @ translate((0, 0, -h / 2)) @ scale((r, r, h)),
                            "bsdf": bsdf},
            # caps: disks facing out of the tube, -y (top in the image) and +y (bottom)
            f"{key}_cap0": {"type": "disk", "to_world": place @ translate((0, -h / 2, 0)) @ rotate("x", 90) @ scale((r, r, 1)),
                            "bsdf": cap_bsdf},
            f"{key}_cap1": {"type": "disk", "to_world": place @ translate((0, h / 2, 0)) @ rotate("x", -90) @ scale((r, r, 1)),
                            "bsdf": cap_bsdf},
        }
    if obj.shape == "mesh":
        v, f, n, uv, ext = load_mesh(obj)
        vw = (place[:3, :3] @ v.T).T + place[:3, 3]
        nw = (place[:3, :3] @ n.T).T
        return {f"{key}_mesh": {"type": "em3d_mesh", "vertices": vw.astype(np.float32), "faces": f.astype(np.uint32),
                                "normals": nw.astype(np.float32), "uv": uv.astype(np.float32),
                                "bsdf": _bsdf(m, ext, rng)}}
    raise ValueError(f"unknown shape {obj.shape!r}")


def load_mesh(obj: SceneObject) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """Vertices (centred on the bounding-box centre, metres), faces, vertex normals, planar UVs
    (projection on the object's x-y plane) and the UV square's extent (m) of a mesh object."""
    import trimesh

    from em3d_core.errors import InputError

    try:
        loaded = trimesh.load(obj.path, force="mesh", process=False)
    except Exception as exc:
        raise InputError(f"cannot read mesh ({type(exc).__name__}: {exc})", path=obj.path) from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError("holds no triangles", path=obj.path)
    k = obj.scale * MESH_UNITS[obj.units]
    v = np.asarray(loaded.vertices, float) * k
    lo, hi = v.min(0), v.max(0)
    v = v - 0.5 * (lo + hi)
    ext = np.maximum(hi - lo, 1e-9)
    n = np.asarray(loaded.vertex_normals, float)
    uv = np.stack([(v[:, 0] / ext[0]) + 0.5, (v[:, 1] / ext[1]) + 0.5], axis=1)
    return v, np.asarray(loaded.faces, np.int64), n, uv, (float(ext[0]), float(ext[1]))


# ----------------------------------------------------------------------------------------- lights
def light_dicts(light: Light, index: int) -> dict[str, dict[str, Any]]:
    """Emitter dicts of one light (a floodlight is a small one-sided area light beside the camera)."""
    key = f"light{index:02d}"
    if light.kind == "floodlight":
        a = light.size_m
        return {f"{key}_flood": {"type": "rectangle",
                                 "to_world": translate(light.offset) @ scale((a / 2, a / 2, 1)),
                                 "emitter": {"type": "area", "radiance": light.intensity / (a * a)},
                                 "bsdf": {"type": "null"}}}
    if light.kind == "ambient":
        return {f"{key}_env": {"type": "constant", "radiance": light.intensity}}
    if light.kind == "sun":
        d = np.asarray(light.direction, float)
        sky = 0.1 * light.intensity if light.sky_intensity is None else light.sky_intensity
        out: dict[str, dict[str, Any]] = {f"{key}_sun": {"type": "directional", "direction": (d / np.linalg.norm(d)).tolist(),
                                                          "irradiance": light.intensity}}
        if sky > 0:
            out[f"{key}_sky"] = {"type": "constant", "radiance": sky}
        return out
    raise ValueError(f"unknown light {light.kind!r}")


# ------------------------------------------------------------------------------------------ scene
def sensor_dict(window: Window, *, spp: int, seed: int) -> dict[str, Any]:
    """Perspective sensor: pinhole with ``focal_px``, principal point at the full sensor's centre."""
    fw, fh = window.full_size
    m = window.margin
    x, y, w, h = window.roi
    film_w = fw + 2 * m
    fov = math.degrees(2 * math.atan(film_w / (2 * window.focal_px)))
    return {
        "type": "perspective", "fov": fov, "fov_axis": "x", "near_clip": 1e-3, "far_clip": 1e4,
        "to_world": CAMERA_TO_WORLD.copy(),
        "film": {"type": "hdrfilm", "width": film_w, "height": fh + 2 * m, "crop_offset_x": x, "crop_offset_y": y,
                 "crop_width": w + 2 * m, "crop_height": h + 2 * m, "pixel_format": "luminance",
                 "component_format": "float32", "sample_border": False, "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
    }


def integrator_dict(*, max_depth: int) -> dict[str, Any]:
    """``stokes(aov(path))``: Stokes outermost, the pixel-averaged position AOV beside the path."""
    return {"type": "stokes", "nested": {"type": "aov", "aovs": "pos:position",
                                         "integrator": {"type": "path", "max_depth": int(max_depth)}}}


def build_scene_dict(scene: Scene, window: Window, *, spp: int, seed: int) -> tuple[dict[str, Any], dict[str, int]]:
    """The Mitsuba scene dict of ``scene`` seen through ``window``, and shape key -> object id.

    Textures draw their noise from a generator seeded by ``seed`` and the object id, so the same
    scene and seed give the same surfaces.
    """
    d: dict[str, Any] = {"type": "scene", "integrator": integrator_dict(max_depth=scene.render.max_depth),
                         "sensor": sensor_dict(window, spp=spp, seed=seed)}
    owner: dict[str, int] = {}
    for obj in scene.objects:
        rng = np.random.default_rng([int(seed), 7919, obj.id])
        for k, v in shape_dicts(obj, rng).items():
            d[k] = v
            owner[k] = obj.id
    env = 0.0
    for i, light in enumerate(scene.lights):
        for k, v in light_dicts(light, i).items():
            if v["type"] == "constant":        # Mitsuba takes one environment: sum ambient and skies
                env += float(v["radiance"])
            else:
                d[k] = v
    if env > 0:
        d["environment"] = {"type": "constant", "radiance": env}
    return d, owner
