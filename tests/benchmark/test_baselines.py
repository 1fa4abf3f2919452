"""The DH-only raw baseline spreads each sub-image's depth over the pixels nearest its centre."""
from __future__ import annotations

import numpy as np
import pytest

from benchmark.baselines import METHODS, nearest_cell_map


def test_nearest_cell_map_by_hand():
    cells = np.array([[1.0, 2.0], [3.0, np.nan]])
    out = nearest_cell_map(cells, np.array([2.0, 6.0]), np.array([1.5, 5.5]), (8, 8))
    assert out.shape == (8, 8)
    assert (out[:5, :4] == 1.0).all() and (out[:5, 4:] == 2.0).all()   # rows 0-4 nearer 2 than 6 (4: tie)
    assert (out[5:, :4] == 3.0).all() and np.isnan(out[5:, 4:]).all()
    single = nearest_cell_map(np.array([[0.7]]), np.array([10.0]), np.array([10.0]), (3, 4))
    assert (single == 0.7).all()
    assert np.isnan(nearest_cell_map(np.zeros((0, 0)), np.zeros(0), np.zeros(0), (2, 2))).all()


def test_method_names_are_the_reports():
    from benchmark.figures import METHOD_LABELS
    assert set(METHODS) == set(METHOD_LABELS)


def _plane_truth(shape=(30, 40)):
    from em3d_core.metrics import Truth

    u = np.arange(shape[1])[None, :] * np.ones(shape)
    z = 0.7 + 2e-4 * u                                   # a plane receding along u: 7.8 mm of relief
    n = np.zeros(shape + (3,))
    n[..., 0], n[..., 2] = 2e-4 / 1e-3, -1.0           # (any non-frontal normal; not scored here)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    ids = np.zeros(shape, int)
    return Truth(z=z, normals=n, object_id=ids, mask=np.ones(shape, bool),
                 objects=[{"id": 0, "name": "plane", "material": "inline", "ior": 1.5, "score": True}])


def test_the_oracle_flat_plane_has_the_true_level_and_no_shape():
    from em3d_core.metrics import Recon, score_arrays

    from benchmark.baselines import beats_flat, flat_recon, flat_true_level

    t = _plane_truth()
    oracle = flat_true_level(t, t.z.shape)
    assert oracle.info["level_m"] == pytest.approx(float(t.z.mean()))
    assert np.all(oracle.recon.normals == [0.0, 0.0, -1.0])
    m = {"flat_true_level": score_arrays(oracle.recon, t),
         "perfect_shape": score_arrays(Recon(z=t.z + 0.02, normals=t.normals), t),      # 2 cm off, right shape
         "flat_cue_level": score_arrays(flat_recon(0.69, t.z.shape), t),
         "nothing": score_arrays(flat_recon(float("nan"), t.z.shape), t)}
    assert m["flat_true_level"]["shape"]["relief_error_mm"] == pytest.approx(np.std(t.z) * 1e3)
    # the headline number prefers the flat oracle; the relief error does not
    assert (m["flat_true_level"]["depth"]["normalized_error"] < m["perfect_shape"]["depth"]["normalized_error"])
    assert beats_flat(m) == {"flat_true_level": 0.0, "perfect_shape": 1.0, "flat_cue_level": 0.0, "nothing": 0.0}
    assert beats_flat({k: v for k, v in m.items() if k != "flat_true_level"}) == {}
