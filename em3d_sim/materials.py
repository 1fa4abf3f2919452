"""The material library (``em3d_core/materials.toml``) and its mapping onto polarized Mitsuba BSDFs.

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

import functools
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.errors import InputError
from em3d_sim.scene import Material, material_from_dict, read_toml

LIBRARY_PATH = Path(__file__).resolve().parents[1] / "em3d_core" / "materials.toml"
#: BSDF plugins that depolarize: never emitted by :func:`bsdf_dict`
DEPOLARIZING_BSDFS = frozenset({"roughdielectric", "diffuse", "plastic", "roughplastic", "thindielectric",
                                "principled"})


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
    dict mapping name -> :class:`~em3d_sim.scene.Material` (ior near 800 nm, model, parameters).
    """
    return dict(_load(str(path or LIBRARY_PATH)))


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
