"""Domain randomization: (dataset configuration, sample index) -> scene description.

:func:`randomize_sample` is a pure function: the same configuration and index always give the same
description, whichever process or worker evaluates it, so sample k of a dataset does not depend on how
many workers made it. Its random stream is ``SeedSequence(cfg.seed, spawn_key=(index,))`` (the
``index``-th child that ``SeedSequence(cfg.seed).spawn`` would give), itself split into one stream for
the scene's layout and one seed for the simulator's noise.

The scene description is a plain dict in the schema of ``scenes/*.toml`` (docs/design.md, "Scene files"),
which the simulator's scene loader validates; procedural meshes are described by their parameters and
made (:func:`build_mesh`, deterministic) when the sample is written.

Geometry (camera frame, metres): object sizes and lateral offsets are fractions of the width of the
window's field of view at the object's depth, ``w_px * Z / f_px``, so every window size sees its objects;
object centres lie around the ray through the window's centre.
"""
from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import numpy as np

import em3d_core
from em3d_core.camera import preset_camera
from em3d_core.errors import InputError

from em3d_sim.dataset.config import DatasetConfig

MATERIALS_PATH = Path(em3d_core.__file__).resolve().parent / "materials.toml"   # the shared library


# ---------------------------------------------------------------------------------------- seeds
def sample_seed_sequence(dataset_seed: int, index: int) -> np.random.SeedSequence:
    """The random stream of sample ``index``: the ``index``-th spawned child of the dataset seed."""
    return np.random.SeedSequence(int(dataset_seed), spawn_key=(int(index),))


def sample_seeds(dataset_seed: int, index: int) -> tuple[np.random.Generator, int]:
    """(layout generator, simulator seed as a uint32 integer) of sample ``index``."""
    layout, noise = sample_seed_sequence(dataset_seed, index).spawn(2)
    return np.random.default_rng(layout), int(noise.generate_state(1, dtype=np.uint32)[0])


def window_seed_sequence(dataset_seed: int, index: int) -> np.random.SeedSequence:
    """The stream of sample ``index``'s window choice (``camera.window_choices_px``): the third child
    of its stream, so that drawing a window leaves the layout and noise streams as they were."""
    return np.random.SeedSequence(int(dataset_seed), spawn_key=(int(index), 2))


def discontinuity_seed_sequence(dataset_seed: int, index: int) -> np.random.SeedSequence:
    """The stream of sample ``index``'s discontinuity layout (``[discontinuity]``): the fourth child of
    its stream, so that a configuration without discontinuities draws its samples as before."""
    return np.random.SeedSequence(int(dataset_seed), spawn_key=(int(index), 3))


def sample_id(index: int) -> str:
    """Folder name and manifest id of sample ``index``."""
    return f"sample_{int(index):06d}"


# ------------------------------------------------------------------------------------ materials
def library_material_names(path: str | Path | None = None) -> tuple[str, ...]:
    """Names in the material library (``em3d_core/materials.toml``, validated by the simulator's
    loader), sorted; empty if the file is absent."""
    from em3d_sim.materials import load_library

    if not Path(path or MATERIALS_PATH).is_file():
        return ()
    return tuple(sorted(load_library(path)))


def resolve_library(cfg: DatasetConfig, *, available: tuple[str, ...] | None = None) -> tuple[str, ...]:
    """The library materials a configuration draws from ("*" = all); unknown names raise InputError."""
    have = library_material_names() if available is None else available
    wanted = cfg.materials.library
    if "*" in wanted:
        return tuple(have)
    bad = [w for w in wanted if w not in have]
    if bad:
        raise InputError(f"not in the material library ({MATERIALS_PATH.name}): {', '.join(bad)}; it has: "
                         f"{', '.join(have) or 'nothing'}", field="materials.library")
    return tuple(wanted)


# ---------------------------------------------------------------------------------------- scene
@functools.lru_cache(maxsize=8)
def _camera(preset: str):
    """The preset camera (frozen, so shared), read once per process."""
    return preset_camera(preset)


def window_size(cfg: DatasetConfig, index: int) -> tuple[int, int]:
    """Window (width, height) of sample ``index``: ``camera.window_px``, or one of
    ``camera.window_choices_px`` drawn uniformly from :func:`window_seed_sequence`."""
    choices = cfg.camera.window_choices_px
    if not choices:
        return cfg.camera.window_px
    rng = np.random.default_rng(window_seed_sequence(cfg.seed, index))
    w, h = choices[int(rng.integers(len(choices)))]
    return int(w), int(h)


def window_roi(cfg: DatasetConfig, rng: np.random.Generator, size: tuple[int, int] | None = None
               ) -> tuple[int, int, int, int]:
    """Sensor window (x, y, w, h) of ``size`` (default ``camera.window_px``): centred, shifted by an
    even offset of at most ``window_offset_px``."""
    sensor = _camera(cfg.camera.preset).sensor
    w, h = size or cfg.camera.window_px
    if w > sensor.width_px or h > sensor.height_px:
        raise InputError(f"window {w}x{h} exceeds the {sensor.width_px}x{sensor.height_px} sensor",
                         field="camera.window_px")
    x0, y0 = (sensor.width_px - w) // 2 // 2 * 2, (sensor.height_px - h) // 2 // 2 * 2
    m = cfg.camera.window_offset_px // 2
    dx, dy = (2 * rng.integers(-m, m + 1, size=2)) if m else (0, 0)
    x = int(np.clip(x0 + dx, 0, sensor.width_px - w))
    y = int(np.clip(y0 + dy, 0, sensor.height_px - h))
    return x, y, int(w), int(h)


def randomize_sample(cfg: DatasetConfig, index: int, *, library: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The full description of sample ``index`` of the dataset ``cfg``.

    Parameters
    ----------
    cfg : DatasetConfig
    index : int, 0-based sample index.
    library : tuple of str, optional
        Library materials to draw from; default :func:`resolve_library` of ``cfg``.

    Returns
    -------
    dict with ``id`` (str), ``index``, ``seed`` (the simulator's uint32 seed), ``scene`` (a scene
    description in the ``scenes/*.toml`` schema; mesh paths are relative to the sample folder) and
    ``meshes`` (file name -> parameters for :func:`build_mesh`) and ``textures`` (file name -> the
    absolute path of the image to copy there, for image textures).
    """
    if index < 0:
        raise InputError(f"sample index must be >= 0, got {index}", field="index")
    lib = resolve_library(cfg) if library is None else tuple(library)
    rng, sim_seed = sample_seeds(cfg.seed, index)
    cam = _camera(cfg.camera.preset)
    roi = window_roi(cfg, rng, window_size(cfg, index))
    f_px = cam.focal_px
    cu, cv = cam.with_roi(roi).principal_point_px
    # direction (x/z, y/z) of the ray through the window centre
    axis = np.array([((roi[2] - 1) / 2 - cu) / f_px, ((roi[3] - 1) / 2 - cv) / f_px])
    aspect = roi[3] / roi[2]

    oc = cfg.objects
    objects: list[dict[str, Any]] = []
    meshes: dict[str, dict[str, Any]] = {}
    textures: dict[str, str] = {}
    dc = cfg.discontinuity
    disc_rng = np.random.default_rng(discontinuity_seed_sequence(cfg.seed, index)) if dc.probability > 0 else None
    if disc_rng is not None and disc_rng.uniform() < dc.probability:
        objects = _discontinuity_objects(cfg, disc_rng, roi, axis, f_px, lib, textures)
    n_obj = 0 if objects else int(rng.integers(oc.count[0], oc.count[1] + 1))
    for i in range(n_obj):
        z = float(rng.uniform(*oc.distance_m))
        fov = roi[2] * z / f_px                               # field width at depth z (m)
        size = float(rng.uniform(*oc.size_fraction)) * fov
        lateral = rng.uniform(-oc.lateral_fraction, oc.lateral_fraction, size=2) * fov * np.array([1.0, aspect])
        pos = [float(axis[0] * z + lateral[0]), float(axis[1] * z + lateral[1]), z]
        shape = str(oc.shapes[int(rng.integers(len(oc.shapes)))])
        obj: dict[str, Any] = {"name": f"object_{i}", "shape": shape}
        if shape == "sphere":
            obj["radius"] = size / 2
        elif shape == "box":
            obj["size"] = [float(size * s) for s in rng.uniform(0.5, 1.0, size=3)]
        elif shape == "cylinder":
            obj["radius"] = float(size / 2 * rng.uniform(0.4, 1.0))
            obj["height"] = float(size * rng.uniform(0.6, 1.2))
        elif shape == "disk":
            obj["radius"] = size / 2
        elif shape == "plane":
            obj["size"] = [size, float(size * rng.uniform(0.5, 1.0))]
        else:  # mesh
            fname = f"mesh_{i}.ply"
            meshes[fname] = {"kind": str(oc.meshes[int(rng.integers(len(oc.meshes)))]), "size_m": size,
                             "seed": int(rng.integers(2**31))}
            obj["path"] = fname
        if shape in ("plane", "disk"):
            tilt = rng.uniform(-oc.tilt_deg, oc.tilt_deg, size=2)
            rot = [float(tilt[0]), float(tilt[1]), float(rng.uniform(-180, 180))]
        else:
            rot = [float(a) for a in rng.uniform(-180, 180, size=3)]
        obj["position"] = pos
        obj["rotation_deg"] = rot
        obj["material"] = _material(cfg, rng, lib, textures)
        obj["score"] = True
        objects.append(obj)

    bc = cfg.background
    if n_obj and rng.uniform() < bc.probability:      # a discontinuity layout has its own plane
        zw = max(o["position"][2] for o in objects) + float(rng.uniform(*bc.gap_m))
        fov = roi[2] * zw / f_px
        wall_mat: dict[str, Any] = {"model": "diffuse_polarized", "ior": float(rng.uniform(*bc.ior)),
                                    "albedo": float(rng.uniform(*bc.albedo))}
        if rng.uniform() < cfg.materials.texture_probability:
            wall_mat["texture"] = _texture(cfg, rng, textures)
        objects.append({"name": "wall", "shape": "plane", "size": [3.0 * fov, 3.0 * fov * aspect],
                        "position": [float(axis[0] * zw), float(axis[1] * zw), zw],
                        "rotation_deg": [0.0, 0.0, 0.0], "material": wall_mat, "score": False})

    lc = cfg.lights
    n_lights = int(rng.integers(lc.count[0], lc.count[1] + 1))
    lights = []
    for j in range(n_lights):
        kind = "floodlight" if j == 0 else str(lc.kinds[int(rng.integers(len(lc.kinds)))])
        light: dict[str, Any] = {"kind": kind, "intensity": float(rng.uniform(*lc.intensity))}
        if kind == "sun":   # travelling into the scene (+z), from a random side
            elev = math.radians(float(rng.uniform(*lc.sun_elevation_deg)))
            az = float(rng.uniform(0.0, 2 * math.pi))
            light["direction"] = [math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)]
        lights.append(light)
    fill = float(rng.uniform(*cfg.exposure.fill))

    scene = {
        "name": sample_id(index),
        "description": f"randomized sample {index} of a dataset with seed {cfg.seed}",
        "camera": {"preset": cfg.camera.preset, "roi": list(roi)},
        "render": {"spp": int(cfg.camera.spp), "seed": sim_seed, "exposure": "auto", "exposure_fill": fill},
        "lights": lights,
        "objects": objects,
    }
    return {"id": sample_id(index), "index": int(index), "seed": sim_seed, "scene": scene, "meshes": meshes,
            "textures": textures}


#: a step's edge runs from the optical axis toward the window's centre, turned by at most this (degrees)
STEP_EDGE_JITTER_DEG = 30.0
#: the shapes of a ``before_plane`` object (those of ``objects.shapes`` among them; all four if none)
BEFORE_PLANE_SHAPES = ("sphere", "box", "cylinder", "disk")


def _discontinuity_objects(cfg: DatasetConfig, rng: np.random.Generator, roi: tuple[int, int, int, int],
                           axis: np.ndarray, f_px: float, library: tuple[str, ...],
                           textures: dict[str, str]) -> list[dict[str, Any]]:
    """The two scored objects of a discontinuity sample, drawn from ``rng`` (its own stream).

    A textured-or-not plane facing the camera at a depth from ``objects.distance_m``, centred on the
    window's axis and three fields wide, and before it either

    - ``step``: a block (two fields square, ``discontinuity.step_height_m`` deep, log-uniform) standing
      flush on the plane, its edge through the optical axis (the block turned about
      z), so that its riser is seen edge-on: a riser seen obliquely is a sliver of steep surface, which
      the truth of depth discontinuities (em3d_core.boundaries) calls continuous where it is wider than
      a pixel. The edge runs toward the window's centre, within :data:`STEP_EDGE_JITTER_DEG`, so that
      it crosses the window (which holds the axis) near its middle. The plane moves back where the
      front face would come nearer than the working range; or
    - ``before_plane``: a sphere, box, cylinder or disk sized and turned as the random objects are, its
      bounding sphere ``discontinuity.gap_m`` (log-uniform) before the plane, its centre within
      ``objects.lateral_fraction`` of the field from the axis. Where its front would come nearer than the
      working range, object and plane move back together.

    Materials are drawn as the random objects' (:func:`_material`).
    """
    oc, dc = cfg.objects, cfg.discontinuity
    aspect = roi[3] / roi[2]
    kind = str(dc.kinds[int(rng.integers(len(dc.kinds)))])
    zp = float(rng.uniform(*oc.distance_m))
    if kind == "step":
        h = _log_uniform(rng, dc.step_height_m)
        zp = max(zp, oc.distance_m[0] + h)                     # the front face within the working range
        fov = roi[2] * zp / f_px
        # the edge's normal in the image plane: the edge runs from the optical axis toward the window's
        # centre (where the window sits off the sensor centre), turned by up to STEP_EDGE_JITTER_DEG,
        # the block on either side; any direction for a centred window
        a = float(rng.uniform(-STEP_EDGE_JITTER_DEG, STEP_EDGE_JITTER_DEG)) + 180.0 * float(rng.integers(2))
        a += math.degrees(math.atan2(axis[1], axis[0])) + 90.0 if np.hypot(*axis) > 1e-9 else 180.0 * rng.uniform()
        a = (a + 180.0) % 360.0 - 180.0
        n = np.array([math.cos(math.radians(a)), math.sin(math.radians(a))])
        side = 2.0 * fov
        centre = -side / 2 * n                                 # the block's +x face holds the optical axis
        front = {"name": "step", "shape": "box", "size": [side, side, h],
                 "position": [float(centre[0]), float(centre[1]), zp - h / 2], "rotation_deg": [0.0, 0.0, a]}
    else:
        shapes = tuple(s for s in oc.shapes if s in BEFORE_PLANE_SHAPES) or BEFORE_PLANE_SHAPES
        shape = str(shapes[int(rng.integers(len(shapes)))])
        fov = roi[2] * zp / f_px
        size = float(rng.uniform(*oc.size_fraction)) * fov
        front = {"name": "object", "shape": shape}
        if shape in ("sphere", "disk"):
            front["radius"] = size / 2
            extent = size / 2
        elif shape == "box":
            dims = [float(size * v) for v in rng.uniform(0.5, 1.0, size=3)]
            front["size"] = dims
            extent = float(np.linalg.norm(dims)) / 2
        else:
            r, hc = float(size / 2 * rng.uniform(0.4, 1.0)), float(size * rng.uniform(0.6, 1.2))
            front.update(radius=r, height=hc)
            extent = math.hypot(r, hc / 2)
        gap = _log_uniform(rng, dc.gap_m)
        zp = max(zp, oc.distance_m[0] + 2 * extent + gap)
        z = zp - gap - extent
        lateral = rng.uniform(-oc.lateral_fraction, oc.lateral_fraction, size=2) * fov * np.array([1.0, aspect])
        if shape == "disk":
            tilt = rng.uniform(-oc.tilt_deg, oc.tilt_deg, size=2)
            rot = [float(tilt[0]), float(tilt[1]), float(rng.uniform(-180, 180))]
        else:
            rot = [float(v) for v in rng.uniform(-180, 180, size=3)]
        front.update(position=[float(axis[0] * z + lateral[0]), float(axis[1] * z + lateral[1]), z],
                     rotation_deg=rot)
    front["material"] = _material(cfg, rng, library, textures)
    front["score"] = True
    fov = roi[2] * zp / f_px
    plane = {"name": "plane", "shape": "plane", "size": [3.0 * fov, 3.0 * fov * aspect],
             "position": [float(axis[0] * zp), float(axis[1] * zp), zp], "rotation_deg": [0.0, 0.0, 0.0],
             "material": _material(cfg, rng, library, textures), "score": True}
    return [front, plane]


def _log_uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(math.exp(rng.uniform(math.log(r[0]), math.log(r[1]))))


@functools.lru_cache(maxsize=32)
def image_width_px(path: str) -> int:
    """The width in pixels of the image file ``path`` (its header only)."""
    from PIL import Image

    with Image.open(path) as im:
        return int(im.size[0])


def texture_file_name(k: int, path: str) -> str:
    """The name of texture image ``k`` of ``materials.texture_images`` beside the scene file."""
    return f"texture_{k}{Path(path).suffix.lower()}"


def _texture(cfg: DatasetConfig, rng: np.random.Generator, textures: dict[str, str]) -> dict[str, Any]:
    """A texture table; for kind "image" (only then is an image drawn) the image's file name, which
    ``textures`` maps to its source, and the side one copy covers, so that
    ``texture_image_feature_px`` of its pixels span the drawn feature size."""
    mc = cfg.materials
    kind = str(mc.texture_kinds[int(rng.integers(len(mc.texture_kinds)))])
    if kind != "image":
        return {"kind": kind, "scale_m": _log_uniform(rng, mc.texture_scale_m),
                "contrast": float(rng.uniform(*mc.texture_contrast))}
    k = int(rng.integers(len(mc.texture_images)))
    src = mc.texture_images[k]
    name = texture_file_name(k, src)
    textures[name] = src
    feature = _log_uniform(rng, mc.texture_scale_m)
    return {"kind": kind, "path": name, "scale_m": feature * image_width_px(src) / mc.texture_image_feature_px,
            "contrast": float(rng.uniform(*mc.texture_contrast))}


def _material(cfg: DatasetConfig, rng: np.random.Generator, library: tuple[str, ...],
              textures: dict[str, str]) -> str | dict[str, Any]:
    mc = cfg.materials
    if library and rng.uniform() < mc.library_probability:
        return library[int(rng.integers(len(library)))]
    mat: dict[str, Any] = {"model": str(mc.models[int(rng.integers(len(mc.models)))]),
                           "ior": float(rng.uniform(*mc.ior)), "albedo": float(rng.uniform(*mc.albedo))}
    if rng.uniform() < mc.texture_probability:
        mat["texture"] = _texture(cfg, rng, textures)
    return mat


# ---------------------------------------------------------------------------------------- meshes
def build_mesh(spec: dict[str, Any]):
    """A closed procedural triangle mesh (trimesh.Trimesh), centred on its bounding box, in metres.

    ``spec``: ``kind`` (blob | torus | capsule | cone), ``size_m`` (largest extent, m), ``seed``.
    Deterministic: the same spec gives the same vertices (and the same PLY bytes).
    """
    import trimesh

    kind, size, rng = spec["kind"], float(spec["size_m"]), np.random.default_rng(int(spec["seed"]))
    if kind == "blob":      # a sphere with smooth random radial bumps (three low-order waves)
        m = trimesh.creation.icosphere(subdivisions=3)
        v = m.vertices
        dirs = rng.normal(size=(3, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        freq, phase, amp = rng.uniform(1.0, 3.0, 3), rng.uniform(0, 2 * np.pi, 3), rng.uniform(0.05, 0.15, 3)
        r = 1.0 + (amp * np.sin(freq * (v @ dirs.T) + phase)).sum(axis=1)
        m = trimesh.Trimesh(vertices=v * r[:, None], faces=m.faces, process=False)
    elif kind == "torus":
        m = trimesh.creation.torus(major_radius=1.0, minor_radius=float(rng.uniform(0.2, 0.45)),
                                   major_sections=48, minor_sections=24)
    elif kind == "capsule":
        m = trimesh.creation.capsule(height=float(rng.uniform(0.5, 2.0)), radius=0.5, count=[24, 24])
    elif kind == "cone":
        m = trimesh.creation.cone(radius=1.0, height=float(rng.uniform(1.0, 2.5)), sections=48)
    else:
        raise InputError(f"unknown procedural mesh {kind!r}", field="objects.meshes")
    lo, hi = m.bounds
    v = (m.vertices - (lo + hi) / 2) * (size / float(np.max(hi - lo)))
    return trimesh.Trimesh(vertices=v, faces=m.faces, process=False)


def write_mesh(spec: dict[str, Any], path: str | Path) -> None:
    """Write :func:`build_mesh` of ``spec`` as a binary PLY at ``path`` (atomically)."""
    from em3d_core.io import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(build_mesh(spec).export(file_type="ply"))
