"""Speed of the optics: the em3d-prototype PSF stack, cold and from the on-disk cache, with its figures.

Prints, for the shipped ``em3d-prototype`` camera (64 depths x 7 wavelengths, 129 x 129 px kernels,
2x2 sub-pixel integration), in a fresh temporary cache directory:

- the DOE design (Eq. S4 phase, Fig. S4 optimization, 8-level quantization) time;
- the polychromatic kernel computation time (matrix DFT, complex64 BLAS), i.e. a stack whose DOE is
  already designed (a changed spectrum or pixel pitch reuses it);
- the cold total (design + kernels + cache write) -- target <= 20 s on the project's 2-core machines;
- the time to load the stack from the cache (best of ``--repeat``) -- target well under 1 s;
- the rotation span, lobe separation and calibration residual, the optimization gains (continuous
  and as built) and the quantization loss.

Timings on a shared machine vary with its load: the load average is printed beside them.

Usage: python -m benchmark.speed.psf [--repeat N]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="cache loads to time (best is printed)")
    args = ap.parse_args([] if argv is None else argv)     # benchmark.speed calls main() bare

    from em3d_core.camera import preset_camera
    from em3d_sim.optics.build import build_psf_stack, cached_design, compute_psf_stack
    from em3d_sim.optics.calibration import calibrate
    from em3d_sim.optics.psf import PSFSettings

    cam = preset_camera("em3d-prototype")
    settings = PSFSettings()
    n_depths = 64
    with tempfile.TemporaryDirectory(prefix="em3d-speed-psf-") as cache:
        print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
        t0 = time.perf_counter()
        design = cached_design(cam, settings=settings, cache_dir=cache)
        t_design = time.perf_counter() - t0
        t1 = time.perf_counter()
        stack = build_psf_stack(cam, n_depths=n_depths, cache_dir=cache, settings=settings)
        t_cold_rest = time.perf_counter() - t1
        t2 = time.perf_counter()
        again, _ = compute_psf_stack(cam, n_depths=n_depths, settings=settings, design=design)
        t_kernels = time.perf_counter() - t2
        loads = []
        for _ in range(max(1, args.repeat)):
            t = time.perf_counter()
            hit = build_psf_stack(cam, n_depths=n_depths, cache_dir=cache, settings=settings)
            loads.append(time.perf_counter() - t)
        assert np.array_equal(hit.psf, stack.psf) and np.allclose(again.psf, stack.psf)
        k, h, w = stack.psf.shape
        print(f"stack: {k} depths x {len(stack.wavelengths_m)} wavelengths, {h}x{w} px kernels, "
              f"oversample {settings.oversample}, pupil {settings.pupil_samples}^2")
        print(f"DOE design (optimization {cam.optics.optimize_iterations} iterations x "
              f"{cam.optics.optimize_depths} depths + {settings.design_margin_steps} beyond each end): "
              f"{t_design:.2f} s")
        print(f"PSF kernels (design reused): {t_kernels:.2f} s")
        print(f"cold stack total (design + kernels + cache write): {t_design + t_cold_rest:.2f} s  (target <= 20 s)")
        print(f"cache load: best {min(loads) * 1e3:.1f} ms, median {np.median(loads) * 1e3:.1f} ms  (target << 1 s)")

        tables: dict = {}
        t = time.perf_counter()
        cal = calibrate(cam, stack, tables=tables)
        t_cal = time.perf_counter() - t
        for name, tab in tables.items():
            print(f"rotation span ({name}): {np.degrees(tab.angles_rad[-1] - tab.angles_rad[0]):.1f} deg over "
                  f"{cam.optics.depth_min_m}-{cam.optics.depth_max_m} m; lobe separation "
                  f"{np.min(tab.separation_px):.1f}-{np.max(tab.separation_px):.1f} px")
        print(f"calibration ({cal.estimator}): residual {np.degrees(cal.residual_rms_rad):.3f} deg RMS, "
              f"a = {cal.a_rad:.4f} rad, b = {cal.b_rad_m:.4f} rad m, {t_cal:.2f} s")
        rep = design.report
        for label, key in (("optimized (continuous)", "optimized_gains"), ("as built (quantized)", "quantized_gains")):
            g = rep[key]
            print(f"optimization gains, {label}: peak {100 * g['peak_gain']:+.1f} %, main/side-lobe contrast "
                  f"{100 * g['contrast_gain']:+.1f} %, main-lobe energy {100 * g['main_energy_gain']:+.1f} %")
        print(f"quantization to {rep['phase_levels']} levels: efficiency {rep['quantization_efficiency']:.4f} "
              f"(sinc^2 theory {rep['quantization_efficiency_theory']:.4f}), main-lobe energy loss "
              f"{100 * rep['quantization_main_energy_loss']:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
