"""Scene files (``*.toml``; the shipped ones in ``scenes/``): parsed into validated dataclasses.

The format is fixed by docs/design.md ("Scene files"). Every problem (an unknown key, a wrong type, a
missing mesh, a non-positive size, an unknown material) raises :class:`~em3d_core.errors.InputError`
naming the file and the key, which the command line turns into one line and exit status 2.

Frames and units: metres, OpenCV camera frame (x right, y down, z forward), camera at the origin.
Rotations ``rotation_deg = [rx, ry, rz]`` turn about the object's centre, first x, then y, then z,
about the camera-frame axes.

Extensions beyond the docs/design.md example (all optional, with defaults):

- ``[camera]`` may hold ``sensor``/``optics``/``illumination``/``reconstruction`` sub-tables whose keys
  override the preset's (``camera.toml`` field names): how tests build a small virtual sensor.
- ``[render]``: ``max_depth`` (path length, default 8), ``layers`` (depth layers of the imaging model,
  default 32), ``exposure`` (``"auto"`` or a fixed number: electrons per unit radiance at the pixel),
  ``exposure_percentile`` (default 99.5) and ``exposure_fill`` (fraction of the full well that the
  percentile reaches, default 0.7).
- lights: ``floodlight`` takes ``offset`` (emitter centre relative to the camera, m, default
  [0.04, 0, 0]) and ``size_m`` (side of the square emitter, default 0.03); ``sun`` takes
  ``direction`` (the direction the sunlight travels, camera frame, default [0.3, 0.5, 1]) and
  ``sky_intensity`` (constant sky radiance, default 0.1 x intensity); ``ambient`` only ``intensity``.
- materials: a library name (``em3d_core/materials.toml``), or an inline table with ``model``,
  ``ior`` and the model's parameters; an inline table may also start from a library material with
  ``base = "wood"`` and override some of its keys.
- textures: ``{kind = "noise"|"checker", scale_m, contrast}`` or ``{kind = "image", path, scale_m}``
  (path relative to the scene file; the image, greyscale, modulates the albedo; ``scale_m`` is the
  side of the area one image covers).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from em3d_core.errors import InputError
from em3d_core.io import read_toml
from em3d_sim.fields import (flag, floats, in_range, integer, ints, no_unknown, nonneg, positive, positive_int, table,
                             text)
from em3d_sim.materials import Material, load_library, resolve_material

SHAPES = ("sphere", "box", "cylinder", "plane", "disk", "mesh")
LIGHTS = ("floodlight", "ambient", "sun")
MESH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")

# keys each shape takes besides the common ones (and which of them it needs)
_COMMON_OBJECT_KEYS = {"name", "shape", "position", "rotation_deg", "material", "score"}
_SHAPE_KEYS: dict[str, dict[str, bool]] = {       # key -> required
    "sphere": {"radius": True},
    "box": {"size": True},
    "cylinder": {"radius": True, "height": True},
    "plane": {"size": True},
    "disk": {"radius": True},
    "mesh": {"path": True, "scale": False, "units": False},
}
_LIGHT_KEYS: dict[str, set[str]] = {
    "floodlight": {"kind", "intensity", "offset", "size_m"},
    "ambient": {"kind", "intensity"},
    "sun": {"kind", "intensity", "direction", "sky_intensity"},
}
_TOP_KEYS = {"name", "description", "camera", "render", "lights", "objects"}
_CAMERA_SECTIONS = ("sensor", "optics", "illumination", "reconstruction")
_RENDER_KEYS = {"spp", "seed", "max_depth", "layers", "exposure", "exposure_percentile", "exposure_fill"}


# ------------------------------------------------------------------------------------ dataclasses
@dataclass(frozen=True)
class SceneObject:
    """One object of the scene; ``id`` is its index in the file (the truth ``material`` channel)."""

    id: int
    name: str
    shape: str
    material: Material
    position: tuple[float, float, float] = (0.0, 0.0, 1.0)
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    score: bool = True
    radius: float | None = None
    height: float | None = None
    size: tuple[float, ...] | None = None
    path: Path | None = None
    scale: float = 1.0
    units: str = "m"


@dataclass(frozen=True)
class Light:
    """A light source (see the module notes for each kind's keys)."""

    kind: str
    intensity: float = 1.0
    offset: tuple[float, float, float] = (0.04, 0.0, 0.0)
    size_m: float = 0.03
    direction: tuple[float, float, float] = (0.3, 0.5, 1.0)
    sky_intensity: float | None = None


@dataclass(frozen=True)
class RenderSettings:
    """How to render and expose: samples per pixel, seed, path depth, depth layers, exposure."""

    spp: int = 64
    seed: int = 0
    max_depth: int = 8
    layers: int = 32
    exposure: str | float = "auto"
    exposure_percentile: float = 99.5
    exposure_fill: float = 0.7


@dataclass(frozen=True)
class CameraSpec:
    """The preset, an optional sensor window, and per-section overrides of the preset's fields."""

    preset: str = "em3d-prototype"
    roi: tuple[int, int, int, int] | None = None
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass(frozen=True)
class Scene:
    """A validated scene file."""

    name: str
    description: str = ""
    camera: CameraSpec = field(default_factory=CameraSpec)
    render: RenderSettings = field(default_factory=RenderSettings)
    lights: tuple[Light, ...] = ()
    objects: tuple[SceneObject, ...] = ()
    path: Path | None = None

    def build_camera(self):
        """The :class:`em3d_core.camera.Camera`: the preset, the overrides, then the window."""
        from em3d_core.camera import camera_from_dict, camera_to_dict, preset_camera

        where = str(self.path) if self.path else None
        try:
            cam = preset_camera(self.camera.preset)
        except InputError as exc:
            if exc.path is not None:      # a problem inside the preset's own file: report it there
                raise
            raise InputError(exc.detail, path=where, field="camera.preset") from None
        if self.camera.overrides:
            data = camera_to_dict(cam)
            if {"optics", "illumination"} & set(self.camera.overrides):
                data.pop("calibration", None)   # the preset's calibration describes other optics
            for section, values in self.camera.overrides.items():
                _merge_into(data.setdefault(section, {}), values)
            if "sensor" in self.camera.overrides and "roi" not in self.camera.overrides["sensor"]:
                s = data["sensor"]
                s["roi"] = [0, 0, s["width_px"], s["height_px"]]
            try:
                cam = camera_from_dict(data)
            except InputError as exc:
                raise InputError(exc.detail, path=where, field=f"camera.{exc.field}") from None
        if self.camera.roi is not None:
            try:
                cam = cam.with_roi(self.camera.roi)
            except InputError as exc:
                raise InputError(exc.detail, path=where, field="camera.roi") from None
        return cam

    def to_dict(self) -> dict[str, Any]:
        """Plain (JSON-ready) dict of the resolved scene."""
        def conv(x: Any) -> Any:
            if dataclasses.is_dataclass(x):
                return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
            if isinstance(x, (tuple, list)):
                return [conv(v) for v in x]
            if isinstance(x, dict):
                return {k: conv(v) for k, v in x.items()}
            if isinstance(x, Path):
                return str(x)
            return x
        return conv(self)


# ---------------------------------------------------------------------------------------- loading
def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file.

    Parameters
    ----------
    path : str or Path
        The ``.toml`` scene file; mesh and image paths inside it resolve relative to its folder.

    Returns
    -------
    Scene

    Raises
    ------
    InputError
        Missing or malformed file, unknown key, wrong type, missing mesh, non-positive size, unknown
        material; the message names the file and the key (``objects[2].radius``).
    """
    path = Path(path)
    return scene_from_dict(read_toml(path, what="scene file"), path=path)


def scene_from_dict(data: dict[str, Any], *, path: str | Path | None = None,
                    library: dict[str, Material] | None = None) -> Scene:
    """Validate parsed scene TOML ``data`` (see :func:`load_scene`); relative paths resolve from
    ``path``'s folder (or the working directory)."""
    where = None if path is None else Path(path)
    base_dir = where.parent if where is not None else Path.cwd()
    try:
        return _parse(data, base_dir, where, library)
    except InputError as exc:
        if exc.path is None and where is not None:
            raise InputError(exc.detail, path=where, field=exc.field) from None
        raise


def _parse(data: Any, base_dir: Path, where: Path | None, library: dict[str, Material] | None) -> Scene:
    if library is None:
        library = load_library()
    table(data, "scene")
    no_unknown(data, _TOP_KEYS, "")
    name = text(data.get("name", where.stem if where else "scene"), "name")
    description = text(data.get("description", ""), "description")

    cam_data = table(data.get("camera", {}), "camera")
    no_unknown(cam_data, {"preset", "roi", *_CAMERA_SECTIONS}, "camera")
    roi = None
    if "roi" in cam_data:
        roi = tuple(ints(cam_data["roi"], 4, "camera.roi"))
        if roi[2] <= 0 or roi[3] <= 0:
            raise InputError(f"window width and height must be positive, got {list(roi)}", field="camera.roi")
    overrides = {s: dict(table(cam_data[s], f"camera.{s}")) for s in _CAMERA_SECTIONS if s in cam_data}
    camera = CameraSpec(preset=text(cam_data.get("preset", "em3d-prototype"), "camera.preset"), roi=roi,
                        overrides=overrides)

    r = table(data.get("render", {}), "render")
    no_unknown(r, _RENDER_KEYS, "render")
    exposure: str | float = r.get("exposure", "auto")
    if isinstance(exposure, str):
        if exposure != "auto":
            raise InputError(f"must be \"auto\" or a positive number, got {exposure!r}", field="render.exposure")
    else:
        exposure = positive(exposure, "render.exposure")
    render = RenderSettings(
        spp=positive_int(r.get("spp", 64), "render.spp"), seed=integer(r.get("seed", 0), "render.seed"),
        max_depth=positive_int(r.get("max_depth", 8), "render.max_depth"),
        layers=positive_int(r.get("layers", 32), "render.layers"), exposure=exposure,
        exposure_percentile=in_range(r.get("exposure_percentile", 99.5), 0, 100, "render.exposure_percentile"),
        exposure_fill=in_range(r.get("exposure_fill", 0.7), 0, 1, "render.exposure_fill"),
    )
    if render.seed < 0:
        raise InputError("must be >= 0", field="render.seed")

    lights_data = data.get("lights", [])
    if not isinstance(lights_data, list):
        raise InputError("must be an array of tables ([[lights]])", field="lights")
    lights = tuple(_light(ld, f"lights[{i}]") for i, ld in enumerate(lights_data))
    if not lights:
        raise InputError("a scene needs at least one light ([[lights]])", field="lights")

    obj_data = data.get("objects", [])
    if not isinstance(obj_data, list):
        raise InputError("must be an array of tables ([[objects]])", field="objects")
    objects = tuple(_object(od, i, base_dir, library) for i, od in enumerate(obj_data))
    if not objects:
        raise InputError("a scene needs at least one object ([[objects]]); the frame would be empty",
                         field="objects")
    names = [o.name for o in objects]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"object names must be unique, {dup[0]!r} repeats", field="objects")
    return Scene(name=name, description=description, camera=camera, render=render, lights=lights,
                 objects=objects, path=where)


def _light(d: Any, key: str) -> Light:
    table(d, key)
    kind = text(d.get("kind", ""), f"{key}.kind")
    if kind not in LIGHTS:
        raise InputError(f"unknown light kind {kind!r}; choose one of {', '.join(LIGHTS)}", field=f"{key}.kind")
    no_unknown(d, _LIGHT_KEYS[kind], key)
    kw: dict[str, Any] = {"kind": kind, "intensity": positive(d.get("intensity", 1.0), f"{key}.intensity")}
    if "offset" in d:
        kw["offset"] = tuple(floats(d["offset"], 3, f"{key}.offset"))
    if "size_m" in d:
        kw["size_m"] = positive(d["size_m"], f"{key}.size_m")
    if "direction" in d:
        v = floats(d["direction"], 3, f"{key}.direction")
        if math.hypot(*v) == 0:
            raise InputError("must be a non-zero vector", field=f"{key}.direction")
        kw["direction"] = tuple(v)
    if "sky_intensity" in d:
        kw["sky_intensity"] = nonneg(d["sky_intensity"], f"{key}.sky_intensity")
    return Light(**kw)


def _object(d: Any, index: int, base_dir: Path, library: dict[str, Material]) -> SceneObject:
    key = f"objects[{index}]"
    table(d, key)
    shape = text(d.get("shape", ""), f"{key}.shape")
    if shape not in SHAPES:
        raise InputError(f"unknown shape {shape!r}; choose one of {', '.join(SHAPES)}", field=f"{key}.shape")
    allowed = _COMMON_OBJECT_KEYS | set(_SHAPE_KEYS[shape])
    no_unknown(d, allowed, key)
    for k, required in _SHAPE_KEYS[shape].items():
        if required and k not in d:
            raise InputError(f"a {shape} needs {k!r}", field=f"{key}.{k}")
    if "material" not in d:
        raise InputError("missing material (a library name or an inline table)", field=f"{key}.material")
    kw: dict[str, Any] = {
        "id": index, "name": text(d.get("name", f"object{index}"), f"{key}.name"), "shape": shape,
        "material": resolve_material(d["material"], library, f"{key}.material", base_dir),
        "score": flag(d.get("score", True), f"{key}.score"),
    }
    if "position" in d:
        kw["position"] = tuple(floats(d["position"], 3, f"{key}.position"))
        if not kw["position"][2] > 0:
            raise InputError(f"is behind the camera (z = {kw['position'][2]:g} m; the camera looks along +z, "
                             "objects need z > 0)", field=f"{key}.position")
    if "rotation_deg" in d:
        kw["rotation_deg"] = tuple(floats(d["rotation_deg"], 3, f"{key}.rotation_deg"))
    if "radius" in d:
        kw["radius"] = positive(d["radius"], f"{key}.radius")
    if "height" in d:
        kw["height"] = positive(d["height"], f"{key}.height")
    if "size" in d:
        n = 3 if shape == "box" else 2
        size = floats(d["size"], n, f"{key}.size")
        for i, s in enumerate(size):
            if not s > 0:
                raise InputError(f"sizes must be positive, got {size}", field=f"{key}.size[{i}]")
        kw["size"] = tuple(size)
    if shape == "mesh":
        rel = text(d["path"], f"{key}.path")
        mpath = (base_dir / rel).resolve()
        if not mpath.is_file():
            raise InputError(f"mesh file {rel!r} not found (looked in {mpath.parent})", field=f"{key}.path")
        if mpath.suffix.lower() not in MESH_SUFFIXES:
            raise InputError(f"unsupported mesh format {mpath.suffix!r}; use OBJ, PLY or GLB", field=f"{key}.path")
        kw["path"] = mpath
        kw["scale"] = positive(d.get("scale", 1.0), f"{key}.scale")
        units = text(d.get("units", "m"), f"{key}.units")
        if units not in MESH_UNITS:
            raise InputError(f"unknown units {units!r}; choose one of {', '.join(MESH_UNITS)}", field=f"{key}.units")
        kw["units"] = units
    return SceneObject(**kw)


def _merge_into(base: dict[str, Any], changes: dict[str, Any]) -> None:
    """``base.update(changes)``, recursing into tables both hold (``[camera.reconstruction.cue]``
    changes some settings of the preset's cue table and keeps the others)."""
    for k, v in changes.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge_into(base[k], v)
        else:
            base[k] = v
