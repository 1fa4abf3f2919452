"""Stage figures: one readable PNG per stage of a small synthetic result, of the layout's size, drawn
from the maps (not blank), deterministic; maps subsampled exactly (every step-th pixel)."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from em3d_core.reconstruct import ReconstructionResult, SegmentResult
from em3d_core.recon_figures import FIG_H_IN, FIGURES, MAX_SIDE_PX, PANEL_W_IN, STYLE, save_stage_figures, subsample


@pytest.fixture
def result(rng):
    h, w = 48, 64
    v, u = np.mgrid[:h, :w].astype(float)
    depth = 0.8 + 0.002 * u
    depth[:5, :5] = np.nan
    labels = np.where(u < w / 2, 1, 2).astype(np.int32)
    maps = {"dolp": 0.3 * v / h, "aolp": np.pi * u / w, "theta_raw": 0.01 * v, "phi_raw": np.pi * (u / w - 0.5),
            "raw_depth": np.where(rng.random((h, w)) < 0.7, depth, np.nan), "raw_confidence": rng.random((h, w)),
            "gdolp": rng.normal(0, 0.05, (h, w)), "completed_depth": depth, "theta": 0.01 * v, "phi": np.pi * u / w,
            "raw_sigma_pct": rng.random((h, w)), "raw_llr": 20 * rng.random((h, w))}
    segs = [SegmentResult(label=1, n_s=1.49, material="acrylic", pixels=int((labels == 1).sum())),
            SegmentResult(label=2, n_s=1.5, material="unknown", pixels=int((labels == 2).sum()))]
    return ReconstructionResult(depth=depth, confidence=rng.random((h, w)), normals=np.zeros((h, w, 3)),
                                labels=labels, segments=segs, dcd=3, continuous=True, coverage=0.7,
                                timings_s={}, maps=maps)


def test_a_cue_without_sigma_has_no_sigma_figure(result, tmp_path):
    """The cepstrum cue reports no sigma and no null test: their figure is left out, not drawn blank."""
    import dataclasses

    maps = {k: v for k, v in result.maps.items() if k not in ("raw_sigma_pct", "raw_llr")}
    written = save_stage_figures(dataclasses.replace(result, maps=maps), tmp_path / "figures")
    assert [p.name for p in written] == [n for n in FIGURES if n != "3b_cue_sigma.png"]


def test_every_stage_figure_is_a_readable_png_of_the_layout_size(result, tmp_path):
    written = save_stage_figures(result, tmp_path / "figures")
    assert [p.name for p in written] == list(FIGURES)
    dpi = STYLE["savefig.dpi"]
    for path in written:
        n_panels = len(FIGURES[path.name][1])
        with Image.open(path) as im:
            im.verify()
        with Image.open(path) as im:
            assert im.format == "PNG"
            assert im.size == (round(PANEL_W_IN * n_panels * dpi), round(FIG_H_IN * dpi))
            px = np.asarray(im.convert("RGB"))
        # a drawn map, not a blank canvas: many distinct colours
        assert len(np.unique(px.reshape(-1, 3), axis=0)) > 50, path.name


def test_figures_are_deterministic_and_survive_a_missing_map(result, tmp_path):
    a = save_stage_figures(result, tmp_path / "a")
    del result.maps["gdolp"]               # a map a method does not make: that panel is left blank
    b = save_stage_figures(result, tmp_path / "b")
    for pa, pb in zip(a, b):
        same = pa.read_bytes() == pb.read_bytes()
        assert same == (pa.name != "4_continuity.png"), pa.name


def test_subsample_takes_every_step_th_pixel_and_keeps_labels_exact():
    a = np.arange(2048 * 2448).reshape(2048, 2448) % 7
    s = subsample(a)
    step = int(np.ceil(2448 / MAX_SIDE_PX))
    assert max(s.shape) <= MAX_SIDE_PX and s.shape == (int(np.ceil(2048 / step)), int(np.ceil(2448 / step)))
    np.testing.assert_array_equal(s, a[::step, ::step])
    assert set(np.unique(s)) <= set(range(7))
    small = np.ones((40, 30))
    assert subsample(small).shape == (40, 30)


# ------------------------------------------------------------------------------ point-cloud figure
def _plane_cloud(tilt: float = 0.5, n: int = 30):
    """Points of the plane Z = 0.6 + tilt X (metres) seen through an n x n grid of rays."""
    x, y = np.meshgrid(np.linspace(-0.02, 0.02, n), np.linspace(-0.02, 0.02, n))
    z = 0.6 / (1 - tilt * x)                     # the ray (x, y, 1) meets Z = 0.6 + tilt X there
    return np.stack([x * z, y * z, z], axis=-1).reshape(-1, 3)


def test_pointcloud_figure_is_a_drawn_deterministic_png(tmp_path):
    from em3d_core.recon_figures import save_pointcloud_figure

    pts = _plane_cloud()
    with_nan = pts.copy()
    with_nan[::7] = np.nan                       # dropped, not drawn at the origin
    a = save_pointcloud_figure([(pts, "truth"), (with_nan, "recon")], tmp_path / "a.png", title="plane")
    b = save_pointcloud_figure([(pts, "truth"), (with_nan, "recon")], tmp_path / "b.png", title="plane")
    assert a.read_bytes() == b.read_bytes()
    with Image.open(a) as im:
        assert im.format == "PNG" and im.size[0] > 1.5 * im.size[1]     # two panels side by side
        px = np.asarray(im.convert("RGB"))
    assert len(np.unique(px.reshape(-1, 3), axis=0)) > 50          # points coloured by depth, not blank
