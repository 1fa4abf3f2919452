"""The Cramer-Rao bounds on one cue window's depth against depth, texture scale and contrast.

The bounds of :func:`em3d_core.cue_bound.depth_bounds` (issue 14, "the bound") for the shipped camera:
a fronto-parallel window of ``window_px`` (the camera's cue window, 96 px) of the sliding 2 x 2 sum,
through the camera's PSF stack (:func:`em3d_sim.optics.build_psf_stack`, cached; or ``--stack``'s file), with the sensor's
noise at one mean level per raw pixel (shot, read and quantization noise,
:func:`em3d_core.cue_bound.raw_noise_var`; default half the full well), for a Gaussian texture of
feature size ``f`` px (white noise low-passed by a Gaussian of ``f / 2`` px; 1 px: white) and contrast
``c`` (its standard deviation over the mean level). Three bounds per case, sigma_z in metres:

* ``blind``: texture unknown, a Gaussian of known spectrum, the window's leakage included -- the
  target of a blind (single snapshot) estimator such as :mod:`em3d_core.dh_likelihood`;
* ``blind_periodic``: the same without leakage (the window as one period of a periodic field), an
  optimistic limit;
* ``known``: the texture known (the information of the image's mean), what no single snapshot reaches.

The table (printed, sigma_z / z in %) runs over ``depths`` (uniform in 1/z) and ``feature_px`` at the
reference contrast, then over ``contrasts`` and ``feature_px`` at ``panel_depth_m``. The study writes
``cue_bounds.json`` (every case's three bounds in metres and relative, the settings, the camera's
noise figures and the stack's cache key) and ``cue_bounds.png`` (the bounds against depth, one
curve per feature size, blind solid and known dashed; and against contrast at ``panel_depth_m``) into
``--out``.

Usage::

    python -m studies.cue_bounds --out DIR [--mean-counts C] [--window PX] [--z-range 0.5 1.8]
        [--n-depths 14] [--features 1 2 4 8 15 30] [--contrasts 0.05 0.1 0.16 0.3 0.5]
        [--contrast-ref 0.16] [--panel-depth 1.0] [--stack psf_stack.npz] [--quick] [--force] [--no-progress]

A few seconds once the PSF stack is cached (the first call per window size builds the spectra tables,
~1 s; every case is then a few milliseconds).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.cue_bound import TextureModel, depth_bounds, raw_noise_var
from em3d_core.errors import InputError
from em3d_core.psf_stack import PSFStack

__all__ = ["BoundsSettings", "BoundGrid", "QUICK", "depth_grid", "bound_grid", "contrast_curves",
           "format_tables", "study_figure", "load_inputs", "run_study", "main"]

#: what the study writes into --out
OUTPUTS = ("cue_bounds.json", "cue_bounds.png")
#: the camera the study reads (its PSF stack, sensor noise and cue window)
CAMERA = "em3d-prototype"
#: points of the figure's contrast curves (log-spaced over the settings' contrast range)
CURVE_POINTS = 25


@dataclass(frozen=True)
class BoundsSettings:
    """The grid of cases.

    z_min_m, z_max_m, n_depths : the depths (m), ``n_depths`` uniform in 1/z from z_min to z_max.
    feature_px : texture feature sizes (raw pixels; 1 = white).
    contrasts : texture contrasts (standard deviation over the mean level).
    contrast_ref : the contrast of the depth table and panel (one of ``contrasts``).
    panel_depth_m : the depth (m) of the contrast table and panel.
    mean_counts : mean level of a raw pixel (ADC counts); None = half the sensor's full well.
    window_px : cue window side (pixels of the sliding-sum intensity); None = the camera's.
    """

    z_min_m: float = 0.5
    z_max_m: float = 1.8
    n_depths: int = 14
    feature_px: tuple[float, ...] = (1, 2, 4, 8, 15, 30)
    contrasts: tuple[float, ...] = (0.05, 0.1, 0.16, 0.3, 0.5)
    contrast_ref: float = 0.16
    panel_depth_m: float = 1.0
    mean_counts: float | None = None
    window_px: int | None = None

    def validate(self, stack: PSFStack | None = None, max_count: float | None = None) -> None:
        """Raise :class:`InputError` naming the option for a value outside its range (the depths within
        ``stack``'s, the mean level at most ``max_count``, where given)."""
        zr = (self.z_min_m, self.z_max_m)
        if not all(np.isfinite(z) and z > 0 for z in zr) or self.z_min_m >= self.z_max_m:
            raise InputError(f"must be two increasing positive depths in metres, got {zr}", field="--z-range")
        if not (np.isfinite(self.panel_depth_m) and self.panel_depth_m > 0):
            raise InputError(f"must be a positive depth in metres, got {self.panel_depth_m}", field="--panel-depth")
        if stack is not None:
            lo, hi = float(np.min(stack.depths_m)), float(np.max(stack.depths_m))
            for name, zs in (("--z-range", zr), ("--panel-depth", (self.panel_depth_m,))):
                if min(zs) < lo * (1 - 1e-9) or max(zs) > hi * (1 + 1e-9):
                    raise InputError(f"must lie within the PSF stack's {lo:.3f}-{hi:.3f} m, got "
                                     f"{', '.join(f'{z:g}' for z in zs)}", field=name)
        if not 2 <= self.n_depths <= 1000:
            raise InputError(f"must be 2-1000, got {self.n_depths}", field="--n-depths")
        if not self.feature_px or not all(np.isfinite(f) and 1 <= f <= 1000 for f in self.feature_px):
            raise InputError(f"must be feature sizes of 1-1000 px, got {list(self.feature_px)}", field="--features")
        if not self.contrasts or not all(np.isfinite(c) and 0 < c <= 10 for c in self.contrasts):
            raise InputError(f"must be contrasts in (0, 10], got {list(self.contrasts)}", field="--contrasts")
        if self.contrast_ref not in self.contrasts:
            raise InputError(f"must be one of --contrasts {list(self.contrasts)}, got {self.contrast_ref}",
                             field="--contrast-ref")
        if self.mean_counts is not None and not (np.isfinite(self.mean_counts) and self.mean_counts > 0):
            raise InputError(f"must be a positive level in ADC counts, got {self.mean_counts}", field="--mean-counts")
        if self.mean_counts is not None and max_count is not None and self.mean_counts > max_count:
            raise InputError(f"must be at most the ADC's {max_count:g} counts, got {self.mean_counts}",
                             field="--mean-counts")
        if self.window_px is not None and not 16 <= self.window_px <= 512:
            raise InputError(f"must be a window side of 16-512 px, got {self.window_px}", field="--window")


#: the reduced grid of ``--quick`` (the tests' end-to-end run)
QUICK = BoundsSettings(n_depths=3, feature_px=(2, 15), contrasts=(0.1, 0.16))


@dataclass(frozen=True)
class BoundGrid:
    """The bounds of every case (m).

    z_m : (Z,) depths; feature_px : (F,); contrasts : (C,).
    blind_m, blind_periodic_m, known_m : (F, C, Z) the three bounds (:class:`em3d_core.cue_bound.DepthBounds`).
    mean_counts : the raw pixels' mean level (counts); noise_var : one raw pixel's noise variance (counts^2).
    window_px : the window side (px).
    """

    z_m: np.ndarray
    feature_px: np.ndarray
    contrasts: np.ndarray
    blind_m: np.ndarray
    blind_periodic_m: np.ndarray
    known_m: np.ndarray
    mean_counts: float
    noise_var: float
    window_px: int

    def relative(self, name: str) -> np.ndarray:
        """(F, C, Z) bound ``name`` ("blind", "blind_periodic", "known") over the depth: sigma_z / z."""
        return getattr(self, f"{name}_m") / self.z_m[None, None, :]

    def cases(self) -> list[dict[str, float]]:
        """Every case as one record (depth, feature, contrast, the three bounds in m and relative)."""
        rows = []
        for i, f in enumerate(self.feature_px):
            for j, c in enumerate(self.contrasts):
                for k, z in enumerate(self.z_m):
                    row = {"z_m": float(z), "feature_px": float(f), "contrast": float(c)}
                    for name in BOUNDS:
                        v = float(getattr(self, f"{name}_m")[i, j, k])
                        row[f"{name}_m"], row[f"{name}_rel"] = v, v / float(z)
                    rows.append(row)
        return rows


#: the three bounds, in the order of the tables
BOUNDS = ("blind", "blind_periodic", "known")


# ------------------------------------------------------------------ numerics (pure)
def depth_grid(z_min_m: float, z_max_m: float, n: int) -> np.ndarray:
    """``n`` depths (m) from ``z_min_m`` to ``z_max_m``, uniform in 1/z (the DH rotation's variable)."""
    return 1.0 / np.linspace(1.0 / z_min_m, 1.0 / z_max_m, int(n))


def bound_grid(stack: PSFStack, z_m: np.ndarray, feature_px: tuple[float, ...], contrasts: tuple[float, ...],
               *, window_px: int, mean_counts: float, noise_var: float, progress: bool = False) -> BoundGrid:
    """:func:`em3d_core.cue_bound.depth_bounds` for every feature size and contrast at the depths ``z_m``
    (m), a raw pixel's mean level ``mean_counts`` (counts) and noise variance ``noise_var`` (counts^2)."""
    from em3d_core.progress import progress_bar

    z = np.asarray(z_m, dtype=float)
    shape = (len(feature_px), len(contrasts), z.size)
    out = {name: np.empty(shape) for name in BOUNDS}
    cases = [(i, j) for i in range(len(feature_px)) for j in range(len(contrasts))]
    for i, j in progress_bar(cases, progress=progress, desc="bounds", unit="texture"):
        b = depth_bounds(stack, z, window_px, TextureModel(float(feature_px[i]), float(contrasts[j]),
                                                            float(mean_counts)), float(noise_var))
        for name in BOUNDS:
            out[name][i, j] = getattr(b, f"{name}_m")
    return BoundGrid(z_m=z, feature_px=np.asarray(feature_px, float), contrasts=np.asarray(contrasts, float),
                     blind_m=out["blind"], blind_periodic_m=out["blind_periodic"], known_m=out["known"],
                     mean_counts=float(mean_counts), noise_var=float(noise_var), window_px=int(window_px))


def contrast_curves(stack: PSFStack, settings: BoundsSettings, *, window_px: int, mean_counts: float,
                    noise_var: float, points: int = CURVE_POINTS) -> BoundGrid:
    """The bounds at ``settings.panel_depth_m`` over ``points`` contrasts log-spaced across the settings'
    contrast range, for every feature size (the figure's second panel)."""
    lo, hi = min(settings.contrasts), max(settings.contrasts)
    c = tuple(np.geomspace(lo, hi, points)) if hi > lo else (lo,)
    return bound_grid(stack, np.array([settings.panel_depth_m]), settings.feature_px, c, window_px=window_px,
                      mean_counts=mean_counts, noise_var=noise_var)


# ------------------------------------------------------------------ figure and text (I/O)
def _block(title: str, row_label: str, rows: np.ndarray, cols: np.ndarray, values: np.ndarray, row_fmt: str) -> list[str]:
    lines = [title, f"{row_label:>9} " + "".join(f"{f'{f:g} px':>9}" for f in cols)]
    for r, v in zip(rows, values):
        lines.append(f"{r:{row_fmt}} " + "".join(f"{x:9.3f}" if np.isfinite(x) else f"{'inf':>9}" for x in v))
    return lines


def format_tables(grid: BoundGrid, panel: BoundGrid, settings: BoundsSettings) -> str:
    """The bounds as sigma_z / z (%): against depth and feature at the reference contrast, then against
    contrast and feature at the panel depth (rows of ``panel`` at the settings' contrasts)."""
    j = int(np.flatnonzero(grid.contrasts == settings.contrast_ref)[0])
    head = (f"Cramer-Rao bound on one {grid.window_px} px window's depth, sigma_z / z in %; raw mean level "
            f"{grid.mean_counts:.0f} counts, noise {np.sqrt(grid.noise_var):.1f} counts rms per raw pixel; "
            "columns: texture feature size")
    lines = [head]
    names = {"blind": "blind (texture unknown, leakage: the target)", "blind_periodic": "blind, periodic window (no leakage)",
             "known": "known texture"}
    for name in BOUNDS:
        lines += [""] + _block(f"{names[name]}, contrast {settings.contrast_ref:g}", "z m", grid.z_m,
                               grid.feature_px, 100 * grid.relative(name)[:, j, :].T, "9.3f")
    for name in BOUNDS:
        lines += [""] + _block(f"{names[name]}, at {settings.panel_depth_m:g} m", "contrast", panel.contrasts,
                               panel.feature_px, 100 * panel.relative(name)[:, :, 0].T, "9.3f")
    return "\n".join(lines)


def study_figure(path: Path, grid: BoundGrid, curves: BoundGrid, settings: BoundsSettings, *, title: str) -> None:
    """Bound against depth (one colour per feature size; blind solid, known dashed, blind periodic dotted)
    at the reference contrast, and against contrast at the panel depth."""
    from benchmark.figures import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.6))
    j = int(np.flatnonzero(grid.contrasts == settings.contrast_ref)[0])
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, grid.feature_px.size))
    for i, f in enumerate(grid.feature_px):
        for name, ls, lw in (("blind", "-", 1.6), ("blind_periodic", ":", 0.8), ("known", "--", 1.2)):
            label = f"{f:g} px" if name == "blind" else None
            ax[0].plot(grid.z_m, 100 * grid.relative(name)[i, j], ls=ls, lw=lw, color=colours[i], label=label)
            ax[1].plot(curves.contrasts, 100 * curves.relative(name)[i, :, 0], ls=ls, lw=lw, color=colours[i],
                       label=label)
    for a in ax:
        a.plot([], [], "k-", label="blind (target)")
        a.plot([], [], "k:", label="blind, no leakage")
        a.plot([], [], "k--", label="known texture")
        a.set(yscale="log", ylabel="sigma_z / z (%)")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=7, ncol=2)
    ax[0].set(xlabel="depth (m)", title=f"contrast {settings.contrast_ref:g}")
    ax[1].set(xlabel="texture contrast", xscale="log", title=f"at {settings.panel_depth_m:g} m")
    ax[1].set_xticks(grid.contrasts, [f"{c:g}" for c in grid.contrasts])
    ax[1].minorticks_off()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def load_inputs(settings: BoundsSettings, stack_path: Path | None = None):
    """The camera (:data:`CAMERA`) and its PSF stack (built or read from the cache; or read from
    ``stack_path``), with ``settings`` validated against them (:class:`InputError` naming the option)."""
    from em3d_core.camera import preset_camera

    camera = preset_camera(CAMERA)
    settings.validate(max_count=camera.sensor.max_count)
    if stack_path is None:
        from em3d_sim.optics import build_psf_stack

        stack = build_psf_stack(camera)
    else:
        from em3d_core.psf_stack import read_psf_stack

        stack = read_psf_stack(stack_path, field="--stack")
    settings.validate(stack, camera.sensor.max_count)
    return camera, stack


def run_study(settings: BoundsSettings, camera, stack: PSFStack, out: Path, *, stack_source: str = "simulated",
              progress: bool = True) -> dict[str, Any]:
    """Tabulate the bounds of ``camera`` (its sensor noise, its cue window) through ``stack``, write the
    JSON and the figure into ``out``; return the JSON's content with the tables as text under ``"text"``
    (not written)."""
    from em3d_core.io import write_json

    sensor = camera.sensor
    window = int(settings.window_px if settings.window_px is not None else camera.reconstruction.cue.window_px)
    gain = float(sensor.gain_e_per_count)
    mean = float(settings.mean_counts if settings.mean_counts is not None else 0.5 * sensor.full_well_e / gain)
    noise = float(raw_noise_var(mean, gain, sensor.read_noise_e))
    z = depth_grid(settings.z_min_m, settings.z_max_m, settings.n_depths)
    grid = bound_grid(stack, z, settings.feature_px, settings.contrasts, window_px=window, mean_counts=mean,
                      noise_var=noise, progress=progress)
    panel = bound_grid(stack, np.array([settings.panel_depth_m]), settings.feature_px, settings.contrasts,
                       window_px=window, mean_counts=mean, noise_var=noise)
    curves = contrast_curves(stack, settings, window_px=window, mean_counts=mean, noise_var=noise)
    text = format_tables(grid, panel, settings)
    result = {
        "settings": {**asdict(settings), "mean_counts": mean, "window_px": window, "camera": CAMERA,
                     "texture": "Gaussian: white noise low-passed by a Gaussian of feature_px / 2 px (sigma), "
                                "std contrast x mean_counts per raw pixel"},
        "noise": {"gain_e_per_count": gain, "read_noise_e": float(sensor.read_noise_e),
                  "noise_var_counts2": noise, "full_well_e": float(sensor.full_well_e)},
        "stack": {"source": stack_source, "key": stack.key, "depths": int(len(stack.depths_m)), "z_min_m": float(np.min(stack.depths_m)),
                  "z_max_m": float(np.max(stack.depths_m)), "kernel_px": list(stack.psf.shape[1:])},
        "cases": grid.cases(),
        "panel_depth": panel.cases(),
        "contrast_curves": curves.cases(),
    }
    write_json(out / OUTPUTS[0], result)
    study_figure(out / OUTPUTS[1], grid, curves, settings,
                 title=f"{CAMERA}: CRB on one {window} px window's depth, raw mean {mean:.0f} counts "
                       f"(noise {np.sqrt(noise):.1f} counts rms), stack {stack.key or '(no key)'}")
    return {**result, "text": text}


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are InputErrors (one line, exit status 2, as every other error here)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError(message)


def main(argv: list[str] | None = None) -> int:
    d = BoundsSettings()
    ap = _Parser(prog="python -m studies.cue_bounds", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for cue_bounds.json and .png")
    ap.add_argument("--mean-counts", type=float, default=None,
                    help="mean level of a raw pixel (ADC counts; default half the full well)")
    ap.add_argument("--window", type=int, default=None, help="cue window side (px; default the camera's)")
    ap.add_argument("--z-range", type=float, nargs=2, default=[d.z_min_m, d.z_max_m], metavar=("ZMIN", "ZMAX"),
                    help="depth range (m)")
    ap.add_argument("--n-depths", type=int, default=d.n_depths, help="depths, uniform in 1/z")
    ap.add_argument("--features", type=float, nargs="+", default=list(d.feature_px), help="texture feature sizes (px)")
    ap.add_argument("--contrasts", type=float, nargs="+", default=list(d.contrasts), help="texture contrasts")
    ap.add_argument("--contrast-ref", type=float, default=d.contrast_ref, help="contrast of the depth table")
    ap.add_argument("--panel-depth", type=float, default=d.panel_depth_m, help="depth of the contrast table (m)")
    ap.add_argument("--stack", type=Path, default=None,
                    help="a psf_stack.npz to use instead of the camera's simulated stack (em3d psf's, or a measured one)")
    ap.add_argument("--quick", action="store_true", help="a reduced grid (3 depths, 2 features, 2 contrasts)")
    ap.add_argument("--force", action="store_true", help="overwrite an earlier study in --out")
    ap.add_argument("--no-progress", action="store_true")
    from em3d_core.io import prepare_out_dir

    try:
        a = ap.parse_args(argv)
        settings = BoundsSettings(z_min_m=a.z_range[0], z_max_m=a.z_range[1], n_depths=a.n_depths,
                                  feature_px=tuple(a.features), contrasts=tuple(a.contrasts),
                                  contrast_ref=a.contrast_ref, panel_depth_m=a.panel_depth,
                                  mean_counts=a.mean_counts, window_px=a.window)
        if a.quick:
            settings = replace(settings, n_depths=QUICK.n_depths, feature_px=QUICK.feature_px,
                               contrasts=QUICK.contrasts, contrast_ref=QUICK.contrast_ref)
        settings.validate()
        camera, stack = load_inputs(settings, a.stack)
        out = prepare_out_dir(a.out, list(OUTPUTS), force=a.force)
        result = run_study(settings, camera, stack, out, progress=not a.no_progress,
                           stack_source="simulated" if a.stack is None else str(a.stack))
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(result["text"])
    print(f"wrote {out / OUTPUTS[0]} and {out / OUTPUTS[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
