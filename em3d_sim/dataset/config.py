"""Dataset configuration: the ranges that domain randomization draws from.

A configuration is a TOML file whose keys are documented in the shipped default,
``em3d_sim/dataset/default.toml``; a user's file overrides any subset of them. Unknown keys, wrong types
and unphysical ranges raise :class:`~em3d_core.errors.InputError` naming the file and the key.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from em3d_core.camera import PRESETS
from em3d_core.camera import dataclass_from_dict as build_dataclass  # the camera file's strict checker
from em3d_core.errors import InputError
from em3d_core.io import read_toml

DEFAULT_CONFIG_PATH = Path(__file__).with_name("default.toml")
SHAPES = ("sphere", "box", "cylinder", "disk", "plane", "mesh")
MESH_KINDS = ("blob", "torus", "capsule", "cone")
MATERIAL_MODELS = ("diffuse_polarized", "plastic")
LIGHT_KINDS = ("floodlight", "ambient", "sun")
TEXTURE_KINDS = ("noise", "checker", "image")
DISCONTINUITY_KINDS = ("step", "before_plane")
MIN_DISTANCE_M, MAX_DISTANCE_M = 0.5, 1.8   # the camera's working range (paper: 0.5-1.8 m)

Range = tuple[float, float]
IntRange = tuple[int, int]


@dataclass(frozen=True)
class CameraConfig:
    """The camera every sample shares, and the window and sampling of its renders."""

    preset: str = "em3d-prototype"
    window_px: tuple[int, int] = (256, 256)  # width, height (pixels, even)
    window_offset_px: int = 0               # largest shift of the window from the sensor centre
    spp: int = 16
    stokes: bool = True
    #: optional windows (width, height) to draw from per sample, from a stream of their own; empty:
    #: every sample has ``window_px`` (and the layout draws are those of a config without this key)
    window_choices_px: tuple[tuple[int, int], ...] = ()

    def validate(self, where: str) -> None:
        if self.preset not in PRESETS:
            raise InputError(f"unknown preset {self.preset!r}; choose one of: {', '.join(PRESETS)}",
                             field=f"{where}.preset")
        w, h = self.window_px
        if w < 2 or h < 2 or w % 2 or h % 2:
            raise InputError(f"must be even and at least 2, got {list(self.window_px)}", field=f"{where}.window_px")
        for i, (cw, ch) in enumerate(self.window_choices_px):
            if cw < 2 or ch < 2 or cw % 2 or ch % 2:
                raise InputError(f"must be even and at least 2, got {[cw, ch]}", field=f"{where}.window_choices_px[{i}]")
        if self.window_offset_px < 0 or self.window_offset_px % 2:
            raise InputError(f"must be even and >= 0, got {self.window_offset_px}",
                             field=f"{where}.window_offset_px")
        if self.spp < 1:
            raise InputError(f"must be >= 1, got {self.spp}", field=f"{where}.spp")


@dataclass(frozen=True)
class ObjectsConfig:
    """How many objects, which shapes, where and how large (sizes relative to the field of view)."""

    count: IntRange = (1, 3)
    shapes: tuple[str, ...] = SHAPES
    meshes: tuple[str, ...] = MESH_KINDS
    distance_m: Range = (0.5, 1.8)
    size_fraction: Range = (0.25, 0.7)
    lateral_fraction: float = 0.25
    tilt_deg: float = 50.0

    def validate(self, where: str) -> None:
        _int_range(self.count, f"{where}.count", lo=1)
        _choices(self.shapes, SHAPES, f"{where}.shapes")
        if "mesh" in self.shapes:
            _choices(self.meshes, MESH_KINDS, f"{where}.meshes")
        _range(self.distance_m, f"{where}.distance_m", lo=MIN_DISTANCE_M, hi=MAX_DISTANCE_M)
        _range(self.size_fraction, f"{where}.size_fraction", lo=0.0, hi=10.0, open_lo=True)
        _scalar(self.lateral_fraction, f"{where}.lateral_fraction", lo=0.0, hi=2.0)
        _scalar(self.tilt_deg, f"{where}.tilt_deg", lo=0.0, hi=80.0)


@dataclass(frozen=True)
class MaterialsConfig:
    """Library materials, and the ranges of the randomly made ones (index, albedo, texture)."""

    library: tuple[str, ...] = ("*",)
    library_probability: float = 0.5
    models: tuple[str, ...] = MATERIAL_MODELS
    ior: Range = (1.3, 1.8)
    albedo: Range = (0.2, 0.9)
    texture_probability: float = 0.5
    texture_kinds: tuple[str, ...] = ("noise", "checker")
    texture_scale_m: Range = (0.0005, 0.01)
    texture_contrast: Range = (0.1, 0.6)
    #: greyscale image files for texture kind "image" (absolute once loaded: a config file's relative
    #: paths resolve from its folder); an image's feature is ``texture_image_feature_px`` of its pixels
    texture_images: tuple[str, ...] = ()
    texture_image_feature_px: float = 8.0

    def validate(self, where: str) -> None:
        _scalar(self.library_probability, f"{where}.library_probability", lo=0.0, hi=1.0)
        _choices(self.models, MATERIAL_MODELS, f"{where}.models")
        _range(self.ior, f"{where}.ior", lo=1.0, hi=4.0, open_lo=True)
        _range(self.albedo, f"{where}.albedo", lo=0.0, hi=1.0)
        _scalar(self.texture_probability, f"{where}.texture_probability", lo=0.0, hi=1.0)
        _choices(self.texture_kinds, TEXTURE_KINDS, f"{where}.texture_kinds")
        _range(self.texture_scale_m, f"{where}.texture_scale_m", lo=0.0, hi=1.0, open_lo=True)
        _range(self.texture_contrast, f"{where}.texture_contrast", lo=0.0, hi=1.0)
        if "image" in self.texture_kinds and not self.texture_images:
            raise InputError("texture kind 'image' needs materials.texture_images", field=f"{where}.texture_kinds")
        for i, img in enumerate(self.texture_images):
            if not Path(img).is_file():
                raise InputError(f"texture image {img!r} not found", field=f"{where}.texture_images[{i}]")
        _scalar(self.texture_image_feature_px, f"{where}.texture_image_feature_px", lo=1e-3, hi=1e6)


@dataclass(frozen=True)
class BackgroundConfig:
    """An optional textured wall behind the objects (never scored)."""

    probability: float = 0.8
    gap_m: Range = (0.05, 0.5)
    albedo: Range = (0.2, 0.9)
    ior: Range = (1.4, 1.6)

    def validate(self, where: str) -> None:
        _scalar(self.probability, f"{where}.probability", lo=0.0, hi=1.0)
        _range(self.gap_m, f"{where}.gap_m", lo=0.0, hi=10.0, open_lo=True)
        _range(self.albedo, f"{where}.albedo", lo=0.0, hi=1.0)
        _range(self.ior, f"{where}.ior", lo=1.0, hi=4.0, open_lo=True)


@dataclass(frozen=True)
class DiscontinuityConfig:
    """Samples laid out as a depth discontinuity instead of the random objects: a ``step`` (a block
    standing flush on a plane, its front face ``step_height_m`` before it, its edge through the optical
    axis, which the window holds) or
    an object ``before_plane`` (its bounding sphere ``gap_m`` before a plane). Whether a sample is one is
    drawn from a stream of its own, so that at ``probability`` 0 every sample is drawn as without it."""

    probability: float = 0.0
    kinds: tuple[str, ...] = DISCONTINUITY_KINDS
    step_height_m: Range = (0.005, 0.1)
    gap_m: Range = (0.005, 0.2)

    def validate(self, where: str) -> None:
        _scalar(self.probability, f"{where}.probability", lo=0.0, hi=1.0)
        _choices(self.kinds, DISCONTINUITY_KINDS, f"{where}.kinds")
        _range(self.step_height_m, f"{where}.step_height_m", lo=0.0, hi=1.0, open_lo=True)
        _range(self.gap_m, f"{where}.gap_m", lo=0.0, hi=1.0, open_lo=True)


@dataclass(frozen=True)
class LightsConfig:
    """Light kinds, count and intensities (the first light is the camera's floodlight)."""

    kinds: tuple[str, ...] = LIGHT_KINDS
    count: IntRange = (1, 2)
    intensity: Range = (0.5, 1.5)
    sun_elevation_deg: Range = (20.0, 70.0)

    def validate(self, where: str) -> None:
        _choices(self.kinds, LIGHT_KINDS, f"{where}.kinds")
        _int_range(self.count, f"{where}.count", lo=1)
        _range(self.intensity, f"{where}.intensity", lo=0.0, hi=1e6, open_lo=True)
        _range(self.sun_elevation_deg, f"{where}.sun_elevation_deg", lo=0.0, hi=90.0, open_lo=True)


@dataclass(frozen=True)
class ExposureConfig:
    """Auto-exposure target: the fraction of the full well the 99.5th-percentile pixel reaches."""

    fill: Range = (0.3, 0.9)

    def validate(self, where: str) -> None:
        _range(self.fill, f"{where}.fill", lo=0.0, hi=1.0, open_lo=True)


@dataclass(frozen=True)
class DatasetConfig:
    """A whole dataset configuration (see ``default.toml`` for every key's meaning)."""

    seed: int = 0
    n: int = 16
    camera: CameraConfig = field(default_factory=CameraConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    materials: MaterialsConfig = field(default_factory=MaterialsConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    discontinuity: DiscontinuityConfig = field(default_factory=DiscontinuityConfig)
    lights: LightsConfig = field(default_factory=LightsConfig)
    exposure: ExposureConfig = field(default_factory=ExposureConfig)

    def validate(self) -> None:
        if not 0 <= self.seed < 2**63:
            raise InputError(f"must be in 0 .. 2**63-1, got {self.seed}", field="seed")
        if self.n < 0:
            raise InputError(f"must be >= 0, got {self.n}", field="n")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v):
                v.validate(f.name)


def config_from_dict(data: dict[str, Any], *, path: str | Path | None = None) -> DatasetConfig:
    """Validate parsed TOML over the defaults; errors name ``path`` and the key.

    ``materials.texture_images`` given relative resolve from ``path``'s folder (or the working
    directory) and are kept absolute.
    """
    try:
        data = _absolute_images(data, Path(path).resolve().parent if path is not None else Path.cwd())
        merged = _merge(_default_dict(), data, "")
        cfg = build_dataclass(DatasetConfig, merged, "")
        cfg.validate()
    except InputError as exc:
        raise InputError(exc.detail, path=exc.path or path, field=exc.field) from None
    return cfg


def load_config(path: str | Path | None = None, *, seed: int | None = None, n: int | None = None) -> DatasetConfig:
    """Read a dataset configuration (``None``: the shipped default), with ``seed``/``n`` overrides."""
    data = read_toml(path) if path is not None else {}
    if seed is not None:
        data["seed"] = seed
    if n is not None:
        data["n"] = n
    return config_from_dict(data, path=path)


def config_to_dict(cfg: DatasetConfig) -> dict[str, Any]:
    """Plain nested dict (TOML/JSON-ready, tuples as lists) of a configuration."""
    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, (tuple, list)):
            return [conv(v) for v in x]
        return x
    return conv(cfg)


#: keys added after the first datasets were made, with the values that reproduce those datasets: a
#: dataset's identity (its configuration hash) leaves them out while they hold these values
OPTIONAL_KEYS: dict[tuple[str, str], Any] = {("camera", "window_choices_px"): [],
                                             ("materials", "texture_images"): [],
                                             ("materials", "texture_image_feature_px"): 8.0,
                                             ("discontinuity", "probability"): 0.0,
                                             ("discontinuity", "kinds"): list(DISCONTINUITY_KINDS),
                                             ("discontinuity", "step_height_m"): [0.005, 0.1],
                                             ("discontinuity", "gap_m"): [0.005, 0.2]}


def config_identity(cfg: DatasetConfig) -> dict[str, Any]:
    """:func:`config_to_dict` without the :data:`OPTIONAL_KEYS` that hold their neutral values (and
    without a table they leave empty), so a configuration that uses none of them hashes as it did
    before they existed."""
    d = config_to_dict(cfg)
    for (table_name, key), neutral in OPTIONAL_KEYS.items():
        if d[table_name][key] == neutral:
            del d[table_name][key]
            if not d[table_name]:
                del d[table_name]
    return d


# ------------------------------------------------------------------------------------------ helpers
def _absolute_images(data: dict[str, Any], base: Path) -> dict[str, Any]:
    mats = data.get("materials")
    if not isinstance(mats, dict) or not isinstance(mats.get("texture_images"), list):
        return data
    imgs = [str((base / p).resolve()) if isinstance(p, str) else p for p in mats["texture_images"]]
    return {**data, "materials": {**mats, "texture_images": imgs}}


def _default_dict() -> dict[str, Any]:
    return tomllib.loads(DEFAULT_CONFIG_PATH.read_text())


def _merge(base: dict[str, Any], over: dict[str, Any], where: str) -> dict[str, Any]:
    """``base`` with ``over``'s keys replacing its own, table by table; unknown keys are refused."""
    out = dict(base)
    for k, v in over.items():
        key = f"{where}.{k}" if where else k
        if k not in base:
            raise InputError(f"unknown key {k!r} in {where or 'dataset config'}; the keys are: "
                             f"{', '.join(sorted(base))}", field=key)
        if isinstance(base[k], dict):
            if not isinstance(v, dict):
                raise InputError(f"must be a table, got {v!r}", field=key)
            out[k] = _merge(base[k], v, key)
        else:
            out[k] = v
    return out


def _scalar(v: float, key: str, *, lo: float, hi: float) -> None:
    if not (math.isfinite(v) and lo <= v <= hi):
        raise InputError(f"must be in [{lo}, {hi}], got {v}", field=key)


def _range(r: Range, key: str, *, lo: float, hi: float, open_lo: bool = False) -> None:
    a, b = r
    ok_lo = a > lo if open_lo else a >= lo
    if not (ok_lo and a <= b <= hi):
        bound = f"({lo}" if open_lo else f"[{lo}"
        raise InputError(f"must be [low, high] with low <= high inside {bound}, {hi}], got {list(r)}", field=key)


def _int_range(r: IntRange, key: str, *, lo: int) -> None:
    if not lo <= r[0] <= r[1]:
        raise InputError(f"must be [low, high] integers with {lo} <= low <= high, got {list(r)}", field=key)


def _choices(values: tuple[str, ...], allowed: tuple[str, ...], key: str) -> None:
    if not values:
        raise InputError("must name at least one choice", field=key)
    bad = [v for v in values if v not in allowed]
    if bad:
        raise InputError(f"unknown {', '.join(map(repr, bad))}; choose from {', '.join(allowed)}", field=key)
