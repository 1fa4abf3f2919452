"""Figures of the benchmark report (matplotlib, Agg): per run and per sweep.

Per run: ``depth.png`` (truth depth, reconstructed depth, error map, a section profile like the last
column of the paper's Fig. 3), ``methods.png`` (the DH-only / SfP-only / EM3D depths and errors side by
side on one colour scale) and ``ns.png`` (n_s per object and method against the true index, like
Fig. 4f). For the demo, ``normals.png`` (true and reconstructed normals, their angle map; see
:func:`normals_figure`). Per sweep: ``sweep_<variable>.png`` (errors against the swept variable, one line per method).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.io import atomic_path
from em3d_core.metrics import Recon, Truth, _angles_deg, as_float, resample_truth

METHOD_LABELS = {"flat_true_level": "flat, true level (oracle)", "flat_cue_level": "flat, cue level",
                 "dh_raw": "DH-PSF only (raw)", "dh_completed": "DH-PSF only (completed)",
                 "sfp_only": "SfP only (n=1.5)", "em3d_paper": "EM3D (paper, authors' script)", "em3d_paper_text": "EM3D (paper text)", "em3d_improved": "EM3D (improved)"}
DPI = 80


def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed), imported on first use."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: Path) -> None:
    """Write ``fig`` to ``path`` (atomically, at the benchmark's DPI) and close it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, bbox_inches="tight")
    pyplot().close(fig)


def _profile_row(mask: np.ndarray) -> int:
    rows = np.nonzero(mask.any(axis=1))[0]
    if rows.size == 0:
        return mask.shape[0] // 2
    counts = mask.sum(axis=1)
    return int(rows[np.argmin(np.abs(rows - np.average(np.arange(mask.shape[0]), weights=counts)))])


def run_figures(out_dir: Path, name: str, truth: Truth, recons: dict[str, Recon],
                metrics: dict[str, dict[str, Any]], *, main: str = "em3d_improved") -> list[str]:
    """Write the three figures of one run into ``out_dir``; return their file names."""
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    main = main if main in recons else next(iter(recons))
    by_shape = {r.z.shape: resample_truth(truth, r.z.shape) for r in recons.values()}
    grid = {m: by_shape[r.z.shape] for m, r in recons.items()}
    t = grid[main]
    zt_mm = np.where(t.mask, t.z, np.nan) * 1e3
    finite = zt_mm[np.isfinite(zt_mm)]
    lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
    pad = max(0.5, 0.1 * (hi - lo))
    vlim = (lo - pad, hi + pad)

    # depth.png: truth, main reconstruction, error map, section profile
    fig, ax = plt.subplots(1, 4, figsize=(18, 4.2), layout="constrained")
    z_main = recons[main].z * 1e3
    for a, img, title in ((ax[0], np.where(np.isfinite(t.z), t.z * 1e3, np.nan), "truth Z (mm)"),
                          (ax[1], z_main, f"{METHOD_LABELS.get(main, main)} Z (mm)")):
        im = a.imshow(img, vmin=vlim[0], vmax=vlim[1], cmap="viridis")
        a.set_title(title)
        fig.colorbar(im, ax=a, shrink=0.8)
    err = np.where(t.mask, z_main - zt_mm, np.nan)
    e = np.nanpercentile(np.abs(err), 99) if np.isfinite(err).any() else 1.0
    im = ax[2].imshow(err, cmap="coolwarm", vmin=-e, vmax=e)
    d = metrics[main]["depth"]
    ax[2].set_title(f"error (mm), dz/z = {100 * as_float(d['normalized_error']):.3f} %")
    fig.colorbar(im, ax=ax[2], shrink=0.8)
    # the section: one row of the truth at full resolution, every method on its own grid, drawn in
    # frame pixel coordinates (a grid binned b times has its pixel j centred at b j + (b - 1) / 2)
    row_full = _profile_row(truth.mask)
    h_full, w_full = truth.z.shape
    ax[1].axhline((row_full + 0.5) * t.z.shape[0] / h_full - 0.5, color="r", ls="--", lw=0.8)
    ax[3].plot(np.where(truth.mask[row_full], truth.z[row_full] * 1e3, np.nan), "k-", lw=2, label="truth")
    for m, r in recons.items():
        h, w = r.z.shape
        i = min(h - 1, int((row_full + 0.5) * h / h_full))
        cols = (np.arange(w) + 0.5) * w_full / w - 0.5
        ax[3].plot(cols, np.where(grid[m].mask[i], r.z[i] * 1e3, np.nan), lw=1, label=METHOD_LABELS.get(m, m))
    zrow = truth.z[row_full][truth.mask[row_full]] * 1e3
    if zrow.size:                         # keep the truth readable: wild estimates leave the axis
        span = max(2.0, 0.5 * float(zrow.max() - zrow.min()))
        ax[3].set_ylim(float(zrow.min()) - span, float(zrow.max()) + span)
    ax[3].set_title(f"section: frame row {row_full}")
    ax[3].set_xlabel("column (px)")
    ax[3].set_ylabel("Z (mm)")
    ax[3].legend(fontsize=7)
    fig.suptitle(name)
    save_figure(fig, out_dir / "depth.png")

    # methods.png: every method's depth and error, same scales
    n = len(recons)
    fig, ax = plt.subplots(2, n, figsize=(3.6 * n, 6.6), squeeze=False, layout="constrained")
    for j, (m, r) in enumerate(recons.items()):
        g = grid[m]
        ax[0, j].imshow(r.z * 1e3, vmin=vlim[0], vmax=vlim[1], cmap="viridis")
        ax[0, j].set_title(METHOD_LABELS.get(m, m), fontsize=9)
        im = ax[1, j].imshow(np.where(g.mask, r.z - g.z, np.nan) * 1e3, cmap="coolwarm", vmin=-e, vmax=e)
        dm = metrics[m]["depth"]
        ax[1, j].set_title(f"dz/z {100 * as_float(dm['normalized_error']):.3f} %, relief "
                           f"{as_float(metrics[m]['shape']['relief_error_mm']):.2f} mm, "
                           f"compl. {100 * as_float(dm['completeness']):.0f} %", fontsize=8)
        for a in ax[:, j]:
            a.set_xticks([])
            a.set_yticks([])
    fig.colorbar(im, ax=ax[1].tolist(), shrink=0.8, label="error (mm)")
    fig.suptitle(f"{name}: depth (top, mm, {vlim[0]:.0f}-{vlim[1]:.0f}) and error (bottom)")
    save_figure(fig, out_dir / "methods.png")

    # ns.png: n_s per object per method, true index as a line
    objs = [o for o in metrics[main].get("objects", []) if o.get("score", True)]
    fig, a = plt.subplots(figsize=(max(4, 1.8 * len(objs) + 2), 3.5))
    methods_ns = [m for m in recons if m.startswith("em3d")]
    width = 0.8 / max(1, len(methods_ns))
    for j, m in enumerate(methods_ns):
        rows = {o["name"]: o for o in metrics[m].get("objects", [])}
        vals = [as_float(rows.get(o["name"], {}).get("n_s")) for o in objs]
        a.bar(np.arange(len(objs)) + (j - (len(methods_ns) - 1) / 2) * width, vals, width,
              label=METHOD_LABELS.get(m, m))
    for i, o in enumerate(objs):
        a.hlines(as_float(o.get("ior")), i - 0.45, i + 0.45, colors="k", lw=2, label="true index" if i == 0 else None)
    a.set_xticks(np.arange(len(objs)), [f"{o['name']}\n({o['material']})" for o in objs], fontsize=8)
    a.set_ylabel("surface index n_s")
    shown = [as_float(o.get("ior")) for o in objs] + [as_float(r.get("n_s")) for m in methods_ns
                                                   for r in metrics[m].get("objects", []) if r.get("score", True)]
    shown = [v for v in shown if np.isfinite(v)]
    if shown:
        a.set_ylim(min(shown) - 0.15, max(shown) + 0.15)
    a.legend(fontsize=7)
    a.set_title(f"{name}: n_s per object")
    save_figure(fig, out_dir / "ns.png")
    return ["depth.png", "methods.png", "ns.png"]


def normal_rgb(n: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals as an RGB image: (n + 1) / 2 per component (camera frame), white where NaN."""
    rgb = np.clip((np.asarray(n, float) + 1.0) / 2.0, 0.0, 1.0)
    return np.where(np.isfinite(rgb).all(axis=-1, keepdims=True), rgb, 1.0)


def normals_figure(path: Path, truth: Truth, recon: Recon, metrics: dict[str, Any], *,
                   label: str = METHOD_LABELS["em3d_improved"], max_err_deg: float = 30.0) -> None:
    """True normals, ``recon``'s normals and the angle between them (degrees) on the scored pixels.

    The normals are drawn as RGB ((n + 1) / 2 of the camera-frame components, :func:`normal_rgb`)
    on ``recon``'s grid (the truth area-averaged onto it); the angle map runs from 0 to
    ``max_err_deg``; the titles carry ``metrics``'s (:func:`em3d_core.metrics.score_arrays`) normal
    median and share within 11.25 deg.
    """
    plt = pyplot()
    t = resample_truth(truth, recon.z.shape)
    n = recon.normals if recon.normals is not None else np.full(recon.z.shape + (3,), np.nan)
    n_true = np.where(t.mask[..., None], t.normals, np.nan)
    err = np.where(t.mask, _angles_deg(n, t.normals), np.nan)
    fig, ax = plt.subplots(1, 3, figsize=(13.5, 4.2), layout="constrained")
    ax[0].imshow(normal_rgb(n_true))
    ax[0].set_title("true normals (RGB = (n + 1) / 2)")
    ax[1].imshow(normal_rgb(np.where(t.mask[..., None], n, np.nan)))
    ax[1].set_title(f"{label} normals")
    im = ax[2].imshow(err, cmap="magma", vmin=0.0, vmax=max_err_deg)
    nm = metrics.get("normals", {})
    ax[2].set_title(f"angle error (deg): median {as_float(nm.get('median_deg')):.1f}, "
                    f"{100 * as_float(nm.get('within_11.25_deg')):.0f} % within 11.25")
    fig.colorbar(im, ax=ax[2], shrink=0.8)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    save_figure(fig, path)


def sweep_figure(path: Path, variable: str, rows: list[dict[str, Any]],
                 metrics: tuple[str, ...] = ("depth.normalized_error", "shape.relief_error_mm",
                                             "shape.normal_error_median_deg", "n_s_error")) -> None:
    """Errors against a swept variable: one panel per metric, one line per method.

    ``rows`` are summary rows of the sweep's runs (``x`` and ``methods[m]["flat"]``); ``n_s_error`` is
    the first scored object's.
    """
    plt = pyplot()
    rows = sorted(rows, key=lambda r: r["x"])
    methods = list(rows[0]["methods"]) if rows else []
    fig, ax = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 3.6), squeeze=False)
    for a, metric in zip(ax[0], metrics):
        for m in methods:
            ys = [_metric(r["methods"][m], metric) for r in rows]
            a.plot([r["x"] for r in rows], ys, "o-", label=METHOD_LABELS.get(m, m))
        a.set_xlabel(variable)
        a.set_ylabel(metric)
        if metric == "depth.normalized_error":
            a.set_yscale("log")
        a.grid(alpha=0.3)
    ax[0, 0].legend(fontsize=7)
    fig.suptitle(f"error against {variable}")
    save_figure(fig, path)


def _metric(method_row: dict[str, Any], metric: str) -> float:
    if metric == "n_s_error":
        objs = [o for o in method_row["metrics"].get("objects", []) if o.get("score", True)]
        return as_float(objs[0].get("n_s_error")) if objs else float("nan")
    return as_float(method_row["flat"].get(metric))

