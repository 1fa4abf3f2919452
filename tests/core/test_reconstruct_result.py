"""What the reconstruction returns (em3d_core.reconstruct.result): ReconstructionResult.summary(), the
content of result.json, is JSON-ready and describes the grid, the segments and the settings."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from em3d_core.io import write_json
from em3d_core.reconstruct import STAGES, ReconstructionResult, SegmentResult, reconstruct
from recon_synth import plane_scene, synthetic_camera


@pytest.fixture(scope="module")
def results():
    cam = synthetic_camera((192, 192))
    sc = plane_scene(cam, z0_m=0.8, tilt_rad=np.radians(30), n_s=1.55, rng=np.random.default_rng(3))
    return cam, {m: reconstruct(sc["raw"], cam, method=m) for m in ("paper-text", "paper", "improved")}


def _plain(x, where="summary"):
    """Assert ``x`` holds only JSON's own Python types (no numpy scalars or arrays, str keys)."""
    if isinstance(x, dict):
        for k, v in x.items():
            assert isinstance(k, str), f"{where}: key {k!r}"
            _plain(v, f"{where}.{k}")
    elif isinstance(x, list):
        for i, v in enumerate(x):
            _plain(v, f"{where}[{i}]")
    else:
        assert x is None or type(x) in (str, int, float, bool), f"{where}: {type(x).__name__}"


def _same(a, b):
    """Equality with NaN equal to NaN, and NaN or infinity equal to null (strict JSON has neither:
    result.json holds null for both, e.g. the infinite ``n_s_sigma`` of an undetermined relief fit)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float) and not math.isfinite(a):
        return b is None or (isinstance(b, float) and (a == b or math.isnan(a) and math.isnan(b)))
    return a == b and (type(a) is type(b) or {type(a), type(b)} <= {int, float})


@pytest.mark.parametrize("method, binning", [("paper-text", 1), ("paper", 2), ("improved", 2)])
def test_summary_of_a_reconstruction_is_json_ready_and_describes_it(results, method, binning, tmp_path):
    cam, res = results[0], results[1][method]
    s = res.summary()
    _plain(s)
    assert _same(s, json.loads(json.dumps(s)))                       # Python's json round trip
    write_json(tmp_path / "result.json", s)                          # result.json: strict JSON, NaN as null
    assert _same(s, json.loads((tmp_path / "result.json").read_text()))
    h, w = cam.frame_shape[0] // binning, cam.frame_shape[1] // binning
    assert s["grid"] == {"shape": [h, w], "binning": binning} and res.depth.shape == (h, w)
    assert s["window"] == {"roi": list(cam.sensor.roi)}             # what `em3d score` matches the truth by
    assert s["method"] == method
    assert s["segments"] == [seg.to_dict() for seg in res.segments] and len(s["segments"]) == res.labels.max()
    for d, seg in zip(s["segments"], res.segments):
        assert d["pixels"] == int((res.labels == seg.label).sum())
    assert s["depth_coverage"] == pytest.approx(np.isfinite(res.depth).mean())
    assert s["raw_depth_coverage"] == res.coverage and 0 < res.coverage <= 1
    assert (s["dcd"], s["continuous"]) == (res.dcd, res.continuous)
    assert set(s["timings_s"]) == set(STAGES) | {"total"}
    # (as JSON holds them: a tuple setting such as paper.trim_deg is a list)
    assert s["settings"] == json.loads(json.dumps(dataclasses.asdict(cam.reconstruction.updated(method=method))))


def test_summary_counts_finite_depths_and_carries_segments_of_a_built_result():
    depth = np.full((10, 20), 0.9)
    depth[:, :5] = np.nan                                            # 75 % with a depth
    segs = [SegmentResult(label=1, n_s=1.52, material="cardboard", pixels=150, raw_depth_windows=4,
                          mean_depth_m=0.9),
            SegmentResult(label=2, n_s=float("nan"), material="unknown", pixels=0, n_s_resolved=False)]
    res = ReconstructionResult(depth=depth, confidence=np.zeros((10, 20)), normals=np.zeros((10, 20, 3)),
                               labels=np.zeros((10, 20), np.int32), segments=segs, dcd=12, continuous=True,
                               coverage=0.4, timings_s={"total": 1.5}, maps={"dolp": np.zeros((10, 20))},
                               method="paper", binning=1, settings={"method": "paper"})
    s = res.summary()
    assert s["grid"] == {"shape": [10, 20], "binning": 1}
    assert s["depth_coverage"] == 0.75 and s["raw_depth_coverage"] == 0.4
    assert [d["label"] for d in s["segments"]] == [1, 2]
    assert s["segments"][0] == {"label": 1, "n_s": 1.52, "material": "cardboard", "pixels": 150,
                                "family": "diffuse", "family_score": 0.0, "raw_depth_windows": 4,
                                "mean_depth_m": 0.9, "n_s_resolved": True, "n_s_sigma": s["segments"][0]["n_s_sigma"],
                                "azimuth_resolved": False}
    assert math.isnan(s["segments"][0]["n_s_sigma"]) and math.isnan(s["segments"][1]["n_s"])
    for d, seg in zip(s["segments"], segs):                          # to_dict: the dataclass's fields
        assert _same(SegmentResult(**d).to_dict(), seg.to_dict())
    assert "maps" not in s and "cue" not in s and "camera" not in s  # arrays stay out of result.json
    assert s["window"] is None                                       # no camera, no window known
    _plain(s)
