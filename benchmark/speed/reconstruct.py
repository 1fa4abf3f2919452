"""Speed and memory of the reconstruction: one full 2448 x 2048 frame, end to end.

The frame: a textured, diffuse-polarizing sphere (radius 6 cm, 0.9 m) before a textured wall
(1.2 m), polarization from Eq. 2 (n_s = 1.5), imaged through an analytic two-lobe DH PSF (33 px
lobe separation, rotation ``a - b/z`` over 0.5-1.8 m, depth layers uniform in 1/z) with shot and
read noise on the IMX250MZR mosaic; the camera is the default (prototype) camera with that
synthetic calibration. It exercises every stage: the depth cue finds two depths, the improved
method segments sphere and wall and fits n_s on each.

Prints the time of each stage (``ReconstructionResult.timings_s``) for ``--repeat`` warm runs of
the improved method (best and median; target <= 1.0 s for the whole frame on the project's 2-core
machines), the paper methods ("paper", "paper-text") once each, and the process's peak resident
memory (target <= 4 GiB). The machine is shared: the load average is printed beside the timings.

The process keeps its freed memory for reuse (:func:`em3d_core.runtime.retain_freed_memory`, as
``em3d reconstruct`` does): without it every full-grid temporary starts on fresh pages, whose first
touch costs ~10 us per 4 KiB page in the project's virtual machines. ``--system-malloc`` measures
without it.

Usage: python -m benchmark.speed.reconstruct [--repeat N] [--skip-paper] [--system-malloc]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import statistics
import sys
import time

import numpy as np


def synthetic_frame(seed: int = 0, *, layers: int = 6):
    """(camera, raw uint16 frame, truth depth) of the full sensor (see the module docstring)."""
    import scipy.fft as sfft
    from scipy import ndimage

    from em3d_core.camera import Calibration, Camera, angle_from_depth
    from em3d_core.mosaic import channel_offsets, merge_mosaic
    from em3d_core.sfp import angles_from_normals, dolp_diffuse
    from em3d_core.stokes import polarizer_intensities

    depths = np.geomspace(0.5, 1.8, 24)
    cal = Calibration(a_rad=4.0, b_rad_m=1.9, depths_m=tuple(depths), angles_rad=tuple(4.0 - 1.9 / depths),
                      lobe_separation_px=33.0, estimator="synthetic")
    cam = dataclasses.replace(Camera(), calibration=cal)
    rng = np.random.default_rng(seed)
    h, w = cam.frame_shape
    x, y = cam.pixel_rays()
    d = np.stack([x, y, np.ones_like(x)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, 0.96])
    radius = 0.06
    b = d @ c
    disc = b ** 2 - (c @ c - radius ** 2)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), 1.2 / d[..., 2])
    P = d * t[..., None]
    z = P[..., 2]
    n = np.where(hit[..., None], (P - c) / radius, np.array([0.0, 0.0, -1.0]))
    tex = ndimage.gaussian_filter(rng.standard_normal((h, w)).astype(np.float32), 1.0)
    s0 = (1 + 0.3 * tex / tex.std()) * np.clip(-np.sum(n * d, axis=-1), 0.05, 1)
    theta, phi = angles_from_normals(n, view_dirs=d)
    p = dolp_diffuse(np.clip(theta, 0, np.pi / 2 - 1e-6), 1.5)
    stokes = np.stack([s0, s0 * p * np.cos(2 * phi), s0 * p * np.sin(2 * phi)])
    # layered DH blur (layers uniform in 1/z, linear weights), float32 FFTs
    inv = 1 / z
    levels = np.linspace(inv.min(), inv.max(), layers)
    step = levels[1] - levels[0]
    H2, W2 = h + 64, w + 64
    out = np.zeros((3, h, w), np.float32)
    norm = np.zeros((h, w), np.float32)
    stokes = stokes.astype(np.float32)
    kv, ku = np.mgrid[-30:31, -30:31]
    for lv in levels:
        wt = np.clip(1 - np.abs(inv - lv) / step, 0, 1).astype(np.float32)
        ang = float(angle_from_depth(1 / lv, cal))
        du, dv = 16.5 * np.cos(ang), 16.5 * np.sin(ang)
        k = np.exp(-((ku - du) ** 2 + (kv - dv) ** 2) / 8) + np.exp(-((ku + du) ** 2 + (kv + dv) ** 2) / 8)
        kp = np.zeros((H2, W2), np.float32)
        kp[:61, :61] = k / k.sum()
        K = sfft.rfft2(np.roll(kp, (-30, -30), axis=(0, 1)), workers=-1)
        for ch in range(3):
            out[ch] += sfft.irfft2(sfft.rfft2(stokes[ch] * wt, s=(H2, W2), workers=-1) * K, s=(H2, W2),
                                   workers=-1)[:h, :w]
        norm += sfft.irfft2(sfft.rfft2(wt, s=(H2, W2), workers=-1) * K, s=(H2, W2), workers=-1)[:h, :w]
    out /= np.maximum(norm, 1e-9)
    s = cam.sensor
    inten = polarizer_intensities(out, transmission=s.polarizer_transmission, extinction_ratio=s.extinction_ratio)
    planes = np.stack([inten[i, dy::2, dx::2] for i, (dy, dx) in enumerate(channel_offsets(s.mosaic))])
    raw = merge_mosaic(planes, s.mosaic)
    raw = raw / np.percentile(raw, 99.9) * 3000.0
    e = rng.poisson(np.clip(raw * s.gain_e_per_count, 0, None)) + rng.normal(0, s.read_noise_e, raw.shape)
    raw = np.clip(np.rint(e / s.gain_e_per_count), 0, s.max_count).astype(np.uint16)
    return cam, raw, z


def _fmt(t: dict[str, float]) -> str:
    return "  ".join(f"{k} {v:.3f}" for k, v in t.items())


def main(argv: list[str] | None = None) -> dict[str, float]:
    from em3d_core.reconstruct import reconstruct

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--system-malloc", action="store_true",
                    help="leave glibc's defaults (freed full-grid blocks go back to the system)")
    args = ap.parse_args([] if argv is None else argv)     # benchmark.speed calls main() bare
    if not args.system_malloc:
        from em3d_core.runtime import retain_freed_memory
        print(f"freed memory kept for reuse: {retain_freed_memory()}")

    t0 = time.perf_counter()
    cam, raw, z = synthetic_frame()
    from em3d_core.runtime import max_threads
    print(f"frame {raw.shape[1]}x{raw.shape[0]} synthesized in {time.perf_counter() - t0:.1f} s "
          f"(load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores, reconstruction threads "
          f"{max_threads()}: EM3D_THREADS)")
    reconstruct(raw, cam, method="improved")          # cold run: caches, page faults
    totals = []
    last = None
    for i in range(args.repeat):
        res = reconstruct(raw, cam, method="improved")
        totals.append(res.timings_s["total"])
        last = res
        print(f"improved run {i + 1}: {_fmt(res.timings_s)}")
    assert last is not None
    best, med = min(totals), statistics.median(totals)
    zt = z[::2, ::2]
    ok = np.isfinite(last.depth)
    err = float(np.mean(np.abs(last.depth - zt)[ok]) / np.mean(zt[ok]))
    print(f"improved: best {best:.3f} s, median {med:.3f} s (target <= 1.0 s); load average "
          f"{os.getloadavg()[0]:.2f}; segments {[(s.label, round(s.n_s, 3), s.pixels) for s in last.segments]}; "
          f"normalized depth error {err:.4%} over {ok.mean():.1%} of the grid")
    out = {"improved_best_s": best, "improved_median_s": med}
    if not args.skip_paper:
        # the paper's method as its authors' script runs it (17 x 21 sub-images of 400 px), and its text
        for method, key in (("paper", "paper_s"), ("paper-text", "paper_text_s")):
            res = reconstruct(raw, cam, method=method)
            print(f"{method} run: {_fmt(res.timings_s)}")
            out[key] = res.timings_s["total"]
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    print(f"peak resident memory {peak_gib:.2f} GiB (target <= 4 GiB; includes the synthesis)")
    out["peak_gib"] = peak_gib
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
