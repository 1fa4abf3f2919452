"""The em3d entry point: help, plugin subcommands, bad input as one line and exit status 2."""
from __future__ import annotations

import subprocess
import sys
import tomllib

from click.testing import CliRunner

from em3d_core.cli import main


def test_help_lists_core_and_plugin_commands():
    res = CliRunner().invoke(main, ["--help"])
    assert res.exit_code == 0
    for name in ("camera", "psf", "simulate", "bench", "dataset"):
        assert name in res.output


def test_camera_prints_valid_toml():
    res = CliRunner().invoke(main, ["camera", "--preset", "em3d-prototype"])
    assert res.exit_code == 0
    data = tomllib.loads(res.output)
    assert data["sensor"]["width_px"] == 2448 and data["sensor"]["pixel_pitch_m"] == 3.45e-6


def test_input_error_is_one_line_exit_2():
    """A real process: the message is one line on stderr, no traceback, status 2."""
    code = ("import sys; from em3d_core.cli import main; from em3d_core.errors import InputError\n"
            "import click\n"
            "@main.command('boom')\n"
            "def boom():\n"
            "    raise InputError('unphysical value', path='cam.toml', field='sensor.pixel_pitch_m')\n"
            "sys.exit(main(['boom']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "em3d: error: cam.toml: sensor.pixel_pitch_m: unphysical value"
    assert "Traceback" not in proc.stderr


def _imported(args: list[str]) -> tuple[subprocess.CompletedProcess, set[str]]:
    """Run ``em3d ARGS`` in a fresh interpreter; its result and the modules it imported."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "em3d_core.cli", *args],
                          capture_output=True, text=True)
    mods = {line.split("|")[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    return proc, mods


PLUGIN_PACKAGES = {"em3d_sim", "benchmark", "mitsuba", "drjit", "dask", "distributed", "trimesh"}


def test_reconstruct_loads_only_its_own_command(tmp_path):
    """`em3d reconstruct` imports no plugin; its --help not even numpy, the numerics or importlib.metadata."""
    proc, mods = _imported(["reconstruct", "--help"])
    assert proc.returncode == 0 and "--no-figures" in proc.stdout
    assert not {m.split(".")[0] for m in mods} & (PLUGIN_PACKAGES | {"numpy"})
    assert "importlib.metadata" not in mods and "em3d_core.reconstruct" not in mods

    import numpy as np

    from em3d_core.camera import preset_camera
    from em3d_core.io import write_raw_png

    cam = tmp_path / "camera.toml"
    cam.write_text(CliRunner().invoke(main, ["camera"]).output)
    write_raw_png(tmp_path / "black.png", np.zeros(preset_camera("em3d-prototype").frame_shape, np.uint16))
    proc, mods = _imported(["reconstruct", str(tmp_path / "black.png"), "--camera", str(cam),
                            "--out", str(tmp_path / "out")])
    assert proc.returncode == 2 and "the frame is black" in proc.stderr     # refused by the numerics' checks
    assert "em3d_core.reconstruct" in mods
    assert not {m.split(".")[0] for m in mods} & PLUGIN_PACKAGES
    assert not (tmp_path / "out").exists()
