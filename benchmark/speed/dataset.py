"""Throughput of `em3d dataset generate`: samples per minute at a small window, with 1 and 2 workers.

Each worker count makes a fresh dataset of the default configuration (window and spp overridden) with
the real simulator on a LocalCluster, and prints:

- wall samples/min: samples / wall time of the whole run, cluster start and worker warm-up included
  (what a user of a short run sees);
- task samples/min: workers x 60 / mean per-sample task time from the manifest (the rate a long run
  approaches when the workers have their cores to themselves; on a shared machine, less);
- the mean per-sample times of the render and of the whole task. Renders of a new scene structure
  pay drjit's kernel compilation (cached on disk afterwards), hence mean, not median.

The machine's load average is printed with the numbers: on a shared machine they are noisy.

Usage: python -m benchmark.speed.dataset [--n N] [--window W] [--spp S] [--workers 1,2]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path


def measure(n: int, window: int, spp: int, workers: int, root: Path) -> dict[str, float]:
    """Make an ``n``-sample dataset on ``workers`` workers; return its timings (seconds, samples/min)."""
    from em3d_sim.dataset.config import config_from_dict
    from em3d_sim.dataset.manifest import Manifest
    from em3d_sim.dataset.runner import generate

    cfg = config_from_dict({"n": n, "camera": {"window_px": [window, window], "spp": spp}})
    t0 = time.perf_counter()
    res = generate(cfg, root / f"w{workers}", workers=workers, progress=False)
    wall = time.perf_counter() - t0
    recs = [r for r in Manifest(res.out).lines() if r["status"] == "done"]
    task = statistics.fmean(r["timings"]["total_s"] for r in recs)
    render = statistics.fmean(r["timings"].get("simulator_render_s", float("nan")) for r in recs)
    return {"done": res.done, "failed": len(res.failed), "wall_s": wall, "wall_per_min": 60 * res.done / wall,
            "task_s": task, "render_s": render, "task_per_min": workers * 60 / task}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=8, help="samples per run (default 8)")
    ap.add_argument("--window", type=int, default=32, help="square window side, pixels (default 32)")
    ap.add_argument("--spp", type=int, default=4, help="samples per pixel (default 4)")
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    args = ap.parse_args([] if argv is None else argv)     # benchmark.speed calls main() bare
    counts = [int(w) for w in args.workers.split(",")]
    import os

    print(f"speed dataset: {args.n} samples, window {args.window}x{args.window} px, spp {args.spp}, "
          f"real simulator, LocalCluster on {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="em3d_speed_dataset_") as tmp:
        # warm the PSF cache and drjit's kernel cache so that neither run pays for them alone
        measure(2, args.window, args.spp, 1, Path(tmp) / "warm")
        for w in counts:
            m = measure(args.n, args.window, args.spp, w, Path(tmp))
            print(f"  {w} worker(s): {m['wall_per_min']:.1f} samples/min wall ({m['done']} done, {m['failed']} failed "
                  f"in {m['wall_s']:.1f} s, cluster start included); {m['task_per_min']:.1f} samples/min from task "
                  f"times (mean task {m['task_s']:.2f} s, render {m['render_s']:.2f} s); "
                  f"load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main(sys.argv[1:])
