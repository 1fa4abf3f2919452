"""Fuzz harness of the error contract (issue 18): every subcommand, run in-process on mutated inputs
(TOML files with wrong types, missing tables, unknown keys and foreign bytes; PNG, NPY and EXR frames
truncated, of the wrong bit depth, channels or size, holding NaN or infinities; impossible paths),
either succeeds with valid outputs or exits 2 with exactly one line on stderr; never a traceback, never
exit 1 (a bug).

Hypothesis drives the mutations, derandomized (the same cases on every run, so CI is deterministic),
with a fixed, modest number of examples per input kind on tiny frames (128 x 128 px, 1 spp).
``EM3D_FUZZ_REPORT=FILE`` appends each case's outcome (command, kind, exit status) as JSON lines.
"""
from __future__ import annotations

import copy
import json
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from em3d_core.cli import main
from em3d_core.io import incomplete_marker, read_exr, read_json, read_raw, write_exr, write_raw_png

pytestmark = pytest.mark.usefixtures("mi")

REPO = Path(__file__).resolve().parents[1]
ROI = "1160,960,128,128"             # a 128 px window on the optical axis


def fuzz(n: int):
    """Hypothesis settings of one harness: ``n`` derandomized examples, no deadline (a case may render)."""
    return settings(max_examples=n, derandomize=True, deadline=None, database=None, print_blob=False,
                    suppress_health_check=list(HealthCheck))


# ---------------------------------------------------------------------------------------- the contract
def run(*args) -> object:
    return CliRunner().invoke(main, [str(a) for a in args])


def check(res, kind: str, valid) -> None:
    """The contract: exit 0 and ``valid()`` holds, or exit 2 and one ``em3d: error:`` line on stderr."""
    text = res.output + res.stderr
    assert "Traceback" not in text, text
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code in (0, 2), (kind, res.exit_code, res.stderr)
    if res.exit_code == 2:
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("em3d: error: "), (kind, res.stderr)
    else:
        valid()
    report = os.environ.get("EM3D_FUZZ_REPORT")
    if report:
        with open(report, "a") as fh:
            fh.write(json.dumps({"kind": kind, "exit": res.exit_code,
                                 "line": res.stderr.strip().splitlines()[-1:] if res.exit_code else []}) + "\n")


def whole(folder: Path, names: list[str], kind: str) -> None:
    """A finished set: every file present and readable, no marker of an unfinished run."""
    assert not (folder / incomplete_marker(kind)).exists()
    for n in names:
        p = folder / n
        assert p.is_file(), p
        if p.suffix == ".json":
            read_json(p)
        elif p.suffix == ".exr":
            assert read_exr(p)
        elif p.suffix == ".png":
            read_raw(p) if n == "raw.png" else p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -------------------------------------------------------------------------------------------- inputs
@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, Path]:
    """A tiny simulated frame and its reconstruction, and the scene that made it."""
    d = tmp_path_factory.mktemp("fuzz")
    assert run("simulate", REPO / "scenes" / "tilted_plane.toml", "--out", d / "sim", "--roi", ROI, "--spp", 1,
               "--quiet").exit_code == 0
    assert run("reconstruct", d / "sim" / "raw.png", "--camera", d / "sim" / "camera.toml", "--out", d / "rec",
               "--no-figures", "--no-progress").exit_code == 0
    (d / "afile").write_text("a file where a folder is expected\n")
    return {"dir": d, "sim": d / "sim", "rec": d / "rec", "afile": d / "afile"}


def _paths(d, prefix=()) -> list[tuple]:
    """Every key of a parsed TOML document (tables and values, in arrays of tables too), as a path."""
    out = []
    items = d.items() if isinstance(d, dict) else enumerate(d) if isinstance(d, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict)):
            out += _paths(v, prefix + (k,))
    return out


#: values of the wrong type or out of range; no large positive numbers (a sample count of 10^6 would
#: render for minutes: the contract is about refusals, not about how long a valid request takes)
WRONG = st.one_of(st.text(max_size=6), st.integers(-3, 3), st.booleans(), st.just(-1.5), st.just(0.0),
                  st.just(float("nan")), st.just(float("inf")), st.lists(st.integers(-2, 2), max_size=3),
                  st.just({}), st.just({"unknown": 1}), st.just("../nowhere/file.toml"))
TOML_MUTATION = st.one_of(
    st.tuples(st.just("delete"), st.integers(0, 10_000)),
    st.tuples(st.just("set"), st.integers(0, 10_000), WRONG),
    st.tuples(st.just("unknown_key"), st.integers(0, 10_000)),
    st.tuples(st.just("bytes"), st.integers(0, 10_000), st.binary(min_size=1, max_size=3)),
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0)),
)


def mutate_toml(path: Path, base: dict, mutation: tuple, *, keep: tuple = ()) -> str:
    """Write ``base`` mutated by ``mutation`` to ``path``; return a short description of the case."""
    op = mutation[0]
    text = tomli_w.dumps(base)
    if op in ("bytes", "truncate"):
        raw = text.encode()
        if op == "bytes":
            at = mutation[1] % len(raw)
            raw = raw[:at] + mutation[2] + raw[at + 1:]
        else:
            raw = raw[:int(mutation[1] * len(raw))]
        path.write_bytes(raw)
        return op
    d = copy.deepcopy(base)
    paths = [p for p in _paths(d) if not any(p[:len(k)] == k for k in keep)]
    key = paths[mutation[1] % len(paths)]
    parent = d
    for k in key[:-1]:
        parent = parent[k]
    if op == "delete":
        del parent[key[-1]]
    elif op == "set":
        parent[key[-1]] = mutation[2]
    else:
        target = parent[key[-1]] if isinstance(parent[key[-1]], dict) else parent
        target["no_such_key"] = 1
    try:
        path.write_text(tomli_w.dumps(d))
    except (TypeError, ValueError):                 # not expressible in TOML: write the base's text
        path.write_text(text)
    return f"{op} {'.'.join(map(str, key))}"


# ----------------------------------------------------------------------------------- mutated TOML
def _mutated_camera(base, d: Path, mutation: tuple) -> tuple[Path, str]:
    """``d`` with ``d/camera.toml``: the base simulation's camera file under ``mutation``; and its kind."""
    cam = tomllib.loads((base["sim"] / "camera.toml").read_text())
    return d, mutate_toml(d / "camera.toml", cam, mutation)


@fuzz(24)
@given(mutation=TOML_MUTATION)
def test_reconstruct_with_a_mutated_camera_file(base, tmp_path_factory, mutation):
    d, kind = _mutated_camera(base, tmp_path_factory.mktemp("cam"), mutation)
    res = run("reconstruct", base["sim"] / "raw.png", "--camera", d / "camera.toml", "--out", d / "rec",
              "--no-figures", "--no-progress")
    check(res, f"reconstruct camera: {kind}", lambda: whole(d / "rec", ["depth.exr", "normals.exr", "result.json"],
                                                             "reconstruct"))
    if res.exit_code == 2:
        assert not (d / "rec").exists()                    # refused before anything is made


@fuzz(8)
@given(mutation=TOML_MUTATION)
def test_polarimetry_with_a_mutated_camera_file(base, tmp_path_factory, mutation):
    d, kind = _mutated_camera(base, tmp_path_factory.mktemp("polcam"), mutation)
    res = run("polarimetry", base["sim"] / "raw.png", "--camera", d / "camera.toml", "--out", d / "pol")
    check(res, f"polarimetry camera: {kind}", lambda: whole(d / "pol", ["polarimetry.exr", "polarimetry.json"],
                                                             "polarimetry"))


@fuzz(16)
@given(mutation=TOML_MUTATION)
def test_simulate_a_mutated_scene(base, tmp_path_factory, mutation):
    """The window and the samples come from the command line (a tiny render whatever the file says)."""
    d = tmp_path_factory.mktemp("scene")
    scene = tomllib.loads((REPO / "scenes" / "tilted_plane.toml").read_text())
    # image textures resolve from the scene's folder: the mutated file sits beside the original
    target = REPO / "scenes" / f".fuzz-{d.name}.toml"
    try:
        kind = mutate_toml(target, scene, mutation)
        res = run("simulate", target, "--out", d / "sim", "--roi", ROI, "--spp", 1, "--quiet")
    finally:
        target.unlink(missing_ok=True)
    check(res, f"simulate scene: {kind}",
          lambda: whole(d / "sim", ["raw.png", "camera.toml", "truth.exr", "stokes.exr", "meta.json"], "simulate"))


@fuzz(5)
@given(mutation=TOML_MUTATION)
def test_dataset_generate_with_a_mutated_config(base, tmp_path_factory, mutation):
    """One sample of a 64 px window at 1 spp (--n 1 whatever the file says)."""
    d = tmp_path_factory.mktemp("dsconf")
    cfg = {"n": 1, "seed": 3, "camera": {"window_px": [64, 64], "spp": 1}}
    kind = mutate_toml(d / "config.toml", cfg, mutation, keep=(("n",), ("camera", "window_px"), ("camera", "spp")))
    res = run("dataset", "generate", d / "config.toml", "--out", d / "ds", "--n", 1, "--workers", 1, "--quiet")

    def valid():
        assert run("dataset", "verify", d / "ds").exit_code == 0
    check(res, f"dataset config: {kind}", valid)


@fuzz(12)
@given(mutation=TOML_MUTATION)
def test_bench_with_a_mutated_gates_file(base, tmp_path_factory, monkeypatch_module, mutation):
    """A gates file of the quick suite, mutated: refused in one line before anything runs, or accepted
    (the suite itself is not run here: its start is the success)."""
    d = tmp_path_factory.mktemp("gates")
    gates = {"quick": tomllib.loads((REPO / "benchmark" / "gates.toml").read_text())["quick"]}
    kind = mutate_toml(d / "gates.toml", gates, mutation)
    res = run("bench", "--suite", "quick", "--gates", d / "gates.toml", "--out", d / "b")
    if res.exit_code == 99:                                # accepted: the suite would run now
        res.exit_code = 0
    check(res, f"bench gates: {kind}", lambda: None)


@pytest.fixture(scope="module")
def monkeypatch_module():
    """``run_suite`` replaced by an exit with status 99: a gates file that reaches it was accepted."""
    import click

    import benchmark.runner as runner

    mp = pytest.MonkeyPatch()

    def started(*args, **kwargs):
        raise click.exceptions.Exit(99)
    mp.setattr(runner, "run_suite", started)
    yield mp
    mp.undo()


# ------------------------------------------------------------------------------ mutated frames
FRAME_MUTATION = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 0.99)),
    st.tuples(st.just("bytes"), st.integers(0, 10**6), st.binary(min_size=1, max_size=4)),
    st.tuples(st.just("uint8"), st.just(0)),
    st.tuples(st.just("rgb"), st.sampled_from([3, 4])),
    st.tuples(st.just("crop"), st.tuples(st.integers(1, 127), st.integers(1, 127))),
    st.tuples(st.just("constant"), st.sampled_from([0, 1, 200, 4095, 65535])),
    st.tuples(st.just("npy"), st.sampled_from(["float32", "float64", "int32", "uint16", "bool"]),
              st.sampled_from([None, np.nan, np.inf, -np.inf, -1.0])),
    st.tuples(st.just("empty"), st.just(0)),
)


def mutate_frame(folder: Path, raw: np.ndarray, m: tuple) -> tuple[Path, str]:
    op = m[0]
    png = folder / "raw.png"
    if op in ("truncate", "bytes", "empty"):
        write_raw_png(png, raw)
        data = png.read_bytes()
        if op == "truncate":
            data = data[:int(m[1] * len(data))]
        elif op == "bytes":
            at = m[1] % len(data)
            data = data[:at] + m[2] + data[at + 1:]
        else:
            data = b""
        png.write_bytes(data)
        return png, op
    import imageio.v3 as iio

    if op == "uint8":
        iio.imwrite(png, (raw >> 4).astype(np.uint8))
    elif op == "rgb":
        iio.imwrite(png, np.repeat((raw >> 4).astype(np.uint8)[..., None], m[1], axis=-1))
    elif op == "crop":
        write_raw_png(png, raw[:m[1][0], :m[1][1]])
    elif op == "constant":
        write_raw_png(png, np.full(raw.shape, m[1], np.uint16))
    else:
        a = raw.astype(m[1])
        if m[2] is not None and a.dtype.kind == "f":
            a[10:20, 30:40] = m[2]
        np.save(folder / "raw.npy", a)
        return folder / "raw.npy", f"npy {m[1]} {m[2]}"
    return png, f"{op} {m[1]}"


@fuzz(20)
@given(mutation=FRAME_MUTATION)
def test_reconstruct_and_polarimetry_of_a_mutated_frame(base, tmp_path_factory, mutation):
    d = tmp_path_factory.mktemp("frame")
    frame, kind = mutate_frame(d, read_raw(base["sim"] / "raw.png"), mutation)
    cam = base["sim"] / "camera.toml"
    res = run("reconstruct", frame, "--camera", cam, "--out", d / "rec", "--no-figures", "--no-progress")
    check(res, f"reconstruct frame: {kind}", lambda: whole(d / "rec", ["depth.exr", "normals.exr", "result.json"],
                                                            "reconstruct"))
    res = run("polarimetry", frame, "--camera", cam, "--out", d / "pol")
    check(res, f"polarimetry frame: {kind}", lambda: whole(d / "pol", ["polarimetry.exr", "polarimetry.json"],
                                                            "polarimetry"))
    res = run("reconstruct", base["sim"] / "raw.png", "--camera", cam, "--mask", frame, "--out", d / "masked",
              "--no-figures", "--no-progress")
    check(res, f"reconstruct mask: {kind}", lambda: whole(d / "masked", ["depth.exr", "result.json"], "reconstruct"))


EXR_MUTATION = st.tuples(
    st.sampled_from(["truth.exr", "depth.exr"]),
    st.one_of(
        st.tuples(st.just("truncate"), st.floats(0.0, 0.99)),
        st.tuples(st.just("drop"), st.integers(0, 10)),
        st.tuples(st.just("values"), st.integers(0, 10), st.sampled_from([np.nan, np.inf, -np.inf, -1.0, 0.0, 1e30])),
        st.tuples(st.just("crop"), st.integers(2, 60)),
    ))


@fuzz(16)
@given(mutation=EXR_MUTATION)
def test_score_against_a_mutated_exr(base, tmp_path_factory, mutation):
    import shutil

    d = tmp_path_factory.mktemp("exr")
    sim, rec = d / "sim", d / "rec"
    shutil.copytree(base["sim"], sim)
    shutil.copytree(base["rec"], rec)
    name, m = mutation
    path = (sim if name == "truth.exr" else rec) / name
    ch = read_exr(path)
    keys = sorted(ch)
    if m[0] == "truncate":
        data = path.read_bytes()
        path.write_bytes(data[:int(m[1] * len(data))])
    elif m[0] == "drop":
        del ch[keys[m[1] % len(keys)]]
        write_exr(path, ch)
    elif m[0] == "values":
        k = keys[m[1] % len(keys)]
        ch[k] = ch[k].copy()
        ch[k][5:15, 5:25] = m[2]
        write_exr(path, ch)
    else:
        write_exr(path, {k: v[:m[1], :m[1] + 2] for k, v in ch.items()})
    res = run("score", rec, "--truth", sim, "--out", d / "m")
    check(res, f"score {name}: {m[0]} {m[1:]}", lambda: whole(d / "m", ["metrics.json"], "score"))


# --------------------------------------------------------------------------------- impossible paths
def _impossible(base) -> dict[str, Path]:
    d = base["dir"]
    (d / "empty.toml").write_bytes(b"")
    (d / "adir.png").mkdir(exist_ok=True)
    return {"missing": d / "no" / "such.file", "folder": d / "adir.png", "empty": d / "empty.toml",
            "under_a_file": base["afile"] / "sub", "proc": Path("/proc/x"), "dev_null": Path("/dev/null/x"),
            "too_long": d / ("n" * 300)}


#: every subcommand with its path arguments: (argument list with {IN} or {OUT} where the bad path goes)
COMMANDS = {
    "camera": [["camera", "--preset", "{IN}"]],
    "polarimetry": [["polarimetry", "{IN}", "--camera", "{CAM}", "--out", "{TMP}"],
                    ["polarimetry", "{RAW}", "--camera", "{IN}", "--out", "{TMP}"],
                    ["polarimetry", "{RAW}", "--camera", "{CAM}", "--out", "{OUT}"]],
    "reconstruct": [["reconstruct", "{IN}", "--camera", "{CAM}", "--out", "{TMP}", "--no-figures"],
                    ["reconstruct", "{RAW}", "--camera", "{IN}", "--out", "{TMP}", "--no-figures"],
                    ["reconstruct", "{RAW}", "--camera", "{CAM}", "--mask", "{IN}", "--out", "{TMP}", "--no-figures"],
                    ["reconstruct", "{RAW}", "--camera", "{CAM}", "--out", "{OUT}", "--no-figures"]],
    "score": [["score", "{IN}", "--truth", "{SIM}"], ["score", "{REC}", "--truth", "{IN}", "--out", "{TMP}"],
              ["score", "{REC}", "--truth", "{SIM}", "--out", "{OUT}"]],
    "simulate": [["simulate", "{IN}", "--out", "{TMP}", "--quiet"],
                 ["simulate", "{SCENE}", "--out", "{OUT}", "--roi", ROI, "--spp", "1", "--quiet"]],
    "psf": [["psf", "--camera", "{IN}", "--out", "{TMP}"], ["psf", "import", "{IN}", "--camera", "{CAM}", "--out", "{TMP}"],
            ["psf", "import", "{SIM}", "--camera", "{CAM}", "--out", "{OUT}"]],
    "dataset": [["dataset", "generate", "{IN}", "--out", "{TMP}", "--quiet"], ["dataset", "verify", "{IN}"],
                ["dataset", "preview", "{IN}"], ["dataset", "generate", "--out", "{OUT}", "--n", "1", "--quiet"]],
    "bench": [["bench", "--suite", "quick", "--gates", "{IN}", "--out", "{TMP}"],
              ["bench", "--suite", "quick", "--cache-dir", "{OUT}", "--out", "{TMP}"],
              ["bench", "--suite", "quick", "--out", "{OUT}"]],
    "demo": [["demo", "--scene", "{IN}", "--out", "{TMP}"], ["demo", "--out", "{OUT}", "--window", "64", "--spp", "1"]],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_impossible_paths_are_one_line(base, tmp_path, command, monkeypatch_module):
    """Every path argument of every subcommand, given a path that cannot be: missing, a folder for a
    file, an empty file, below a file, in /proc or /dev/null, a name longer than the system allows.
    (``bench`` that gets past its inputs reaches the stubbed suite run: exit 99, counted a success.)"""
    bad = _impossible(base)
    fill = {"CAM": base["sim"] / "camera.toml", "RAW": base["sim"] / "raw.png", "SIM": base["sim"],
            "REC": base["rec"], "SCENE": REPO / "scenes" / "tilted_plane.toml"}
    for template in COMMANDS[command]:
        slot = "{IN}" if "{IN}" in template else "{OUT}"
        for label, path in bad.items():
            if slot == "{OUT}" and label in ("missing", "empty", "folder"):
                continue                                        # creatable, or a folder: valid outputs
            if template[:2] == ["dataset", "generate"] and label == "empty":
                continue                                        # an empty configuration is the default one
            out = tmp_path / f"{label}-{len(template)}"
            args = [str(path) if a == slot else str(out) if a == "{TMP}" else
                    str(fill[a[1:-1]]) if a.startswith("{") else a for a in template]
            res = run(*args)
            if res.exit_code == 99:
                res.exit_code = 0
            check(res, f"{command} {slot} {label}", lambda: None)
            assert res.exit_code == 2 or (command == "bench" and res.exit_code == 0), \
                (args, res.exit_code, res.stderr)
