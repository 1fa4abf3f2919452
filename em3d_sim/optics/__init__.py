"""Optics of the EM3D camera: DOE design, depth-dependent double-helix PSF stack, calibration.

Public API (imported lazily so that ``import em3d_sim.optics`` stays light):

- :func:`build_psf_stack` (camera, *, n_depths=64, cache_dir=None, progress=False) -> :class:`PSFStack`
- :func:`calibrate` (camera, stack) -> :class:`em3d_core.camera.Calibration`
- :class:`PSFStack`
"""
from __future__ import annotations

from typing import Any

from em3d_core.psf_stack import PSFStack

__all__ = ["PSFStack", "build_psf_stack", "calibrate"]


def __getattr__(name: str) -> Any:
    if name == "build_psf_stack":
        from em3d_sim.optics.build import build_psf_stack
        return build_psf_stack
    if name == "calibrate":
        from em3d_sim.optics.calibration import calibrate
        return calibrate
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
