"""Stage 8, material identification (em3d_core.reconstruct.material): one SegmentResult per label, its
material named from the library within the tolerance, "unknown" where the index is unresolved."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.camera import Reconstruction
from em3d_core.material_id import load_materials
from em3d_core.reconstruct.material import segment_results
from em3d_core.reconstruct.surface_index import SurfaceIndex


@pytest.fixture(scope="module")
def isolated():
    """The library material farthest in index from every other one (the tests' n_s stay clear of the rest)."""
    table = load_materials()
    gap = {m: min(abs(m.ior - o.ior) for o in table if o is not m) for m in table}
    m = max(gap, key=gap.get)
    assert gap[m] > 0.15
    return m


def _index(n_s, unresolved=(), families=None, sigma=None, shape=(4, 4)):
    nan = np.full(shape, np.nan)
    return SurfaceIndex(n_s=n_s, sigma=sigma or {}, unresolved=set(unresolved), families=families or {},
                        theta=nan, phi=nan, normals=np.full(shape + (3,), np.nan))


def test_segments_name_their_material_and_sizes(rng, isolated):
    ior = isolated.ior
    h, w = 30, 40
    labels = np.zeros((h, w), np.int32)
    labels[:10, :10] = 1                         # 100 px
    labels[12:20, :25] = 2                       # 200 px
    labels[22:30, 5:35] = 3                      # 240 px
    labels[:10, 30:36] = 5                       # 60 px; label 4 has no pixels
    depth = rng.uniform(0.5, 1.5, (h, w))
    depth[labels == 2] = np.nan                  # no depth at all
    depth[:3, :10] = np.nan                      # segment 1: the mean over its finite pixels
    index = _index({1: ior + 0.02, 2: ior - 0.05, 3: ior, 5: ior},
                   unresolved={3}, families={1: ("specular", -0.4)}, sigma={1: 0.004})
    cfg = Reconstruction()
    assert cfg.material.material_tolerance == pytest.approx(0.03)
    out = segment_results(labels, depth, index, {1: 7, 3: 2}, cfg)
    assert [s.label for s in out] == [1, 2, 3, 4, 5]
    s1, s2, s3, s4, s5 = out
    # within the tolerance: named; beyond it: unknown; unresolved: unknown whatever the index
    assert s1.material == isolated.name and s1.n_s == ior + 0.02 and s1.n_s_resolved
    assert s2.material == "unknown" and s2.n_s_resolved
    assert s3.material == "unknown" and not s3.n_s_resolved and s3.n_s == ior
    assert s5.material == isolated.name
    # no index at all (a segment without an azimuth): NaN, unknown
    assert np.isnan(s4.n_s) and s4.material == "unknown"
    assert [s.pixels for s in out] == [100, 200, 240, 0, 60]
    assert s1.mean_depth_m == pytest.approx(depth[3:10, :10].mean(), rel=1e-12)
    assert s3.mean_depth_m == pytest.approx(depth[22:30, 5:35].mean(), rel=1e-12)
    assert np.isnan(s2.mean_depth_m) and np.isnan(s4.mean_depth_m)
    assert [s.raw_depth_windows for s in out] == [7, 0, 2, 0, 0]
    assert (s1.family, s1.family_score, s1.n_s_sigma) == ("specular", -0.4, 0.004)
    assert s2.family == "diffuse" and np.isnan(s2.family_score) and np.isnan(s2.n_s_sigma)
    for s in out:
        assert isinstance(s.n_s, float) and isinstance(s.pixels, int) and isinstance(s.mean_depth_m, float)


@pytest.mark.parametrize("tolerance, named", [(0.03, False), (0.06, True)])
def test_the_tolerance_setting_decides(isolated, tolerance, named):
    labels = np.ones((4, 4), np.int32)
    cfg = Reconstruction().updated(material_tolerance=tolerance)
    (s,) = segment_results(labels, np.ones((4, 4)), _index({1: isolated.ior + 0.045}), {}, cfg)
    assert s.material == (isolated.name if named else "unknown")


def test_no_segments_no_results():
    assert segment_results(np.zeros((4, 4), np.int32), np.ones((4, 4)), _index({}), {}, Reconstruction()) == []
