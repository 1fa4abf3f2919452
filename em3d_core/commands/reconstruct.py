"""``em3d reconstruct``: the multi-stage fusion of one raw frame (depth, normals, n_s, material).

Only click is imported with this module (``em3d reconstruct --help`` stays instant); the numerics are
imported when the command runs.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

if TYPE_CHECKING:
    import numpy as np


def _read_mask(path: Path) -> "np.ndarray":
    import numpy as np

    from em3d_core.errors import InputError
    from em3d_core.io import read_image, unreadable_image

    if not path.is_file():
        raise InputError("no such file", path=path, field="--mask")
    try:
        m = np.asarray(read_image(path))
    except Exception as exc:   # imageio raises many types; the user needs one line
        raise InputError(unreadable_image(exc), path=path, field="--mask") from None
    if m.ndim == 3:
        m = m[..., 0]
    if m.ndim != 2:
        raise InputError(f"expected a 2-D mask image, got shape {m.shape}", path=path, field="--mask")
    return m


#: the command's record of its inputs (absolute paths: they differ from one folder to the next, so
#: they stay out of result.json, which is the same bytes for the same frame and settings)
PROVENANCE = "provenance.json"


def _where(path: Path) -> dict[str, str]:
    return {"given": str(path), "absolute": str(Path(path).resolve())}


@click.command("reconstruct")
@click.argument("raw", type=click.Path(path_type=Path))
@click.option("--camera", "camera_path", required=True, type=click.Path(path_type=Path),
              help="Camera file (camera.toml) of the frame, with its [calibration] table.")
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--mask", "mask_path", type=click.Path(path_type=Path), default=None,
              help="Optional segmentation (PNG, frame size): non-zero = object; distinct values or "
                   "separate components = separate objects.")
@click.option("--method", type=click.Choice(["paper", "paper-text", "improved"]), default=None,
              help="'paper' (the paper's method as its authors' released script runs it), 'paper-text' "
                   "(Supplementary Section 5 alone) or 'improved'; default: the camera file's "
                   "reconstruction.method.")
@click.option("--force", is_flag=True, help="Replace the existing outputs in --out: the whole set, figures/ and a "
                                            "metrics.json of the old set included; other files stay.")
@click.option("--no-figures", is_flag=True, help="Skip the stage figures.")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="Progress bar (drawn only when stderr is a terminal).")
def reconstruct(raw: Path, camera_path: Path, out_dir: Path, mask_path: Path | None, method: str | None,
                force: bool, no_figures: bool, progress: bool) -> None:
    """Reconstruct absolute depth, normals and surface indices from the RAW mosaic frame.

    Writes OUT/depth.exr (Z in metres, NaN where none; confidence; segment labels), OUT/normals.exr
    (N.X, N.Y, N.Z, camera frame, toward the camera), OUT/result.json (per segment n_s, material,
    pixels; DCD; raw-depth coverage; settings), OUT/pointcloud.ply (camera frame, metres), the depth
    cue's windows OUT/cue.npz, the stage figures OUT/figures/*.png (like the paper's Fig. S12),
    OUT/timings.json (seconds per stage) and OUT/provenance.json (the input paths). The maps are on the
    working grid: full resolution for 'paper-text', 2x2 superpixels for 'paper' and 'improved'.
    """
    import numpy as np

    from em3d_core.camera import load_camera
    from em3d_core.errors import InputError
    from em3d_core.io import output_set, read_raw, write_json
    from em3d_core.runtime import retain_freed_memory

    cam = load_camera(camera_path)
    frame = read_raw(raw)
    # the numerics' modules (~0.6 s of imports) once the inputs are read: a wrong path fails at once
    from em3d_core.reconstruct import OUTPUT_FILES, check_frame, reconstruct as run_reconstruct, save_result

    check_frame(frame, cam, path=str(raw))              # before anything is created on disk
    retain_freed_memory()                                 # full-grid temporaries reuse mapped pages
    mask = _read_mask(mask_path) if mask_path is not None else None
    # the whole set or a marked one: a frame the reconstruction refuses (no DH signal) leaves the
    # folder as it was; --force replaces the whole set (old figures and the old set's metrics.json too)
    with output_set(out_dir, [*OUTPUT_FILES, PROVENANCE], force=force, kind="reconstruct",
                    stale=("metrics.json",)) as out:
        result = run_reconstruct(frame, cam, mask=mask, method=method, progress=progress)
        if not np.isfinite(result.depth).any():     # nothing to write: say why instead of an all-NaN map
            raise InputError(f"no depth: no window of the frame holds a depth cue (raw-depth coverage "
                             f"{result.coverage:.2f}); the cue reads the double-helix blur "
                             "of fine texture (check exposure, focus and the camera file)", path=raw)
        summary = save_result(result, out, force=True, figures=not no_figures)
        write_json(out / PROVENANCE, {"inputs": {"raw": _where(raw), "camera": _where(camera_path),
                                                 "mask": _where(mask_path) if mask_path else None}})
    for s in summary["segments"]:
        sigma = s.get("n_s_sigma")
        sig = f"{sigma:.3f}" if isinstance(sigma, (int, float)) and np.isfinite(sigma) else None
        if s.get("n_s_resolved", True):
            index = f"n_s = {s['n_s']:.3f}" + (f" +- {sig}" if sig else "")
        else:
            index = "n_s undetermined" + (f" (sigma {sig})" if sig else "") + f", assumed {s['n_s']:.3f}"
        click.echo(f"segment {s['label']}: {index} ({s['material']}), {s['pixels']} px, "
                   f"mean depth {s['mean_depth_m']:.4f} m")
    click.echo(f"DCD {summary['dcd']}, raw-depth coverage {summary['raw_depth_coverage']:.2f}, "
               f"total {summary['timings_s']['total']:.2f} s -> {out_dir}")
