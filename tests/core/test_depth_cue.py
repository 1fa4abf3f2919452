"""Diffraction depth cue on textured fronto-parallel planes through a two-lobe DH PSF."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.depth_cue import diffraction_depth, s0_sliding_sum, window_starts
from recon_synth import raw_from_stokes, synthetic_camera, texture, two_lobe_psf, _fftconv
from em3d_core.camera import angle_from_depth


def plane_raw(rng, z, shape=(384, 384), contrast=0.3):
    cam = synthetic_camera(shape)
    s0 = texture(rng, shape, contrast=contrast) if contrast else np.ones(shape)
    s0 = _fftconv(s0, two_lobe_psf(float(angle_from_depth(z, cam.calibration))))
    stokes = np.stack([s0, 0.02 * s0, 0.0 * s0])
    return raw_from_stokes(stokes, cam, rng=rng), cam


@pytest.mark.parametrize("z", [0.5, 0.8, 1.25, 1.8])
def test_textured_plane_depth_within_half_percent(rng, z):
    raw, cam = plane_raw(rng, z)
    cue = diffraction_depth(s0_sliding_sum(raw), cam)
    inner = cue.depth_m[1:-1, 1:-1]       # windows clear of the frame's convolution border
    assert np.isfinite(inner).mean() > 0.6
    assert abs(np.nanmedian(inner) / z - 1) < 0.005
    assert np.nanmax(np.abs(inner / z - 1)) < 0.03


def test_textureless_plane_gives_voids_not_wrong_depths(rng):
    raw, cam = plane_raw(rng, 1.0, contrast=0.0)
    cue = diffraction_depth(s0_sliding_sum(raw), cam)
    assert cue.coverage < 0.1
    wrong = np.abs(cue.depth_m / 1.0 - 1) > 0.02
    assert not np.any(wrong & cue.valid)


def test_sliding_sum_cancels_the_mosaic():
    """A uniform, fully polarized field gives a mosaic with strong period-2 structure; the 2x2 sum is flat."""
    cam = synthetic_camera((64, 64))
    stokes = np.stack([np.ones((64, 64)), 0.8 * np.ones((64, 64)), 0.3 * np.ones((64, 64))])
    raw = raw_from_stokes(stokes, cam).astype(float)
    assert raw.std() > 0.1 * raw.mean()
    s = s0_sliding_sum(raw)
    assert s.std() < 1e-3 * s.mean() + 1.0


def test_window_grid_is_centred():
    st = window_starts(100, 30, 20)
    assert st.tolist() == [5, 25, 45, 65]
    assert window_starts(20, 30, 10).size == 0


@pytest.mark.parametrize("win, stride", [(96, 48), (64, 40)])
def test_window_grid_texture_snr_matches_the_per_patch_statistic(rng, win, stride):
    """The fast window-grid statistic (running sums) equals texture_snr of the extracted patches."""
    from em3d_core.depth_cue import texture_snr, texture_snr_grid

    img = np.rint(4000 * texture(rng, (300, 340), contrast=0.3)).astype(np.float32) + rng.normal(0, 3, (300, 340)).astype(np.float32)
    sv, su = window_starts(img.shape[0], win, stride), window_starts(img.shape[1], win, stride)
    view = np.lib.stride_tricks.sliding_window_view(img, (win, win))
    vv, uu = np.meshgrid(sv, su, indexing="ij")
    ref = texture_snr(view[vv.ravel(), uu.ravel()], gain_e_per_count=0.3, read_noise_e=2.5).reshape(sv.size, su.size)
    got = texture_snr_grid(img, sv, su, win, gain_e_per_count=0.3, read_noise_e=2.5)
    np.testing.assert_allclose(got, ref, rtol=1e-9)


def test_pool_neighbours_is_a_binomial_average_over_the_grid():
    from em3d_core.cepstrum import pool_neighbours

    p = np.zeros((5, 6, 4, 3), np.float32)
    p[2, 3] = 16.0                                   # one cell's spectrum
    out = pool_neighbours(p)
    np.testing.assert_allclose(out[1:4, 2:5, 0, 0], np.outer([1, 2, 1], [1, 2, 1]), rtol=1e-6)
    assert out.sum() == pytest.approx(p.sum())       # weights sum to one (no border involved)
    flat = np.full((3, 3, 4, 3), 2.5, np.float32)     # equal spectra stay what they are, borders included
    np.testing.assert_allclose(pool_neighbours(flat), flat)


@pytest.mark.parametrize("z", [0.6, 1.4])
def test_pooled_cue_keeps_more_windows_of_a_faint_texture(rng, z):
    """Pooling neighbours' spectra (improved method) lowers the periodogram's speckle: on a faint texture
    most single windows are voids, pooled ones give the depth (within 0.5 %)."""
    raw, cam = plane_raw(rng, z, shape=(480, 480), contrast=0.05)      # texture/noise variance ~1
    s0 = s0_sliding_sum(raw)
    alone = diffraction_depth(s0, cam)
    pooled = diffraction_depth(s0, cam, pool=True)
    inner = pooled.depth_m[2:-2, 2:-2]               # pooled estimates clear of the convolution border
    assert pooled.pooled and not alone.pooled
    assert np.isfinite(inner).mean() > 0.95 and np.isfinite(alone.depth_m[2:-2, 2:-2]).mean() < 0.8
    assert abs(np.nanmedian(inner) / z - 1) < 0.005
    assert np.nanmax(np.abs(inner / z - 1)) < 0.015


def test_pooled_cue_of_a_textureless_plane_is_still_void(rng):
    raw, cam = plane_raw(rng, 1.0, contrast=0.0)
    cue = diffraction_depth(s0_sliding_sum(raw), cam, pool=True)
    assert cue.coverage < 0.1
    assert not np.any((np.abs(cue.depth_m - 1.0) > 0.02) & cue.valid)


def test_pooling_in_batches_equals_pooling_the_whole_grid(rng, monkeypatch):
    import em3d_core.depth_cue as dc

    raw, cam = plane_raw(rng, 0.9, shape=(384, 480), contrast=0.1)
    s0 = s0_sliding_sum(raw)
    whole = dc.diffraction_depth(s0, cam, pool=True)
    monkeypatch.setattr(dc, "_CHUNK", 1)              # one row of windows per batch
    rows = dc.diffraction_depth(s0, cam, pool=True)
    np.testing.assert_array_equal(whole.angle_rad, rows.angle_rad)
    np.testing.assert_array_equal(whole.confidence, rows.confidence)


@pytest.mark.parametrize("z", [0.5, 0.8, 1.25, 1.4,
                               pytest.param(1.8, marks=pytest.mark.xfail(strict=True, reason=(
                                   "DOE PSF at 1.8 m: the cepstrum's lobe axis departs from the centroid "
                                   "calibration by 0.5-2.5 % (python -m studies.cue_confidence)")))])
def test_textured_plane_through_the_doe_psf_within_half_percent(psf_stack, z):
    """The same check through the em3d-prototype DOE's simulated PSF (not the two-lobe model) and its
    shipped calibration: the raw cepstrum depth of a textured plane within 0.5 % (measured, seeds 0-2:
    |median error| <= 0.39 % over 0.5-1.4 m; 0.15-0.66 % at 1.8 m)."""
    import dataclasses

    from em3d_core.camera import preset_camera

    cam0 = preset_camera("em3d-prototype")
    cam = dataclasses.replace(cam0, sensor=dataclasses.replace(cam0.sensor, roi=(968, 768, 512, 512)))
    rng = np.random.default_rng(0)
    s0 = _fftconv(texture(rng, (512, 512), contrast=0.3), psf_stack.kernel_at(z))
    raw = raw_from_stokes(np.stack([s0, 0.02 * s0, 0.0 * s0]), cam, rng=rng)
    cue = diffraction_depth(s0_sliding_sum(raw), cam)
    inner = cue.depth_m[1:-1, 1:-1]
    assert np.isfinite(inner).mean() > 0.2
    assert abs(np.nanmedian(inner) / z - 1) < 0.005
