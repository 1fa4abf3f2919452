"""The authors'-script study's pure helpers: the patching of the script's text, its geometry, the 8-bit
frame, the angle and depth agreement, the reading of the saved intermediates; and, where GNU Octave is
installed, the shims against their references (skipped without Octave: the study alone needs it)."""
from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from em3d_core.camera import depth_from_angle, preset_camera
from em3d_core.completion import moving_mean_fill
from em3d_core.polarimetry import dark_level
from em3d_core.script_cepstrum import to_package_angle_rad
from studies.authors_script import (NO_OPS, SAVED, THEIR_GEOMETRY, CameraConstants, Crop, PatchSettings,
                                    ScriptGeometry, angle_agreement, angle_difference_deg, camera_constants,
                                    depth_agreement, load_intermediates, patch_script, shim_files,
                                    split_local_functions, to_8bit, whole_frame_geometry)

#: the authors' script, where a copy is at hand (never part of this repository: it has no licence)
MIRROR = Path("/work/.mirror/THUMetaOptics+EM3D/repo")


def _anchors() -> str:
    """A stand-in script holding, once each, the lines the patch replaces (CRLF, as the real one), and
    a local function at its end."""
    lines = ["close all; clear;", 'orial_pic = imread("raw_image.bmp");', "pic1 = orial_pic(525:1824,981:2020);",
             "LA = 2000;", "pa = 00;", "LB = 1600;", "pb = 290;", "        dp = 32*mr;",
             "        oar = abs(i-rx/1.6)*3;         %distortion", "DEDH = 9600./(-anglec+220);",
             "PHIDH = imresize(PHIDH,[LA/RR/2-350,LB/RR/2-280],'bilinear');", "for i = 1:LA/RR/2-350",
             "for j = 1:LB/RR/2-280", "depthgy = diff(anglecf);", "depthgx = diff(anglecf.').';", "DEDH = 9600./(-anglecf+220);", "pw = AVD/PFOV/fx;",
             "ABDM = (z-mean(mean(z)))/dx/PFOV/fx+AVD2;", "zc = mean(ABDM(LB/4-50:LB/4+50,:));",
             "for i = 1:520", "    zg(i) = -sqrt(1-((i-pc)/pr).^2)+62.16;      %ground truth", "end   ",
             "meanerror = mean(abs(zg-zc))/mean(zg);", " %%", " function [T,PHI,DoP] = T_PHI_DoP(orial_pic)",
             "T = 1;", "end"]
    return "\r\n".join(lines) + "\r\n"


def _settings(geometry=None) -> PatchSettings:
    cam = CameraConstants(a_rad=3.97, b_rad_m=1.87, lo_rad=0.2, hi_rad=2.9, step_rad=5.7e-3, superpixel_rad=1.1e-4,
                          lobe_separation_px=33.5)
    return PatchSettings(frame_file="/o/raw_image.bmp", geometry=geometry or whole_frame_geometry(2000, 1600),
                         camera=cam, section_rows=(449, 549), truth_file="/o/truth_section.mat",
                         save_file="/o/intermediates.mat", their_dir="/their", shim_dir="/o/shims")


def test_the_patch_replaces_every_anchor_and_moves_the_local_function_out():
    p = patch_script(_anchors(), _settings())
    s = p.script
    assert "\r" not in s and "T_PHI_DoP.m" in p.functions and "function [T,PHI,DoP]" not in s
    assert p.functions["T_PHI_DoP.m"].lstrip().startswith("function [T,PHI,DoP] = T_PHI_DoP")
    for gone in ('imread("raw_image.bmp")', "525:1824", "9600", "-350", "PFOV", "LB/4", "zg(i)", "rx/1.6", "32*mr"):
        assert gone not in s, gone
    assert 'imread("/o/raw_image.bmp")' in s and "pic1 = orial_pic(1:2000,1:1600);" in s
    assert "LA = 2000;" in s and "LB = 1600;" in s and "pa = 0;" in s and "pb = 0;" in s
    assert "        oar = 0;" in s                                     # the indentation kept
    assert "DEDH = em3d_depth_cm(anglec);" in s and "DEDH = em3d_depth_cm(anglecf);" in s
    assert "zc = mean(ABDM(450:550,:));" in s and 'load("/o/truth_section.mat")' in s
    assert "meanerror = mean(abs(zg-zc))/mean(zg);" in s                 # the metric itself untouched
    assert s.index('addpath("/o/shims")') > s.index('addpath("/their")') > s.index("close all; clear;")
    tail = s[s.index("save("):]
    assert all(f"'{v}'" in tail for v in SAVED)
    assert "depthgy = diff(-1*anglecf);" in s and "depthgx = diff(-1*anglecf.').';" in s   # d angle / d z < 0
    assert len(p.changes) == 20 and {f"{n}.m" for n in NO_OPS} <= set(p.shims)
    literal = patch_script(_anchors(), dataclasses.replace(_settings(), depth_signed_gradient=False))
    assert len(literal.changes) == 18 and "depthgy = diff(anglecf);" in literal.script


def test_the_patch_refuses_a_changed_script():
    text = _anchors()
    with pytest.raises(ValueError, match="cue crop column offset"):
        patch_script(text.replace("pb = 290;", "pb = 300;"), _settings())
    with pytest.raises(ValueError, match="occurs 2 times"):
        patch_script(text.replace("LA = 2000;", "LA = 2000;\r\nLA = 2000;"), _settings())


def test_split_local_functions_of_a_script_without_any():
    assert split_local_functions("a = 1;\n") == ("a = 1;\n", {})


@pytest.mark.skipif(not (MIRROR / "HEAD").is_file() and not os.environ.get("EM3D_AUTHORS_SCRIPT_DIR"),
                    reason="the authors' script is not at hand (set EM3D_AUTHORS_SCRIPT_DIR to its folder)")
def test_the_patch_fits_the_authors_script():
    folder = os.environ.get("EM3D_AUTHORS_SCRIPT_DIR")
    if folder:
        text = (Path(folder) / "EM3D_experiment.m").read_text(errors="replace")
    else:
        text = subprocess.run(["git", "-C", str(MIRROR), "show", "HEAD:EM3D_experiment.m"], capture_output=True,
                              text=True, check=True).stdout
    p = patch_script(text, _settings())
    assert len(p.changes) == 20 and set(p.functions) == {"T_PHI_DoP.m"}


def test_the_geometry_reproduces_the_scripts_own_constants_and_checks_ours():
    g = THEIR_GEOMETRY
    assert (g.pa, g.pb, g.window_rows, g.window_cols) == (0, 290, 17, 13)     # LA/L*or-or+1, LB/L*or-or+1
    v, u = g.window_centres()
    assert v[0] == 24 + 199.5 and u[-1] == 714 + 1200 + 199.5
    with pytest.raises(ValueError, match="multiples of 100"):
        ScriptGeometry(2000, 1600, Crop(0, 0, 2000, 1550), Crop(0, 0, 2000, 1550)).check()
    with pytest.raises(ValueError, match="mosaic"):
        ScriptGeometry(2000, 1600, Crop(0, 0, 2000, 1600), Crop(1, 0, 1000, 800)).check()
    with pytest.raises(ValueError, match="leaves"):
        ScriptGeometry(2000, 1600, Crop(0, 0, 2100, 1600), Crop(0, 0, 2000, 1600)).check()
    with pytest.raises(ValueError, match="at least 400"):
        whole_frame_geometry(300, 1600)


def test_to_8bit_is_the_cores_reading_of_an_8_bit_frame():
    cam = preset_camera("em3d-prototype")
    top = cam.sensor.max_count
    frame = to_8bit(np.array([[0, 8, 9, top], [top + 100, 2048, 17, 16]]), top)
    assert frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, [[0, 0, 1, 255], [255, 128, 1, 1]])   # not the top 8 bits (9 >> 4 = 0)
    counts = np.arange(top + 1)
    dark = dataclasses.replace(cam, sensor=dataclasses.replace(cam.sensor, dark_offset_counts=64.0))
    scale = dark_level(frame, dark) / 64.0              # the core's reading of an 8-bit frame of this sensor
    # every code within half an 8-bit count of that scaling
    assert np.max(np.abs(to_8bit(counts, top) - counts * scale)) <= 0.5


def test_angle_and_depth_agreement_of_known_maps():
    assert angle_difference_deg(179.8, 0.1) == pytest.approx(-0.3)
    theirs = np.array([[10.0, np.nan], [179.9, 50.0]])
    ours = np.array([[10.4, 20.0], [0.2, np.nan]])
    a = angle_agreement(theirs, ours)
    assert (a["both"], a["only_theirs"], a["only_ours"]) == (2, 1, 1)
    assert a["max_abs_deg"] == pytest.approx(0.4) and a["mean_abs_deg"] == pytest.approx(0.35)
    assert a["within_target"] == 1.0
    d = depth_agreement(np.full((2, 3), 60.0), np.array([[60.03, 60.0, 60.0], [np.nan, 60.0, 59.97]]))
    assert d["pixels"] == 5 and d["mean_rel"] == pytest.approx(0.06 / 5 / 60) and d["max_rel"] == pytest.approx(5e-4)
    assert "grids differ" in depth_agreement(np.zeros((2, 2)), np.zeros((3, 2)))["error"]


def test_load_intermediates_reads_scalars_and_maps_and_names_what_is_missing(tmp_path):
    from scipy.io import savemat

    data = {k: np.arange(6.0).reshape(2, 3) for k in SAVED}
    data["n2"] = np.array([[1.456]])
    savemat(tmp_path / "i.mat", data)
    got = load_intermediates(tmp_path / "i.mat")
    assert got["n2"] == pytest.approx(1.456) and got["ABDM"].shape == (2, 3)
    del data["anglecf"]
    savemat(tmp_path / "j.mat", data)
    with pytest.raises(ValueError, match="anglecf"):
        load_intermediates(tmp_path / "j.mat")


# ------------------------------------------------------------------------------ with GNU Octave
OCTAVE = shutil.which("octave") or shutil.which("octave-cli")
needs_octave = pytest.mark.skipif(OCTAVE is None, reason="GNU Octave is not installed (the study alone needs it: "
                                                         "apt-get install octave octave-image octave-statistics)")


def _octave(tmp_path: Path, shims: dict[str, str], code: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    from scipy.io import loadmat, savemat

    for name, body in shims.items():
        (tmp_path / name).write_text(body)
    savemat(tmp_path / "in.mat", inputs)
    (tmp_path / "run.m").write_text(f'load("in.mat");\n{code}\nsave("-v7", "out.mat");\n')
    proc = subprocess.run([OCTAVE, "--no-gui", "--no-init-file", "-q", "run.m"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return loadmat(tmp_path / "out.mat")


@needs_octave
def test_the_octave_shims_match_their_references(tmp_path, rng):
    cam = preset_camera("em3d-prototype")
    shims = shim_files(camera_constants(cam))
    a = rng.normal(30.0, 2.0, (17, 13))
    a[rng.random(a.shape) < 0.3] = np.nan
    a[:, 4] = np.nan                                       # a column without any value
    theirs = np.array([[0.0, 31.4, 90.0, 120.0, 179.9]])
    img = rng.random((40, 30))
    got = _octave(tmp_path, shims, "f45 = fillmissing(a, 'movmean', 45); f6 = fillmissing(a.', 'movmean', 6).';"
                  " f5 = fillmissing(a, 'movmean', 5); g = imgaussfilt(img, [4.7, 1.3]); g2 = imgaussfilt(img, 2);"
                  " m = nanmean(a); z = em3d_depth_cm(theirs);",
                  {"a": a, "theirs": theirs, "img": img})
    for key, width, axis in (("f45", 45, 0), ("f6", 6, 1), ("f5", 5, 0)):
        np.testing.assert_allclose(got[key], moving_mean_fill(a, width, axis=axis), rtol=1e-12, equal_nan=True)

    def gauss(x, sigma):            # MATLAB's imgaussfilt: 2 ceil(2 sigma) + 1 taps, edges replicated
        out = x
        for ax, s in enumerate(sigma):
            r = int(np.ceil(2 * s))
            k = np.exp(-np.arange(-r, r + 1) ** 2 / (2 * s * s))
            k /= k.sum()
            pad = [(0, 0), (0, 0)]
            pad[ax] = (r, r)
            p = np.pad(out, pad, mode="edge")
            out = np.apply_along_axis(lambda v: np.convolve(v, k, mode="valid"), ax, p)
        return out

    np.testing.assert_allclose(got["g"], gauss(img, (4.7, 1.3)), rtol=1e-12)
    np.testing.assert_allclose(got["g2"], gauss(img, (2.0, 2.0)), rtol=1e-12)
    ok = np.isfinite(a)
    with np.errstate(invalid="ignore"):
        col_means = np.where(ok, a, 0.0).sum(axis=0) / ok.sum(axis=0)      # NaN for the empty column
    np.testing.assert_allclose(got["m"][0], col_means, rtol=1e-12, equal_nan=True)
    want = 100 * depth_from_angle(to_package_angle_rad(theirs[0]), cam.calibration)
    np.testing.assert_allclose(got["z"][0], want, rtol=1e-12, equal_nan=True)


def test_the_convention_check_tells_the_right_map_from_the_others():
    """Angles drawn from known depths through the calibration and put in the script's convention: read
    back with ours = 90 deg - theirs they give the depths; the other candidate maps do not."""
    from em3d_core.script_cepstrum import from_package_angle_rad
    from studies.authors_script import convention_check, window_truth_depth

    cal = preset_camera("em3d-prototype").calibration
    g = whole_frame_geometry(800, 600)
    z_true = np.linspace(0.58, 0.66, 800)[:, None] * np.ones((1, 600))
    z_win = window_truth_depth(z_true, g)
    assert z_win.shape == (5, 3) and z_win[0, 0] == pytest.approx(np.mean(z_true[:400, 0]))
    theirs = from_package_angle_rad(cal.a_rad - cal.b_rad_m / z_win)
    theirs[0, 0] = np.nan                                   # a rejected window takes no part
    got = convention_check(theirs, z_win, cal)
    assert got["ours = 90 - theirs"] < 1e-9
    assert min(v for k, v in got.items() if k != "ours = 90 - theirs" and np.isfinite(v)) > 0.05


def test_without_octave_the_study_says_how_to_install_it_and_writes_nothing(tmp_path, monkeypatch, capsys):
    import studies.authors_script as study

    (tmp_path / "their").mkdir()
    (tmp_path / "their" / "EM3D_experiment.m").write_text("close all; clear;\n")
    monkeypatch.setattr(study.shutil, "which", lambda name: None)
    assert study.main(["--script-dir", str(tmp_path / "their"), "--out", str(tmp_path / "out")]) == 2
    assert "apt-get install octave octave-image octave-statistics" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    assert study.main(["--script-dir", str(tmp_path), "--out", str(tmp_path / "out")]) == 2   # no script there
