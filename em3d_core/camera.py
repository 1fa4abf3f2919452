"""Camera model: sensor, illumination, optics, depth calibration and reconstruction settings.

Everything the core needs to reconstruct a frame is in one ``camera.toml``; this module maps it onto
dataclasses, validates it (errors name the file and the field) and writes it back.

Frames and units follow docs/design.md: metres, radians, OpenCV camera frame (x right, y down, z forward),
pixel coordinates (u right, v down) on the *full* sensor unless stated otherwise.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from em3d_core.errors import InputError

DEFAULT_MOSAIC: tuple[tuple[int, int], tuple[int, int]] = ((90, 45), (135, 0))


# ---------------------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class Sensor:
    """Polarization image sensor (Sony IMX250MZR by default).

    The window ``roi`` = (x, y, width, height) on the full ``width_px`` x ``height_px`` sensor is the
    part that a frame holds; the principal point stays at the full sensor's centre.
    """

    name: str = "Sony IMX250MZR"
    width_px: int = 2448                 # Sony IMX250 datasheet: 2448 x 2048 effective pixels
    height_px: int = 2048
    pixel_pitch_m: float = 3.45e-6       # Sony IMX250 datasheet: 3.45 um square pixels
    bit_depth: int = 12                  # 12-bit ADC mode
    mosaic: tuple[tuple[int, int], tuple[int, int]] = DEFAULT_MOSAIC  # degrees at (row, col) of 2x2
    full_well_e: float = 10500.0         # published IMX250 figures: ~10.5 ke- saturation capacity
    read_noise_e: float = 2.9            # 10.5 ke- / 10^(71 dB / 20) = 2.96 e- (71 dB dynamic range)
    dark_offset_counts: float = 0.0      # black level added by the ADC (the IMX250 default is 0 at 12 bit)
    quantum_efficiency: float = 0.30     # ASSUMED: not published for the MZR at 800 nm; the mono IMX250
                                         # curve reads ~30-35 % at 800 nm, the on-chip polarizer is apart
    extinction_ratio: float = 100.0      # ASSUMED: not published for the MZR at 800 nm; Sony quotes
                                         # ~300:1 in the visible and wire grids weaken in the NIR
    polarizer_transmission: float = 0.8  # ASSUMED: pass-axis transmission of the on-chip wire grid
    roi: tuple[int, int, int, int] = (0, 0, 2448, 2048)  # x, y, width, height of the frame (pixels)

    def validate(self, where: str) -> None:
        _positive(self, where, "width_px", "height_px", "pixel_pitch_m", "bit_depth", "full_well_e",
                  "quantum_efficiency", "extinction_ratio", "polarizer_transmission")
        _nonneg(self, where, "read_noise_e", "dark_offset_counts")
        if self.width_px % 2 or self.height_px % 2:
            raise InputError("sensor size must be even for a 2x2 mosaic", field=f"{where}.width_px")
        if not 1 <= self.bit_depth <= 16:
            raise InputError(f"must be 1..16, got {self.bit_depth}", field=f"{where}.bit_depth")
        if self.quantum_efficiency > 1 or self.polarizer_transmission > 1:
            raise InputError("must be at most 1", field=f"{where}.quantum_efficiency/polarizer_transmission")
        if self.extinction_ratio < 1:
            raise InputError(f"must be >= 1, got {self.extinction_ratio}", field=f"{where}.extinction_ratio")
        angles = sorted(int(a) for row in self.mosaic for a in row)
        if len(self.mosaic) != 2 or any(len(r) != 2 for r in self.mosaic) or angles != [0, 45, 90, 135]:
            raise InputError(f"must be a 2x2 permutation of 0, 45, 90, 135 degrees, got {self.mosaic}",
                             field=f"{where}.mosaic")
        x, y, w, h = self.roi
        if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > self.width_px or y + h > self.height_px:
            raise InputError(f"window {self.roi} is not inside the {self.width_px}x{self.height_px} sensor",
                             field=f"{where}.roi")
        if x % 2 or y % 2 or w % 2 or h % 2:
            raise InputError(f"window {self.roi} must have even origin and size (2x2 mosaic)",
                             field=f"{where}.roi")

    @property
    def max_count(self) -> int:
        """Largest ADC code, ``2**bit_depth - 1``."""
        return (1 << self.bit_depth) - 1

    @property
    def gain_e_per_count(self) -> float:
        """Conversion gain (electrons per ADC count) that maps the full well onto the ADC range."""
        return self.full_well_e / self.max_count


@dataclass(frozen=True)
class Illumination:
    """Spectrum of the (unpolarized) light source; the paper's LED is 800 nm with 60 nm bandwidth."""

    center_wavelength_m: float = 800e-9
    bandwidth_m: float = 60e-9           # full width at half maximum
    n_wavelengths: int = 7               # spectral samples for the polychromatic PSF

    def validate(self, where: str) -> None:
        _positive(self, where, "center_wavelength_m", "n_wavelengths")
        _nonneg(self, where, "bandwidth_m")
        if not 200e-9 < self.center_wavelength_m < 2e-6:
            raise InputError(f"{self.center_wavelength_m} m is not an optical wavelength",
                             field=f"{where}.center_wavelength_m")

    def wavelengths_m(self) -> np.ndarray:
        """Spectral sample wavelengths (m), uniform over +-FWHM around the centre."""
        if self.n_wavelengths == 1 or self.bandwidth_m == 0:
            return np.array([self.center_wavelength_m])
        return self.center_wavelength_m + np.linspace(-1, 1, self.n_wavelengths) * self.bandwidth_m

    def weights(self) -> np.ndarray:
        """Gaussian spectral weights (FWHM = bandwidth) at :meth:`wavelengths_m`, summing to 1."""
        lam = self.wavelengths_m()
        if lam.size == 1:
            return np.ones(1)
        sigma = self.bandwidth_m / (2 * math.sqrt(2 * math.log(2)))
        w = np.exp(-0.5 * ((lam - self.center_wavelength_m) / sigma) ** 2)
        return w / w.sum()


@dataclass(frozen=True)
class Optics:
    """Diffractive-refractive hybrid lens: a thin refractive lens with the DH DOE in its pupil.

    The em3d-prototype values (chosen in em3d_sim.optics, see em3d_core/presets/em3d-prototype.toml):
    the DH rotation over the design range depends only on the pupil radius R and the focus distance
    (defocus zeta = pi/lambda (1/z - 1/z_f) R**2, Eq. S3): D = 6.4 mm gives about 157 deg over
    0.5-1.8 m (>= 135 and < 180 deg, so an angle known modulo pi stays unambiguous); z_f = 0.78 m puts
    the focus at the middle of the range in 1/z (1/0.5 + 1/1.8)/2 = 1/0.7826 m, so the rotation is
    symmetric about focus. The lobe separation scales with lambda * f / D: f = 55 mm (F/8.6) puts the
    lobes 33-34 px apart on 3.45 um pixels (the core's estimator expects about 32).
    """

    focal_length_m: float = 0.055
    aperture_diameter_m: float = 0.0064  # entrance-pupil (DOE) diameter
    focus_distance_m: float = 0.78       # object distance in focus (z_f of Eq. S3)
    doe_foci: int = 2                    # N of Eq. S4 (2: double helix)
    doe_zones: int = 12                  # L of Eq. S4
    doe_epsilon: float = 0.8             # epsilon of Eq. S4
    design_wavelength_m: float = 800e-9
    phase_levels: int = 8                # 0 = continuous phase; the fabricated DOE has 8 levels
    diffraction_efficiency: float = 0.8763  # measured in the paper (Methods), through a 200 um pinhole
    optimize_iterations: int = 10        # iterative Fourier optimization of Fig. S4 (0 = initial phase)
    optimize_depths: int = 33            # design depths of Eq. S5 over depth_min_m..depth_max_m (paper: 9)
    optimize_end_weight: float = 1.0     # w_1 = w_N relative to the inner weights of Eq. S5 (paper: "larger")
    optimize_target: str = "linear"      # Gaussian targets on the lobe peaks ("peak", the paper) or on an
                                         # ideal rotation linear in 1/z ("linear", straightens the rotation)
    mix_undiffracted: bool = False       # mix (1 - diffraction_efficiency) of DOE-free defocused light into
                                         # the PSF. Off: the paper's 87.63 % is P_f / P_ref through a 200 um
                                         # pinhole AT focus, which the focused zero order passes, so its loss
                                         # is reflection / wide-angle scatter (a throughput), not a zero order;
                                         # the DOE's own zero order (dispersion, 8 levels) is simulated anyway
    depth_min_m: float = 0.5             # design / calibrated depth range (paper: 50-180 cm)
    depth_max_m: float = 1.8

    def validate(self, where: str) -> None:
        _positive(self, where, "focal_length_m", "aperture_diameter_m", "focus_distance_m", "doe_foci",
                  "doe_zones", "doe_epsilon", "design_wavelength_m", "diffraction_efficiency")
        _nonneg(self, where, "phase_levels", "optimize_iterations")
        if self.focus_distance_m <= self.focal_length_m:
            raise InputError("must exceed the focal length (a real image)", field=f"{where}.focus_distance_m")
        if self.diffraction_efficiency > 1:
            raise InputError("must be at most 1", field=f"{where}.diffraction_efficiency")
        _positive(self, where, "optimize_end_weight", "depth_min_m", "depth_max_m")
        if not isinstance(self.optimize_depths, int) or self.optimize_depths < 2:
            raise InputError(f"must be an integer >= 2, got {self.optimize_depths!r}", field=f"{where}.optimize_depths")
        if self.optimize_target not in ("peak", "linear"):
            raise InputError(f"must be 'peak' or 'linear', got {self.optimize_target!r}",
                             field=f"{where}.optimize_target")
        if self.depth_max_m <= self.depth_min_m:
            raise InputError("must exceed depth_min_m", field=f"{where}.depth_max_m")

    @property
    def image_distance_m(self) -> float:
        """Lens-to-sensor distance (m) that focuses ``focus_distance_m`` (thin-lens equation)."""
        f, z = self.focal_length_m, self.focus_distance_m
        return f * z / (z - f)


@dataclass(frozen=True)
class Calibration:
    """Rotation-to-depth calibration of the DH PSF: ``angle(z) = a - b / z``.

    ``angles_rad`` is the measured table at ``depths_m``, unwrapped (continuous, no jumps of pi) and
    monotonic; the angle is that of the line through the two lobes, measured in the image plane
    from +u toward +v. A measured angle known modulo pi maps to the unique branch inside the table's
    range (see :func:`depth_from_angle`).
    """

    a_rad: float
    b_rad_m: float
    depths_m: tuple[float, ...]
    angles_rad: tuple[float, ...]
    lobe_separation_px: float
    model: str = "a_minus_b_over_z"
    residual_rms_rad: float = 0.0
    estimator: str = "lobe_centroid"     # what measured angles_rad: "lobe_centroid" or "cepstrum"
    psf_stack: str = ""                  # the PSF stack file (psf_stack.npz of `em3d psf` or `em3d psf import`)
                                         # that the likelihood cue fits; relative to the camera file

    def validate(self, where: str) -> None:
        _positive(self, where, "lobe_separation_px")
        if len(self.depths_m) < 2 or len(self.depths_m) != len(self.angles_rad):
            raise InputError("needs at least two depths and one angle per depth", field=f"{where}.depths_m")
        d = np.asarray(self.depths_m)
        if np.any(d <= 0) or np.any(np.diff(d) <= 0):
            raise InputError("must be positive and strictly increasing", field=f"{where}.depths_m")
        if self.model != "a_minus_b_over_z":
            raise InputError(f"unknown model {self.model!r}; expected 'a_minus_b_over_z'", field=f"{where}.model")
        if self.b_rad_m == 0:
            raise InputError("must be non-zero", field=f"{where}.b_rad_m")

    @property
    def z_min_m(self) -> float:
        return float(self.depths_m[0])

    @property
    def z_max_m(self) -> float:
        return float(self.depths_m[-1])


@dataclass(frozen=True)
class PolarimetrySettings:
    """Stage 1 (``em3d_core.reconstruct.polarimetry``): Stokes, DoLP and AoLP on the working grid."""

    median_size_px: int = 5              # paper: median filter of DoLP and AoLP (its denoising); 0 = off
    stokes_sigma_px: float = 1.0         # improved: Gaussian smoothing of S1/S0, S2/S0 on the superpixel grid
    dark_fraction: float = 0.02          # S0 below this fraction of the frame's 99.9th percentile: no signal
    min_dolp: float = 0.005              # pixels with a lower DoLP carry no zenith information

    def validate(self, where: str) -> None:
        _nonneg(self, where, "median_size_px", "stokes_sigma_px", "dark_fraction", "min_dolp")


@dataclass(frozen=True)
class CueSettings:
    """Stage 2 (``em3d_core.reconstruct.cue``, :mod:`em3d_core.depth_cue`): the cepstrum of overlapping
    sub-images of S0. docs/studies.md holds the measurements behind the thresholds."""

    window_px: int = 96                  # sub-image size on the sensor (pixels); > 2 * ring max + 8
    stride_px: int = 48                  # step between sub-images (pixels): the depth-cue grid
    ring_min_factor: float = 0.75        # ring of lobe separations searched, x calibration separation
    ring_max_factor: float = 1.3
    cepstrum_smooth_px: float = 1.0      # Gaussian smoothing of the cepstrum (pixels)
    confidence_threshold: float = 0.35   # cepstrum confidence below which a window is a void
    min_texture_snr: float = 0.5         # texture/noise variance ratio below which a window is a void
    cue_rescue_floor: float = 0.15       # improved: in a segment where < 40 % of the textured windows pass
                                         # the threshold, windows of at least this confidence that agree
                                         # (2 %) with a neighbour count too (0 = off, the paper)
    cue_level_pooled: bool = False       # improved: each segment's absolute level from a second cue whose
                                         # windows' power spectra are pooled with their 3x3 neighbours'
    cue_sigma_rel: float = 0.005         # relative noise of one raw cue window (outlier floor, joint prior)
    estimator: str = "cepstrum"          # improved: "likelihood" fits every window against the camera's PSF
                                         # stack ([calibration].psf_stack; em3d_core.likelihood_cue), with
                                         # a sigma and a null test; "cepstrum": the paper's estimator
    llr_threshold: float = 6.0           # likelihood: null-test log-likelihood ratio a window must exceed
    likelihood_taper: float = 0.25       # likelihood: Tukey fraction of the window taper (0: none, 1: Hann)

    def validate(self, where: str) -> None:
        _nonneg(self, where, "confidence_threshold", "min_texture_snr", "llr_threshold")
        _positive(self, where, "window_px", "stride_px", "ring_min_factor", "ring_max_factor", "cepstrum_smooth_px",
                  "cue_sigma_rel")
        if self.ring_max_factor <= self.ring_min_factor:
            raise InputError("must exceed ring_min_factor", field=f"{where}.ring_max_factor")
        if self.confidence_threshold >= 1:
            raise InputError("must be below 1", field=f"{where}.confidence_threshold")
        if self.estimator not in ("cepstrum", "likelihood"):
            raise InputError(f"must be 'cepstrum' or 'likelihood', got {self.estimator!r}", field=f"{where}.estimator")
        if not 0 <= self.likelihood_taper <= 1:
            raise InputError("must be in [0, 1]", field=f"{where}.likelihood_taper")
        if not 0 <= self.cue_rescue_floor < self.confidence_threshold:
            raise InputError("must be in [0, confidence_threshold)", field=f"{where}.cue_rescue_floor")


@dataclass(frozen=True)
class SegmentationSettings:
    """Stage 3 (``em3d_core.reconstruct.segmentation``): the DoLP continuity test (Eq. S20) and segments."""

    dcd_downsample: int = 10             # DoLP downsampling before the Laplacian (Eq. S20)
    gdolp_threshold: float = 0.15
    dcd_threshold_px: int = 50
    depth_jump_rel: float = 0.06         # relative depth step between neighbouring windows = an edge
    min_segment_px: int = 400            # segments smaller than this (working-grid pixels) are dropped

    def validate(self, where: str) -> None:
        _positive(self, where, "dcd_downsample", "gdolp_threshold", "dcd_threshold_px", "depth_jump_rel",
                  "min_segment_px")


@dataclass(frozen=True)
class CompletionSettings:
    """Stage 4 (``em3d_core.reconstruct.completion``)."""

    completion_sigma_px: float = 1.0     # Gaussian smoothing after void filling (depth-cue cells)

    def validate(self, where: str) -> None:
        _nonneg(self, where, "completion_sigma_px")


@dataclass(frozen=True)
class AzimuthSettings:
    """Stage 5 (``em3d_core.reconstruct.azimuth``): the improved method's joint polarization/cue solve."""

    joint_azimuth: bool = True           # improved: azimuth sign from the joint polarization/cue solve
    sign_smoothness: float = 1.0         # smoothness of the azimuth sign field (x a pixel's data)
    convexity_weight: float = 0.0        # convexity prior (azimuth toward rising DoLP), 0 = off (it flips
                                         # part of a box face next to a DoLP step)
    contour_weight: float = 1.0          # occluding-contour condition (normal out of the object)
    min_joint_windows: int = 6           # cue windows on a segment needed for the joint solve
    joint_max_unknowns: int = 12000      # joint solve grid: at most ~this many pixels per segment
    joint_family_unknowns: int = 3000    # the family test's (coarser) grid

    def validate(self, where: str) -> None:
        _nonneg(self, where, "convexity_weight", "contour_weight")
        _positive(self, where, "sign_smoothness", "min_joint_windows", "joint_max_unknowns", "joint_family_unknowns")


@dataclass(frozen=True)
class SurfaceIndexSettings:
    """Stage 6 (``em3d_core.reconstruct.surface_index``): n_s per segment."""

    initial_ns: float = 1.5              # surface index assumed before the fit (Supplementary S4)
    ns_min: float = 1.2
    ns_max: float = 2.5
    ns_max_sigma: float = 0.015          # improved: n_s counts as determined only if its 1-sigma uncertainty
                                         # is at most this (0.015 names a material within 0.03 at 2 sigma); a
                                         # segment too small for the relief fit is then undetermined too. 0 = off
    ns_min_chi2: float = 0.0             # improved: n_s determined only if the relief fit's chi-square rises by
                                         # this 0.05 away, (0.05 / sigma)^2 (4 = 2 sigma; 0 = off)
    zenith_debiased_dolp: bool = False   # improved: zeniths from the DoLP with its noise bias removed per
                                         # segment (surface_index.debias_dolp); off: near-frontal pixels lose
                                         # their azimuth on the quick 512 px sphere

    def validate(self, where: str) -> None:
        _nonneg(self, where, "ns_max_sigma", "ns_min_chi2")
        if not 1.0 < self.ns_min < self.initial_ns < self.ns_max:
            raise InputError("need 1 < ns_min < initial_ns < ns_max", field=f"{where}.initial_ns")


@dataclass(frozen=True)
class IntegrationSettings:
    """Stage 7 (``em3d_core.reconstruct.integration``)."""

    integration_downsample: int = 2      # solve grid = working grid / this
    prior_weight: float = 1e-4           # weight of the completed depth prior against the normals (it sets
                                         # the absolute level; the normals the shape)

    def validate(self, where: str) -> None:
        _positive(self, where, "integration_downsample", "prior_weight")


@dataclass(frozen=True)
class MaterialSettings:
    """Stage 8 (``em3d_core.reconstruct.material``)."""

    material_tolerance: float = 0.03     # |n_s - ior| within which a material is named (else unknown)

    def validate(self, where: str) -> None:
        _positive(self, where, "material_tolerance")


@dataclass(frozen=True)
class PaperScriptSettings:
    """The paper method's steps where the paper is silent, as the authors' released script does them
    (github THUMetaOptics/EM3D, ``EM3D_experiment.m``; :mod:`em3d_core.script_cepstrum`,
    docs/design.md "The paper method"). Method "paper-text" ignores this table."""

    raw_median_px: int = 5               # median filter of the raw frame before the cue's windows (0 = off)
    cepstrum_window_px: int = 400        # sub-image size (frame px); shrunk to the frame's shorter side
    cepstrum_stride_px: int = 100        # step between sub-images (frame px)
    ring_min: float = 0.7                # cepstrum ring, x the calibration's lobe separation
    ring_max: float = 1.3
    cepstrum_sigma_px: float = 2.0       # Gaussian smoothing of the masked |cepstrum|
    spot_radius_px: int = 2              # half size of the square cleared around / averaged over a spot
    noise_factor: float = 1.5            # floor subtracted before the centroids, x the mean of the rest
    third_peak_ratio: float = 0.44       # void where the third spot > this x (1 + second spot)
    trim_deg: tuple[float, ...] = (12.0, 8.0)       # outlier removal around the mean angle, in turn
    fill_cells: tuple[int, int] = (45, 6)           # moving-mean fill widths: along columns, then rows
    smooth_sigma_cells: tuple[float, float] = (4.7, 1.3)   # Gaussian of the filled angle map (rows, cols)
    dolp_dark_offset: float = 0.01       # subtracted from the DoLP ("dark noise")
    ns_start: float = 1.0                # the index search's first value
    ns_steps: tuple[float, ...] = (0.1, 0.01, 0.001)       # its step sizes, coarse to fine
    ns_step_counts: tuple[int, ...] = (10, 20, 20)         # at most this many steps of each

    def validate(self, where: str) -> None:
        _nonneg(self, where, "raw_median_px", "cepstrum_sigma_px", "dolp_dark_offset", "noise_factor")
        _positive(self, where, "cepstrum_window_px", "cepstrum_stride_px", "ring_min", "ring_max", "spot_radius_px",
                  "third_peak_ratio", "ns_start")
        if self.cepstrum_window_px % 2 or self.cepstrum_window_px < 16:
            raise InputError(f"must be even and at least 16, got {self.cepstrum_window_px}",
                             field=f"{where}.cepstrum_window_px")
        if not self.ring_min < self.ring_max:
            raise InputError(f"must be below ring_max ({self.ring_max}), got {self.ring_min}", field=f"{where}.ring_min")
        if len(self.ns_steps) != len(self.ns_step_counts) or not self.ns_steps:
            raise InputError(f"must have as many entries as ns_steps ({len(self.ns_steps)}), got "
                             f"{len(self.ns_step_counts)}", field=f"{where}.ns_step_counts")
        for name in ("trim_deg", "fill_cells", "smooth_sigma_cells", "ns_steps", "ns_step_counts"):
            if any(not v > 0 for v in getattr(self, name)):
                raise InputError(f"must be positive, got {list(getattr(self, name))}", field=f"{where}.{name}")


#: the stage tables of ``[reconstruction]``, in pipeline order
RECONSTRUCTION_STAGES: dict[str, type] = {
    "polarimetry": PolarimetrySettings, "cue": CueSettings, "segmentation": SegmentationSettings,
    "completion": CompletionSettings, "azimuth": AzimuthSettings, "surface_index": SurfaceIndexSettings,
    "integration": IntegrationSettings, "material": MaterialSettings, "paper": PaperScriptSettings}
#: which stage table holds each setting (for camera files written before the grouping)
_STAGE_OF = {f.name: stage for stage, cls in RECONSTRUCTION_STAGES.items() for f in dataclasses.fields(cls)}


#: the reconstruction methods: the paper's as its authors' released script runs it, the paper's as its
#: text alone describes it, and this package's improved one
METHODS = ("paper", "paper-text", "improved")


@dataclass(frozen=True)
class Reconstruction:
    """Settings of the multi-stage fusion (``em3d_core.reconstruct``), one table per stage
    (``[reconstruction.cue]`` and so on); defaults follow the paper where it gives them."""

    method: str = "improved"             # "paper" (the authors' script), "paper-text" or "improved"
    polarimetry: PolarimetrySettings = field(default_factory=PolarimetrySettings)
    cue: CueSettings = field(default_factory=CueSettings)
    segmentation: SegmentationSettings = field(default_factory=SegmentationSettings)
    completion: CompletionSettings = field(default_factory=CompletionSettings)
    azimuth: AzimuthSettings = field(default_factory=AzimuthSettings)
    surface_index: SurfaceIndexSettings = field(default_factory=SurfaceIndexSettings)
    integration: IntegrationSettings = field(default_factory=IntegrationSettings)
    material: MaterialSettings = field(default_factory=MaterialSettings)
    paper: PaperScriptSettings = field(default_factory=PaperScriptSettings)

    def validate(self, where: str) -> None:
        if self.method not in METHODS:
            raise InputError(f"must be one of {', '.join(map(repr, METHODS))}, got {self.method!r}",
                             field=f"{where}.method")
        for stage in RECONSTRUCTION_STAGES:
            getattr(self, stage).validate(f"{where}.{stage}")

    def updated(self, **settings: Any) -> "Reconstruction":
        """A copy with settings replaced by name, whatever stage table holds them
        (``cfg.updated(cue_level_pooled=True, prior_weight=1e-3)``; ``method`` too)."""
        unknown = sorted(set(settings) - set(_STAGE_OF) - {"method"})
        if unknown:
            raise TypeError(f"unknown reconstruction setting(s): {', '.join(unknown)}")
        groups: dict[str, dict[str, Any]] = {}
        for name, value in settings.items():
            if name != "method":
                groups.setdefault(_STAGE_OF[name], {})[name] = value
        changes: dict[str, Any] = {stage: dataclasses.replace(getattr(self, stage), **kw) for stage, kw in groups.items()}
        if "method" in settings:
            changes["method"] = settings["method"]
        return dataclasses.replace(self, **changes)


def group_flat_reconstruction(data: dict[str, Any], *, where: str = "reconstruction") -> dict[str, Any]:
    """A ``[reconstruction]`` table with its settings moved into the stage tables.

    Camera files written before the grouping hold every setting flat under ``[reconstruction]``; they
    are read still, with a deprecation note (``FutureWarning``, once per file read); a flat key replaces
    the same setting of its stage table (a scene's flat ``[camera.reconstruction]`` override of a
    preset). Keys that are neither a setting nor a stage table are left for the strict reader to name.
    """
    flat = {k: v for k, v in data.items() if k in _STAGE_OF}
    if not flat:
        return data
    import warnings

    warnings.warn(f"{where}: flat settings are deprecated; write them in the stage tables "
                  f"[reconstruction.cue], [reconstruction.segmentation], ... (em3d camera prints the layout)", FutureWarning, stacklevel=3)
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items() if k not in flat}
    for name, value in flat.items():
        stage = out.setdefault(_STAGE_OF[name], {})
        if isinstance(stage, dict):
            stage[name] = value
    return out


@dataclass(frozen=True)
class Camera:
    """Everything the core needs: the contents of ``camera.toml``."""

    sensor: Sensor = field(default_factory=Sensor)
    illumination: Illumination = field(default_factory=Illumination)
    optics: Optics = field(default_factory=Optics)
    reconstruction: Reconstruction = field(default_factory=Reconstruction)
    calibration: Calibration | None = None
    preset: str = ""

    def validate(self, where: str = "") -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v):
                v.validate(f"{where}{f.name}")

    # -------------------------------------------------------------------------- geometry (pixels)
    @property
    def frame_shape(self) -> tuple[int, int]:
        """(rows, cols) of a frame: the window's height and width."""
        return int(self.sensor.roi[3]), int(self.sensor.roi[2])

    @property
    def focal_px(self) -> float:
        """Pinhole focal length in pixels: image distance / pixel pitch."""
        return self.optics.image_distance_m / self.sensor.pixel_pitch_m

    @property
    def principal_point_px(self) -> tuple[float, float]:
        """(cu, cv) of the optical axis in *window* pixel coordinates (the full sensor's centre)."""
        x, y = self.sensor.roi[:2]
        return (self.sensor.width_px - 1) / 2 - x, (self.sensor.height_px - 1) / 2 - y

    def intrinsics(self) -> np.ndarray:
        """3x3 intrinsic matrix K of the window (pixels), OpenCV convention."""
        cu, cv = self.principal_point_px
        f = self.focal_px
        return np.array([[f, 0.0, cu], [0.0, f, cv], [0.0, 0.0, 1.0]])

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalized image coordinates (x/z, y/z) of every pixel centre of the window, each (H, W)."""
        h, w = self.frame_shape
        cu, cv = self.principal_point_px
        f = self.focal_px
        u = (np.arange(w) - cu) / f
        v = (np.arange(h) - cv) / f
        return np.broadcast_to(u[None, :], (h, w)), np.broadcast_to(v[:, None], (h, w))

    def with_roi(self, roi: tuple[int, int, int, int]) -> "Camera":
        """The same camera reading the window ``roi`` = (x, y, width, height)."""
        cam = dataclasses.replace(self, sensor=dataclasses.replace(self.sensor, roi=tuple(int(r) for r in roi)))
        cam.sensor.validate("sensor")
        return cam


# ------------------------------------------------------------------------------------ calibration
def angle_from_depth(z_m: np.ndarray | float, cal: Calibration) -> np.ndarray:
    """Unwrapped DH rotation angle (rad) at depth ``z_m`` (m): ``a - b / z``."""
    return cal.a_rad - cal.b_rad_m / np.asarray(z_m, dtype=float)


def depth_from_angle(angle_rad: np.ndarray | float, cal: Calibration, *, wrapped: bool = True) -> np.ndarray:
    """Depth (m) from a DH rotation angle through ``angle = a - b / z``.

    Parameters
    ----------
    angle_rad : array_like
        Measured lobe-axis angle (rad). With ``wrapped`` it is known modulo pi only (what an image
        measurement gives) and is moved by a multiple of pi onto the branch nearest the calibrated
        range's centre; the calibrated span must then stay below pi.
    cal : Calibration

    Returns
    -------
    z : ndarray, metres. NaN where the angle falls outside the calibrated span by more than 5 %.
    """
    ang = np.asarray(angle_rad, dtype=float)
    lo, hi = sorted((float(cal.angles_rad[0]), float(cal.angles_rad[-1])))
    if wrapped:
        mid = 0.5 * (lo + hi)
        ang = ang + np.pi * np.round((mid - ang) / np.pi)
    margin = 0.05 * (hi - lo)
    denom = cal.a_rad - ang
    with np.errstate(divide="ignore", invalid="ignore"):
        z = cal.b_rad_m / denom
    bad = (ang < lo - margin) | (ang > hi + margin) | ~(z > 0)
    return np.where(bad, np.nan, z)


# ------------------------------------------------------------------------------------- TOML I/O
def camera_from_dict(data: dict[str, Any], *, path: str | Path | None = None) -> Camera:
    """Build and validate a :class:`Camera` from parsed TOML; errors name ``path`` and the field."""
    if isinstance(data, dict) and isinstance(data.get("reconstruction"), dict):
        data = {**data, "reconstruction": group_flat_reconstruction(
            data["reconstruction"], where=f"{path}: [reconstruction]" if path is not None else "[reconstruction]")}
    try:
        cam = dataclass_from_dict(Camera, data, "")
        cam.validate()
    except InputError as exc:
        if exc.path is None and path is not None:
            raise InputError(exc.detail, path=path, field=exc.field) from None
        raise
    cal = cam.calibration
    if path is not None and cal is not None and cal.psf_stack and not Path(cal.psf_stack).is_absolute():
        # a relative PSF stack lives beside the camera file
        cam = dataclasses.replace(cam, calibration=dataclasses.replace(
            cal, psf_stack=str((Path(path).parent / cal.psf_stack).resolve())))
    return cam


def load_camera(path: str | Path) -> Camera:
    """Read and validate ``camera.toml``."""
    from em3d_core.io import read_toml

    return camera_from_dict(read_toml(path), path=path)


def camera_to_dict(cam: Camera) -> dict[str, Any]:
    """Plain nested dict (TOML-ready: tuples as lists, no None) of a camera."""
    def conv(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            return {f.name: conv(getattr(x, f.name)) for f in dataclasses.fields(x)
                    if getattr(x, f.name) is not None}
        if isinstance(x, (tuple, list, np.ndarray)):
            return [conv(v) for v in x]
        if isinstance(x, np.generic):
            return x.item()
        return x
    return conv(cam)


def camera_to_toml(cam: Camera, *, header: str = "") -> str:
    """TOML text of a camera, with an optional comment header."""
    text = _dumps_toml(camera_to_dict(cam))
    if header:
        text = "".join(f"# {line}\n" for line in header.splitlines()) + "\n" + text
    return text


def _toml_value(v: Any) -> str:
    """One TOML value; arrays on one line (calibration tables stay readable)."""
    import tomli_w

    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return tomli_w.dumps({"x": v}).split("=", 1)[1].strip()


def _dumps_toml(d: dict[str, Any], prefix: str = "") -> str:
    """TOML text of a nested dict of scalars, lists and tables (tables after the plain keys)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v in d.items():
        if isinstance(v, dict):
            name = f"{prefix}{k}"
            text += f"\n[{name}]\n" + _dumps_toml(v, prefix=f"{name}.")
    return text


def save_camera(cam: Camera, path: str | Path, *, header: str = "") -> None:
    """Write ``cam`` to ``path`` as TOML, atomically."""
    from em3d_core.io import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(camera_to_toml(cam, header=header))


# ------------------------------------------------------------------------------------------ presets
PRESETS: dict[str, str] = {
    "em3d-prototype": "the paper's prototype: IMX250MZR behind a DH diffractive-refractive hybrid lens, 800 nm LED",
}


PRESET_DIR = Path(__file__).parent / "presets"


def preset_camera(name: str) -> Camera:
    """A named camera preset (see :data:`PRESETS`).

    Where ``em3d_core/presets/NAME.toml`` exists (written by ``em3d psf --preset NAME``, calibration
    included) it is the preset; otherwise the dataclass defaults, without a calibration.
    """
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; choose one of: {', '.join(PRESETS)}", field="--preset")
    shipped = PRESET_DIR / f"{name}.toml"
    if shipped.is_file():
        return load_camera(shipped)
    cam = Camera(preset=name)
    cam.validate()
    return cam


# ------------------------------------------------------------------------------------------ helpers
def _positive(obj: Any, where: str, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"must be a positive number, got {v!r}", field=f"{where}.{n}")


def _nonneg(obj: Any, where: str, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise InputError(f"must be a non-negative number, got {v!r}", field=f"{where}.{n}")


#: sections a camera file must spell out in full (the hardware); reconstruction settings may default
_COMPLETE_IN_FILE = (Sensor, Illumination, Optics)


def dataclass_from_dict(cls: type, data: Any, where: str) -> Any:
    """Instantiate dataclass ``cls`` from parsed TOML ``data``, strictly.

    Unknown keys, missing required fields and wrong types raise :class:`InputError` naming the key
    (``where`` is the table's dotted name). Used for camera files and for other TOML configurations.
    """
    label = where or "camera file"
    if not isinstance(data, dict):
        raise InputError(f"must be a table, got {type(data).__name__}", field=where or None)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(f"unknown key(s) {', '.join(unknown)} in {label}",
                         field=f"{where + '.' if where else ''}{unknown[0]}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name not in data:
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            if required or cls in _COMPLETE_IN_FILE:
                raise InputError("missing required field", field=key)
            if cls is Camera and hints[name] in _COMPLETE_IN_FILE:
                raise InputError(f"missing table [{name}]: a camera file spells out the hardware ([sensor], "
                                 "[illumination], [optics]); `em3d camera` prints a complete one", field=key)
            continue
        kwargs[name] = _coerce(hints[name], data[name], key)
    return cls(**kwargs)


def _coerce(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(args[0], value, key)
    if dataclasses.is_dataclass(tp):
        return dataclass_from_dict(tp, value, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise InputError(f"must be an array, got {value!r}", field=key)
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, key) for v in value)
        if len(value) != len(args):
            raise InputError(f"must have {len(args)} elements, got {len(value)}", field=key)
        return tuple(_coerce(a, v, key) for a, v in zip(args, value))
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"must be true or false, got {value!r}", field=key)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"must be an integer, got {value!r}", field=key)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"must be a number, got {value!r}", field=key)
        if not math.isfinite(value):
            raise InputError(f"must be finite, got {value!r}", field=key)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"must be a string, got {value!r}", field=key)
        return value
    return value
