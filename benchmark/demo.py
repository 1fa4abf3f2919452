"""``em3d demo`` (``make demo``): simulate a built-in scene, reconstruct it, score it, draw the figures.

The default is a window on the paper's Fig. 3c scene, a nearly transparent glass beaker before a
textured wall: the frame is simulated (or taken from the benchmark's simulation cache), reconstructed
with every method of the benchmark (DH-PSF only, SfP only, EM3D paper, EM3D improved), scored against
the truth, and the figures and a short summary are written to the output folder. A few minutes at
most on 2 cores (most of it building the PSF stack the first time).
"""
from __future__ import annotations

from pathlib import Path

import click

from em3d_core.io import prepare_out_dir, write_json
from em3d_core.metrics import as_float

from benchmark.suites import SCENES_DIR, Run

#: the built-in demo: scene stem, sensor window (x, y, w, h; centred on the optical axis), samples
DEMO_SCENE = "fig3c_glass_beaker"
DEMO_ROI = (1096, 896, 256, 256)
DEMO_SPP = 16
OUTPUTS = ("summary.json", "report.md", "metrics.json")


@click.command("demo")
@click.option("--out", "out", type=click.Path(path_type=Path), default=Path("demo_out"), show_default=True,
              help="Output folder.")
@click.option("--scene", "scene", default=DEMO_SCENE, show_default=True,
              help="Scene of scenes/ (stem of the .toml file).")
@click.option("--force", is_flag=True, help="Overwrite an earlier demo's outputs in --out.")
def demo(out: Path, scene: str, force: bool) -> None:
    """Simulate, reconstruct and score one built-in scene; print where the figures are and a summary."""
    from em3d_core.commands.score import format_metrics
    from em3d_core.errors import InputError

    from benchmark.cache import default_cache_dir
    from benchmark.report import write_report
    from benchmark.runner import BenchOptions, run_one, versions

    if not (SCENES_DIR / f"{scene}.toml").is_file():
        raise InputError(f"no scene scenes/{scene}.toml; choose one of "
                         f"{', '.join(sorted(p.stem for p in SCENES_DIR.glob('*.toml')))}", field="--scene")
    prepare_out_dir(out, list(OUTPUTS), force=force)
    run = Run(name=scene, scene=scene, roi=DEMO_ROI if scene == DEMO_SCENE else None,
              spp=DEMO_SPP if scene == DEMO_SCENE else None)
    click.echo(f"em3d demo: {scene} (window {list(run.roi) if run.roi else 'of the scene file'}); "
               "simulating (cached after the first time), reconstructing, scoring ...")
    opts = BenchOptions(out_dir=out, cache_dir=default_cache_dir())
    row = run_one(run, opts)
    main = row["methods"].get("em3d_improved") or next(iter(row["methods"].values()))
    write_json(out / "metrics.json", main["metrics"])
    summary = {"suite": "demo", "description": f"em3d demo on {scene}", "runs": [row], "groups": {},
               "gates": [], "passed": True, "errors": [], "versions": versions(),
               "simulated": int(not row["cached"]), "cached": int(row["cached"]),
               "seconds_total": row["seconds_total"], "sweep_figures": {}}
    write_json(out / "summary.json", summary)
    write_report(out / "report.md", summary)
    click.echo(f"\n{row.get('description', '')}")
    took = "cached" if row["cached"] else f"{row['seconds_simulate']:.1f} s"
    click.echo(f"simulation: {row['sim_dir']} ({took})")
    click.echo("\nEM3D (improved) against the truth:")
    click.echo(format_metrics(main["metrics"]))
    click.echo("\nnormalized depth error per method:")
    for m, v in row["methods"].items():
        click.echo(f"  {m:<14} {100 * as_float(v['flat'].get('depth.normalized_error')):8.3f} %   "
                   f"completeness {100 * as_float(v['flat'].get('depth.completeness')):5.1f} %   {v['seconds']:.2f} s")
    figs = [out / "scenes" / scene / f for f in row.get("figures", [])]
    click.echo("\nfigures:\n" + "\n".join(f"  {p}" for p in figs))
    click.echo(f"report: {out / 'report.md'}")

