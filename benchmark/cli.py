"""``em3d bench``: simulate, reconstruct and score a suite; report; exit 1 on a failed gate."""
from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import click

from em3d_core.io import prepare_out_dir

from benchmark.cache import default_cache_dir
from benchmark.gates import GATES_FILE, check_coverage, check_gates, suite_gates, unmatched_runs
from benchmark.suites import load_suite, suite_names


@click.command("bench")
@click.option("--suite", "suite_name", default="quick", show_default=True,
              help=f"Suite of benchmark/suites.toml: {', '.join(suite_names())}.")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None,
              help="Output folder: summary.json, report.md, scenes/<run>/*.png.")
@click.option("--list", "list_only", is_flag=True, help="List the suite's runs and exit.")
@click.option("--jobs", type=click.IntRange(1, 64), default=None,
              help="Runs in parallel on this machine (processes; default 1).")
@click.option("--workers", type=int, default=None,
              help="Run on a local Dask cluster of N worker processes instead (the engine of `em3d dataset`), "
                   "one run each at a time, the cores shared among them.")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run on an existing Dask cluster instead: its workers must run this em3d and see --out and "
                   "--cache-dir at the same paths; their EM3D_THREADS bounds each reconstruction.")
@click.option("--force", is_flag=True, help="Overwrite an existing summary.json / report.md in --out.")
@click.option("--cache-dir", type=click.Path(path_type=Path), default=None,
              help="Simulation cache (default $EM3D_CACHE_DIR/bench or ~/.cache/em3d/bench).")
@click.option("--no-figures", is_flag=True, help="Skip the figures (faster).")
@click.option("--gates", "gates_file", type=click.Path(path_type=Path), default=None,
              help="Gate thresholds file (default benchmark/gates.toml); it must gate runs of the suite.")
def bench(suite_name: str, out: Path | None, list_only: bool, jobs: int | None, workers: int | None,
          scheduler: str | None, force: bool, cache_dir: Path | None, no_figures: bool,
          gates_file: Path | None) -> None:
    """Simulate, reconstruct and score every scene of a suite with every method (DH-PSF only raw and
    completed, SfP only, EM3D paper, EM3D improved); write summary.json, report.md and figures.

    Simulations are cached by the content of scene, camera and simulator version, so a second run only
    reconstructs; a rerun after an interruption simulates only what is missing (the cache is the
    record; an entry appears whole or not at all). With --workers or --scheduler each run is one task
    on a Dask cluster, with the same results. Exits 1 when a gate of benchmark/gates.toml fails,
    naming it. A --gates file that gates none of the suite's runs (missing, empty, another suite's) is
    refused before anything runs; with the default file, a suite without gates there (seeds, frames)
    runs ungated and says so. In a gated suite every run is checked by a gate (its own, or one over the
    suite's statistics) or listed under [SUITE] as ungated = [...] in the gates file; else refused.
    """
    suite = load_suite(suite_name)
    if list_only:
        click.echo(f"suite {suite.name}: {suite.description}")
        for r in suite.runs:
            extra = [f"roi={list(r.roi)}" if r.roi else "", f"spp={r.spp}" if r.spp else "",
                     f"{r.variable}={r.x:g}" if r.variable else ""]
            where = r.description if r.config is not None else f"scenes/{r.scene}.toml"
            click.echo(f"  {r.name:<36} {where} {' '.join(e for e in extra if e)}".rstrip())
        for g in suite.groups:
            click.echo(f"  group {g.name} ({g.kind}): {', '.join(g.runs)}")
        return
    if out is None:
        raise click.UsageError("--out DIR is required (or --list)")
    from benchmark.runner import JOBS_OR_DASK, OUTPUTS, BenchOptions, check_engine, dask_engine, run_suite

    if jobs is not None and (workers is not None or scheduler is not None):     # even --jobs 1
        raise click.UsageError(JOBS_OR_DASK)
    opts = BenchOptions(out_dir=out, cache_dir=cache_dir or default_cache_dir(), jobs=jobs or 1,
                        figures=not no_figures, gates_file=gates_file or GATES_FILE, workers=workers,
                        scheduler=scheduler)
    check_engine(opts)
    gates = suite_gates(suite, gates_file or GATES_FILE)
    if gates_file is not None:
        check_gates(suite, gates, gates_file)
    ungated = check_coverage(suite, gates, gates_file or GATES_FILE)     # every run gated, or listed ungated
    with contextlib.ExitStack() as stack:
        # the cluster first: a scheduler that does not answer is refused before --out is made
        client = stack.enter_context(dask_engine(opts)) if opts.on_dask else None
        prepare_out_dir(out, list(OUTPUTS), force=force)
        summary = run_suite(suite, opts, progress=True, client=client)
    for r in summary["runs"]:
        if r.get("error"):
            click.echo(f"run {r['name']} failed: {r['error']}", err=True)
    failed = [g for g in summary["gates"] if not g["passed"]]
    n = len(summary["gates"])
    verdict = f"gates {n - len(failed)}/{n} passed" if n else f"suite {suite.name} has no gates (not gated)"
    n_ungated = len(unmatched_runs(suite, gates)) if gates else 0      # all listed (check_coverage)
    if n_ungated:
        verdict += f"; {n_ungated} run(s) listed as ungated ({', '.join(ungated)})"
    click.echo(f"{len(summary['runs'])} runs in {summary['seconds_total']:.1f} s "
               f"({summary['simulated']} simulated, {summary['cached']} cached); {verdict}")
    click.echo(f"report: {out / 'report.md'}  summary: {out / 'summary.json'}")
    if failed or summary["errors"]:
        for g in failed:
            click.echo(f"FAILED gate {g['gate']}: value {g['value']}", err=True)
        sys.exit(1)
