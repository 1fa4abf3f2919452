"""EM3D's "paper" reconstruction against the authors' own MATLAB script, run under GNU Octave (issue 21).

The authors' repository (https://github.com/THUMetaOptics/EM3D) publishes ``EM3D_experiment.m``, the
reconstruction of one real frame of a glass beaker, with ``rotation_f.m``, ``theta_cal_fun.m``,
``integration_Frankot.m`` and ``brewermap.m``. It carries no licence: nothing of it is copied into this
repository. This study reads the script from the folder the user names (``--script-dir``), writes a
patched copy into ``OUT/octave/`` (never into the repository), runs it under Octave on a simulated frame
and compares it stage by stage with our paper method on the same frame:

1. simulates (through the benchmark's content-keyed cache) a frame of a scene suited to the script,
   one object filling its crop: by default ``s13_continuous_cylinder`` (a textured wooden cylinder,
   0.60 m) in a 1600 x 2000 px window, the size of the script's 2000 x 1600 cue crop;
2. converts it to 8 bits as a real 8-bit frame (the script's ``imadjust(temp1/256)`` and
   ``im2double`` assume uint8): counts x 255 / max_count, rounded, which is how the core reads an 8-bit
   frame of a 12-bit sensor (``em3d_core.polarimetry.dark_level``); the SAME 8-bit frame goes to both;
3. patches the script (:func:`patch_script`): plotting calls become no-ops; shims for what Octave lacks
   (``imgaussfilt`` with MATLAB's default size and replicate padding, ``fillmissing(A,'movmean',k)``
   along the first dimension with MATLAB's window rule, ``nanmean``); its frame, crops and camera
   constants become ours (the angle-to-depth map, the distortion term ``oar`` set to 0, the pixel
   footprint, the truth's section); the cue crop and the polarization crop cover the same region (in
   the script they do not, see the report); it saves its intermediates (``save -v7``);
4. runs our paper method on the same frame and compares the lobe angle per window (the script's
   ``angle`` and ``anglec``), the completed angle map (``anglecf``), the fitted index (``n2``) and the
   final depth (``ABDM``, cm, on the superpixel grid of the polarization crop), and times both.

Writes ``OUT/report.md``, ``OUT/authors_script.json`` (every number), ``OUT/authors_script.png`` (their
and our angle maps, the depth section) and ``OUT/octave/`` (the patched script, the shims, the 8-bit
frame, ``intermediates.mat``, Octave's log). Octave is needed for this study only, never for the tests
or the README's commands: ``apt-get install octave octave-image octave-statistics``.

Usage: python -m studies.authors_script --script-dir DIR --out OUT [--scene NAME] [--roi X,Y,W,H]
       [--spp N] [--method paper] [--timeout S] [--force]
"""
from __future__ import annotations

import argparse
import dataclasses
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: the script and the functions it calls, read from --script-dir
SCRIPT_NAME = "EM3D_experiment.m"
THEIR_FUNCTIONS = ("rotation_f.m", "theta_cal_fun.m", "integration_Frankot.m", "brewermap.m")
INSTALL_HINT = "apt-get install octave octave-image octave-statistics"
#: the study's outputs in --out
OUTPUTS = ("report.md", "authors_script.json", "authors_script.png", "octave")
#: the scene, window and samples per pixel of the default frame (see the module docstring)
DEFAULT_SCENE = "s13_continuous_cylinder"
DEFAULT_ROI = (424, 24, 1600, 2000)
DEFAULT_SPP = 8
#: the script's cepstrum windows: L = 400 px, or = 4 (so a stride of L / or = 100 px)
SCRIPT_WINDOW_PX = 400
SCRIPT_STRIDE_PX = 100
#: plotting functions of the script (and ``close``): no-ops in the patched copy
NO_OPS = ("close", "figure", "imagesc", "surf", "surfl", "colormap", "caxis", "colorbar", "title", "set",
          "shading", "lighting", "grid", "axis", "plot", "xlabel", "ylabel", "xlim", "ylim", "legend", "hold")
#: the script's variables saved after its run (``save -v7``), read back by :func:`load_intermediates`
SAVED = ("angle", "anglec", "anglecf", "n2", "ABDM", "DEDH", "PHI", "PHIC", "PHIDH", "DoP", "doplr", "CM", "GABD",
         "elevationc", "z", "AVD", "AVD2", "zc", "zg", "meanerror", "em3d_elapsed_s", "em3d_frame_sum",
         "em3d_fill_shim", "em3d_fill_statistics")
#: agreement targets of issue 21 (degrees, index units, relative depth)
TARGET_ANGLE_DEG = 0.5
TARGET_NS = 0.005
TARGET_DEPTH_REL = 5e-4


# ------------------------------------------------------------------------------------ conventions
def angle_difference_deg(a_deg: np.ndarray, b_deg: np.ndarray) -> np.ndarray:
    """a - b for angles known mod 180 degrees, in [-90, 90)."""
    return np.mod(np.asarray(a_deg, float) - np.asarray(b_deg, float) + 90.0, 180.0) - 90.0


def to_8bit(raw: np.ndarray, max_count: int) -> np.ndarray:
    """A frame of ``max_count``-deep counts as the uint8 frame of the sensor's 8-bit mode.

    counts x 255 / max_count, rounded to the nearest and clipped to 0..255: the scaling the core assumes
    for an 8-bit frame of a deeper sensor (:func:`em3d_core.polarimetry.dark_level`)."""
    return np.clip(np.rint(np.asarray(raw, float) * (255.0 / max_count)), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class Crop:
    """A region of the frame: 0-based first row and column, size in pixels."""

    row0: int
    col0: int
    rows: int
    cols: int

    def matlab_index(self) -> str:
        """``r1:r2,c1:c2`` (1-based, inclusive) of this region."""
        return f"{self.row0 + 1}:{self.row0 + self.rows},{self.col0 + 1}:{self.col0 + self.cols}"


@dataclass(frozen=True)
class ScriptGeometry:
    """The frame and the script's two crops: the cue crop (``I2``, its LA x LB windows grid, centred on
    the frame's centre plus ``pa``, ``pb``) and the polarization crop (``pic1``).

    The script's own: a 2048 x 2448 frame, cue crop rows 25..2024 and columns 715..2314 (1-based), the
    polarization crop rows 525..1824, columns 981..2020."""

    frame_rows: int
    frame_cols: int
    cue: Crop
    pol: Crop

    def check(self) -> None:
        """Raise ValueError where the script could not run this geometry as written."""
        for name, c in (("cue", self.cue), ("polarization", self.pol)):
            if c.row0 < 0 or c.col0 < 0 or c.row0 + c.rows > self.frame_rows or c.col0 + c.cols > self.frame_cols:
                raise ValueError(f"the {name} crop {c} leaves the {self.frame_rows} x {self.frame_cols} frame")
            if c.row0 % 2 or c.col0 % 2 or c.rows % 2 or c.cols % 2:
                raise ValueError(f"the {name} crop {c} must start and end on the 2 x 2 mosaic's grid")
        for n in (self.cue.rows, self.cue.cols):
            if n < SCRIPT_WINDOW_PX or n % SCRIPT_STRIDE_PX:
                raise ValueError(f"the cue crop's sides must be multiples of {SCRIPT_STRIDE_PX} px and at least "
                                 f"{SCRIPT_WINDOW_PX} px (got {self.cue.rows} x {self.cue.cols})")
        if self.frame_rows % 2 or self.frame_cols % 2:
            raise ValueError("the frame's sides must be even")

    @property
    def pa(self) -> int:
        """The script's row offset of the cue crop from the frame's centre."""
        return self.cue.row0 - self.frame_rows // 2 + self.cue.rows // 2

    @property
    def pb(self) -> int:
        """The script's column offset of the cue crop from the frame's centre."""
        return self.cue.col0 - self.frame_cols // 2 + self.cue.cols // 2

    @property
    def window_rows(self) -> int:
        return self.cue.rows // SCRIPT_STRIDE_PX - SCRIPT_WINDOW_PX // SCRIPT_STRIDE_PX + 1

    @property
    def window_cols(self) -> int:
        return self.cue.cols // SCRIPT_STRIDE_PX - SCRIPT_WINDOW_PX // SCRIPT_STRIDE_PX + 1

    def window_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Frame pixel coordinates (0-based row, column) of the script's window centres."""
        half = (SCRIPT_WINDOW_PX - 1) / 2
        v = self.cue.row0 + SCRIPT_STRIDE_PX * np.arange(self.window_rows) + half
        u = self.cue.col0 + SCRIPT_STRIDE_PX * np.arange(self.window_cols) + half
        return v, u


#: the script's own geometry (its frame of the beaker)
THEIR_GEOMETRY = ScriptGeometry(2048, 2448, Crop(24, 714, 2000, 1600), Crop(524, 980, 1300, 1040))


def whole_frame_geometry(rows: int, cols: int) -> ScriptGeometry:
    """Both crops = the whole frame (a window simulated at the size of the script's cue crop)."""
    g = ScriptGeometry(rows, cols, Crop(0, 0, rows, cols), Crop(0, 0, rows, cols))
    g.check()
    return g


# --------------------------------------------------------------------------------------- patching
@dataclass(frozen=True)
class CameraConstants:
    """Our camera's constants for the patched script.

    a_rad, b_rad_m : the calibration ``angle = a - b / z`` (our angle convention); lo_rad, hi_rad : its
    table's unwrapped span; lobe_separation_px : the calibration's (the script's ``dp = 32``, the
    centre of its cepstrum ring of 0.7 .. 1.3 dp). step_rad : the angle one cue stride subtends (stride x pitch / image
    distance); superpixel_rad : the angle of one 2 x 2 superpixel (2 x pitch / image distance)."""

    a_rad: float
    b_rad_m: float
    lo_rad: float
    hi_rad: float
    step_rad: float
    superpixel_rad: float
    lobe_separation_px: float


@dataclass(frozen=True)
class PatchSettings:
    """What :func:`patch_script` puts into the script (paths as Octave will read them)."""

    frame_file: str
    geometry: ScriptGeometry
    camera: CameraConstants
    section_rows: tuple[int, int]          # 0-based, inclusive rows of ABDM's band (the truth's section)
    truth_file: str                        # a .mat holding zg (cm), the truth's section
    save_file: str
    their_dir: str
    shim_dir: str
    #: the angle map's gradient as the azimuth reference: the script takes ``diff(anglecf)``, right where
    #: its angle rises with depth (its calibration 9600 / (220 - angle)); with ours it falls, and the
    #: reference points the other way. True: ``diff(sign * anglecf)`` with sign that of d z / d angle
    #: (the depth gradient's direction, as our paper method takes it); False: the script's literal one
    depth_signed_gradient: bool = True


@dataclass(frozen=True)
class PatchedScript:
    """The patched script, its local functions as files (name -> text, beside the script), the shims
    (name -> text, in their own folder) and the list of changes made."""

    script: str
    functions: dict[str, str]
    shims: dict[str, str]
    changes: list[str]


def _replace_once(text: str, pattern: str, repl: str, what: str, *, regex: bool = False) -> tuple[str, str, str]:
    """``text`` with the one occurrence of ``pattern`` replaced, the text replaced and its replacement;
    ValueError naming ``what`` where it does not occur exactly once (the script has changed: the study
    must be looked at again)."""
    if regex:
        found = list(re.finditer(pattern, text, flags=re.MULTILINE | re.DOTALL))
        if len(found) != 1:
            raise ValueError(f"the script's {what} ({pattern!r}) occurs {len(found)} times, expected once")
        m = found[0]
        new = m.expand(repl)
        return text[:m.start()] + new + text[m.end():], m.group(0), new
    n = text.count(pattern)
    if n != 1:
        raise ValueError(f"the script's {what} ({pattern!r}) occurs {n} times, expected once")
    return text.replace(pattern, repl), pattern, repl


def split_local_functions(text: str) -> tuple[str, dict[str, str]]:
    """The script without the local functions at its end, and those as function files (name -> text).

    MATLAB allows local functions at the end of a script; Octave defines a script's functions only
    when execution reaches them, so ``T_PHI_DoP``, called at the top, must be a file of its own."""
    m = re.search(r"^[ \t]*function\b[^\n]*?(\w+)\s*\(", text, flags=re.MULTILINE)
    if m is None:
        return text, {}
    head, tail = text[:m.start()], text[m.start():]
    return head, {f"{m.group(1)}.m": tail}


def shim_files(camera: CameraConstants) -> dict[str, str]:
    """The shims (name -> Octave source): no-op plotting, imgaussfilt, fillmissing, nanmean and the
    angle-to-depth map of our camera."""
    files = {f"{name}.m": (f"function varargout = {name}(varargin)\n"
                           f"  % EM3D study: a no-op in place of the plotting function {name}\n"
                           "  varargout = num2cell(zeros(1, nargout));\nend\n") for name in NO_OPS}
    files["imgaussfilt.m"] = """function B = imgaussfilt(A, sigma)
  % EM3D study: MATLAB's imgaussfilt(A, sigma) with its defaults: sigma [rows, cols] (a scalar for
  % both), filter size 2*ceil(2*sigma)+1, replicate padding, a separable kernel that sums to 1.
  if isscalar(sigma), sigma = [sigma, sigma]; end
  hs = 2 * ceil(2 * sigma) + 1;
  r = floor(hs / 2);
  k1 = exp(-((-r(1):r(1))' .^ 2) / (2 * sigma(1) ^ 2)); k1 = k1 / sum(k1);
  k2 = exp(-((-r(2):r(2)) .^ 2) / (2 * sigma(2) ^ 2)); k2 = k2 / sum(k2);
  [m, n] = size(A);
  P = A([ones(1, r(1)), 1:m, m * ones(1, r(1))], [ones(1, r(2)), 1:n, n * ones(1, r(2))]);
  B = conv2(k1, k2, P, 'valid');
end
"""
    files["fillmissing.m"] = """function B = fillmissing(A, method, k)
  % EM3D study: MATLAB's fillmissing(A, 'movmean', k) along the first dimension: each NaN becomes the
  % mean of the non-NaN entries of the original column in the window of k entries about it (floor(k/2)
  % before, k-1-floor(k/2) after, as MATLAB's movmean; truncated at the ends); NaN if there is none.
  if ~strcmp(method, 'movmean'), error('EM3D shim: only fillmissing(A, ''movmean'', k)'); end
  if isrow(A), A = A(:); flip = true; else flip = false; end
  before = floor(k / 2); after = k - 1 - before;
  n = size(A, 1); B = A; ok = ~isnan(A); Z = A; Z(~ok) = 0;
  for i = 1:n
    lo = max(1, i - before); hi = min(n, i + after);
    c = sum(ok(lo:hi, :), 1); s = sum(Z(lo:hi, :), 1);
    m = s ./ c; m(c == 0) = NaN;
    miss = isnan(A(i, :));
    B(i, miss) = m(miss);
  end
  if flip, B = B.'; end
end
"""
    files["nanmean.m"] = """function m = nanmean(x, dim)
  % EM3D study: the mean over the non-NaN entries, along the first non-singleton dimension (NaN where
  % there is none), as MATLAB's nanmean.
  if nargin < 2, dim = find(size(x) ~= 1, 1); if isempty(dim), dim = 1; end; end
  ok = ~isnan(x); x(~ok) = 0;
  m = sum(x, dim) ./ sum(ok, dim);
end
"""
    c = camera
    files["em3d_depth_cm.m"] = f"""function z = em3d_depth_cm(theirs_deg)
  % EM3D study: depth (cm) of the script's angle (degrees from +v toward +u, mod 180) through our
  % camera's calibration angle = a - b / z (radians from +u toward +v), the angle moved by a multiple
  % of pi onto the branch nearest the calibrated span's centre; NaN more than 5 % outside the span
  % (em3d_core.camera.depth_from_angle), in place of the script's 9600 ./ (-angle + 220).
  A = {c.a_rad!r}; Bm = {c.b_rad_m!r}; LO = {c.lo_rad!r}; HI = {c.hi_rad!r};
  ours = mod(90 - theirs_deg, 180) * pi / 180;
  ours = ours + pi * round(((LO + HI) / 2 - ours) / pi);
  margin = 0.05 * (HI - LO);
  z = 100 * Bm ./ (A - ours);
  z(ours < LO - margin | ours > HI + margin | ~(z > 0)) = NaN;
end
"""
    return files


def patch_script(text: str, s: PatchSettings) -> PatchedScript:
    """The authors' script patched to run on our frame under Octave (see the module docstring).

    Every replacement must find its anchor exactly once, else ValueError (a changed script is
    refused, not silently mispatched)."""
    g, c = s.geometry, s.camera
    g.check()
    script, functions = split_local_functions(text.replace("\r\n", "\n"))   # the script has CRLF lines
    changes: list[str] = []

    def sub(old: str, new: str, what: str, *, regex: bool = False) -> None:
        nonlocal script
        script, was, now = _replace_once(script, old, new, what, regex=regex)
        one_line = lambda t: " ".join(t.split())          # noqa: E731
        changes.append(f"{what}: `{one_line(was)}` -> `{one_line(now)}`")

    header = (f'pkg load image;\naddpath("{s.their_dir}");\naddpath("{s.shim_dir}");   % EM3D study: shims first\n'
              "em3d_t0 = tic;\n")
    sub("close all; clear;\n", "close all; clear;\n" + header, "start (packages, paths, clock)")
    sub('orial_pic = imread("raw_image.bmp");', f'orial_pic = imread("{s.frame_file}");', "frame")
    sub("pic1 = orial_pic(525:1824,981:2020);", f"pic1 = orial_pic({g.pol.matlab_index()});", "polarization crop")
    sub("LA = 2000;", f"LA = {g.cue.rows};", "cue crop rows")
    sub("pa = 00;", f"pa = {g.pa};", "cue crop row offset")
    sub("LB = 1600;", f"LB = {g.cue.cols};", "cue crop columns")
    sub("pb = 290;", f"pb = {g.pb};", "cue crop column offset")
    sub(r"^([ \t]*)oar = [^\n]*$", r"\1oar = 0;   % EM3D study: no field-dependent rotation in the simulated PSF",
        "distortion term", regex=True)
    sub("dp = 32*mr;", f"dp = {c.lobe_separation_px!r}*mr;   % EM3D study: the calibration's lobe separation",
        "lobe separation")
    sub("DEDH = 9600./(-anglec+220);", "DEDH = em3d_depth_cm(anglec);", "angle to depth (raw)")
    sub("DEDH = 9600./(-anglecf+220);", "DEDH = em3d_depth_cm(anglecf);", "angle to depth (completed)")
    sub("PHIDH = imresize(PHIDH,[LA/RR/2-350,LB/RR/2-280],'bilinear');",
        "PHIDH = imresize(PHIDH,[size(PHI,1)/RR,size(PHI,2)/RR],'bilinear');", "cue azimuth onto the polarization grid")
    sub("for i = 1:LA/RR/2-350", "for i = 1:size(PHI,1)/RR", "azimuth loop rows")
    sub("for j = 1:LB/RR/2-280", "for j = 1:size(PHI,2)/RR", "azimuth loop columns")
    sub("pw = AVD/PFOV/fx;", f"pw = 1/(AVD*{c.step_rad!r});   % EM3D study: 1 / (one stride's footprint, cm)",
        "depth-gradient scale")
    sub("ABDM = (z-mean(mean(z)))/dx/PFOV/fx+AVD2;",
        f"ABDM = (z-mean(mean(z)))/dx*{c.superpixel_rad!r}*AVD2+AVD2;   % EM3D study: Eq. S23, footprint at AVD2",
        "relief to absolute depth")
    if s.depth_signed_gradient:
        sign = -1 if c.b_rad_m > 0 else 1        # script angle = 90 deg - (a - b / z): d angle / d z = -b / z^2
        sub("depthgy = diff(anglecf);", f"depthgy = diff({sign}*anglecf);   % EM3D study: along the depth's gradient",
            "azimuth reference rows")
        sub("depthgx = diff(anglecf.').';", f"depthgx = diff({sign}*anglecf.').';   % EM3D study: along the depth's gradient",
            "azimuth reference columns")
    r0, r1 = s.section_rows
    sub("zc = mean(ABDM(LB/4-50:LB/4+50,:));", f"zc = mean(ABDM({r0 + 1}:{r1 + 1},:));", "section rows")
    sub(r"^for i = 1:520\b.*?^end\b[^\n]*$", f'load("{s.truth_file}");   % EM3D study: zg, the truth\'s section (cm)',
        "truth section", regex=True)
    # after the run: the completion's fill by the shim and by octave-statistics' own fillmissing
    fill = "fillmissing(fillmissing(anglec,'movmean',45).','movmean',6).'"
    script = (script.rstrip() + "\n\n%% EM3D study: the intermediates\nem3d_elapsed_s = toc(em3d_t0);\n"
              "em3d_frame_sum = sum(double(orial_pic(:)));\n"
              f"em3d_fill_shim = {fill};\n"
              f'rmpath("{s.shim_dir}"); pkg load statistics;\n'
              f"em3d_fill_statistics = {fill};\n"
              f'save("-v7", "{s.save_file}", {", ".join(repr(v) for v in SAVED)});\n')
    return PatchedScript(script=script, functions=functions, shims=shim_files(c), changes=changes)


def load_intermediates(path: str | Path) -> dict[str, Any]:
    """The script's saved variables (:data:`SAVED`): float arrays, scalars as floats.

    Raises ValueError naming a variable that is missing (the run stopped early)."""
    from scipy.io import loadmat

    data = loadmat(str(path), squeeze_me=False)
    missing = [k for k in SAVED if k not in data]
    if missing:
        raise ValueError(f"{path}: the script saved no {', '.join(missing)}")
    out: dict[str, Any] = {}
    for k in SAVED:
        a = np.asarray(data[k], dtype=float)
        out[k] = float(a.reshape(-1)[0]) if a.size == 1 else a
    return out


# --------------------------------------------------------------------------------------- Octave
def find_octave() -> str:
    """The ``octave`` executable with the image package; RuntimeError saying how to install it."""
    exe = shutil.which("octave") or shutil.which("octave-cli")
    if exe is None:
        raise RuntimeError(f"GNU Octave is not installed; this study needs it ({INSTALL_HINT})")
    probe = subprocess.run([exe, "--no-gui", "--no-init-file", "-q", "--eval", "pkg load image; disp(1)"],
                           capture_output=True, text=True, timeout=120)
    if probe.returncode != 0 or "1" not in probe.stdout:
        raise RuntimeError(f"Octave's image package does not load ({probe.stderr.strip()[:200]}); "
                           f"install it: {INSTALL_HINT}")
    return exe


def run_octave(exe: str, folder: Path, script: str, *, timeout_s: float) -> tuple[float, str]:
    """Run ``folder/script`` in Octave from ``folder``; (wall-clock seconds, log). RuntimeError on failure."""
    t0 = time.perf_counter()
    proc = subprocess.run([exe, "--no-gui", "--no-init-file", "-q", script], cwd=folder, capture_output=True,
                          text=True, timeout=timeout_s)
    wall = time.perf_counter() - t0
    log = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise RuntimeError(f"Octave failed (exit {proc.returncode}) on {folder / script}: {log.strip()[-800:]}")
    return wall, log


# ---------------------------------------------------------------------------------- comparisons
def nearest_index(centres: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, float]:
    """Index of the centre nearest each target and the largest distance (pixels)."""
    centres, targets = np.asarray(centres, float), np.asarray(targets, float)
    idx = np.abs(centres[None, :] - targets[:, None]).argmin(axis=1)
    return idx, float(np.max(np.abs(centres[idx] - targets))) if targets.size else 0.0


def angle_agreement(theirs_deg: np.ndarray, ours_deg: np.ndarray) -> dict[str, Any]:
    """Per-window agreement of two angle maps (script convention, degrees; NaN = rejected)."""
    a, b = np.asarray(theirs_deg, float), np.asarray(ours_deg, float)
    both = np.isfinite(a) & np.isfinite(b)
    d = np.abs(angle_difference_deg(a[both], b[both]))
    return {"windows": int(a.size), "both": int(both.sum()), "only_theirs": int((np.isfinite(a) & ~np.isfinite(b)).sum()),
            "only_ours": int((~np.isfinite(a) & np.isfinite(b)).sum()),
            "max_abs_deg": float(d.max()) if d.size else float("nan"),
            "mean_abs_deg": float(d.mean()) if d.size else float("nan"),
            "p95_abs_deg": float(np.percentile(d, 95)) if d.size else float("nan"),
            "within_target": float(np.mean(d <= TARGET_ANGLE_DEG)) if d.size else float("nan")}


def depth_agreement(theirs_cm: np.ndarray, ours_cm: np.ndarray) -> dict[str, Any]:
    """Agreement of two depth maps on one grid (cm): mean |a - b| / mean a, the largest relative error."""
    a, b = np.asarray(theirs_cm, float), np.asarray(ours_cm, float)
    if a.shape != b.shape:
        return {"error": f"grids differ: theirs {a.shape}, ours {b.shape}"}
    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return {"pixels": 0, "mean_rel": float("nan")}
    d = b[ok] - a[ok]
    return {"pixels": int(ok.sum()), "mean_rel": float(np.mean(np.abs(d)) / np.mean(a[ok])),
            "max_rel": float(np.max(np.abs(d) / a[ok])), "bias_cm": float(np.mean(d)),
            "within_target": float(np.mean(np.abs(d) / a[ok] <= TARGET_DEPTH_REL))}


#: candidate maps from the script's angle (degrees) to ours (degrees), for :func:`convention_check`
CONVENTIONS = {"ours = 90 - theirs": lambda t: 90.0 - t, "ours = theirs": lambda t: t,
               "ours = theirs - 90": lambda t: t - 90.0, "ours = -theirs": lambda t: -t}


def window_truth_depth(z_true: np.ndarray, geometry: ScriptGeometry) -> np.ndarray:
    """The truth's mean depth (m) over each of the script's windows (frame-resolution truth, NaN-free
    pixels only), on its window grid."""
    v0 = geometry.cue.row0 + SCRIPT_STRIDE_PX * np.arange(geometry.window_rows)
    u0 = geometry.cue.col0 + SCRIPT_STRIDE_PX * np.arange(geometry.window_cols)
    out = np.full((v0.size, u0.size), np.nan)
    for i, v in enumerate(v0):
        for j, u in enumerate(u0):
            w = z_true[v:v + SCRIPT_WINDOW_PX, u:u + SCRIPT_WINDOW_PX]
            ok = np.isfinite(w)
            if ok.any():
                out[i, j] = float(w[ok].mean())
    return out


def convention_check(script_deg: np.ndarray, z_window: np.ndarray, cal) -> dict[str, float]:
    """Median |z - z_true| / z_true of the script's per-window angles read through our calibration
    under each candidate convention (:data:`CONVENTIONS`): the right one reads the simulated frame's
    depth, the others do not (or read none: NaN where every angle leaves the calibrated span)."""
    from em3d_core.camera import depth_from_angle

    ok = np.isfinite(script_deg) & np.isfinite(z_window)
    out = {}
    for name, f in CONVENTIONS.items():
        z = depth_from_angle(np.radians(np.mod(f(script_deg[ok]), 180.0)), cal)
        rel = np.abs(z - z_window[ok]) / z_window[ok]
        out[name] = float(np.nanmedian(rel)) if np.isfinite(rel).any() else float("nan")
    return out


def bin2(a: np.ndarray) -> np.ndarray:
    """2 x 2 block means (the superpixel grid) of a full-resolution map."""
    h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
    return a[:h, :w].reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))


# ---------------------------------------------------------------------------------- diagnostics
#: the index grid on which the script's own cost is evaluated (every value its 0.1/0.01/0.001 search can reach)
NS_GRID = np.round(np.arange(0.8, 3.2005, 0.001), 3)


def column_mean_trim(values: np.ndarray, limits: tuple[float, ...]) -> np.ndarray:
    """The script's outlier removal as it computes its centre: ``nanmean(nanmean(A))``, the mean of
    the column means (each column weighs the same whatever its count), not the mean of all entries."""
    out = np.array(values, dtype=np.float64)
    for lim in limits:
        ok = np.isfinite(out)
        cols = ok.any(axis=0)
        if not cols.any():
            break
        centre = float(np.mean([out[ok[:, j], j].mean() for j in np.nonzero(cols)[0]]))
        out[ok & (np.abs(out - centre) > lim)] = np.nan
    return out


def cost_snippet(intermediates: str, their_dir: str, out_file: str) -> str:
    """An Octave snippet: the script's own index cost ``abs(sum(sum((abs(theta_cal_fun(doplr, n)) - GABD)
    .* CM)))`` at every n of :data:`NS_GRID`, from its saved intermediates, through its unmodified
    ``theta_cal_fun``."""
    return (f'addpath("{their_dir}");\nload("{intermediates}");\n'
            f"ns = [{' '.join(f'{v:.3f}' for v in NS_GRID)}];\ncost = zeros(size(ns));\n"
            "for k = 1:numel(ns)\n  cost(k) = abs(sum(sum((abs(theta_cal_fun(doplr, ns(k))) - GABD) .* CM)));\nend\n"
            f'save("-v7", "{out_file}", "ns", "cost");\n')


def grid_cost(grid: np.ndarray, cost: np.ndarray):
    """A cost function of the index read off a table on :data:`NS_GRID` (the search only reaches its values)."""
    table = {round(float(n), 3): float(c) for n, c in zip(grid, cost)}

    def f(n: float) -> float:
        return table[round(float(n), 3)]
    return f


def diagnose(theirs: dict[str, Any], ours, camera, script_cost: np.ndarray | None) -> dict[str, Any]:
    """Where the script and our method part, stage by stage, on the script's own intermediates: each of
    our steps fed the script's input to that step, so that each difference is measured alone."""
    from em3d_core.completion import moving_mean_fill, trim_around_mean
    from em3d_core.reconstruct.surface_index import _zeniths, script_cell_zeniths
    from em3d_core.script_cepstrum import imgaussfilt
    from em3d_core.surface_index import descend_index
    from scipy import ndimage

    ps = camera.reconstruction.paper
    out: dict[str, Any] = {}
    angle, anglec, anglecf = theirs["angle"], theirs["anglec"], theirs["anglecf"]
    # outlier removal: the centre (mean of all kept entries, ours; mean of the column means, the script's)
    mine = trim_around_mean(angle, ps.trim_deg)
    col = column_mean_trim(angle, ps.trim_deg)
    kept = lambda a: np.isfinite(a)      # noqa: E731
    out["trim"] = {"cells_differing_ours": int((kept(mine) != kept(anglec)).sum()),
                   "cells_differing_column_means": int((kept(col) != kept(anglec)).sum()),
                   "kept_script": int(kept(anglec).sum())}
    # completion: the fill (45 along columns, 6 along rows) and the Gaussian (MATLAB's 2 ceil(2 sigma) + 1
    # taps; scipy's truncate = 2 would give 19 for sigma 4.7, not 21)
    filled = moving_mean_fill(moving_mean_fill(anglec, ps.fill_cells[0], axis=0), ps.fill_cells[1], axis=1)
    if not np.isfinite(filled).all():
        filled = np.where(np.isfinite(filled), filled, np.nanmean(anglec))
    truncated = ndimage.gaussian_filter(filled, ps.smooth_sigma_cells, mode="nearest", truncate=2.0)
    out["completion"] = {"fill_vs_shim_max_deg": float(np.nanmax(np.abs(filled - theirs["em3d_fill_shim"]))),
                         "statistics_fillmissing_vs_shim_max_deg": float(np.nanmax(np.abs(
                             theirs["em3d_fill_statistics"] - theirs["em3d_fill_shim"]))),
                         "gaussian_ours_vs_script_max_deg": float(np.max(np.abs(
                             imgaussfilt(filled, ps.smooth_sigma_cells) - anglecf))),
                         "gaussian_truncate2_vs_script_max_deg": float(np.max(np.abs(truncated - anglecf))),
                         "taps_matlab": [2 * int(np.ceil(2 * s)) + 1 for s in ps.smooth_sigma_cells],
                         "taps_truncate2": [2 * int(2 * s + 0.5) + 1 for s in ps.smooth_sigma_cells]}
    # level: AVD2, the mean completed depth over the confident cells
    dedh, cm = theirs["DEDH"], theirs["CM"] > 0
    col_means = [dedh[cm[:, j], j].mean() for j in range(dedh.shape[1]) if cm[:, j].any()]
    out["level"] = {"script_AVD2_cm": theirs["AVD2"], "column_means_cm": float(np.mean(col_means)),
                    "all_cells_mean_cm": float(dedh[cm].mean()),
                    "difference_rel": float(dedh[cm].mean() / theirs["AVD2"] - 1.0)}
    # zeniths from the completed depth: the script's |grad| x pw (a slope used as an angle, from forward
    # differences resized back onto the cells) against ours (arctan of central differences)
    theta_ours = script_cell_zeniths(dedh / 100.0, SCRIPT_STRIDE_PX, camera)
    g = theirs["GABD"]
    out["zenith"] = {"script_GABD_median": float(np.median(g[cm])), "ours_median_rad": float(np.median(theta_ours[cm])),
                     "arctan_script_GABD_median_rad": float(np.median(np.arctan(g[cm])))}
    # the index: the search on the script's cost reproduces n2; then ours on the script's cell inputs
    d = np.clip(theirs["doplr"][cm], 0.0, 1.0)
    steps, counts = ps.ns_steps, ps.ns_step_counts
    ns: dict[str, float] = {"script_n2": theirs["n2"]}
    if script_cost is not None:
        ns["search_on_script_cost"] = descend_index(grid_cost(NS_GRID, script_cost), ps.ns_start, steps, counts)
        mine_cost = np.array([abs(float(np.sum(_zeniths(d, n) - g[cm]))) for n in NS_GRID])
        differ = np.abs(mine_cost - script_cost) > 1e-6 * np.maximum(1.0, script_cost)
        ns["cost_differs_below_n"] = float(NS_GRID[differ].max()) if differ.any() else float("nan")
    ns["ours_cost_script_inputs"] = descend_index(lambda n: abs(float(np.sum(_zeniths(d, n) - g[cm]))),
                                                  ps.ns_start, steps, counts)
    ns["ours_cost_arctan_slopes"] = descend_index(lambda n: abs(float(np.sum(_zeniths(d, n) - np.arctan(g[cm])))),
                                                  ps.ns_start, steps, counts)
    ns["ours_cost_our_zeniths"] = descend_index(lambda n: abs(float(np.sum(_zeniths(d, n) - theta_ours[cm]))),
                                                ps.ns_start, steps, counts)
    out["n_s"] = ns
    if ours is not None and "dolp" in ours.maps and ours.binning == 2 and ours.maps["dolp"].shape == theirs["DoP"].shape:
        from em3d_core.reconstruct.surface_index import script_cell_dolp
        dolp = np.asarray(ours.maps["dolp"], float)
        both = np.isfinite(dolp) & np.isfinite(theirs["DoP"])
        cells_theirs_dop = script_cell_dolp(theirs["DoP"], theirs["doplr"].shape)
        cells_ours = script_cell_dolp(dolp, theirs["doplr"].shape)
        if cells_ours.shape == theirs["doplr"].shape:
            tile = cells_theirs_dop[cm]
            ns["ours_cost_tile_means_of_script_DoP"] = descend_index(
                lambda n: abs(float(np.sum(_zeniths(np.clip(tile, 0, 1), n) - g[cm]))), ps.ns_start, steps, counts)
            ns["ours_cost_our_cells"] = descend_index(
                lambda n: abs(float(np.sum(_zeniths(np.clip(cells_ours[cm], 0, 1), n) - theta_ours[cm]))),
                ps.ns_start, steps, counts)
            out["dolp"] = {"map_median_abs_diff": float(np.median(np.abs(dolp[both] - theirs["DoP"][both]))),
                           "map_median_script": float(np.median(theirs["DoP"][both])),
                           "cells_tile_means_of_script_DoP_vs_doplr_median_abs": float(np.nanmedian(np.abs(
                               cells_theirs_dop - theirs["doplr"]))),
                           "cells_ours_vs_doplr_median_abs": float(np.nanmedian(np.abs(cells_ours - theirs["doplr"])))}
    if ours is not None and ours.maps.get("phi") is not None and ours.maps["phi"].shape == theirs["PHIC"].shape:
        # the script's normals: (tan(theta) cos(-PHIC), tan(theta) sin(-PHIC)), so its azimuth in our
        # frame is -PHIC; where our AoLP lies near the 0 / pi wrap, medians of it "as a number" differ
        phi, ref = np.asarray(ours.maps["phi"], float), -theirs["PHIC"]
        diff = np.abs(np.angle(np.exp(1j * (phi - ref))))
        ok = np.isfinite(diff)
        aolp = np.asarray(ours.maps["aolp"], float)
        near = ok & (np.minimum(aolp, np.pi - aolp) < 0.3)
        far = ok & ~near
        out["azimuth"] = {"median_abs_diff_rad": float(np.median(diff[ok])),
                          "share_opposite": float(np.mean(diff[ok] > np.pi / 2)),
                          "share_aolp_near_wrap": float(near.sum() / max(ok.sum(), 1)),
                          "median_abs_diff_near_wrap_rad": float(np.median(diff[near])) if near.any() else float("nan"),
                          "median_abs_diff_elsewhere_rad": float(np.median(diff[far])) if far.any() else float("nan"),
                          "share_opposite_elsewhere": float(np.mean(diff[far] > np.pi / 2)) if far.any() else float("nan")}
    return out


# ---------------------------------------------------------------------------------------- study
def simulate(scene: str, roi: tuple[int, int, int, int], spp: int) -> tuple[Path, bool, float]:
    """The frame through the benchmark's simulation cache: (folder, cached, seconds)."""
    from benchmark.cache import default_cache_dir
    from benchmark.runner import simulate_cached
    from benchmark.suites import Run

    sim_dir, cached, seconds, _ = simulate_cached(Run(name="authors_script", scene=scene, roi=roi, spp=spp),
                                                  default_cache_dir())
    return sim_dir, cached, seconds


def camera_constants(camera) -> CameraConstants:
    """Our camera's :class:`CameraConstants` (its calibration and pixel footprint)."""
    cal = camera.calibration
    lo, hi = sorted((float(cal.angles_rad[0]), float(cal.angles_rad[-1])))
    img = camera.optics.image_distance_m
    pitch = camera.sensor.pixel_pitch_m
    return CameraConstants(a_rad=float(cal.a_rad), b_rad_m=float(cal.b_rad_m), lo_rad=lo, hi_rad=hi,
                           step_rad=SCRIPT_STRIDE_PX * pitch / img, superpixel_rad=2 * pitch / img,
                           lobe_separation_px=float(cal.lobe_separation_px))


def paper_camera(camera):
    """The camera for our paper method on this frame: main's paper method before the script-following
    one had no ``[reconstruction.paper]`` table, so its cue windows are set to the script's 400 / 100 px."""
    cfg = camera.reconstruction
    if hasattr(cfg, "paper"):
        return camera
    return dataclasses.replace(camera, reconstruction=cfg.updated(window_px=SCRIPT_WINDOW_PX,
                                                                  stride_px=SCRIPT_STRIDE_PX))


def our_stages(result, geometry: ScriptGeometry) -> dict[str, Any]:
    """Our method's counterparts of the script's stages, on the script's window grid (script angle
    convention, degrees) and the polarization crop's superpixel grid (depth, cm)."""
    cue = result.cue
    v, u = geometry.window_centres()
    iv, dv = nearest_index(cue.centres_v, v)
    iu, du = nearest_index(cue.centres_u, u)
    pick = np.ix_(iv, iu)
    maps = result.maps
    out: dict[str, Any] = {"grid_offset_px": max(dv, du)}
    if "script_angle_deg" in maps:
        out["angle"] = np.asarray(maps["script_angle_deg"], float)[pick]
        out["anglec"] = np.asarray(maps["script_angle_trimmed_deg"], float)[pick]
        out["anglecf"] = np.asarray(maps["script_angle_completed_deg"], float)[pick]
    else:   # main's paper method: the cepstrum's angle, NaN where its confidence test rejected the window
        from em3d_core.script_cepstrum import from_package_angle_rad
        ang = from_package_angle_rad(cue.angle_rad)
        out["angle"] = np.where(np.isfinite(cue.depth_m), ang, np.nan)[pick]
    depth = np.asarray(result.depth, float) * 100.0
    if result.binning == 1:
        depth = bin2(depth)
    p = geometry.pol
    out["depth_cm"] = depth[p.row0 // 2:(p.row0 + p.rows) // 2, p.col0 // 2:(p.col0 + p.cols) // 2]
    segs = sorted(result.segments, key=lambda s: -s.pixels)
    out["n_s"] = float(segs[0].n_s) if segs else float("nan")
    return out


def write_figure(path: Path, theirs: dict[str, Any], ours: dict[str, Any], section: dict[str, np.ndarray]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = [k for k in ("angle", "anglec", "anglecf") if k in ours]
    fig, axes = plt.subplots(2, max(3, len(stages) + 1), figsize=(4 * max(3, len(stages) + 1), 7.5))
    for j, k in enumerate(stages):
        a, b = theirs[k], ours[k]
        lo, hi = np.nanpercentile(np.concatenate([a.ravel(), b.ravel()]), [2, 98])
        axes[0, j].imshow(a, vmin=lo, vmax=hi, cmap="viridis")
        axes[0, j].set_title(f"script `{k}` (deg)")
        im = axes[1, j].imshow(b, vmin=lo, vmax=hi, cmap="viridis")
        axes[1, j].set_title(f"ours, as `{k}` (deg)")
        fig.colorbar(im, ax=axes[1, j], fraction=0.046)
    ax = axes[0, len(stages)]
    x = np.arange(section["theirs"].size)
    ax.plot(x, section["truth"], "k-", label="truth")
    ax.plot(x, section["theirs"], "r--", label="script (ABDM)")
    ax.plot(x, section["ours"], "b:", label="ours")
    ax.set_xlabel("superpixel column")
    ax.set_ylabel("depth (cm)")
    ax.set_title("section (band mean)")
    ax.legend(fontsize=8)
    d = ours["depth_cm"] - theirs["ABDM"]
    lim = np.nanpercentile(np.abs(d), 99) if np.isfinite(d).any() else 1.0
    im = axes[1, len(stages)].imshow(d, cmap="coolwarm", vmin=-lim, vmax=lim)
    axes[1, len(stages)].set_title("ours - script depth (cm)")
    fig.colorbar(im, ax=axes[1, len(stages)], fraction=0.046)
    for ax in axes.ravel()[len(stages) * 0:]:
        if not ax.has_data():
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def run_study(script_dir: Path, out: Path, *, scene: str, roi: tuple[int, int, int, int], spp: int,
              method: str, timeout_s: float, reuse_octave: bool = False,
              literal_gradient: bool = False) -> dict[str, Any]:
    """The whole study (module docstring); returns the JSON it writes. With ``reuse_octave`` an
    earlier run's intermediates in ``out/octave`` are read instead of running Octave again, where the
    patched script is byte-identical to the one that made them (same frame, crops and constants)."""
    from scipy.io import savemat

    from em3d_core.camera import load_camera
    from em3d_core.io import read_json, read_raw, write_json
    from em3d_core.metrics import load_truth, paper_section_error, resample_truth
    from em3d_core.reconstruct import reconstruct

    exe = find_octave()
    text = (script_dir / SCRIPT_NAME).read_text(encoding="utf-8", errors="replace")
    for name in THEIR_FUNCTIONS:
        if not (script_dir / name).is_file():
            raise FileNotFoundError(f"{script_dir / name}: the script calls it")
    sim_dir, cached, t_sim = simulate(scene, roi, spp)
    camera = load_camera(sim_dir / "camera.toml")
    raw = read_raw(sim_dir / "raw.png")
    frame = to_8bit(raw, camera.sensor.max_count)
    geometry = whole_frame_geometry(*frame.shape)

    oct_dir = out / "octave"
    shim_dir = oct_dir / "shims"
    shim_dir.mkdir(parents=True, exist_ok=True)
    frame_file = oct_dir / "raw_image.bmp"          # an 8-bit greyscale BMP, as their camera wrote
    from PIL import Image
    Image.fromarray(frame, mode="L").save(frame_file)
    frame_back = read_raw(frame_file)
    if not np.array_equal(frame_back, frame):
        raise RuntimeError(f"{frame_file} does not read back as the frame written")

    truth = load_truth(sim_dir)
    pol = geometry.pol
    grid = resample_truth(truth, (frame.shape[0] // 2, frame.shape[1] // 2))
    zt = grid.z[pol.row0 // 2:(pol.row0 + pol.rows) // 2, pol.col0 // 2:(pol.col0 + pol.cols) // 2]
    mt = grid.mask[pol.row0 // 2:(pol.row0 + pol.rows) // 2, pol.col0 // 2:(pol.col0 + pol.cols) // 2]
    ids = grid.object_id[pol.row0 // 2:(pol.row0 + pol.rows) // 2, pol.col0 // 2:(pol.col0 + pol.cols) // 2]
    band = paper_section_error(zt, zt, mt, object_id=ids)
    r0, r1 = band.rows
    # the script's zg: the truth's band mean on every column (the script averages ABDM over all of them)
    with np.errstate(invalid="ignore"):
        zg = np.nanmean(np.where(mt, zt, np.nan)[r0:r1 + 1], axis=0) * 100.0
    truth_file = oct_dir / "truth_section.mat"
    savemat(str(truth_file), {"zg": zg[None, :]})
    settings = PatchSettings(frame_file=str(frame_file.resolve()), geometry=geometry, camera=camera_constants(camera),
                             section_rows=(r0, r1), truth_file=str(truth_file.resolve()),
                             save_file=str((oct_dir / "intermediates.mat").resolve()),
                             their_dir=str(script_dir.resolve()), shim_dir=str(shim_dir.resolve()),
                             depth_signed_gradient=not literal_gradient)
    patched = patch_script(text, settings)
    script_file = oct_dir / "em3d_experiment_patched.m"
    same = script_file.is_file() and script_file.read_text() == patched.script
    script_file.write_text(patched.script)
    for name, body in patched.functions.items():
        (oct_dir / name).write_text(body)
    for name, body in patched.shims.items():
        (shim_dir / name).write_text(body)

    timing = oct_dir / "octave_wall_s.json"
    if reuse_octave and same and (oct_dir / "intermediates.mat").is_file() and timing.is_file():
        wall_octave = float(read_json(timing)["octave_wall_s"])     # the run that made them
    else:
        wall_octave, log = run_octave(exe, oct_dir, script_file.name, timeout_s=timeout_s)
        (oct_dir / "octave.log").write_text(log)
        write_json(timing, {"octave_wall_s": wall_octave})
    theirs = load_intermediates(oct_dir / "intermediates.mat")
    cost_file = oct_dir / "script_cost.mat"
    (oct_dir / "script_cost.m").write_text(cost_snippet(str((oct_dir / "intermediates.mat").resolve()),
                                                        str(script_dir.resolve()), str(cost_file.resolve())))
    run_octave(exe, oct_dir, "script_cost.m", timeout_s=timeout_s)
    from scipy.io import loadmat
    script_cost = np.asarray(loadmat(str(cost_file))["cost"], float).ravel()
    if theirs["em3d_frame_sum"] != float(frame.astype(np.int64).sum()):
        raise RuntimeError("Octave read another frame than the one written")

    cam = paper_camera(camera)
    t0 = time.perf_counter()
    result = reconstruct(frame_back, cam, method=method)
    wall_ours = time.perf_counter() - t0
    ours = our_stages(result, geometry)

    stages: dict[str, Any] = {}
    for k in ("angle", "anglec", "anglecf"):
        stages[k] = angle_agreement(theirs[k], ours[k]) if k in ours else {"ours": "no such stage in this method"}
    iors = [float(o.get("ior", float("nan"))) for o in truth.objects if o.get("score", True)]
    stages["n_s"] = {"theirs": theirs["n2"], "ours": ours["n_s"], "difference": ours["n_s"] - theirs["n2"],
                     "truth_ior": iors[0] if iors else float("nan")}
    stages["depth"] = depth_agreement(theirs["ABDM"], ours["depth_cm"])
    stages["diagnosis"] = diagnose(theirs, result, cam, script_cost)
    # our method with the script's index (a one-step search at n2): what remains of the depth difference
    forced = dataclasses.replace(cam, reconstruction=cam.reconstruction.updated(
        ns_start=float(theirs["n2"]), ns_steps=(1e-7,), ns_step_counts=(1,)))
    same_ns = our_stages(reconstruct(frame_back, forced, method=method), geometry)
    stages["depth_at_script_index"] = {"n_s": same_ns["n_s"], **depth_agreement(theirs["ABDM"], same_ns["depth_cm"])}
    z_win = window_truth_depth(truth.z, geometry)
    stages["convention"] = {"median_rel_depth_error": convention_check(theirs["angle"], z_win, camera.calibration),
                            "windows": int(np.isfinite(theirs["angle"]).sum())}
    ours_m = ours["depth_cm"] / 100.0
    sec_ours = paper_section_error(ours_m, zt, mt, object_id=ids)
    sec_theirs = paper_section_error(theirs["ABDM"] / 100.0, zt, mt, object_id=ids)
    with np.errstate(invalid="ignore"):
        zc_ours = np.nanmean(ours["depth_cm"][r0:r1 + 1], axis=0)
    stages["section"] = {"rows": [r0, r1], "script_meanerror": theirs["meanerror"],
                         "script_abdm_paper_section_error": sec_theirs.error,
                         "ours_paper_section_error": sec_ours.error}
    write_figure(out / "authors_script.png", theirs, ours,
                 {"theirs": np.ravel(theirs["zc"]), "ours": zc_ours, "truth": zg})
    data = {"scene": scene, "roi": list(roi), "spp": spp, "sim_dir": str(sim_dir), "simulated_s": t_sim,
            "cached": cached, "method": method, "frame_8bit": {"shape": list(frame.shape), "max": int(frame.max()),
                                                               "median": float(np.median(frame))},
            "geometry": {"cue": dataclasses.asdict(geometry.cue), "polarization": dataclasses.asdict(geometry.pol),
                         "window_grid": [geometry.window_rows, geometry.window_cols], "pa": geometry.pa, "pb": geometry.pb,
                         "our_grid_offset_px": ours["grid_offset_px"]},
            "camera_constants": dataclasses.asdict(settings.camera), "patches": patched.changes,
            "stages": stages, "timings_s": {"octave_wall": wall_octave, "octave_script": theirs["em3d_elapsed_s"],
                                            "ours_reconstruct_wall": wall_ours, "ours_stages": result.timings_s},
            "targets": {"angle_deg": TARGET_ANGLE_DEG, "n_s": TARGET_NS, "depth_rel": TARGET_DEPTH_REL},
            "paper_settings": bool(hasattr(camera.reconstruction, "paper")),
            "azimuth_reference": "literal diff(anglecf)" if literal_gradient else "along the depth's gradient"}
    write_json(out / "authors_script.json", data)
    (out / "report.md").write_text(format_report(data))
    return data


def _f(x: Any, fmt: str = ".3f") -> str:
    try:
        return format(float(x), fmt)
    except (TypeError, ValueError):
        return str(x)


def format_report(d: dict[str, Any]) -> str:
    """report.md of the study's JSON."""
    s = d["stages"]
    g = d["geometry"]
    lines = [
        "# EM3D's paper method against the authors' script (GNU Octave)", "",
        f"Frame: `{d['scene']}`, window {d['roi']} (x, y, w, h px), {d['spp']} spp, converted to 8 bits "
        f"(median {d['frame_8bit']['median']:.0f}, max {d['frame_8bit']['max']}); the same 8-bit frame went to both.",
        f"Crops: cue {g['cue']} (windows {g['window_grid'][0]} x {g['window_grid'][1]}, pa = {g['pa']}, pb = {g['pb']}), "
        f"polarization {g['polarization']}: the same region. (In the script they differ: the cue crop is 2000 x 1600 px "
        "at rows 25-2024, columns 715-2314, the polarization crop 1300 x 1040 px at rows 525-1824, columns 981-2020, yet "
        "its cue grid is resized onto the polarization grid as if both covered one region.)",
        f"Our method: `{d['method']}`" + ("" if d["paper_settings"] else
                                          " (main's paper method before the script-following one; cue windows set to "
                                          "the script's 400 / 100 px)") +
        f"; its window grid is off the script's by {_f(g['our_grid_offset_px'], '.1f')} px. The script's azimuth "
        f"reference: {d.get('azimuth_reference')}.", "",
        "| stage | windows (both / only script / only ours) | max abs diff | mean abs diff | within target |",
        "| --- | --- | --- | --- | --- |"]
    for k in ("angle", "anglec", "anglecf"):
        a = s[k]
        if "both" in a:
            lines.append(f"| `{k}` (deg) | {a['both']} / {a['only_theirs']} / {a['only_ours']} | {_f(a['max_abs_deg'])} | "
                         f"{_f(a['mean_abs_deg'])} | {_f(100 * a['within_target'], '.0f')} % (<= {TARGET_ANGLE_DEG} deg) |")
        else:
            lines.append(f"| `{k}` | {a['ours']} | | | |")
    n = s["n_s"]
    lines.append(f"| `n2` (n_s) | script {_f(n['theirs'], '.4f')}, ours {_f(n['ours'], '.4f')} (true index "
                 f"{_f(n.get('truth_ior'), '.3f')}) | {_f(abs(n['difference']), '.4f')} | | "
                 f"{'yes' if abs(n['difference']) <= TARGET_NS else 'no'} (<= {TARGET_NS}) |")
    dp = s["depth"]
    if "mean_rel" in dp:
        lines.append(f"| `ABDM` depth | {dp.get('pixels', 0)} superpixels | {_f(100 * dp.get('max_rel', float('nan')), '.3f')} % | "
                     f"{_f(100 * dp['mean_rel'], '.4f')} % (bias {_f(dp.get('bias_cm'), '.3f')} cm) | "
                     f"{_f(100 * dp.get('within_target', float('nan')), '.0f')} % (<= {100 * TARGET_DEPTH_REL:g} %) |")
    else:
        lines.append(f"| `ABDM` depth | {dp.get('error')} | | | |")
    conv = s["convention"]["median_rel_depth_error"]
    lines += ["", f"Angle convention, checked on the frame: the script's per-window angles ({s['convention']['windows']} "
              "windows) read through our calibration under each candidate map, median |z - z_true| / z_true: "
              + "; ".join(f"{k}: {_f(100 * v, '.2f')} %" for k, v in conv.items()) + "."]
    dg = s.get("diagnosis")
    if dg:
        c, lv, z, ns = dg["completion"], dg["level"], dg["zenith"], dg["n_s"]
        lines += ["", "Each of our steps fed the script's own input to that step (its intermediates):", "",
                  f"- outlier removal (12 then 8 deg about the mean): cells kept differently from the script's "
                  f"`anglec` by our mean of all kept angles: {dg['trim']['cells_differing_ours']}, by the mean of the "
                  f"column means (the script's `nanmean(nanmean(anglec))`): {dg['trim']['cells_differing_column_means']} "
                  f"(of {dg['trim']['kept_script']} kept);",
                  f"- fill: our moving-mean fill against the shim {_f(c['fill_vs_shim_max_deg'], '.2g')} deg; "
                  f"octave-statistics' own `fillmissing` against the shim {_f(c['statistics_fillmissing_vs_shim_max_deg'], '.2g')} deg;",
                  f"- Gaussian of the filled angles: ours (`script_cepstrum.imgaussfilt`, MATLAB's {c['taps_matlab']} taps) "
                  f"against the script's `anglecf` {_f(c['gaussian_ours_vs_script_max_deg'], '.2g')} deg at most; scipy's "
                  f"truncate = 2 ({c['taps_truncate2']} taps) {_f(c['gaussian_truncate2_vs_script_max_deg'], '.2g')} deg;",
                  f"- level `AVD2`: the script's mean of the column means {_f(lv['script_AVD2_cm'], '.4f')} cm, the mean "
                  f"over all confident cells {_f(lv['all_cells_mean_cm'], '.4f')} cm ({_f(1e6 * lv['difference_rel'], '.1f')} ppm);",
                  f"- depth zeniths on the cells: the script's slope |grad z| x pw used as an angle (median "
                  f"{_f(z['script_GABD_median'], '.4f')}), its arctan {_f(z['arctan_script_GABD_median_rad'], '.4f')} rad, ours "
                  f"(arctan of central differences at each cell's footprint) {_f(z['ours_median_rad'], '.4f')} rad;",
                  f"- index: the script's `n2` {_f(ns['script_n2'], '.4f')}; our search on the script's own cost (Octave, "
                  f"its `theta_cal_fun`) {_f(ns.get('search_on_script_cost'), '.4f')}; our cost on the script's cell DoLP and "
                  f"slopes {_f(ns['ours_cost_script_inputs'], '.4f')} (the costs differ only below n = "
                  f"{_f(ns.get('cost_differs_below_n'), '.3f')}), with arctan of the slopes {_f(ns['ours_cost_arctan_slopes'], '.4f')}, "
                  f"with our zeniths of the script's completed depth {_f(ns['ours_cost_our_zeniths'], '.4f')}."]
        if "ours_cost_tile_means_of_script_DoP" in ns:
            lines.append(f"- index from cell DoLP as we take it (the means of the whole grid's gv x gu tiles) of the script's "
                         f"`DoP`, with the script's slopes: {_f(ns['ours_cost_tile_means_of_script_DoP'], '.4f')}; ours from our "
                         f"cells throughout (our DoLP, our zeniths of the script's completed depth): "
                         f"{_f(ns['ours_cost_our_cells'], '.4f')}.")
        if "dolp" in dg:
            dl = dg["dolp"]
            lines.append(f"- DoLP: ours against the script's `DoP` on the superpixel grid, median |diff| "
                         f"{_f(dl['map_median_abs_diff'], '.4f')} (its median {_f(dl['map_median_script'], '.4f')}); on the cells, "
                         f"our tile means of the script's `DoP` against its `doplr` (`imresize` to the cell grid) "
                         f"{_f(dl['cells_tile_means_of_script_DoP_vs_doplr_median_abs'], '.4f')}, ours against `doplr` "
                         f"{_f(dl['cells_ours_vs_doplr_median_abs'], '.4f')}.")
    az = (dg or {}).get("azimuth")
    if az:
        lines.append(f"- azimuth (the script's is -PHIC in our frame): median |difference| "
                     f"{_f(az['median_abs_diff_rad'], '.3f')} rad, opposite (> 90 deg) on {_f(100 * az['share_opposite'], '.1f')} % "
                     f"of the pixels; where our AoLP is within 0.3 rad of its 0 / pi wrap ({_f(100 * az['share_aolp_near_wrap'], '.0f')} %) "
                     f"{_f(az['median_abs_diff_near_wrap_rad'], '.3f')} rad, elsewhere {_f(az['median_abs_diff_elsewhere_rad'], '.3f')} rad "
                     f"and {_f(100 * az['share_opposite_elsewhere'], '.1f')} % opposite.")
    ds = s.get("depth_at_script_index")
    if ds and "mean_rel" in ds:
        lines += ["", f"Our method with the script's index forced (n_s = {_f(ds['n_s'], '.3f')}): depth against `ABDM` "
                  f"{_f(100 * ds['mean_rel'], '.4f')} % mean, {_f(100 * ds['max_rel'], '.3f')} % at most, "
                  f"{_f(100 * ds['within_target'], '.0f')} % of the superpixels within {100 * TARGET_DEPTH_REL:g} %."]
    sec = s["section"]
    t = d["timings_s"]
    lines += ["",
              f"Section (rows {sec['rows'][0]}-{sec['rows'][1]} of the superpixel grid, the truth's): the script's "
              f"`meanerror` {_f(100 * sec['script_meanerror'], '.3f')} % (em3d_core.metrics.paper_section_error of its "
              f"ABDM: {_f(100 * sec['script_abdm_paper_section_error'], '.3f')} %); ours "
              f"{_f(100 * sec['ours_paper_section_error'], '.3f')} %.", "",
              f"Time on this machine: Octave {_f(t['octave_wall'], '.1f')} s wall clock (the script itself "
              f"{_f(t['octave_script'], '.1f')} s), our reconstruct {_f(t['ours_reconstruct_wall'], '.2f')} s.", "",
              "Patches applied to the script:", ""] + [f"- {c}" for c in d["patches"]] + [""]
    return "\n".join(lines)


def _roi(text: str) -> tuple[int, int, int, int]:
    parts = [int(v) for v in text.split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError("expected X,Y,W,H")
    return tuple(parts)  # type: ignore[return-value]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.authors_script", description=__doc__.splitlines()[0])
    ap.add_argument("--script-dir", type=Path, required=True,
                    help="folder holding the authors' EM3D_experiment.m and the functions it calls")
    ap.add_argument("--out", type=Path, required=True, help="folder for report.md, authors_script.json/.png, octave/")
    ap.add_argument("--scene", default=DEFAULT_SCENE, help=f"scene of scenes/ (default {DEFAULT_SCENE})")
    ap.add_argument("--roi", type=_roi, default=DEFAULT_ROI,
                    help="sensor window X,Y,W,H px; W and H multiples of 100, at least 400 (default %(default)s)")
    ap.add_argument("--spp", type=int, default=DEFAULT_SPP, help=f"samples per pixel (default {DEFAULT_SPP})")
    ap.add_argument("--method", default="paper", help="our method to compare (default paper)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds Octave may run (default 3600)")
    ap.add_argument("--force", action="store_true", help="overwrite an earlier study in --out")
    ap.add_argument("--literal-gradient", action="store_true",
                    help="keep the script's azimuth reference diff(anglecf) as it is (it points against the depth's "
                         "gradient where the angle falls with depth, as with our camera); default: along the depth's")
    ap.add_argument("--reuse-octave", action="store_true",
                    help="with --force: reuse the script's intermediates of an earlier run in --out where the "
                         "patched script is the same (Octave runs for minutes); our method runs again")
    args = ap.parse_args(argv)
    from em3d_core.errors import InputError
    from em3d_core.io import prepare_out_dir

    try:
        if not (args.script_dir / SCRIPT_NAME).is_file():
            raise InputError(f"holds no {SCRIPT_NAME}", path=args.script_dir, field="--script-dir")
        find_octave()                    # before anything is written: without Octave, say how to install it
        out = prepare_out_dir(args.out, list(OUTPUTS), force=args.force)
        data = run_study(args.script_dir, out, scene=args.scene, roi=args.roi, spp=args.spp, method=args.method,
                         timeout_s=args.timeout, reuse_octave=args.reuse_octave,
                         literal_gradient=args.literal_gradient)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print((out / "report.md").read_text())
    return 0 if data else 1


if __name__ == "__main__":
    sys.exit(main())
