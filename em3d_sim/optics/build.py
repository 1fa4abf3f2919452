"""From a camera to its PSF stack: DOE design, polychromatic kernels over depth, the on-disk cache.

``build_psf_stack(camera)`` is the entry point; it is cached on disk under a key that hashes every
optics, illumination and pixel-pitch parameter, the numerical sampling and the source of the optics
code, so a later simulation never recomputes an identical stack and a changed parameter never
reuses a stale one. The cache directory is ``$EM3D_CACHE_DIR`` or ``~/.cache/em3d``; files are
``psf_stack-<key>.npz`` (the :class:`PSFStack` arrays) with ``psf_stack-<key>.json`` (the design
report and settings) beside it, and ``doe-<key>.npz/json``: the DOE design, which depends on the
optics alone (a changed spectrum or pixel pitch reuses it).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.camera import Camera
from em3d_sim.optics.doe import (OptimizationSettings, evaluate_design, optimize_doe, quantization_efficiency,
                                 quantize_phase)
from em3d_sim.optics.propagation import PupilGrid, defocus_zeta
from em3d_sim.optics.psf import PSFSettings, polychromatic_psfs, stack_depths
from em3d_core.psf_stack import PSFStack

CODE_VERSION = "1"
_CODE_FILES = ("build.py", "doe.py", "lobes.py", "propagation.py", "psf.py")


@dataclass
class DOEDesign:
    """The designed DOE and how the optimization changed it.

    psi_initial : (n, n) Eq. S4 phase (rad, [0, 2 pi)) at the design wavelength.
    psi_optimized : (n, n) phase after the Fig. S4 optimization (continuous).
    psi : (n, n) the element as built: ``psi_optimized`` quantized to ``optics.phase_levels``.
    grid : the pupil sampling.
    report : gains of peak / contrast / main-lobe energy, quantization efficiency, history, timing.
    """

    psi_initial: np.ndarray
    psi_optimized: np.ndarray
    psi: np.ndarray
    grid: PupilGrid
    report: dict[str, Any] = field(default_factory=dict)


def design_doe(camera: Camera, *, settings: PSFSettings = PSFSettings()) -> DOEDesign:
    """Eq. S4 phase, Fig. S4 optimization over the design range, quantization to the phase levels.

    Returns a :class:`DOEDesign` whose ``report`` gives, averaged over 9 depths uniform in 1/z over
    the rotation range (monochromatic at the design wavelength, like the paper), the relative change of the
    main-lobe peak intensity, of the main-lobe / side-lobe contrast and of the main-lobe energy, for
    the optimized continuous element and for the quantized one, and the quantization efficiency.
    """
    o = camera.optics
    t0 = time.perf_counter()
    grid = PupilGrid(settings.pupil_samples, o.aperture_diameter_m)
    design_z = stack_depths(o.depth_min_m, o.depth_max_m, o.optimize_depths + 2 * settings.design_margin_steps,
                            margin_steps=settings.design_margin_steps)
    opt = OptimizationSettings(depths_m=tuple(design_z),
                               iterations=o.optimize_iterations, end_weight=o.optimize_end_weight,
                               target=o.optimize_target, pad_factor=settings.design_pad_factor)
    res = optimize_doe(grid, n_foci=o.doe_foci, n_zones=o.doe_zones, epsilon=o.doe_epsilon,
                       wavelength_m=o.design_wavelength_m, focus_distance_m=o.focus_distance_m,
                       settings=opt)
    psi = quantize_phase(res.psi_optimized, o.phase_levels)
    aperture = grid.aperture()
    # figures of merit at the paper's 9 depths over the rotation range (uniform in 1/z)
    eval_z = stack_depths(o.depth_min_m, o.depth_max_m, 9)
    zetas = defocus_zeta(eval_z, focus_distance_m=o.focus_distance_m, wavelength_m=o.design_wavelength_m,
                         pupil_radius_m=o.aperture_diameter_m / 2)
    q_init = evaluate_design(res.psi_initial, aperture, zetas, res.sigma, opt)
    q_opt = evaluate_design(res.psi_optimized, aperture, zetas, res.sigma, opt)
    q_q = evaluate_design(psi, aperture, zetas, res.sigma, opt)

    def gains(q: dict[str, float]) -> dict[str, float]:
        return {f"{k}_gain": q[k] / q_init[k] - 1.0 for k in ("peak", "contrast", "main_energy")}

    report = {
        "design_depths_m": list(opt.depths_m),
        "evaluation_depths_m": list(eval_z),
        "weights_end_relative": opt.end_weight,
        "target": opt.target,
        "iterations": opt.iterations,
        "target_sigma_fft_samples": res.sigma,
        "initial": q_init,
        "optimized": q_opt,
        "quantized": q_q,
        "optimized_gains": gains(q_opt),
        "quantized_gains": gains(q_q),
        "phase_levels": o.phase_levels,
        "quantization_efficiency": (quantization_efficiency(res.psi_optimized, psi, aperture)
                                    if o.phase_levels else 1.0),
        "quantization_efficiency_theory": float(np.sinc(1.0 / o.phase_levels) ** 2) if o.phase_levels else 1.0,
        "quantization_main_energy_loss": 1.0 - q_q["main_energy"] / q_opt["main_energy"],
        "history": res.history,
        "time_s": time.perf_counter() - t0,
    }
    return DOEDesign(psi_initial=res.psi_initial, psi_optimized=res.psi_optimized, psi=psi, grid=grid,
                     report=report)


def design_key(camera: Camera, *, settings: PSFSettings = PSFSettings()) -> str:
    """Hex key (16 chars) of what the DOE design depends on: the optics, the pupil sampling and the code."""
    src = hashlib.sha256()
    here = Path(__file__).parent
    for name in _CODE_FILES:
        src.update((here / name).read_bytes())
    payload = {"optics": dataclasses.asdict(camera.optics), "pupil_samples": settings.pupil_samples,
               "design_pad_factor": settings.design_pad_factor,
               "design_margin_steps": settings.design_margin_steps, "code_version": CODE_VERSION,
               "code_sha256": src.hexdigest()}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def cached_design(camera: Camera, *, settings: PSFSettings = PSFSettings(),
                  cache_dir: str | Path | None = None) -> DOEDesign:
    """:func:`design_doe` through the on-disk cache (``doe-<key>.npz`` with its report as JSON)."""
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = design_key(camera, settings=settings)
    npz, meta = d / f"doe-{key}.npz", d / f"doe-{key}.json"
    grid = PupilGrid(settings.pupil_samples, camera.optics.aperture_diameter_m)
    if npz.is_file() and meta.is_file():
        try:
            with np.load(npz) as z:
                return DOEDesign(psi_initial=z["psi_initial"], psi_optimized=z["psi_optimized"], psi=z["psi"],
                                 grid=grid, report=json.loads(meta.read_text()))
        except (OSError, ValueError, KeyError):
            pass                                   # a corrupt cache file is recomputed
    design = design_doe(camera, settings=settings)
    from em3d_core.io import atomic_path, write_json
    with atomic_path(npz) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, psi_initial=design.psi_initial, psi_optimized=design.psi_optimized,
                                psi=design.psi)
    write_json(meta, design.report)
    return design


def compute_psf_stack(camera: Camera, *, n_depths: int = 64, settings: PSFSettings = PSFSettings(),
                      design: DOEDesign | None = None, progress: bool = False) -> tuple[PSFStack, dict[str, Any]]:
    """Compute (no cache) the PSF stack of ``camera`` on ``n_depths`` depths uniform in 1/z.

    Returns the :class:`PSFStack` and a report (DOE design report, timings, captured energy).
    """
    o, ill = camera.optics, camera.illumination
    t0 = time.perf_counter()
    if design is None:
        design = design_doe(camera, settings=settings)
    t1 = time.perf_counter()
    depths = stack_depths(o.depth_min_m, o.depth_max_m, n_depths, margin_steps=settings.margin_steps)
    lam = ill.wavelengths_m()
    psf, info = polychromatic_psfs(design.psi, design.grid, depths, wavelengths_m=lam, weights=ill.weights(),
                                   design_wavelength_m=o.design_wavelength_m,
                                   focus_distance_m=o.focus_distance_m, image_distance_m=o.image_distance_m,
                                   pixel_pitch_m=camera.sensor.pixel_pitch_m,
                                   diffraction_efficiency=o.diffraction_efficiency if o.mix_undiffracted else 1.0,
                                   settings=settings,
                                   progress=progress)
    t2 = time.perf_counter()
    stack = PSFStack(depths_m=depths, psf=psf, pixel_pitch_m=camera.sensor.pixel_pitch_m, wavelengths_m=lam)
    report = {"doe": design.report, "captured_energy": info["captured"],
              "timings_s": {"doe_design": t1 - t0, "psf_kernels": t2 - t1}}
    return stack, report


def cache_key(camera: Camera, *, n_depths: int, settings: PSFSettings = PSFSettings()) -> str:
    """Hex key (16 chars) of everything the stack depends on: optics, illumination, pixel pitch,
    sampling settings, depth count and the optics code's source."""
    src = hashlib.sha256()
    here = Path(__file__).parent
    for name in _CODE_FILES:
        src.update((here / name).read_bytes())
    payload = {
        "optics": dataclasses.asdict(camera.optics),
        "illumination": dataclasses.asdict(camera.illumination),
        "pixel_pitch_m": camera.sensor.pixel_pitch_m,
        "n_depths": n_depths,
        "settings": dataclasses.asdict(settings),
        "code_version": CODE_VERSION,
        "code_sha256": src.hexdigest(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def default_cache_dir() -> Path:
    """``$EM3D_CACHE_DIR`` or ``~/.cache/em3d``."""
    env = os.environ.get("EM3D_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "em3d"


def cache_paths(camera: Camera, *, n_depths: int = 64, cache_dir: str | Path | None = None,
                settings: PSFSettings = PSFSettings()) -> tuple[Path, Path]:
    """(npz, json) cache file paths of ``camera``'s stack."""
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = cache_key(camera, n_depths=n_depths, settings=settings)
    return d / f"psf_stack-{key}.npz", d / f"psf_stack-{key}.json"


def build_psf_stack(camera: Camera, *, n_depths: int = 64, cache_dir: str | Path | None = None,
                    progress: bool = False, settings: PSFSettings = PSFSettings(),
                    design: DOEDesign | None = None) -> PSFStack:
    """The PSF stack of ``camera``: loaded from the on-disk cache, or computed and cached.

    Parameters
    ----------
    camera : the camera (optics, illumination and the sensor's pixel pitch matter).
    n_depths : depths of the grid, uniform in 1/z; ``settings.margin_steps`` of them lie beyond
        each end of the design range ``optics.depth_min_m .. depth_max_m``.
    cache_dir : cache directory (default ``$EM3D_CACHE_DIR`` or ``~/.cache/em3d``).
    progress : show a progress bar while computing.
    settings : numerical sampling (:class:`PSFSettings`).
    design : the camera's :func:`design_doe` result when the caller already has it (saves its time
        on a cache miss; it must come from the same camera and settings).

    Returns
    -------
    PSFStack with ``key`` set to the cache key.
    """
    npz, meta = cache_paths(camera, n_depths=n_depths, cache_dir=cache_dir, settings=settings)
    key = npz.stem.split("-", 1)[1]
    if npz.is_file():
        try:
            return dataclasses.replace(PSFStack.load(npz), key=key)
        except (OSError, ValueError, KeyError):
            pass                                   # a corrupt cache file is recomputed
    if design is None:
        design = cached_design(camera, settings=settings, cache_dir=cache_dir)
    stack, report = compute_psf_stack(camera, n_depths=n_depths, settings=settings, design=design,
                                      progress=progress)
    stack = dataclasses.replace(stack, key=key)
    stack.save(npz)
    from em3d_core.io import write_json
    write_json(meta, {"key": key, "settings": dataclasses.asdict(settings), "n_depths": n_depths,
                      "optics": dataclasses.asdict(camera.optics),
                      "illumination": dataclasses.asdict(camera.illumination),
                      "pixel_pitch_m": camera.sensor.pixel_pitch_m, "report": report})
    return stack


def cached_report(stack: PSFStack, *, cache_dir: str | Path | None = None) -> dict[str, Any] | None:
    """The design report stored beside a cached stack (None when absent)."""
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    p = d / f"psf_stack-{stack.key}.json"
    if not stack.key or not p.is_file():
        return None
    return json.loads(p.read_text()).get("report")
