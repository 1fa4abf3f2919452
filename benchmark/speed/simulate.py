"""Speed of the simulator (`em3d simulate`): render apart from imaging + sensor, and full-frame imaging.

Prints:

- end to end, a 1224 x 1024 window at 64 spp of a paper scene: render time, imaging time, sensor
  time, and (imaging + sensor) / render (goal: at most 0.25);
- imaging alone of a full 2448 x 2048 frame (plus the PSF margin) with 32 depth layers, the real
  PSF stack: wall time (goal: at most 10 s on 2 cores) and peak memory (goal: at most 6 GiB),
  measured in a fresh child process (peak RSS from ``resource``, numpy allocations by tracemalloc).

The PSF stack comes from ``em3d_sim.optics.build_psf_stack`` (its disk cache; building it the first
time is timed apart).

Usage: python -m benchmark.speed.simulate [--scene PATH] [--spp N] [--roi X,Y,W,H] [--skip-render]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

from benchmark.suites import SCENES_DIR

DEFAULT_SCENE = SCENES_DIR / "fig4_three_boxes.toml"
DEFAULT_ROI = "612,512,1224,1024"


def full_frame_imaging(n_layers: int = 32, workers: int = 2) -> dict[str, float]:
    """Image a synthetic full frame (tilted floor of depths 0.6-1.8 m, a near disk) with the real stack."""
    import numpy as np

    from em3d_core.camera import preset_camera
    from em3d_sim.imaging import layered_imaging, plan_layers
    from em3d_sim.optics import build_psf_stack

    cam = preset_camera("em3d-prototype")
    stack = build_psf_stack(cam)
    m = max(stack.psf.shape[1:]) // 2 + 1
    h, w = cam.sensor.height_px + 2 * m, cam.sensor.width_px + 2 * m
    yy, xx = np.mgrid[0:h, 0:w]
    z = 0.6 + 1.2 * yy / h + 0.1 * xx / w
    z = np.where((xx - w / 2) ** 2 + (yy - h / 2) ** 2 < 600**2, 0.55, z)
    stokes = np.random.default_rng(0).random((3, h, w), dtype=np.float32)
    stokes[1:] -= 0.5
    plan = plan_layers(z, n_layers)
    tracemalloc.start()
    t0 = time.perf_counter()
    layered_imaging(stokes, z, stack, plan=plan, workers=workers)
    seconds = time.perf_counter() - t0
    traced = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"seconds": seconds, "layers_used": int(np.unique(plan.index).size), "frame": f"{w}x{h}",
            "kernel": "x".join(map(str, stack.psf.shape[1:])), "traced_gib": traced / 2**30,
            "peak_rss_gib": rss / 2**30}


def _child(q) -> None:
    try:
        q.put(full_frame_imaging())
    except Exception as exc:  # report it in the parent instead of leaving it waiting
        q.put({"error": f"{type(exc).__name__}: {exc}"})


def end_to_end(scene: Path, spp: int, roi: tuple[int, int, int, int]) -> dict[str, float]:
    from em3d_core.camera import preset_camera
    from em3d_sim.optics import build_psf_stack
    from em3d_sim.scene import load_scene
    from em3d_sim.simulate import simulate_scene

    sc = load_scene(scene)
    t0 = time.perf_counter()
    stack = build_psf_stack(preset_camera(sc.camera.preset))
    psf_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        meta = simulate_scene(sc, tmp, spp=spp, roi=roi, psf_stack=stack, progress=False)
    t = meta["timings"]
    return {"psf_stack_s": psf_s, "render_s": t["render_s"], "imaging_s": t["imaging_s"], "sensor_s": t["sensor_s"],
            "total_s": t["total_s"], "layers_used": meta["settings"]["layers_used"],
            "variant": meta["settings"]["variant"]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--roi", default=DEFAULT_ROI, help="window X,Y,W,H (default 612,512,1224,1024)")
    ap.add_argument("--skip-render", action="store_true", help="only the full-frame imaging")
    args = ap.parse_args([] if argv is None else argv)   # benchmark.speed calls main() bare

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(q,))
    p.start()
    img = q.get()
    p.join()
    if "error" in img:
        raise RuntimeError(f"full-frame imaging failed: {img['error']}")
    print(f"full-frame imaging {img['frame']} px, {img['layers_used']} layers, kernel {img['kernel']}: "
          f"{img['seconds']:.2f} s (goal <= 10 s), peak RSS {img['peak_rss_gib']:.2f} GiB, "
          f"numpy peak {img['traced_gib']:.2f} GiB (goal <= 6 GiB)", flush=True)
    if args.skip_render:
        return
    roi = tuple(int(v) for v in args.roi.split(","))
    e = end_to_end(args.scene, args.spp, roi)  # type: ignore[arg-type]
    ratio = (e["imaging_s"] + e["sensor_s"]) / e["render_s"]
    print(f"end to end {args.scene.name}, window {roi[2]}x{roi[3]}, {args.spp} spp ({e['variant']}): "
          f"render {e['render_s']:.1f} s, imaging {e['imaging_s']:.2f} s ({e['layers_used']} layers), "
          f"sensor {e['sensor_s']:.2f} s, total {e['total_s']:.1f} s; "
          f"(imaging + sensor) / render = {ratio:.3f} (goal <= 0.25); PSF stack {e['psf_stack_s']:.1f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
