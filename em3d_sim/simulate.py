"""One simulated frame end to end: scene -> Mitsuba render -> layered DH-PSF imaging -> sensor -> files.

:func:`simulate_scene` writes, in ``out_dir`` (docs/design.md "Files")::

    raw.png      the mosaicked frame, uint16 counts (12-bit data)
    camera.toml  the camera (preset + scene overrides), the window in sensor.roi, the DH calibration
    truth.exr    Z (m, NaN = background), N.X N.Y N.Z (toward the camera, 0 = background),
                 ior (NaN = background), material (object id, -1 = background), mask (1 = scored)
    stokes.exr   S0 S1 S2 ideal (pinhole, noiseless) and S0_blur S1_blur S2_blur after the PSF
    meta.json    every setting, the resolved scene (its files named relative to the scene file), the
                 objects, versions
    timings.json the wall-clock seconds of each step (they differ from run to run)
    provenance.json  the scene file's path as given and absolute

The mask holds the pixels of objects with ``score = true`` that do not straddle a depth discontinuity.

Notes
-----
One seed drives three independent streams: Mitsuba's sampler (``seed``), the procedural textures
(``[seed, 7919, object id]``, so a window sees the same surfaces as the full frame) and the sensor
noise (``[seed, 0x5E450]``); the same scene, seed and settings give byte-identical files, all but
timings.json and provenance.json. While the files are written the folder holds INCOMPLETE-simulate.txt
(:func:`em3d_core.io.output_set`).
The render covers the window plus a margin of the PSF's half-size on every side (light from just
outside the window blurs into it); imaging runs on that padded window and the margin is cropped.
Auto exposure (``render.exposure = "auto"``) meters the blurred window: its
``exposure_percentile`` reaches ``exposure_fill`` of the full well, so a specular highlight that
covers more than (100 - percentile) % of the window sets the exposure; lower the percentile (or
fix the exposure) where the diffuse part matters more.
"""
from __future__ import annotations

import dataclasses
import importlib.metadata
import time
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.camera import Camera, save_camera
from em3d_core.errors import InputError
from em3d_core.io import output_set, write_exr, write_json, write_raw_png
from em3d_sim.imaging import layered_imaging, plan_layers
from em3d_sim.mitsuba_scene import Window
from em3d_core.psf_stack import PSFStack
from em3d_sim.render import render
from em3d_sim.scene import Scene, load_scene
from em3d_sim.sensor import auto_exposure, expose

OUTPUT_NAMES = ["raw.png", "camera.toml", "truth.exr", "stokes.exr", "meta.json", "timings.json", "provenance.json"]
#: seed-stream tags (so that render, textures and sensor noise draw independent streams)
_SENSOR_STREAM = 0x5E450


def parse_roi(text: str) -> tuple[int, int, int, int]:
    """``"X,Y,W,H"`` -> (x, y, w, h) integers (the ``--roi`` option)."""
    try:
        parts = tuple(int(p) for p in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 4:
        raise InputError(f"expected X,Y,W,H (four integers), got {text!r}", field="--roi")
    return parts  # type: ignore[return-value]


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("em3d", "mitsuba", "drjit", "numpy", "scipy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def _scene_record(sc: Scene) -> dict[str, Any]:
    """The resolved scene of ``meta.json``: its files (meshes, texture images) named relative to the
    scene file's folder, and without the scene file's own path (``provenance.json`` holds it), so that
    the record is the same bytes wherever the scene and the outputs are."""
    import os

    base = Path(sc.path).resolve().parent if sc.path is not None else None

    def rel(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: rel(v) for k, v in x.items()}
        if isinstance(x, list):
            return [rel(v) for v in x]
        if isinstance(x, str) and base is not None and os.path.isabs(x):
            return os.path.relpath(x, base)
        return x

    d = sc.to_dict()
    d.pop("path", None)
    return rel(d)


def _psf_stack(camera: Camera, progress: bool) -> PSFStack:
    try:
        from em3d_sim.optics import build_psf_stack
    except ImportError as exc:  # the optics area has not landed build_psf_stack
        raise RuntimeError("em3d_sim.optics.build_psf_stack is unavailable; pass psf_stack=") from exc
    return build_psf_stack(camera, progress=progress)


def _calibrated(camera: Camera, stack: PSFStack) -> Camera:
    if camera.calibration is not None:
        return camera
    try:
        from em3d_sim.optics import calibrate
    except ImportError:
        return camera
    return dataclasses.replace(camera, calibration=calibrate(camera, stack))


def simulate_scene(scene: str | Path | Scene, out_dir: str | Path, *, seed: int | None = None,
                   spp: int | None = None, roi: tuple[int, int, int, int] | None = None, force: bool = False,
                   psf_stack: PSFStack | None = None, progress: bool = True,
                   threads: int | None = None) -> dict[str, Any]:
    """Simulate one raw frame of ``scene`` and its truth; write them to ``out_dir``.

    Parameters
    ----------
    scene : path of a scene TOML, or a loaded :class:`~em3d_sim.scene.Scene`
    out_dir : folder for the outputs (created; existing outputs need ``force``)
    seed : int, optional. Seeds the render, the textures and the sensor noise; default the scene's.
    spp : int, optional. Samples per pixel; default the scene's ``render.spp``.
    roi : (x, y, w, h), optional. Sensor window in full-sensor pixels; default the scene's or the
        full sensor. The principal point stays at the full sensor's centre.
    force : bool. Overwrite existing outputs.
    psf_stack : PSFStack, optional. Default ``em3d_sim.optics.build_psf_stack(camera)`` (cached).
    progress : bool. Show a progress bar on stderr.
    threads : int, optional. Dr.Jit render threads.

    Returns
    -------
    dict, the contents of ``meta.json`` and ``timings`` (those of ``timings.json``).
    """
    from em3d_core.progress import progress_bar

    t_start = time.perf_counter()
    sc = scene if isinstance(scene, Scene) else load_scene(scene)
    camera = sc.build_camera()
    if roi is not None:
        try:
            camera = camera.with_roi(tuple(int(v) for v in roi))
        except InputError as exc:
            raise InputError(exc.detail, field="--roi") from None
    seed = sc.render.seed if seed is None else int(seed)
    spp = sc.render.spp if spp is None else int(spp)
    if seed < 0:
        raise InputError(f"must be >= 0, got {seed}", field="--seed")
    if spp <= 0:
        raise InputError(f"must be positive, got {spp}", field="--spp")
    with output_set(out_dir, OUTPUT_NAMES, force=force, kind="simulate") as out:
        bar = progress_bar(total=5, desc=f"simulate {sc.name}", progress=progress, leave=False)
        timings: dict[str, float] = {}
        t = time.perf_counter()
        bar.set_postfix_str("PSF stack")
        # a stack built here comes from this camera's optics, so it can calibrate a camera that has no
        # calibration; a stack passed in is the caller's business (no calibration is invented for it)
        stack = psf_stack if psf_stack is not None else _psf_stack(camera, progress)
        if not np.isclose(stack.pixel_pitch_m, camera.sensor.pixel_pitch_m, rtol=1e-6):
            raise InputError(f"PSF stack pitch {stack.pixel_pitch_m} m differs from the sensor's "
                             f"{camera.sensor.pixel_pitch_m} m", field="psf_stack")
        if psf_stack is None:
            camera = _calibrated(camera, stack)
        timings["psf_s"] = time.perf_counter() - t
        bar.update()

        margin = int(max(stack.psf.shape[1:]) // 2 + 1)
        window = Window(roi=camera.sensor.roi, margin=margin,
                        full_size=(camera.sensor.width_px, camera.sensor.height_px), focal_px=camera.focal_px)
        bar.set_postfix_str(f"render {spp} spp")
        r = render(sc, window, spp=spp, seed=seed, threads=threads)
        timings["render_s"] = r.seconds
        bar.update()

        t = time.perf_counter()
        bar.set_postfix_str("imaging")
        plan = plan_layers(r.z, sc.render.layers)
        blurred = layered_imaging(r.stokes, r.z, stack, plan=plan, workers=threads or -1)
        timings["imaging_s"] = time.perf_counter() - t
        bar.update()

        t = time.perf_counter()
        bar.set_postfix_str("sensor")
        crop = (slice(None), slice(margin, margin + window.roi[3]), slice(margin, margin + window.roi[2]))
        s_ideal = r.stokes[crop]
        s_blur = blurred[crop]
        if sc.render.exposure == "auto":
            exposure = auto_exposure(s_blur, camera.sensor, percentile=sc.render.exposure_percentile,
                                     fill=sc.render.exposure_fill)
        else:
            exposure = float(sc.render.exposure)
        rng = np.random.default_rng([seed, _SENSOR_STREAM])
        raw = expose(s_blur, camera.sensor, exposure=exposure, rng=rng)
        timings["sensor_s"] = time.perf_counter() - t
        bar.update()

        t = time.perf_counter()
        bar.set_postfix_str("write")
        z = r.z[crop[1:]]
        n = r.normals[crop[1:]]
        oid = r.object_id[crop[1:]]
        mixed = r.mixed[crop[1:]]
        hit = oid >= 0
        if not hit.any():
            raise InputError(f"no object of the scene is in view of the window {list(window.roi)} (behind the "
                             "camera, outside the window, or hidden): the frame would be empty",
                             path=sc.path, field="objects")
        ior_of = np.array([o.material.ior for o in sc.objects] + [np.nan])
        scored = np.array([o.score for o in sc.objects] + [False])
        mask = scored[oid] & hit & ~mixed
        truth = {"Z": np.where(hit, z, np.nan), "N.X": n[..., 0], "N.Y": n[..., 1], "N.Z": n[..., 2],
                 "ior": np.where(hit, ior_of[oid], np.nan), "material": oid.astype(np.float32),
                 "mask": mask.astype(np.float32)}
        objects = [{"id": o.id, "name": o.name, "material": o.material.name, "ior": o.material.ior,
                    "model": o.material.model, "score": o.score, "pixels": int(np.sum(oid == o.id)),
                    "scored_pixels": int(np.sum(mask & (oid == o.id)))} for o in sc.objects]
        settings = {"seed": seed, "spp": spp, "roi": list(window.roi), "margin_px": margin,
                    "layers": sc.render.layers, "layers_used": int(np.unique(plan.index).size),
                    "max_depth": sc.render.max_depth, "exposure_mode": "auto" if sc.render.exposure == "auto" else "fixed",
                    "exposure_photons_per_radiance": exposure, "exposure_percentile": sc.render.exposure_percentile,
                    "exposure_fill": sc.render.exposure_fill, "variant": r.variant, "threads": threads,
                    "psf_depths_m": [float(stack.depths_m[0]), float(stack.depths_m[-1])],
                    "psf_kernel_shape": list(stack.psf.shape[1:]), "psf_n_depths": int(stack.psf.shape[0])}
        meta: dict[str, Any] = {
            "scene": _scene_record(sc), "settings": settings,
            "objects": objects, "background_id": -1, "versions": _versions(),
            "truth_channels": {"Z": "m, NaN background", "N.X/N.Y/N.Z": "unit, toward camera, 0 background",
                               "ior": "object material ior near 800 nm, NaN background",
                               "material": "object id, -1 background", "mask": "1 = scored pixel"},
            "saturated_fraction": float(np.mean(raw >= camera.sensor.max_count)),
            "calibrated": camera.calibration is not None,
            "frame_shape": [int(raw.shape[0]), int(raw.shape[1])],
        }
        write_raw_png(out / "raw.png", raw)
        save_camera(camera, out / "camera.toml",
                    header=f"camera of the simulated frame {sc.name} (window {list(window.roi)} on the full sensor)")
        write_exr(out / "truth.exr", truth, attributes={"em3d": "truth"})
        write_exr(out / "stokes.exr", {"S0": s_ideal[0], "S1": s_ideal[1], "S2": s_ideal[2],
                                       "S0_blur": s_blur[0], "S1_blur": s_blur[1], "S2_blur": s_blur[2]},
                  attributes={"em3d": "stokes", "frame": "docs/design.md: AoLP from +u toward +v"})
        write_json(out / "meta.json", meta)
        write_json(out / "provenance.json", {"scene_file": None if sc.path is None else {
            "given": str(sc.path), "absolute": str(Path(sc.path).resolve())}})
        timings["write_s"] = time.perf_counter() - t
        timings["total_s"] = time.perf_counter() - t_start
        write_json(out / "timings.json", {"timings": timings})
        bar.update()
        bar.close()
    return {**meta, "timings": timings}
