"""Writing a reconstruction (em3d_core.reconstruct.output.save_result): what is read back is what was
reconstructed, and nothing the user has is overwritten or half-written."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from em3d_core.errors import InputError, OutputExistsError
from em3d_core.io import read_exr, read_exr_attributes
from em3d_core.reconstruct import OUTPUT_FILES, reconstruct, save_result
from recon_synth import plane_scene, synthetic_camera

WRITTEN = {"depth.exr", "normals.exr", "result.json", "timings.json", "pointcloud.ply", "cue.npz"}   # without the figures


@pytest.fixture(scope="module")
def result():
    """A real (improved, 2 x 2 binned) reconstruction of a tilted plane, with a quarter of its depths
    and a band of normals removed so that the outputs must place NaNs."""
    cam = synthetic_camera((192, 192))
    sc = plane_scene(cam, z0_m=0.8, tilt_rad=np.radians(30), n_s=1.55, rng=np.random.default_rng(3))
    res = reconstruct(sc["raw"], cam, method="improved")
    assert res.binning == 2 and np.isfinite(res.depth).all()
    depth = res.depth.copy()
    depth[:, : depth.shape[1] // 4] = np.nan
    normals = res.normals.copy()
    normals[:5] = np.nan
    return dataclasses.replace(res, depth=depth, normals=normals)


def _ply(path):
    """(header lines, (N, k) float32 body) of a binary little-endian PLY."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = int(next(line for line in header if line.startswith("element vertex")).split()[-1])
    cols = sum(line.startswith("property float") for line in header)
    assert "format binary_little_endian 1.0" in header
    return header, np.frombuffer(data[end:], dtype="<f4").reshape(n, cols)


def _snapshot(d):
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(d.iterdir())}


def test_outputs_read_back_as_the_result(result, tmp_path):
    out = tmp_path / "out"
    summary = save_result(result, out, figures=False, extra={"source": "plane.png"})
    assert {p.name for p in out.iterdir()} == WRITTEN             # no temporaries left beside them
    # EXR: float32 channels, the result's values bit for bit (NaN where it has none)
    d = read_exr(out / "depth.exr", required=("Z", "confidence", "segment"))
    np.testing.assert_array_equal(d["Z"], result.depth.astype(np.float32))
    assert np.isnan(d["Z"]).sum() == np.isnan(result.depth).sum() > 0
    np.testing.assert_array_equal(d["confidence"], result.confidence.astype(np.float32))
    np.testing.assert_array_equal(d["segment"], result.labels.astype(np.float32))
    n = read_exr(out / "normals.exr", required=("N.X", "N.Y", "N.Z"))
    for i, c in enumerate("XYZ"):
        np.testing.assert_array_equal(n[f"N.{c}"], result.normals[..., i].astype(np.float32))
    # the cue's windows: one entry per window, the cue's own values
    with np.load(out / "cue.npz") as c:
        cue = result.cue
        assert c["depth_m"].shape == (cue.depth_m.size,) and str(c["estimator"]) == cue.estimator
        np.testing.assert_array_equal(c["depth_m"], cue.depth_m.ravel())
        np.testing.assert_array_equal(c["valid"], np.isfinite(c["depth_m"]))
        np.testing.assert_array_equal(np.unique(c["v_px"]), cue.centres_v)
        np.testing.assert_array_equal(np.unique(c["u_px"]), cue.centres_u)
        assert {"sigma_m", "llr", "texture_snr"} <= set(c.files)
    attrs = read_exr_attributes(out / "depth.exr")
    assert attrs["em3d_method"] == "improved" and attrs["em3d_binning"] == "2"
    assert json.loads(attrs["em3d_settings"]) == json.loads(json.dumps(result.settings))
    # point cloud: one point per finite depth, P = Z (x, y, 1) at the working-grid pixel centres
    header, body = _ply(out / "pointcloud.ply")
    ok = np.isfinite(result.depth)
    assert body.shape == (ok.sum(), 6)
    assert any(line.startswith("comment") and "metres" in line for line in header)
    cam, b = result.camera, result.binning
    (cu, cv), f = cam.principal_point_px, cam.focal_px
    i, j = np.nonzero(ok)
    z = result.depth[ok]
    want = np.stack([(b * j + (b - 1) / 2 - cu) / f * z, (b * i + (b - 1) / 2 - cv) / f * z, z], axis=1)
    np.testing.assert_allclose(body[:, :3], want, rtol=2e-7)
    np.testing.assert_array_equal(body[:, 3:], np.nan_to_num(result.normals[ok]).astype(np.float32))
    # result.json: the summary (NaN as null) and the extra keys
    js = json.loads((out / "result.json").read_text())
    assert js["grid"] == {"shape": list(result.depth.shape), "binning": 2}
    assert js["source"] == "plane.png" and summary["source"] == "plane.png"
    assert js["depth_coverage"] == pytest.approx(0.75) and js["method"] == "improved"
    assert [(s["label"], s["pixels"], s["material"]) for s in js["segments"]] == \
        [(s.label, s.pixels, s.material) for s in result.segments]
    # the wall-clock seconds in timings.json, not in result.json (which is the same bytes run after run)
    assert "timings_s" not in js and summary["timings_s"] == result.timings_s
    assert json.loads((out / "timings.json").read_text())["timings_s"] == pytest.approx(result.timings_s)
    assert js["settings"] == json.loads(json.dumps(result.settings))


def test_existing_outputs_are_refused_untouched_without_force(result, tmp_path):
    out = tmp_path / "out"
    save_result(result, out, figures=False)
    (out / "notes.txt").write_text("the user's")
    before = _snapshot(out)
    with pytest.raises(OutputExistsError, match="--force") as exc:
        save_result(result, out, figures=False)
    assert isinstance(exc.value, InputError)
    assert all(name in str(exc.value) for name in WRITTEN)
    assert _snapshot(out) == before                                # not one byte, not one file more
    # with force: rewritten (a changed result reads back changed), the user's other file kept
    changed = dataclasses.replace(result, depth=result.depth * 2)
    save_result(changed, out, force=True, figures=False)
    np.testing.assert_array_equal(read_exr(out / "depth.exr")["Z"], changed.depth.astype(np.float32))
    assert (out / "notes.txt").read_text() == "the user's"
    assert {p.name for p in out.iterdir()} == WRITTEN | {"notes.txt"}


@pytest.mark.parametrize("name", sorted(set(OUTPUT_FILES)))
def test_any_one_existing_output_blocks_every_write(result, tmp_path, name):
    """One output of an earlier run (or a user's file of that name) is enough to refuse, before
    anything is written."""
    out = tmp_path / "out"
    out.mkdir()
    if name == "figures":
        (out / name).mkdir()
    else:
        (out / name).write_text("mine")
    before = _snapshot(out) if name != "figures" else None
    with pytest.raises(OutputExistsError, match=name):
        save_result(result, out, figures=False)
    assert [p.name for p in out.iterdir()] == [name]
    if before is not None:
        assert _snapshot(out) == before


def test_an_output_path_that_is_a_file_is_refused(result, tmp_path):
    path = tmp_path / "out"
    path.write_text("a file")
    with pytest.raises(InputError, match="not a directory"):
        save_result(result, path, force=True, figures=False)
    assert path.read_text() == "a file"


def test_a_result_without_camera_writes_nothing(result, tmp_path):
    with pytest.raises(ValueError, match="camera"):
        save_result(dataclasses.replace(result, camera=None), tmp_path / "out", figures=False)
    assert not (tmp_path / "out").exists()


def test_a_failed_write_leaves_no_temporaries_and_no_result_json(result, tmp_path, monkeypatch):
    """Each file is written atomically and result.json last, once the others are complete: a run that
    fails part way leaves no partial file and never looks finished."""
    import em3d_core.pointcloud

    def broken(*args, **kwargs):              # fails inside the point cloud's atomic write
        raise OSError("disk full")

    monkeypatch.setattr(em3d_core.pointcloud, "ply_header", broken)
    out = tmp_path / "out"
    with pytest.raises(OSError, match="disk full"):
        save_result(result, out, figures=False)
    names = {p.name for p in out.iterdir()}
    assert "result.json" not in names and "pointcloud.ply" not in names
    assert not [n for n in names if n.startswith(".")]                # the temporary is gone
    assert names <= WRITTEN
