"""The simulation cache of the benchmark: one folder per simulated frame, keyed by content.

The key hashes what determines the frame: the resolved scene (every object, material, light and
render setting, and the bytes of mesh and texture files), the camera file the simulator starts from
(preset, window, calibration) and the simulator's version (the package version and the source of
``em3d_sim`` and the core modules it uses). A second run with the same inputs only reconstructs; any
change to the scene, camera or simulator code simulates again.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import tomllib
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

#: core files whose content changes what the simulator writes (the sensor model uses the polarizer
#: forward model, the camera model and the material library)
SIMULATOR_CORE_FILES = ("em3d_core/camera.py", "em3d_core/stokes.py", "em3d_core/mosaic.py",
                        "em3d_core/io.py", "em3d_core/materials.toml")
#: em3d_sim's files that never change a simulated frame: the dataset engine (a generated run's scene is
#: in its key already) and the Dask cluster helpers
SIMULATOR_EXCLUDED = ("em3d_sim/dataset/", "em3d_sim/cluster.py")


def default_cache_dir() -> Path:
    """``$EM3D_CACHE_DIR/bench`` or ``~/.cache/em3d/bench``."""
    base = os.environ.get("EM3D_CACHE_DIR")
    return (Path(base) if base else Path.home() / ".cache" / "em3d") / "bench"


@lru_cache(maxsize=1)
def simulator_version() -> str:
    """Package version plus a short hash of the simulator's source files (less :data:`SIMULATOR_EXCLUDED`)."""
    try:
        ver = version("em3d")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
        ver = "0+source"
    h = hashlib.sha256()
    sim_dir = _package_dir("em3d_sim")
    files = [(f"em3d_sim/{f.relative_to(sim_dir).as_posix()}", f) for f in sorted(sim_dir.rglob("*.py"))]
    files = [(name, f) for name, f in files if not name.startswith(SIMULATOR_EXCLUDED)]
    files += [(name, _package_dir("em3d_core") / name.removeprefix("em3d_core/")) for name in SIMULATOR_CORE_FILES]
    for name, f in files:
        if f.is_file():
            h.update(name.encode())
            h.update(f.read_bytes())
    return f"{ver}+{h.hexdigest()[:12]}"


def _package_dir(name: str) -> Path:
    """The folder of the installed (or checked-out) package ``name``, found without importing it."""
    return Path(importlib.util.find_spec(name).origin).parent


def file_digest(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def simulation_key(scene_dict: dict[str, Any], camera_toml: str, *, seed: int | None = None) -> str:
    """Content key (hex, 24 characters) of one simulation.

    Parameters
    ----------
    scene_dict : the resolved scene (``Scene.to_dict()``); its ``path`` is ignored and every file path
        inside it is replaced by the file's SHA-256, so moving a checkout keeps the cache valid.
    camera_toml : the camera file text the simulator starts from (``camera_to_toml(scene.build_camera())``);
        the file it names, ``calibration.psf_stack`` (an absolute path in a preset's camera), counts by
        its SHA-256 too, not by where the checkout lies.
    seed : the noise seed, when it is not the scene's own.
    """
    clean = _with_file_digests({k: v for k, v in scene_dict.items() if k != "path"})
    camera = tomllib.loads(camera_toml)
    stack = camera.get("calibration", {}).get("psf_stack")
    if isinstance(stack, str) and stack and Path(stack).is_file():
        camera["calibration"]["psf_stack"] = file_digest(stack)
    payload = json.dumps({"scene": clean, "camera": camera, "seed": seed,
                          "simulator": simulator_version()}, sort_keys=True, default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def _with_file_digests(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: (file_digest(v) if k == "path" and isinstance(v, str) and Path(v).is_file()
                    else _with_file_digests(v)) for k, v in x.items()}
    if isinstance(x, list):
        return [_with_file_digests(v) for v in x]
    return x
