"""em3d_core.psf_import and the frame folder reader: against analytic two-lobe PSFs of known centre and angle."""
from __future__ import annotations

import numpy as np
import pytest

from em3d_core.errors import InputError
from em3d_core.io import distance_from_name, psf_frame_distances
from em3d_core.psf_import import (ImportSettings, check_rotation, cut_kernel, import_psf_stack, measure_psf,
                                  point_source_intensity, resample_stack, uniform_inverse_depths)


def two_lobes(shape: tuple[int, int], centre: tuple[float, float], angle: float, *, sep: float = 30.0,
              sigma: float = 2.5, total: float = 1.0) -> np.ndarray:
    """Two round Gaussian lobes ``sep`` px apart about ``centre`` (v, u), their axis at ``angle`` from +u
    toward +v, sampled analytically at pixel centres and summing to ``total``."""
    vv, uu = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    dv, du = 0.5 * sep * np.sin(angle), 0.5 * sep * np.cos(angle)
    img = sum(np.exp(-((vv - centre[0] - s * dv) ** 2 + (uu - centre[1] - s * du) ** 2) / (2 * sigma ** 2))
              for s in (-1, 1))
    return total * img / img.sum()


def frame(psf: np.ndarray, *, background: float = 40.0, noise: float = 1.5, seed: int = 0,
          gains: np.ndarray | None = None) -> np.ndarray:
    """uint16 counts: ``psf`` (counts) times the 2x2 sub-lattice ``gains``, plus background and Gaussian noise."""
    img = psf.copy()
    if gains is not None:
        img *= np.tile(gains, (img.shape[0] // 2, img.shape[1] // 2))
    img += background + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 65535).astype(np.uint16)


def corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


SET = ImportSettings(kernel_px=65)


def test_measure_psf_finds_the_lobes_midpoint_and_axis():
    centre, angle = (70.37, 81.71), np.radians(128.3)
    img = two_lobes((150, 170), centre, angle, total=2e6)
    (cv, cu), a, sep, snr, extent = measure_psf(img, 1.0, settings=SET)
    assert abs(cv - centre[0]) < 0.01 and abs(cu - centre[1]) < 0.01
    assert abs(np.degrees(a - angle)) < 0.05
    assert abs(sep - 30.0) < 0.2
    assert 15 < extent < 20 and snr > 1e3


def test_cut_kernel_centres_to_a_subpixel_shift():
    centre, angle = (60.3, 71.8), np.radians(40.0)
    img = two_lobes((130, 140), centre, angle, total=1e5)
    k = cut_kernel(img, centre, 65)
    truth = two_lobes((65, 65), (32.0, 32.0), angle)          # the same PSF, rendered on the kernel's centre
    assert k.shape == (65, 65) and k.sum() == pytest.approx(1.0)
    assert np.abs(k - truth).max() < 1e-3 * truth.max()


def test_balanced_intensity_removes_the_mosaic_and_the_background():
    centre, angle = (64.5, 70.2), np.radians(75.0)
    psf = two_lobes((128, 140), centre, angle, total=3e6)
    gains = np.array([[0.6, 1.3], [1.0, 0.8]])                  # a polarized source behind four polarizers
    raw = frame(psf, gains=gains)
    img, bg, noise, g = point_source_intensity(raw, settings=SET)
    np.testing.assert_allclose(g * gains, np.mean(g * gains), rtol=0.01)    # the gains undo the mosaic
    assert bg == pytest.approx(40.0 * np.mean(g), rel=0.02) and noise == pytest.approx(1.5 * np.mean(g), rel=0.2)
    assert corr(img, psf) > 0.999
    raw_corr = corr(raw.astype(float), psf)
    assert raw_corr < corr(img, psf) - 1e-3                     # the mosaic did imprint on the raw frame


def _frames(depths, angles, *, shape=(128, 128)):
    return [(f"z_{z:.3f}m.png", z, frame(two_lobes(shape, (63.4, 64.7), a, total=3e6), seed=i))
            for i, (z, a) in enumerate(zip(depths, angles))]


def test_import_round_trip_kernels_angles_and_grid():
    depths = np.array([0.5, 0.6, 0.75, 1.0, 1.5])
    angles = 3.0 - 1.2 / depths                               # a - b / z, rad
    res = import_psf_stack(_frames(depths, angles), pixel_pitch_m=3.45e-6, wavelengths_m=np.array([8e-7]),
                           settings=ImportSettings(kernel_px=65, n_depths=9))
    assert res.kernel_px == 65
    np.testing.assert_allclose(res.depths_m, depths)
    np.testing.assert_allclose(res.angles_rad - res.angles_rad[0], angles - angles[0], atol=np.radians(0.1))
    for k, a in zip(res.kernels, angles):
        assert corr(k, two_lobes((65, 65), (32.0, 32.0), a)) > 0.998
    st = res.stack
    assert st.psf.shape == (9, 65, 65) and st.pixel_pitch_m == 3.45e-6
    np.testing.assert_allclose(st.psf.sum(axis=(1, 2)), 1.0)
    inv = 1.0 / st.depths_m
    np.testing.assert_allclose(np.diff(inv), np.diff(inv)[0])     # uniform in 1/z
    assert st.depths_m[0] == 0.5 and st.depths_m[-1] == 1.5
    np.testing.assert_allclose(st.psf[0], res.kernels[0])
    np.testing.assert_allclose(st.psf[-1], res.kernels[-1])


def test_default_kernel_is_the_simulators_or_the_largest_that_fits():
    depths, angles = np.array([0.5, 1.0]), np.array([0.2, 0.9])
    big = [(n, z, frame(two_lobes((200, 210), (101.2, 99.6), a, total=3e6))) for (n, z, _), a in
           zip(_frames(depths, angles), angles)]
    assert import_psf_stack(big, pixel_pitch_m=1e-6, wavelengths_m=np.ones(1)).kernel_px == 129
    small = _frames(depths, angles)                             # centre (63.4, 64.7) in 128 x 128
    assert import_psf_stack(small, pixel_pitch_m=1e-6, wavelengths_m=np.ones(1)).kernel_px == 2 * 61 + 1


def test_resample_is_linear_in_inverse_depth():
    depths = np.array([0.5, 1.0])
    kernels = np.stack([np.eye(3) / 3, np.fliplr(np.eye(3)) / 3])
    grid, psf = resample_stack(depths, kernels, 3)
    np.testing.assert_allclose(grid, [0.5, 1 / 1.5, 1.0])
    np.testing.assert_allclose(psf[1], 0.5 * kernels[0] + 0.5 * kernels[1])
    np.testing.assert_allclose(uniform_inverse_depths(0.5, 2.0, 4), 1 / np.array([2.0, 1.5, 1.0, 0.5]))


def test_check_rotation_names_the_frames_of_a_backward_step():
    depths = np.array([0.5, 0.6, 0.7, 0.8])
    names = ["a.png", "b.png", "c.png", "d.png"]
    ok = np.radians([170.0, 10.0, 30.0, 50.0])                  # wraps through pi: still monotonic
    np.testing.assert_allclose(np.degrees(check_rotation(depths, ok, names, settings=SET)), [170, 190, 210, 230])
    swapped = np.radians([10.0, 50.0, 30.0, 70.0])              # b and c mislabelled
    with pytest.raises(InputError, match=r"turning back.*b\.png.*c\.png") as e:
        check_rotation(depths, swapped, names, settings=SET)
    assert "a.png" not in str(e.value) and "d.png" not in str(e.value)
    with pytest.raises(InputError, match=r"more than 60 deg apart.*a\.png.*b\.png"):
        check_rotation(depths, np.radians([10.0, 80.0, 85.0, 90.0]), names, settings=SET)
    # noise below the tolerance is not a reversal
    check_rotation(depths, np.radians([10.0, 20.0, 19.8, 30.0]), names, settings=SET)


@pytest.mark.parametrize("case, pattern", [
    ("one", "2 or more distances"),
    ("duplicate", "same distance"),
    ("flat", "no point-source image"),
    ("saturated", "clipped"),
    ("kernel", "does not fit"),
    ("cut", "would cut them"),
])
def test_import_rejects_bad_frames(case, pattern):
    frames = _frames([0.5, 0.7, 0.9], [0.2, 0.6, 1.0])
    settings, kw = SET, {}
    if case == "one":
        frames = frames[:1]
    elif case == "duplicate":
        frames[2] = (frames[2][0], 0.7, frames[2][2])
    elif case == "flat":
        frames[1] = (frames[1][0], 0.7, frame(np.zeros((128, 128))))
    elif case == "saturated":
        kw = {"max_count": 4095}
    elif case == "kernel":
        settings = ImportSettings(kernel_px=129)
    elif case == "cut":
        settings = ImportSettings(kernel_px=31)
    with pytest.raises(InputError, match=pattern) as e:
        import_psf_stack(frames, pixel_pitch_m=1e-6, wavelengths_m=np.ones(1), settings=settings, **kw)
    if case in ("flat",):
        assert e.value.path == "z_0.700m.png"


@pytest.mark.parametrize("name, z", [("z_0.650m.png", 0.65), ("650mm.png", 0.65), ("65cm.png", 0.65),
                                     ("Z_1.2M.png", 1.2), ("f2.8_exp10ms_0.5m.png", 0.5), ("frame1.png", None),
                                     ("0.6m_0.7m.png", None), ("z650.png", None)])
def test_distance_from_name(name, z):
    assert distance_from_name(name) == (None if z is None else pytest.approx(z))


def test_frame_distances_from_names_or_csv(tmp_path):
    (tmp_path / "z_0.5m.png").write_bytes(b"")
    (tmp_path / "700mm.png").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("not a frame")
    got = psf_frame_distances(tmp_path)
    assert [(p.name, z) for p, z in got] == [("700mm.png", pytest.approx(0.7)), ("z_0.5m.png", 0.5)]
    (tmp_path / "a.png").write_bytes(b"")
    with pytest.raises(InputError, match="no distance in the file name") as e:
        psf_frame_distances(tmp_path)
    assert e.value.path.endswith("a.png")
    csv = tmp_path / "depths.csv"
    csv.write_text("file,depth_m\na.png,0.61\nz_0.5m.png,0.5\n700mm.png,0.7\n")
    assert {p.name: z for p, z in psf_frame_distances(tmp_path)} == {"a.png": 0.61, "z_0.5m.png": 0.5,
                                                                     "700mm.png": 0.7}
    for text, pattern in [("file,depth\na.png,1\n", "columns file,depth_m"),
                          ("file,depth_m\na.png,0.61\n", "does not list"),
                          ("file,depth_m\nb.png,0.6\n", "no such file 'b.png'"),
                          ("file,depth_m\na.png,-1\nz_0.5m.png,0.5\n700mm.png,0.7\n", "line 2: depth_m"),
                          ("file,depth_m\na.png,x\n", "positive number")]:
        csv.write_text(text)
        with pytest.raises(InputError, match=pattern):
            psf_frame_distances(tmp_path)
    (tmp_path / "other.csv").write_text("")
    with pytest.raises(InputError, match="2 CSV files"):
        psf_frame_distances(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="holds no PNG"):
        psf_frame_distances(empty)
