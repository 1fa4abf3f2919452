"""Speed and accuracy of the polarimetry: a full 2448 x 2048 frame, every demosaicking method.

Prints, for the IMX250MZR sensor (the camera dataclass defaults):

- the wall time of ``em3d_core.polarimetry.polarimetry`` on one full frame (uint16 counts), per method
  (float64 maps, the default; bilinear also with float32 maps, as ``em3d polarimetry`` uses): the
  best and the median of ``--repeat`` warm runs (the first, cold run apart); target for bilinear:
  <= 0.15 s on the project's 2-core machines. Timings on a shared machine vary with its load: the
  load average is printed beside them;
- the RMSE of S0 (counts), DoLP and AoLP (degrees, modulo 180) of each method against the known
  smooth-plus-textured Stokes field (``synthetic_stokes_field``) that made the frame: the frame is
  the sensor's partial-polarizer model of that field, rounded to integer counts (no other noise),
  and the errors are over every pixel of the frame, borders included; then the same with shot and
  read noise added (the sensor's full well and read noise; RMSE only).

Usage: python -m benchmark.speed.polarimetry [--repeat N] [--seed S]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np


def full_frame(seed: int = 0, *, noise: bool = False):
    """(camera, raw uint16 frame, true Stokes (3, H, W)) of the IMX250MZR's full sensor.

    With ``noise``, shot noise (Poisson in electrons, ``sensor.gain_e_per_count``) and Gaussian read
    noise (``sensor.read_noise_e``) are added before rounding, seeded by ``seed``.
    """
    from em3d_core import stokes as st
    from em3d_core.camera import Camera
    from em3d_core.mosaic import merge_mosaic, split_mosaic
    from em3d_core.polarimetry import synthetic_stokes_field

    cam = Camera()          # the IMX250MZR sensor defaults (the preset's sensor); optics play no part
    s = cam.sensor
    truth = synthetic_stokes_field(cam.frame_shape, seed=seed)
    intens = st.polarizer_intensities(truth, transmission=s.polarizer_transmission,
                                      extinction_ratio=s.extinction_ratio) + s.dark_offset_counts
    # channel k keeps its own samples: split each full-resolution channel, keep plane k
    planes = np.stack([split_mosaic(intens[k], s.mosaic)[k] for k in range(4)])
    counts = merge_mosaic(planes, s.mosaic)
    if noise:
        rng = np.random.default_rng(seed)
        g = s.gain_e_per_count
        counts = (rng.poisson(np.maximum(counts - s.dark_offset_counts, 0) * g)
                  + rng.normal(0.0, s.read_noise_e, counts.shape)) / g + s.dark_offset_counts
    raw = np.clip(np.round(counts), 0, s.max_count).astype(np.uint16)
    return cam, raw, truth


def errors(pol, truth: np.ndarray) -> tuple[float, float, float]:
    """RMSE of S0 (counts), DoLP and AoLP (degrees, wrapped modulo 180) against the true field."""
    from em3d_core import stokes as st

    d_aolp = np.mod(pol.aolp - st.aolp(truth) + np.pi / 2, np.pi) - np.pi / 2
    return (float(np.sqrt(np.mean((pol.s0 - truth[0]) ** 2))),
            float(np.sqrt(np.mean((pol.dolp - st.dolp(truth)) ** 2))),
            float(np.degrees(np.sqrt(np.mean(d_aolp**2)))))


def timed(fn, repeat: int) -> tuple[object, float, float, float]:
    """(result, cold s, best warm s, median warm s)."""
    t0 = time.perf_counter()
    out = fn()
    cold = time.perf_counter() - t0
    warm = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        warm.append(time.perf_counter() - t0)
    return out, cold, min(warm), statistics.median(warm)


def measure(*, repeat: int = 7, seed: int = 0) -> dict[str, float]:
    """Time and score every method on the full frame, printing one line each; return the numbers."""
    from em3d_core.demosaic import METHODS
    from em3d_core.polarimetry import polarimetry

    cam, raw, truth = full_frame(seed)
    h, w = raw.shape
    print(f"polarimetry of a full {w}x{h} frame (uint16, {cam.sensor.bit_depth}-bit), numpy {np.__version__}, "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    results: dict[str, float] = {}
    runs = [("bilinear", np.float64), ("bilinear", np.float32)] + [(m, np.float64) for m in METHODS[1:]]
    for method, dtype in runs:
        reps = repeat if method == "bilinear" else 2
        pol, cold, best, med = timed(lambda: polarimetry(raw, cam, method=method, dtype=dtype), reps)
        e_s0, e_dolp, e_aolp = errors(pol, truth)
        label = f"{method} ({np.dtype(dtype).name})"
        print(f"  {label:23s} time best {best:.3f} s, median {med:.3f} s (cold {cold:.3f} s, {reps} warm runs)"
              f" | RMSE S0 {e_s0:.2f} counts, DoLP {e_dolp:.4f}, AoLP {e_aolp:.2f} deg", flush=True)
        key = method if dtype is np.float64 else f"{method}_float32"
        results.update({f"{key}_best_s": best, f"{key}_median_s": med, f"{key}_rmse_s0": e_s0,
                        f"{key}_rmse_dolp": e_dolp, f"{key}_rmse_aolp_deg": e_aolp})
    _, noisy, _ = full_frame(seed, noise=True)
    print("  the same field with shot and read noise (IMX250 full well and read noise):")
    for method in METHODS:
        e_s0, e_dolp, e_aolp = errors(polarimetry(noisy, cam, method=method), truth)
        print(f"  {method:23s} RMSE S0 {e_s0:.2f} counts, DoLP {e_dolp:.4f}, AoLP {e_aolp:.2f} deg", flush=True)
        results.update({f"{method}_noisy_rmse_s0": e_s0, f"{method}_noisy_rmse_dolp": e_dolp,
                        f"{method}_noisy_rmse_aolp_deg": e_aolp})
    verdict = "meets" if results["bilinear_best_s"] <= 0.15 else "MISSES"
    print(f"  bilinear (float64) {verdict} the 0.15 s target (best of {repeat} warm runs; "
          f"load average now {os.getloadavg()[0]:.2f})")
    return results


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7, help="warm runs of bilinear (default 7; 2 for the others)")
    ap.add_argument("--seed", type=int, default=0, help="texture seed of the known field (default 0)")
    args = ap.parse_args([] if argv is None else argv)
    measure(repeat=args.repeat, seed=args.seed)


if __name__ == "__main__":
    main(sys.argv[1:])
