"""The likelihood depth cue against its Cramer-Rao bounds, on synthetic fronto-parallel planes, and its
null test on frames without a double-helix signal (issue 14's efficiency, coverage and null checks).

Each plane is a Gaussian texture (:class:`em3d_core.cue_bound.TextureModel`: feature size, contrast)
at one depth, blurred by the camera's PSF stack at that depth and exposed by the simulator's sensor
(:func:`em3d_sim.sensor.expose`: polarizer mosaic, shot and read noise, ADC), then read by
:func:`em3d_core.likelihood_cue.likelihood_depth` exactly as a frame is. For every case it prints,
over the windows that the null test accepts: their share (coverage), the SD and the median bias of
their depths (% of z), the blind bound with leakage (the target), the known-texture bound, the
ratio SD / blind bound, and the SD of the z-scores ``error / sigma`` (1 when sigma is honest).

The null frames -- a grey frame with noise, a sharp texture (the lens alone, in focus), natural images
without DH blur -- must give voids: their share of valid windows is printed.

``python -m benchmark.cue_efficiency [--quick] [--out FILE.json]``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from em3d_core.camera import Camera, preset_camera
from em3d_core.cue_bound import TextureModel, depth_bounds, raw_noise_var
from em3d_core.depth_cue import s0_sliding_sum
from em3d_core.likelihood_cue import likelihood_depth
from em3d_core.psf_stack import PSFStack



@dataclass(frozen=True)
class EfficiencySettings:
    """The cases: planes at ``depths_m`` x texture ``features_px`` x ``contrasts``, each a frame of
    ``windows`` x ``windows`` cue windows, the texture's mean at ``fill`` of the full well."""

    depths_m: tuple[float, ...] = (0.5, 0.6, 0.8, 1.0, 1.4, 1.8)
    features_px: tuple[float, ...] = (1.0, 4.0, 15.0, 30.0)
    contrasts: tuple[float, ...] = (0.1, 0.3, 0.5)
    windows: int = 7
    fill: float = 0.5
    seed: int = 14
    null_frames: tuple[str, ...] = ("grey", "sharp_fine", "sharp_coarse", "brick", "grass", "gravel")
    slopes_deg: tuple[float, ...] = (0.0, 30.0, 60.0)
    slope_depth_m: float = 0.6


QUICK = EfficiencySettings(depths_m=(0.6, 1.0), features_px=(1.0, 4.0), contrasts=(0.3,), windows=5,
                           null_frames=("grey", "sharp_fine", "brick"), slopes_deg=(60.0,))


def frame_px(camera: Camera, windows: int) -> int:
    """Raw frame side (even) whose sliding sum holds ``windows`` cue windows per side."""
    cue = camera.reconstruction.cue
    return 2 * ((cue.window_px + (windows - 1) * cue.stride_px + 2) // 2)


def gaussian_texture(rng: np.random.Generator, size: int, tex: TextureModel) -> np.ndarray:
    """(size, size) texture of :class:`TextureModel` (periodic, mean ``mean_counts``, clipped at 0)."""
    import scipy.fft as sfft

    w = rng.standard_normal((size, size))
    if tex.feature_px > 1:
        s2 = (tex.feature_px / 2) ** 2
        kv, ku = sfft.fftfreq(size)[:, None], sfft.rfftfreq(size)[None, :]
        w = sfft.irfft2(sfft.rfft2(w) * np.exp(-2 * np.pi ** 2 * s2 * (kv ** 2 + ku ** 2)), s=(size, size))
    w /= w.std()
    return np.maximum(tex.mean_counts * (1.0 + tex.contrast * w), 0.0)


def expose_counts(radiance_counts: np.ndarray, camera: Camera, rng: np.random.Generator) -> np.ndarray:
    """Raw uint16 frame of an unpolarized scene whose mean raw counts per pixel are ``radiance_counts``."""
    from em3d_sim.sensor import expose, mean_electrons

    s = camera.sensor
    stokes = np.stack([radiance_counts, np.zeros_like(radiance_counts), np.zeros_like(radiance_counts)])
    per_unit = float(np.mean(mean_electrons(np.ones((3, 2, 2)) * [[[1.0]], [[0.0]], [[0.0]]], s, exposure=1.0)))
    return expose(stokes, s, exposure=s.gain_e_per_count / per_unit, rng=rng)


def plane_frame(stack: PSFStack, camera: Camera, z_m: float, tex: TextureModel, size: int,
                rng: np.random.Generator) -> np.ndarray:
    """Raw frame (size, size) of a fronto-parallel textured plane at ``z_m`` through the stack."""
    from em3d_sim.imaging import fft_convolve_same

    kernel = stack.kernel_at(z_m)
    pad = kernel.shape[0]
    t = gaussian_texture(rng, size + 2 * pad, tex)
    blurred = fft_convolve_same(t[None], kernel)[0][pad:pad + size, pad:pad + size]
    return expose_counts(np.asarray(blurred, dtype=np.float64), camera, rng)


def slanted_frame(stack: PSFStack, camera: Camera, z_m: float, tilt_deg: float, tex: TextureModel, size: int,
                  rng: np.random.Generator, *, layers: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Raw frame (size, size) of a textured plane through the window's centre at ``z_m``, turned by
    ``tilt_deg`` about the vertical axis (depth grows with u), and its depth map (m) on the frame.

    The plane ``Z = z_m + X tan(tilt)`` in the camera frame has ``1 / Z = (1 - x tan(tilt)) / z_m``
    (x = (u - u0) / f): linear in x, so a window's mean 1/z is its centre's. Imaged by the simulator's
    occlusion-aware depth layers (:func:`em3d_sim.imaging.layered_imaging`, ``layers`` uniform in 1/z);
    the texture is uniform in the image (not foreshortened).
    """
    from em3d_sim.imaging import layered_imaging

    pad = stack.psf.shape[1]
    n = size + 2 * pad
    x = (np.arange(n) - (n - 1) / 2) / camera.focal_px
    z_row = z_m / (1.0 - x * np.tan(np.radians(tilt_deg)))
    z = np.broadcast_to(z_row[None, :], (n, n))
    t = gaussian_texture(rng, n, tex)
    blurred = layered_imaging(t[None], np.ascontiguousarray(z), stack, n_layers=layers)[0]
    return (expose_counts(np.asarray(blurred[pad:pad + size, pad:pad + size], dtype=np.float64), camera, rng),
            np.ascontiguousarray(z[pad:pad + size, pad:pad + size]))


def slope_case(stack: PSFStack, camera: Camera, z_m: float, tilt_deg: float, tex: TextureModel,
               settings: EfficiencySettings, rng: np.random.Generator) -> dict:
    """Median and SD of the accepted windows' depth error (mm) against the depth at their centres, on a
    slanted plane (:func:`slanted_frame`)."""
    size = frame_px(camera, settings.windows)
    raw, z = slanted_frame(stack, camera, z_m, tilt_deg, tex, size, rng)
    cue = _fit(raw, camera, stack)
    ok = cue.valid
    iu = np.clip(np.rint(cue.centres_u).astype(int), 0, size - 1)
    truth = np.broadcast_to(z[0, iu][None, :], ok.shape)
    err = 1000 * (cue.depth_m[ok] - truth[ok])
    n = int(ok.sum())
    return {"z_m": z_m, "tilt_deg": tilt_deg, "feature_px": tex.feature_px, "contrast": tex.contrast,
            "valid": n, "coverage": n / ok.size, "bias_median_mm": float(np.median(err)) if n else float("nan"),
            "sd_mm": float(np.std(err)) if n > 1 else float("nan"),
            "sigma_median_mm": 1000 * float(np.median(cue.sigma_m[ok])) if n else float("nan")}


def null_frame(name: str, camera: Camera, size: int, mean: float, rng: np.random.Generator) -> np.ndarray:
    """Raw frame without a DH signal (mean ``mean`` counts): grey, a sharp texture (the lens alone in
    focus), a natural image."""
    if name == "grey":
        img = np.full((size, size), mean)
    elif name.startswith("sharp"):
        feature = 1.0 if name == "sharp_fine" else 15.0
        img = gaussian_texture(rng, size, TextureModel(feature, 0.3, mean))
    else:
        from PIL import Image

        from benchmark.suites import SCENES_DIR

        im = np.asarray(Image.open(SCENES_DIR / "textures" / f"{name}.png").convert("L"), dtype=np.float64)
        reps = (-(-size // im.shape[0]), -(-size // im.shape[1]))
        im = np.tile(im, reps)[:size, :size]
        img = mean * im / im.mean()
    return expose_counts(img, camera, rng)


def _fit(raw: np.ndarray, camera: Camera, stack: PSFStack):
    return likelihood_depth(s0_sliding_sum(raw), camera, stack)


def overlap_factor(camera: Camera) -> float:
    """Variance inflation of a mean over the grid of overlapping cue windows of the likelihood cue
    (1 = independent): two windows ``s`` apart share the periodogram's fluctuations like the squared
    overlap of their tapers, ``rho(s) = (sum w(t) w(t + s) / sum w(t)^2)^2`` (Welch's correlation of
    overlapping periodograms), and over a 2-D grid the factor is ``(sum_k rho(k stride))^2``."""
    from em3d_core.dh_spectra import taper_2d

    cue = camera.reconstruction.cue
    w = taper_2d(cue.window_px, cue.likelihood_taper)[cue.window_px // 2]
    e = float(np.sum(w * w))
    total = sum((float(np.sum(w[:w.size - s] * w[s:])) / e) ** 2 if s < w.size else 0.0
                for s in (abs(k) * cue.stride_px for k in range(-4, 5)))
    return total ** 2


def plane_case(stack: PSFStack, camera: Camera, z_m: float, tex: TextureModel, settings: EfficiencySettings,
               rng: np.random.Generator) -> dict:
    """The statistics of one plane (see the module notes); errors and sigmas in % of z."""
    size = frame_px(camera, settings.windows)
    cue = _fit(plane_frame(stack, camera, z_m, tex, size, rng), camera, stack)
    ok = cue.valid
    err = (cue.depth_m[ok] - z_m) / z_m
    sig = cue.sigma_m[ok] / z_m
    bounds = depth_bounds(stack, z_m, camera.reconstruction.cue.window_px, tex,
                          float(raw_noise_var(tex.mean_counts, camera.sensor.gain_e_per_count,
                                              camera.sensor.read_noise_e)))
    blind, known = float(bounds.blind_m[0]) / z_m, float(bounds.known_m[0]) / z_m
    n = int(ok.sum())
    sd = float(np.std(err)) if n > 1 else float("nan")
    # the sigma-weighted mean over the plane's windows, and its predicted sigma (the windows overlap)
    wts = 1.0 / sig ** 2
    pooled = float(np.sum(wts * err) / np.sum(wts)) if n else float("nan")
    pooled_sigma = float(np.sqrt(overlap_factor(camera) / np.sum(wts))) if n else float("nan")
    pooled_bound = blind * float(np.sqrt(overlap_factor(camera) / n)) if n else float("nan")
    return {"z_m": z_m, "feature_px": tex.feature_px, "contrast": tex.contrast, "windows": int(ok.size),
            "valid": n, "coverage": n / ok.size, "sd_pct": 100 * sd,
            "bias_pct": 100 * float(np.median(err)) if n else float("nan"),
            "sigma_median_pct": 100 * float(np.median(sig)) if n else float("nan"),
            "blind_pct": 100 * blind, "blind_periodic_pct": 100 * float(bounds.blind_periodic_m[0]) / z_m,
            "known_pct": 100 * known, "ratio": sd / blind if n > 1 else float("nan"),
            "zscore_sd": float(np.std(err / sig)) if n > 1 else float("nan"),
            "max_error_pct": 100 * float(np.max(np.abs(err))) if n else float("nan"),
            "pooled_error_pct": 100 * pooled, "pooled_sigma_pct": 100 * pooled_sigma,
            "pooled_bound_pct": 100 * pooled_bound}


def run(settings: EfficiencySettings, camera: Camera, stack: PSFStack, *, progress: bool = True) -> dict:
    """Every plane case and every null frame: ``{"planes": [...], "null": [...]}``."""
    from em3d_core.progress import progress_bar

    rng = np.random.default_rng(settings.seed)
    mean = settings.fill * camera.sensor.max_count
    cases = [(z, f, c) for z in settings.depths_m for f in settings.features_px for c in settings.contrasts]
    planes = [plane_case(stack, camera, z, TextureModel(f, c, mean), settings, rng)
              for z, f, c in progress_bar(cases, desc="planes", progress=progress)]
    size = frame_px(camera, settings.windows)
    null = []
    for name in settings.null_frames:
        cue = _fit(null_frame(name, camera, size, mean, rng), camera, stack)
        null.append({"frame": name, "windows": int(cue.depth_m.size), "valid": int(cue.valid.sum()),
                     "void_share": 1.0 - float(cue.valid.mean()), "llr_max": float(np.nanmax(cue.llr))})
    slopes = [slope_case(stack, camera, settings.slope_depth_m, a, TextureModel(4.0, 0.3, mean), settings, rng)
              for a in settings.slopes_deg]
    return {"planes": planes, "null": null, "slopes": slopes, "settings": asdict(settings), "stack_key": stack.key}


def format_table(result: dict) -> str:
    """The printed tables."""
    lines = [f"{'z m':>5} {'feat':>4} {'con':>4} | {'cov':>4} {'SD %':>7} {'bias %':>7} {'blind %':>7} "
             f"{'known %':>7} {'SD/bl':>6} {'z-SD':>5}"]
    for r in result["planes"]:
        lines.append(f"{r['z_m']:5.2f} {r['feature_px']:4.0f} {r['contrast']:4.2f} | {r['coverage']:4.2f} "
                     f"{r['sd_pct']:7.3f} {r['bias_pct']:+7.3f} {r['blind_pct']:7.3f} {r['known_pct']:7.4f} "
                     f"{r['ratio']:6.2f} {r['zscore_sd']:5.2f}")
    lines.append("")
    lines.append("pooled over each plane's valid windows (sigma-weighted mean; its predicted sigma counts the overlap)")
    lines.append(f"{'z m':>5} {'feat':>4} {'con':>4} | {'error %':>8} {'sigma %':>8} {'z':>6} {'bound %':>8}")
    for r in result["planes"]:
        if r["valid"] > 1:
            lines.append(f"{r['z_m']:5.2f} {r['feature_px']:4.0f} {r['contrast']:4.2f} | {r['pooled_error_pct']:+8.4f} "
                         f"{r['pooled_sigma_pct']:8.4f} {r['pooled_error_pct'] / r['pooled_sigma_pct']:+6.2f} "
                         f"{r['pooled_bound_pct']:8.4f}")
    lines.append("")
    lines.append("null frames (no DH signal): share of voids, largest llr")
    for r in result["null"]:
        lines.append(f"  {r['frame']:14s} voids {100 * r['void_share']:5.1f} % of {r['windows']}, llr max {r['llr_max']:.1f}")
    lines.append("")
    lines.append("slanted planes (4 px texture, contrast 0.3): error against the depth at each window's centre")
    for r in result.get("slopes", []):
        lines.append(f"  {r['z_m']:.2f} m, tilt {r['tilt_deg']:4.0f} deg: coverage {r['coverage']:.2f}, median bias "
                     f"{r['bias_median_mm']:+.3f} mm, SD {r['sd_mm']:.3f} mm (sigma {r['sigma_median_mm']:.3f} mm)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmark.cue_efficiency", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a reduced grid (2 depths, 2 textures)")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON to this file")
    ap.add_argument("--force", action="store_true", help="overwrite --out")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.out is not None and args.out.exists() and not args.force:
        print(f"error: {args.out} exists; use --force to overwrite it", file=sys.stderr)
        return 2
    from em3d_sim.optics import build_psf_stack

    camera = preset_camera("em3d-prototype")
    stack = build_psf_stack(camera, progress=not args.no_progress)
    t0 = time.perf_counter()
    result = run(QUICK if args.quick else EfficiencySettings(), camera, stack, progress=not args.no_progress)
    result["seconds"] = time.perf_counter() - t0
    print(format_table(result))
    if args.out is not None:
        from em3d_core.io import write_json

        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
