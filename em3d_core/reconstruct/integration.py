"""Stage 7, integration: the normals integrated into depth, levelled by the completed depth.

"paper", "paper-text": Frankot-Chellappa of the orthographic slopes per segment, then Eq. S23
(:func:`integrate_paper`; "paper" levels at the completed depth's mean over the confident cue cells, as
the authors' released script does).
"improved": weighted least squares of the perspective log-depth gradients with the completed depth as a
weak prior (``prior_weight``: it sets the level, the normals the shape; grazing normals down-weighted,
:func:`grazing_weights`), on a coarser solve grid (at most :data:`INTEGRATION_MAX_CELLS` unknowns, sparse
LU), upsampled bilinearly (:func:`integrate_improved`); with ``cue_level_pooled`` each segment's level
then from the pooled cue (:func:`relevel`). The solvers live in :mod:`em3d_core.integration`.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from em3d_core.camera import Camera, Reconstruction
from em3d_core.continuity import block_count, block_mean_over, block_share
from em3d_core.depth_cue import DepthCue
from em3d_core.integration import frankot_chellappa, log_depth_gradients, poisson_integrate, slope_gradients
from em3d_core.reconstruct.cue import prior_windows
from em3d_core.reconstruct.grid import fill_box
from em3d_core.runtime import map_parallel

__all__ = ["INTEGRATION_MAX_CELLS", "grazing_weights", "integrate_improved", "integrate_paper", "relevel"]


#: the improved integration's solve grid holds at most ~this many cells (all segments)
INTEGRATION_MAX_CELLS = 40000.0


def grazing_weights(cos_theta: np.ndarray) -> np.ndarray:
    """Integration weight of a normal: 1 up to 60 deg of zenith, falling linearly (in cos) to 0 at 85 deg."""
    lo, hi = np.cos(np.radians(85)), np.cos(np.radians(60))
    return np.clip((np.asarray(cos_theta) - lo) / (hi - lo), 0.0, 1.0) + 1e-3


def integrate_paper(normals: np.ndarray, completed: np.ndarray, labels: np.ndarray, solvable: np.ndarray,
                    camera: Camera, b: int, levels: dict[int, float] | None = None) -> np.ndarray:
    """The paper's final stage: Frankot-Chellappa per segment and Eq. S23 to absolute depth.

    Parameters
    ----------
    normals : (H, W, 3) unit normals on the working grid (camera frame, toward the camera).
    completed : (H, W) completed absolute depth (m) on the same grid.
    labels : (H, W) int segment labels (0 = none); solvable : (H, W) bool pixels to integrate.
    camera : the camera file; b : int, working-grid binning (sensor pixels per grid pixel).
    levels : per segment label, the absolute level AVA (m) to use instead of the completed depth's mean
        over the segment (method "paper": the completed depth's mean over the confident cue cells, as
        the authors' released script levels it).

    Returns
    -------
    (H, W) absolute depth (m), NaN outside the solvable segments. Each segment is integrated on its
    bounding box with slopes 0 outside it; Eq. S23 scales it with the per-pixel field of view
    ``PFOV = b * pitch / image distance`` and ``PWC = 1`` and shifts it to the completed depth's mean.
    Public so the benchmark's SfP-only baseline uses exactly this stage.
    """
    depth = np.full(labels.shape, np.nan)
    pfov = b * camera.sensor.pixel_pitch_m / camera.optics.image_distance_m   # rad per working pixel
    pwc = 1.0                                                                # integration pixel width
    for k in range(1, int(labels.max()) + 1):
        seg = (labels == k) & solvable
        if not seg.any():
            continue
        rows, cols = np.nonzero(seg)
        sl = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
        p, q = slope_gradients(np.nan_to_num(normals[sl], nan=0.0) + np.array([0, 0, -1e-9]))
        inside = seg[sl]
        z_r = frankot_chellappa(np.where(inside, p * pwc, 0.0), np.where(inside, q * pwc, 0.0))
        avr = float(np.mean(z_r[inside]))
        ava = float(levels[k]) if levels and k in levels else float(np.mean(completed[sl][inside]))
        z_a = (z_r - avr) * ava * pfov / pwc + ava                            # Eq. S23
        depth[sl] = np.where(inside, z_a, depth[sl])
    return depth


def integrate_improved(normals, completed, labels, solvable, camera: Camera, b: int,
                        cfg: Reconstruction, lam: np.ndarray) -> np.ndarray:
    """Weighted least squares of log-depth gradients with the completed depth as prior."""
    d = max(1, int(cfg.integration.integration_downsample), int(np.ceil(np.sqrt(solvable.sum() / INTEGRATION_MAX_CELLS))))
    h, w = labels.shape
    hs, ws = h // d, w // d
    if d > 1:
        # block means over the solvable pixels (one count for all maps)
        crop = (slice(0, hs * d), slice(0, ws * d))
        sol = solvable[crop]
        cnt = block_count(sol, d)
        lab_s = labels[d // 2::d, d // 2::d][:hs, :ws]
        ok_s = cnt / (d * d) > 0.99

        def mean_on_solvable(a: np.ndarray) -> np.ndarray:
            return block_mean_over(a, sol, cnt, d)

        def log_prior() -> np.ndarray:
            with np.errstate(invalid="ignore", divide="ignore"):
                return mean_on_solvable(np.log(np.where(sol, completed[crop], 1.0)))

        def purity() -> np.ndarray:
            """Block labels must be pure: 99 % of the block carries the label of its centre pixel."""
            same = labels[crop].reshape(hs, d, ws, d) == lab_s[:, None, :, None]
            return block_share(same.reshape(hs * d, ws * d), d) >= 0.99

        # the five full-grid reductions are independent: side by side
        *comps, prior_s, pure = map_parallel(lambda job: job(), [
            *[(lambda i=i: mean_on_solvable(normals[crop][..., i])) for i in range(3)], log_prior, purity])
        n_s = np.stack(comps, axis=-1)
        n_s /= np.linalg.norm(n_s, axis=-1, keepdims=True)
        ok_s &= pure & (lab_s > 0)
    else:
        lab_s, ok_s, n_s = labels, solvable & (labels > 0), normals
        prior_s = np.log(np.where(solvable, completed, np.nan))
    cam_f = camera.focal_px / (b * d)
    cu, cv = camera.principal_point_px
    off = (b * d - 1) / 2
    us = (b * d * np.arange(ws) + off - cu) / camera.focal_px
    vs = (b * d * np.arange(hs) + off - cv) / camera.focal_px
    xs, ys = np.meshgrid(us, vs)
    nn = np.nan_to_num(n_s, nan=0.0) + np.array([0, 0, -1e-9])
    p, q = log_depth_gradients(nn, xs, ys, cam_f)
    # grazing normals (the limb of a curved object, DoLP beyond the model) carry huge, unreliable
    # slopes: full weight up to 60 deg of zenith, falling to 0 at 85 deg
    ray = np.stack([xs, ys, np.ones_like(xs)], axis=-1)
    wts = grazing_weights(-np.sum(nn * ray, axis=-1) / np.linalg.norm(ray, axis=-1))
    lam_s = lam[d // 2::d, d // 2::d][:hs, :ws] if d > 1 else lam
    logz = poisson_integrate(p, q, ok_s, labels=lab_s, weights=wts, prior=prior_s,
                             prior_weight=lam_s, rtol=1e-6, maxiter=300)
    if d > 1:
        # bilinear back to the working grid (fill the unsolved cells from the nearest solved one first)
        good = np.isfinite(logz)
        if not good.any():
            return np.full(labels.shape, np.nan)
        out = np.full(labels.shape, np.nan)
        rv = (np.arange(h) - (d - 1) / 2) / d
        ru = (np.arange(w) - (d - 1) / 2) / d

        def fill(k: int) -> None:
            gk = good & (lab_s == k)
            if not gk.any():
                return
            _, (iy, ix) = ndimage.distance_transform_edt(~gk, return_indices=True)
            fill_box(out, (labels == k) & solvable, logz[iy, ix], rv, ru)

        map_parallel(fill, list(range(1, int(labels.max()) + 1)))      # each writes its own pixels
        return np.exp(out)
    return np.exp(logz)


def relevel(depth: np.ndarray, labels: np.ndarray, cue: DepthCue, b: int, cfg: Reconstruction) -> np.ndarray:
    """Each segment's absolute level from a (pooled) cue: its depth scaled so that the median log ratio
    of the cue windows lying on it (:func:`prior_windows`) to the surface at their centres is zero.

    The shape (relative depth) stays that of the integration; only Eq. S23's absolute level moves.
    Segments with fewer than three such windows keep their level.
    """
    out = depth.copy()
    h, w = labels.shape
    off = (b - 1) / 2
    for k in range(1, int(labels.max()) + 1):
        seg = (labels == k) & np.isfinite(depth)
        if not seg.any():
            continue
        gi, gj, zc = prior_windows(seg, cue, b, cfg)
        iv = np.clip(np.rint((cue.centres_v[gi] - off) / b).astype(int), 0, h - 1)
        iu = np.clip(np.rint((cue.centres_u[gj] - off) / b).astype(int), 0, w - 1)
        on = seg[iv, iu]
        if on.sum() < 3:
            continue
        shift = float(np.median(np.log(zc[on]) - np.log(depth[iv[on], iu[on]])))
        out[seg] = depth[seg] * np.exp(shift)
    return out

