"""Dataset configuration and domain randomization: pure functions, no rendering."""
from __future__ import annotations

import dataclasses
import re
import tomllib

import numpy as np
import pytest
from click.testing import CliRunner

from em3d_core.camera import preset_camera
from em3d_core.cli import main
from em3d_core.errors import InputError
from em3d_sim.dataset.config import DEFAULT_CONFIG_PATH, DatasetConfig, config_from_dict, config_to_dict, load_config
from em3d_sim.dataset.randomize import (MATERIALS_PATH, build_mesh, library_material_names, randomize_sample,
                                        sample_seeds)


def test_shipped_default_is_the_dataclass_default_and_every_key_is_documented() -> None:
    assert load_config() == DatasetConfig()
    for line in DEFAULT_CONFIG_PATH.read_text().splitlines():
        if re.match(r"^\s*[a-z_]+\s*=", line):
            assert "#" in line, f"undocumented key in default.toml: {line!r}"
    assert set(tomllib.loads(DEFAULT_CONFIG_PATH.read_text())) == set(config_to_dict(DatasetConfig()))


def test_cli_prints_the_default_config_which_loads_back(tmp_path) -> None:
    r = CliRunner().invoke(main, ["dataset", "config"])
    assert r.exit_code == 0
    (tmp_path / "c.toml").write_text(r.output)
    assert load_config(tmp_path / "c.toml") == DatasetConfig()


def test_partial_config_overrides_only_its_keys(tmp_path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("seed = 7\n[objects]\ncount = [2, 2]\n")
    cfg = load_config(p, n=3)
    assert (cfg.seed, cfg.n, cfg.objects.count) == (7, 3, (2, 2))
    assert cfg.objects.distance_m == DatasetConfig().objects.distance_m


@pytest.mark.parametrize("data, field", [
    ({"objects": {"bogus": 1}}, "objects.bogus"),
    ({"nope": 1}, "nope"),
    ({"objects": {"distance_m": [0.3, 1.0]}}, "objects.distance_m"),     # outside the 0.5-1.8 m range
    ({"objects": {"distance_m": [1.2, 0.9]}}, "objects.distance_m"),     # low > high
    ({"objects": {"shapes": ["teapot"]}}, "objects.shapes"),
    ({"objects": {"count": [0, 2]}}, "objects.count"),
    ({"camera": {"window_px": [33, 32]}}, "camera.window_px"),
    ({"camera": {"spp": "many"}}, "camera.spp"),
    ({"camera": {"preset": "nikon"}}, "camera.preset"),
    ({"materials": {"ior": [0.9, 1.5]}}, "materials.ior"),
    ({"lights": {"kinds": ["laser"]}}, "lights.kinds"),
    ({"exposure": 2.0}, "exposure"),
])
def test_bad_config_raises_input_error_naming_the_key(data, field) -> None:
    with pytest.raises(InputError) as err:
        config_from_dict(data, path="c.toml")
    assert err.value.field == field and err.value.path == "c.toml"


def test_cli_bad_config_exits_2_with_one_line(tmp_path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[objects]\ncolour = 'red'\n")
    r = CliRunner().invoke(main, ["dataset", "generate", str(p), "--out", str(tmp_path / "d")])
    assert r.exit_code == 2
    assert "objects.colour" in r.output and "Traceback" not in r.output
    p.write_text("n = [")
    r = CliRunner().invoke(main, ["dataset", "generate", str(p), "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and "not valid TOML" in r.output
    r = CliRunner().invoke(main, ["dataset", "verify", str(tmp_path / "nothing")])
    assert r.exit_code == 2 and "not a dataset folder" in r.output


def test_window_larger_than_the_sensor_is_refused(tmp_path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[camera]\nwindow_px = [4000, 32]\n")
    with pytest.raises(InputError) as err:
        randomize_sample(load_config(p), 0)
    assert err.value.field == "camera.window_px"
    r = CliRunner().invoke(main, ["dataset", "generate", str(p), "--out", str(tmp_path / "d"), "--n", "1"])
    assert r.exit_code == 2 and "camera.window_px" in r.output


def test_randomization_is_a_pure_function_of_config_and_index() -> None:
    cfg = load_config(seed=11)
    forward = [randomize_sample(cfg, k) for k in range(8)]
    backward = [randomize_sample(cfg, k) for k in reversed(range(8))][::-1]
    assert forward == backward
    assert len({str(s["scene"]) for s in forward}) == 8          # every sample differs
    assert randomize_sample(load_config(seed=12), 3) != forward[3]
    # sample k's stream is the k-th child of SeedSequence(seed).spawn: independent of the others
    child = np.random.SeedSequence(11).spawn(4)[3]
    assert sample_seeds(11, 3)[1] == int(child.spawn(2)[1].generate_state(1, dtype=np.uint32)[0])


def test_randomized_scenes_stay_inside_the_configured_ranges() -> None:
    cfg = load_config(seed=3)
    cam = preset_camera(cfg.camera.preset)
    lib = set(library_material_names())
    shapes, lights = set(), set()
    for k in range(60):
        s = randomize_sample(cfg, k)
        scene = s["scene"]
        x, y, w, h = scene["camera"]["roi"]
        assert (w, h) == cfg.camera.window_px
        objs = [o for o in scene["objects"] if o["score"]]
        assert cfg.objects.count[0] <= len(objs) <= cfg.objects.count[1]
        K = cam.with_roi((x, y, w, h)).intrinsics()
        for o in objs:
            shapes.add(o["shape"])
            z = o["position"][2]
            assert cfg.objects.distance_m[0] <= z <= cfg.objects.distance_m[1]
            u, v, _ = K @ np.asarray(o["position"]) / z          # the centre projects into the window
            assert -0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5
            m = o["material"]
            if isinstance(m, str):
                assert m in lib
            else:
                assert cfg.materials.ior[0] <= m["ior"] <= cfg.materials.ior[1]
                assert m["model"] in cfg.materials.models
        walls = [o for o in scene["objects"] if not o["score"]]
        for wall in walls:
            assert wall["position"][2] > max(o["position"][2] for o in objs)
        lights.update(li["kind"] for li in scene["lights"])
        for li in scene["lights"]:
            if li["kind"] == "sun":                                     # travels into the scene
                assert np.isclose(np.linalg.norm(li["direction"]), 1) and li["direction"][2] > 0
        assert cfg.exposure.fill[0] <= scene["render"]["exposure_fill"] <= cfg.exposure.fill[1]
        assert scene["lights"][0]["kind"] == "floodlight"
        assert scene["render"]["seed"] == s["seed"] and scene["render"]["spp"] == cfg.camera.spp
        for name, spec in s["meshes"].items():
            assert any(o.get("path") == name for o in objs)
    assert shapes == set(cfg.objects.shapes)
    assert lights == set(cfg.lights.kinds)


def test_library_materials_come_from_the_shared_library() -> None:
    if not MATERIALS_PATH.is_file():
        pytest.skip("em3d_core/materials.toml not present")
    names = library_material_names()
    assert names == tuple(sorted(tomllib.loads(MATERIALS_PATH.read_text())))
    cfg = dataclasses.replace(load_config(), materials=dataclasses.replace(
        load_config().materials, library=("glass",), library_probability=1.0))
    mats = {o["material"] for k in range(5) for o in randomize_sample(cfg, k)["scene"]["objects"] if o["score"]}
    assert mats == {"glass"}
    with pytest.raises(InputError, match="unobtainium"):
        randomize_sample(config_from_dict({"materials": {"library": ["unobtainium"]}}), 0)


@pytest.mark.parametrize("kind", ["blob", "torus", "capsule", "cone"])
def test_procedural_meshes_are_closed_sized_and_deterministic(kind) -> None:
    spec = {"kind": kind, "size_m": 0.04, "seed": 5}
    m = build_mesh(spec)
    assert m.is_watertight and m.volume > 0                      # closed, outward-facing
    assert np.isclose(m.extents.max(), 0.04)
    assert np.allclose(m.bounds.mean(axis=0), 0.0, atol=1e-9)     # centred on its bounding box
    assert build_mesh(spec).export(file_type="ply") == m.export(file_type="ply")


def test_randomized_scenes_pass_the_scene_loader(tmp_path) -> None:
    """Twelve samples written as scene folders load back as the scenes they describe: every object
    (shape, size, pose, scoring, material by name or inline index), the written meshes, the camera
    window, the seed and the lights."""
    import tomli_w

    from em3d_sim.dataset.randomize import write_mesh
    from em3d_sim.scene import load_scene

    cfg = load_config(seed=5)
    n_meshes = 0
    for k in range(12):
        s = randomize_sample(cfg, k)
        d = tmp_path / s["id"]
        d.mkdir()
        for name, spec in s["meshes"].items():
            write_mesh(spec, d / name)
        (d / "scene.toml").write_text(tomli_w.dumps(s["scene"]))
        scene = load_scene(d / "scene.toml")
        want = s["scene"]
        assert scene.name == s["id"] and scene.render.seed == s["seed"]
        assert scene.camera.roi == tuple(want["camera"]["roi"])
        assert [lt.kind for lt in scene.lights] == [lt["kind"] for lt in want["lights"]]
        assert len(scene.objects) == len(want["objects"])
        for obj, o in zip(scene.objects, want["objects"]):
            assert (obj.name, obj.shape, obj.score) == (o["name"], o["shape"], o["score"])
            assert obj.position == pytest.approx(o["position"]) and obj.rotation_deg == pytest.approx(o["rotation_deg"])
            if "radius" in o:
                assert obj.radius == pytest.approx(o["radius"])
            if "size" in o:
                assert obj.size == pytest.approx(o["size"])
            mat = o["material"]
            if isinstance(mat, str):
                assert obj.material.name == mat
            else:
                assert obj.material.ior == pytest.approx(mat["ior"]) and obj.material.model == mat["model"]
            if o["shape"] == "mesh":
                n_meshes += 1
                assert obj.path == (d / o["path"]).resolve() and obj.path.stat().st_size > 0
    assert n_meshes > 0                                             # the mesh branch was exercised


# ------------------------------------------------------------- optional keys: windows, image textures
def _digest(cfg, n: int = 32) -> str:
    import hashlib
    import json

    samples = [{k: v for k, v in randomize_sample(cfg, i).items() if k != "textures"} for i in range(n)]
    return hashlib.sha256(json.dumps(samples, sort_keys=True).encode()).hexdigest()


def test_configs_without_the_optional_keys_draw_the_scenes_they_drew_before_them() -> None:
    """The digests of 32 samples each, computed at commit 3892fac (before window_choices_px and image
    textures existed): existing configurations must keep drawing the same scenes, byte for byte."""
    variant = config_from_dict({"seed": 7, "camera": {"window_px": [512, 384], "window_offset_px": 64},
                                "materials": {"texture_probability": 1.0, "library_probability": 0.2}})
    assert _digest(DatasetConfig()) == "e94630f140c33116709fb1fbc4baca8d8ebbfa83e9b8af6fadb8870ec25d3f83"
    assert _digest(variant) == "3039143aa39d4a769ab601084df6abd673773617cf74dfec6f7966ef952a8ebe"
    assert all(not randomize_sample(variant, i)["textures"] for i in range(32))


def test_the_optional_keys_at_their_neutral_values_leave_a_dataset_identity_as_it_was() -> None:
    from em3d_sim.dataset.config import OPTIONAL_KEYS, config_identity

    ident = config_identity(DatasetConfig())
    for table_name, key in OPTIONAL_KEYS:
        assert key not in ident.get(table_name, {})
        assert key in config_to_dict(DatasetConfig())[table_name]
    assert "discontinuity" not in ident                      # a table of optional keys only goes with them
    used = config_from_dict({"camera": {"window_choices_px": [[256, 256]]}})
    assert config_identity(used)["camera"]["window_choices_px"] == [[256, 256]]


def test_discontinuity_samples_are_steps_and_objects_before_a_plane_from_a_stream_of_their_own() -> None:
    """probability 0 draws the scenes of a config without the table; probability 1 makes every sample a
    step (a block flush on its plane, its height in range, its edge across the window) or an object
    whose bounding sphere stands the drawn gap before the plane; both kinds come, deterministically;
    at 0.5 the samples that are no discontinuity are those of the plain configuration."""
    from em3d_sim.dataset.randomize import _camera

    base = load_config(seed=31)
    off = config_from_dict({"seed": 31, "discontinuity": {"probability": 0.0, "kinds": ["step"]}})
    assert [randomize_sample(off, k) for k in range(8)] == [randomize_sample(base, k) for k in range(8)]
    cfg = config_from_dict({"seed": 31, "camera": {"window_px": [512, 512], "window_offset_px": 128},
                            "discontinuity": {"probability": 1.0}})
    f_px = _camera(cfg.camera.preset).focal_px
    kinds = set()
    for k in range(24):
        scene = randomize_sample(cfg, k)["scene"]
        assert scene == randomize_sample(cfg, k)["scene"]
        front, plane = scene["objects"]
        assert front["score"] and plane["score"] and plane["rotation_deg"] == [0.0, 0.0, 0.0]
        zp = plane["position"][2]
        assert 0.5 <= zp <= 1.8 + 0.4
        if front["name"] == "step":
            kinds.add("step")
            h = front["size"][2]
            assert 0.005 <= h <= 0.1 and front["position"][2] + h / 2 == pytest.approx(zp, abs=1e-12)
            assert zp - h >= 0.5 - 1e-12
            # the block's edge (its +x face, turned about z) holds the optical axis: the riser is seen edge-on
            a = np.radians(front["rotation_deg"][2])
            n = np.array([np.cos(a), np.sin(a)])
            edge = np.asarray(front["position"][:2]) + front["size"][0] / 2 * n
            assert np.dot(edge, n) == pytest.approx(0.0, abs=1e-12)
            fov = scene["camera"]["roi"][2] * zp / f_px
            assert front["size"][0] == pytest.approx(2 * fov)       # and reaches past the window's far side
            towards = np.asarray(plane["position"][:2])             # the window's centre, at the plane
            if np.linalg.norm(towards) > 1e-9:                      # the edge runs toward it, within 30 deg
                cos = abs(np.dot(towards / np.linalg.norm(towards), [-n[1], n[0]]))
                assert cos >= np.cos(np.radians(30.0)) - 1e-9
        else:
            kinds.add("before_plane")
            assert front["shape"] in ("sphere", "box", "cylinder", "disk")
            extent = (front["radius"] if front["shape"] in ("sphere", "disk") else
                      np.linalg.norm(front["size"]) / 2 if front["shape"] == "box" else
                      np.hypot(front["radius"], front["height"] / 2))
            gap = zp - front["position"][2] - extent
            assert 0.005 - 1e-12 <= gap <= 0.2 + 1e-12 and front["position"][2] - extent >= 0.5 - 1e-12
    assert kinds == {"step", "before_plane"}
    half = config_from_dict({"seed": 31, "camera": {"window_px": [512, 512]}, "discontinuity": {"probability": 0.5}})
    plain = config_from_dict({"seed": 31, "camera": {"window_px": [512, 512]}})
    mixed = [randomize_sample(half, k) for k in range(24)]
    disc = [m for m in mixed if m["scene"]["objects"][-1]["name"] == "plane"]
    assert 0 < len(disc) < 24
    for k, m in enumerate(mixed):
        if m not in disc:
            assert m == randomize_sample(plain, k)


def test_window_choices_come_from_a_stream_of_their_own() -> None:
    """One choice equal to window_px draws exactly the scenes of a config without the key (the layout
    stream is untouched); several choices give every choice, only choices, the same per seed."""
    base = load_config(seed=21)
    one = config_from_dict({"seed": 21, "camera": {"window_choices_px": [list(base.camera.window_px)]}})
    assert [randomize_sample(one, k) for k in range(10)] == [randomize_sample(base, k) for k in range(10)]
    choices = [[256, 256], [384, 256], [512, 512]]
    cfg = config_from_dict({"seed": 21, "camera": {"window_choices_px": choices, "window_offset_px": 32}})
    sizes = [tuple(randomize_sample(cfg, k)["scene"]["camera"]["roi"][2:]) for k in range(30)]
    assert set(sizes) == {tuple(c) for c in choices}
    assert sizes == [tuple(randomize_sample(cfg, k)["scene"]["camera"]["roi"][2:]) for k in range(30)]
    with pytest.raises(InputError, match="even"):
        config_from_dict({"camera": {"window_choices_px": [[255, 256]]}})


def test_image_textures_name_their_source_and_span_the_drawn_feature_size(tmp_path) -> None:
    from PIL import Image

    for name, w in (("a.png", 64), ("b.png", 128)):
        Image.fromarray(np.full((32, w), 100, np.uint8)).save(tmp_path / name)
    (tmp_path / "c.toml").write_text(
        'seed = 4\n[materials]\nlibrary_probability = 0.0\ntexture_probability = 1.0\ntexture_kinds = ["image"]\n'
        'texture_images = ["a.png", "b.png"]\ntexture_scale_m = [0.001, 0.002]\ntexture_image_feature_px = 4.0\n')
    cfg = load_config(tmp_path / "c.toml")
    assert cfg.materials.texture_images == (str(tmp_path / "a.png"), str(tmp_path / "b.png"))
    seen = set()
    for k in range(12):
        s = randomize_sample(cfg, k)
        for o in s["scene"]["objects"]:
            tex = o["material"]["texture"]
            assert tex["kind"] == "image" and 0.1 <= tex["contrast"] <= 0.6
            src = s["textures"][tex["path"]]
            width = {"a.png": 64, "b.png": 128}[src.rsplit("/", 1)[-1]]
            feature_m = tex["scale_m"] * 4.0 / width          # 4 of the image's pixels per feature
            assert 0.001 <= feature_m <= 0.002
            seen.add(src)
    assert len(seen) == 2
    with pytest.raises(InputError, match="texture_images"):
        config_from_dict({"materials": {"texture_kinds": ["image"]}})
    with pytest.raises(InputError, match="not found"):
        config_from_dict({"materials": {"texture_images": [str(tmp_path / "none.png")]}})
