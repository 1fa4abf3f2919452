"""``em3d polarimetry``: demosaic a raw frame and write Stokes S0/S1/S2, DoLP and AoLP as EXR + figures."""
from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from em3d_core.camera import camera_to_dict, load_camera
from em3d_core.demosaic import METHODS
from em3d_core.io import output_set, read_raw, write_exr, write_json
from em3d_core.polarimetry import Polarimetry, check_raw, dark_level, polarimetry as run_polarimetry

EXR_NAME = "polarimetry.exr"
JSON_NAME = "polarimetry.json"
FIGURES = ("dolp.png", "aolp.png")
#: EXR header attribute holding the JSON of the settings
SETTINGS_ATTRIBUTE = "em3d_polarimetry"


@click.command("polarimetry")
@click.argument("raw", type=click.Path(path_type=Path))
@click.option("--camera", "camera_path", required=True, type=click.Path(path_type=Path),
              help="Camera file (camera.toml) of the frame: mosaic layout, bit depth, dark offset, "
                   "polarizer transmission and extinction ratio, sensor window.")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path),
              help="Output folder (created if missing).")
@click.option("--method", type=click.Choice(METHODS), default="bilinear", show_default=True,
              help="Demosaicking: 'bilinear' (the paper's), 'newton' (Newton polynomial, Li et al. 2019) "
                   "or 'newton_ratio' (the same under the polarization ratio model; most accurate, slower).")
@click.option("--force", is_flag=True, help="Replace the existing outputs in --out (the whole set; other files stay).")
def polarimetry(raw: Path, camera_path: Path, out_dir: Path, method: str, force: bool) -> None:
    """Demosaic the RAW mosaic frame and write its polarization maps.

    RAW is a single-channel frame of ADC counts (16-bit PNG/TIFF holding sensor.bit_depth bits,
    an 8-bit frame from a real camera, or a .npy array) of the camera window's size.

    Writes OUT/polarimetry.exr with float32 channels at full frame resolution: S0, S1, S2 (ADC
    counts above the dark offset, corrected for the polarizers' transmission and extinction ratio;
    S1 = I0 - I90, S2 = I45 - I135), dolp (0..1) and aolp (radians in [0, pi), from image right
    toward image down); OUT/polarimetry.json with the settings and summary statistics (also in the
    EXR header attribute 'em3d_polarimetry'); and the figures dolp.png and aolp.png (degrees).
    """
    cam = load_camera(camera_path)
    frame = read_raw(raw)
    check_raw(frame, cam, path=str(raw))          # before anything is created on disk
    with output_set(out_dir, [EXR_NAME, JSON_NAME, *FIGURES], force=force, kind="polarimetry") as out:
        pol = run_polarimetry(frame, cam, method=method, dtype=np.float32, path=str(raw))   # the EXR is float32

        settings = {
            "raw": str(raw),
            "raw_dtype": str(frame.dtype),
            "camera": str(camera_path),
            "method": method,
            "frame_shape": list(frame.shape),
            "dark_level_counts": dark_level(frame, cam),
            "sensor": camera_to_dict(cam)["sensor"],
            "units": {"S0": "ADC counts above dark, polarizer-corrected", "S1": "same as S0", "S2": "same as S0",
                      "dolp": "1", "aolp": "rad in [0, pi), from +u toward +v"},
        }
        write_exr(out / EXR_NAME,
                  {"S0": pol.s0, "S1": pol.s1, "S2": pol.s2, "dolp": pol.dolp, "aolp": pol.aolp},
                  attributes={SETTINGS_ATTRIBUTE: json.dumps(settings, sort_keys=True)})
        write_json(out / JSON_NAME, {**settings, "summary": _summary(pol)})
        _figures(pol, out, title=Path(raw).name)
    click.echo(f"wrote {out / EXR_NAME} ({frame.shape[1]}x{frame.shape[0]}, method {method}), "
               f"{out / JSON_NAME}, {', '.join(str(out / f) for f in FIGURES)}")


def _summary(pol: Polarimetry) -> dict[str, float]:
    return {"s0_mean": float(pol.s0.mean()), "dolp_mean": float(pol.dolp.mean()),
            "dolp_p99": float(np.percentile(pol.dolp, 99))}


def _figures(pol: Polarimetry, out: Path, *, title: str) -> None:
    """DoLP (0..1) and AoLP (degrees, cyclic colormap) figures, with colorbars, in the stage figures' style."""
    import matplotlib
    from matplotlib.figure import Figure

    from em3d_core.io import atomic_path
    from em3d_core.recon_figures import STYLE

    h, w = pol.dolp.shape
    size = (7.0, 7.0 * h / w + 0.6)
    with matplotlib.rc_context(STYLE):
        for name, data, kwargs, label in (
            ("dolp.png", pol.dolp, {"cmap": "viridis", "vmin": 0.0, "vmax": 1.0}, "DoLP"),
            ("aolp.png", np.degrees(pol.aolp), {"cmap": "twilight", "vmin": 0.0, "vmax": 180.0}, "AoLP (deg)"),
        ):
            fig = Figure(figsize=size, layout="constrained")
            ax = fig.subplots()
            im = ax.imshow(data, interpolation="antialiased", **kwargs)
            ax.set_title(f"{title}: {label} ({pol.method})")
            ax.set_xlabel("u (px)")
            ax.set_ylabel("v (px)")
            cb = fig.colorbar(im, ax=ax, shrink=0.85)
            cb.set_label(label)
            if name == "aolp.png":
                cb.set_ticks([0, 45, 90, 135, 180])
            with atomic_path(out / name) as tmp:
                fig.savefig(tmp, dpi=100, metadata={"Software": None})
