"""Suites: every scene file loads, sweeps expand, scene changes land where the dotted key says."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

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


def test_the_s13_discontinuity_scenes_hold_their_geometry():
    """The issue-20 scenes place their discontinuity where their descriptions say: each step's block
    stands flush on its wall with its front face 5 / 20 / 100 mm before it and its edge on the optical
    axis; the box stands on the table top (its bottom face in the top's plane) behind the front edge; the
    rod and the cup stand clear of what is behind them."""
    pytest.importorskip("mitsuba")
    import trimesh

    from em3d_sim.mitsuba_scene import object_rotation
    from em3d_sim.scene import load_scene

    def objects(stem):
        return {o.name: o for o in load_scene(SCENES_DIR / f"{stem}.toml").objects}

    for h_mm in (5, 20, 100):
        o = objects(f"s13_step_{h_mm}mm")
        block, wall = o["block"], o["wall"]
        assert block.position[2] + block.size[2] / 2 == pytest.approx(wall.position[2], abs=1e-12)
        assert wall.position[2] - (block.position[2] - block.size[2] / 2) == pytest.approx(h_mm * 1e-3, abs=1e-12)
        assert block.position[0] + block.size[0] / 2 == pytest.approx(0.0, abs=1e-12)
        assert block.score and wall.score
    o = objects("s13_box_on_table")
    table, box = o["table"], o["box"]
    r = object_rotation(table.rotation_deg)[:3, :3]
    assert np.allclose(r, object_rotation(box.rotation_deg)[:3, :3])
    up = r @ np.array([0.0, -1.0, 0.0])                          # the table top's normal, camera frame
    assert up[2] < 0 and up[1] < 0                               # toward the camera, and up: seen from above
    top = np.asarray(table.position) + r @ np.array([0.0, -table.size[1] / 2, 0.0])
    bottom = np.asarray(box.position) + r @ np.array([0.0, box.size[1] / 2, 0.0])
    assert np.dot(bottom - top, up) == pytest.approx(0.0, abs=1e-6)     # the box stands on the top
    edge = np.asarray(table.position) + r @ np.array([0.0, -table.size[1] / 2, -table.size[2] / 2])
    assert np.allclose(edge, [0.0, -0.002, 0.6], atol=1e-5)              # the front edge through the window
    front = np.asarray(box.position) + r @ np.array([0.0, box.size[1] / 2, -box.size[2] / 2])
    assert np.dot(front - edge, r @ np.array([0.0, 0.0, 1.0])) == pytest.approx(0.003, abs=1e-5)
    assert o["wall"].position[2] > edge[2] + 0.25
    o = objects("s13_thin_rod")
    assert o["rod"].radius == 0.001 and o["plane"].position[2] - o["rod"].position[2] == pytest.approx(0.05)
    o = objects("s13_cup_before_wall")
    cup = o["cup"]
    v = trimesh.load(cup.path, force="mesh").vertices
    v = (v - (v.min(0) + v.max(0)) / 2) @ object_rotation(cup.rotation_deg)[:3, :3].T + np.asarray(cup.position)
    assert v[:, 2].max() < o["wall"].position[2] - 0.04          # the whole cup at least 4 cm before the wall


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


# ------------------------------------------------------------------------------ generated suites
GENERALIZATION = ("generalization", "generalization-holdout", "generalization-short")


def test_generated_runs_are_the_randomizer_s_scenes_fixed_by_their_seed():
    """Each generated run carries sample k of benchmark/generalization.toml at its seed: the same
    scene dict on every load, the randomizer's own scene (name, description and texture sources
    aside), and the scene sets of different seeds are disjoint."""
    from benchmark.suites import CONFIG_DIR
    from em3d_sim.dataset.config import config_from_dict
    from em3d_sim.dataset.randomize import randomize_sample
    from em3d_core.io import read_toml

    suites = {name: load_suite(name) for name in GENERALIZATION}
    assert [len(suites[n].runs) for n in GENERALIZATION] == [50, 50, 6]     # 40 + 10 discontinuities
    again = load_suite("generalization")
    assert [r.scene_json for r in again.runs] == [r.scene_json for r in suites["generalization"].runs]
    data = read_toml(CONFIG_DIR / "generalization.toml")
    data["materials"]["texture_images"] = [str(SCENES_DIR / p) for p in data["materials"]["texture_images"]]
    cfg = config_from_dict({**data, "seed": 1001})
    for k in (0, 7, 39):
        run = suites["generalization"].runs[k]
        assert run.name == f"gen1001-{k:03d}" and run.config == "generalization.toml"
        spec = randomize_sample(cfg, k)
        mine, theirs = json.loads(run.scene_json), spec["scene"]
        for d in (mine, theirs):
            for key in ("name", "description"):
                d.pop(key)
        for o in theirs["objects"]:        # a dataset sample names its copy; a run the source
            tex = o["material"].get("texture") if isinstance(o["material"], dict) else None
            if tex and tex["kind"] == "image":
                tex["path"] = spec["textures"][tex["path"]]
        assert mine == theirs
    scenes = [{r.scene_json for r in suites[n].runs} for n in GENERALIZATION]
    assert not (scenes[0] & scenes[1]) and not (scenes[0] & scenes[2]) and not (scenes[1] & scenes[2])
    # the discontinuity family: the same configuration at its own seed with every sample a discontinuity
    disc = config_from_dict({**data, "seed": 1101, "discontinuity": {"probability": 1.0}})
    for k in (0, 9):
        run = suites["generalization"].runs[40 + k]
        assert run.name == f"disc1101-{k:03d}"
        mine, theirs = json.loads(run.scene_json), randomize_sample(disc, k)["scene"]
        assert mine["objects"][-1]["name"] == "plane" and mine["objects"] == _with_sources(theirs, disc, k)


def _with_sources(objects_scene, cfg, k):
    """The objects of a randomized scene with each image texture named by its source file."""
    from em3d_sim.dataset.randomize import randomize_sample

    textures = randomize_sample(cfg, k)["textures"]
    out = json.loads(json.dumps(objects_scene["objects"]))
    for o in out:
        tex = o["material"].get("texture") if isinstance(o["material"], dict) else None
        if tex and tex["kind"] == "image":
            tex["path"] = textures[tex["path"]]
    return out


def test_generalization_suite_spans_the_issue_s_ranges():
    """Shapes, every material model (random and library), tilts <= 60 deg, 0.5-1.8 m, texture kinds
    (noise, checker, image) with 0.1-3 mm features and 0.1-0.6 contrast, 512-1024 px windows; only
    the randomized objects are scored, the wall never; the short suite at 512 px."""
    pytest.importorskip("mitsuba")
    from benchmark.runner import resolve_scene

    shapes, models, kinds, windows = set(), set(), set(), set()
    for name in ("generalization", "generalization-holdout"):
        for run in load_suite(name).runs:
            data = json.loads(run.scene_json)
            scene = resolve_scene(run)
            assert scene.render.spp == 4 and run.description in scene.description
            x, y, w, h = scene.camera.roi
            windows.add(w)
            assert 512 <= w == h <= 1024
            cam = scene.build_camera()
            K = cam.intrinsics()
            scored = [o for o in scene.objects if o.score]
            assert scored and all(o.name != "wall" for o in scored)
            assert all(not o.score for o in scene.objects if o.name == "wall")
            for o, od in zip(scene.objects, data["objects"]):
                if not o.score:
                    continue
                shapes.add(o.shape)
                models.add(o.material.model)
                assert 0.5 <= o.position[2] <= 1.8
                u, v, _ = K @ np.asarray(o.position) / o.position[2]     # the centre is in the window
                assert 0 <= u < w and 0 <= v < h or o.name == "step"    # (a step's edge is, its centre not)
                if o.name == "step":                                    # its edge holds the optical axis
                    cu, cv, _ = K @ np.array([0.0, 0.0, 1.0])
                    assert 0 <= cu <= w and 0 <= cv <= h
                if o.shape == "plane":
                    assert max(abs(a) for a in od["rotation_deg"][:2]) <= 60.0
                tex = od["material"].get("texture") if isinstance(od["material"], dict) else None
                if tex:
                    kinds.add(tex["kind"])
                    assert 0.1 <= tex["contrast"] <= 0.6
                    assert o.material.texture.path is None or o.material.texture.path.is_file()
    assert shapes == {"plane", "box", "sphere", "cylinder"}
    assert models == {"diffuse_polarized", "plastic", "conductor", "dielectric"}
    assert kinds == {"noise", "checker", "image"}
    assert windows == {512, 768, 1024}
    assert {resolve_scene(r).camera.roi[2] for r in load_suite("generalization-short").runs} == {512}


def test_generated_runs_are_listed_with_their_description():
    from benchmark.cli import bench

    res = CliRunner().invoke(bench, ["--suite", "generalization-short", "--list"])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip().startswith("gen1000-")]
    assert len(lines) == 6
    assert all(" px; " in ln and " m" in ln and "spp=4" in ln for ln in lines)


@pytest.mark.parametrize("entry, match", [
    ('config = "no_such.toml"\nseed = 1\nn = 2', "no dataset configuration"),
    ('config = "generalization.toml"\nseed = 1\nn = -2', "integer >= 0"),
    ('config = "generalization.toml"\nseed = 1\nn = 2\ncount = 3', "unknown key 'count'"),
    ('config = "generalization.toml"\nseed = 1\nn = 2\nset = { "objects.tilt_deg" = 95.0 }', "tilt_deg"),
])
def test_bad_generated_entries_are_input_errors(tmp_path, entry, match):
    bad = tmp_path / "suites.toml"
    bad.write_text(f"[s]\n[[s.generated]]\n{entry}\n")
    with pytest.raises(InputError, match=match):
        load_suite("s", path=bad)
