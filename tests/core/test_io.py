"""File I/O: EXR and PNG round trips, atomic writes, refusal to overwrite, raw-frame checks, file modes."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from em3d_core.errors import InputError, OutputExistsError
from em3d_core.io import (EXR_COMPRESSIONS, atomic_path, prepare_out_dir, read_exr, read_exr_attributes, read_image,
                          read_json, read_raw, write_exr, write_json, write_raw_png)


def test_exr_round_trip_keeps_float32_bits(tmp_path, rng):
    chans = {"Z": rng.uniform(0.5, 1.8, (6, 8)).astype(np.float32), "N.X": rng.normal(size=(6, 8)).astype(np.float32)}
    chans["Z"][0, 0] = np.nan
    write_exr(tmp_path / "t.exr", chans, attributes={"em3d_settings": '{"seed": 3}'})
    back = read_exr(tmp_path / "t.exr", required=("Z", "N.X"))
    for k, v in chans.items():
        np.testing.assert_array_equal(back[k], v)
    assert read_exr_attributes(tmp_path / "t.exr")["em3d_settings"] == '{"seed": 3}'
    with pytest.raises(InputError, match="missing channel"):
        read_exr(tmp_path / "t.exr", required=("S0",))


def test_raw_png_round_trip_and_determinism(tmp_path, rng):
    raw = rng.integers(0, 4096, (8, 10), dtype=np.uint16)
    write_raw_png(tmp_path / "a.png", raw)
    write_raw_png(tmp_path / "b.png", raw)
    np.testing.assert_array_equal(read_raw(tmp_path / "a.png"), raw)
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


@pytest.mark.filterwarnings("ignore:The legacy `DICOM` plugin:DeprecationWarning")   # imageio probing text.png
def test_raw_checks(tmp_path):
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "odd.png", np.zeros((7, 8), np.uint16))
    with pytest.raises(InputError, match="even"):
        read_raw(tmp_path / "odd.png")
    iio.imwrite(tmp_path / "rgb.png", np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="colour"):
        read_raw(tmp_path / "rgb.png")
    nan = np.zeros((8, 8), np.float32)
    nan[2, 2] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    with pytest.raises(InputError, match="NaN"):
        read_raw(tmp_path / "nan.npy")
    with pytest.raises(InputError, match="no such file"):
        read_raw(tmp_path / "absent.png")
    (tmp_path / "text.png").write_text("not an image")
    (tmp_path / "cut.png").write_bytes(_png_bytes(tmp_path)[:60])
    for name in ("text.png", "cut.png"):
        with pytest.raises(InputError, match="cannot read image") as err:
            read_raw(tmp_path / name)
        assert len(str(err.value).splitlines()) == 1, str(err.value)


def _png_bytes(tmp_path) -> bytes:
    write_raw_png(tmp_path / "whole.png", np.arange(64 * 64, dtype=np.uint16).reshape(64, 64))
    return (tmp_path / "whole.png").read_bytes()


def test_atomic_path_leaves_target_untouched_on_error(tmp_path):
    target = tmp_path / "keep.json"
    write_json(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("boom")
    assert read_json(target) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.json"]


def test_prepare_out_dir_refuses_overwrite(tmp_path):
    (tmp_path / "depth.exr").write_text("user data")
    with pytest.raises(OutputExistsError, match="--force"):
        prepare_out_dir(tmp_path, ["depth.exr", "result.json"], force=False)
    assert (tmp_path / "depth.exr").read_text() == "user data"
    prepare_out_dir(tmp_path, ["depth.exr"], force=True)


def test_json_nan_becomes_null(tmp_path):
    write_json(tmp_path / "m.json", {"x": float("nan"), "y": np.float32(2.5), "z": np.arange(2)})
    assert read_json(tmp_path / "m.json") == {"x": None, "y": 2.5, "z": [0, 1]}


@pytest.mark.parametrize("compression", list(EXR_COMPRESSIONS))
def test_exr_every_compression_keeps_float32_bits(tmp_path, rng, compression):
    """Every compression is lossless: the bits read back, NaN, infinities, signed zero and denormals too."""
    z = rng.uniform(0.5, 1.8, (37, 53)).astype(np.float32)
    z[rng.random(z.shape) < 0.2] = np.nan
    z[0, :4] = [np.inf, -np.inf, -0.0, np.float32(1e-42)]
    chans = {"Z": z, "N.X": rng.normal(size=z.shape).astype(np.float32), "segment": np.ones(z.shape, np.float32)}
    write_exr(tmp_path / "t.exr", chans, compression=compression)
    back = read_exr(tmp_path / "t.exr")
    for k, v in chans.items():
        np.testing.assert_array_equal(back[k].view(np.uint32), v.view(np.uint32))
    with pytest.raises(ValueError, match="compression"):
        write_exr(tmp_path / "u.exr", chans, compression="dwaa")        # lossy: refused


@pytest.mark.parametrize("dtype, top", [(np.uint16, 4095), (np.uint16, 65535), (np.uint8, 255)])
def test_png_read_is_the_array_imageio_reads(tmp_path, rng, dtype, top):
    """The direct Pillow decode gives imageio's array, dtype included (the reader before it)."""
    import imageio.v3 as iio

    raw = rng.integers(0, top + 1, (24, 34), dtype=dtype)
    iio.imwrite(tmp_path / "f.png", raw)
    old = iio.imread(tmp_path / "f.png")
    new = read_raw(tmp_path / "f.png")
    assert new.dtype == old.dtype == dtype
    np.testing.assert_array_equal(new, old)
    np.testing.assert_array_equal(new, raw)
    iio.imwrite(tmp_path / "rgb.png", rng.integers(0, 256, (8, 6, 3), dtype=np.uint8))  # not a raw frame:
    np.testing.assert_array_equal(read_image(tmp_path / "rgb.png"), iio.imread(tmp_path / "rgb.png"))


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_written_files_honour_the_umask(tmp_path, rng, umask):
    from em3d_core.pointcloud import write_ply

    old = os.umask(umask)
    try:
        write_json(tmp_path / "a.json", {"a": 1})
        write_raw_png(tmp_path / "r.png", rng.integers(0, 4096, (4, 6), dtype=np.uint16))
        write_exr(tmp_path / "d.exr", {"Z": np.ones((4, 6), np.float32)})
        write_ply(tmp_path / "c.ply", np.ones((3, 3)))
        with atomic_path(tmp_path / "f.txt") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(old)
    for name in ("a.json", "r.png", "d.exr", "c.ply", "f.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "c.ply", "d.exr", "f.txt", "r.png"]
