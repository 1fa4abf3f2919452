"""Depth and azimuth sign of one segment from its polarization, solved jointly with the coarse depth.

Why. The paper resolves the pi ambiguity of the azimuth per pixel against the slopes of the completed
diffraction depth (Eq. S21). On a small object the cue's windows are few and their noise is of the
order of the object's relief, so those local slopes are noise and the per-pixel choice a patchwork.
The polarization itself constrains the shape much more strongly, up to one sign per pixel: the
normal lies in the plane spanned by the ray and the AoLP direction (diffuse reflection: plane of
incidence), and its zenith follows from the DoLP (Eq. 2). Used jointly over the whole segment, with
the raw cue depths as a data prior, the global convex/concave choice is made at the scale of the
object, where its relief *is* resolvable from many windows together (Smith, Ramamoorthi & Tozza,
"Linear depth estimation from an uncalibrated, monocular polarisation image", ECCV 2016; Smith,
Ramamoorthi & Tozza, "Height-from-polarisation with unknown lighting or albedo", IEEE TPAMI 41, 2019:
the azimuth constraint is linear in depth and free of the pi ambiguity).

Model (perspective, log depth ``w = log Z`` on a grid of focal ``f`` pixels). With ``a`` the unit
polarization direction about the ray (``cos phi0 e1 + sin phi0 e2``, :func:`em3d_core.sfp.ray_frame`)
and the normal ``n = s sin(theta) a + cos(theta) e3`` (``s = +-1`` the unknown sign, ``e3 = -d``),
``n . dP/du = 0`` with ``P = Z r``, ``r = (x, y, 1)``, ``a . r = 0`` gives exactly

    ``dw/du = s tan(theta) a_x / (f |r|) - x / (f |r|^2)``,  ``dw/dv = s tan(theta) a_y / (f |r|) - y / (f |r|^2)``,

linear in the pair (w, s). :func:`solve_signed_depth` relaxes s to a real field and solves the
least-squares system

    ``sum_edges c_e (w_j - w_i - g_e(s))^2 + mu sum_edges |a_i . a_j| (s_i - sigma_ij s_j)^2
    + sum_windows lambda_k (w(window k) - log Z_k)^2 + eps sum s_i^2``,

``g_e(s)`` the mean of the two pixels' gradients along the edge, ``sigma_ij = sign(a_i . a_j)``
(the AoLP vector field is itself defined only up to sign, so neighbours' signs are compared after
aligning their directions). The sign may change only where the gradient is small (through a
frontal point: the apex of a sphere, the ridge of a cylinder), because elsewhere a change of s
costs data misfit; the prior (the raw cue windows, bilinearly sampled) fixes the level and picks
the sign field whose relief matches the measured depths over the whole segment. The sign of the
solved ``s`` is then each pixel's choice between ``phi0`` and ``phi0 + pi``.

Where the cue's noise is of the order of the relief (a 15 mm sphere at 0.6 m: ~5 mm per window) the
prior alone does not fix the global sign; two physical conditions can be added as rows on s:

* the occluding contour (``contour_weight``): at the grazing rim of the polarized region the normal
  points out of the object (Miyazaki et al., ICCV 2003; Atkinson & Hancock, IEEE TIP 15, 2006);
* convexity (``convexity_weight``): the azimuth points toward rising DoLP; silent near grazing
  contours (blurred-in light) and DoLP steps (edges between faces), where it is wrong.

The polarization family is chosen by :attr:`SignedDepth.integrability` (plus the prior's misfit) in
:func:`em3d_core.reconstruct.reconstruct`. Sparse normal equations, one SuperLU factorization
(:func:`scipy.sparse.linalg.splu`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from em3d_core.sfp import normals_from_angles, zenith_from_dolp_diffuse

__all__ = ["SignedDepth", "solve_signed_depth", "dolp_reliability", "dolp_noise_floor", "reference_field",
           "coherent_regions"]


def dolp_reliability(dolp: np.ndarray, *, noise: float = 0.005) -> np.ndarray:
    """Weight of a pixel's AoLP: ``dolp^2 / (dolp^2 + noise^2)`` (the AoLP's noise ~ noise / dolp)."""
    d = np.nan_to_num(np.asarray(dolp, dtype=np.float64))
    return d ** 2 / (d ** 2 + noise ** 2)


def dolp_noise_floor(dolp: np.ndarray, mask: np.ndarray, *, floor: float = 0.005) -> float:
    """Noise level of a segment's DoLP: twice its 10th percentile, at least ``floor``.

    The DoLP is biased up by noise (a Rice-like distribution): where the true DoLP is ~0 (a frontal
    apex, a cylinder's ridge) the measured one sits at the noise level, and the 10th percentile
    measures it; on a segment without frontal pixels it gives a uniform, harmless weight.
    """
    d = np.asarray(dolp)[np.asarray(mask, bool)]
    d = d[np.isfinite(d)]
    return max(floor, 2.0 * float(np.percentile(d, 10))) if d.size else floor


def reference_field(gx: np.ndarray, gy: np.ndarray, weight: np.ndarray, *,
                    sigmas: tuple[float, ...] = (2.0, 6.0, 18.0), min_support: float = 0.5,
                    regions: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Reliability-weighted smoothing of a vector field at the finest adequate scale.

    At each pixel the normalized convolution ``G_s(w g) / G_s(w)`` at the smallest ``s`` of
    ``sigmas`` where the weight in reach, ``G_s(w) / G_s(1)``, exceeds ``min_support`` (else the
    largest): where the polarization is noise (a frontal apex) the reference comes from the
    reliable surroundings, elsewhere from the pixel's neighbourhood.

    ``regions`` (int labels, 0 = none; :func:`coherent_regions`): a labelled region's pixels are
    smoothed with that region's pixels only, so that the field of one face does not spill across
    the edge where it turns against its neighbour's (a ridge between a weakly and a strongly
    polarized face: the strong face's slopes would outweigh the weak face's over the largest scale);
    unlabelled pixels (small, incoherent patches) are smoothed over every pixel.
    """
    from scipy import ndimage

    wv = np.nan_to_num(np.asarray(weight, dtype=np.float64))
    gx, gy = np.nan_to_num(gx), np.nan_to_num(gy)

    def smooth(wv: np.ndarray, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        one = inside.astype(float)
        outx = np.zeros(wv.shape)
        outy = np.zeros(wv.shape)
        done = np.zeros(wv.shape, bool)
        for k, sg in enumerate(sigmas):
            sw = ndimage.gaussian_filter(wv, sg)
            s1 = np.maximum(ndimage.gaussian_filter(one, sg), 1e-12)
            fx = ndimage.gaussian_filter(wv * gx, sg) / np.maximum(sw, 1e-12)
            fy = ndimage.gaussian_filter(wv * gy, sg) / np.maximum(sw, 1e-12)
            take = ~done & ((sw / s1 > min_support) | (k == len(sigmas) - 1))
            outx[take], outy[take] = fx[take], fy[take]
            done |= take
        return outx, outy

    outx, outy = smooth(wv, wv > 0)
    if regions is not None:
        for r in range(1, int(np.max(regions, initial=0)) + 1):
            inside = regions == r
            if not inside.any():
                continue
            rx, ry = smooth(np.where(inside, wv, 0.0), inside & (wv > 0))
            outx[inside], outy[inside] = rx[inside], ry[inside]
    return outx, outy


def coherent_regions(gx: np.ndarray, gy: np.ndarray, mask: np.ndarray, *, min_cells: int,
                     min_ratio: float = 1.5, min_cos: float = 0.5) -> np.ndarray:
    """Faces of a vector field that turn against a differently steep neighbour: (h, w) int labels
    1..K, 0 elsewhere.

    The connected components of ``mask`` under 4-neighbour links whose vectors agree (their angle's
    cosine above ``min_cos``: 60 deg by default; with any positive dot product a ridge between faces
    of different polarization axes stayed linked through the blurred cells along it, whose vectors
    turn by less than 90 deg per step) of at least ``min_cells`` cells (smaller ones -- noise patches, a frontal
    apex -- are not faces). A ridge or valley whose faces share the polarization axis turns the
    signed slopes by pi and separates two components; two such neighbours are labelled only where
    their median magnitudes differ by ``min_ratio`` or more (a weakly and a strongly polarized face,
    whose smoothing together would shift the turn into the weak face). Neighbours of about equal
    magnitude -- a symmetric ridge, or a patch of the wrong sign inside one face, which the
    surroundings are to correct -- stay 0.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = np.asarray(mask, bool)
    n = int(m.sum())
    lab = np.zeros(m.shape, int)
    if n == 0:
        return lab
    idx = np.full(m.shape, -1)
    idx[m] = np.arange(n)
    gx, gy = np.nan_to_num(gx), np.nan_to_num(gy)
    ii, jj = [], []
    for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                 ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        ok = m[a] & m[b] & (gx[a] * gx[b] + gy[a] * gy[b]
                            > min_cos * np.hypot(gx[a], gy[a]) * np.hypot(gx[b], gy[b]))
        ii.append(idx[a][ok])
        jj.append(idx[b][ok])
    i, j = np.concatenate(ii), np.concatenate(jj)
    _, comp = connected_components(coo_matrix((np.ones(i.size), (i, j)), shape=(n, n)), directed=False)
    sizes = np.bincount(comp)
    big = sizes >= max(1, int(min_cells))
    if big.sum() < 2:
        return lab
    mag = np.hypot(gx[m], gy[m])
    med = np.zeros(sizes.size)
    for c in np.flatnonzero(big):                       # (a few: each holds >= min_cells cells)
        med[c] = np.median(mag[comp == c])
    # opposed links between two large components of unequal steepness: both are faces
    pairs = set()
    for a, b in (((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
                 ((slice(None, -1), slice(None)), (slice(1, None), slice(None)))):
        ok = m[a] & m[b]
        ca, cb = comp[idx[a][ok]], comp[idx[b][ok]]
        sel = (ca != cb) & big[ca] & big[cb]
        pairs.update(zip(ca[sel].tolist(), cb[sel].tolist()))
    face = np.zeros(sizes.size, bool)
    for a, b in pairs:
        lo, hi = sorted((med[a], med[b]))
        if hi >= min_ratio * max(lo, 1e-12):
            face[a] = face[b] = True
    new = np.zeros(sizes.size, int)
    new[face] = np.arange(1, int(face.sum()) + 1)
    lab[m] = new[comp]
    return lab


@dataclass(frozen=True)
class SignedDepth:
    """Result of :func:`solve_signed_depth` on the solve grid.

    Attributes
    ----------
    log_depth : (h, w) log Z (m), NaN outside the mask.
    sign : (h, w) relaxed azimuth sign s (positive: the azimuth is phi0; negative: phi0 + pi), NaN outside.
    misfit : weighted mean squared residual of the prior (log depth) after the solve.
    integrability : weighted mean squared gradient residual (in units of the typical slope) of the
        best surface for the *hard* signs ``sign(s)``: small when the signed normals are those of a
        surface, large for a wrong polarization family (its signed field has no potential).
    log_depth_hard : (h, w) log Z of that hard-sign surface, NaN outside the mask.
    sign_evidence : with ``sign_test``: how much better the cue's depths fit the surface of the hard
        signs than the surface of the opposite signs (the mirrored azimuths), as the difference of their
        prior chi-square (``sum prior_weight (log z - prior)^2``, each surface re-solved from the data and
        prior rows with its signs fixed). Positive: the data prefer the solved signs; in units of the
        prior's variance, so 9 is a 3-sigma preference. NaN without a prior or without the test.
    """

    log_depth: np.ndarray
    sign: np.ndarray
    misfit: float
    integrability: float = float("nan")
    log_depth_hard: np.ndarray | None = None
    sign_evidence: float = float("nan")


def _append_sign_targets(row0: int, ii: np.ndarray, n: int, target: np.ndarray, weight: np.ndarray,
                         rows: list, cols: list, vals: list, rhs: list, wts: list, is_data: list) -> int:
    """Append rows ``s[ii] = target`` (weights ``weight``) to the joint system; return the next row.

    The sign unknowns follow the ``n`` log-depth unknowns, hence the column offset ``n``.
    """
    rows.append(row0 + np.arange(ii.size))
    cols.append(n + ii)
    vals.append(np.ones(ii.size))
    rhs.append(target)
    wts.append(weight)
    is_data.append(np.zeros(ii.size, bool))
    return row0 + ii.size


def solve_signed_depth(mask: np.ndarray, dolp: np.ndarray, phi0: np.ndarray, x: np.ndarray, y: np.ndarray,
                       focal_px: float, *, n_s: float, prior_rc: tuple[np.ndarray, np.ndarray],
                       prior_log_depth: np.ndarray, prior_weight: np.ndarray,
                       pixel_weight: np.ndarray | None = None, sign_smoothness: float = 1.0,
                       convexity_weight: float = 0.0, contour_weight: float = 0.0, blur_px: float = 2.0,
                       dolp_noise: float = 0.005, integrability: bool = True, sign_test: bool = False,
                       max_zenith_rad: float = np.radians(80.0)) -> SignedDepth:
    """Joint least-squares log depth and azimuth sign of one segment (see the module docstring).

    Parameters
    ----------
    mask : (h, w) bool, the segment's pixels on the solve grid.
    dolp, phi0 : (h, w) DoLP and polarization angle (rad, known mod pi, about each pixel's ray), of
        every pixel (NaN where none): the occluding-contour condition looks across the mask's edge.
    x, y : (h, w) normalized image coordinates of the pixel centres.
    focal_px : focal length in solve-grid pixels.
    n_s : surface index for the zenith (Eq. 2, diffuse).
    prior_rc : (rows, cols) fractional solve-grid coordinates of the K prior samples (cue windows).
    prior_log_depth : (K,) log of their depths (m).
    prior_weight : (K,) weights (inverse variance of the log depth, >= 0).
    pixel_weight : (h, w) optional weight of each pixel's gradient (default: DoLP reliability).
    sign_smoothness : mu, relative to the unit data weight of a pixel.
    convexity_weight : kappa, weight (relative to a pixel's data) of the convexity prior: the azimuth
        points toward increasing DoLP (the zenith grows toward the occluding contour of a convex
        object; Miyazaki et al., ICCV 2003; Atkinson & Hancock, IEEE TIP 15, 2006). Rows
        ``s_i = sign(a_i . grad DoLP_i)`` weighted by ``kappa`` x reliability x
        ``cos^2(a_i, grad DoLP_i)`` x ``|grad|^2 / (|grad|^2 + g0^2)``; 0 = off. Pixels past the
        blurred DoLP peak of a contour (negative DoLP curvature) give no vote.
    integrability : also compute :attr:`SignedDepth.integrability` (a second factorization).
    sign_test : also compute :attr:`SignedDepth.sign_evidence` (that factorization, two solves).
    dolp_noise : DoLP noise level of the reliability weights (:func:`dolp_reliability`).
    blur_px : reach (solve-grid pixels) of the optical blur of the polarization (the DH PSF's lobes);
        no convexity vote within it of the mask's edge, where the DoLP falls toward the neighbour's.
    contour_weight : weight (relative to a pixel's data) of the occluding-contour condition: where the
        zenith is grazing (above 60 deg) at the edge of the polarized region (the DoLP falls to the
        background's), the normal points out of the object, away from the polarized side (the
        classical boundary condition of shape from polarization and shading: Miyazaki et al.,
        ICCV 2003; Atkinson & Hancock, IEEE TIP 15, 2006). 0 = off.
    max_zenith_rad : zeniths are clipped here (tan grows without bound at grazing view).

    Returns
    -------
    SignedDepth
    """
    from scipy import sparse

    from em3d_core.integration import factorize_spd

    m = np.asarray(mask, bool) & np.isfinite(dolp) & np.isfinite(phi0)
    h, w = m.shape
    n = int(m.sum())
    nan = np.full((h, w), np.nan)
    if n < 4:
        return SignedDepth(nan, nan.copy(), float("nan"))
    idx = np.full((h, w), -1, dtype=np.int64)
    idx[m] = np.arange(n)
    f = float(focal_px)
    r2 = 1.0 + x ** 2 + y ** 2
    rn = np.sqrt(r2)
    d = np.stack([x, y, np.ones_like(x)], axis=-1) / rn[..., None]
    a3 = normals_from_angles(np.full(phi0.shape, np.pi / 2), np.nan_to_num(phi0), view_dirs=d)
    theta = np.minimum(zenith_from_dolp_diffuse(np.clip(np.nan_to_num(dolp), 0, 1), n_s), max_zenith_rad)
    G = np.tan(theta) / (f * rn)
    gx, gy = G * a3[..., 0], G * a3[..., 1]           # coefficient of s in dw/du, dw/dv
    cx, cy = -x / (f * r2), -y / (f * r2)             # the perspective term
    wpx = dolp_reliability(dolp, noise=dolp_noise) if pixel_weight is None else np.nan_to_num(np.asarray(pixel_weight, float))
    # data weight: per unit gradient error of ~ G (relative error of the slope), floor for frontal pixels
    g_ref = float(np.median(G[m])) + 1e-12
    scale = 1.0 / (0.25 * g_ref) ** 2
    mu = sign_smoothness * scale * g_ref ** 2          # relative to the data cost of one pixel's sign

    rows, cols, vals, rhs, wts, is_data = [], [], [], [], [], []
    row0 = 0
    for axis, (gc, cc) in ((1, (gx, cx)), (0, (gy, cy))):
        a = (slice(None), slice(None, -1)) if axis == 1 else (slice(None, -1), slice(None))
        b = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
        ok = m[a] & m[b]
        i, j = idx[a][ok], idx[b][ok]
        ne = i.size
        r = row0 + np.arange(ne)
        # data: w_j - w_i - 0.5 (gc_i s_i + gc_j s_j) = 0.5 (cc_i + cc_j)
        rows += [r, r, r, r]
        cols += [j, i, n + i, n + j]
        vals += [np.ones(ne), -np.ones(ne), -0.5 * gc[a][ok], -0.5 * gc[b][ok]]
        rhs.append(0.5 * (cc[a][ok] + cc[b][ok]))
        wts.append(scale * np.minimum(wpx[a], wpx[b])[ok])
        is_data.append(np.ones(ne, bool))
        row0 += ne
        # sign smoothness: s_i - sigma_ij s_j, weight mu |a_i . a_j|
        dot = (a3[a][..., 0] * a3[b][..., 0] + a3[a][..., 1] * a3[b][..., 1] + a3[a][..., 2] * a3[b][..., 2])[ok]
        r = row0 + np.arange(ne)
        rows += [r, r]
        cols += [n + i, n + j]
        vals += [np.ones(ne), -np.sign(dot + 1e-12)]
        rhs.append(np.zeros(ne))
        wts.append(mu * np.abs(dot) * np.minimum(wpx[a], wpx[b])[ok])
        is_data.append(np.zeros(ne, bool))
        row0 += ne
    # prior: bilinear samples of w at the cue windows (corners outside the mask: nearest mask pixel)
    pr, pc = (np.asarray(c, dtype=np.float64) for c in prior_rc)
    pz = np.asarray(prior_log_depth, dtype=np.float64)
    pw = np.asarray(prior_weight, dtype=np.float64)
    keep = np.isfinite(pz) & (pw > 0) & np.isfinite(pr) & np.isfinite(pc)
    pr, pc, pz, pw = pr[keep], pc[keep], pz[keep], pw[keep]
    prior_rows = (0, 0)
    if pz.size:
        from scipy import ndimage
        _, (iy, ix) = ndimage.distance_transform_edt(~m, return_indices=True)
        near = idx[iy, ix]
        r0 = np.clip(np.floor(pr).astype(int), 0, h - 2) if h > 1 else np.zeros(pr.size, int)
        c0 = np.clip(np.floor(pc).astype(int), 0, w - 2) if w > 1 else np.zeros(pc.size, int)
        fr, fc = np.clip(pr - r0, 0, 1), np.clip(pc - c0, 0, 1)
        prior_rows = (row0, row0 + pz.size)
        r = row0 + np.arange(pz.size)
        for dr, dc, wt in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
            rr, cc_ = np.minimum(r0 + dr, h - 1), np.minimum(c0 + dc, w - 1)
            rows.append(r)
            cols.append(near[rr, cc_])
            vals.append(wt)
        rhs.append(pz)
        wts.append(pw)
        is_data.append(np.zeros(pz.size, bool))
        row0 += pz.size
    if convexity_weight > 0:
        from scipy import ndimage
        ok_f = m.astype(float)
        c = np.maximum(ndimage.gaussian_filter(ok_f, 4.0), 1e-6)
        ds = ndimage.gaussian_filter(np.where(m, np.nan_to_num(dolp), 0.0), 4.0) / c
        dv, du = np.gradient(ds)
        g2 = du ** 2 + dv ** 2
        proj = a3[..., 0] * du + a3[..., 1] * dv
        g0 = 3e-4
        kw = convexity_weight * mu * wpx * proj ** 2 / (g2 + 1e-30) * g2 / (g2 + g0 ** 2)
        # one-sided gradients and the blurred fall of the DoLP at the border: skip
        inner = ndimage.binary_erosion(m, iterations=max(2, int(np.ceil(blur_px))))
        # toward a convex object's occluding contour the DoLP rises ever faster (positive curvature);
        # past its (blurred) peak at the contour it falls with negative curvature, and its gradient
        # there points inward: those pixels give no convexity vote
        sel = inner & (kw > 0) & (ndimage.laplace(ds) >= 0)
        # nor near a grazing contour (of this segment or a neighbour's): there the DoLP is the
        # contour's light blurred in, and its slope says nothing about this surface's curvature
        # nor at a DoLP step (an edge between two faces, where the low side's gradient points
        # across the edge, away from its own azimuth): slopes far above the segment's typical one
        if sel.any():
            sel &= g2 < (4.0 * float(np.median(np.sqrt(g2[sel])))) ** 2
        graze_all = np.isfinite(dolp) & (theta > np.radians(60.0))
        if graze_all.any():
            sel &= ~ndimage.binary_dilation(graze_all, iterations=max(2, int(np.ceil(3 * blur_px))))
        row0 = _append_sign_targets(row0, idx[sel], n, np.sign(proj[sel]), kw[sel], rows, cols, vals, rhs, wts, is_data)
    if contour_weight > 0:
        from scipy import ndimage
        polarized = (np.isfinite(dolp) & (theta > np.radians(20.0))).astype(float)
        ind = ndimage.gaussian_filter(polarized, 3.0, mode="nearest")
        ov, ou = np.gradient(-ind)                                 # out of the polarized region
        on = np.hypot(ou, ov)
        # the grazing side of the contour, and the pixels within the optical blur beyond it (their
        # DoLP fell, mixed with the background's, but their normal is still the contour's)
        graze = np.isfinite(dolp) & (theta > np.radians(60.0))
        zone = ndimage.binary_dilation(graze, iterations=max(1, int(np.ceil(blur_px)))) if graze.any() else graze
        limb = m & ((theta > np.radians(40.0)) | zone) & (on > 0.02)
        border = np.zeros((h, w), bool)
        border[:3, :] = border[-3:, :] = True
        border[:, :3] = border[:, -3:] = True
        limb &= ~border
        if limb.any():
            proj = (a3[..., 0] * ou + a3[..., 1] * ov) / np.maximum(on, 1e-12)
            kw = contour_weight * mu * dolp_reliability(dolp, noise=dolp_noise) * proj ** 2
            row0 = _append_sign_targets(row0, idx[limb], n, np.sign(proj[limb]), kw[limb],
                                        rows, cols, vals, rhs, wts, is_data)
    # a tiny pull of s toward 0 (fixes s where no gradient informs it) and of w toward the prior mean
    r = row0 + np.arange(n)
    rows.append(r)
    cols.append(n + np.arange(n))
    vals.append(np.ones(n))
    rhs.append(np.zeros(n))
    wts.append(np.full(n, 1e-7 * mu))
    is_data.append(np.zeros(n, bool))
    row0 += n
    if not pz.size:
        r = row0 + np.arange(n)
        rows.append(r)
        cols.append(np.arange(n))
        vals.append(np.ones(n))
        rhs.append(np.zeros(n))
        wts.append(np.full(n, 1e-9 * scale))
        is_data.append(np.zeros(n, bool))
        row0 += n
    A = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(row0, 2 * n))
    bvec = np.concatenate(rhs)
    W = np.concatenate(wts)
    AtW = A.T.multiply(W[None, :]).tocsr()
    N = (AtW @ A).tocsc()
    dg = N.diagonal()
    N = N + sparse.diags(1e-9 * dg + 1e-30 + 1e-12 * float(dg.max()) * (dg <= 0)).tocsc()
    sol = factorize_spd(N).solve(AtW @ bvec)
    logz = nan.copy()
    sign = nan.copy()
    logz[m] = sol[:n]
    sign[m] = sol[n:]
    misfit = float("nan")
    if pz.size:
        pred = A[prior_rows[0]:prior_rows[1]] @ sol
        misfit = float(np.sum(pw * (pred - pz) ** 2) / np.sum(pw))
    if not (integrability or sign_test):
        return SignedDepth(logz, sign, misfit)
    # the hard signs' surface: w re-solved with s = sign(s) fixed (data + prior rows)
    data = np.concatenate(is_data)
    s_hard = np.where(sol[n:] >= 0, 1.0, -1.0)
    Aw = A[:, :n].tocsr()
    rr = np.arange(row0)
    use = np.where(data | ((rr >= prior_rows[0]) & (rr < prior_rows[1])), W, 0.0)
    AwW = Aw.T.multiply(use[None, :]).tocsr()
    Nw = (AwW @ Aw).tocsc() + sparse.identity(n, format="csc") * (1e-9 * scale)
    fact = factorize_spd(Nw)

    def hard_surface(signs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        b2 = bvec - A[:, n:] @ signs
        return fact.solve(AwW @ b2), b2

    w2, b2 = hard_surface(s_hard)
    evidence = float("nan")
    if sign_test and pz.size:
        prior = slice(*prior_rows)
        w_flip, _ = hard_surface(-s_hard)
        chi2 = [float(np.sum(pw * ((Aw[prior] @ ww) - pz) ** 2)) for ww in (w2, w_flip)]
        evidence = chi2[1] - chi2[0]
    if not integrability:
        return SignedDepth(logz, sign, misfit, sign_evidence=evidence)
    r = (Aw @ w2 - b2)[data]
    wd = W[data]
    integ = float(np.sum(wd * r ** 2) / max(np.sum(wd), 1e-30) * scale) if wd.size else float("nan")
    hard = nan.copy()
    hard[m] = w2
    return SignedDepth(logz, sign, misfit, integ, hard, evidence)
