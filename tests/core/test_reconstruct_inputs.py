"""What the reconstruction accepts (em3d_core.reconstruct.inputs): check_frame's one-line rejections of
frames that cannot be reconstructed, and resize_mask's mapping of a user's mask onto the working grid."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from em3d_core.errors import InputError
from em3d_core.reconstruct.inputs import check_frame, resize_mask
from recon_synth import synthetic_camera

SHAPE = (64, 96)          # (rows, cols) of the camera window


@pytest.fixture(scope="module")
def cam():
    return synthetic_camera(SHAPE)


def _frame(rng, lo: int, hi: int, shape=SHAPE, dtype=np.uint16) -> np.ndarray:
    return rng.integers(lo, hi + 1, size=shape).astype(dtype)


def test_a_frame_with_signal_passes(cam, rng):
    check_frame(_frame(rng, 200, 3000), cam)
    check_frame(_frame(rng, 20, 200, dtype=np.uint8), cam)        # a real camera's 8-bit mode


@pytest.mark.parametrize("dark", [0.0, 64.0])
def test_black_frame_is_rejected_above_the_dark_level(cam, rng, dark):
    """Black: the 99.9th percentile within 1 % of the range above the dark level (4095 counts: 41)."""
    sensor = dataclasses.replace(cam.sensor, dark_offset_counts=dark)
    c = dataclasses.replace(cam, sensor=sensor)
    d = int(dark)
    for frame in (np.full(SHAPE, d, np.uint16), _frame(rng, d, d + 30)):
        with pytest.raises(InputError, match="black") as exc:
            check_frame(frame, c, path="shot.png")
        assert str(exc.value).startswith("shot.png: ") and "\n" not in str(exc.value)
    # a dim frame whose brightest pixels stand 60 counts above the dark level is not black
    dim = _frame(rng, d, d + 20)
    dim[::4, ::4][:2] = d + 60
    check_frame(dim, c)


def test_black_8bit_frame_uses_the_8bit_range(cam):
    with pytest.raises(InputError, match="black"):
        check_frame(np.full(SHAPE, 2, np.uint8), cam)            # 2 < 1 % of 255


def test_saturated_frame_is_rejected_beyond_half_the_pixels(cam, rng):
    top = cam.sensor.max_count
    for frame in (np.full(SHAPE, top, np.uint16), np.full(SHAPE, 255, np.uint8)):
        with pytest.raises(InputError, match="saturated") as exc:
            check_frame(frame, cam)
        assert f"at {255 if frame.dtype == np.uint8 else top}" in str(exc.value)
    # more than half of the (every 4th) sampled pixels at the top code: saturated; fewer: accepted
    frame = _frame(rng, 200, 3000)
    most = frame.copy()
    most[:40] = top                      # sampled rows 0, 4, ..., 36: 10 of 16
    with pytest.raises(InputError, match="saturated"):
        check_frame(most, cam)
    some = frame.copy()
    some[:24] = top                      # 6 of 16 sampled rows
    check_frame(some, cam)


def test_camera_without_calibration_is_rejected(cam, rng):
    uncal = dataclasses.replace(cam, calibration=None)
    with pytest.raises(InputError, match="calibration") as exc:
        check_frame(_frame(rng, 200, 3000), uncal)
    assert exc.value.field == "calibration" and "em3d psf" in str(exc.value)


@pytest.mark.parametrize("shape", [(64, 94), (62, 96), (96, 64)])
def test_frame_of_another_shape_is_rejected_naming_both_sizes(cam, rng, shape):
    with pytest.raises(InputError, match="camera window") as exc:
        check_frame(_frame(rng, 200, 3000, shape=shape), cam, path="raw.png")
    msg = str(exc.value)
    assert exc.value.field == "sensor.roi"
    assert f"{shape[1]}x{shape[0]}" in msg and f"{SHAPE[1]}x{SHAPE[0]}" in msg and msg.startswith("raw.png")


def test_frame_that_is_not_a_2d_mosaic_is_rejected(cam, rng):
    with pytest.raises(InputError, match="2-D"):
        check_frame(_frame(rng, 200, 3000, shape=SHAPE + (3,)), cam)


def test_frame_deeper_than_the_sensor_is_rejected(cam, rng):
    frame = _frame(rng, 200, 3000)
    frame[5, 7] = cam.sensor.max_count + 1
    with pytest.raises(InputError, match="bit depth") as exc:
        check_frame(frame, cam)
    assert exc.value.field == "sensor.bit_depth"


# ----------------------------------------------------------------------------------- resize_mask
@pytest.mark.parametrize("frame_shape, b", [((64, 96), 2), ((65, 97), 2), ((64, 96), 3), ((64, 96), 4)])
def test_frame_mask_takes_the_pixel_at_the_block_offset(frame_shape, b):
    """A frame-resolution mask on the working grid: pixel (i, j) takes frame pixel
    (b i + (b - 1) // 2, b j + (b - 1) // 2) (odd frames: the last partial block is dropped)."""
    h, w = frame_shape[0] // b, frame_shape[1] // b
    mask = np.arange(frame_shape[0] * frame_shape[1], dtype=np.int64).reshape(frame_shape)
    out = resize_mask(mask, (h, w), frame_shape, b)
    assert out.shape == (h, w)
    o = (b - 1) // 2
    want = np.array([[mask[b * i + o, b * j + o] for j in range(w)] for i in range(h)])
    np.testing.assert_array_equal(out, want)


def test_working_grid_mask_is_kept_and_rgb_uses_its_first_channel(rng):
    grid = rng.integers(0, 4, size=(32, 48))
    np.testing.assert_array_equal(resize_mask(grid, (32, 48), (64, 96), 2), grid)
    rgb = np.stack([grid, grid + 10, grid + 20], axis=-1)
    np.testing.assert_array_equal(resize_mask(rgb, (32, 48), (64, 96), 2), grid)
    frame_rgb = np.zeros((64, 96, 3), np.uint8)
    frame_rgb[::2, ::2, 0] = grid
    frame_rgb[..., 1] = 255
    np.testing.assert_array_equal(resize_mask(frame_rgb, (32, 48), (64, 96), 2), grid)


@pytest.mark.parametrize("shape", [(64, 95), (40, 60), (96, 64)])
def test_mask_of_another_size_is_rejected_naming_mask(shape):
    with pytest.raises(InputError, match="--mask") as exc:
        resize_mask(np.ones(shape, np.uint8), (32, 48), (64, 96), 2)
    assert exc.value.field == "--mask"
    assert f"{shape[1]}x{shape[0]}" in str(exc.value) and "96x64" in str(exc.value)
