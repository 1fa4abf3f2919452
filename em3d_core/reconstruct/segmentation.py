"""Stage 3, continuity and segmentation: GDOLP and DCD (:mod:`em3d_core.continuity`, computed beside the
cue in :mod:`em3d_core.reconstruct.polarimetry`), then the segments (:mod:`em3d_core.segmentation`) or
the user's mask.

"paper", "paper-text": cut along the DoLP discontinuities when DCD >= 50. "improved": depth levels of the raw cue
(clusters of continuous depth; where the DoLP says continuous only steps of 3x ``depth_jump_rel``) seed
a watershed on DoLP/log-S0 edges; with the likelihood cue's sigmas the levels are the gaps between its
windows' depths that no noise explains. Segments without any cue window are merged into their
neighbour. :func:`depth_edge_band`: the pixels beside a depth discontinuity whose side the DH blur
hides (left without depth by the pipeline).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from em3d_core.boundaries import mark_pairs, neighbour_pairs
from em3d_core.camera import Camera, Reconstruction
from em3d_core.completion import median_inplace
from em3d_core.continuity import Continuity, block_mean, block_share
from em3d_core.depth_cue import DepthCue
from em3d_core.reconstruct.grid import cell_fractions
from em3d_core.reconstruct.inputs import resize_mask
from em3d_core.runtime import map_parallel
from em3d_core.segmentation import (depth_clusters, depth_levels, relabel_by_size, segment, segments_from_mask,
                                    upsample_nearest, watershed_segments)

__all__ = ["EDGE_SIGMA_PX", "LEVEL_GAP_SIGMAS", "WATERSHED_BLOCK_PX", "Segmentation", "depth_edge_band",
           "depth_markers", "edge_band_half_width", "edge_strength", "merge_segments_without_cue", "segment_frame",
           "watershed_edges"]


#: working grids of more pixels than this (a full frame) are segmented on 2 x 2 blocks: the watershed
#: and its edge map (both single-threaded) at a quarter of the cost
WATERSHED_BLOCK_PX = 300_000


#: a cue with per-window sigmas: two depth levels are apart where no window lies within this many
#: combined sigmas of the gap between them (:func:`em3d_core.segmentation.depth_levels`)
LEVEL_GAP_SIGMAS = 5.0


def _levelled_clusters(cue: DepthCue, jump_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth clusters of a cue with sigmas, each within one depth level (:data:`LEVEL_GAP_SIGMAS`),
    and each cluster's level (index 0: none)."""
    levels = depth_levels(cue.depth_m, cue.sigma_m, k_sigma=LEVEL_GAP_SIGMAS)
    clusters = np.zeros(levels.shape, np.int32)
    cluster_level = [0]
    for lv in range(1, int(levels.max()) + 1):
        comp = depth_clusters(np.where(levels == lv, cue.depth_m, np.nan), rel=jump_rel)
        clusters[comp > 0] = comp[comp > 0] + len(cluster_level) - 1
        cluster_level += [lv] * int(comp.max())
    return clusters, np.array(cluster_level)


def depth_markers(cue: DepthCue, shape: tuple[int, int], b: int, jump_rel: float) -> np.ndarray:
    """Watershed seeds on the working grid from the depth clusters of the raw depth cue.

    Cells whose valid 4-neighbours all belong to their own cluster (interior cells) of clusters with
    at least 2 cells, at a depth level (clusters within ``depth_jump_rel`` of each other) holding at
    least 4 cells and 10 % of the valid cells, each mark a square of half a stride around their centre.

    A cue with per-window sigmas (the likelihood cue) takes its levels from the gaps between its
    windows' depths instead (:func:`em3d_core.segmentation.depth_levels`: no window within
    :data:`LEVEL_GAP_SIGMAS` combined sigmas across the gap), and its clusters within each level: a
    step of 10 cm at 0.6 m is ~16 sigma of its windows, where the relative test (18 % when the DoLP
    says continuous, as it does on every step between parallel faces) bridges it.
    """
    if cue.sigma_m is not None:
        clusters, cluster_level = _levelled_clusters(cue, jump_rel)
    else:
        clusters, cluster_level = depth_clusters(cue.depth_m, rel=jump_rel), None
    counts = np.bincount(clusters.ravel())
    # a cluster seeds a segment only if it is more than a few stray windows (wrong cepstrum peaks
    # next to each other would otherwise cut a continuous surface)
    # (clusters at one depth level -- a wall seen around an object in several pieces -- count together)
    n_cl = counts.size
    med = np.array([np.median(cue.depth_m[clusters == i]) if i and counts[i] else np.nan for i in range(n_cl)])
    if cluster_level is None:
        level_size = np.array([counts[1:][np.abs(med[1:] - med[i]) < jump_rel * med[i]].sum()
                               if i and counts[i] else 0 for i in range(n_cl)])
    else:
        per_level = np.bincount(cluster_level, weights=counts, minlength=cluster_level.max() + 1)
        level_size = np.where(np.arange(n_cl) > 0, per_level[cluster_level], 0)
    big = (counts >= 2) & (level_size >= max(4, int(np.ceil(0.1 * cue.valid.sum()))))
    big[0] = False
    lab = np.where(big[clusters], clusters, 0)
    pad = np.pad(lab, 1, mode="edge")
    interior = lab > 0
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb = pad[1 + dv:1 + dv + lab.shape[0], 1 + du:1 + du + lab.shape[1]]
        interior &= (nb == lab) | (nb == 0)
    markers = np.zeros(shape, np.int32)
    half = max(1, int(cue.stride_px / (4 * b)))
    off = (b - 1) / 2
    for (i, j) in zip(*np.nonzero(interior)):
        ci = int(round((cue.centres_v[i] - off) / b))
        cj = int(round((cue.centres_u[j] - off) / b))
        markers[max(ci - half, 0):ci + half + 1, max(cj - half, 0):cj + half + 1] = lab[i, j]
    # one marker label per depth level: pieces of one surface at one depth do not cut each other
    # (pieces apart in the image still end up as separate connected regions of that label)
    level = np.zeros(n_cl, np.int32)
    order = [i for i in np.argsort(np.nan_to_num(med, nan=np.inf)) if i and big[i]]
    if cluster_level is not None:          # the levels of the gaps, renumbered over the seeding clusters
        seeding = np.unique(cluster_level[order]) if order else np.zeros(0, int)
        for i in order:
            level[i] = int(np.searchsorted(seeding, cluster_level[i])) + 1
        return level[markers]
    current, ref = 0, None
    for i in order:
        if ref is None or med[i] > ref * (1 + jump_rel):
            current += 1
            ref = med[i]
        level[i] = current
    return level[markers]


#: the watershed edge map's Gaussian derivative scale, working-grid pixels (:func:`edge_strength`)
EDGE_SIGMA_PX = 2.0


def edge_strength(dolp: np.ndarray, s0: np.ndarray, signal: np.ndarray, *,
                  sigma_px: float = EDGE_SIGMA_PX) -> np.ndarray:
    """Edge map for the watershed: gradient magnitudes of DoLP and log S0 (Gaussian derivatives of
    ``sigma_px`` grid pixels), each scaled by its median.

    float32 (the DoLP and S0 are float32 data; the map only orders the watershed's flooding). On 2 x 2
    block means ``sigma_px = 1`` gives the smoothing of the working grid's 2 px after the block mean
    (variance 1/4 + 4 working pixels^2 either way); the median scaling removes the factor 2 of the
    coarser derivatives.
    """
    top = 1e-6 * max(float(np.max(s0)), 1e-30)

    def scaled(img: np.ndarray) -> np.ndarray:
        g = ndimage.gaussian_gradient_magnitude(img, sigma_px)
        scale = float(median_inplace(g[signal])) if signal.any() else 1.0
        g /= np.float32(scale if scale > 0 else 1.0)
        return g

    # the two maps on parallel threads (scipy.ndimage and numpy release the GIL)
    g_dolp, g_s0 = map_parallel(lambda make: scaled(make()),
                                [lambda: np.nan_to_num(dolp.astype(np.float32)),
                                 lambda: np.log(np.maximum(s0.astype(np.float32), np.float32(top)))])
    out = np.zeros(dolp.shape, np.float32)
    out += g_dolp
    out += g_s0
    return out


def watershed_edges(dolp: np.ndarray, s0: np.ndarray, signal: np.ndarray) -> np.ndarray:
    """The watershed's edge map (:func:`edge_strength`) on the grid it floods: the working grid, or
    its 2 x 2 blocks where the grid exceeds ``WATERSHED_BLOCK_PX`` (a full frame)."""
    if signal.size <= WATERSHED_BLOCK_PX:
        return edge_strength(dolp, s0, signal)
    return edge_strength(block_mean(dolp, 2), block_mean(s0, 2), block_share(signal, 2) > 0.5, sigma_px=1.0)


def merge_segments_without_cue(labels: np.ndarray, cue: DepthCue, b: int) -> np.ndarray:
    """Give each segment without a valid depth-cue window to the neighbour it borders most.

    Such a segment could not be completed (no absolute depth); its neighbour's depth is the best
    guess, and the DoLP/depth cut that isolated it was then probably spurious.
    """
    lab = labels.copy()
    for _ in range(int(lab.max())):
        n = int(lab.max())
        if n <= 1:
            break
        counts = [int((cue.valid & (cell_fractions(lab == k, cue, b, 0.25) > 0.5)).sum()) for k in range(1, n + 1)]
        empty = [k for k, c in zip(range(1, n + 1), counts) if c == 0]
        if not empty:
            break
        k = empty[0]
        seg = lab == k
        ring = ndimage.binary_dilation(seg, iterations=2) & ~seg & (lab > 0)
        if ring.any():
            lab[seg] = np.bincount(lab[ring]).argmax()
        else:
            lab[seg] = 0
        lab = relabel_by_size(lab, 1)
    return lab



@dataclass
class Segmentation:
    """Stage 3's result on the working grid.

    labels : (h, w) int32 segments, 1 = largest (0 = none); regions : per segment (label k at index
    k - 1) the (gv, gu) bool cue cells of the windows centred on it.
    """

    labels: np.ndarray
    regions: list[np.ndarray]

    @property
    def count(self) -> int:
        return len(self.regions)


def segment_frame(signal: np.ndarray, dolp: np.ndarray, s0: np.ndarray, continuity: Continuity, factor: int,
                  cue: DepthCue, camera: Camera, b: int, cfg: Reconstruction, *, improved: bool,
                  mask: np.ndarray | None = None, edges: np.ndarray | None = None) -> Segmentation:
    """Segments of the working grid (stage 3).

    ``signal``: pixels with signal; ``continuity``: the DoLP continuity test at ``factor`` working
    pixels per block; ``mask``: the user's segmentation (frame or working-grid resolution) instead of
    the automatic one; ``edges``: :func:`watershed_edges` if already built (the improved method builds it
    beside the cue). The DoLP says continuous (the paper's test): only a strong depth step (3x
    ``depth_jump_rel``) may still cut.
    """
    shape = signal.shape
    jump = cfg.segmentation.depth_jump_rel * (3.0 if continuity.continuous else 1.0)
    markers = depth_markers(cue, shape, b, jump) if (improved and mask is None) else None
    if mask is not None:
        labels = segments_from_mask(resize_mask(mask, shape, camera.frame_shape, b), min_px=1)
        labels = np.where(signal, labels, 0).astype(np.int32)
    elif markers is not None and markers.max() > 1:
        edges = edges if edges is not None else watershed_edges(dolp, s0, signal)
        if signal.size > WATERSHED_BLOCK_PX:   # a full frame: the watershed on 2x2 blocks, labels repeated back
            if not continuity.continuous:
                edges = edges + block_mean(upsample_nearest(continuity.discontinuity, factor, shape), 2)
            mk = markers[::2, ::2]
            lab2 = watershed_segments(mk, edges, block_share(signal, 2) > 0.5,
                                      min_px=max(1, cfg.segmentation.min_segment_px // 4))
            labels = np.where(signal, upsample_nearest(lab2, 2, shape), 0).astype(np.int32)
        else:
            if not continuity.continuous:
                edges = edges + upsample_nearest(continuity.discontinuity, factor, shape)
            labels = watershed_segments(markers, edges, signal, min_px=cfg.segmentation.min_segment_px)
    elif continuity.continuous:
        labels = segment(signal, np.zeros(shape, bool), min_px=cfg.segmentation.min_segment_px)
    else:
        barrier = upsample_nearest(continuity.discontinuity, factor, shape)
        labels = segment(signal, barrier, min_px=cfg.segmentation.min_segment_px, regrow_px=factor)
    if mask is None:
        labels = merge_segments_without_cue(labels, cue, b)
    # each segment's cue cells: windows centred in it
    regions = [cell_fractions(labels == k, cue, b, 0.25) > 0.5 for k in range(1, int(labels.max()) + 1)]
    return Segmentation(labels, regions)


def edge_band_half_width(lobe_separation_px: float, b: int) -> float:
    """Half width (working-grid pixels) of :func:`depth_edge_band`: the DH PSF draws every edge twice,
    half its lobe separation (sensor pixels) to either side, and the watershed's edge map blurs each
    copy by its own scale (:data:`EDGE_SIGMA_PX`, two of them)."""
    return 0.5 * float(lobe_separation_px) / b + 2.0 * EDGE_SIGMA_PX


def depth_edge_band(seg: Segmentation, completed: np.ndarray, cue: DepthCue, half_width_px: float) -> np.ndarray:
    """Pixels whose side of a depth discontinuity the frame cannot tell: within ``half_width_px`` working
    pixels (:func:`edge_band_half_width`) of a boundary between two segments whose completed depths
    there differ by more than :data:`LEVEL_GAP_SIGMAS` combined sigmas of their windows (each
    segment's median relative sigma over the valid windows centred on it).

    The DH PSF draws every edge twice, half its lobe separation to either side, in S0, DoLP and AoLP
    alike: the watershed places the boundary on either copy (on S13b's step, 0-9 working pixels off
    along the edge, against half a lobe separation of 8.4), and a pixel given to the wrong side takes
    the other side's depth. The band is left without depth rather than given a wrong one. Needs the
    cue's sigmas; (h, w) bool.
    """
    labels = seg.labels
    band = np.zeros(labels.shape, bool)
    if cue.sigma_m is None or seg.count < 2 or half_width_px <= 0:
        return band
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = cue.sigma_m / cue.raw_depth_m
        logz = np.log(completed)
    sig = np.full(seg.count + 1, np.nan)
    for k, cells in enumerate(seg.regions, start=1):
        vals = rel[cells & cue.valid]
        sig[k] = float(np.median(vals)) if vals.size else np.nan
    edge = np.zeros(labels.shape, bool)
    for axis in (0, 1):                      # both pixels of every 4-neighbour pair across such a step
        la, lb = neighbour_pairs(labels, axis)
        za, zb = neighbour_pairs(logz, axis)
        with np.errstate(invalid="ignore"):
            gap = np.abs(za - zb) > LEVEL_GAP_SIGMAS * np.hypot(sig[la], sig[lb])
        edge |= mark_pairs((la > 0) & (lb > 0) & (la != lb) & gap, axis, labels.shape)
    if not edge.any():
        return band
    return (ndimage.distance_transform_edt(~edge) <= half_width_px) & (labels > 0)
