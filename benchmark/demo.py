"""``em3d demo`` (``make demo``): simulate a built-in scene, reconstruct it, score it, draw the figures.

The default is a 1024 x 1024 px window on the cardboard box of the paper's Fig. S18a
(``scenes/s18_cardboard_box.toml``, 0.6 m, turned 30 deg) centred on its front vertical edge, so the
window holds the two faces meeting there (585-617 mm). The frame is simulated (or taken from the
benchmark's simulation cache), reconstructed by every method of the benchmark
(:mod:`benchmark.baselines`: the flat planes, DH-PSF only, SfP only, EM3D paper, EM3D improved),
scored against the truth, and drawn. The improved reconstruction is also written the way
``em3d reconstruct`` writes it (``reconstruction/``: depth and normals EXR, ``result.json``,
``pointcloud.ply``) and scored the way ``em3d score`` scores it (``metrics.json``).

Outputs in ``--out``: ``summary.json`` and ``report.md`` (every method's metrics, like ``em3d bench``),
``metrics.json``, ``reconstruction/`` and the figures under ``scenes/<scene>/``: ``depth.png``,
``methods.png``, ``ns.png`` (the benchmark's), ``normals.png`` and ``pointcloud.png``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from em3d_core.io import prepare_out_dir, write_json
from em3d_core.metrics import as_float

from benchmark.suites import SCENES_DIR, Run

#: the built-in demo: scene stem, sensor window (x, y, w, h: the box's front edge at column ~1622 of
#: the sensor, in the middle; 1024 px = 38 mm at 0.6 m), samples per pixel (the scene file's 32 take
#: 4x the render time, the bulk of the simulation; at 8 the improved method's dz/z is 0.12 %, at 16
#: 0.10 %, the baselines' 4-6 % at either)
DEMO_SCENE = "s18_cardboard_box"
DEMO_ROI = (1110, 512, 1024, 1024)
DEMO_SPP = 8
OUTPUTS = ("summary.json", "report.md", "metrics.json", "reconstruction", "scenes")
#: the method whose reconstruction the demo writes, scores into metrics.json and draws in 3-D: its
#: name in the benchmark and its ``em3d reconstruct --method``
MAIN_METHOD, MAIN_RECONSTRUCT_METHOD = "em3d_improved", "improved"


@dataclass(frozen=True)
class Column:
    """A column of the printed table: flat metric ``key`` (:func:`em3d_core.metrics.flat_metrics`)
    under ``header``, its values times ``scale`` in format ``fmt``."""

    key: str
    header: str
    scale: float = 1.0
    fmt: str = ".2f"


#: the printed table: the paper's dz/z, the shape beside it (relief error with the level offsets
#: removed, normal error), completeness; the time column follows
COLUMNS = (
    Column("depth.normalized_error", "dz/z %", 100.0, ".3f"),
    Column("shape.relief_error_mm", "relief mm", 1.0, ".2f"),
    Column("shape.relief_error_rel", "relief rel", 1.0, ".3f"),
    Column("shape.normal_error_median_deg", "normal med deg", 1.0, ".1f"),
    Column("shape.normal_within_11.25_deg", "<11.25deg %", 100.0, ".1f"),
    Column("shape.azimuth_accuracy", "azimuth %", 100.0, ".1f"),
    Column("depth.completeness", "complete %", 100.0, ".1f"),
)


def method_table(methods: dict[str, dict[str, Any]], columns: tuple[Column, ...] = COLUMNS) -> str:
    """The methods of a summary row (``{method: {"flat": {...}, "seconds": s}}``) as a text table.

    The last column is the method's run time (s); a value that is NaN or absent prints as ``-``.
    """
    width = max([len("method")] + [len(m) for m in methods])
    heads = [c.header for c in columns] + ["time s"]
    widths = [max(8, len(h)) for h in heads]

    def cell(x: float, fmt: str, w: int) -> str:
        return f"{format(x, fmt) if np.isfinite(x) else '-':>{w}}"

    lines = ["  ".join([f"{'method':<{width}}"] + [f"{h:>{w}}" for h, w in zip(heads, widths)])]
    for m, v in methods.items():
        flat = v.get("flat", {})
        cells = [cell(as_float(flat.get(c.key)) * c.scale, c.fmt, w) for c, w in zip(columns, widths)]
        cells.append(cell(as_float(v.get("seconds")), ".2f", widths[-1]))
        lines.append("  ".join([f"{m:<{width}}"] + cells))
    return "\n".join(lines)


def centred_window(roi: tuple[int, int, int, int], size: int, sensor: tuple[int, int]) -> tuple[int, int, int, int]:
    """A ``size`` x ``size`` window (pixels) with the centre of ``roi`` = (x, y, w, h), moved inside
    the ``sensor`` = (width, height) where it would leave it, its origin even (the 2x2 mosaic)."""
    x, y, w, h = roi
    sw, sh = sensor
    if size < 2 or size % 2 or size > min(sw, sh):
        raise ValueError(f"the window must be an even number of pixels from 2 to {min(sw, sh)}, got {size}")
    x0 = min(max(0, 2 * round((x + w / 2 - size / 2) / 2)), sw - size)
    y0 = min(max(0, 2 * round((y + h / 2 - size / 2) / 2)), sh - size)
    return (int(x0), int(y0), int(size), int(size))


def demo_run(scene: str, window: int | None, spp: int | None) -> Run:
    """The :class:`Run` of the demo: ``scene`` at the demo's (or the scene file's) window and spp,
    or a ``window`` x ``window`` px square on that window's centre."""
    from em3d_core.errors import InputError

    from benchmark.runner import resolve_scene

    roi = DEMO_ROI if scene == DEMO_SCENE else None
    spp = spp if spp is not None else (DEMO_SPP if scene == DEMO_SCENE else None)
    if window is not None:
        sensor = resolve_scene(Run(name=scene, scene=scene)).build_camera().sensor
        try:
            roi = centred_window(roi or tuple(sensor.roi), window, (sensor.width_px, sensor.height_px))
        except ValueError as exc:
            raise InputError(str(exc), field="--window") from None
    return Run(name=scene, scene=scene, roi=roi, spp=spp)


def write_reconstruction(sim_dir: Path, out_dir: Path):
    """Reconstruct the simulated frame of ``sim_dir`` by :data:`MAIN_METHOD` and write it as
    ``em3d reconstruct`` does (no stage figures) into ``out_dir``; returns the result."""
    from em3d_core.camera import load_camera
    from em3d_core.io import read_raw
    from em3d_core.reconstruct import reconstruct, save_result

    raw_path, cam_path = sim_dir / "raw.png", sim_dir / "camera.toml"
    result = reconstruct(read_raw(raw_path), load_camera(cam_path), method=MAIN_RECONSTRUCT_METHOD)
    save_result(result, out_dir, force=True, figures=False,
                extra={"inputs": {"raw": str(raw_path), "camera": str(cam_path), "mask": None}})
    return result


def demo_figures(fig_dir: Path, scene: str, result, truth, metrics: dict[str, Any]) -> list[str]:
    """``normals.png`` and ``pointcloud.png`` of the reconstruction ``result`` against ``truth`` (the
    scored pixels only; each cloud subsampled to :data:`MAX_CLOUD_SIDE_PX` on the long side)."""
    from em3d_core.metrics import Recon, resample_truth
    from em3d_core.pointcloud import depth_to_points
    from em3d_core.reconstruct.grid import grid_rays
    from em3d_core.recon_figures import MAX_CLOUD_SIDE_PX, save_pointcloud_figure, subsample

    from benchmark.figures import METHOD_LABELS, normals_figure

    label = METHOD_LABELS.get(MAIN_METHOD, MAIN_METHOD)
    normals_figure(fig_dir / "normals.png", truth, Recon(z=result.depth, normals=result.normals), metrics,
                   label=label)
    mask = resample_truth(truth, result.depth.shape).mask
    x, y, _ = grid_rays(result.camera, result.depth.shape, result.binning)
    xt, yt = result.camera.pixel_rays()

    def cloud(z, xx, yy, m):
        pts, _ = depth_to_points(subsample(np.where(m, z, np.nan), MAX_CLOUD_SIDE_PX),
                                 subsample(xx, MAX_CLOUD_SIDE_PX), subsample(yy, MAX_CLOUD_SIDE_PX))
        return pts

    save_pointcloud_figure([(cloud(truth.z, xt, yt, truth.mask), "truth"),
                            (cloud(result.depth, x, y, mask), label)],
                           fig_dir / "pointcloud.png", title=f"{scene}: points of the scored surface, camera frame")
    return ["normals.png", "pointcloud.png"]


@click.command("demo")
@click.option("--out", "out", type=click.Path(path_type=Path), default=Path("demo_out"), show_default=True,
              help="Output folder.")
@click.option("--scene", "scene", default=DEMO_SCENE, show_default=True,
              help="Scene of scenes/ (stem of the .toml file).")
@click.option("--window", "window", type=int, default=None,
              help=f"A square sensor window of this many pixels (even) on the centre of the demo's window "
                   f"(default: the demo's {DEMO_ROI[2]} x {DEMO_ROI[3]} px, or the scene file's).")
@click.option("--spp", "spp", type=click.IntRange(min=1), default=None,
              help=f"Samples per pixel of the simulation (default {DEMO_SPP} for the demo scene, the scene "
                   "file's for another).")
@click.option("--force", is_flag=True, help="Overwrite an earlier demo's outputs in --out.")
def demo(out: Path, scene: str, window: int | None, spp: int | None, force: bool) -> None:
    """Simulate, reconstruct and score one built-in scene; print where the figures are and a summary."""
    from em3d_core.errors import InputError
    from em3d_core.metrics import load_truth, score

    from benchmark.cache import default_cache_dir
    from benchmark.report import write_report
    from benchmark.runner import BenchOptions, run_one, versions

    t0 = time.perf_counter()
    if not (SCENES_DIR / f"{scene}.toml").is_file():
        raise InputError(f"no scene scenes/{scene}.toml; choose one of "
                         f"{', '.join(sorted(p.stem for p in SCENES_DIR.glob('*.toml')))}", field="--scene")
    run = demo_run(scene, window, spp)
    prepare_out_dir(out, list(OUTPUTS), force=force)
    click.echo(f"em3d demo: {scene} (window {list(run.roi) if run.roi else 'of the scene file'}, "
               f"{run.spp or 'the scene file'} spp); simulating (cached after the first time), "
               "reconstructing with every method, scoring ...")
    opts = BenchOptions(out_dir=out, cache_dir=default_cache_dir())
    row = run_one(run, opts)
    sim_dir = Path(row["sim_dir"])
    fig_dir = out / "scenes" / run.name
    t1 = time.perf_counter()
    result = write_reconstruction(sim_dir, out / "reconstruction")
    metrics = score(out / "reconstruction", sim_dir)          # exactly what em3d score writes
    write_json(out / "metrics.json", metrics)
    row["figures"] = list(row.get("figures", [])) + demo_figures(fig_dir, scene, result, load_truth(sim_dir),
                                                                  metrics)
    row["seconds_demo_outputs"] = time.perf_counter() - t1
    summary = {"suite": "demo", "description": f"em3d demo on {scene}", "runs": [row], "groups": {},
               "gates": [], "passed": True, "errors": [], "versions": versions(),
               "simulated": int(not row["cached"]), "cached": int(row["cached"]),
               "seconds_total": time.perf_counter() - t0, "sweep_figures": {}}
    write_json(out / "summary.json", summary)
    write_report(out / "report.md", summary)
    click.echo(f"\n{row.get('description', '')}")
    took = "cached" if row["cached"] else f"{row['seconds_simulate']:.1f} s"
    click.echo(f"simulation: {sim_dir} ({took})")
    click.echo("\nevery method against the truth (time: the method's reconstruction):")
    click.echo(method_table(row["methods"]))
    click.echo("\nfigures:\n" + "\n".join(f"  {fig_dir / f}" for f in row["figures"]))
    click.echo(f"reconstruction ({MAIN_METHOD}, as em3d reconstruct writes it): {out / 'reconstruction'}"
               f"  (pointcloud.ply: camera frame, metres)")
    click.echo(f"metrics.json (em3d score of it): {out / 'metrics.json'}")
    click.echo(f"report: {out / 'report.md'}  ({summary['seconds_total']:.1f} s in all)")
