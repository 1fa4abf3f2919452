"""Study: the improved method's surface index n_s on a simulated diffuse_polarized sphere, end to end.

For each true index (default 1.4, 1.5, 1.6, 1.7, 1.8) a textured ``diffuse_polarized`` sphere
(``scenes/calibration_sphere.toml`` with its radius, position, index, the wall's depth and the
simulator's depth layers replaced) is simulated on a sensor window at the true pitch (Mitsuba,
layered DH-PSF imaging, sensor noise), reconstructed with ``method="improved"``, and the sphere's
segment (the label holding most of its scored truth pixels) reports its claimed n_s, the relief
fit's 1-sigma uncertainty ``n_s_sigma``, whether the index is claimed (``n_s_resolved``) and the
error against the true index.

``fit`` is the relief fit's index before the claim test (what ``n_s`` would be if claimed), and
beside it the same fit with the windows' plain squared-Hann model (no S0^2 energy weight, the
model before it). ``--diagnose`` adds, per index, the relief fit re-run with error sources removed
(same segment, same windows, same fit):

- ``cue=truth``: the cue's window depths replaced by the truth depth averaged over each window as
  the cepstrum weighs it (squared Hann times the pinhole S0^2,
  :func:`em3d_core.surface_index.window_average_matrix`): what is left is the polarization side
  (DoLP blur, noise, debias, zenith model) and the estimator;
- ``cue=truth, plain windows``: the same truth without the S0^2 weight (the fit's model is then
  wrong by the energy weighting);
- ``cue=layered truth``: the truth imaged at the simulator's depth layers (their 1/z mid-points):
  the layering's share of the cue error;
- ``cue=truth, dolp=noiseless``: also the DoLP of the blurred, noiseless Stokes (``stokes.exr``
  S*_blur): what the sensor noise and its debias add is gone;
- ``cue=truth, dolp=pinhole``: the DoLP before the PSF (S0, S1, S2; Eq. 2 up to the render's
  sampling noise): the estimator's own floor (window model, integration, limb band);
- ``dolp=pinhole``: the real cue with the pinhole DoLP: what is left is the cue;

and the cue's per-window error against the truth averages: median bias and robust spread (mm), by
the truth zenith at the window centre (the slope-dependent bias of the cepstrum).

Defaults (chosen so that the cue sees the sphere at all; measured at 1024 px, n = 1.5): no wall
(with the scene's wall at 0.8 m the improved segmentation made sphere and wall one segment and the
fit was rightly undetermined), a finer, stronger texture than the scene's (its 0.2 mm noise at 0.5
contrast is ~7 px at 0.52 m and left 39 cue windows on the sphere; 0.1 mm at 0.9 leaves ~136), and
the sphere's nearest point at 0.52 m, just inside the calibrated 0.5-1.8 m, where the DH rotation
changes fastest with depth. ``--radius 0.03 --size 2048`` is the full sensor height (the sphere
~1900 px across; ~75 s to simulate on 2 cores, the 1024 px default ~8 s).

Simulations are cached under ``--cache`` (key: every scene setting), so a re-run only reconstructs.

Usage::

    python -m studies.ns_sphere [--n 1.4 1.6 1.8] [--radius 0.015] [--front 0.52]
        [--size 1024] [--spp 4] [--layers 32] [--wall 0] [--texture 0.0001] [--contrast 0.9]
        [--diagnose] [--cache DIR]

Numbers printed are for one seed (0); the machine is shared, times are indicative.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from benchmark.suites import SCENES_DIR

SCENE = SCENES_DIR / "calibration_sphere.toml"
FULL_W, FULL_H = 2448, 2048


@dataclasses.dataclass(frozen=True)
class SphereSetup:
    """One simulated sphere: radius (m), nearest point (m, on the optical axis), square window (px,
    centred on the sensor), samples per pixel, simulator depth layers, wall depth (m; 0 = no wall),
    the scene's seed, the sphere's noise texture: feature size (m) and contrast."""

    radius_m: float = 0.015
    front_m: float = 0.52
    size_px: int = 1024
    spp: int = 4
    layers: int = 32
    wall_m: float = 0.0
    seed: int = 0
    texture_m: float = 0.0001
    contrast: float = 0.9

    @property
    def roi(self) -> tuple[int, int, int, int]:
        """Sensor window (x, y, w, h): the central ``size_px`` square (even origin)."""
        return centred_roi(self.size_px)


def centred_roi(size_px: int) -> tuple[int, int, int, int]:
    """Sensor window (x, y, w, h): the central ``size_px`` square of the sensor (at most its height;
    even origin, so that the polarizer mosaic keeps its phase)."""
    s = min(int(size_px), FULL_H)
    return ((FULL_W - s) // 2 // 2 * 2, (FULL_H - s) // 2 // 2 * 2, s, s)


def scene_dict(setup: SphereSetup, n_true: float) -> dict[str, Any]:
    """The calibration sphere's scene TOML (parsed) with this setup's geometry, index and layers."""
    from benchmark.suites import apply_changes
    from em3d_core.io import read_toml

    data = read_toml(SCENE, what="scene file")
    changes = {"objects.0.radius": setup.radius_m,
               "objects.0.position": [0.0, 0.0, setup.front_m + setup.radius_m],
               "objects.0.material.ior": float(n_true), "render.layers": int(setup.layers),
               "render.seed": int(setup.seed), "camera.roi": list(setup.roi),
               "objects.0.material.texture.scale_m": float(setup.texture_m),
               "objects.0.material.texture.contrast": float(setup.contrast)}
    if setup.wall_m > 0:
        changes["objects.1.position"] = [0.0, 0.0, setup.wall_m]
    out = apply_changes(data, changes)
    if setup.wall_m <= 0:
        out["objects"] = out["objects"][:1]
    out["name"] = f"ns_sphere_{n_true:.3f}"
    return out


def simulated(setup: SphereSetup, n_true: float, cache: Path, psf_stack=None) -> Path:
    """Folder of the simulated frame (``raw.png``, ``camera.toml``, ``truth.exr``, ``stokes.exr``),
    simulated on first use and cached under the benchmark's content key
    (:func:`benchmark.cache.simulation_key`: scene, samples, camera and simulator version)."""
    from benchmark.cache import simulation_key
    from em3d_core.camera import camera_to_toml
    from em3d_sim.scene import scene_from_dict
    from em3d_sim.simulate import simulate_scene

    data = scene_dict(setup, n_true)
    data.setdefault("render", {})["spp"] = int(setup.spp)
    scene = scene_from_dict(data, path=SCENE)
    key = simulation_key(scene.to_dict(), camera_to_toml(scene.build_camera()))
    out = cache / f"{data['name']}-{key}"
    if not (out / "meta.json").is_file():
        if psf_stack is None:
            from em3d_core.camera import preset_camera
            from em3d_sim.optics import build_psf_stack
            psf_stack = build_psf_stack(preset_camera("em3d-prototype"))
        t = time.perf_counter()
        simulate_scene(scene, out, psf_stack=psf_stack, progress=False, force=True)
        print(f"  simulated n={n_true} in {time.perf_counter() - t:.0f} s -> {out}")
    return out


def sphere_label(result, truth_mask: np.ndarray) -> int:
    """The segment label holding most of the sphere's scored truth pixels (working grid)."""
    from em3d_core.continuity import block_mean

    b = result.binning
    on = (block_mean(truth_mask.astype(float), b) > 0.99) if b > 1 else truth_mask.astype(bool)
    lab = result.labels[on]
    lab = lab[lab > 0]
    return int(np.bincount(lab).argmax()) if lab.size else 0


def measure(sim_dir: Path, n_true: float, *, camera_changes: dict[str, Any] | None = None) -> dict[str, Any]:
    """Reconstruct (improved) and report the sphere segment's n_s, n_s_sigma, claim and error."""
    from em3d_core.camera import load_camera
    from em3d_core.io import read_exr, read_raw
    from em3d_core.reconstruct import reconstruct

    cam = load_camera(sim_dir / "camera.toml")
    if camera_changes:
        cam = dataclasses.replace(cam, reconstruction=cam.reconstruction.updated(**camera_changes))
    truth = read_exr(sim_dir / "truth.exr", required=("Z", "mask"))
    t = time.perf_counter()
    res = reconstruct(read_raw(sim_dir / "raw.png"), cam, method="improved")
    seconds = time.perf_counter() - t
    k = sphere_label(res, truth["mask"] > 0.5)
    seg = next(s for s in res.segments if s.label == k)
    out = {"n_true": n_true, "n_s": seg.n_s, "sigma": seg.n_s_sigma, "determined": seg.n_s_resolved,
            "error": seg.n_s - n_true, "windows": seg.raw_depth_windows, "seconds": seconds,
            "result": res, "label": k, "camera": cam}
    out["fit"] = refit(out)
    out["fit_plain"] = refit(out, energy=False)
    return out


# ------------------------------------------------------------------------------------ diagnosis
def truth_window_depths(cue, z_true: np.ndarray, energy: np.ndarray | None = None) -> np.ndarray:
    """(gv, gu) truth depth (m) of each cue window: the frame's truth Z averaged with the cepstrum's
    squared-Hann weight over the window, times ``energy`` (frame pixels, e.g. the squared local
    intensity) where given (NaN where the window reaches a pixel without truth)."""
    from em3d_core.surface_index import window_average_matrix

    gv, gu = np.meshgrid(cue.centres_v, cue.centres_u, indexing="ij")
    z = np.asarray(z_true, float)
    fin = np.isfinite(z)
    avg = window_average_matrix(gv.ravel(), gu.ravel(), z.shape, window_px=cue.window_px, spacing_px=1.0,
                                cell_weights=None if energy is None else np.where(fin, energy, 0.0))
    num = avg @ np.where(fin, z, 0.0).ravel()
    cov = avg @ fin.astype(float).ravel()
    return np.where(cov > 0.999, num / np.maximum(cov, 1e-12), np.nan).reshape(gv.shape)


def stokes_dolp(sim_dir: Path, binning: int, *, blurred: bool) -> np.ndarray:
    """DoLP of the simulator's noiseless Stokes on the working grid: ``stokes.exr`` S0, S1, S2
    (pinhole, before the PSF) or, ``blurred``, S0_blur, S1_blur, S2_blur (after the PSF, before the
    sensor: what a noiseless sensor would see)."""
    from em3d_core.continuity import block_mean
    from em3d_core.io import read_exr

    names = ("S0_blur", "S1_blur", "S2_blur") if blurred else ("S0", "S1", "S2")
    s = read_exr(sim_dir / "stokes.exr", required=names)
    s0, s1, s2 = (block_mean(np.asarray(s[c], float), binning) for c in names)
    return np.where(s0 > 0, np.hypot(s1, s2) / np.maximum(s0, 1e-30), 0.0)


def refit(m: dict[str, Any], *, dolp: np.ndarray | None = None, cue_depth: np.ndarray | None = None,
          energy: bool = True) -> tuple[float, float, bool]:
    """The sphere segment's relief fit again (n_s, sigma, determined), with the DoLP map and/or the
    cue's window depths replaced; ``energy`` False: the windows' plain squared-Hann model (no S0^2)."""
    from em3d_core.reconstruct.surface_index import HYPOTHESES, relief_index

    res = m["result"]
    cue = res.cue if cue_depth is None else dataclasses.replace(
        res.cue, depth_m=np.where(res.cue.valid, cue_depth, np.nan))
    fit = relief_index(m["label"], res.labels, res.maps["dolp"] if dolp is None else dolp, res.maps["phi"],
                       cue, m["camera"], res.binning, m["camera"].reconstruction, hypotheses=HYPOTHESES[:1],
                       s0=res.maps["s0"] if energy else None)
    return fit.n_s, fit.sigma, fit.determined


def cue_errors(m: dict[str, Any], z_window: np.ndarray, truth_normals: np.ndarray) -> list[tuple[str, int, float, float]]:
    """Cue depth minus the truth window depth on the sphere's valid windows: (zenith band, windows,
    median error mm, robust spread mm) by the truth zenith at each window centre."""
    res = m["result"]
    cue = res.cue
    from em3d_core.reconstruct.grid import inside_cells

    inside = inside_cells(res.labels == m["label"], cue, res.binning) & cue.valid & np.isfinite(z_window)
    iv = np.clip(np.round(cue.centres_v).astype(int), 0, truth_normals.shape[0] - 1)
    iu = np.clip(np.round(cue.centres_u).astype(int), 0, truth_normals.shape[1] - 1)
    nz = truth_normals[iv[:, None], iu[None, :], 2]
    zen = np.degrees(np.arccos(np.clip(-nz, -1, 1)))
    err = (cue.depth_m - z_window) * 1e3
    rows = []
    for lo, hi in ((0, 20), (20, 35), (35, 50), (50, 65), (65, 90)):
        sel = inside & (zen >= lo) & (zen < hi)
        if sel.sum() >= 3:
            e = err[sel]
            med = float(np.median(e))
            rows.append((f"{lo}-{hi}", int(sel.sum()), med, float(1.4826 * np.median(np.abs(e - med)))))
    return rows


def window_energy(sim_dir: Path) -> np.ndarray:
    """The squared local intensity (the simulator's noiseless pinhole S0, Gaussian-smoothed over 4 px)
    that weighs each cue window's depth, to first order, as the cepstrum reads it (frame pixels)."""
    from em3d_core.io import read_exr

    s0 = ndimage.gaussian_filter(np.asarray(read_exr(sim_dir / "stokes.exr", required=("S0",))["S0"], float), 4.0)
    return s0 * s0


def truth_cue_depths(sim_dir: Path, m: dict[str, Any]) -> np.ndarray:
    """(gv, gu) the truth depth of each cue window of :func:`measure`'s result ``m``, energy-weighted
    (:func:`window_energy`): the ``cue=truth`` substitute of the diagnosis."""
    from em3d_core.io import read_exr

    return truth_window_depths(m["result"].cue, read_exr(sim_dir / "truth.exr", required=("Z",))["Z"],
                               window_energy(sim_dir))


def diagnose(sim_dir: Path, m: dict[str, Any]) -> dict[str, Any]:
    """The refits with substitutes and the cue's error tables (see the module docstring)."""
    from em3d_core.io import read_exr
    from em3d_sim.imaging import plan_layers

    truth = read_exr(sim_dir / "truth.exr", required=("Z", "N.X", "N.Y", "N.Z"))
    res = m["result"]
    nrm = np.stack([truth["N.X"], truth["N.Y"], truth["N.Z"]], axis=-1)
    w = window_energy(sim_dir)
    z_plain = truth_window_depths(res.cue, truth["Z"])
    z_energy = truth_window_depths(res.cue, truth["Z"], w)      # what the cepstrum reads, to first order
    # the depth the simulator imaged each pixel at: its layer's mid-point in 1/z (em3d_sim.imaging)
    layers = json.loads((sim_dir / "meta.json").read_text())["settings"]["layers"]
    plan = plan_layers(truth["Z"], layers)
    z_layers = truth_window_depths(res.cue, np.where(np.isfinite(truth["Z"]), plan.depths_m[plan.index], np.nan), w)
    pinhole = stokes_dolp(sim_dir, res.binning, blurred=False)
    blurred = stokes_dolp(sim_dir, res.binning, blurred=True)
    return {"refits": {
                "cue=truth": refit(m, cue_depth=z_energy),
                "cue=truth, plain windows": refit(m, cue_depth=z_plain),
                "cue=layered truth": refit(m, cue_depth=z_layers),
                "cue=truth, dolp=noiseless": refit(m, cue_depth=z_energy, dolp=blurred),
                "cue=truth, dolp=pinhole": refit(m, cue_depth=z_energy, dolp=pinhole),
                "dolp=pinhole": refit(m, dolp=pinhole)},
            "cue_errors": {"Hann^2 S0^2": cue_errors(m, z_energy, nrm), "Hann^2": cue_errors(m, z_plain, nrm)}}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=float, nargs="+", default=[1.4, 1.5, 1.6, 1.7, 1.8])
    ap.add_argument("--radius", type=float, default=SphereSetup.radius_m)
    ap.add_argument("--front", type=float, default=SphereSetup.front_m)
    ap.add_argument("--size", type=int, default=SphereSetup.size_px)
    ap.add_argument("--spp", type=int, default=SphereSetup.spp)
    ap.add_argument("--layers", type=int, default=SphereSetup.layers)
    ap.add_argument("--wall", type=float, default=SphereSetup.wall_m, help="wall depth (m), 0 = none")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--texture", type=float, default=SphereSetup.texture_m, help="noise feature size (m)")
    ap.add_argument("--contrast", type=float, default=SphereSetup.contrast, help="texture contrast")
    ap.add_argument("--diagnose", action="store_true")
    ap.add_argument("--cache", type=Path, default=None,
                    help="simulation cache (default $EM3D_CACHE_DIR/ns_study or ~/.cache/em3d/ns_study)")
    a = ap.parse_args(argv)
    if a.cache is None:
        from benchmark.cache import default_cache_dir
        a.cache = default_cache_dir().parent / "ns_study"
    setup = SphereSetup(a.radius, a.front, a.size, a.spp, a.layers, a.wall, a.seed, a.texture, a.contrast)
    print(f"sphere r={setup.radius_m * 1e3:.1f} mm, front {setup.front_m} m, window {setup.roi}, "
          f"{setup.spp} spp, {setup.layers} layers, wall {setup.wall_m} m, texture {setup.texture_m * 1e3} mm x {setup.contrast}")
    for n in a.n:
        d = simulated(setup, n, a.cache)
        m = measure(d, n)
        line = (f"n_true {n:.3f}  claimed n_s {m['n_s']:.4f}  sigma {m['sigma']:.4f}  determined {str(m['determined']):5s}"
                f"  error {m['error']:+.4f}  windows {m['windows']}  ({m['seconds']:.1f} s)")
        print(line, flush=True)
        print(f"    fit    n_s {m['fit'][0]:.4f}  sigma {m['fit'][1]:.4f}  (before the claim test); plain "
                  f"squared-Hann windows: n_s {m['fit_plain'][0]:.4f}  sigma {m['fit_plain'][1]:.4f}")
        if a.diagnose:
            dg = diagnose(d, m)
            for name, (ns, sg, det) in dg["refits"].items():
                print(f"    {name:26s} n_s {ns:.4f}  sigma {sg:.4f}  determined {str(det):5s}  error {ns - n:+.4f}")
            for label, rows in dg["cue_errors"].items():
                for band, cnt, med, spread in rows:
                    print(f"    cue - truth ({label}), zenith {band:5s} deg: {cnt:4d} windows, median {med:+.2f} mm, "
                          f"spread {spread:.2f} mm")

if __name__ == "__main__":
    main()
