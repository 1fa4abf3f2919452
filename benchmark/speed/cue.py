"""Speed of the likelihood depth cue (:func:`em3d_core.likelihood_cue.likelihood_depth`) on a full frame.

The camera is the shipped ``em3d-prototype`` with its PSF stack (:func:`em3d_sim.optics.build_psf_stack`,
from the cache; built the first time), its default cue (96 px windows, 48 px stride: 2009 windows on the
2448 x 2048 frame). Two frames, each exposed by the simulator's sensor at half the full well:

- ``noise``: a grey frame with shot and read noise (no DH signal: the null test voids every window);
- ``plane``: a 4 px Gaussian texture (contrast 0.3) on a fronto-parallel plane at 0.8 m, blurred by the
  stack's PSF at that depth (every window holds the DH signal).

Prints, for each frame, the best and median of ``--repeat`` warm runs (the window spectra are cached
per stack after the first call) with one thread (``workers=1``) and with one thread per core, beside
the load average (the machine is shared), and the share of valid windows. ``--profile`` adds the
cProfile of one single-thread run of the plane frame (the functions with the most own time).

The issue's target: <= 0.4 s per frame on the project's 2-core machines.

Usage: python -m benchmark.speed.cue [--repeat N] [--frames noise plane] [--profile]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

FRAMES = ("noise", "plane")


def full_frame(name: str, camera, stack, seed: int = 0) -> np.ndarray:
    """The sliding-sum intensity of the raw full frame ``name`` (see the module notes)."""
    from benchmark.cue_efficiency import expose_counts, gaussian_texture
    from em3d_core.cue_bound import TextureModel
    from em3d_core.depth_cue import s0_sliding_sum
    from em3d_sim.imaging import fft_convolve_same

    rng = np.random.default_rng(seed)
    h, w = camera.frame_shape
    mean = 0.5 * camera.sensor.max_count
    if name == "noise":
        radiance = np.full((h, w), mean)
    elif name == "plane":
        kernel = stack.kernel_at(0.8)
        pad = kernel.shape[0]
        t = gaussian_texture(rng, max(h, w) + 2 * pad, TextureModel(4.0, 0.3, mean))
        radiance = np.asarray(fft_convolve_same(t[None], kernel)[0][pad:pad + h, pad:pad + w], dtype=np.float64)
    else:
        raise ValueError(f"unknown frame {name!r}: one of {FRAMES}")
    return s0_sliding_sum(expose_counts(radiance, camera, rng))


def time_cue(intensity: np.ndarray, camera, stack, *, workers: int, repeat: int) -> tuple[list[float], object]:
    """Wall seconds of ``repeat`` calls of the cue on ``intensity``, and the last cue."""
    from em3d_core.likelihood_cue import likelihood_depth

    times, cue = [], None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        cue = likelihood_depth(intensity, camera, stack, workers=workers)
        times.append(time.perf_counter() - t0)
    return times, cue


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--frames", nargs="+", choices=FRAMES, default=list(FRAMES))
    ap.add_argument("--profile", action="store_true", help="cProfile one single-thread run of the last frame")
    args = ap.parse_args([] if argv is None else argv)     # benchmark.speed calls main() bare

    from em3d_core.camera import preset_camera
    from em3d_core.likelihood_cue import likelihood_depth
    from em3d_sim.optics import build_psf_stack

    camera = preset_camera("em3d-prototype")
    stack = build_psf_stack(camera, progress=False)
    cores = os.cpu_count() or 1
    out: dict[str, float] = {}
    intensity = None
    for name in args.frames:
        intensity = full_frame(name, camera, stack)
        likelihood_depth(intensity, camera, stack, workers=1)            # warm: the window spectra, pages
        for workers in (1, cores):
            times, cue = time_cue(intensity, camera, stack, workers=workers, repeat=args.repeat)
            best, med = min(times), statistics.median(times)
            print(f"{name:5s} {intensity.shape[1]}x{intensity.shape[0]}, {cue.depth_m.size} windows, "
                  f"{workers} thread{'s' if workers > 1 else ''}: best {best:.3f} s, median {med:.3f} s "
                  f"(target <= 0.4 s on 2 cores); valid {np.mean(cue.valid):.1%}; load average "
                  f"{os.getloadavg()[0]:.2f}")
            out[f"{name}_{workers}t_best_s"] = best
    if args.profile and intensity is not None:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.enable()
        likelihood_depth(intensity, camera, stack, workers=1)
        prof.disable()
        pstats.Stats(prof, stream=sys.stdout).sort_stats("tottime").print_stats(25)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
