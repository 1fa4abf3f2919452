"""Scores of one reconstruction against its ground truth (``em3d score``, the benchmark).

Pure metric functions on arrays, plus a thin reader of a reconstruction directory (``depth.exr``,
``normals.exr``, ``result.json``) and a simulation directory (``truth.exr``, ``meta.json``).

Conventions (docs/design.md): depth ``Z`` in metres (NaN where the reconstruction has none), normals unit
vectors in the OpenCV camera frame pointing toward the camera, arrays ``[row, col]``. The truth's
``material`` channel holds the object id (-1 for the background) and ``mask`` the scored pixels.
Where the reconstruction's grid differs from the truth's, the truth is resampled onto it by area
averaging (:func:`resample_area`); a reconstructed pixel is scored only where its whole footprint is
scored truth of one object.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core import boundaries as bnd
from em3d_core.errors import InputError
from em3d_core.io import read_exr, read_json

#: normal-error thresholds (degrees) of the "share of pixels within" metrics (Barron & Malik's set)
ANGLE_THRESHOLDS_DEG = (11.25, 22.5, 30.0)
#: pixels whose true zenith is below this carry no usable azimuth; the disambiguation score skips them
MIN_AZIMUTH_ZENITH_DEG = 5.0
#: |n_s - true index| above which a claimed index is a wrong material cue (the material table's
#: default tolerance, Reconstruction.material_tolerance)
WRONG_INDEX = 0.03
#: true zeniths (degrees) over which the index that the simulated DoLP holds is fitted
#: (:func:`dolp_index`): below, Eq. 2 barely depends on the index; above, the renderer's pixel
#: footprints straddle the object's silhouette
DOLP_INDEX_ZENITH_DEG = (20.0, 75.0)
#: an object whose simulated DoLP (median over its pixels) is below this has no polarization to read an
#: azimuth from: the shape metrics' azimuth accuracy leaves it out (the sensor's DoLP noise is ~0.01)
MIN_AZIMUTH_DOLP = 0.01
#: percentiles of an object's true depth whose difference is its depth range (the scale of
#: ``relief_error_rel``; robust to the few silhouette pixels)
RELIEF_RANGE_PERCENTILES = (1.0, 99.0)
#: the material name the simulator records for an inline (unnamed) material: no verdict for it
INLINE_MATERIAL = "inline"
_PURE = 1.0 - 1e-6


# ----------------------------------------------------------------------------------------- containers
@dataclass(frozen=True)
class Truth:
    """Ground truth at one grid.

    Attributes
    ----------
    z : (H, W) float, metres, depth of the first visible surface (NaN or inf where nothing is hit).
    normals : (H, W, 3) float, unit normals toward the camera (camera frame).
    object_id : (H, W) int, object index into ``objects`` (-1 background / mixed).
    mask : (H, W) bool, pixels that count in the metrics.
    objects : list of dicts from ``meta.json`` (``id``, ``name``, ``material``, ``ior``, ``score``).
    """

    z: np.ndarray
    normals: np.ndarray
    object_id: np.ndarray
    mask: np.ndarray
    objects: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class Recon:
    """A reconstruction to score.

    Attributes
    ----------
    z : (H, W) float, metres, NaN where there is no depth.
    normals : (H, W, 3) float or None; NaN where none.
    segments : per-segment dicts (``n_s``, ``material`` guess, ``pixels``, optional ``label`` and
        ``azimuth_resolved``: the method claims its azimuth ambiguity resolved there).
    labels : (H, W) int or None, segment label per pixel (0 none, as ``depth.exr`` stores it; -1 is
        taken as none too) matching ``segments[i]["label"]``.
    """

    z: np.ndarray
    normals: np.ndarray | None = None
    segments: list[dict[str, Any]] = field(default_factory=list)
    labels: np.ndarray | None = None


# ------------------------------------------------------------------------------------- resampling
def _overlap_matrix(n_in: int, n_out: int):
    """Sparse (n_out, n_in) matrix whose row i holds the share of output bin i covered by each input bin."""
    from scipy import sparse

    edges_in = np.arange(n_in + 1) / n_in
    edges_out = np.arange(n_out + 1) / n_out
    # input bins j overlapping output bin i: j from floor(i n_in / n_out) to ceil((i+1) n_in / n_out) - 1
    first = np.floor(edges_out[:-1] * n_in).astype(int)
    last = np.minimum(np.ceil(edges_out[1:] * n_in).astype(int), n_in) - 1
    counts = last - first + 1
    i = np.repeat(np.arange(n_out), counts)
    j = np.concatenate([np.arange(a, b + 1) for a, b in zip(first, last)]) if n_out else np.zeros(0, int)
    lo = np.maximum(edges_out[i], edges_in[j])
    hi = np.minimum(edges_out[i + 1], edges_in[j + 1])
    return sparse.csr_matrix((np.clip(hi - lo, 0.0, None) * n_out, (i, j)), shape=(n_out, n_in))


def _apply_separable(rows, cols, a: np.ndarray) -> np.ndarray:
    """``rows @ a @ cols.T`` over the first two axes of ``a`` (H, W, C) -> (h, w, C)."""
    h_in, w_in, c = a.shape
    t = rows @ a.reshape(h_in, w_in * c)                                   # (h, W*C)
    t = t.reshape(-1, w_in, c).transpose(1, 0, 2).reshape(w_in, -1)       # (W, h*C)
    t = cols @ t                                                          # (w, h*C)
    return np.asarray(t).reshape(cols.shape[0], -1, c).transpose(1, 0, 2)


def resample_area(arr: np.ndarray, shape: tuple[int, int], *, weights: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Area-average ``arr`` onto a grid of ``shape`` covering the same field of view.

    Parameters
    ----------
    arr : (H, W) or (H, W, C) ndarray
        Values on the input grid. Non-finite values count as missing.
    shape : (h, w)
        Output grid; any size (integer and fractional ratios alike), each output pixel averages the
        input pixels it overlaps, weighted by the overlapping area.
    weights : (H, W) ndarray, optional
        Extra per-pixel weights (e.g. a mask); default 1.

    Returns
    -------
    out : (h, w) or (h, w, C) ndarray, the weighted area average (NaN where no weight).
    coverage : (h, w) ndarray in [0, 1], the share of each output pixel's area with weight (for a
        0/1 ``weights``, the covered fraction).
    """
    arr = np.asarray(arr, dtype=float)
    h_in, w_in = arr.shape[:2]
    w = np.ones((h_in, w_in)) if weights is None else np.asarray(weights, dtype=float)
    a = arr.reshape(h_in, w_in, -1)
    valid = np.all(np.isfinite(a), axis=-1)
    w = np.where(valid, w, 0.0)
    rows = _overlap_matrix(h_in, shape[0])
    cols = _overlap_matrix(w_in, shape[1])
    area = np.asarray(rows.sum(1)).reshape(-1, 1) * np.asarray(cols.sum(1)).reshape(1, -1)
    den = _apply_separable(rows, cols, w[..., None])[..., 0]
    num = _apply_separable(rows, cols, np.where(valid[..., None], a, 0.0) * w[..., None])
    with np.errstate(invalid="ignore", divide="ignore"):
        out = num / den[..., None]
    out[den <= 0] = np.nan
    out = out.reshape(shape + arr.shape[2:])
    return out, den / area


def resample_truth(truth: Truth, shape: tuple[int, int]) -> Truth:
    """The truth on a grid of ``shape`` (same field of view), by area averaging.

    Depth and normals average over the scored pixels of the footprint; a pixel keeps an object id and
    stays scored only where its whole footprint belongs to that one object and is scored.
    """
    if tuple(shape) == truth.z.shape:
        return truth
    mask = truth.mask.astype(float)
    z, cov = resample_area(truth.z, shape, weights=mask)
    n, _ = resample_area(truth.normals, shape, weights=mask)
    n = _unit(n)
    ids = np.full(shape, -1, dtype=int)
    pure = np.zeros(shape, dtype=bool)
    for k in np.unique(truth.object_id[truth.object_id >= 0]):
        frac, _ = resample_area((truth.object_id == k).astype(float), shape)
        here = frac >= _PURE
        ids[here] = int(k)
        pure |= here
    return Truth(z=z, normals=n, object_id=ids, mask=(cov >= _PURE) & pure, objects=truth.objects)


# ---------------------------------------------------------------------------------- pure metrics
def depth_metrics(z: np.ndarray, z_true: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Depth errors over the scored pixels.

    Parameters
    ----------
    z, z_true : (H, W) float, metres; ``z`` NaN where the reconstruction has no depth.
    mask : (H, W) bool, scored pixels.

    Returns
    -------
    dict with ``normalized_error`` (the paper's Delta z / z: mean |z - z_true| / mean z_true over the
    scored pixels with a depth), ``abs_rel`` (mean |z - z_true| / z_true), ``rmse_mm``, ``mae_mm``,
    ``bias_mm`` (mean z - z_true), ``completeness`` (share of scored pixels with a finite depth),
    ``n_scored`` and ``n_valid``. Errors are NaN when no pixel has a depth.
    """
    scored = np.asarray(mask, bool) & np.isfinite(z_true)
    ok = scored & np.isfinite(z)
    n_scored, n_valid = int(scored.sum()), int(ok.sum())
    out = {"n_scored": n_scored, "n_valid": n_valid,
           "completeness": n_valid / n_scored if n_scored else float("nan")}
    if n_valid == 0:
        out.update(normalized_error=float("nan"), abs_rel=float("nan"), rmse_mm=float("nan"),
                   mae_mm=float("nan"), bias_mm=float("nan"))
        return out
    d = z[ok] - z_true[ok]
    out.update(normalized_error=float(np.mean(np.abs(d)) / np.mean(z_true[ok])),
               abs_rel=float(np.mean(np.abs(d) / z_true[ok])),
               rmse_mm=float(np.sqrt(np.mean(d ** 2)) * 1e3),
               mae_mm=float(np.mean(np.abs(d)) * 1e3),
               bias_mm=float(np.mean(d) * 1e3))
    return out


#: half-height of the paper's section band, in rows of a 2 x 2 superpixel grid: the authors' script
#: averages rows r - 50 .. r + 50 of its final depth (``mean(ABDM(r-50:r+50,:))``, 101 rows)
PAPER_SECTION_HALF_ROWS = 50


@dataclass(frozen=True)
class PaperSection:
    """The paper's section metric (:func:`paper_section_error`).

    Attributes
    ----------
    error : mean |z_true_section - z_section| / mean z_true_section over the section's columns (the
        authors' ``meanerror``); NaN where no column has a pixel to average.
    z_section, z_true_section : (n,) float, metres: the reconstruction's and the truth's depth averaged
        down each column of the band over the pixels valid in both.
    cols : (n,) int, the grid columns of the section (those with at least one such pixel).
    rows : (first, last) grid rows of the band, inclusive ((-1, -1) where there is no object).
    """

    error: float
    z_section: np.ndarray
    z_true_section: np.ndarray
    cols: np.ndarray
    rows: tuple[int, int]


def paper_section_error(z: np.ndarray, z_true: np.ndarray, mask: np.ndarray, *,
                        object_id: np.ndarray | None = None,
                        half_rows: int = PAPER_SECTION_HALF_ROWS) -> PaperSection:
    """The paper's accuracy figure (its 0.20 %): the error of one horizontal section of the depth.

    The authors' script (``EM3D_experiment.m``, "Depth accuracy") averages its final depth map over
    101 rows around a chosen row, column by column (``zc = mean(ABDM(r-50:r+50,:))``), and compares that
    section with the truth's (an analytic cylinder): ``mean(abs(zg - zc)) / mean(zg)``. It chooses the
    row by hand; here it is the scored object's centroid row, so the metric needs no choice.

    The object is the largest scored one (``object_id`` over ``mask``; without ``object_id`` the
    mask's pixels are the object). The band is rows ``c - half_rows .. c + half_rows`` about its
    centroid row ``c`` (rounded), clipped to the rows the object spans: an object shorter than the band
    gives its whole height. In each column of the band, both depths are averaged over the same pixels,
    those scored with a finite depth in both maps; columns without one are left out (the script's
    crop lay wholly on its beaker).

    Parameters
    ----------
    z, z_true : (H, W) float, metres (``z`` NaN where the reconstruction has none).
    mask : (H, W) bool, scored pixels; object_id : (H, W) int or None, truth object per pixel.
    half_rows : half-height of the band in grid rows (the script's 50 on its 2 x 2 superpixel grid;
        :func:`score_arrays` scales it to the grid it scores).

    Returns
    -------
    :class:`PaperSection`. Invariant to a common scale of both depths and to anything outside the band.
    """
    z = np.asarray(z, float)
    z_true = np.asarray(z_true, float)
    obj = np.asarray(mask, bool) & np.isfinite(z_true)
    if object_id is not None and obj.any():
        ids, counts = np.unique(np.asarray(object_id)[obj], return_counts=True)
        keep = ids >= 0
        if keep.any():
            obj &= np.asarray(object_id) == ids[keep][np.argmax(counts[keep])]
    empty = PaperSection(float("nan"), np.zeros(0), np.zeros(0), np.zeros(0, dtype=int), (-1, -1))
    rows = np.nonzero(obj.any(axis=1))[0]
    if rows.size == 0:
        return empty
    centre = int(np.rint(np.nonzero(obj)[0].mean()))
    r0, r1 = max(centre - int(half_rows), int(rows[0])), min(centre + int(half_rows), int(rows[-1]))
    band = np.zeros_like(obj)
    band[r0:r1 + 1] = True
    ok = obj & band & np.isfinite(z)
    n = ok.sum(axis=0)
    cols = np.nonzero(n > 0)[0]
    if cols.size == 0:
        return PaperSection(float("nan"), np.zeros(0), np.zeros(0), cols, (r0, r1))
    zc = np.where(ok, z, 0.0).sum(axis=0)[cols] / n[cols]
    zg = np.where(ok, z_true, 0.0).sum(axis=0)[cols] / n[cols]
    return PaperSection(float(np.mean(np.abs(zg - zc)) / np.mean(zg)), zc, zg, cols, (r0, r1))


def relief_metrics(z: np.ndarray, z_true: np.ndarray, object_id: np.ndarray, mask: np.ndarray,
                   ids: list[int] | None = None) -> dict[str, Any]:
    """Shape of the depth, its absolute level aside: the relief error of each object and of all.

    Each object's error ``z - z_true`` has its mean (the object's level offset) removed; the relief
    error is the RMS of the rest. So a flat plane at any depth scores the truth's own relief RMS (the
    standard deviation of ``z_true`` over the object's pixels with a depth), and only a reconstruction
    that recovers shape scores below it.

    Parameters
    ----------
    z, z_true : (H, W) float, metres (``z`` NaN where none).
    object_id : (H, W) int, truth object per pixel (-1 none); mask : (H, W) bool, scored pixels.
    ids : the objects to score (default every id >= 0 in ``object_id``).

    Returns
    -------
    dict with ``objects`` (id -> ``relief_error_mm``, ``relief_error_rel`` = relief error / the object's
    depth range, ``depth_range_mm`` = the spread of its true depth between the
    :data:`RELIEF_RANGE_PERCENTILES`, ``n``) and the pooled ``relief_error_mm`` (RMS over every
    object's offset-free residuals), ``relief_error_rel`` (pooled error / pixel-weighted mean range),
    ``depth_range_mm`` and ``n``. NaN where an object has no pixel with a depth.
    """
    scored = np.asarray(mask, bool) & np.isfinite(z_true)
    ok = scored & np.isfinite(z)
    if ids is None:
        ids = [int(k) for k in np.unique(object_id[scored]) if k >= 0]
    per: dict[int, dict[str, float]] = {}
    sq, ranges, counts = [], [], []
    lo_p, hi_p = RELIEF_RANGE_PERCENTILES
    for k in ids:
        px = ok & (object_id == k)
        n = int(px.sum())
        if n == 0:
            per[k] = {"relief_error_mm": float("nan"), "relief_error_rel": float("nan"),
                      "depth_range_mm": float("nan"), "n": 0}
            continue
        d = z[px] - z_true[px]
        r = d - d.mean()
        lo, hi = np.percentile(z_true[px], [lo_p, hi_p])
        rng = float(hi - lo)
        rms = float(np.sqrt(np.mean(r * r)))
        per[k] = {"relief_error_mm": rms * 1e3, "relief_error_rel": rms / rng if rng > 0 else float("inf"),
                  "depth_range_mm": rng * 1e3, "n": n}
        sq.append(float(np.sum(r * r)))
        ranges.append(rng * n)
        counts.append(n)
    total = int(sum(counts))
    if total == 0:
        return {"objects": per, "relief_error_mm": float("nan"), "relief_error_rel": float("nan"),
                "depth_range_mm": float("nan"), "n": 0}
    rms = float(np.sqrt(sum(sq) / total))
    mean_range = float(sum(ranges) / total)
    return {"objects": per, "relief_error_mm": rms * 1e3,
            "relief_error_rel": rms / mean_range if mean_range > 0 else float("inf"),
            "depth_range_mm": mean_range * 1e3, "n": total}


@dataclass(frozen=True)
class NormalErrors:
    """Per-pixel normal errors of a reconstruction against the truth, computed once and reduced over
    any mask (:func:`normal_stats`, :func:`azimuth_stats`).

    Attributes
    ----------
    angle_deg : (H, W) angle between the normals (degrees), NaN where either is missing.
    azimuth_scored : (H, W) bool, pixels with an azimuth to judge (true zenith at least the minimum,
        both normals finite with an image-plane part).
    azimuth_right : (H, W) bool, the reconstructed azimuth within 90 degrees of the true one.
    """

    angle_deg: np.ndarray
    azimuth_scored: np.ndarray
    azimuth_right: np.ndarray


def normal_errors(n: np.ndarray, n_true: np.ndarray, *, min_zenith_deg: float = MIN_AZIMUTH_ZENITH_DEG
                  ) -> NormalErrors:
    """The :class:`NormalErrors` of normals ``n`` against ``n_true`` ((H, W, 3), renormalized here; zero
    or NaN vectors count as missing). The zenith of ``min_zenith_deg`` is taken against the optical
    axis (for this camera's narrow field of view within a degree of the per-pixel viewing ray)."""
    nu, tu = _unit(n), _unit(n_true)
    with np.errstate(invalid="ignore"):
        ang = np.degrees(np.arccos(np.clip(np.sum(nu * tu, axis=-1), -1.0, 1.0)))
        tilt = np.degrees(np.arccos(np.clip(np.abs(tu[..., 2]), 0.0, 1.0)))
        dot = nu[..., 0] * tu[..., 0] + nu[..., 1] * tu[..., 1]
        inplane = np.hypot(nu[..., 0], nu[..., 1])
        scored = (tilt >= min_zenith_deg) & np.isfinite(dot) & (inplane > 1e-9)
        return NormalErrors(angle_deg=ang, azimuth_scored=scored, azimuth_right=dot > 0)


def normal_stats(err: NormalErrors, mask: np.ndarray, *,
                 thresholds_deg: tuple[float, ...] = ANGLE_THRESHOLDS_DEG) -> dict[str, float]:
    """:func:`normal_metrics` of precomputed errors over ``mask``."""
    ang = err.angle_deg
    vals = ang[np.asarray(mask, bool) & np.isfinite(ang)]
    out: dict[str, float] = {"n": int(vals.size)}
    if vals.size == 0:
        out.update(mean_deg=float("nan"), median_deg=float("nan"))
        out.update({f"within_{t:g}_deg": float("nan") for t in thresholds_deg})
        return out
    out.update(mean_deg=float(vals.mean()), median_deg=float(np.median(vals)))
    out.update({f"within_{t:g}_deg": float(np.mean(vals < t)) for t in thresholds_deg})
    return out


def azimuth_stats(err: NormalErrors, mask: np.ndarray) -> dict[str, float]:
    """:func:`azimuth_accuracy` of precomputed errors over ``mask``."""
    sel = np.asarray(mask, bool) & err.azimuth_scored
    count = int(sel.sum())
    return {"accuracy": float(np.mean(err.azimuth_right[sel])) if count else float("nan"), "n": count}


def normal_metrics(n: np.ndarray, n_true: np.ndarray, mask: np.ndarray, *,
                   thresholds_deg: tuple[float, ...] = ANGLE_THRESHOLDS_DEG) -> dict[str, float]:
    """Angular error between normals over the scored pixels where both are finite.

    Parameters
    ----------
    n, n_true : (H, W, 3) float; renormalized here (zero or NaN vectors count as missing).
    mask : (H, W) bool.

    Returns
    -------
    dict with ``mean_deg``, ``median_deg``, ``within_<t>_deg`` (share of pixels whose error is below
    each threshold t, e.g. ``within_11.25_deg``) and ``n``.
    """
    return normal_stats(normal_errors(n, n_true), mask, thresholds_deg=thresholds_deg)


def azimuth_accuracy(n: np.ndarray, n_true: np.ndarray, mask: np.ndarray, *,
                     min_zenith_deg: float = MIN_AZIMUTH_ZENITH_DEG) -> dict[str, float]:
    """Share of pixels whose azimuth ambiguity (phi vs phi + pi) is resolved correctly.

    A pixel counts as correct when its reconstructed azimuth lies within 90 degrees of the true one,
    i.e. when the image-plane parts of the two normals have a positive dot product. Pixels whose true
    normal is within ``min_zenith_deg`` of the optical axis (azimuth undefined) are skipped. (The
    zenith here is taken against the optical axis; for the narrow fields of view of this camera the
    difference to the per-pixel viewing ray is below a degree.)

    Returns
    -------
    dict with ``accuracy`` (NaN when no pixel qualifies) and ``n``.
    """
    return azimuth_stats(normal_errors(n, n_true, min_zenith_deg=min_zenith_deg), mask)


def match_segments(labels: np.ndarray | None, segments: list[dict[str, Any]], object_id: np.ndarray,
                   objects: list[dict[str, Any]], mask: np.ndarray | None = None) -> dict[int, list[int]]:
    """Which reconstructed segment stands for each truth object.

    With a label map, each object takes the segment that covers most of its (scored) pixels, so a
    segment that also spans the background or a neighbour still gives the object its n_s. Without
    one, a single segment is matched to the single scored object.

    Returns
    -------
    dict object id -> list of indices into ``segments`` (one index; empty objects are left out).
    """
    out: dict[int, list[int]] = {}
    if labels is not None:
        index = {int(seg.get("label", i)): i for i, seg in enumerate(segments)}
        if not index:
            return out
        lab = np.asarray(labels)
        seg_idx = np.full(lab.shape, -1, dtype=int)
        for label, i in index.items():
            seg_idx[lab == label] = i
        px = seg_idx >= 0
        if mask is not None:
            px &= np.asarray(mask, bool)
        for obj in objects:
            k = int(obj["id"])
            covered = seg_idx[px & (object_id == k)]
            if covered.size:
                out[k] = [int(np.bincount(covered).argmax())]
        return out
    scored = [int(o["id"]) for o in objects if o.get("score", True)]
    if len(segments) == 1 and len(scored) == 1:
        out[scored[0]] = [0]
    return out


def claimed_mask(recon: Recon) -> np.ndarray:
    """(H, W) bool: the pixels of the segments whose azimuth the reconstruction claims resolved
    (``azimuth_resolved`` true in their segment dict); all false without a label map."""
    if recon.labels is None:
        return np.zeros(recon.z.shape, dtype=bool)
    claimed = [int(seg.get("label", i)) for i, seg in enumerate(recon.segments) if seg.get("azimuth_resolved")]
    return np.isin(np.asarray(recon.labels), claimed) if claimed else np.zeros(recon.z.shape, dtype=bool)


def object_metrics(recon: Recon, truth: Truth, *, errors: NormalErrors | None = None) -> list[dict[str, Any]]:
    """Per truth object: depth errors on its pixels, n_s (pixel-weighted over its segments) and its
    error against the object's true index (``n_s_error``) and against the index its simulated DoLP
    holds (``n_s_dolp``, ``n_s_error_dolp``; NaN without one), and the material verdict; its shape
    metrics (:func:`relief_metrics`' ``relief_error_mm``, ``relief_error_rel``, ``depth_range_mm``; the
    normal and azimuth ones of :func:`shape_metrics`) and the median DoLP the simulation holds there.

    ``material_verdict`` is ``"correct"`` when the guessed material name equals the object's,
    ``"unknown"`` when the reconstruction said so (or gave no guess), ``"wrong"`` otherwise, and
    ``"n/a"`` for objects without a named material (inline materials of a scene file). A segment whose
    index was not resolved (``n_s_resolved`` false) gives no n_s.
    """
    matches = match_segments(recon.labels, recon.segments, truth.object_id, truth.objects,
                             truth.mask)
    relief = relief_metrics(recon.z, truth.z, truth.object_id, truth.mask,
                            [int(o["id"]) for o in truth.objects])["objects"]
    claimed = claimed_mask(recon)
    err = errors if errors is not None else _errors_of(recon, truth)
    rows = []
    for obj in truth.objects:
        k = int(obj["id"])
        px = (truth.object_id == k) & truth.mask
        row: dict[str, Any] = {"id": k, "name": obj.get("name", str(k)), "material": obj.get("material"),
                               "ior": as_float(obj.get("ior")), "score": bool(obj.get("score", True))}
        d = depth_metrics(recon.z, truth.z, px)
        row.update(normalized_depth_error=d["normalized_error"], completeness=d["completeness"],
                   rmse_mm=d["rmse_mm"], pixels=d["n_scored"])
        row.update({key: relief[k][key] for key in ("relief_error_mm", "relief_error_rel", "depth_range_mm")})
        row.update(_normal_shape(err, px))
        row.update(_azimuth_shape(err, px, claimed))
        row["dolp_median"] = as_float(obj.get("dolp_median"))
        segs = [recon.segments[i] for i in matches.get(k, [])]
        # an index the reconstruction could not fit (n_s_resolved false: it reports the assumed one)
        # is no estimate: it must neither pass a spread gate nor count as a material identification
        ns = np.array([as_float(s.get("n_s")) if s.get("n_s_resolved", True) else np.nan for s in segs])
        row["n_s_resolved"] = bool(segs) and all(s.get("n_s_resolved", True) for s in segs)
        wts = np.array([float(s.get("pixels", s.get("pixel_count", 1)) or 1) for s in segs])
        good = np.isfinite(ns)
        row["n_s"] = float(np.sum(ns[good] * wts[good]) / np.sum(wts[good])) if good.any() else float("nan")
        row["n_s_error"] = abs(row["n_s"] - row["ior"]) if np.isfinite(row["n_s"]) else float("nan")
        # the index the simulated DoLP holds (what a perfect Eq.-2 method reports) and the error against it
        row["n_s_dolp"] = as_float(obj.get("n_s_dolp"))
        row["n_s_error_dolp"] = (abs(row["n_s"] - row["n_s_dolp"]) if np.isfinite(row["n_s"])
                                 and np.isfinite(row["n_s_dolp"]) else float("nan"))
        # a claimed index farther from the truth than a material's tolerance (a wrong material cue):
        # 1, else 0 (no claim, or a close one); NaN for an object without a true index
        row["n_s_wrong"] = (float(np.isfinite(row["n_s"]) and row["n_s_error"] > WRONG_INDEX)
                            if np.isfinite(row["ior"]) else float("nan"))
        guesses = [s.get("material") or s.get("material_guess") for s in segs]
        guess = max(zip(wts, range(len(guesses)), guesses))[2] if guesses else None
        row["material_guess"] = guess
        row["material_verdict"] = _verdict(guess, obj.get("material"))
        rows.append(row)
    return rows


def _normal_shape(err: NormalErrors | None, px: np.ndarray) -> dict[str, float]:
    """The normal part of the shape metrics over the pixels ``px``: the median normal error and the share
    under 11.25 degrees (NaN for ``err`` None: a reconstruction without normals)."""
    if err is None:
        return {"normal_error_median_deg": float("nan"), "normal_within_11.25_deg": float("nan")}
    nm = normal_stats(err, px, thresholds_deg=(11.25,))
    return {"normal_error_median_deg": nm["median_deg"], "normal_within_11.25_deg": nm["within_11.25_deg"]}


def _azimuth_shape(err: NormalErrors | None, px: np.ndarray, claimed: np.ndarray) -> dict[str, float]:
    """The azimuth part of the shape metrics over the pixels ``px``: the accuracy, the share of the azimuth
    pixels the method claims resolved (``azimuth_claimed``) and the accuracy on those
    (``azimuth_accuracy_claimed``); no claim and NaN accuracies for ``err`` None."""
    if err is None:
        return {"azimuth_accuracy": float("nan"), "azimuth_claimed": 0.0, "azimuth_accuracy_claimed": float("nan")}
    az = azimuth_stats(err, px)
    az_claimed = azimuth_stats(err, px & claimed)
    return {"azimuth_accuracy": az["accuracy"], "azimuth_claimed": az_claimed["n"] / az["n"] if az["n"] else 0.0,
            "azimuth_accuracy_claimed": az_claimed["accuracy"]}


def _errors_of(recon: Recon, truth: Truth) -> NormalErrors | None:
    return None if recon.normals is None else normal_errors(recon.normals, truth.normals)


def shape_metrics(recon: Recon, truth: Truth, *, errors: NormalErrors | None = None) -> dict[str, float]:
    """The headline shape metrics of a reconstruction, beside the paper's Delta z / z.

    Over the scored objects: the pooled relief error (:func:`relief_metrics`: level offsets removed
    per object; ``relief_error_mm``, ``relief_error_rel``, ``depth_range_mm``), the median normal error and
    the share under 11.25 degrees (``normal_error_median_deg``, ``normal_within_11.25_deg``), and the
    azimuth accuracy over the objects with a DoLP (median simulated DoLP at least :data:`MIN_AZIMUTH_DOLP`;
    every object where the simulation recorded none), with the share of those pixels whose azimuth the
    method claims resolved (``azimuth_claimed``; 0 = "azimuth not resolved") and the accuracy there
    (``azimuth_accuracy_claimed``, NaN without a claim). ``errors``: the reconstruction's
    :func:`normal_errors` if already computed.
    """
    scored = [o for o in truth.objects if o.get("score", True)]
    ids = [int(o["id"]) for o in scored]
    px = truth.mask & np.isin(truth.object_id, ids)
    rel = relief_metrics(recon.z, truth.z, truth.object_id, truth.mask, ids)
    polarized = [int(o["id"]) for o in scored if not as_float(o.get("dolp_median")) < MIN_AZIMUTH_DOLP]
    err = errors if errors is not None else _errors_of(recon, truth)
    out = {k: rel[k] for k in ("relief_error_mm", "relief_error_rel", "depth_range_mm")}
    out.update(_normal_shape(err, px))
    out.update(_azimuth_shape(err, truth.mask & np.isin(truth.object_id, polarized), claimed_mask(recon)))
    return out


def boundary_metrics(recon: Recon, truth: Truth) -> dict[str, float]:
    """The detected depth discontinuities (segment-label changes) against the truth's
    (:mod:`em3d_core.boundaries`): precision, recall, F-score within :data:`~em3d_core.boundaries.TOLERANCE_PX`.

    The truth map is drawn on the truth's own grid (``truth`` at sensor resolution, where the object
    ids and depths are exact centre-ray values) and carried to the labels' grid by "any": a bin holds
    a truth boundary when one crosses its footprint; a bin has a surface (is scored) when any of its
    footprint has one (is a scored object's). The tolerance, in sensor pixels, becomes grid pixels by
    the bin size, at least one grid pixel. A truth's objects with ``score = false`` bound scored ones
    but are not scored among themselves; with no object list every object counts.

    Returns
    -------
    dict ``precision``, ``recall``, ``f_score``, ``n_truth_px``, ``n_detected_px``
    (:func:`~em3d_core.boundaries.boundary_score`; recall NaN on a truth without a boundary); every
    value NaN for a reconstruction without a label map (nothing to score).
    """
    nan = float("nan")
    if recon.labels is None:
        return {"precision": nan, "recall": nan, "f_score": nan, "n_truth_px": nan, "n_detected_px": nan}
    shape = tuple(recon.labels.shape)
    surface = np.isfinite(truth.z) & (truth.z > 0)
    listed = [int(o["id"]) for o in truth.objects if o.get("score", True)]
    scored = np.isin(truth.object_id, listed) & surface if truth.objects else surface
    t_map = bnd.truth_boundaries(truth.z, truth.object_id, scored)
    if shape != truth.z.shape:
        t_map, surface, scored = (_any_in_footprint(a, shape) for a in (t_map, surface, scored))
    detected = bnd.label_boundaries(recon.labels, surface, scored)
    sensor_px = truth.z.shape[1] / shape[1]
    return bnd.boundary_score(detected, t_map, tolerance_px=max(1.0, bnd.TOLERANCE_PX / sensor_px))


def _any_in_footprint(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """A bool map on a grid of ``shape`` (same field of view): set where any set pixel of ``a`` overlaps."""
    frac, _ = resample_area(np.asarray(a, float), tuple(shape))
    return np.nan_to_num(frac) > 0


def score_arrays(recon: Recon, truth: Truth, *, min_zenith_deg: float = MIN_AZIMUTH_ZENITH_DEG
                 ) -> dict[str, Any]:
    """Every metric of ``em3d score`` for one reconstruction (see the module docstring).

    The truth is resampled to the reconstruction's grid first when the shapes differ.

    Returns
    -------
    dict with ``depth`` (:func:`depth_metrics`, plus ``paper_section_error``: the paper's section
    metric, :func:`paper_section_error`), ``shape`` (:func:`shape_metrics`), ``normals``
    (:func:`normal_metrics`), ``azimuth``
    (:func:`azimuth_accuracy`), ``objects`` (:func:`object_metrics`), ``material_accuracy`` (share of
    objects with a named material identified correctly), ``boundaries`` (:func:`boundary_metrics`, on the
    truth before resampling) and ``grid``.
    """
    shape = tuple(recon.z.shape)
    t = resample_truth(truth, shape)
    out: dict[str, Any] = {
        "grid": {"recon_shape": list(shape), "truth_shape": list(truth.z.shape),
                 "resampled": shape != truth.z.shape},
        "depth": depth_metrics(recon.z, t.z, t.mask),
    }
    # the script's band is 101 rows of its 2 x 2 superpixel grid: as many sensor rows on this grid
    binning = truth.z.shape[0] / shape[0]
    out["depth"]["paper_section_error"] = paper_section_error(
        recon.z, t.z, t.mask, object_id=t.object_id,
        half_rows=max(int(round(PAPER_SECTION_HALF_ROWS * 2 / binning)), 0)).error
    err = (None if recon.normals is None
           else normal_errors(recon.normals, t.normals, min_zenith_deg=min_zenith_deg))   # once per score
    out["shape"] = shape_metrics(recon, t, errors=err)
    if err is not None:
        out["normals"] = normal_stats(err, t.mask)
        out["azimuth"] = azimuth_stats(err, t.mask)
    objs = object_metrics(recon, t, errors=err)
    out["objects"] = objs
    verdicts = [o["material_verdict"] for o in objs if o["material_verdict"] != "n/a" and o["score"]]
    out["material_accuracy"] = (float(np.mean([v == "correct" for v in verdicts])) if verdicts
                                else float("nan"))
    out["boundaries"] = boundary_metrics(recon, truth)
    return out


def dolp_index(dolp: np.ndarray, zenith_rad: np.ndarray, *, ns_min: float = 1.05, ns_max: float = 4.0,
               zenith_deg: tuple[float, float] = DOLP_INDEX_ZENITH_DEG, max_samples: int = 200_000) -> float:
    """The surface index whose Eq. 2 (diffuse DoLP) best explains ``dolp`` at the true zeniths.

    Least squares in DoLP over the pixels whose zenith lies in ``zenith_deg`` (bounded scalar search to
    1e-4; evenly subsampled to ``max_samples``). On the simulator's noiseless pinhole Stokes this is the
    n_s that a perfect Eq.-2 method would report: the index the rendered DoLP actually holds, which for
    a BSDF that is not Eq. 2 (a layered plastic, a rough dielectric) differs from its ior. NaN with
    fewer than 100 such pixels.
    """
    from scipy.optimize import minimize_scalar

    from em3d_core.sfp import dolp_diffuse

    d = np.asarray(dolp, float).ravel()
    t = np.asarray(zenith_rad, float).ravel()
    lo, hi = np.radians(zenith_deg[0]), np.radians(zenith_deg[1])
    ok = np.isfinite(d) & np.isfinite(t) & (t >= lo) & (t <= hi)
    if ok.sum() < 100:
        return float("nan")
    d, t = d[ok], t[ok]
    step = max(1, d.size // max_samples)
    d, t = d[::step], t[::step]
    res = minimize_scalar(lambda n: float(np.mean((dolp_diffuse(t, n) - d) ** 2)), bounds=(ns_min, ns_max),
                          method="bounded", options={"xatol": 1e-4})
    return float(res.x)


# ------------------------------------------------------------------------------------------- I/O
def _objects_dolp_index(d: Path, normals: np.ndarray, ids: np.ndarray, mask: np.ndarray,
                        objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``objects`` with ``n_s_dolp`` (:func:`dolp_index` of each object's pixels) and ``dolp_median`` from the simulation's
    noiseless pinhole Stokes (``stokes.exr`` S0, S1, S2) and the true zeniths about the camera's rays
    (``camera.toml``); the objects unchanged where either file is missing."""
    if not ((d / "stokes.exr").is_file() and (d / "camera.toml").is_file()):
        return objects
    from em3d_core.camera import load_camera

    st = read_exr(d / "stokes.exr", required=("S0", "S1", "S2"))
    s0 = np.asarray(st["S0"], float)
    if s0.shape != ids.shape:
        raise InputError(f"stokes.exr is {s0.shape}, truth.exr is {ids.shape}", path=d / "stokes.exr")
    with np.errstate(invalid="ignore", divide="ignore"):
        dolp = np.where(s0 > 0, np.hypot(np.asarray(st["S1"], float), np.asarray(st["S2"], float)) / s0, np.nan)
    x, y = load_camera(d / "camera.toml").pixel_rays()
    cos_t = -(normals[..., 0] * x + normals[..., 1] * y + normals[..., 2]) / np.sqrt(x * x + y * y + 1.0)
    zenith = np.arccos(np.clip(cos_t, -1.0, 1.0))
    out = []
    for obj in objects:
        px = (ids == int(obj["id"])) & mask
        out.append({**obj, "n_s_dolp": dolp_index(dolp[px], zenith[px]),
                    "dolp_median": float(np.nanmedian(dolp[px])) if np.isfinite(dolp[px]).any() else float("nan")})
    return out


def load_truth(truth_dir: str | Path) -> Truth:
    """Read ``truth.exr`` and ``meta.json`` of a simulation directory (and, where the simulation wrote
    them, ``stokes.exr`` and ``camera.toml``: each object's ``n_s_dolp``, :func:`dolp_index`)."""
    d = Path(truth_dir)
    if not d.is_dir():
        raise InputError("not a directory (expected the output of em3d simulate)", path=d)
    ch = read_exr(d / "truth.exr", required=("Z", "N.X", "N.Y", "N.Z", "material", "mask"))
    meta = read_json(d / "meta.json")
    objects = meta.get("objects", []) if isinstance(meta, dict) else []
    _check_truth(ch, d / "truth.exr")
    z = ch["Z"].astype(float)
    z[~np.isfinite(z) | (z <= 0)] = np.nan
    normals = np.stack([ch["N.X"], ch["N.Y"], ch["N.Z"]], axis=-1).astype(float)
    ids = np.rint(np.nan_to_num(ch["material"], nan=-1.0)).astype(int)
    mask = (ch["mask"] > 0.5) & np.isfinite(z)
    objects = _objects_dolp_index(d, normals, ids, mask, list(objects))
    return Truth(z=z, normals=normals, object_id=ids, mask=mask, objects=objects)


def _check_truth(ch: dict[str, np.ndarray], path: Path) -> None:
    """Refuse a truth whose object pixels cannot be scored rather than drop them: a pixel of an
    object (``material`` >= 0) needs a depth ``Z`` that is a positive finite number and finite normals.
    The background (``material`` -1) is no surface, whatever its ``Z`` holds (NaN, 0 or +inf).

    Raises
    ------
    InputError : naming the file, the channel and the first bad pixel.
    """
    on_object = np.nan_to_num(ch["material"], nan=-1.0) >= 0
    checks = [("Z", on_object & ~(np.isfinite(ch["Z"]) & (ch["Z"] > 0)), "no positive finite depth (m)")]
    checks += [(c, on_object & ~np.isfinite(ch[c]), "a NaN or infinite normal") for c in ("N.X", "N.Y", "N.Z")]
    for channel, bad, what in checks:
        if bad.any():
            v, u = np.argwhere(bad)[0]
            raise InputError(f"{int(bad.sum())} pixel(s) of an object (material >= 0) have {what}, first at row "
                             f"{v}, column {u}", path=path, field=channel)


def load_recon(recon_dir: str | Path) -> Recon:
    """Read ``depth.exr``, ``normals.exr`` (optional) and ``result.json`` (optional) of a reconstruction.

    A segment label map is taken from a ``segment`` channel of ``depth.exr`` when there is one.
    """
    d = Path(recon_dir)
    if not d.is_dir():
        raise InputError("not a directory (expected the output of em3d reconstruct)", path=d)
    depth = read_exr(d / "depth.exr", required=("Z",))
    z = depth["Z"].astype(float)
    z[~np.isfinite(z) | (z <= 0)] = np.nan
    normals = None
    if (d / "normals.exr").is_file():
        nch = read_exr(d / "normals.exr", required=("N.X", "N.Y", "N.Z"))
        normals = np.stack([nch["N.X"], nch["N.Y"], nch["N.Z"]], axis=-1).astype(float)
        if normals.shape[:2] != z.shape:
            raise InputError(f"normals are {normals.shape[:2]}, depth is {z.shape}", path=d / "normals.exr")
    result = read_json(d / "result.json") if (d / "result.json").is_file() else {}
    segments = list(result.get("segments", [])) if isinstance(result, dict) else []
    labels = None
    if "segment" in depth:
        labels = np.rint(np.nan_to_num(depth["segment"], nan=-1.0)).astype(int)
    return Recon(z=z, normals=normals, segments=segments, labels=labels)


def score(recon_dir: str | Path, truth_dir: str | Path) -> dict[str, Any]:
    """Score the reconstruction in ``recon_dir`` against the simulation in ``truth_dir``.

    Returns the dict of :func:`score_arrays` plus ``recon_dir`` and ``truth_dir``.
    """
    check_same_window(recon_dir, truth_dir)
    out = score_arrays(load_recon(recon_dir), load_truth(truth_dir))
    out["recon_dir"] = str(recon_dir)
    out["truth_dir"] = str(truth_dir)
    return out


def check_same_window(recon_dir: str | Path, truth_dir: str | Path) -> None:
    """Refuse a truth simulated on another sensor window than the reconstruction's frame.

    Compares ``window.roi`` of the reconstruction's ``result.json`` with ``settings.roi`` of the
    simulation's ``meta.json`` (x, y, width, height in full-sensor pixels); where either is not
    recorded (older outputs, a hand-made truth) there is nothing to compare.

    Raises
    ------
    InputError : the windows differ (the truth would be resampled onto a grid it does not cover).
    """
    rec_file, sim_file = Path(recon_dir) / "result.json", Path(truth_dir) / "meta.json"
    rec_roi = _recorded(rec_file, "window", "roi")
    sim_roi = _recorded(sim_file, "settings", "roi")
    if rec_roi is not None and sim_roi is not None and list(rec_roi) != list(sim_roi):
        raise InputError(f"the reconstruction's window {list(rec_roi)} ({rec_file}) is not the truth's "
                         f"window {list(sim_roi)} ({sim_file}); score against the simulation of the "
                         f"reconstructed frame", field="--truth")


def _recorded(path: Path, table: str, key: str) -> Any:
    """``data[table][key]`` of a JSON file, or None where the file, the table or the key is absent."""
    data = read_json(path) if path.is_file() else {}
    section = data.get(table) if isinstance(data, dict) else None
    return section.get(key) if isinstance(section, dict) else None


def flat_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """The scalar metrics of :func:`score_arrays` as one flat dict (``depth.normalized_error``, ...)
    plus per-object ``objects.<name>.n_s`` etc., for tables and gates."""
    flat: dict[str, float] = {}
    for group in ("depth", "shape", "normals", "azimuth", "boundaries"):
        for k, v in metrics.get(group, {}).items():
            flat[f"{group}.{k}"] = v
    flat["material_accuracy"] = metrics.get("material_accuracy", float("nan"))
    for o in metrics.get("objects", []):
        for k in ("n_s", "n_s_error", "n_s_wrong", "n_s_dolp", "n_s_error_dolp", "normalized_depth_error",
                  "completeness", "relief_error_mm", "relief_error_rel", "normal_error_median_deg",
                  "azimuth_accuracy", "azimuth_claimed", "azimuth_accuracy_claimed"):
            flat[f"objects.{o['name']}.{k}"] = o.get(k, float("nan"))
    return flat


# --------------------------------------------------------------------------------------- helpers
def _unit(v: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(norm > 1e-12, v / norm, np.nan)


def _angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        dot = np.sum(_unit(a) * _unit(b), axis=-1)
    return np.degrees(np.arccos(np.clip(dot, -1.0, 1.0)))


def as_float(x: Any) -> float:
    """``float(x)``, or NaN for None and anything that is not a number (JSON nulls of NaN metrics)."""
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def _verdict(guess: Any, truth_name: Any) -> str:
    if not isinstance(truth_name, str) or truth_name in ("", INLINE_MATERIAL):
        return "n/a"
    if guess is None or str(guess).lower() == "unknown":
        return "unknown"
    return "correct" if str(guess) == truth_name else "wrong"
