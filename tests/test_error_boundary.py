"""The error boundary of ``em3d``: a user's mistake is one line and exit status 2, naming the file (and
the field); anything else is a bug, reported in one line that points to a log file holding the
traceback, exit status 1; an interrupt is one line and exit status 130, no traceback."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from em3d_core.cli import main
from em3d_core.errors import InputError
from em3d_core.io import prepare_out_dir, read_json, read_toml, write_exr, write_json

#: a TOML file's first bytes that are not UTF-8 (a Latin-1 "é" in a comment, then a table)
BAD_BYTES = b"# r\xe9glage\n[sensor]\n"


def _one_error_line(res, *names: str) -> str:
    """The single stderr line of a refused command, checked to name each of ``names``."""
    assert res.exit_code == 2, (res.exit_code, res.output)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("em3d: error: "), res.stderr
    assert "Traceback" not in res.output
    for n in names:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _camera_and_frame(d: Path) -> tuple[Path, Path]:
    """A valid camera file (the preset) and a raw frame of its shape (noise, not black or saturated)."""
    from em3d_core.camera import preset_camera
    from em3d_core.io import write_raw_png

    cam = d / "camera.toml"
    cam.write_text(CliRunner().invoke(main, ["camera"]).output)
    shape = preset_camera("em3d-prototype").frame_shape
    write_raw_png(d / "raw.png", np.random.default_rng(0).integers(100, 3000, shape).astype(np.uint16))
    return cam, d / "raw.png"


# ------------------------------------------------------------------------------------------ decoding
def test_readers_name_a_file_that_is_not_utf8(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(BAD_BYTES)
    with pytest.raises(InputError, match=r"bad.toml: not UTF-8 text \(byte 0xe9 at offset 3\)"):
        read_toml(bad)
    (tmp_path / "bad.json").write_bytes(b'{"a": "\xff"}')
    with pytest.raises(InputError, match="bad.json: not UTF-8"):
        read_json(tmp_path / "bad.json")
    with pytest.raises(InputError, match="cannot read"):      # a folder where a file is expected
        read_toml(tmp_path)


@pytest.mark.parametrize("command", ["reconstruct", "polarimetry"])
def test_a_camera_file_that_is_not_utf8_is_one_line(tmp_path, command):
    _, raw = _camera_and_frame(tmp_path)
    (tmp_path / "cam.toml").write_bytes(BAD_BYTES)
    res = CliRunner().invoke(main, [command, str(raw), "--camera", str(tmp_path / "cam.toml"),
                                    "--out", str(tmp_path / "out")])
    _one_error_line(res, "cam.toml", "not UTF-8")
    assert not (tmp_path / "out").exists()


def test_a_scene_and_a_dataset_config_that_are_not_utf8_are_one_line(tmp_path):
    (tmp_path / "scene.toml").write_bytes(BAD_BYTES)
    res = CliRunner().invoke(main, ["simulate", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "s")])
    _one_error_line(res, "scene.toml", "not UTF-8")
    res = CliRunner().invoke(main, ["dataset", "generate", str(tmp_path / "scene.toml"),
                                    "--out", str(tmp_path / "ds")])
    _one_error_line(res, "scene.toml", "not UTF-8")
    assert not (tmp_path / "s").exists() and not (tmp_path / "ds").exists()


def test_a_gates_file_that_is_not_utf8_is_an_input_error(tmp_path):
    from benchmark.gates import load_gates

    (tmp_path / "gates.toml").write_bytes(BAD_BYTES)
    with pytest.raises(InputError, match="gates.toml: not UTF-8"):
        load_gates("quick", path=tmp_path / "gates.toml")


def test_a_manifest_line_that_is_not_utf8_is_one_line(tmp_path):
    """A torn line (a kill mid-append) is ASCII, since records are written with ensure_ascii; foreign
    bytes mean the manifest is not the dataset's own: refuse, naming the file and the line, rather than
    drop the line (``compact`` would then lose it)."""
    from em3d_sim.dataset.manifest import Manifest

    write_json(tmp_path / "dataset.json", {"n": 1})
    (tmp_path / "manifest.jsonl").write_bytes(b'{"id": "000000", "status": "done"}\n{"id": "\xff"}\n')
    with pytest.raises(InputError, match="manifest.jsonl: line 2: not UTF-8"):
        Manifest(tmp_path).records()
    res = CliRunner().invoke(main, ["dataset", "verify", str(tmp_path)])
    _one_error_line(res, "manifest.jsonl", "line 2")
    assert (tmp_path / "manifest.jsonl").read_bytes().endswith(b"\xff\"}\n")     # left as it was


# ------------------------------------------------------------------------------------ output folders
def test_prepare_out_dir_names_a_folder_that_cannot_be_made(tmp_path):
    (tmp_path / "afile").write_text("user data")
    with pytest.raises(InputError, match="afile/sub: cannot create the output folder"):
        prepare_out_dir(tmp_path / "afile" / "sub", ["a.json"], force=False)
    with pytest.raises(InputError, match="/proc/x: cannot create the output folder"):
        prepare_out_dir("/proc/x", ["a.json"], force=False)
    assert (tmp_path / "afile").read_text() == "user data"


@pytest.mark.parametrize("out", ["afile/sub", "/proc/x"])
def test_reconstruct_and_simulate_name_an_out_that_cannot_be_made(tmp_path, out):
    cam, raw = _camera_and_frame(tmp_path)
    (tmp_path / "afile").write_text("user data")
    target = str(tmp_path / out) if not out.startswith("/") else out
    res = CliRunner().invoke(main, ["reconstruct", str(raw), "--camera", str(cam), "--out", target,
                                    "--no-progress"])
    _one_error_line(res, target, "cannot create")
    scene = Path(__file__).resolve().parents[1] / "scenes" / "distance_plane.toml"
    res = CliRunner().invoke(main, ["simulate", str(scene), "--out", target, "--quiet"])
    _one_error_line(res, target, "cannot create")
    assert (tmp_path / "afile").read_text() == "user data"


@pytest.mark.parametrize("out", ["afile/sub", "/proc/x"])
def test_dataset_generate_names_an_out_that_cannot_be_made(tmp_path, out):
    (tmp_path / "afile").write_text("user data")
    target = str(tmp_path / out) if not out.startswith("/") else out
    res = CliRunner().invoke(main, ["dataset", "generate", "--out", target, "--n", "1", "--quiet"])
    _one_error_line(res, target, "cannot create")


def test_score_names_an_out_that_cannot_be_made(tmp_path):
    sim, rec = tmp_path / "sim", tmp_path / "rec"
    z = np.full((4, 6), 0.6)
    write_exr(sim / "truth.exr", {"Z": z, "N.X": 0 * z, "N.Y": 0 * z, "N.Z": -1 + 0 * z, "ior": 0 * z,
                                  "material": 0 * z, "mask": 1 + 0 * z})
    write_json(sim / "meta.json", {"objects": []})
    write_exr(rec / "depth.exr", {"Z": z})
    (tmp_path / "afile").write_text("user data")
    res = CliRunner().invoke(main, ["score", str(rec), "--truth", str(sim), "--out", str(tmp_path / "afile" / "m")])
    _one_error_line(res, "afile/m", "cannot create")


# --------------------------------------------------------------------------- bugs and interruptions
def _em3d_with(tmp_path: Path, body: str) -> subprocess.CompletedProcess:
    """Run ``em3d boom`` in a fresh interpreter, ``boom`` being a command whose body is ``body``; the
    temporary folder (where the log file goes) is ``tmp_path``."""
    code = ("import sys; from em3d_core.cli import main\n"
            "@main.command('boom')\n"
            "def boom():\n"
            f"    {body}\n"
            "sys.exit(main(['boom']))\n")
    env = dict(os.environ, TMPDIR=str(tmp_path))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=Path(__file__).resolve().parents[1])


def test_a_bug_is_one_line_pointing_to_a_log_with_the_traceback(tmp_path):
    proc = _em3d_with(tmp_path, "{}['no such key']")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("em3d: internal error (KeyError: 'no such key')"), lines[0]
    log = Path(lines[0].rsplit(" ", 1)[-1])
    assert log.parent == tmp_path and log.is_file()
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "KeyError: 'no such key'" in text
    assert "em3d boom" in text                                   # the command line that failed


def test_an_interrupt_is_one_line_exit_130(tmp_path):
    proc = _em3d_with(tmp_path, "raise KeyboardInterrupt")
    assert proc.returncode == 130
    assert proc.stderr.strip() == "em3d: interrupted"
    assert list(tmp_path.iterdir()) == []                        # no log: an interrupt is not a bug


def test_an_error_that_an_interrupt_caused_is_an_interrupt(tmp_path):
    """A SIGINT inside an import or a C extension surfaces as another exception chained to the
    KeyboardInterrupt (drjit: "ImportError: Encountered an error while initializing the extension",
    then a NameError): still an interrupt, not a bug."""
    proc = _em3d_with(tmp_path, "\n    ".join([
        "try:", "    raise KeyboardInterrupt", "except KeyboardInterrupt as ki:",
        "    try:", "        raise ImportError('Encountered an error while initializing the extension.') from ki",
        "    except ImportError:", "        raise NameError(\"name '_drjit_ext' is not defined\")"]))
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip() == "em3d: interrupted"
    assert list(tmp_path.iterdir()) == []


def test_an_os_error_on_the_users_files_is_one_line_exit_2(tmp_path):
    """A file where a folder is expected (or no permission, a full disk): the user's to fix, not a bug."""
    (tmp_path / "afile").write_text("user data")
    target = tmp_path / "afile" / "x"
    proc = _em3d_with(tmp_path, f"open({str(target)!r}, 'w')")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [f"em3d: error: {target}: Not a directory"]


def test_a_deprecated_camera_layout_is_one_warning_line_and_still_works(tmp_path):
    """A camera file written before the settings were grouped by stage (every setting flat under
    [reconstruction]) is read, with one warning line naming the file, and the frame is reconstructed."""
    import tomllib

    import tomli_w

    from em3d_core.camera import camera_to_dict, preset_camera
    from em3d_core.io import write_raw_png

    cam = preset_camera("em3d-prototype").with_roi((1096, 896, 256, 256))
    d = camera_to_dict(cam)
    flat = {"method": d["reconstruction"].pop("method")}
    for table in d["reconstruction"].values():
        flat.update(table)
    d["reconstruction"] = flat
    old = tmp_path / "old_camera.toml"
    old.write_text(tomli_w.dumps(d))
    assert "window_px" in tomllib.loads(old.read_text())["reconstruction"]
    yy, xx = np.mgrid[:256, :256]
    write_raw_png(tmp_path / "raw.png", (1500 + 800 * np.sin(xx / 3.0) * np.cos(yy / 4.0)).astype(np.uint16))
    res = CliRunner().invoke(main, ["reconstruct", str(tmp_path / "raw.png"), "--camera", str(old),
                                    "--out", str(tmp_path / "rec"), "--no-figures"])
    assert res.exit_code == 0, res.output
    warn = [ln for ln in res.stderr.splitlines() if "warning" in ln]
    assert len(warn) == 1 and warn[0].startswith("em3d: warning: ") and "old_camera.toml" in warn[0]
    assert "deprecated" in warn[0] and (tmp_path / "rec" / "depth.exr").is_file()


# --------------------------------------------------------------- accepted before, wrong: now refused
def test_a_camera_file_without_a_hardware_table_names_it(tmp_path):
    import tomllib

    import tomli_w

    cam, raw = _camera_and_frame(tmp_path)
    for table in ("sensor", "illumination", "optics"):
        d = tomllib.loads(cam.read_text())
        del d[table]
        (tmp_path / f"no_{table}.toml").write_text(tomli_w.dumps(d))
        res = CliRunner().invoke(main, ["reconstruct", str(raw), "--camera", str(tmp_path / f"no_{table}.toml"),
                                        "--out", str(tmp_path / "out"), "--no-progress"])
        _one_error_line(res, f"no_{table}.toml", f"{table}: missing table [{table}]")
    d = tomllib.loads(cam.read_text())
    del d["reconstruction"]                                   # settings may default: still read
    from em3d_core.camera import camera_from_dict, preset_camera
    assert camera_from_dict(d).reconstruction == preset_camera("em3d-prototype").reconstruction


@pytest.mark.parametrize("frame, message", [
    ("constant", "the frame is constant (every pixel 1500 counts): it holds no texture, so no depth cue"),
    ("gradient", "no depth: no window of the frame holds a depth cue"),
])
def test_a_frame_without_a_depth_cue_is_refused_and_leaves_no_folder(tmp_path, frame, message):
    """Before: an all-NaN depth map, exit 0. A frame that reconstructs (noise) still does."""
    from em3d_core.camera import preset_camera
    from em3d_core.io import write_raw_png

    cam, _ = _camera_and_frame(tmp_path)
    h, w = preset_camera("em3d-prototype").frame_shape
    img = np.full((h, w), 1500, np.uint16) if frame == "constant" else \
        np.tile(np.linspace(500, 3000, w), (h, 1)).astype(np.uint16)
    write_raw_png(tmp_path / f"{frame}.png", img)
    res = CliRunner().invoke(main, ["reconstruct", str(tmp_path / f"{frame}.png"), "--camera", str(cam),
                                    "--out", str(tmp_path / "out"), "--no-progress", "--no-figures"])
    _one_error_line(res, f"{frame}.png", message)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("change, field", [
    (lambda s: s.__setitem__("objects", []), "objects: a scene needs at least one object"),
    (lambda s: s["objects"][0].__setitem__("position", [0.0, 0.0, -0.6]), "objects[0].position: is behind the camera"),
    (lambda s: s["objects"][0].__setitem__("position", [5.0, 0.0, 0.6]), "objects: no object of the scene is in view"),
])
def test_a_scene_that_renders_nothing_is_refused(tmp_path, change, field):
    import tomllib

    import tomli_w

    repo = Path(__file__).resolve().parents[1]
    scene = tomllib.loads((repo / "scenes" / "tilted_plane.toml").read_text())
    change(scene)
    path = repo / "scenes" / f".test-{tmp_path.name}.toml"      # beside the scene's texture images
    try:
        path.write_text(tomli_w.dumps(scene))
        res = CliRunner().invoke(main, ["simulate", str(path), "--out", str(tmp_path / "s"), "--roi",
                                        "1160,960,128,128", "--spp", "1", "--quiet"])
    finally:
        path.unlink(missing_ok=True)
    _one_error_line(res, str(path), field)
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("channel, value, message", [
    ("Z", np.inf, "Z: 12 pixel(s) of an object (material >= 0) have no positive finite depth (m), first at row 1, column 2"),
    ("Z", -0.5, "Z: 12 pixel(s) of an object"),
    ("N.Y", np.nan, "N.Y: 12 pixel(s) of an object (material >= 0) have a NaN or infinite normal"),
])
def test_a_truth_with_unscorable_object_pixels_is_refused(tmp_path, channel, value, message):
    """Before: such pixels were dropped without a word. The background (material -1) may hold NaN, 0
    or +inf: no surface."""
    sim, rec = tmp_path / "sim", tmp_path / "rec"
    z = np.full((8, 12), 0.6)
    ch = {"Z": z, "N.X": 0 * z, "N.Y": 0 * z, "N.Z": -1 + 0 * z, "ior": 1.5 + 0 * z, "material": 0 * z, "mask": 1 + 0 * z}
    ch["material"][:, 8:] = -1
    ch["Z"] = np.where(ch["material"] < 0, np.inf, z)
    write_json(sim / "meta.json", {"objects": [{"id": 0, "name": "plane", "material": "paper", "ior": 1.5}]})
    write_exr(rec / "depth.exr", {"Z": z})
    write_exr(sim / "truth.exr", ch)
    assert CliRunner().invoke(main, ["score", str(rec), "--truth", str(sim)]).exit_code == 0
    ch[channel] = ch[channel].copy()
    ch[channel][1:4, 2:6] = value
    write_exr(sim / "truth.exr", ch)
    res = CliRunner().invoke(main, ["score", str(rec), "--truth", str(sim), "--force"])
    _one_error_line(res, "truth.exr", message)


def test_dataset_generate_of_no_samples_is_refused(tmp_path):
    res = CliRunner().invoke(main, ["dataset", "generate", "--out", str(tmp_path / "ds"), "--n", "0", "--quiet"])
    _one_error_line(res, "--n: must be >= 1")
    (tmp_path / "zero.toml").write_text("n = 0\n")
    res = CliRunner().invoke(main, ["dataset", "generate", str(tmp_path / "zero.toml"), "--out", str(tmp_path / "ds")])
    _one_error_line(res, "zero.toml: n: must be >= 1")
    assert not (tmp_path / "ds").exists()
