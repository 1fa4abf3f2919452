"""Why the paper's continuity test (GDOLP, DCD; Supplementary Eq. S20) reads the S13 scenes as it does.

Issue 20 item 1: both discontinuous S13b scenes read DCD 0. For every selected run (simulated through
the benchmark's content-keyed cache, as ``em3d bench`` does) the test is run three ways on the same
frame, so that the cause can be told apart:

* on the **ideal DoLP** of the simulation (``stokes.exr``'s S0, S1, S2 before the PSF, noiseless):
  what the scene's physics gives the test at best;
* on the **blurred DoLP** (``S0_blur``, ...: the same after the DH PSF, still noiseless);
* on the **measured DoLP** of the paper method's polarimetry (mosaic, noise, demosaicking), the
  DCD the reconstruction reports.

Each way gives the largest |GDOLP|, the DCD against the camera's ``dcd_threshold_px``, and the DoLP of
each object (median) and on the truth's depth discontinuities (:func:`em3d_core.boundaries.
truth_boundaries`, 90th percentile). Writes ``continuity_dcd.json`` (the table, every setting, the
runs with their simulation keys) and ``continuity_dcd.png`` (per run: the three DoLP maps with the
truth boundaries drawn over them, and the measured |GDOLP| against the threshold) into ``--out``.

Usage: python -m studies.continuity_dcd [--suite paper] [--runs NAME_OR_PREFIX* ...] --out DIR [--force]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.camera import Camera

#: what the study writes into --out
OUTPUTS = ("continuity_dcd.json", "continuity_dcd.png")
#: the runs studied by default
DEFAULT_RUNS = ("s13_*",)


def stokes_dolp(s0: np.ndarray, s1: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """DoLP sqrt(S1^2 + S2^2) / S0 (NaN where S0 <= 0)."""
    s0 = np.asarray(s0, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(s0 > 0, np.hypot(s1, s2) / s0, np.nan)


def continuity_of(dolp: np.ndarray, camera: Camera, factor: int, valid: np.ndarray | None = None):
    """The paper's test on a DoLP map at ``factor`` map pixels per block (the camera's settings)."""
    from em3d_core.continuity import dolp_continuity

    seg = camera.reconstruction.segmentation
    return dolp_continuity(np.nan_to_num(dolp), factor=factor, threshold=seg.gdolp_threshold,
                           dcd_threshold=seg.dcd_threshold_px, valid=valid)


def dolp_summary(dolp: np.ndarray, object_id: np.ndarray, boundary: np.ndarray, names: dict[int, str]
                 ) -> dict[str, Any]:
    """Median DoLP per object and the 90th percentile on the truth boundary pixels."""
    per = {names.get(int(k), str(int(k))): float(np.nanmedian(dolp[object_id == k]))
           for k in np.unique(object_id[object_id >= 0])}
    on = boundary & np.isfinite(dolp)
    return {"objects": per, "boundary_p90": float(np.percentile(dolp[on], 90)) if on.any() else float("nan")}


def study_run(sim_dir: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The three tests of one simulated frame: its table row and the maps of its figure."""
    from em3d_core.boundaries import truth_boundaries
    from em3d_core.camera import load_camera
    from em3d_core.io import read_exr, read_raw
    from em3d_core.metrics import load_truth
    from em3d_core.reconstruct.polarimetry import polarization_branch

    camera = load_camera(sim_dir / "camera.toml")
    truth = load_truth(sim_dir)
    stokes = read_exr(sim_dir / "stokes.exr")
    names = {int(o["id"]): o["name"] for o in truth.objects} if truth.objects else {}
    boundary = truth_boundaries(truth.z, truth.object_id)
    factor = int(camera.reconstruction.segmentation.dcd_downsample)
    lit = np.isfinite(truth.z)
    ideal = stokes_dolp(stokes["S0"], stokes["S1"], stokes["S2"])
    blurred = stokes_dolp(stokes["S0_blur"], stokes["S1_blur"], stokes["S2_blur"])
    # the paper method's stage 1 and its continuity test: what its reconstruction reports as DCD
    pol = polarization_branch(read_raw(sim_dir / "raw.png"), camera, "paper", camera.reconstruction, edges=False,
                              pol_vec=False)
    measured = np.asarray(pol.dolp, float)
    row: dict[str, Any] = {"dcd_threshold_px": int(camera.reconstruction.segmentation.dcd_threshold_px),
                           "gdolp_threshold": float(camera.reconstruction.segmentation.gdolp_threshold),
                           "boundary_px": int(boundary.sum())}
    maps = {"boundary": boundary}
    for name, dolp in (("ideal", ideal), ("blurred", blurred), ("measured", measured)):
        if name == "measured":              # the reconstruction's own test (its signal mask)
            g, dcd = pol.continuity.gdolp, pol.continuity.dcd
        else:
            c = continuity_of(dolp, camera, factor, valid=lit)
            g, dcd = c.gdolp, c.dcd
        row[name] = {"dcd": int(dcd), "gdolp_max": float(np.nanmax(np.abs(g))),
                     **dolp_summary(dolp, truth.object_id, boundary, names)}
        maps[name] = dolp
        maps[f"gdolp_{name}"] = np.abs(g)
    return row, maps


def study_figure(path: Path, rows: list[dict[str, Any]], maps: list[dict[str, np.ndarray]]) -> None:
    """Per run: ideal, blurred and measured DoLP (truth boundaries in red), measured |GDOLP|."""
    from benchmark.figures import pyplot, save_figure

    plt = pyplot()
    n = len(rows)
    fig, ax = plt.subplots(n, 4, figsize=(14, 3.3 * n), squeeze=False)
    for i, (row, m) in enumerate(zip(rows, maps)):
        top = max(0.05, float(np.nanpercentile(m["measured"], 99)))
        for j, name in enumerate(("ideal", "blurred", "measured")):
            a = ax[i, j]
            im = a.imshow(m[name], vmin=0, vmax=top, cmap="magma")
            by, bx = np.nonzero(m["boundary"])
            a.scatter(bx, by, s=0.2, color="red", alpha=0.4)
            a.set_title(f"{row['name']}: {name} DoLP (DCD {row[name]['dcd']})", fontsize=8)
            a.axis("off")
            fig.colorbar(im, ax=a, fraction=0.046)
        a = ax[i, 3]
        im = a.imshow(m["gdolp_measured"], vmin=0, vmax=max(row["gdolp_threshold"], float(np.nanmax(m["gdolp_measured"]))),
                      cmap="viridis")
        a.contour(m["gdolp_measured"] > row["gdolp_threshold"], levels=[0.5], colors="white", linewidths=0.6)
        a.set_title(f"measured |GDOLP| (max {row['measured']['gdolp_max']:.3f}, threshold {row['gdolp_threshold']:g})",
                    fontsize=8)
        a.axis("off")
        fig.colorbar(im, ax=a, fraction=0.046)
    fig.tight_layout()
    save_figure(fig, path)


def format_table(rows: list[dict[str, Any]]) -> str:
    """The printed table: DCD and largest |GDOLP| for each way, DoLP per object and on the boundary."""
    lines = [f"{'run':26s} {'boundary px':>11s} | {'DCD ideal/blurred/measured':>27s} | "
             f"{'max |GDOLP| ideal/blurred/measured':>35s} | DoLP (median per object; p90 on the boundary), ideal -> measured"]
    for r in rows:
        objs = ", ".join(f"{k} {r['ideal']['objects'][k]:.4f}->{r['measured']['objects'].get(k, float('nan')):.3f}"
                         for k in r["ideal"]["objects"])
        lines.append(f"{r['name']:26s} {r['boundary_px']:11d} | {r['ideal']['dcd']:8d} {r['blurred']['dcd']:8d} "
                     f"{r['measured']['dcd']:9d} | {r['ideal']['gdolp_max']:11.4f} {r['blurred']['gdolp_max']:11.4f} "
                     f"{r['measured']['gdolp_max']:11.4f} | {objs}; boundary {r['ideal']['boundary_p90']:.4f}->"
                     f"{r['measured']['boundary_p90']:.3f}")
    return "\n".join(lines)


def run_study(suite_name: str, runs: list, out: Path, *, progress: bool = True) -> dict[str, Any]:
    """Simulate (cached) ``runs``, test each three ways, write the JSON and the figure."""
    from em3d_core.io import write_json
    from em3d_core.progress import progress_bar

    from benchmark.cache import default_cache_dir
    from benchmark.runner import simulate_cached, versions

    rows, maps = [], []
    for run in progress_bar(runs, desc=f"continuity study {suite_name}", unit="run", progress=progress):
        sim_dir, _, _, key = simulate_cached(run, default_cache_dir())
        row, m = study_run(Path(sim_dir))
        rows.append({"name": run.name, "sim_key": key, **row})
        maps.append(m)
    result = {"suite": suite_name, "runs": rows, "versions": versions()}
    write_json(out / OUTPUTS[0], result)
    study_figure(out / OUTPUTS[1], rows, maps)
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.continuity_dcd", description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="paper", help="suite of benchmark/suites.toml (default paper)")
    ap.add_argument("--runs", nargs="*", default=list(DEFAULT_RUNS),
                    help="run names, or prefixes ending in * (default: s13_*)")
    ap.add_argument("--out", type=Path, required=True, help="folder for continuity_dcd.json and .png")
    ap.add_argument("--force", action="store_true", help="overwrite an earlier study in --out")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    from em3d_core.errors import InputError
    from em3d_core.io import prepare_out_dir

    from studies.cue_confidence import select_runs

    try:
        runs = select_runs(args.suite, tuple(args.runs))
        out = prepare_out_dir(args.out, list(OUTPUTS), force=args.force)
        result = run_study(args.suite, runs, out, progress=not args.no_progress)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(result["runs"]))
    print(f"wrote {out / OUTPUTS[0]} and {out / OUTPUTS[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
