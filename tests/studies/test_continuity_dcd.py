"""The continuity study (why the paper's GDOLP/DCD test reads a scene as it does): the DoLP of known Stokes
fields, the test on DoLP maps with and without a discontinuity, the table, the CLI's bad input."""
import numpy as np

from em3d_core.camera import preset_camera
from studies.continuity_dcd import continuity_of, dolp_summary, format_table, main, stokes_dolp


def test_stokes_dolp_of_known_fields():
    """Unpolarized light has DoLP 0, fully linearly polarized 1 at any angle, half-polarized 0.5; no
    light is NaN."""
    s0 = np.array([1.0, 2.0, 2.0, 0.0])
    a = np.radians(30)
    s1 = np.array([0.0, 2 * np.cos(2 * a), 0.5 * 2 * np.cos(2 * a), 0.0])
    s2 = np.array([0.0, 2 * np.sin(2 * a), 0.5 * 2 * np.sin(2 * a), 0.0])
    np.testing.assert_allclose(stokes_dolp(s0, s1, s2)[:3], [0.0, 1.0, 0.5])
    assert np.isnan(stokes_dolp(s0, s1, s2)[3])


def test_the_test_sees_a_dolp_step_and_not_two_faces_of_equal_dolp():
    """The camera's test (10x blocks, |GDOLP| > 0.15, DCD >= 50 blocks): a DoLP step of 0.5 straight
    across a 600 px map (60 blocks long) is a discontinuity; two faces of DoLP 0 (fronto-parallel,
    Fresnel at normal incidence) are not, whatever their depths; a step of 0.05 (the DH-blurred rim of
    S13's cup) neither."""
    cam = preset_camera("em3d-prototype")
    step = np.where(np.arange(600) < 300, 0.05, 0.55) * np.ones((600, 1))
    c = continuity_of(step, cam, 10)
    assert c.dcd >= cam.reconstruction.segmentation.dcd_threshold_px and not c.continuous
    flat = continuity_of(np.zeros((400, 400)), cam, 10)
    assert flat.dcd == 0 and np.max(np.abs(flat.gdolp)) == 0
    weak = continuity_of(np.where(np.arange(600) < 300, 0.0, 0.05) * np.ones((600, 1)), cam, 10)
    assert weak.dcd == 0


def test_dolp_summary_and_table():
    """Per-object medians and the boundary's 90th percentile, printed for each way of the test."""
    ids = np.repeat([[0, 1]], 4, axis=0).repeat(5, axis=1)            # (4, 10): object 0 left, 1 right
    dolp = np.where(ids == 0, 0.1, 0.3)
    boundary = np.zeros(ids.shape, bool)
    boundary[:, 4:6] = True
    s = dolp_summary(dolp, ids, boundary, {0: "block", 1: "wall"})
    assert s["objects"] == {"block": 0.1, "wall": 0.3}
    assert abs(s["boundary_p90"] - 0.3) < 1e-12
    row = {"name": "x", "boundary_px": 8, **{k: {"dcd": 0, "gdolp_max": 0.01, **s} for k in ("ideal", "blurred", "measured")}}
    text = format_table([row])
    assert "block 0.1000->0.100" in text and "wall 0.3000->0.300" in text


def test_cli_refuses_an_unknown_run(tmp_path, capsys):
    assert main(["--runs", "no_such_run", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "no run of suite" in capsys.readouterr().err
