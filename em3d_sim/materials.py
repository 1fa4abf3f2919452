"""Materials: the :class:`Material` and :class:`Texture` dataclasses, their validation from a TOML table
(a library entry or a scene's inline table), the library (``em3d_core/materials.toml``), and the mapping
onto polarized Mitsuba BSDFs. :mod:`em3d_sim.scene` resolves its objects' materials here.

Every model maps onto a BSDF that carries the full Mueller matrix (docs/design.md, "Scene files"):

============================  ========================================================================
``diffuse_polarized``         ``pplastic`` with ``specular_reflectance = 0``: a depolarized body
                              term between the Fresnel transmissions in and out of the surface, whose
                              exitance DoLP is the paper's Eq. 2 (checked in tests/sim/test_render.py)
``plastic``                   ``pplastic`` with its GGX specular lobe (``alpha`` = roughness)
``conductor``                 ``roughconductor`` (``conductor`` when roughness = 0) with the complex
                              index ``eta + i k`` at 800 nm set explicitly (the mono variant has no
                              spectral metal tables); the metal's name is recorded
``dielectric``                smooth ``dielectric`` (glass): Fresnel reflection and refraction
============================  ========================================================================

Mitsuba's ``roughdielectric``, ``diffuse``, ``plastic``, ``roughplastic``, ``thindielectric`` and
``principled`` depolarize and are never used. This module builds plain dicts (no Mitsuba import);
an albedo texture enters as a ``{"type": "bitmap", "data": (H, W) ndarray}`` placeholder that the
renderer turns into a Mitsuba tensor.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.errors import InputError
from em3d_core.io import read_toml
from em3d_core.material_id import MATERIALS_PATH
from em3d_sim.fields import in_range, no_unknown, nonneg, positive, table, text

MODELS = ("diffuse_polarized", "plastic", "conductor", "dielectric")
TEXTURES = ("noise", "checker", "image")
#: the library: ``em3d_core/materials.toml``, shared with the core's material identification
LIBRARY_PATH = MATERIALS_PATH
#: BSDF plugins that depolarize: never emitted by :func:`bsdf_dict`
DEPOLARIZING_BSDFS = frozenset({"roughdielectric", "diffuse", "plastic", "roughplastic", "thindielectric",
                                "principled"})
#: keys of an inline material table of a scene
_MATERIAL_KEYS = {"model", "ior", "albedo", "roughness", "k", "metal", "texture", "source", "note", "base", "name"}


@dataclass(frozen=True)
class Texture:
    """Albedo modulation: ``albedo * (1 + contrast * t)``, t in [-1, 1] (noise, checker) or the image.

    ``scale_m`` is the feature size (noise correlation length, checker square side) in metres, or for
    an image the side of the surface area one copy of the image covers.
    """

    kind: str
    scale_m: float = 0.005
    contrast: float = 0.1
    path: Path | None = None


@dataclass(frozen=True)
class Material:
    """A resolved material: the model, its refractive index near 800 nm and its parameters."""

    name: str
    model: str
    ior: float
    albedo: float = 0.5
    roughness: float = 0.1
    k: float = 0.0
    metal: str = ""
    texture: Texture | None = None
    source: str = ""


@functools.lru_cache(maxsize=4)
def _load(path: str) -> dict[str, Material]:
    p = Path(path)
    data = read_toml(p, what="material library")
    lib = {}
    for name, entry in data.items():
        if not isinstance(entry, dict):
            raise InputError(f"must be a table, got {type(entry).__name__}", path=p, field=name)
        allowed = {"model", "ior", "albedo", "roughness", "k", "metal", "texture", "source", "note",
                   "ns_range"}        # ns_range: the core's material identification (not rendered)
        unknown = sorted(set(entry) - allowed)
        if unknown:
            raise InputError(f"unknown key {unknown[0]!r}", path=p, field=f"{name}.{unknown[0]}")
        if not entry.get("source"):
            raise InputError("every library material must state the source of its ior", path=p,
                             field=f"{name}.source")
        try:
            render_keys = {k: v for k, v in entry.items() if k not in ("note", "ns_range")}
            lib[name] = material_from_dict({**render_keys, "name": name}, key=name, base_dir=p.parent)
        except InputError as exc:
            raise InputError(exc.detail, path=p, field=exc.field) from None
    return lib


def load_library(path: str | Path | None = None) -> dict[str, Material]:
    """The named materials of ``em3d_core/materials.toml`` (or ``path``), validated.

    Returns
    -------
    dict mapping name -> :class:`Material` (ior near 800 nm, model, parameters).
    """
    return dict(_load(str(path or LIBRARY_PATH)))


def resolve_material(value: Any, library: dict[str, Material], key: str, base_dir: Path) -> Material:
    """A library name, or an inline table (optionally ``base = NAME`` plus overrides), as a Material."""
    if isinstance(value, str):
        if value not in library:
            raise InputError(f"unknown material {value!r}; the library has {', '.join(sorted(library))}",
                             field=key)
        return library[value]
    table(value, key)
    no_unknown(value, _MATERIAL_KEYS, key)
    base: dict[str, Any] = {}
    if "base" in value:
        bname = text(value["base"], f"{key}.base")
        if bname not in library:
            raise InputError(f"unknown material {bname!r}; the library has {', '.join(sorted(library))}",
                             field=f"{key}.base")
        base = dataclasses.asdict(library[bname])
        base["texture"] = library[bname].texture
    merged = {**base, **{k: v for k, v in value.items() if k not in ("base", "note")}}
    merged.setdefault("name", value.get("base", "inline"))
    return material_from_dict(merged, key=key, base_dir=base_dir)


def material_from_dict(d: dict[str, Any], *, key: str, base_dir: Path | None = None) -> Material:
    """Validate one material table (library entry or inline) into a :class:`Material`."""
    model = text(d.get("model", ""), f"{key}.model")
    if model not in MODELS:
        raise InputError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}", field=f"{key}.model")
    if "ior" not in d:
        raise InputError("missing ior (refractive index near 800 nm)", field=f"{key}.ior")
    ior = positive(d["ior"], f"{key}.ior")
    if model != "conductor" and not ior > 1.0:
        raise InputError(f"a dielectric index must exceed 1, got {ior}", field=f"{key}.ior")
    kw: dict[str, Any] = {"name": text(d.get("name", "inline"), f"{key}.name"), "model": model, "ior": ior,
                          "source": text(d.get("source", ""), f"{key}.source")}
    if "albedo" in d:
        kw["albedo"] = in_range(d["albedo"], 0, 1, f"{key}.albedo")
    if "roughness" in d:
        kw["roughness"] = in_range(d["roughness"], 0, 1, f"{key}.roughness")
    if "k" in d:
        kw["k"] = nonneg(d["k"], f"{key}.k")
    if "metal" in d:
        kw["metal"] = text(d["metal"], f"{key}.metal")
    if model == "conductor" and not kw.get("k", 0) > 0:
        raise InputError("a conductor needs its extinction coefficient k > 0 at 800 nm", field=f"{key}.k")
    tex = d.get("texture")
    if isinstance(tex, Texture) or tex is None:
        kw["texture"] = tex
    else:
        kw["texture"] = _texture(tex, f"{key}.texture", base_dir)
    return Material(**kw)


def _texture(d: Any, key: str, base_dir: Path | None) -> Texture:
    table(d, key)
    kind = text(d.get("kind", ""), f"{key}.kind")
    if kind not in TEXTURES:
        raise InputError(f"unknown texture kind {kind!r}; choose one of {', '.join(TEXTURES)}", field=f"{key}.kind")
    no_unknown(d, {"kind", "scale_m", "contrast"} | ({"path"} if kind == "image" else set()), key)
    kw: dict[str, Any] = {"kind": kind, "scale_m": positive(d.get("scale_m", 0.005), f"{key}.scale_m"),
                          "contrast": in_range(d.get("contrast", 0.1), 0, 1, f"{key}.contrast")}
    if kind == "image":
        if "path" not in d:
            raise InputError("an image texture needs 'path'", field=f"{key}.path")
        rel = text(d["path"], f"{key}.path")
        p = ((base_dir or Path.cwd()) / rel).resolve()
        if not p.is_file():
            raise InputError(f"texture image {rel!r} not found", field=f"{key}.path")
        kw["path"] = p
    return Texture(**kw)


def bsdf_dict(material: Material, *, albedo_map: np.ndarray | None = None) -> dict[str, Any]:
    """Mitsuba BSDF dict for ``material``.

    Parameters
    ----------
    material : Material
    albedo_map : (H, W) ndarray, optional
        Diffuse reflectance over the surface's UV square (row 0 = v 0), values in [0, 1]; replaces
        the constant ``material.albedo`` (diffuse_polarized, plastic).

    Returns
    -------
    dict, a Mitsuba plugin description (``type`` is pplastic, roughconductor, conductor or
    dielectric), two-sided where the surface can be seen from both sides.
    """
    if material.model in ("diffuse_polarized", "plastic"):
        refl: Any = float(material.albedo)
        if albedo_map is not None:
            refl = {"type": "bitmap", "data": np.asarray(albedo_map, dtype=np.float32), "raw": True,
                    "filter_type": "bilinear", "wrap_mode": "repeat"}
        d: dict[str, Any] = {"type": "pplastic", "diffuse_reflectance": refl, "int_ior": float(material.ior),
                             "ext_ior": 1.0, "distribution": "ggx",
                             "alpha": float(max(material.roughness, 1e-3))}
        d["specular_reflectance"] = 0.0 if material.model == "diffuse_polarized" else 1.0
        return {"type": "twosided", "bsdf": d}
    if material.model == "conductor":
        if material.roughness > 0:
            d = {"type": "roughconductor", "distribution": "ggx", "alpha": float(material.roughness)}
        else:
            d = {"type": "conductor"}
        d.update(eta=float(material.ior), k=float(material.k))
        return {"type": "twosided", "bsdf": d}
    if material.model == "dielectric":
        return {"type": "dielectric", "int_ior": float(material.ior), "ext_ior": 1.0}
    raise InputError(f"unknown model {material.model!r}", field="material.model")
