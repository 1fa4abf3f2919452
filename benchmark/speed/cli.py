"""Speed of the ``em3d reconstruct`` command, whole process, on one full 2448 x 2048 frame.

The frame is the speed frame of :mod:`benchmark.speed.reconstruct` (``synthetic_frame()``), written
once as ``raw.png`` + ``camera.toml`` with the project's own writers into
``$EM3D_CACHE_DIR/speed_cli`` (or ``~/.cache/em3d/speed_cli``; ``--frame DIR`` uses another folder
holding those two files).

Prints, for ``--repeat`` runs each (best and median, beside the load average: the machine is shared):

- the wall time of ``python -m em3d_core.cli reconstruct`` as a subprocess, with ``--no-figures``
  (target <= 2.5 s on the project's 2-core machines) and with the figures (target <= 4 s);
- the split of one command's work, timed phase by phase in a fresh interpreter: ``startup`` (the
  interpreter alone, ``python -c pass``), ``imports`` (the CLI and the modules ``em3d reconstruct``
  loads), ``read`` (camera file and raw PNG), ``reconstruct`` (``reconstruct()``), ``write``
  (``save_result`` without figures: EXR, PLY, JSON) and ``figures`` (the stage figures). The phases
  run one after the other here; the command overlaps two of them (the EXR and PLY files are
  written on threads while the figures are drawn), so its wall time is below the sum.

Usage: python -m benchmark.speed.cli [--repeat N] [--frame DIR] [--keep-out DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: this module's import name (``python -m`` runs it as ``__main__``; the child imports it by name)
_MODULE = __spec__.name if __spec__ is not None else __name__
#: the phases of the in-process split, in order
PHASES = ("startup", "imports", "read", "reconstruct", "write", "figures")


def frame_dir(folder: Path | None = None) -> Path:
    """The folder holding the full-frame ``raw.png`` and ``camera.toml``; written once when missing."""
    if folder is None:
        from benchmark.cache import default_cache_dir
        folder = default_cache_dir().parent / "speed_cli"
    folder = Path(folder)
    if not ((folder / "raw.png").is_file() and (folder / "camera.toml").is_file()):
        from benchmark.speed.reconstruct import synthetic_frame
        from em3d_core.camera import save_camera
        from em3d_core.io import write_raw_png

        cam, raw, _ = synthetic_frame()
        write_raw_png(folder / "raw.png", raw)
        save_camera(cam, folder / "camera.toml", header="the speed frame of benchmark.speed.reconstruct")
    return folder


def _cli_command(frame: Path, out: Path, *, figures: bool) -> list[str]:
    cmd = [sys.executable, "-m", "em3d_core.cli", "reconstruct", str(frame / "raw.png"),
           "--camera", str(frame / "camera.toml"), "--out", str(out), "--force"]
    return cmd + ([] if figures else ["--no-figures"])


def cli_wall(frame: Path, out: Path, *, figures: bool) -> float:
    """Wall seconds of one ``em3d reconstruct`` of the frame into ``out`` (a subprocess)."""
    t0 = time.perf_counter()
    subprocess.run(_cli_command(frame, out, figures=figures), check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def startup_wall() -> float:
    """Wall seconds of the interpreter alone (``python -c pass``)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    return time.perf_counter() - t0


def _child(frame: str, out: str) -> None:
    """The phases of one reconstruct command in this (fresh) interpreter; prints their seconds as JSON."""
    t = {}
    t0 = time.perf_counter()
    import em3d_core.cli  # noqa: F401  (the command group, as `em3d` loads it)
    from em3d_core.camera import load_camera
    from em3d_core.io import read_raw
    from em3d_core.reconstruct import check_frame, reconstruct, save_result
    from em3d_core.recon_figures import save_stage_figures
    from em3d_core.runtime import retain_freed_memory
    t1 = time.perf_counter()
    t["imports"] = t1 - t0
    retain_freed_memory()
    cam = load_camera(Path(frame) / "camera.toml")
    raw = read_raw(Path(frame) / "raw.png")
    check_frame(raw, cam)
    t2 = time.perf_counter()
    t["read"] = t2 - t1
    result = reconstruct(raw, cam, progress=False)
    t3 = time.perf_counter()
    t["reconstruct"] = t3 - t2
    save_result(result, out, force=True, figures=False)
    t4 = time.perf_counter()
    t["write"] = t4 - t3
    save_stage_figures(result, Path(out) / "figures")
    t["figures"] = time.perf_counter() - t4
    print(json.dumps(t))


def phase_split(frame: Path, out: Path) -> dict[str, float]:
    """Seconds of each phase of :data:`PHASES` for one command's work, timed in a fresh interpreter."""
    code = f"import {_MODULE} as m; m._child({str(frame)!r}, {str(out)!r})"
    startup = startup_wall()
    res = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return {"startup": startup, **json.loads(res.stdout.strip().splitlines()[-1])}


def _stats(xs: list[float]) -> str:
    return f"best {min(xs):.2f} s, median {statistics.median(xs):.2f} s"


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(prog="python -m benchmark.speed.cli", description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs of each measurement (default 3)")
    ap.add_argument("--frame", type=Path, default=None, help="folder with raw.png and camera.toml")
    ap.add_argument("--keep-out", type=Path, default=None, help="write the outputs here (default: a temporary folder)")
    args = ap.parse_args([] if argv is None else argv)     # benchmark.speed calls main() bare
    t0 = time.perf_counter()
    frame = frame_dir(args.frame)
    print(f"frame {frame} ready in {time.perf_counter() - t0:.1f} s ({os.cpu_count()} cores)", flush=True)
    with tempfile.TemporaryDirectory(prefix="em3d-speed-cli-") as tmp:
        out = args.keep_out or Path(tmp) / "out"
        walls: dict[str, list[float]] = {"no_figures": [], "figures": []}
        splits: list[dict[str, float]] = []
        for i in range(args.repeat):
            for key in walls:
                walls[key].append(cli_wall(frame, out, figures=key == "figures"))
            splits.append(phase_split(frame, out))
            print(f"run {i + 1}: em3d reconstruct --no-figures {walls['no_figures'][-1]:.2f} s, with figures "
                  f"{walls['figures'][-1]:.2f} s; split " + "  ".join(f"{k} {splits[-1][k]:.2f}" for k in PHASES)
                  + f" (load average {os.getloadavg()[0]:.2f})", flush=True)
    load = os.getloadavg()[0]
    print(f"em3d reconstruct --no-figures: {_stats(walls['no_figures'])} (target <= 2.5 s)")
    print(f"em3d reconstruct with figures: {_stats(walls['figures'])} (target <= 4 s)")
    med = {k: statistics.median(s[k] for s in splits) for k in PHASES}
    best = {k: min(s[k] for s in splits) for k in PHASES}
    print("split (median | best, s): " + "  ".join(f"{k} {med[k]:.2f} | {best[k]:.2f}" for k in PHASES)
          + f"; sum of medians {sum(med.values()):.2f} s; load average {load:.2f}")
    result = {}
    for key, xs in walls.items():
        result[f"cli_{key}_best_s"], result[f"cli_{key}_median_s"] = min(xs), statistics.median(xs)
    result.update({f"split_{k}_median_s": v for k, v in med.items()})
    result["load_average"] = load
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
