"""What :func:`em3d_core.reconstruct.reconstruct` returns: per-segment results and the whole frame's."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from em3d_core.camera import Camera
from em3d_core.depth_cue import DepthCue

__all__ = ["STAGES", "ReconstructionResult", "SegmentResult"]


STAGES = ("polarimetry", "depth_cue", "continuity", "completion", "disambiguation", "surface_index",
          "integration", "material")


@dataclass(frozen=True)
class SegmentResult:
    """One reconstructed object: its label in ``labels``, n_s, material guess and size.

    ``azimuth_resolved``: the improved method's joint polarization / cue-depth solve fixed the segment's
    azimuth signs (its claim, scored by ``shape.azimuth_accuracy_claimed``); the paper method's Eq. S21
    choice carries no such test and claims nothing."""

    label: int
    n_s: float
    material: str
    pixels: int
    family: str = "diffuse"
    family_score: float = 0.0
    raw_depth_windows: int = 0
    mean_depth_m: float = float("nan")
    n_s_resolved: bool = True
    n_s_sigma: float = float("nan")      # improved: 1-sigma uncertainty of n_s from the relief fit
    azimuth_resolved: bool = False       # the method claims the segment's azimuth ambiguity resolved

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class ReconstructionResult:
    """Everything :func:`reconstruct` produces.

    Attributes
    ----------
    depth : (h, w) float64, metres, NaN where none (working grid).
    confidence : (h, w) confidence of the nearest depth-cue window (the cepstrum's, or the likelihood
        cue's llr / (llr + llr_threshold)).
    normals : (h, w, 3) unit normals toward the camera (NaN where none).
    labels : (h, w) int32 segments (0 = none).
    segments : per-segment results.
    dcd : int, discontinuity of DoLP (paper's DCD) and ``continuous`` its verdict.
    coverage : share of depth-cue windows with a raw depth (over windows with signal).
    timings_s : seconds per stage (:data:`STAGES`; stages 1-3 overlap, see the module docstring) and
        ``total`` (elapsed).
    maps : intermediate maps for figures (DoLP, AoLP, raw zenith/azimuth, raw depth, GDOLP, completed
        depth, corrected zenith/azimuth).
    method, binning, settings : what produced it.
    cue : the raw :class:`~em3d_core.depth_cue.DepthCue`; camera : the camera used.
    """

    depth: np.ndarray
    confidence: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    segments: list[SegmentResult]
    dcd: int
    continuous: bool
    coverage: float
    timings_s: dict[str, float]
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    method: str = "improved"
    binning: int = 2
    settings: dict[str, Any] = field(default_factory=dict)
    cue: DepthCue | None = None
    camera: Camera | None = None

    def summary(self) -> dict[str, Any]:
        """JSON-ready summary (``result.json``)."""
        return {
            "method": self.method,
            "grid": {"shape": list(self.depth.shape), "binning": self.binning},
            # the sensor window the frame came from (x, y, width, height px): `em3d score` checks it
            "window": None if self.camera is None else {"roi": [int(v) for v in self.camera.sensor.roi]},
            "segments": [s.to_dict() for s in self.segments],
            "dcd": self.dcd,
            "continuous": self.continuous,
            "raw_depth_coverage": self.coverage,
            "depth_coverage": float(np.mean(np.isfinite(self.depth))),
            "timings_s": self.timings_s,
            "settings": _tuples_as_lists(self.settings),
        }



def _tuples_as_lists(x: Any) -> Any:
    """``x`` with every tuple (a setting such as ``paper.trim_deg``) a list, as JSON holds it."""
    if isinstance(x, dict):
        return {k: _tuples_as_lists(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_tuples_as_lists(v) for v in x]
    return x
