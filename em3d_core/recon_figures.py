"""Figures of the reconstruction stages, like the paper's Fig. S12 (matplotlib, Agg canvas).

Each map is drawn from a regular subsample of its grid (every ``step``-th pixel, at most
:data:`MAX_SIDE_PX` on the long side): a figure panel is ~300 px wide, so the full 2448 x 2048 grid
would only be resampled away, and subsampling keeps segment labels and cyclic angles exact where
averaging would blend them. The colour limits (1st and 99th percentiles of the finite values) are
taken on the same subsample. All figures share one style (:data:`STYLE`) and are drawn on
``matplotlib.figure.Figure`` with the Agg canvas, without pyplot: no global figure state, no GUI backend.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from em3d_core.reconstruct import ReconstructionResult

__all__ = ["save_stage_figures", "save_pointcloud_figure", "FIGURES", "MAX_SIDE_PX", "MAX_CLOUD_SIDE_PX", "STYLE",
           "subsample"]

#: file name -> (title, [(map key, label, colour map)])
FIGURES = {
    "1_polarization.png": ("Polarization (Fig. S12b)", [("dolp", "DoLP", "viridis"), ("aolp", "AoLP phi0 (rad)", "twilight")]),
    "2_raw_normals.png": ("Raw zenith and azimuth from polarization only (Fig. S12c)",
                          [("theta_raw", "raw zenith (rad), n_s assumed", "magma"), ("phi_raw", "raw azimuth (rad)", "twilight")]),
    "3_raw_depth.png": ("Diffraction depth cue (Fig. S12d)", [("raw_depth", "raw depth (m), voids blank", "turbo"),
                                                             ("raw_confidence", "cue confidence", "gray")]),
    "3b_cue_sigma.png": ("Likelihood depth cue: uncertainty and null test", [
        ("raw_sigma_pct", "sigma / depth (%), every window", "viridis"),
        ("raw_llr", "null-test log-likelihood ratio", "magma")]),
    "4_continuity.png": ("Depth continuity (Fig. S12e)", [("gdolp", "GDOLP", "coolwarm"), ("labels", "segments", "tab10")]),
    "5_completed_depth.png": ("Completed depth (Fig. S12f)", [("completed_depth", "completed depth (m)", "turbo")]),
    "6_corrected_normals.png": ("Corrected zenith and azimuth (Fig. S12h)",
                                [("theta", "zenith (rad)", "magma"), ("phi", "azimuth (rad)", "twilight")]),
    "7_final_depth.png": ("Final absolute depth (Fig. S12i)", [("depth", "depth (m)", "turbo")]),
}

#: the long side of the subsample a map is drawn from (pixels)
MAX_SIDE_PX = 512
#: the long side of the grid subsample a point cloud is drawn from (pixels): at most ~16 k points a
#: panel, which a 4-inch 3-D panel shows as a surface; more only costs time
MAX_CLOUD_SIDE_PX = 128
#: one style for every stage figure (matplotlib rc parameters)
STYLE: dict[str, Any] = {
    "font.size": 8,
    "axes.titlesize": 9,
    "figure.titlesize": 10,
    "image.interpolation": "nearest",
    "image.origin": "upper",
    "savefig.dpi": 90,
}
#: inches per panel (width) and of the figure (height)
PANEL_W_IN, FIG_H_IN = 4.2, 3.6
#: margins (inches: left, right for the last colour bar's labels) and the panels' heights and gaps
#: (figure fractions; gaps as a share of a panel's width)
_LEFT_IN, _RIGHT_IN, _BOTTOM, _TOP, _WSPACE = 0.17, 0.5, 0.03, 0.84, 0.25


def subsample(a: np.ndarray, max_side: int = MAX_SIDE_PX) -> np.ndarray:
    """Every ``step``-th row and column of ``a`` (step = ceil(long side / max_side)), as float."""
    a = np.asarray(a)
    step = max(1, math.ceil(max(a.shape[:2]) / max_side))
    return np.asarray(a[::step, ::step], dtype=float)


def _limits(key: str, a: np.ndarray) -> tuple[float, float]:
    """Colour limits of map ``key``: 1st and 99th percentiles of the finite values (GDOLP symmetric)."""
    finite = a[np.isfinite(a)]
    vmin, vmax = (float(v) for v in np.percentile(finite, [1, 99])) if finite.size else (0.0, 1.0)
    if key == "gdolp":
        lim = max(abs(vmin), abs(vmax), 0.15)
        vmin, vmax = -lim, lim
    return vmin, (vmax if vmax > vmin else vmin + 1e-9)


def _suptitle(name: str, title: str, result: "ReconstructionResult") -> str:
    if name == "4_continuity.png":
        return title + f"  DCD = {result.dcd} ({'continuous' if result.continuous else 'discontinuous'})"
    if name == "6_corrected_normals.png" and result.segments:
        return title + "  " + ", ".join(f"n_s[{s.label}] = {s.n_s:.3f} ({s.material})" for s in result.segments)
    return title


class _Layout:
    """A figure of ``n`` image panels with their colour bars, drawn again for every stage of ``n`` panels.

    Building axes and colour bars took about half of matplotlib's time for these small figures; the
    stages share two layouts (one and two panels), whose images, colour maps, limits and titles
    change per stage. The PNGs are written with zlib level 1 (the maps are noisy: Pillow's default
    level 6 took ~0.2 s more for the seven figures, for files only ~6 % smaller).
    """

    def __init__(self, n: int) -> None:
        from matplotlib.figure import Figure

        width = PANEL_W_IN * n
        self.fig = Figure(figsize=(width, FIG_H_IN))
        axes = self.fig.subplots(1, n, squeeze=False,
                                 gridspec_kw={"left": _LEFT_IN / width, "right": 1 - _RIGHT_IN / width,
                                              "bottom": _BOTTOM, "top": _TOP, "wspace": _WSPACE})[0]
        self.panels = []
        for ax in axes:
            im = ax.imshow(np.zeros((2, 2)))
            ax.xaxis.set_visible(False)     # a frame (the spines), no ticks
            ax.yaxis.set_visible(False)
            self.panels.append((ax, im, self.fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)))

    def draw(self, images: list[tuple[np.ndarray, str, str, tuple[float, float]]], suptitle: str, path: Path) -> None:
        """Draw ``images`` ((map, label, colour map, (vmin, vmax)) per panel) under ``suptitle`` into ``path``."""
        from em3d_core.io import atomic_path

        for (ax, im, cbar), (a, label, cmap, (vmin, vmax)) in zip(self.panels, images):
            h, w = a.shape
            with im.callbacks.blocked():         # the colour bar is redrawn once, below
                im.set_data(a)
                im.set_extent((-0.5, w - 0.5, h - 0.5, -0.5))
                im.set_cmap(cmap)
                im.set_clim(vmin, vmax)
            cbar.update_normal(im)
            ax.set_title(label)
        self.fig.suptitle(suptitle)
        with atomic_path(path) as tmp:
            self.fig.savefig(tmp, format="png", metadata={"Software": None}, pil_kwargs={"compress_level": 1})


def save_stage_figures(result: "ReconstructionResult", out_dir: str | Path) -> list[Path]:
    """Write one PNG per stage of :data:`FIGURES` (those whose maps the result holds) into ``out_dir``;
    returns the paths."""
    import matplotlib

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    maps = dict(result.maps)
    maps["depth"] = result.depth
    maps["labels"] = np.where(result.labels > 0, result.labels, np.nan)
    written = []
    with matplotlib.rc_context(STYLE):
        layouts: dict[int, _Layout] = {}
        for name, (title, panels) in FIGURES.items():
            if not any(key in maps or key in ("depth", "labels") for key, _, _ in panels):
                continue                         # (the cepstrum cue has no sigma and no null test)
            images = []
            for key, label, cmap in panels:
                a = subsample(maps[key]) if key in maps else np.full((2, 2), np.nan)
                images.append((a, label, cmap, _limits(key, a)))
            if len(panels) not in layouts:
                layouts[len(panels)] = _Layout(len(panels))
            layouts[len(panels)].draw(images, _suptitle(name, title, result), out / name)
            written.append(out / name)
    return written


def save_pointcloud_figure(clouds: list[tuple[np.ndarray, str]], path: str | Path, *, title: str = "",
                           elev_deg: float = 25.0, azim_deg: float = -70.0) -> Path:
    """A 3-D view of each point cloud of ``clouds`` side by side, coloured by depth; returns ``path``.

    Parameters
    ----------
    clouds : (points, label) per panel; points (N, 3) in the camera frame (OpenCV: x right, y down,
        z forward; metres), e.g. :func:`em3d_core.pointcloud.depth_to_points` of a
        :func:`subsample` d grid. Non-finite points are left out.
    path : the PNG to write (atomically).
    title : the figure's title.
    elev_deg, azim_deg : the view (matplotlib's elevation and azimuth, degrees).

    The panels share their axes and colour limits (1st and 99th percentiles of Z over all clouds), so
    two reconstructions of one scene compare point for point; the axes are in millimetres, drawn with
    the camera's x to the right, its depth z going away and its -y up, at equal scale on all three.
    """
    import matplotlib
    from matplotlib.figure import Figure

    from em3d_core.io import atomic_path

    pts = [np.asarray(p, float).reshape(-1, 3) for p, _ in clouds]
    pts = [p[np.isfinite(p).all(axis=1)] * 1e3 for p in pts]
    every = np.concatenate(pts) if pts else np.zeros((0, 3))
    if every.size:
        lo, hi = every.min(axis=0), every.max(axis=0)
        zlim = tuple(float(v) for v in np.percentile(every[:, 2], [1, 99]))
    else:
        lo, hi, zlim = np.zeros(3), np.ones(3), (0.0, 1.0)
    zlim = (zlim[0], zlim[1] if zlim[1] > zlim[0] else zlim[0] + 1e-9)
    span = np.maximum(hi - lo, 1e-6)
    with matplotlib.rc_context(STYLE):
        fig = Figure(figsize=(PANEL_W_IN * max(1, len(clouds)), FIG_H_IN + 0.6), layout="constrained")
        sc = None
        for i, (p, (_, label)) in enumerate(zip(pts, clouds)):
            ax = fig.add_subplot(1, len(clouds), i + 1, projection="3d")
            # plotted axes: camera x, camera z (depth, away from the viewer), camera -y (up)
            sc = ax.scatter(p[:, 0], p[:, 2], -p[:, 1], c=p[:, 2], cmap="viridis", vmin=zlim[0], vmax=zlim[1],
                            s=2.0, linewidths=0, depthshade=False, rasterized=True)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[2], hi[2])
            ax.set_zlim(-hi[1], -lo[1])
            ax.set_box_aspect((span[0], span[2], span[1]))
            ax.view_init(elev=elev_deg, azim=azim_deg)
            ax.set_xlabel("X (mm)")
            ax.set_ylabel("Z (mm)")
            ax.set_zlabel("-Y (mm)", labelpad=-2)
            ax.tick_params(labelsize=6, pad=-1)
            ax.set_title(f"{label}: {p.shape[0]} points")
        if sc is not None:
            fig.colorbar(sc, ax=fig.axes, shrink=0.6, label="Z (mm)")
        if title:
            fig.suptitle(title)
        with atomic_path(Path(path)) as tmp:
            fig.savefig(tmp, format="png", bbox_inches="tight", pad_inches=0.15, metadata={"Software": None})
    return Path(path)
