"""The methods the benchmark compares, side by side on every scene.

- ``dh_raw``: DH-PSF only, the raw cepstrum depth (voids where the confidence is below threshold),
  each pixel taking its nearest sub-image's value (the fourth column of the paper's Fig. 3).
- ``dh_completed``: DH-PSF only, the completed depth (voids filled inside continuous segments,
  smoothed; Fig. S12f), with the normals of that depth.
- ``sfp_only``: shape from polarization alone: the raw zenith from the DoLP with n = 1.5 and the blind
  azimuth choice (Fig. S12c), integrated by Frankot-Chellappa and scaled with the mean absolute
  depth (Eq. S23), per segment.
- ``em3d_paper``: the multi-stage fusion as the paper describes it.
- ``em3d_improved``: the fusion with our improvements.
- ``flat_cue_level``: a fronto-parallel plane over the whole frame at the median depth of the cue's
  confident windows: what the cue's level alone gives, with no shape.
- ``flat_true_level``: an oracle, the fronto-parallel plane at the true mean depth of the scored pixels
  (added by the runner, which has the truth: :func:`flat_true_level`). Its relief error is the truth's
  own relief: a method that does not beat it on ``shape.relief_error_mm`` has recovered no shape.

Everything comes from the reconstruction's own stages (:mod:`em3d_core.reconstruct`: the intermediate
maps of the paper-method result, its integrator): no stage is reimplemented here.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from em3d_core.camera import Camera
from em3d_core.metrics import Recon, Truth

METHODS = ("flat_true_level", "flat_cue_level", "dh_raw", "dh_completed", "sfp_only", "em3d_paper",
           "em3d_paper_text", "em3d_improved")
#: the trivial baselines: a flat plane carries no shape
FLAT_METHODS = ("flat_true_level", "flat_cue_level")
#: the oracle whose relief error a method must beat to have recovered shape (``shape.beats_flat``)
SHAPE_REFERENCE = "flat_true_level"


@dataclass(frozen=True)
class MethodOutput:
    """One method's reconstruction, its run time (s) and what else it reported (DCD, coverage...)."""

    recon: Recon
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)


def _recon_of(res) -> Recon:
    return Recon(z=res.depth, normals=res.normals, segments=[s.to_dict() for s in res.segments],
                 labels=np.asarray(res.labels))


def _info(res, seconds: float) -> dict[str, Any]:
    return {"dcd": int(res.dcd), "continuous": bool(res.continuous), "coverage": float(res.coverage),
            "timings_s": dict(res.timings_s), "segments": [s.to_dict() for s in res.segments],
            "grid": list(res.depth.shape), "binning": int(res.binning), "seconds": seconds}


def nearest_cell_map(cells: np.ndarray, centres_v: np.ndarray, centres_u: np.ndarray,
                     shape: tuple[int, int]) -> np.ndarray:
    """Each pixel of a (H, W) frame takes the value of the sub-image whose centre is nearest.

    Parameters
    ----------
    cells : (gv, gu) values on the sub-image grid; centres_v, centres_u : (gv,), (gu,) their centres
        in frame pixel coordinates (increasing).
    """
    if cells.size == 0:
        return np.full(shape, np.nan)

    def nearest(centres: np.ndarray, n: int) -> np.ndarray:
        pix = np.arange(n, dtype=float)
        j = np.clip(np.searchsorted(centres, pix), 1, max(1, centres.size - 1))
        if centres.size == 1:
            return np.zeros(n, dtype=int)
        left = centres[j - 1]
        right = centres[j]
        return np.where(np.abs(pix - left) <= np.abs(right - pix), j - 1, j)

    iv = nearest(np.asarray(centres_v, float), shape[0])
    iu = nearest(np.asarray(centres_u, float), shape[1])
    return np.asarray(cells, float)[np.ix_(iv, iu)]


def flat_recon(level_m: float, shape: tuple[int, int]) -> Recon:
    """A fronto-parallel plane at depth ``level_m`` (metres) over a (H, W) grid: normals (0, 0, -1), the
    camera frame's direction toward the camera; all NaN for a NaN level (no depth to give)."""
    z = np.full(shape, float(level_m))
    normals = np.broadcast_to(np.array([0.0, 0.0, -1.0]), shape + (3,)).copy()
    if not np.isfinite(level_m):
        normals[:] = np.nan
    return Recon(z=z, normals=normals)


def flat_true_level(truth: Truth, shape: tuple[int, int]) -> MethodOutput:
    """The oracle flat baseline: the plane at the mean true depth of the scored pixels (metres)."""
    scored = truth.mask & np.isfinite(truth.z)
    level = float(np.mean(truth.z[scored])) if scored.any() else float("nan")
    return MethodOutput(flat_recon(level, shape), 0.0, {"level_m": level})


def beats_flat(metrics: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Per method: 1.0 where its relief error (``shape.relief_error_mm``) is below the oracle flat
    plane's (:data:`SHAPE_REFERENCE`), i.e. it recovered shape; 0.0 otherwise (no depth counts as no
    shape); empty without the reference."""
    ref = metrics.get(SHAPE_REFERENCE)
    if ref is None:
        return {}
    ref_err = float(ref["shape"]["relief_error_mm"])
    out = {}
    for m, mt in metrics.items():
        err = float(mt["shape"]["relief_error_mm"])
        out[m] = float(np.isfinite(err) and np.isfinite(ref_err) and err < ref_err)
    return out


def run_methods(raw: np.ndarray, camera: Camera, *, methods: tuple[str, ...] | None = None
                ) -> dict[str, MethodOutput]:
    """Reconstruct ``raw`` with every method of :data:`METHODS` (or those named).

    The DH-only and SfP-only baselines are read off the "paper-text" result (the paper's text alone:
    same depth cue, same segmentation and completion, the same integrator), so they differ from that
    EM3D only by the stages they leave out. "em3d_paper" is the paper's method as its authors'
    released script runs it (method "paper"), "em3d_paper_text" the text alone.
    """
    from em3d_core.disambiguation import depth_normals
    from em3d_core.reconstruct import integrate_paper, reconstruct
    from em3d_core.sfp import normals_from_angles

    wanted = tuple(m for m in (methods or METHODS) if m != SHAPE_REFERENCE)   # (the runner has the truth)
    out: dict[str, MethodOutput] = {}
    t0 = time.perf_counter()
    paper = reconstruct(raw, camera, method="paper-text")
    t_paper = time.perf_counter() - t0
    tim = paper.timings_s
    if paper.binning != 1:
        raise ValueError(f"the paper-text method's grid has binning {paper.binning}; the baselines expect 1")
    shape = paper.depth.shape
    x, y = camera.pixel_rays()
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)

    cue = paper.cue
    if "flat_cue_level" in wanted:
        level = float(np.median(cue.depth_m[cue.valid])) if cue.valid.any() else float("nan")
        out["flat_cue_level"] = MethodOutput(flat_recon(level, shape), tim.get("depth_cue", float("nan")),
                                             {"level_m": level, "coverage": float(paper.coverage)})
    if "dh_raw" in wanted:
        z = nearest_cell_map(cue.depth_m, cue.centres_v, cue.centres_u, shape)
        out["dh_raw"] = MethodOutput(Recon(z=z), tim.get("depth_cue", float("nan")),
                                     {"coverage": float(paper.coverage)})
    completed = paper.maps["completed_depth"]
    if "dh_completed" in wanted:
        out["dh_completed"] = MethodOutput(
            Recon(z=completed, normals=depth_normals(completed, x, y), labels=np.asarray(paper.labels)),
            sum(tim.get(k, 0.0) for k in ("depth_cue", "continuity", "completion")),
            {"dcd": int(paper.dcd), "coverage": float(paper.coverage)})
    if "sfp_only" in wanted:
        t1 = time.perf_counter()
        theta, phi = paper.maps["theta_raw"], paper.maps["phi_raw"]
        have = np.isfinite(theta) & np.isfinite(phi)
        n_raw = normals_from_angles(np.nan_to_num(theta), np.nan_to_num(phi), view_dirs=rays)
        n_raw = np.where(have[..., None], n_raw, np.nan)
        solvable = have & np.isfinite(completed)
        z = integrate_paper(n_raw, completed, paper.labels, solvable, camera, 1)
        out["sfp_only"] = MethodOutput(Recon(z=z, normals=n_raw), tim.get("polarimetry", 0.0)
                                       + time.perf_counter() - t1, {})
    if "em3d_paper_text" in wanted:
        out["em3d_paper_text"] = MethodOutput(_recon_of(paper), t_paper, _info(paper, t_paper))
    if "em3d_paper" in wanted:
        t1 = time.perf_counter()
        script = reconstruct(raw, camera, method="paper")
        t_script = time.perf_counter() - t1
        out["em3d_paper"] = MethodOutput(_recon_of(script), t_script, _info(script, t_script))
    if "em3d_improved" in wanted:
        from em3d_core.errors import InputError

        t2 = time.perf_counter()
        try:
            imp = reconstruct(raw, camera, method="improved")
        except InputError as exc:
            # a frame the improved method refuses (its likelihood cue finds no DH signal, or only at
            # the ends of the stack): no depth at all, scored as such, beside the other methods
            out["em3d_improved"] = MethodOutput(Recon(z=np.full(shape, np.nan)), time.perf_counter() - t2,
                                                {"refused": exc.detail})
        else:
            t_imp = time.perf_counter() - t2
            out["em3d_improved"] = MethodOutput(_recon_of(imp), t_imp, _info(imp, t_imp))
    return {m: out[m] for m in METHODS if m in out}
