"""Stage 5, disambiguation: the azimuth of every pixel of the segments with a completed depth, chosen
between the AoLP's two candidates (and, improved, between the diffuse and the specular family).

"paper", "paper-text": per pixel against the gradient of the completed depth (Eq. S21; for "paper" the
completed depth is that of the script's completed angle map, whose gradient the script uses).

"improved": first against the smoothed in-plane reference of the depth, relaxed into a spatially
consistent field weighted by the DoLP's reliability (:func:`depth_reference`, :func:`relax_segment`,
on a grid 4x coarser; :mod:`em3d_core.disambiguation`); then, on every segment with at least
``min_joint_windows`` cue windows, replaced by the joint solve of :mod:`em3d_core.polarization_depth`
(:func:`joint_segment`): log depth and a relaxed azimuth sign solved together from the polarization
(the sign-free linear constraint of Smith et al., ECCV 2016 / TPAMI 2019, with the DoLP's zenith) and
the raw cue windows as prior, with the occluding-contour condition; the family (diffuse / specular) is
the one whose hard-signed normals integrate, specular only when decisively better; each pixel then
keeps the candidate nearer the reliability-smoothed signed field. The per-pixel Eq. S21 against the
gradient of the completed depth cannot work where the cue's noise is of the order of the object's
relief (a 15 mm sphere: ~5 mm per window); used over the whole segment the polarization fixes the
shape up to one sign.

Each segment's choice is an :class:`AzimuthPatch` (its bounding box, pixels and values); the segments
are solved on parallel threads and the patches assembled into one azimuth map afterwards.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from em3d_core.camera import Camera, Reconstruction
from em3d_core.continuity import block_mean, block_share
from em3d_core.depth_cue import DepthCue
from em3d_core.disambiguation import (choose_family, depth_normals, reference_angles, reference_vector,
                                      resolve_azimuth)
from em3d_core.polarization_depth import (coherent_regions, dolp_noise_floor, dolp_reliability, reference_field,
                                          solve_signed_depth)
from em3d_core.reconstruct.cue import prior_weights, prior_windows
from em3d_core.reconstruct.grid import (bbox, bilinear_grid, cos_sin32, dolp_vector, grid_rays, segment_block_means,
                                        solve_grid, strips)
from em3d_core.runtime import map_parallel
from em3d_core.segmentation import upsample_nearest
from em3d_core.sfp import azimuth_candidates, zenith_from_dolp_diffuse

__all__ = ["CLAIM_MIN_EVIDENCE", "FACE_MIN_SHARE", "RELIEF_DECISIVE", "Azimuth", "AzimuthPatch", "DepthReference", "JointAzimuth",
           "depth_reference", "improved_azimuth", "joint_segment", "paper_azimuth", "relax_segment"]

#: joint solve's reference field: the smallest face (share of the segment's solve cells) smoothed on
#: its own (:func:`em3d_core.polarization_depth.coherent_regions`)
FACE_MIN_SHARE = 0.05
#: a competing hypothesis (the specular family here, another azimuth sense in the relief test of
#: stage 6) replaces the default only if its cost is below this fraction of the default's
RELIEF_DECISIVE = 0.7
#: a segment's azimuth counts as resolved (the method's claim, which the benchmark scores) only where the
#: cue's depths prefer the joint solve's signs over the mirrored ones by this chi-square: 3 sigma
CLAIM_MIN_EVIDENCE = 9.0


@dataclass
class AzimuthPatch:
    """One segment's azimuth choice: ``values`` (rad) on the ``mask`` pixels of the working-grid ``box``."""

    box: tuple[slice, slice]
    mask: np.ndarray
    values: np.ndarray


@dataclass
class Azimuth:
    """Stage 5's result on the working grid.

    phi : (h, w) azimuth (rad, [-pi, pi), from +u toward +v), NaN outside the segments it solved.
    families : {label: (family, score)} of the segments with a completed depth.
    theta_depth, phi_depth : (h, w) zenith and azimuth of the completed depth's normals (the paper's
        reference; NaN where it has none).
    joint : {label: prior misfit} of the segments the joint solve took (improved).
    sign_evidence : {label: the joint solve's preference of its azimuth signs over the mirrored ones}
        (:attr:`~em3d_core.polarization_depth.SignedDepth.sign_evidence`; a chi-square difference).
    """

    phi: np.ndarray
    families: dict[int, tuple[str, float]]
    theta_depth: np.ndarray
    phi_depth: np.ndarray
    joint: dict[int, float]
    sign_evidence: dict[int, float] = field(default_factory=dict)

    def resolved(self, min_evidence: float = CLAIM_MIN_EVIDENCE) -> frozenset[int]:
        """The segments whose azimuth the joint solve fixed with at least ``min_evidence``."""
        return frozenset(k for k, e in self.sign_evidence.items() if k in self.joint and e >= min_evidence)


def assemble(shape: tuple[int, int], patches) -> np.ndarray:
    """The azimuth map (NaN elsewhere) of disjoint segment patches (None entries skipped)."""
    phi = np.full(shape, np.nan)
    for p in patches:
        if p is not None:
            np.copyto(phi[p.box], p.values, where=p.mask)
    return phi


# ------------------------------------------------------------------------------------------ paper
def paper_azimuth(aolp: np.ndarray, completed: np.ndarray, labels: np.ndarray, x: np.ndarray, y: np.ndarray,
                  rays: np.ndarray) -> Azimuth:
    """Eq. S21 per pixel: the candidate of the AoLP nearer the completed depth's own azimuth (diffuse).

    ``x``, ``y``, ``rays``: normalized coordinates and unit rays of the working grid."""
    theta_depth, phi_depth = reference_angles(depth_normals(completed, x, y), rays)
    chosen = resolve_azimuth(aolp, phi_depth, family="diffuse")
    phi = np.full(labels.shape, np.nan)
    families = {}
    for k in range(1, int(labels.max()) + 1):
        seg = labels == k
        if not np.any(np.isfinite(completed[seg])):
            continue
        phi[seg] = chosen[seg]
        families[k] = ("diffuse", float("nan"))
    return Azimuth(phi, families, theta_depth, phi_depth, {})


# --------------------------------------------------------------------------------------- improved
def improved_azimuth(aolp: np.ndarray, dolp: np.ndarray, labels: np.ndarray, completed: np.ndarray, cue: DepthCue,
                     camera: Camera, b: int, cfg: Reconstruction,
                     pol_vec: tuple[np.ndarray, np.ndarray] | None = None) -> Azimuth:
    """The improved method's azimuth (see the module docstring): joint solves where the cue allows
    them, the relaxed depth-referenced choice elsewhere. ``pol_vec``: :func:`~em3d_core.reconstruct.grid.
    dolp_vector` of (dolp, aolp) if already computed."""
    members = [k for k in range(1, int(labels.max()) + 1) if np.any((labels == k) & np.isfinite(completed))]
    vec = dolp_vector(dolp, aolp) if pol_vec is None else pol_vec
    coarse = CoarsePolarization(dolp, vec, labels.shape, b, camera)
    # the joint solves (the largest segment, label 1, first: its solve is the longest) beside the
    # depth-referenced families, which only the segments without a joint solve need
    joint_jobs = [(lambda k=k: joint_segment(k, labels, aolp, dolp, coarse, cue, camera, b, cfg))
                  for k in members] if cfg.azimuth.joint_azimuth else []
    done = map_parallel(lambda job: job(),
                        joint_jobs[:1] + [lambda: depth_reference(aolp, dolp, labels, completed, camera, b, cfg,
                                                                  cue.stride_px, vec, members)] + joint_jobs[1:])
    ref: DepthReference = done[1] if joint_jobs else done[0]
    solved = dict(zip(members, (done[:1] + done[2:]) if joint_jobs else []))
    families = dict(ref.families)
    joint, evidence = {}, {}
    for k, r in solved.items():
        if r is not None:
            families[k] = (r.family, r.score)
            joint[k] = r.misfit
            evidence[k] = r.sign_evidence
    rest = [k for k in members if k not in joint]
    relaxed = map_parallel(lambda k: relax_segment(k, ref, labels, aolp, dolp, families[k][0]), rest)
    phi = assemble(labels.shape, [solved[k].patch for k in joint] + relaxed)
    h, w = labels.shape
    return Azimuth(phi, families, upsample_nearest(ref.theta_c, ref.c, (h, w)),
                   upsample_nearest(ref.phi_c, ref.c, (h, w)), joint, evidence)


@dataclass
class DepthReference:
    """The completed depth's smooth azimuth reference on a grid ``c`` times coarser than the working grid.

    theta_c, phi_c : (hc, wc) zenith and azimuth of the coarse completed depth's normals;
    aolp_c : the DoLP-weighted coarse AoLP; families : {label: (family, score)} from it;
    seg_c : {label: coarse cells of the segment}; sigma_ref, sigma_relax : smoothing (coarse cells)
    of the reference vector field and of the relaxation.
    """

    c: int
    theta_c: np.ndarray
    phi_c: np.ndarray
    families: dict[int, tuple[str, float]]
    seg_c: dict[int, np.ndarray]
    sigma_ref: float
    sigma_relax: float


def depth_reference(aolp: np.ndarray, dolp: np.ndarray, labels: np.ndarray, completed: np.ndarray, camera: Camera,
                    b: int, cfg: Reconstruction, stride_px: int, pol_vec: tuple[np.ndarray, np.ndarray],
                    members: list[int]) -> DepthReference:
    """The coarse depth reference and each member segment's family (:func:`em3d_core.disambiguation.
    choose_family`, weighted by the reference zenith's sin^2 where the DoLP is informative).

    The smooth fields (depth normals, reference vector, relaxation averages) live on a grid ``c = 4``
    times coarser than the working grid; only the final choice between each pixel's two candidates
    (:func:`relax_segment`) is made at full resolution. ``members``: the segments with a completed depth.
    """
    c = 4
    h, w = labels.shape
    hc, wc = h // c, w // c
    comp_c = block_mean(completed, c)
    xc, yc, rays_c = grid_rays(camera, (hc, wc), b * c)
    td_c, pd_c = reference_angles(depth_normals(comp_c, xc, yc), rays_c)
    dolp_c = block_mean(dolp, c)
    dcos, dsin = pol_vec
    aolp_c = np.mod(0.5 * np.arctan2(block_mean(dsin, c), block_mean(dcos, c)), np.pi)
    families: dict[int, tuple[str, float]] = {}
    seg_cs: dict[int, np.ndarray] = {}
    for k in range(1, int(labels.max()) + 1):
        if k not in members:
            continue
        seg_c = block_share(labels == k, c) > 0.5
        wfam = np.where(seg_c & (dolp_c > cfg.polarimetry.min_dolp), np.sin(np.nan_to_num(td_c)) ** 2, 0.0)
        families[k] = choose_family(aolp_c, pd_c, wfam)
        seg_cs[k] = seg_c
    return DepthReference(c, td_c, pd_c, families, seg_cs, sigma_ref=max(1.5, stride_px / (b * c)),
                          sigma_relax=max(1.0, stride_px / (4 * b * c)))


def relax_segment(k: int, ref: DepthReference, labels: np.ndarray, aolp: np.ndarray, dolp: np.ndarray,
                  family: str, *, noise: float = 0.005) -> AzimuthPatch:
    """Segment k's relaxed azimuth choice of ``family``: each pixel's candidate signed by the smoothed
    depth reference, then three rounds of a DoLP-reliability-weighted majority (``noise``: the DoLP
    at which a pixel's weight is one half)."""
    c = ref.c
    h, w = labels.shape
    seg, seg_c = labels == k, ref.seg_c[k]
    gx, gy = reference_vector(ref.theta_c, ref.phi_c, seg_c & np.isfinite(ref.theta_c), sigma_px=ref.sigma_ref)
    rows, cols = np.nonzero(seg)
    r0, r1 = rows.min() // c * c, min(h, (rows.max() // c + 1) * c)
    c0, c1 = cols.min() // c * c, min(w, (cols.max() // c + 1) * c)
    box = (slice(r0, r1), slice(c0, c1))
    cbox = (slice(r0 // c, -(-r1 // c)), slice(c0 // c, -(-c1 // c)))
    bh, bw = r1 - r0, c1 - c0
    cand = azimuth_candidates(aolp[box], family=family)
    ux, uy = np.cos(cand[0]).astype(np.float32), np.sin(cand[0]).astype(np.float32)
    gxb = upsample_nearest(gx[cbox], c, (bh, bw))
    gyb = upsample_nearest(gy[cbox], c, (bh, bw))
    sign = np.where(ux * gxb + uy * gyb >= 0, np.float32(1), np.float32(-1))
    sb = seg[box]
    dd = dolp[box].astype(np.float32)
    wgt = np.where(sb, dd ** 2 / (dd ** 2 + np.float32(noise ** 2)), np.float32(0))
    wc_ = block_mean(wgt, c)
    nrm = np.maximum(ndimage.gaussian_filter(np.nan_to_num(wc_), ref.sigma_relax), 1e-9)
    for _ in range(3):
        fx = ndimage.gaussian_filter(np.nan_to_num(block_mean(wgt * sign * ux, c)), ref.sigma_relax) / nrm
        fy = ndimage.gaussian_filter(np.nan_to_num(block_mean(wgt * sign * uy, c)), ref.sigma_relax) / nrm
        sign = np.where(ux * upsample_nearest(fx.astype(np.float32), c, (bh, bw))
                        + uy * upsample_nearest(fy.astype(np.float32), c, (bh, bw)) >= 0,
                        np.float32(1), np.float32(-1))
    return AzimuthPatch(box, sb, np.where(sign > 0, cand[0], cand[1]))


class CoarsePolarization:
    """DoLP, DoLP-weighted AoLP and the solve grid's geometry at block size ``d``, computed once per ``d``
    for all segments (thread-safe: the segments' joint solves share it)."""

    def __init__(self, dolp: np.ndarray, pol_vec: tuple[np.ndarray, np.ndarray], shape: tuple[int, int], b: int,
                 camera: Camera) -> None:
        self._dolp, self._vec, self._shape, self._b, self._camera = dolp, pol_vec, shape, b, camera
        self._cache: dict[int, tuple] = {}
        self._lock = threading.Lock()

    def at(self, d: int) -> tuple:
        """(dolp_s, aolp_s, (x, y, rays, focal_px)) of the ``d`` x ``d`` block grid."""
        with self._lock:
            if d not in self._cache:
                dcos, dsin = self._vec
                self._cache[d] = (block_mean(self._dolp, d),
                                  0.5 * np.arctan2(block_mean(dsin, d), block_mean(dcos, d)),
                                  solve_grid(self._shape, self._b, d, self._camera))
            return self._cache[d]


@dataclass
class JointAzimuth:
    """One segment's joint solve: the prior's misfit, the family and its score, the azimuth patch, and
    the evidence for its signs over the mirrored ones."""

    misfit: float
    family: str
    score: float
    patch: AzimuthPatch
    sign_evidence: float = float("nan")


def joint_segment(k: int, labels: np.ndarray, aolp: np.ndarray, dolp: np.ndarray, coarse: CoarsePolarization,
                  cue: DepthCue, camera: Camera, b: int, cfg: Reconstruction) -> JointAzimuth | None:
    """The azimuth of segment k from the joint polarization / cue-depth solve, or None where the
    segment has too few cue windows (``min_joint_windows``) or solve cells for it.

    The log depth and the relaxed azimuth sign are solved together on a coarse grid
    (:func:`em3d_core.polarization_depth.solve_signed_depth`, zenith at the initial index); the signed
    AoLP direction of the solve grid, upsampled bilinearly, then picks each working-grid pixel's azimuth
    between its two candidates (of the segment's family).
    """
    h, w = labels.shape
    seg = (labels == k) & np.isfinite(dolp) & np.isfinite(aolp)
    gi, gj, zc = prior_windows(seg, cue, b, cfg)
    if zc.size < cfg.azimuth.min_joint_windows:
        return None

    def grid(d: int):
        seg_s = segment_block_means(seg, d, lambda bx: ())[0] > 0.99
        # polarization of every pixel (the occluding-contour condition looks across the segment's edge)
        dolp_s, aolp_s, (xs, ys, _, f_s) = coarse.at(d)
        seg_s &= np.isfinite(dolp_s) & np.isfinite(aolp_s)
        off = (b * d - 1) / 2
        noise = dolp_noise_floor(dolp_s, seg_s)
        # optical blur of the polarization: half the DH lobe separation and the Stokes smoothing
        blur = (0.5 * camera.calibration.lobe_separation_px + 2 * b * cfg.polarimetry.stokes_sigma_px) / (b * d) + 1
        return seg_s, dolp_s, aolp_s, noise, dict(
            x=xs, y=ys, focal_px=f_s, n_s=cfg.surface_index.initial_ns,
            prior_rc=((cue.centres_v[gi] - off) / (b * d), (cue.centres_u[gj] - off) / (b * d)),
            prior_log_depth=np.log(zc), prior_weight=prior_weights(cue, gi, gj, zc, cfg),
            sign_smoothness=cfg.azimuth.sign_smoothness, convexity_weight=cfg.azimuth.convexity_weight,
            contour_weight=cfg.azimuth.contour_weight, blur_px=blur, dolp_noise=noise)

    # the family, on a coarser grid: the one whose signed normals integrate (a wrong family's
    # field has no potential); a plane's or a cylinder's field integrates in both families,
    # there the prior's misfit, in units of the cue's variance, tells them apart
    d = max(int(cfg.integration.integration_downsample), int(np.ceil(np.sqrt(seg.sum() / cfg.azimuth.joint_max_unknowns))))
    d_f = max(d, int(np.ceil(np.sqrt(seg.sum() / cfg.azimuth.joint_family_unknowns))))
    seg_s, dolp_s, aolp_s, noise, opts = grid(d_f)
    if seg_s.sum() < 16:
        return None
    cost = {}
    # (the two families are independent solves: in parallel too)
    fams = ("diffuse", "specular")
    for fam, r in zip(fams, map_parallel(
            lambda f: solve_signed_depth(seg_s, dolp_s, aolp_s + (np.pi / 2 if f == "specular" else 0.0), **opts),
            list(fams))):
        cost[fam] = r.integrability + r.misfit / cfg.cue.cue_sigma_rel ** 2
    # diffuse (the paper's single model) unless specular fits decisively better
    fam = "specular" if cost["specular"] < RELIEF_DECISIVE * cost["diffuse"] else "diffuse"
    other = cost["specular" if fam == "diffuse" else "diffuse"]
    score = 1.0 - cost[fam] / other if other > 0 else 0.0
    score = float(score if fam == "diffuse" else -score)
    if d != d_f:
        seg_s, dolp_s, aolp_s, noise, opts = grid(d)
    phi0_s = aolp_s + (np.pi / 2 if fam == "specular" else 0.0)
    res = solve_signed_depth(seg_s, dolp_s, phi0_s, **opts, integrability=False, sign_test=True)
    # reference: the signed polarization slopes, smoothed where the polarization is reliable (a
    # patch of noise -- around a frontal apex -- follows its reliable surroundings)
    good = seg_s & np.isfinite(res.sign)
    hard = np.where(np.nan_to_num(res.sign) >= 0, 1.0, -1.0)
    tan_t = np.tan(np.minimum(zenith_from_dolp_diffuse(np.clip(np.nan_to_num(dolp_s), 0, 1), cfg.surface_index.initial_ns),
                              np.radians(80.0)))
    gx_s = np.where(good, hard * tan_t * np.cos(phi0_s), 0.0)
    gy_s = np.where(good, hard * tan_t * np.sin(phi0_s), 0.0)
    # (a face that turns against a differently steep neighbour -- a box's ridge between a weakly
    # and a strongly polarized face -- is smoothed on its own: the strong face's slopes outweighed
    # the weak one's over the largest scale and flipped a band of it, ~290 px on a full frame)
    faces = coherent_regions(gx_s, gy_s, good, min_cells=max(16, int(FACE_MIN_SHARE * good.sum())))
    rx, ry = reference_field(gx_s, gy_s, np.where(good, dolp_reliability(dolp_s, noise=noise), 0.0),
                             regions=faces)
    rx, ry = rx * seg_s, ry * seg_s
    # fill beyond the solved cells (nearest), then bilinear to the working grid
    _, (iy, ix) = ndimage.distance_transform_edt(~seg_s, return_indices=True)
    box = bbox(seg)
    # (float32: only the sign of the dot product below is used), strip by strip
    rx, ry = rx[iy, ix], ry[iy, ix]
    ru_b = (np.arange(w)[box[1]] - (d - 1) / 2) / d
    values = np.empty((box[0].stop - box[0].start, box[1].stop - box[1].start))
    for r0, r1 in strips(box[0].start, box[0].stop):
        sb = (slice(r0, r1), box[1])
        rv_b = (np.arange(r0, r1) - (d - 1) / 2) / d
        gx = bilinear_grid(rx, rv_b, ru_b, dtype=np.float32)
        gy = bilinear_grid(ry, rv_b, ru_b, dtype=np.float32)
        # azimuth_candidates(aolp [+ pi/2], family="diffuse") without its (2, N) stack (the same
        # values: mod(a, 2 pi) for a in [0, 4 pi) is a or a - 2 pi, both exact)
        a_pi = (aolp[sb] + (np.pi / 2 if fam == "specular" else 0.0)) + np.pi
        cand0 = _wrap_shifted(a_pi)
        a_pi += np.pi
        cand1 = _wrap_shifted(a_pi)
        c0, s0 = cos_sin32(cand0)
        c0 *= gx
        s0 *= gy
        c0 += s0
        np.copyto(cand0, cand1, where=c0 < 0)
        values[r0 - box[0].start:r1 - box[0].start] = cand0
    return JointAzimuth(res.misfit, fam, score, AzimuthPatch(box, seg[box], values), res.sign_evidence)
def _wrap_shifted(a: np.ndarray) -> np.ndarray:
    """``np.mod(a, 2 pi) - pi`` for ``a`` in [0, 4 pi) (the same bits: the mod is ``a`` or the exact
    ``a - 2 pi``), without numpy's slow float mod."""
    two_pi = 2 * np.pi
    out = a.copy()
    np.subtract(a, two_pi, out=out, where=a >= two_pi)
    out -= np.pi
    return out


