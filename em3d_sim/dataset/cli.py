"""``em3d dataset``: generate randomized datasets on Dask, and verify them."""
from __future__ import annotations

from pathlib import Path

import click

from em3d_core.errors import InputError


@click.group("dataset")
def dataset() -> None:
    """Synthetic EM3D datasets: many domain-randomized scenes, rendered locally or on a Dask cluster.

    Sample k is a pure function of the configuration, the seed and k, so it is byte-identical however
    many workers make it. A run into an existing dataset folder finishes it: complete samples (checked by
    checksum) are kept, missing, partial or failed ones are made again.
    """


@dataset.command("generate")
@click.argument("config", required=False, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Dataset folder (created; an existing one of the same configuration is finished).")
@click.option("--n", "n", type=int, default=None, help="Number of samples (default: the config's n).")
@click.option("--workers", type=int, default=None,
              help="Worker processes of a local Dask cluster, one thread each (default: the CPU count).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Join an existing Dask cluster instead (its workers must see --out at the same path).")
@click.option("--seed", type=int, default=None, help="Dataset seed (default: the config's seed).")
@click.option("--drjit-threads", type=int, default=1, show_default=True,
              help="drjit threads per worker (keep workers x threads <= cores).")
@click.option("--force", is_flag=True, help="Start over if --out holds a dataset of another configuration.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def generate_cmd(config: Path | None, out: Path, n: int | None, workers: int | None, scheduler: str | None,
                 seed: int | None, drjit_threads: int, force: bool, quiet: bool) -> None:
    """Generate the dataset of CONFIG.toml into --out (default config: `em3d dataset config` prints it).

    Each sample is a folder under OUT/samples with raw.png, camera.toml, truth.exr, stokes.exr and
    meta.json (provenance included); OUT/manifest.jsonl records id, seed, status, checksums and timings.
    Exit status 1 when a sample failed (a rerun retries it), 2 on bad input.
    """
    from em3d_sim.dataset.config import load_config
    from em3d_sim.dataset.runner import generate

    if drjit_threads < 1:
        raise InputError(f"must be >= 1, got {drjit_threads}", field="--drjit-threads")
    if n is not None and n < 1:
        raise InputError(f"must be >= 1 (the number of samples), got {n}", field="--n")
    cfg = load_config(config, seed=seed, n=n)
    if cfg.n < 1:
        raise InputError(f"must be >= 1 (the number of samples), got {cfg.n}", path=config, field="n")
    res = generate(cfg, out, workers=workers, scheduler=scheduler, drjit_threads=drjit_threads, force=force,
                   progress=not quiet)
    click.echo(f"{res.out}: {res.done} made, {res.skipped} already complete, {len(res.failed)} failed "
               f"of {res.n} samples in {res.elapsed_s:.1f} s on {res.workers} worker(s)")
    if res.failed:
        click.echo(f"failed: {', '.join(res.failed)} (see manifest.jsonl; rerun to retry)", err=True)
        raise SystemExit(1)


@dataset.command("config")
def config_cmd() -> None:
    """Print the default configuration (documented TOML) to start a CONFIG.toml from."""
    from em3d_sim.dataset.config import DEFAULT_CONFIG_PATH

    click.echo(DEFAULT_CONFIG_PATH.read_text(), nl=False)


@dataset.command("verify")
@click.argument("root", type=click.Path(file_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def verify_cmd(root: Path, as_json: bool) -> None:
    """Check every sample of the dataset in ROOT; name the bad ones; exit status 1 when any is bad.

    Checks: all n samples recorded done; files present with their recorded SHA-256; camera.toml valid;
    raw.png uint16 within the ADC range; truth.exr and stokes.exr readable, float32, of the window's
    shape, with sound values (depth, unit normals facing the camera, ior, mask, DoLP <= 1).
    """
    from em3d_sim.dataset.verify import report_json, report_lines, verify_dataset

    rep = verify_dataset(root)
    click.echo(report_json(rep) if as_json else "\n".join(report_lines(rep)))
    if not rep.ok:
        raise SystemExit(1)


@dataset.command("preview")
@click.argument("root", type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", "out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="PNG to write (default ROOT/preview.png).")
@click.option("--max-samples", type=int, default=12, show_default=True, help="Samples shown (rows).")
def preview_cmd(root: Path, out: Path | None, max_samples: int) -> None:
    """Contact sheet of ROOT's first samples: raw frame, truth depth and scored mask, one row each."""
    from em3d_sim.dataset.figures import preview_figure

    if max_samples < 1:
        raise InputError(f"must be >= 1, got {max_samples}", field="--max-samples")
    if not (root / "dataset.json").is_file():
        raise InputError("is not a dataset folder (no dataset.json: em3d dataset generate makes one)", path=root)
    out = out or root / "preview.png"
    shown = preview_figure(root, out, max_samples=max_samples)
    click.echo(f"{out}: {len(shown)} sample(s)")
