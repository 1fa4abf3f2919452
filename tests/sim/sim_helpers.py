"""Helpers shared by the simulator tests (engineer C's area): small virtual cameras, synthetic PSFs."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from em3d_core.psf_stack import PSFStack

DATA = Path(__file__).parent / "data"


def synthetic_dh_stack(*, pitch_m: float = 3.45e-6, n_depths: int = 8, half: int = 10, sep_px: float = 4.0,
                       sigma_px: float = 1.5, z_range: tuple[float, float] = (0.4, 3.0)) -> PSFStack:
    """A normalized two-lobe kernel per depth (uniform in 1/z), rotating with depth: stands in for the
    DH PSF where only linearity and normalization matter."""
    depths = 1 / np.linspace(1 / z_range[0], 1 / z_range[1], n_depths)
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1].astype(float)
    kernels = []
    for i in range(n_depths):
        th = np.pi * i / n_depths
        dx, dy = sep_px * np.cos(th), sep_px * np.sin(th)
        k = (np.exp(-((xx - dx) ** 2 + (yy - dy) ** 2) / (2 * sigma_px**2))
             + np.exp(-((xx + dx) ** 2 + (yy + dy) ** 2) / (2 * sigma_px**2)))
        kernels.append(k / k.sum())
    return PSFStack(depths_m=depths, psf=np.array(kernels), pixel_pitch_m=pitch_m, wavelengths_m=np.array([800e-9]))


def small_camera_table(width: int = 128, height: int = 96, *, focal_length_m: float = 0.0012) -> dict:
    """``[camera]`` table of a small virtual sensor with a short lens (wide field, true pitch)."""
    return {"preset": "em3d-prototype", "sensor": {"width_px": width, "height_px": height},
            "optics": {"focal_length_m": focal_length_m, "focus_distance_m": 1.0}}


def wait_for_records(proc: subprocess.Popen, out: Path, count: int, timeout_s: float = 240.0) -> int:
    """Wait until the dataset at ``out`` has ``count`` manifest lines (returns how many); fails the test
    when ``proc`` (a running ``generate``) ends first or the time runs out."""
    from em3d_sim.dataset.manifest import Manifest

    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        n = len(list(Manifest(out).lines()))
        if n >= count:
            return n
        if proc.poll() is not None:
            pytest.fail(f"generate ended (status {proc.returncode}) before it could be stopped:\n"
                        f"{proc.stdout.read()}")
        time.sleep(0.05)
    pytest.fail("no samples finished in time")


def session_gone(pgid: int, timeout_s: float = 30.0) -> bool:
    """Whether every process of a stopped client's session (its Dask workers) has exited; SIGKILLs what
    is left after ``timeout_s`` (no workers are left behind) and returns False."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    os.killpg(pgid, signal.SIGKILL)
    return False
