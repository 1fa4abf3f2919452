"""Scene files: validation (errors name the file and the key) and the Mitsuba dict factory."""
from __future__ import annotations

import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner

from em3d_core.cli import main
from em3d_core.errors import InputError
from em3d_sim.materials import DEPOLARIZING_BSDFS
from em3d_sim.mitsuba_scene import Window, build_scene_dict, object_rotation
from em3d_sim.scene import load_scene

from sim_helpers import DATA, small_camera_table


def _scene(**over):
    d = {"name": "t", "camera": small_camera_table(), "lights": [{"kind": "ambient"}],
         "objects": [{"name": "ball", "shape": "sphere", "radius": 0.1, "position": [0, 0, 1.0], "material": "wood"}]}
    d.update(over)
    return d


def _write(tmp_path, data, name="scene.toml"):
    p = tmp_path / name
    p.write_text(tomli_w.dumps(data))
    return p


def _obj(**kw):
    o = {"name": "o", "shape": "sphere", "radius": 0.1, "position": [0, 0, 1.0], "material": "wood"}
    o.update(kw)
    return o


@pytest.mark.parametrize("objects, field, words", [
    ([_obj(colour="red")], "objects[0].colour", "unknown key"),
    ([_obj(radius="big")], "objects[0].radius", "number"),
    ([_obj(radius=-0.1)], "objects[0].radius", "positive"),
    ([_obj(shape="box", radius=None, size=[0.1, 0.0, 0.1])], "objects[0].size[1]", "positive"),
    ([_obj(material="unobtainium")], "objects[0].material", "unknown material"),
    ([_obj(shape="mesh", radius=None, path="nothere.obj")], "objects[0].path", "not found"),
    ([_obj(shape="torus")], "objects[0].shape", "unknown shape"),
    ([_obj(score="yes")], "objects[0].score", "true or false"),
    ([_obj(material={"model": "lambert", "ior": 1.5})], "objects[0].material.model", "unknown model"),
    ([_obj(material={"model": "plastic", "ior": 1.5, "texture": {"kind": "noise", "scale_m": 0}})],
     "objects[0].material.texture.scale_m", "positive"),
])
def test_validation_names_file_and_key(tmp_path, objects, field, words):
    objects = [{k: v for k, v in o.items() if v is not None} for o in objects]
    p = _write(tmp_path, _scene(objects=objects))
    with pytest.raises(InputError) as err:
        load_scene(p)
    assert err.value.path == str(p)
    assert err.value.field == field
    assert words in str(err.value)


def test_top_level_and_light_errors(tmp_path):
    p = _write(tmp_path, _scene(rendr={"spp": 4}))
    with pytest.raises(InputError, match="rendr"):
        load_scene(p)
    p = _write(tmp_path, _scene(lights=[{"kind": "laser"}]))
    with pytest.raises(InputError, match="lights\\[0\\].kind"):
        load_scene(p)
    p = _write(tmp_path, _scene(render={"spp": 0}))
    with pytest.raises(InputError, match="render.spp"):
        load_scene(p)


def test_cli_bad_scene_exits_2_with_one_line(tmp_path):
    p = _write(tmp_path, _scene(objects=[_obj(radius=0)]))
    res = CliRunner().invoke(main, ["simulate", str(p), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.strip().splitlines() if ln]
    assert len(lines) == 1 and "objects[0].radius" in lines[0] and str(p) in lines[0]


def test_cli_never_overwrites_without_force(tmp_path):
    p = _write(tmp_path, _scene())
    out = tmp_path / "out"
    out.mkdir()
    (out / "raw.png").write_bytes(b"precious")
    res = CliRunner().invoke(main, ["simulate", str(p), "--out", str(out)])
    assert res.exit_code == 2 and "--force" in res.output
    assert (out / "raw.png").read_bytes() == b"precious"
    res = CliRunner().invoke(main, ["simulate", str(p), "--out", str(tmp_path / "o2"), "--roi", "1,2,3"])
    assert res.exit_code == 2 and "--roi" in res.output


def test_mesh_path_relative_to_scene_file_and_units():
    sc = load_scene(DATA / "small_scene.toml")
    tetra = next(o for o in sc.objects if o.shape == "mesh")
    assert tetra.path == (DATA / "tetra.obj").resolve() and tetra.units == "mm"
    cam = sc.build_camera()
    win = Window(roi=cam.sensor.roi, margin=4, full_size=(160, 128), focal_px=cam.focal_px)
    d, owner = build_scene_dict(sc, win, spp=4, seed=0)
    mesh = d[f"obj{tetra.id:03d}_mesh"]
    v = mesh["vertices"] - np.asarray(tetra.position)
    # 80 mm across in x (mm units), centred on its bounding box, then turned 20 deg about y
    r = object_rotation(tetra.rotation_deg)[:3, :3]
    v_local = v @ r   # undo the rotation (r orthonormal)
    assert np.allclose(np.ptp(v_local, axis=0), [0.08, 0.08, 0.06], atol=1e-6)
    assert np.allclose(v_local.min(0) + v_local.max(0), 0, atol=1e-6)
    assert set(owner.values()) == {o.id for o in sc.objects}


def test_dict_factory_uses_only_polarizing_bsdfs_and_faces_planes_to_camera():
    sc = load_scene(DATA / "small_scene.toml")
    cam = sc.build_camera()
    win = Window(roi=(16, 8, 64, 48), margin=6, full_size=(160, 128), focal_px=cam.focal_px)
    d, _ = build_scene_dict(sc, win, spp=4, seed=0)

    types = set()

    def walk(x):
        if isinstance(x, dict):
            if "type" in x:
                types.add(x["type"])
            for v in x.values():
                walk(v)
    walk(d)
    assert not types & DEPOLARIZING_BSDFS
    assert {"pplastic", "roughconductor", "stokes", "aov", "path"} <= types
    assert d["integrator"]["type"] == "stokes" and d["integrator"]["nested"]["type"] == "aov"
    wall = next(o for o in sc.objects if o.name == "wall")
    tw = d[f"obj{wall.id:03d}_plane"]["to_world"]
    normal = tw[:3, :3] @ np.array([0, 0, 1.0])
    assert normal[2] < 0 and np.allclose(normal / np.linalg.norm(normal), [0, 0, -1])
    film = d["sensor"]["film"]
    # the film is the full sensor plus the margin; the crop is the window plus the margin
    assert (film["width"], film["height"]) == (160 + 12, 128 + 12)
    assert (film["crop_offset_x"], film["crop_offset_y"], film["crop_width"], film["crop_height"]) == (16, 8, 76, 60)
    # cylinder axis along +y (vertical in the image), with two caps
    can = next(o for o in sc.objects if o.name == "can")
    tube = d[f"obj{can.id:03d}_tube"]["to_world"]
    axis = tube[:3, :3] @ np.array([0, 0, 1.0])
    assert np.allclose(axis / np.linalg.norm(axis), [0, 1, 0], atol=1e-12)
    assert f"obj{can.id:03d}_cap0" in d and f"obj{can.id:03d}_cap1" in d


def test_rotation_order_x_then_y_then_z():
    # x by 90 then z by 90: +y -> +z (by x) -> +z (z leaves it); +z -> -y (by x) -> +x (by z)
    r = object_rotation((90.0, 0.0, 90.0))[:3, :3]
    assert np.allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    assert np.allclose(r @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_textures_follow_the_seed_and_low_texture_is_low_contrast():
    sc = load_scene(DATA / "small_scene.toml")
    cam = sc.build_camera()
    win = Window(roi=cam.sensor.roi, margin=4, full_size=(160, 128), focal_px=cam.focal_px)
    d1, _ = build_scene_dict(sc, win, spp=4, seed=0)
    d2, _ = build_scene_dict(sc, win, spp=4, seed=0)
    d3, _ = build_scene_dict(sc, win, spp=4, seed=1)
    ball = next(o for o in sc.objects if o.name == "ball")       # cardboard: low texture
    key = f"obj{ball.id:03d}_sphere"
    t1 = d1[key]["bsdf"]["bsdf"]["diffuse_reflectance"]["data"]
    assert np.array_equal(t1, d2[key]["bsdf"]["bsdf"]["diffuse_reflectance"]["data"])
    assert not np.array_equal(t1, d3[key]["bsdf"]["bsdf"]["diffuse_reflectance"]["data"])
    michelson = (t1.max() - t1.min()) / (t1.max() + t1.min())
    assert michelson <= 0.031 and np.isclose(t1.mean(), 0.55, rtol=0.01)


def test_image_and_checker_textures(tmp_path):
    import imageio.v3 as iio

    from em3d_sim.mitsuba_scene import albedo_texture
    from em3d_sim.materials import material_from_dict

    img = np.tile(np.array([[50, 150]], np.uint8), (8, 4))
    iio.imwrite(tmp_path / "stripes.png", img)
    m = material_from_dict({"model": "diffuse_polarized", "ior": 1.5, "albedo": 0.4,
                            "texture": {"kind": "image", "path": "stripes.png", "scale_m": 0.01, "contrast": 1.0}},
                           key="m", base_dir=tmp_path)
    tex = albedo_texture(m, (0.05, 0.02), np.random.default_rng(0))
    assert np.allclose(np.unique(tex["data"]), [0.4 * 0.5, 0.4 * 1.5])      # the image, mean = albedo
    assert np.allclose(np.diag(tex["to_uv"])[:2], [5.0, 2.0])              # one image per 10 mm
    m = material_from_dict({"model": "plastic", "ior": 1.5, "albedo": 0.5,
                            "texture": {"kind": "checker", "scale_m": 0.005, "contrast": 0.2}}, key="m")
    tex = albedo_texture(m, (0.1, 0.1), np.random.default_rng(0))
    assert np.allclose(np.unique(tex["data"]), [0.4, 0.6]) and tex["filter_type"] == "nearest"
    assert np.isclose(tex["to_uv"][0, 0], 0.1 / 0.01)                      # period = two squares


@pytest.mark.parametrize("suffix", ["ply", "glb"])
def test_mesh_formats_load_alike(tmp_path, suffix):
    import dataclasses

    import trimesh

    from em3d_sim.mitsuba_scene import load_mesh

    sc = load_scene(DATA / "small_scene.toml")
    tetra = next(o for o in sc.objects if o.shape == "mesh")
    mesh = trimesh.load(tetra.path, force="mesh", process=False)
    other = tmp_path / f"tetra.{suffix}"
    mesh.export(other)
    v0, f0, *_ = load_mesh(tetra)
    v1, f1, *_ = load_mesh(dataclasses.replace(tetra, path=other))
    # same triangles (GLB may re-index vertices): compare the sorted corner coordinates
    tri0 = np.sort(v0[f0].reshape(-1, 3), axis=0)
    tri1 = np.sort(v1[f1].reshape(-1, 3), axis=0)
    assert np.allclose(tri0, tri1, atol=1e-6)


def test_inline_material_from_a_library_base(tmp_path):
    p = _write(tmp_path, _scene(objects=[_obj(material={"base": "wood", "albedo": 0.2})]))
    m = load_scene(p).objects[0].material
    assert (m.name, m.model, m.ior, m.albedo) == ("wood", "diffuse_polarized", 1.56, 0.2)
    assert m.texture is not None and m.texture.kind == "noise"


def test_ambient_and_sky_share_one_environment():
    sc = load_scene(DATA / "small_scene.toml")
    from em3d_sim.scene import Light
    import dataclasses

    sc = dataclasses.replace(sc, lights=(Light(kind="ambient", intensity=0.3), Light(kind="sun", intensity=2.0)))
    cam = sc.build_camera()
    win = Window(roi=cam.sensor.roi, margin=2, full_size=(160, 128), focal_px=cam.focal_px)
    d, _ = build_scene_dict(sc, win, spp=4, seed=0)
    envs = [v for v in d.values() if isinstance(v, dict) and v.get("type") == "constant"]
    assert len(envs) == 1 and envs[0]["radiance"] == pytest.approx(0.3 + 0.2)
    assert any(isinstance(v, dict) and v.get("type") == "directional" for v in d.values())


def test_camera_reconstruction_overrides_merge_into_the_preset_stage_tables(tmp_path):
    """``[camera.reconstruction.cue]`` changes the named settings and keeps the preset's others; a
    flat ``[camera.reconstruction]`` key (the layout before the grouping) lands in the same table, with a
    deprecation note."""
    import pytest

    grouped = load_scene(_write(tmp_path, _scene(camera={"preset": "em3d-prototype", "reconstruction": {
        "cue": {"confidence_threshold": 0.3}, "integration": {"prior_weight": 1e-3}}}))).build_camera()
    rec = grouped.reconstruction
    assert rec.cue.confidence_threshold == 0.3 and rec.integration.prior_weight == 1e-3
    assert rec.cue.window_px == 96 and rec.cue.cue_rescue_floor == 0.15 and rec.integration.integration_downsample == 2
    with pytest.warns(FutureWarning, match="deprecated"):
        flat = load_scene(_write(tmp_path, _scene(camera={"preset": "em3d-prototype", "reconstruction": {
            "confidence_threshold": 0.3, "prior_weight": 1e-3}}), name="flat.toml")).build_camera()
    assert flat.reconstruction == rec
