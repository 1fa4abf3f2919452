"""Stage 8, material identification: each segment's material from its index n_s
(:mod:`em3d_core.material_id`: the nearest tabulated index within ``material_tolerance``; "unknown"
where the index is undetermined), with the per-segment summary of the whole reconstruction."""
from __future__ import annotations

import numpy as np

from em3d_core.camera import Reconstruction
from em3d_core.material_id import identify_material, load_materials
from em3d_core.reconstruct.result import SegmentResult
from em3d_core.reconstruct.surface_index import SurfaceIndex

__all__ = ["segment_results"]


def segment_results(labels: np.ndarray, depth: np.ndarray, index: SurfaceIndex, windows: dict[int, int],
                    cfg: Reconstruction, azimuth_resolved: frozenset[int] = frozenset()) -> list[SegmentResult]:
    """One :class:`SegmentResult` per segment label 1..max (``windows``: the cue windows each was
    completed from; ``depth``: the final depth, metres; ``azimuth_resolved``: the labels whose azimuth
    the method claims resolved)."""
    table = load_materials(tolerance=cfg.material.material_tolerance)
    out = []
    for k in range(1, int(labels.max()) + 1):
        seg = labels == k
        nk = index.n_s.get(k, float("nan"))
        fam, score = index.families.get(k, ("diffuse", float("nan")))
        zk = depth[seg]
        resolved = k not in index.unresolved
        out.append(SegmentResult(
            label=k, n_s=float(nk), material=identify_material(nk, table) if resolved else "unknown",
            pixels=int(seg.sum()), family=fam, family_score=float(score), raw_depth_windows=windows.get(k, 0),
            n_s_resolved=resolved, n_s_sigma=float(index.sigma.get(k, float("nan"))),
            azimuth_resolved=k in azimuth_resolved,
            mean_depth_m=float(np.nanmean(zk)) if np.isfinite(zk).any() else float("nan")))
    return out
