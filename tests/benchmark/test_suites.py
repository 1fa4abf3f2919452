"""Suites: every scene file loads, sweeps expand, scene changes land where the dotted key says."""
from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from em3d_core.errors import InputError

from benchmark.suites import SCENES_DIR, apply_changes, load_suite, suite_names

SCENE_FILES = sorted(SCENES_DIR.glob("*.toml"))


def test_suites_cover_every_scene_file():
    names = suite_names()
    assert {"quick", "paper", "full"} <= set(names)
    paper = {r.scene for r in load_suite("paper").runs}
    assert paper == {p.stem for p in SCENE_FILES}, "the paper suite must hold every scene of scenes/"
    full = load_suite("full")
    assert full.includes == ("paper",)
    assert {r.name for r in load_suite("paper").runs} <= {r.name for r in full.runs}
    assert {r.variable for r in full.runs if r.variable} >= {"distance", "texture_contrast", "exposure", "index",
                                                              "roughness", "pose"}


def test_s17_grid_is_three_angles_by_three_distances():
    runs = [r for r in load_suite("paper").runs if r.scene == "s17_plastic_box"]
    assert len(runs) == 9
    angles = {tuple(r.changes["objects.0.rotation_deg"]) for r in runs}
    dists = {r.changes["objects.0.position"][2] for r in runs}
    assert len(angles) == 3 and len(dists) == 3


def test_quick_suite_covers_every_material_model():
    pytest.importorskip("mitsuba")
    from benchmark.runner import resolve_scene

    models = set()
    samples = 0
    for run in load_suite("quick").runs:
        scene = resolve_scene(run)
        models |= {o.material.model for o in scene.objects if o.score}
        x, y, w, h = scene.camera.roi
        assert w <= 512 and h <= 512
        samples += w * h * scene.render.spp
    assert models == {"diffuse_polarized", "plastic", "conductor", "dielectric"}
    # the CI budget: eight 256 px runs at 4 spp and two 512 px runs at 32 spp (about a minute of
    # rendering on 2 cores with a cold cache)
    assert samples <= 20_000_000


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_scene_files_validate_and_frame_their_objects(path: Path):
    pytest.importorskip("mitsuba")
    from em3d_sim.scene import load_scene

    scene = load_scene(path)
    assert scene.name == path.stem and ("Fig." in scene.description or "issue" in scene.description)
    assert any(o.score for o in scene.objects)
    cam = scene.build_camera()
    assert cam.sensor.roi[2] * cam.sensor.roi[3] < cam.sensor.width_px * cam.sensor.height_px


def test_apply_changes_walks_tables_and_arrays():
    data = tomllib.loads((SCENES_DIR / "fig3a_cardboard_corner.toml").read_text())
    out = apply_changes(data, {"objects.0.position.2": 0.8, "objects.0.material.ior": 1.6, "render.spp": 2,
                               "camera.roi": [0, 0, 64, 64]})
    assert out["objects"][0]["position"] == [0.0121, 0.0092, 0.8]
    assert out["objects"][0]["material"]["base"] == "cardboard" and out["objects"][0]["material"]["ior"] == 1.6
    assert out["render"]["spp"] == 2 and out["camera"]["roi"] == [0, 0, 64, 64]
    assert data["objects"][0]["position"][2] == 0.729, "the input must stay unchanged"
    with pytest.raises(InputError, match="not an index"):
        apply_changes(data, {"objects.9.position": [0, 0, 1]})


def test_bad_suites_are_input_errors(tmp_path):
    bad = tmp_path / "suites.toml"
    bad.write_text('[s]\n[[s.runs]]\nscene = "no_such_scene"\n')
    with pytest.raises(InputError, match="no_such_scene"):
        load_suite("s", path=bad)
    bad.write_text('[s]\n[[s.runs]]\nscene = "tilted_plane"\n[[s.groups]]\nname = "g"\nkind = "repeatability"\nruns = ["x*"]\n')
    with pytest.raises(InputError, match="matches no run"):
        load_suite("s", path=bad)
    with pytest.raises(InputError, match="unknown suite"):
        load_suite("nope", path=bad)
