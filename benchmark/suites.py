"""Benchmark suites (``benchmark/suites.toml``): the runs of a suite, each a scene plus its changes.

A :class:`Run` names a scene file of the checkout's top-level ``scenes/`` (:data:`SCENES_DIR`;
``$EM3D_SCENES_DIR`` for an installed package), an optional sensor window and sample count, and the
scene keys it replaces (dotted paths into the scene TOML: ``objects.0.position.2``). Sweeps expand to
runs; groups gather runs whose surface indices are compared (repeatability over poses, separation
between materials). Generated runs (``[[SUITE.generated]]``) carry a scene drawn by the dataset
generator's randomizer (:func:`em3d_sim.dataset.randomize.randomize_sample`) from a dataset
configuration beside this file, with a fixed seed: scenes no parameter of the reconstruction was
tuned on.
"""
from __future__ import annotations

import copy
import fnmatch
import itertools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from em3d_core.errors import InputError
from em3d_core.io import read_toml

#: the shipped scene files (each mirrors a figure of the paper): the checkout's top-level ``scenes/``,
#: where users keep and edit them too; ``$EM3D_SCENES_DIR`` points an installed package at a copy
SCENES_DIR = Path(os.environ.get("EM3D_SCENES_DIR") or Path(__file__).resolve().parents[1] / "scenes")
SUITES_FILE = Path(__file__).with_name("suites.toml")
#: dataset configurations of generated runs are named relative to this folder (``benchmark/``)
CONFIG_DIR = SUITES_FILE.parent
GROUP_KINDS = ("repeatability", "distinct")


@dataclass(frozen=True)
class Run:
    """One benchmark run: a scene file with its changes.

    Attributes
    ----------
    name : unique name in the suite (the scene's name, or ``SCENE-<variable>-<i>`` for sweeps).
    scene : the scene's stem (``scenes/<scene>.toml``).
    roi : sensor window (x, y, width, height) in pixels, or None for the scene file's.
    spp : samples per pixel, or None for the scene file's.
    changes : dotted scene key -> value, applied in order.
    variable : the swept quantity (sweeps only), ``x`` its plotted value.
    scene_json : generated runs only: the scene description (``scenes/*.toml`` schema, texture
        paths absolute) as JSON text, which replaces the scene file (JSON keeps the run hashable).
    config : generated runs only: the dataset configuration it was drawn from (relative to
        :data:`CONFIG_DIR`).
    """

    name: str
    scene: str
    roi: tuple[int, int, int, int] | None = None
    spp: int | None = None
    changes: dict[str, Any] = field(default_factory=dict)
    variable: str | None = None
    x: float | None = None
    scene_json: str | None = None
    config: str | None = None

    @property
    def scene_path(self) -> Path:
        """The scene file, or for a generated run the dataset configuration it was drawn from."""
        if self.config is not None:
            return CONFIG_DIR / self.config
        return SCENES_DIR / f"{self.scene}.toml"

    def scene_data(self) -> dict[str, Any]:
        """The parsed scene (before the run's changes): the generated description or the scene file."""
        if self.scene_json is not None:
            return json.loads(self.scene_json)
        return read_toml(self.scene_path, what="scene file")

    @property
    def description(self) -> str:
        """A generated run's one-line description (window, then each object); empty for the others."""
        return json.loads(self.scene_json).get("description", "") if self.scene_json is not None else ""


@dataclass(frozen=True)
class Group:
    """Runs whose n_s are compared: ``repeatability`` (spread) or ``distinct`` (separation)."""

    name: str
    kind: str
    runs: tuple[str, ...]


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    runs: tuple[Run, ...]
    groups: tuple[Group, ...] = ()
    includes: tuple[str, ...] = ()       # suites whose runs (and gates) this one holds too


def suite_names(path: Path = SUITES_FILE) -> list[str]:
    return list(_read(path))


def load_suite(name: str, *, path: Path = SUITES_FILE) -> Suite:
    """The suite ``name`` of ``path`` with its sweeps expanded and its included suite's runs first.

    Raises
    ------
    InputError
        Unknown suite, unknown scene file, malformed entries, duplicate run names, a group matching
        no run.
    """
    data = _read(path)
    if name not in data:
        raise InputError(f"unknown suite {name!r}; choose one of {', '.join(data)}", field="--suite")
    return _build(name, data, path, seen=())


def apply_changes(scene: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """A copy of the parsed scene TOML ``scene`` with each dotted key of ``changes`` set.

    Keys walk tables by name and arrays by index (``objects.0.position.2``); a missing table on the
    way is created; setting into a material given by name turns it into an inline table starting from
    that library entry (``base = NAME``).

    Raises
    ------
    InputError
        An index outside an array or a path through a value that is neither table nor array.
    """
    out = copy.deepcopy(scene)
    for key, value in changes.items():
        parts = key.split(".")
        node: Any = out
        for part in parts[:-1]:
            child = _get(node, part, key)
            if child is None:
                child = {}
                _set(node, part, child, key)
            if isinstance(child, str) and part == "material":   # named material -> inline with base
                child = {"base": child}
                _set(node, part, child, key)
            node = child
        _set(node, parts[-1], copy.deepcopy(value), key)
    return out


# ------------------------------------------------------------------------------------------ private
def _read(path: Path) -> dict[str, Any]:
    return read_toml(path, what="suites file")


def _build(name: str, data: dict[str, Any], path: Path, seen: tuple[str, ...]) -> Suite:
    if name in seen:
        raise InputError(f"suite {name!r} includes itself", path=path, field=f"{name}.include")
    s = data[name]
    runs: list[Run] = []
    groups: list[Group] = []
    includes: tuple[str, ...] = ()
    if "include" in s:
        if s["include"] not in data:
            raise InputError(f"includes unknown suite {s['include']!r}", path=path, field=f"{name}.include")
        inc = _build(s["include"], data, path, seen + (name,))
        runs.extend(inc.runs)
        groups.extend(inc.groups)
        includes = (inc.name,) + inc.includes
    default_spp = s.get("spp")
    for i, r in enumerate(s.get("runs", [])):
        where = f"{name}.runs[{i}]"
        runs.append(Run(name=r.get("name", r.get("scene", "")), scene=_scene(r, path, where),
                        roi=_roi(r, path, where), spp=r.get("spp", default_spp), changes=dict(r.get("set", {}))))
    for i, sw in enumerate(s.get("sweeps", [])):
        runs.extend(_expand(sw, default_spp, path, f"{name}.sweeps[{i}]"))
    for i, g in enumerate(s.get("generated", [])):
        runs.extend(_generate(g, default_spp, path, f"{name}.generated[{i}]"))
    names = [r.name for r in runs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"run name {dup[0]!r} repeats; give the runs distinct names", path=path, field=name)
    for i, g in enumerate(s.get("groups", [])):
        where = f"{name}.groups[{i}]"
        if g.get("kind") not in GROUP_KINDS:
            raise InputError(f"kind must be one of {', '.join(GROUP_KINDS)}", path=path, field=f"{where}.kind")
        members = tuple(n for n in names if any(fnmatch.fnmatchcase(n, pat) for pat in g.get("runs", [])))
        if not members:
            raise InputError(f"matches no run of suite {name!r}", path=path, field=f"{where}.runs")
        groups.append(Group(name=g["name"], kind=g["kind"], runs=members))
    return Suite(name=name, description=s.get("description", ""), runs=tuple(runs), groups=tuple(groups),
                 includes=includes)


def _expand(sw: dict[str, Any], default_spp: int | None, path: Path, where: str) -> list[Run]:
    scene = _scene(sw, path, where)
    vary = sw.get("vary", {})
    if not vary or not all(isinstance(v, list) and v for v in vary.values()):
        raise InputError("needs `vary`: dotted keys -> non-empty lists", path=path, field=f"{where}.vary")
    keys = list(vary)
    if sw.get("zip", False):
        lengths = {len(vary[k]) for k in keys}
        if len(lengths) != 1:
            raise InputError("zipped lists must have equal lengths", path=path, field=f"{where}.vary")
        combos = list(zip(*(vary[k] for k in keys)))
    else:
        combos = list(itertools.product(*(vary[k] for k in keys)))
    variable = sw.get("variable", keys[0].rsplit(".", 1)[-1])
    x_key = sw.get("x")
    if x_key is not None and x_key not in keys:
        raise InputError(f"x must be one of the varied keys {keys}", path=path, field=f"{where}.x")
    runs = []
    for i, combo in enumerate(combos):
        changes = dict(sw.get("set", {}))
        changes.update(dict(zip(keys, combo)))
        x = float(changes[x_key]) if x_key is not None else float(i)
        runs.append(Run(name=f"{scene}-{variable}-{i}", scene=scene, roi=_roi(sw, path, where),
                        spp=sw.get("spp", default_spp), changes=changes, variable=variable, x=x))
    return runs


def _generate(g: dict[str, Any], default_spp: int | None, path: Path, where: str) -> list[Run]:
    """Runs ``PREFIX-000`` .. of a ``[[SUITE.generated]]`` entry: samples ``first`` .. ``first + n - 1``
    of the dataset configuration ``config`` with seed ``seed`` (``set``: dotted keys of the
    configuration replaced first)."""
    from em3d_sim.dataset.config import config_from_dict
    from em3d_sim.dataset.randomize import randomize_sample

    unknown = sorted(set(g) - {"config", "seed", "n", "first", "set", "prefix", "spp"})
    if unknown:
        raise InputError(f"unknown key {unknown[0]!r}; the keys are config, seed, n, first, set, prefix, spp",
                         path=path, field=f"{where}.{unknown[0]}")
    cfg_name = g.get("config")
    cfg_path = CONFIG_DIR / str(cfg_name)
    if not isinstance(cfg_name, str) or not cfg_path.is_file():
        raise InputError(f"no dataset configuration {cfg_path}", path=path, field=f"{where}.config")
    for key in ("seed", "n"):
        if isinstance(g.get(key), bool) or not isinstance(g.get(key), int) or g[key] < 0:
            raise InputError(f"must be an integer >= 0, got {g.get(key)!r}", path=path, field=f"{where}.{key}")
    first = g.get("first", 0)
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise InputError(f"must be an integer >= 0, got {first!r}", path=path, field=f"{where}.first")
    data = apply_changes(read_toml(cfg_path, what="dataset configuration"), dict(g.get("set", {})))
    data["seed"] = g["seed"]
    mats = data.get("materials", {})
    if isinstance(mats.get("texture_images"), list):      # image paths name files of the scenes folder
        mats["texture_images"] = [str(SCENES_DIR / p) if isinstance(p, str) else p for p in mats["texture_images"]]
    cfg = config_from_dict(data, path=cfg_path)
    prefix = g.get("prefix", f"gen{g['seed']}")
    runs = []
    for index in range(first, first + g["n"]):
        spec = randomize_sample(cfg, index)
        scene = _with_texture_sources(spec["scene"], spec["textures"])
        name = f"{prefix}-{index:03d}"
        scene["name"] = name
        scene["description"] = (f"{describe_scene(scene, cfg.materials.texture_image_feature_px)} "
                                f"(sample {index} of {cfg_name}, seed {cfg.seed})")
        runs.append(Run(name=name, scene=name, spp=g.get("spp", default_spp),
                        scene_json=json.dumps(scene, sort_keys=True), config=cfg_name))
    return runs


def _with_texture_sources(scene: dict[str, Any], sources: dict[str, str]) -> dict[str, Any]:
    """``scene`` with each image texture's file name (beside a dataset sample) replaced by its source."""
    out = copy.deepcopy(scene)
    for obj in out["objects"]:
        mat = obj.get("material")
        tex = mat.get("texture") if isinstance(mat, dict) else None
        if isinstance(tex, dict) and tex.get("kind") == "image":
            tex["path"] = sources[tex["path"]]
    return out


def describe_scene(scene: dict[str, Any], image_feature_px: float) -> str:
    """One line: the window, then per scored object its shape, material, distance and texture.

    ``"768 px; sphere plastic(n 1.52) 0.83 m image:brick 1.2 mm c0.35; box glass 1.41 m; + wall"``
    (texture feature size in mm, for an image ``image_feature_px`` of its pixels; ``c`` its contrast;
    a library material by its name; the block of a discontinuity sample's step as ``step H mm``).
    """
    from em3d_sim.dataset.randomize import image_width_px

    roi = scene.get("camera", {}).get("roi")
    parts = [f"{roi[2]} px" if roi and roi[2] == roi[3] else f"{roi[2]}x{roi[3]} px" if roi else "scene window"]
    for obj in scene["objects"]:
        if not obj.get("score", True):
            parts.append(f"+ {obj.get('name', 'unscored')}")
            continue
        mat = obj["material"]
        if isinstance(mat, str):
            mdesc, tex = mat, None
        else:
            mdesc, tex = f"{mat['model']}(n {mat['ior']:.2f})", mat.get("texture")
        shape = f"step {obj['size'][2] * 1e3:.0f} mm" if obj.get("name") == "step" else obj["shape"]
        d = f"{shape} {mdesc} {obj['position'][2]:.2f} m"
        if tex:
            feature_m = tex["scale_m"]
            kind = tex["kind"]
            if kind == "image":
                feature_m = tex["scale_m"] * image_feature_px / image_width_px(tex["path"])
                kind = f"image:{Path(tex['path']).stem}"
            d += f" {kind} {feature_m * 1e3:.2g} mm c{tex['contrast']:.2f}"
        parts.append(d)
    return "; ".join(parts)


def _scene(entry: dict[str, Any], path: Path, where: str) -> str:
    scene = entry.get("scene")
    if not isinstance(scene, str) or not (SCENES_DIR / f"{scene}.toml").is_file():
        raise InputError(f"no scene file {SCENES_DIR / f'{scene}.toml'} (an installed package finds the scene "
                         f"files through $EM3D_SCENES_DIR)", path=path, field=f"{where}.scene")
    return scene


def _roi(entry: dict[str, Any], path: Path, where: str) -> tuple[int, int, int, int] | None:
    roi = entry.get("roi")
    if roi is None:
        return None
    if not (isinstance(roi, list) and len(roi) == 4 and all(isinstance(v, int) for v in roi)):
        raise InputError(f"must be [x, y, width, height] in pixels, got {roi!r}", path=path, field=f"{where}.roi")
    return tuple(roi)


def _get(node: Any, part: str, key: str) -> Any:
    if isinstance(node, dict):
        return node.get(part)
    if isinstance(node, list):
        idx = _index(node, part, key)
        return node[idx]
    raise InputError(f"cannot walk into {type(node).__name__} at {part!r}", field=key)


def _set(node: Any, part: str, value: Any, key: str) -> None:
    if isinstance(node, dict):
        node[part] = value
    elif isinstance(node, list):
        node[_index(node, part, key)] = value
    else:
        raise InputError(f"cannot set {part!r} in a {type(node).__name__}", field=key)


def _index(node: list, part: str, key: str) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise InputError(f"{part!r} is not an index of an array of {len(node)}", field=key)
    return int(part)
