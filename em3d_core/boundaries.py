"""Depth discontinuities: their truth from a simulation, and the score of detected ones against it.

Pure functions on arrays (``[row, col]``, depth ``Z`` in metres along the optical axis, OpenCV camera
frame). A boundary lives between two 4-neighbour pixels; both pixels of such a pair are marked, on
the truth's map and on the detection's alike, so the two maps are drawn the same way.

**Truth** (:func:`truth_boundaries`): a pair of 4-neighbours, both with a surface (finite Z), is a
depth discontinuity when its depth gap exceeds :data:`MIN_GAP_REL` of the depth and its inverse depth
1/Z jumps by more than :data:`SLOPE_FACTOR` times what the local slope predicts. The prediction is the
larger 1/Z difference of the two flanking pairs on the same line (the pixel before the pair with the
first, the second with the pixel after it), each read within one object only (ids equal), so that an
occluding contour (the object id changes) is judged against the slopes of the surfaces on either side
and a step within one object against its own. Under a pinhole camera 1/Z is exactly linear in the
pixel coordinates over a plane, so a plane of any tilt has equal differences (ratio 1) and is never
cut, however steep; sampled curved surfaces stay below 2.5 (a sphere's limb, where Z goes as the square
root of the distance to the limb, reaches at most 1 / (sqrt 2 - 1) = 2.41 between its last two pairs);
an object before a wall or a step has flat flanks (ratio unbounded).

Two objects touching at the same depth are no discontinuity, even on a steep surface (a box standing
on a table seen at a grazing angle: the table's own slope per pixel may exceed the gap threshold, not
the slope factor), nor is a crease (its pair difference lies between its flanks'). A surface seen so
obliquely that it spans several pixels of steep, even depth is continuous too (its pairs match their
flanks: a block's riser seen from the side, wider than a pixel); a riser of one pixel is part of the
jump. Pairs with nothing on one side (the background at
infinity, a pixel no surface covers) are not scored: the edge of a silhouette against nothing is the
edge of the signal, not a depth discontinuity a detector is asked to place. Only pairs touching a
scored object (``scored``: the pixels of objects with ``score = true``) count; the simulator's mask
is not used for this, as it leaves out the mixed pixels, which are those along the discontinuities.

**Score** (:func:`boundary_score`): the detected boundaries are where the reconstruction's segment
label changes between 4-neighbours that are both labelled (label > 0; 0 and -1 mean none). Each is
matched to the truth within a tolerance, the standard boundary-matching measure: a detected pixel is
right when a truth boundary pixel lies within the tolerance (precision), a truth pixel is found when a
detected one does (recall), F = 2PR / (P + R). Detected pairs whose truth has nothing on a side, or
touches no scored object, are not judged (the truth says nothing there). The tolerance,
:data:`TOLERANCE_PX`, is in sensor pixels; on a binned grid it is that distance in grid pixels, at
least one (em3d_core.metrics.boundary_metrics).
"""
from __future__ import annotations

import numpy as np

__all__ = ["MIN_GAP_REL", "SLOPE_FACTOR", "TOLERANCE_PX", "boundary_score", "label_boundaries", "mark_pairs",
           "neighbour_pairs", "truth_boundaries"]

#: a 4-neighbour pair within one object is a step when its 1/Z difference exceeds this many times the
#: larger of its flanking pairs' (a plane gives 1 at any tilt, a sampled sphere's limb at most 2.41)
SLOPE_FACTOR = 4.0
#: the smallest depth gap of a discontinuity, as a fraction of the pair's depth (0.6 mm at 0.6 m,
#: 1.8 mm at 1.8 m): half the paper's depth accuracy (dz/z < 0.2 %), so a gap the camera could not
#: measure is never asked of it, while the smallest step of the suites (5 mm at 1.8 m, 0.28 %) counts
MIN_GAP_REL = 1e-3
#: matching tolerance between detected and truth boundary pixels, in sensor (frame) pixels
TOLERANCE_PX = 2.0


def neighbour_pairs(a: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """(first, second) of each 4-neighbour pair along ``axis`` (0: vertical, 1: horizontal)."""
    if axis == 0:
        return a[:-1], a[1:]
    return a[:, :-1], a[:, 1:]


def mark_pairs(pair: np.ndarray, axis: int, shape: tuple[int, ...]) -> np.ndarray:
    """The (H, W) map with both pixels of every pair in ``pair`` (shape of :func:`neighbour_pairs`) set."""
    out = np.zeros(shape, dtype=bool)
    if axis == 0:
        out[:-1] |= pair
        out[1:] |= pair
    else:
        out[:, :-1] |= pair
        out[:, 1:] |= pair
    return out


def _flank_slopes(w: np.ndarray, ids: np.ndarray, axis: int) -> np.ndarray:
    """Per pair along ``axis``, the larger |1/Z difference| of its two flanking pairs that lie within
    one object (0 where neither flank exists or is of one object)."""
    dw = np.abs(np.diff(w, axis=axis))
    a, b = neighbour_pairs(ids, axis)
    one = (a == b) & np.isfinite(dw)
    d = np.where(one, dw, 0.0)
    pad = [(0, 0), (0, 0)]
    pad[axis] = (1, 1)
    d = np.pad(d, pad)                        # d[i] is the difference of pair i - 1
    n = d.shape[axis]
    before = np.take(d, np.arange(0, n - 2), axis=axis)
    after = np.take(d, np.arange(2, n), axis=axis)
    return np.maximum(before, after)


def truth_boundaries(z: np.ndarray, object_id: np.ndarray, scored: np.ndarray | None = None, *,
                     slope_factor: float = SLOPE_FACTOR, min_gap_rel: float = MIN_GAP_REL) -> np.ndarray:
    """The truth map of depth discontinuities (the rule: the module docstring).

    Parameters
    ----------
    z : (H, W) float, metres, depth of the first visible surface; NaN, inf or <= 0 where nothing.
    object_id : (H, W) int, the object each pixel centre sees (-1 none).
    scored : (H, W) bool, pixels of scored objects (default: every pixel with a surface); a pair
        counts when one of its pixels is.
    slope_factor, min_gap_rel : :data:`SLOPE_FACTOR`, :data:`MIN_GAP_REL`.

    Returns
    -------
    (H, W) bool, both pixels of every discontinuous 4-neighbour pair.
    """
    z = np.asarray(z, dtype=float)
    ids = np.asarray(object_id)
    hit = np.isfinite(z) & (z > 0)
    zz = np.where(hit, z, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = 1.0 / zz
    boundary = np.zeros(z.shape, dtype=bool)
    for axis in (0, 1):
        if z.shape[axis] < 3:
            continue
        za, zb = neighbour_pairs(zz, axis)
        with np.errstate(invalid="ignore"):
            gap = np.abs(zb - za) > min_gap_rel * 0.5 * (za + zb)
            step = np.abs(np.diff(w, axis=axis)) > slope_factor * _flank_slopes(w, ids, axis)
        jump = _judged(hit, scored, axis) & gap & step
        boundary |= mark_pairs(jump, axis, z.shape)
    return boundary


def label_boundaries(labels: np.ndarray, surface: np.ndarray | None = None, scored: np.ndarray | None = None
                     ) -> np.ndarray:
    """Both pixels of every 4-neighbour pair whose segment labels differ, both labelled (> 0: the
    reconstruction writes 0 for none, -1 is taken as none too).

    ``surface`` and ``scored`` (bool maps on the labels' grid, default everywhere) restrict the pairs to
    those the truth judges, as :func:`truth_boundaries` does: a surface on both sides, one side scored.
    """
    lab = np.asarray(labels)
    surf = np.ones(lab.shape, bool) if surface is None else np.asarray(surface, bool)
    out = np.zeros(lab.shape, dtype=bool)
    for axis in (0, 1):
        if lab.shape[axis] < 2:
            continue
        a, b = neighbour_pairs(lab, axis)
        out |= mark_pairs((a != b) & (a > 0) & (b > 0) & _judged(surf, scored, axis), axis, lab.shape)
    return out


def _judged(surface: np.ndarray, scored: np.ndarray | None, axis: int) -> np.ndarray:
    """Per pair along ``axis``: a surface on both pixels, and one of them scored (``scored`` None: any)."""
    ha, hb = neighbour_pairs(surface, axis)
    if scored is None:
        return ha & hb
    sa, sb = neighbour_pairs(np.asarray(scored, bool) & surface, axis)
    return ha & hb & (sa | sb)


def boundary_score(detected: np.ndarray, truth: np.ndarray, *, tolerance_px: float = TOLERANCE_PX
                   ) -> dict[str, float]:
    """Precision, recall and F-score of detected boundary pixels against the truth's, within a tolerance.

    Parameters
    ----------
    detected, truth : (H, W) bool boundary pixels (:func:`label_boundaries`, :func:`truth_boundaries`).
    tolerance_px : the largest distance (pixels of this grid, between pixel centres, Euclidean) from a
        detected pixel to a truth pixel for it to be right, and back for a truth pixel to be found.

    Returns
    -------
    dict with ``precision`` (share of detected pixels within the tolerance of the truth; 1.0 when
    nothing is detected: no false cut; on a scene without truth boundaries every detected pixel is a
    false cut, so precision is still defined), ``recall`` (share of truth pixels within the tolerance
    of a detection; NaN when the truth has no boundary), ``f_score`` (2PR / (P + R); NaN where the
    recall is, 0 where both are 0), ``n_truth_px`` and ``n_detected_px``.
    """
    from scipy import ndimage

    det = np.asarray(detected, bool)
    tru = np.asarray(truth, bool)
    n_det, n_tru = int(det.sum()), int(tru.sum())
    if n_det == 0:
        precision = 1.0
    elif n_tru == 0:
        precision = 0.0
    else:
        near_truth = ndimage.distance_transform_edt(~tru) <= tolerance_px
        precision = float(np.count_nonzero(det & near_truth)) / n_det
    if n_tru == 0:
        recall = float("nan")
    elif n_det == 0:
        recall = 0.0
    else:
        near_det = ndimage.distance_transform_edt(~det) <= tolerance_px
        recall = float(np.count_nonzero(tru & near_det)) / n_tru
    if not np.isfinite(recall):
        f = float("nan")
    else:
        f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"precision": precision, "recall": recall, "f_score": float(f),
            "n_truth_px": n_tru, "n_detected_px": n_det}
