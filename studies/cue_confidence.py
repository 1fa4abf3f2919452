"""Depth error of the diffraction cue against its confidence, on simulated frames.

The study behind ``Reconstruction.confidence_threshold`` (the issue's stage 2: "choose the threshold
from simulated data, report depth error against confidence"), reproducible from a benchmark suite.

For every run of the suite (simulated through the benchmark's content-keyed cache, as ``em3d bench``
does) the cue of the raw frame is computed twice, the paper's (each sub-image alone) and the
improved method's pooled one (:func:`em3d_core.cepstrum.pool_neighbours`). Each cue window whose
support lies wholly on one object, without a depth step, is compared with the truth seen the way the
cepstrum sees it: the squared-Hann-weighted mean of 1/z over the window
(:func:`em3d_core.surface_index.window_average_matrix`; the DH rotation is linear in 1/z). The
relative error ``e = z_cue / z_window - 1`` of the raw (unthresholded) cue is then tabulated

* by confidence bin: windows, median |e|, share of outliers (|e| > ``outlier_rel``);
* by threshold: share of textured windows kept, outliers among them, their median |e|; the
  suggested threshold is the smallest one whose kept windows hold at most ``target_outlier_share``
  outliers;
* by true depth, for the windows kept at the camera's threshold: count, median e (the cue's bias)
  and its robust spread.

Writes ``cue_confidence.json`` (the tables, every setting, the runs with their simulation keys) and
``cue_confidence.png`` (|e| against confidence; outliers and kept share against the threshold; bias
against depth) into ``--out``.

Usage: python -m studies.cue_confidence [--suite paper] [--runs NAME_OR_PREFIX* ...] --out DIR [--force]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.camera import Camera
from em3d_core.depth_cue import DepthCue
from em3d_core.metrics import Truth

#: what the study writes into --out
OUTPUTS = ("cue_confidence.json", "cue_confidence.png")
#: confidence bins of the table
CONFIDENCE_EDGES = (0.0, 0.1, 0.2, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
#: true-depth bins (m) of the bias table: the design range 0.5-1.8 m
DEPTH_EDGES = (0.45, 0.55, 0.65, 0.75, 0.85, 0.95, 1.1, 1.3, 1.5, 1.7, 1.9)
#: half range (%) of the bias panel; medians beyond it are drawn at its edge with their value
BIAS_YLIM_PCT = 3.0


@dataclass(frozen=True)
class StudySettings:
    """What selects and judges the windows of the study.

    max_depth_spread : largest relative (weighted) standard deviation of z inside a window's support
        for it to count as one surface (a step makes the cue's "depth" undefined).
    outlier_rel : |e| above which a window is an outlier (relative depth error).
    target_outlier_share : outliers allowed among the kept windows for the suggested threshold.
    thresholds : the thresholds of the threshold curve.
    """

    max_depth_spread: float = 0.01
    outlier_rel: float = 0.02
    target_outlier_share: float = 0.05
    thresholds: tuple[float, ...] = tuple(np.round(np.arange(0.0, 0.91, 0.05), 2))


# ------------------------------------------------------------------ numerics (pure)
def window_truth(truth: Truth, cue: DepthCue, *, max_depth_spread: float) -> tuple[np.ndarray, np.ndarray]:
    """The truth depth of every cue window as the cepstrum sees it, and whether it is one surface.

    Parameters
    ----------
    truth : the simulated truth at sensor resolution (``z`` in m, camera frame; ``mask``, ``object_id``).
    cue : the depth cue of the same frame (window centres in frame pixels, pixel ``i`` centred at ``i``).
    max_depth_spread : see :class:`StudySettings`.

    Returns
    -------
    z_window : (gv, gu) float, metres: ``1 / sum_k w_k / z_k`` with the squared-Hann weights of the
        window (normalized); NaN where the window is not wholly on the truth's mask.
    clean : (gv, gu) bool: wholly on one object and ``sd(z) / mean(z) <= max_depth_spread``.
    """
    from em3d_core.surface_index import window_average_matrix

    z = np.asarray(truth.z, float)
    ok = np.asarray(truth.mask, bool) & np.isfinite(z) & (z > 0)
    oid = np.where(ok, np.asarray(truth.object_id, float), 0.0)
    gv, gu = cue.depth_m.shape
    rv = np.repeat(np.asarray(cue.centres_v, float), gu)
    ru = np.tile(np.asarray(cue.centres_u, float), gv)
    a = window_average_matrix(rv, ru, z.shape, window_px=cue.window_px, spacing_px=1.0)

    def avg(m: np.ndarray) -> np.ndarray:
        return (a @ np.asarray(m, float).ravel()).reshape(gv, gu)

    cover = avg(ok)
    zz = np.where(ok, z, 0.0)
    inv = avg(np.where(ok, 1.0 / np.where(ok, z, 1.0), 0.0))
    m1, m2 = avg(zz), avg(zz * zz)
    o1, o2 = avg(oid), avg(oid * oid)
    whole = cover >= 1.0 - 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        z_window = np.where(whole & (inv > 0), 1.0 / inv, np.nan)
        spread = np.sqrt(np.maximum(m2 - m1 * m1, 0.0)) / m1
    one_object = np.abs(o2 - o1 * o1) <= 1e-9 * np.maximum(o2, 1.0)
    clean = whole & one_object & (spread <= max_depth_spread)
    return z_window, clean


def confidence_table(err: np.ndarray, conf: np.ndarray, *, edges=CONFIDENCE_EDGES,
                     outlier_rel: float = 0.02) -> list[dict[str, float]]:
    """Per confidence bin ``[lo, hi)`` (the last closed): windows, median |e|, outlier share.

    ``err`` is the relative depth error (NaN: the cue gave no depth, counted as an outlier).
    """
    err = np.asarray(err, float)
    conf = np.asarray(conf, float)
    rows = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        sel = (conf >= lo) & ((conf < hi) if i < len(edges) - 2 else (conf <= hi))
        a = np.abs(err[sel])
        bad = ~(a <= outlier_rel)
        rows.append({"lo": float(lo), "hi": float(hi), "windows": int(sel.sum()),
                     "median_abs_error": float(np.nanmedian(a)) if np.isfinite(a).any() else float("nan"),
                     "outlier_share": float(bad.mean()) if sel.any() else float("nan")})
    return rows


def threshold_curve(err: np.ndarray, conf: np.ndarray, thresholds, *, outlier_rel: float = 0.02
                    ) -> list[dict[str, float]]:
    """For each threshold t: share of the windows kept (conf >= t), outliers among them, their median |e|."""
    err = np.asarray(err, float)
    conf = np.asarray(conf, float)
    n = max(err.size, 1)
    rows = []
    for t in thresholds:
        keep = conf >= t
        a = np.abs(err[keep])
        rows.append({"threshold": float(t), "kept_share": float(keep.sum() / n),
                     "outlier_share": float(np.mean(~(a <= outlier_rel))) if keep.any() else float("nan"),
                     "median_abs_error": float(np.nanmedian(a)) if np.isfinite(a).any() else float("nan")})
    return rows


def suggest_threshold(curve: list[dict[str, float]], target_outlier_share: float) -> float:
    """The smallest threshold of ``curve`` whose kept windows hold at most ``target_outlier_share``
    outliers (NaN if none does)."""
    for row in curve:
        if row["outlier_share"] <= target_outlier_share:
            return row["threshold"]
    return float("nan")


def bias_by_depth(err: np.ndarray, z_true: np.ndarray, *, edges=DEPTH_EDGES) -> list[dict[str, float]]:
    """Per true-depth bin: windows, median e (signed: the cue's bias) and 1.4826 x MAD (its spread)."""
    err = np.asarray(err, float)
    z_true = np.asarray(z_true, float)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        e = err[(z_true >= lo) & (z_true < hi) & np.isfinite(err)]
        med = float(np.median(e)) if e.size else float("nan")
        rows.append({"lo_m": float(lo), "hi_m": float(hi), "windows": int(e.size), "median_error": med,
                     "robust_sd": float(1.4826 * np.median(np.abs(e - med))) if e.size else float("nan")})
    return rows


def cue_window_errors(raw: np.ndarray, camera: Camera, truth: Truth, *, settings: StudySettings
                      ) -> dict[str, dict[str, np.ndarray]]:
    """The clean, textured windows of one frame, for the paper's cue (``"plain"``) and the pooled one:
    relative error of the raw cue, confidence, truth depth.

    Both cues are the reconstruction's own (one S0 sum, :func:`em3d_core.reconstruct.cue.cue_branch`)
    and share their window grid, so the truth of each window is computed once. Windows below the
    camera's ``min_texture_snr`` are left out (they are voids whatever their confidence). Returns, per
    cue, flat arrays ``error``, ``confidence``, ``z_true`` (m).
    """
    from em3d_core.reconstruct.cue import cue_branch

    plain, pooled, _ = cue_branch(raw, camera, pooled=True)
    z_window, clean = window_truth(truth, plain, max_depth_spread=settings.max_depth_spread)
    out = {}
    for name, cue in (("plain", plain), ("pooled", pooled)):
        sel = clean & (cue.texture_snr >= camera.reconstruction.cue.min_texture_snr)
        with np.errstate(invalid="ignore"):
            err = cue.raw_depth_m / z_window - 1.0
        out[name] = {"error": err[sel], "confidence": cue.confidence[sel], "z_true": z_window[sel]}
    return out


def summarize(windows: dict[str, np.ndarray], camera_threshold: float, settings: StudySettings) -> dict[str, Any]:
    """The three tables and the suggested threshold of one cue's pooled windows."""
    err, conf, z = windows["error"], windows["confidence"], windows["z_true"]
    curve = threshold_curve(err, conf, settings.thresholds, outlier_rel=settings.outlier_rel)
    kept = conf >= camera_threshold
    return {"windows": int(err.size),
            "by_confidence": confidence_table(err, conf, outlier_rel=settings.outlier_rel),
            "by_threshold": curve,
            "suggested_threshold": suggest_threshold(curve, settings.target_outlier_share),
            "bias_by_depth": bias_by_depth(err[kept], z[kept])}


# ------------------------------------------------------------------ figure and text (I/O)
def study_figure(path: Path, windows: dict[str, dict[str, np.ndarray]], summary: dict[str, Any],
                 camera_threshold: float) -> None:
    """|e| against confidence (both cues), outliers/kept share against the threshold, bias against depth."""
    from benchmark.figures import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    colours = {"plain": "tab:blue", "pooled": "tab:orange"}
    for name, w in windows.items():
        a = np.abs(w["error"])
        ax[0].scatter(w["confidence"], np.clip(np.nan_to_num(a, nan=1.0), 1e-5, 1.0), s=4, alpha=0.35,
                      color=colours[name], label=f"{name} ({a.size} windows)")
        curve = summary[name]["by_threshold"]
        t = [r["threshold"] for r in curve]
        ax[1].plot(t, [r["outlier_share"] for r in curve], color=colours[name], label=f"{name}: outliers")
        ax[1].plot(t, [r["kept_share"] for r in curve], color=colours[name], ls="--", label=f"{name}: kept")
        b = summary[name]["bias_by_depth"]
        zc = np.array([0.5 * (r["lo_m"] + r["hi_m"]) for r in b])
        med = np.array([100 * r["median_error"] for r in b])
        inside = np.abs(med) <= BIAS_YLIM_PCT
        ax[2].errorbar(zc[inside], med[inside], yerr=[100 * r["robust_sd"] for r, i in zip(b, inside) if i],
                       color=colours[name], marker="o", capsize=3, label=name)
        out = np.isfinite(med) & ~inside        # off the scale: a marker at the edge, the value beside it
        for x, m in zip(zc[out], med[out]):
            y = np.sign(m) * BIAS_YLIM_PCT * 0.95
            ax[2].plot([x], [y], marker="^" if m > 0 else "v", color=colours[name])
            ax[2].annotate(f"{m:+.1f}%", (x, y), fontsize=7, color=colours[name], xytext=(4, -3),
                           textcoords="offset points")
    ax[0].set(xlabel="cepstrum confidence", ylabel="|relative depth error|", yscale="log",
              title="raw cue windows on one surface")
    for a in ax[:2]:
        a.axvline(camera_threshold, color="k", lw=0.8, ls=":")
    ax[1].set(xlabel="confidence threshold", ylabel="share", ylim=(0, 1),
              title="outliers among kept windows (dotted: the camera's threshold)")
    ax[2].axhline(0, color="k", lw=0.8)
    ax[2].set(xlabel="true depth (m)", ylabel="median error (%) +- robust sd", ylim=(-BIAS_YLIM_PCT, BIAS_YLIM_PCT),
              title="cue bias by depth (kept windows)")
    for a in ax:
        a.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def format_summary(name: str, s: dict[str, Any], camera_threshold: float, settings: StudySettings) -> str:
    """The tables of one cue as text."""
    lines = [f"{name} cue: {s['windows']} windows on one surface"]
    lines.append("  confidence      windows  median|e|  outliers(|e|>%g%%)" % (100 * settings.outlier_rel))
    for r in s["by_confidence"]:
        lines.append(f"  [{r['lo']:.2f}, {r['hi']:.2f})  {r['windows']:8d}  {100 * r['median_abs_error']:8.3f}%"
                     f"  {100 * r['outlier_share']:8.1f}%")
    lines.append(f"  suggested threshold (outliers <= {100 * settings.target_outlier_share:g}% of the kept): "
                 f"{s['suggested_threshold']:.2f}; the camera's: {camera_threshold:.2f}")
    for r in s["by_threshold"]:
        if abs(r["threshold"] - camera_threshold) < 1e-9 or abs(r["threshold"] - s["suggested_threshold"]) < 1e-9:
            lines.append(f"    at {r['threshold']:.2f}: kept {100 * r['kept_share']:.1f}%, outliers "
                         f"{100 * r['outlier_share']:.1f}%, median |e| {100 * r['median_abs_error']:.3f}%")
    lines.append("  true depth (m)  windows  median e (bias)  robust sd")
    for r in s["bias_by_depth"]:
        if r["windows"]:
            lines.append(f"  [{r['lo_m']:.2f}, {r['hi_m']:.2f})  {r['windows']:7d}  {100 * r['median_error']:+8.3f}%"
                         f"  {100 * r['robust_sd']:8.3f}%")
    return "\n".join(lines)


def select_runs(suite_name: str, patterns: tuple[str, ...]) -> list:
    """The runs of a suite named by ``patterns`` (exact names, or prefixes ending in ``*``; none: all)."""
    from em3d_core.errors import InputError

    from benchmark.suites import load_suite

    runs = [r for r in load_suite(suite_name).runs
            if not patterns or any(r.name == p or (p.endswith("*") and r.name.startswith(p[:-1])) for p in patterns)]
    if not runs:
        raise InputError(f"no run of suite {suite_name!r} matches {' '.join(patterns)}", field="--runs")
    return runs


def run_study(suite_name: str, runs: list, out: Path, *, settings: StudySettings,
              progress: bool = True) -> dict[str, Any]:
    """Simulate (cached) ``runs`` of the suite, measure both cues, write the JSON and the figure."""
    from em3d_core.camera import load_camera
    from em3d_core.io import read_raw, write_json
    from em3d_core.metrics import load_truth
    from em3d_core.progress import progress_bar

    from benchmark.cache import default_cache_dir
    from benchmark.runner import simulate_cached, versions
    windows: dict[str, list[dict[str, np.ndarray]]] = {"plain": [], "pooled": []}
    run_rows, threshold = [], None
    for run in progress_bar(runs, desc=f"cue study {suite_name}", unit="run", progress=progress):
        sim_dir, cached, _, key = simulate_cached(run, default_cache_dir())
        raw, camera, truth = read_raw(sim_dir / "raw.png"), load_camera(sim_dir / "camera.toml"), load_truth(sim_dir)
        if threshold is None:
            threshold = float(camera.reconstruction.cue.confidence_threshold)
        counts = {}
        for name, w in cue_window_errors(raw, camera, truth, settings=settings).items():
            windows[name].append(w)
            counts[name] = int(w["error"].size)
        run_rows.append({"name": run.name, "sim_key": key, "windows": counts})
    merged = {n: {k: np.concatenate([w[k] for w in ws]) for k in ("error", "confidence", "z_true")}
              for n, ws in windows.items()}
    summary = {n: summarize(merged[n], threshold, settings) for n in merged}
    result = {"suite": suite_name, "runs": run_rows, "camera_confidence_threshold": threshold,
              "settings": dataclasses.asdict(settings), "versions": versions(), **summary}
    write_json(out / "cue_confidence.json", result)
    study_figure(out / "cue_confidence.png", merged, summary, threshold)
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="paper", help="suite of benchmark/suites.toml (default paper)")
    ap.add_argument("--runs", nargs="*", default=[], help="run names, or prefixes ending in * (default: all)")
    ap.add_argument("--out", type=Path, required=True, help="folder for cue_confidence.json and .png")
    ap.add_argument("--force", action="store_true", help="overwrite an earlier study in --out")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    from em3d_core.errors import InputError
    from em3d_core.io import prepare_out_dir

    settings = StudySettings()
    try:
        runs = select_runs(args.suite, tuple(args.runs))
        out = prepare_out_dir(args.out, list(OUTPUTS), force=args.force)
        result = run_study(args.suite, runs, out, settings=settings, progress=not args.no_progress)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name in ("plain", "pooled"):
        print(format_summary(name, result[name], result["camera_confidence_threshold"], settings))
    print(f"wrote {out / OUTPUTS[0]} and {out / OUTPUTS[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
