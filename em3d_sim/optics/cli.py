"""``em3d psf``: DOE design, PSF stack over depth, calibration, figures."""
from __future__ import annotations

PRESET_HEADER = """em3d camera preset 'em3d-prototype', written by `em3d psf --preset em3d-prototype --update-preset`.

Optics chosen for the paper's design range 0.5-1.8 m on the IMX250MZR's 3.45 um pixels
(em3d_sim.optics; numbers from the simulation that wrote this file, see its psf_report.json):
- aperture_diameter_m = 6.4 mm: the DH rotation depends only on the defocus zeta = pi/lambda
  (1/z - 1/z_f) R^2 (Eq. S3); with the [2, 12, 0.8] DOE, R = 3.2 mm turns the lobes by about
  157 deg over 0.5-1.8 m: >= 135 deg for depth resolution and < 180 deg so that an angle known
  modulo pi is unambiguous.
- focus_distance_m = 0.78 m: the middle of the range in 1/z, (1/0.5 + 1/1.8)/2 = 1/0.783 m, so the
  rotation (and the PSF quality) is symmetric about focus.
- focal_length_m = 55 mm (F/8.6): the lobe separation scales with lambda f / D; 55 mm puts the lobes
  33-34 px apart (the core's cepstrum estimator expects about 32).
- DOE: Eq. S4 phase optimized as in Fig. S4 with targets on a rotation linear in 1/z over 33 depths
  (the paper: lobe peaks, 9 depths), 8 phase levels; mix_undiffracted = false (see em3d_core.camera).
[calibration]: angle(z) = a - b/z fitted to the unwrapped rotation table measured on the simulated
point-source images (estimator named in the table)."""

import dataclasses
import time
from pathlib import Path

import click
import numpy as np

OUTPUTS = ["psf_stack.npz", "camera.toml", "psf_report.json", "doe_phase.png", "psf_depths.png",
           "calibration.png"]


@click.group("psf", invoke_without_command=True)
@click.option("--preset", "preset", default=None, help="Named camera preset (e.g. em3d-prototype).")
@click.option("--camera", "camera_path", type=click.Path(dir_okay=False), default=None,
              help="Camera file (TOML) instead of a preset.")
@click.option("--out", "out", default=None, type=click.Path(file_okay=False), help="Output directory (required).")
@click.option("--n-depths", default=64, show_default=True, type=click.IntRange(8, 1024),
              help="Depths of the stack (uniform in 1/z).")
@click.option("--estimator", default="lobe_centroid", show_default=True,
              type=click.Choice(["lobe_centroid", "cepstrum", "auto"]),
              help="Angle estimator of the kept calibration table (cepstrum: the depth map's own; auto: "
                   "the cepstrum when installed); both tables go into psf_report.json.")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
@click.option("--update-preset", is_flag=True,
              help="Rebuild PRESET from the em3d_core.camera defaults and write it, calibrated, as "
                   "em3d_core/presets/PRESET.toml (the shipped preset).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.pass_context
def psf(ctx: click.Context, preset: str | None, camera_path: str | None, out: str | None, n_depths: int,
        estimator: str, force: bool, update_preset: bool, no_progress: bool) -> None:
    """DOE design, depth-dependent DH PSF stack, rotation-to-depth calibration and figures.

    Writes OUT/psf_stack.npz (depths_m, psf [K,H,W] each summing to 1, pixel_pitch_m, wavelengths_m),
    OUT/camera.toml (the camera with its [calibration]), OUT/psf_report.json and figures. The stack
    is cached ($EM3D_CACHE_DIR or ~/.cache/em3d) under a key of every optics parameter.

    `em3d psf import DIR` builds the stack from measured point-source frames instead.
    """
    if ctx.invoked_subcommand is not None:
        given = [name for name, v in (("--preset", preset), ("--camera", camera_path), ("--out", out)) if v]
        if given or force or update_preset or no_progress:
            raise click.UsageError(f"{', '.join(given) or 'options'}: give them after "
                                   f"'{ctx.invoked_subcommand}' (em3d psf {ctx.invoked_subcommand} --help)")
        return
    if out is None:
        raise click.UsageError("Missing option '--out'.")
    from em3d_core.camera import PRESET_DIR, PRESETS, Camera, load_camera, preset_camera, save_camera
    from em3d_core.errors import InputError
    from em3d_core.io import prepare_out_dir, write_json
    from em3d_core.progress import progress_bar
    from em3d_sim.optics.build import build_psf_stack, cache_paths, cached_design
    from em3d_sim.optics.calibration import calibrate, calibration_kernels, fit_rotation
    from em3d_sim.optics.figures import save_calibration_figure, save_doe_figure, save_psf_figure
    from em3d_sim.optics.psf import PSFSettings, monochromatic_psfs, stack_depths

    if (preset is None) == (camera_path is None):
        raise InputError("give exactly one of --preset NAME or --camera CAM.toml", field="--preset/--camera")
    if update_preset and preset not in PRESETS:
        raise InputError("--update-preset needs --preset with a known preset name", field="--update-preset")
    if update_preset:                # the preset is rebuilt from the dataclass defaults of em3d_core.camera
        cam = Camera(preset=preset)
        cam.validate()
    else:
        cam = preset_camera(preset) if preset else load_camera(camera_path)
    out_dir = prepare_out_dir(out, OUTPUTS, force=force)
    settings = PSFSettings()
    bar = progress_bar(total=5, desc="em3d psf", progress=not no_progress)
    timings: dict[str, float] = {}

    t = time.perf_counter()
    bar.set_postfix_str("DOE design")
    design = cached_design(cam, settings=settings)
    timings["doe_design_s"] = time.perf_counter() - t
    bar.update()

    t = time.perf_counter()
    bar.set_postfix_str("PSF stack")
    npz, _ = cache_paths(cam, n_depths=n_depths, settings=settings)
    cache_hit = npz.is_file()
    stack = build_psf_stack(cam, n_depths=n_depths, settings=settings, design=design, progress=not no_progress)
    timings["psf_stack_s"] = time.perf_counter() - t
    bar.update()

    t = time.perf_counter()
    bar.set_postfix_str("calibration")
    tables: dict = {}
    cal = calibrate(cam, stack, estimator=estimator, tables=tables)
    timings["calibration_s"] = time.perf_counter() - t
    bar.update()

    t = time.perf_counter()
    bar.set_postfix_str("files")
    # the camera file names its stack (the likelihood depth cue fits it), beside it
    cam_out = dataclasses.replace(cam, calibration=dataclasses.replace(cal, psf_stack="psf_stack.npz"))
    save_camera(cam_out, out_dir / "camera.toml", header=PRESET_HEADER if preset else "")
    stack.save(out_dir / "psf_stack.npz")
    if update_preset:
        shipped = f"{preset}.psf_stack.npz"            # float32: the preset's copy, 4 MB
        dataclasses.replace(stack, psf=stack.psf.astype(np.float32)).save(PRESET_DIR / shipped)
        save_camera(dataclasses.replace(cam, calibration=dataclasses.replace(cal, psf_stack=shipped)),
                    PRESET_DIR / f"{preset}.toml", header=PRESET_HEADER)
    bar.update()

    bar.set_postfix_str("figures")
    o = cam.optics
    aperture = design.grid.aperture()
    save_doe_figure(out_dir / "doe_phase.png", {"initial (Eq. S4)": design.psi_initial,
                                                 "optimized (Fig. S4)": design.psi_optimized,
                                                 f"as built ({o.phase_levels} levels)": design.psi}, aperture)
    show_z = stack_depths(o.depth_min_m, o.depth_max_m, 9)
    init = monochromatic_psfs(aperture * np.exp(1j * design.psi_initial), design.grid, show_z,
                              wavelength_m=o.design_wavelength_m, focus_distance_m=o.focus_distance_m,
                              image_distance_m=o.image_distance_m, pixel_pitch_m=stack.pixel_pitch_m,
                              kernel_px=settings.kernel_px, oversample=settings.oversample)
    save_psf_figure(out_dir / "psf_depths.png", {"initial, 800 nm": init, "as built, LED": stack.kernels_at(show_z)},
                    show_z)
    save_calibration_figure(out_dir / "calibration.png", tables, cal.a_rad, cal.b_rad_m)
    bar.update()
    bar.close()

    from em3d_sim.optics.build import cached_report
    stack_report = cached_report(stack) or {}
    depths, _ = calibration_kernels(cam, stack)
    per_depth = []
    for i, z in enumerate(depths):
        row = {"depth_m": float(z)}
        for name, tab in tables.items():
            row[f"{name}_angle_deg"] = float(np.degrees(tab.angles_rad[i]))
            row[f"{name}_separation_px"] = float(tab.separation_px[i])
        per_depth.append(row)
    spans = {name: float(np.degrees(tab.angles_rad[-1] - tab.angles_rad[0])) for name, tab in tables.items()}
    fits = {name: fit_rotation(tab.depths_m, tab.angles_rad) for name, tab in tables.items()}
    report = {
        "camera": str(camera_path) if camera_path else f"preset:{preset}",
        "cache_key": stack.key, "cache_hit": cache_hit, "n_depths": n_depths,
        "settings": dataclasses.asdict(settings),
        "optics": dataclasses.asdict(o), "illumination": dataclasses.asdict(cam.illumination),
        "pixel_pitch_m": stack.pixel_pitch_m, "wavelengths_m": stack.wavelengths_m,
        "stack_depths_m": stack.depths_m,
        "rotation_span_deg": spans,
        "lobe_separation_px": {"median": cal.lobe_separation_px,
                               "min": float(np.min(tables["lobe_centroid"].separation_px)),
                               "max": float(np.max(tables["lobe_centroid"].separation_px))},
        "calibration": {"estimator": cal.estimator, "a_rad": cal.a_rad, "b_rad_m": cal.b_rad_m,
                        "residual_rms_deg": float(np.degrees(cal.residual_rms_rad)),
                        "fits": {name: dict(zip(("a_rad", "b_rad_m", "residual_rms_deg"),
                                                (f[0], f[1], float(np.degrees(f[2])))))
                                 for name, f in fits.items()}},
        "per_depth": per_depth,
        "doe": design.report,
        "captured_energy": stack_report.get("captured_energy"),
        "timings_s": {**timings, "stack_build": stack_report.get("timings_s")},
    }
    write_json(out_dir / "psf_report.json", report)
    others = "".join(f"; {name}: {spans[name]:.1f} deg, residual {np.degrees(fits[name][2]):.3f} deg RMS"
                     for name in tables if name != cal.estimator)
    click.echo(f"rotation span {spans[cal.estimator]:.1f} deg over {o.depth_min_m}-{o.depth_max_m} m "
               f"({cal.estimator}), lobe separation {cal.lobe_separation_px:.1f} px, "
               f"fit residual {np.degrees(cal.residual_rms_rad):.3f} deg RMS{others}; peak "
               f"{100 * design.report['quantized_gains']['peak_gain']:+.0f} %, contrast "
               f"{100 * design.report['quantized_gains']['contrast_gain']:+.0f} % (as built); wrote {out_dir}")


IMPORT_OUTPUTS = ["psf_stack.npz", "psf_import.json", "psf_import_kernels.png", "psf_import_rotation.png"]
#: rotation between measured neighbours above which the stack's in-between kernels are poor blends
#: (em3d-prototype, tests/sim/test_psf_import_cli.py: 24 frames 7 deg apart give grid kernels of correlation
#: >= 0.995 with the true ones, 8 frames up to 26 deg apart only 0.64 between them)
BLEND_WARN_STEP_DEG = 10.0


@psf.command("import")
@click.argument("folder", type=click.Path(file_okay=False, path_type=Path))
@click.option("--camera", "camera_path", type=click.Path(dir_okay=False), default=None,
              help="Camera file (TOML) of the camera that took the frames: pixel pitch, bit depth, spectrum.")
@click.option("--preset", "preset", default=None, help="Named camera preset instead of --camera.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output directory (psf_stack.npz, psf_import.json, figures).")
@click.option("--n-depths", default=64, show_default=True, type=click.IntRange(2, 1024),
              help="Depths of the stack, uniform in 1/z over the measured span.")
@click.option("--kernel-px", default=None, type=click.IntRange(3, 4095),
              help="Odd kernel size in pixels [default: 129, or the largest that fits every frame].")
@click.option("--force", is_flag=True, help="Overwrite existing outputs.")
def psf_import(folder: Path, camera_path: str | None, preset: str | None, out: Path, n_depths: int,
               kernel_px: int | None, force: bool) -> None:
    """PSF stack from measured point-source frames (a pinhole at known distances, Fig. S5).

    FOLDER holds one raw frame (8- or 16-bit PNG) per distance. The distance is in each file name
    (z_0.650m.png, 650mm.png, 65cm.png) or in the folder's CSV with the columns file,depth_m (metres
    from the entrance pupil). Each frame is background-subtracted (median of its border), its four
    polarizer sub-lattices scaled to one energy (a point source has one polarization state), the PSF
    centred on the midpoint of its two lobes with sub-pixel accuracy and normalized to sum 1; the
    lobe axis must turn one way over depth. The kernels are resampled linearly in 1/z onto depths
    uniform in 1/z over the measured span (measure densely: a blend of two kernels rotated far apart
    is not the PSF between them).

    Writes OUT/psf_stack.npz (the format of `em3d psf`), OUT/psf_import.json (settings and per-frame
    centre, angle, background, noise) and the figures psf_import_kernels.png and psf_import_rotation.png.
    """
    import warnings

    from em3d_core.camera import load_camera, preset_camera
    from em3d_core.errors import InputError
    from em3d_core.io import prepare_out_dir, psf_frame_distances, read_raw, write_json
    from em3d_core.psf_import import ImportSettings, import_psf_stack
    from em3d_sim.optics.calibration import RotationTable, fit_rotation
    from em3d_sim.optics.figures import save_calibration_figure, save_psf_figure

    if (preset is None) == (camera_path is None):
        raise InputError("give exactly one of --camera CAM.toml or --preset NAME", field="--camera/--preset")
    cam = preset_camera(preset) if preset else load_camera(camera_path)
    if folder.exists() and out.exists() and out.resolve() == folder.resolve():
        raise InputError("must not be the frames' folder (the figures would join the frames)", path=out,
                         field="--out")
    settings = ImportSettings(kernel_px=kernel_px, n_depths=n_depths)
    settings.validate()
    listed = psf_frame_distances(folder)
    frames = [(str(path), z, read_raw(path)) for path, z in listed]
    res = import_psf_stack(frames, pixel_pitch_m=cam.sensor.pixel_pitch_m,
                           wavelengths_m=cam.illumination.wavelengths_m(), max_count=cam.sensor.max_count,
                           settings=settings)
    a_rad, b_rad_m, resid = fit_rotation(res.depths_m, res.angles_rad)
    steps_deg = np.degrees(np.abs(np.diff(res.angles_rad)))
    out_dir = prepare_out_dir(out, IMPORT_OUTPUTS, force=force)
    res.stack.save(out_dir / "psf_stack.npz")

    per_frame = [{"file": Path(name).name, "depth_m": float(z), "centre_v_px": m.centre_px[0],
                  "centre_u_px": m.centre_px[1], "angle_rad": m.angle_rad, "angle_unwrapped_rad": float(a),
                  "angle_deg": float(np.degrees(m.angle_rad)), "lobe_separation_px": m.separation_px,
                  "lobe_extent_px": m.extent_px, "background_counts": m.background, "noise_counts": m.noise,
                  "peak_snr": m.peak_snr, "channel_gains": m.channel_gains}
                 for name, z, m, a in zip(res.names, res.depths_m, res.measurements, res.angles_rad)]
    report = {
        "folder": str(folder), "camera": str(camera_path) if camera_path else f"preset:{preset}",
        "settings": {**dataclasses.asdict(settings), "kernel_px": res.kernel_px},
        "pixel_pitch_m": res.stack.pixel_pitch_m, "wavelengths_m": res.stack.wavelengths_m,
        "stack_depths_m": res.stack.depths_m,
        "rotation_span_deg": float(np.degrees(res.angles_rad[-1] - res.angles_rad[0])),
        "max_rotation_step_deg": float(steps_deg.max()),
        "rotation_fit": {"model": "a_minus_b_over_z", "a_rad": a_rad, "b_rad_m": b_rad_m,
                         "residual_rms_deg": float(np.degrees(resid))},
        "per_frame": per_frame,
    }
    write_json(out_dir / "psf_import.json", report)
    show = np.unique(np.linspace(0, len(res.depths_m) - 1, min(9, len(res.depths_m))).round().astype(int))
    save_psf_figure(out_dir / "psf_import_kernels.png", {"measured": res.kernels[show]}, res.depths_m[show],
                    crop_px=min(48, res.kernel_px))
    table = RotationTable(depths_m=res.depths_m, angles_rad=res.angles_rad,
                          separation_px=np.array([m.separation_px for m in res.measurements]))
    save_calibration_figure(out_dir / "psf_import_rotation.png", {"measured (second moments)": table}, a_rad, b_rad_m)
    if steps_deg.max() > BLEND_WARN_STEP_DEG:
        warnings.warn(f"the lobes turn up to {steps_deg.max():.0f} deg between measured distances: the stack's "
                      "kernels between them are blends of two rotated PSFs; measure more densely "
                      f"(steps under {BLEND_WARN_STEP_DEG:g} deg)", stacklevel=1)
    click.echo(f"{len(res.depths_m)} frames, {res.depths_m[0]:.3f}-{res.depths_m[-1]:.3f} m, rotation "
               f"{report['rotation_span_deg']:.1f} deg (fit a - b/z residual {np.degrees(resid):.2f} deg RMS), "
               f"{res.kernel_px} px kernels, {n_depths} depths; wrote {out_dir}")
