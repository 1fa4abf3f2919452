"""Writing a reconstruction: depth and normals EXR, ``result.json``, the point cloud and the stage figures."""
from __future__ import annotations

from typing import Any

import numpy as np

from em3d_core.reconstruct.grid import grid_rays
from em3d_core.reconstruct.result import ReconstructionResult
from em3d_core.runtime import map_parallel

__all__ = ["OUTPUT_FILES", "save_result", "cue_arrays"]


OUTPUT_FILES = ("depth.exr", "normals.exr", "result.json", "timings.json", "pointcloud.ply", "cue.npz", "figures")


def cue_arrays(cue) -> dict[str, np.ndarray]:
    """The depth cue's per-window arrays of ``cue.npz``, one entry per window (row-major over the
    window grid): ``u_px``, ``v_px`` (window centre, frame pixels), ``depth_m``, ``sigma_m``, ``llr``
    (the null test's log-likelihood ratio), ``texture_snr`` and ``valid``; NaN marks "no depth", and
    ``sigma_m`` / ``llr`` are NaN for the cepstrum, which reports neither."""
    vv, uu = np.meshgrid(cue.centres_v, cue.centres_u, indexing="ij")
    nan = np.full(cue.depth_m.shape, np.nan)
    return {"u_px": uu.ravel(), "v_px": vv.ravel(), "depth_m": cue.depth_m.ravel(),
            "sigma_m": (cue.sigma_m if cue.sigma_m is not None else nan).ravel(),
            "llr": (cue.llr if cue.llr is not None else nan).ravel(),
            "texture_snr": np.asarray(cue.texture_snr, dtype=float).ravel(), "valid": cue.valid.ravel()}


def save_result(result: ReconstructionResult, out_dir, *, force: bool = False, figures: bool = True,
                extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``depth.exr`` (Z, confidence, segment), ``normals.exr``, ``result.json``,
    ``pointcloud.ply``, the depth cue's windows (``cue.npz``, :func:`cue_arrays`), the stage figures
    (``figures/``) and the seconds per stage (``timings.json``: wall-clock times, which differ from run to
    run; every other file is the same bytes for the same frame and settings) into ``out_dir``.

    The EXR files are uncompressed (lossless, like any EXR compression; ~4x faster to write than
    ZIP). They, the point cloud and the figures are written side by side (:func:`em3d_core.runtime.map_parallel`).
    Refuses to overwrite existing outputs unless ``force``. Returns the ``result.json`` content with
    ``timings_s``.
    """
    import json

    from em3d_core.io import prepare_out_dir, write_exr, write_json
    from em3d_core.pointcloud import depth_to_points, write_ply

    if result.camera is None:
        raise ValueError("result.camera is needed to place the points (set by reconstruct)")
    out = prepare_out_dir(out_dir, list(OUTPUT_FILES), force=force)
    summary = result.summary()
    if extra:
        summary.update(extra)
    attrs = {"em3d_settings": json.dumps(summary["settings"], sort_keys=True), "em3d_method": result.method,
             "em3d_binning": str(result.binning)}
    n = result.normals

    def write_maps() -> None:
        write_exr(out / "depth.exr", {"Z": result.depth, "confidence": result.confidence,
                                      "segment": result.labels.astype(np.float32)},
                  attributes=attrs, compression="none")
        write_exr(out / "normals.exr", {"N.X": n[..., 0], "N.Y": n[..., 1], "N.Z": n[..., 2]},
                  attributes=attrs, compression="none")

    def write_cue() -> None:
        from em3d_core.io import atomic_path

        if result.cue is None:
            return
        with atomic_path(out / "cue.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, estimator=np.str_(result.cue.estimator), window_px=np.int64(result.cue.window_px),
                         **cue_arrays(result.cue))

    def write_points() -> None:
        x, y, _ = grid_rays(result.camera, result.depth.shape, result.binning)
        pts, ok = depth_to_points(result.depth, x, y)
        write_ply(out / "pointcloud.ply", pts, normals=np.nan_to_num(n[ok], nan=0.0),
                  comment=f"em3d reconstruct, method {result.method}, camera frame (OpenCV), metres")

    def draw_figures() -> list[str]:
        from em3d_core.recon_figures import save_stage_figures
        return [str(p.relative_to(out)) for p in save_stage_figures(result, out / "figures")]

    # the figures (the longest job) first, beside the two files
    done = map_parallel(lambda job: job(), ([draw_figures] if figures else []) + [write_maps, write_points, write_cue])
    if figures:
        summary["figures"] = done[0]
    timings = summary.pop("timings_s")
    write_json(out / "timings.json", {"timings_s": timings})
    write_json(out / "result.json", summary)
    return {**summary, "timings_s": timings}
