"""Integration of surface gradients into a height (or log-depth) map.

Two integrators:

* :func:`frankot_chellappa` -- the paper's (Supplementary Section 5, ref. 14): the least-squares
  integrable surface by projection onto the Fourier basis. Applied to the even-symmetric (mirror)
  extension of the gradient field, so that non-periodic surfaces (a tilted plane) are integrated
  and not flattened.
* :func:`poisson_integrate` -- weighted least squares on an arbitrary (non-rectangular) mask with an
  optional prior (in the spirit of Nehab et al. 2005 and Queau et al.'s quadratic integrator):

      min_z  sum_edges w_e (z_j - z_i - g_e)^2 + sum_i lambda_i (z_i - z_prior_i)^2,

  edges joining 4-neighbours inside the mask, ``g_e`` the mean of the two pixels' gradients. The
  normal equations are a sparse SPD system on the mask's pixels, factorized once with SuperLU
  (:class:`PoissonSystem`, reusable for many gradient fields); on a full rectangle, matrix-free
  conjugate gradients preconditioned with the exact DCT solver of the same operator (Neumann
  boundaries) converge in one or two iterations.

Gradients: ``p = dz/du`` (along columns, axis 1), ``q = dz/dv`` (along rows, axis 0), in units of z
per pixel. For perspective depth integrate ``log Z`` (see :func:`log_depth_gradients`).
"""
from __future__ import annotations

import numpy as np
import scipy.fft as sfft
from scipy.sparse.linalg import LinearOperator, cg

__all__ = ["frankot_chellappa", "poisson_integrate", "PoissonSystem", "log_depth_gradients",
           "log_depth_gradients_of", "slope_gradients"]


def slope_gradients(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic gradients ``p = -n_x / n_z``, ``q = -n_y / n_z`` of a height map z (pixel units).

    Parameters
    ----------
    normals : (H, W, 3) unit normals toward the camera (n_z < 0), camera frame.
    """
    n = np.asarray(normals, dtype=np.float64)
    nz = np.minimum(n[..., 2], -1e-3)
    return -n[..., 0] / nz, -n[..., 1] / nz


def log_depth_gradients(normals: np.ndarray, x: np.ndarray, y: np.ndarray, focal_px: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of ``log Z`` per pixel for a perspective camera.

    Parameters
    ----------
    normals : (H, W, 3) unit normals (camera frame, toward the camera).
    x, y : (H, W) normalized image coordinates (X/Z, Y/Z) of the pixel centres.
    focal_px : float, focal length in pixels of the grid (pixel spacing of the output gradients).

    Returns
    -------
    p, q : (H, W) ``d log Z / du`` and ``d log Z / dv`` (1/pixel).

    Notes
    -----
    A surface point is ``P = Z (x, y, 1)``; ``n . dP/du = 0`` with ``dx/du = 1/f`` gives
    ``Z_u / Z = -n_x / (f n . (x, y, 1))`` and likewise for v.
    """
    n = np.asarray(normals, dtype=np.float64)
    return log_depth_gradients_of(n[..., 0], n[..., 1], n[..., 2], x, y, focal_px)


def log_depth_gradients_of(nx: np.ndarray, ny: np.ndarray, nz: np.ndarray, x: np.ndarray, y: np.ndarray,
                           focal_px: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`log_depth_gradients` of normals given as their three components (arrays of one shape:
    contiguous components are cheaper than the (..., 3) layout's strided ones; the same values)."""
    dot = nx * x + ny * y + nz
    dot = np.where(dot < -1e-3, dot, -1e-3)         # grazing views: bounded slopes
    return -nx / (focal_px * dot), -ny / (focal_px * dot)


# ---------------------------------------------------------------------------------- Frankot-Chellappa
def frankot_chellappa(p: np.ndarray, q: np.ndarray, *, mirror: bool = True,
                      workers: int | None = None) -> np.ndarray:
    """Frankot-Chellappa integration of a gradient field on a rectangle.

    Parameters
    ----------
    p, q : (H, W) array_like
        ``dz/du`` and ``dz/dv`` (z units per pixel). Set them to 0 where there is no data.
    mirror : bool
        Integrate the even-symmetric extension (2H x 2W): removes the periodicity assumption of the
        plain method (which flattens a tilted plane).
    workers : int, optional
        FFT threads.

    Returns
    -------
    z : (H, W) float64, zero mean.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    h, w = p.shape
    if mirror:
        # z even in u and v  ->  p = z_u odd in u, even in v; q odd in v, even in u
        p = np.block([[p, -p[:, ::-1]], [p[::-1, :], -p[::-1, ::-1]]])
        q = np.block([[q, q[:, ::-1]], [-q[::-1, :], -q[::-1, ::-1]]])
    hh, ww = p.shape
    wu = 2 * np.pi * sfft.fftfreq(ww)[None, :]
    wv = 2 * np.pi * sfft.fftfreq(hh)[:, None]
    # derivative operators matching forward/central differences: use the exact spectral ones
    P = sfft.fft2(p, workers=workers or -1)
    Q = sfft.fft2(q, workers=workers or -1)
    den = wu ** 2 + wv ** 2
    den[0, 0] = 1.0
    Z = (-1j * wu * P - 1j * wv * Q) / den
    Z[0, 0] = 0.0
    z = sfft.ifft2(Z, workers=workers or -1).real[:h, :w]
    return z - z.mean()


# --------------------------------------------------------------------------------- weighted Poisson
def _dct_solver(h: int, w: int, lam: float, workers: int | None):
    """Exact solver of ``(L + lam) z = b`` on an h x w grid, L the Neumann 5-point Laplacian."""
    ev = (2 - 2 * np.cos(np.pi * np.arange(h) / h))[:, None] + (2 - 2 * np.cos(np.pi * np.arange(w) / w))[None, :]
    den = ev + lam
    if lam <= 0:
        den[0, 0] = np.inf
    inv = 1.0 / den

    def solve(b: np.ndarray) -> np.ndarray:
        c = sfft.dctn(b.reshape(h, w), type=2, norm="ortho", workers=workers or -1)
        return sfft.idctn(c * inv, type=2, norm="ortho", workers=workers or -1).ravel()
    return solve


def factorize_spd(A):
    """SuperLU factorization of a sparse symmetric positive definite matrix (normal equations).

    Symmetric mode: a minimum-degree ordering of ``A^T + A`` and diagonal pivots (an SPD matrix
    needs no row pivoting), about half the time of the default COLAMD / partial-pivoting LU on the
    project's integration and joint-solve systems; the solutions agree to rounding (relative 1e-12
    on well-posed systems). No supernode relaxation and panels of one column (``relax=1``,
    ``panel_size=1``): the same factors, ~30 % faster on these 2-D grid systems (SuperLU's
    defaults, tuned for larger dense supernodes, spend more in small BLAS calls than they save).

    Parameters
    ----------
    A : (n, n) sparse matrix, SPD.

    Returns
    -------
    scipy.sparse.linalg.SuperLU (``.solve(b)``).
    """
    from scipy.sparse.linalg import splu

    return splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, relax=1, panel_size=1,
                options={"SymmetricMode": True})


class PoissonSystem:
    """The weighted least-squares integration problem on a fixed mask, factorized once.

    ``min_z sum_e w_e (z_j - z_i - g_e)^2 + sum_i lambda_i (z_i - z_prior_i)^2`` over the mask's
    pixels; edges join 4-neighbours of the mask with equal ``labels``. The normal equations are a
    sparse SPD matrix on the mask's pixels only, factorized with SuperLU (:func:`scipy.sparse.linalg.splu`)
    so that many right-hand sides (gradient fields) are solved at the cost of two triangular solves
    each -- the improved method's n_s fit integrates the same mask a dozen times.

    Parameters
    ----------
    mask : (H, W) bool, pixels to reconstruct.
    labels : (H, W) int, optional: no edge joins two different labels.
    weights : (H, W) float, optional: per-pixel confidence; an edge weighs the smaller of its two.
    prior_weight : float or (H, W) array, lambda (0: no prior; each component then has zero mean).
    """

    def __init__(self, mask: np.ndarray, *, labels: np.ndarray | None = None,
                 weights: np.ndarray | None = None, prior_weight: float | np.ndarray = 0.0):
        from scipy import sparse

        m = np.asarray(mask, bool)
        self.mask = m
        self.shape = m.shape
        h, w = m.shape
        n = int(m.sum())
        self.n = n
        idx = np.full((h, w), -1, dtype=np.int64)
        idx[m] = np.arange(n)
        self.idx = idx
        wpx = np.ones((h, w)) if weights is None else np.nan_to_num(np.asarray(weights, dtype=float))
        wpx = np.where(m, wpx, 0.0)
        lab = None if labels is None else np.asarray(labels)
        edges = []
        for axis in (1, 0):
            a = (slice(None), slice(None, -1)) if axis == 1 else (slice(None, -1), slice(None))
            b = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
            ok = m[a] & m[b]
            if lab is not None:
                ok &= lab[a] == lab[b]
            we = np.minimum(wpx[a], wpx[b])
            ok &= we > 0
            edges.append((axis, ok, idx[a][ok], idx[b][ok], we[ok]))
        self._edges = edges
        # flat pixel indices of each edge's two ends (the gradients are read there only)
        flat = np.arange(h * w).reshape(h, w)
        self._ends = []
        for axis, ok, _, _, _ in edges:
            a = (slice(None), slice(None, -1)) if axis == 1 else (slice(None, -1), slice(None))
            b = (slice(None), slice(1, None)) if axis == 1 else (slice(1, None), slice(None))
            self._ends.append((flat[a][ok], flat[b][ok]))
        tails = np.concatenate([e[2] for e in edges])
        heads = np.concatenate([e[3] for e in edges])
        we = np.concatenate([e[4] for e in edges])
        ne = tails.size
        rows = np.concatenate([np.arange(ne), np.arange(ne)])
        D = sparse.csr_matrix((np.concatenate([-np.ones(ne), np.ones(ne)]), (rows, np.concatenate([tails, heads]))),
                              shape=(ne, n))
        self._D = D
        # D^T as CSR, built once: the right-hand side of every solve (the same sums, in the same order,
        # as the CSC transpose view's product)
        self._Dt = D.T.tocsr()
        self._we = we
        lam = np.broadcast_to(np.asarray(prior_weight, dtype=float), (h, w))[m] if n else np.zeros(0)
        self._lam = lam
        self.has_prior = bool(np.any(lam > 0))
        eps = 1e-9 * (float(we.mean()) if ne else 1.0)
        A = (D.T @ sparse.diags(we) @ D + sparse.diags(lam + eps)).tocsc()
        self._lu = factorize_spd(A) if n else None
        if lab is None:
            from scipy import ndimage
            comp, self._ncomp = ndimage.label(m)
        else:
            comp, self._ncomp = np.where(m, lab, 0), int(lab[m].max()) if n else 0
        self._comp = comp[m]

    def solve(self, p: np.ndarray, q: np.ndarray, *, prior: np.ndarray | None = None) -> np.ndarray:
        """z (H, W) from gradients ``p = dz/du``, ``q = dz/dv`` (and the prior values); NaN outside."""
        h, w = self.shape
        out = np.full((h, w), np.nan)
        if not self.n:
            return out
        pf = np.asarray(p, dtype=np.float64).ravel()
        qf = np.asarray(q, dtype=np.float64).ravel()
        g = []
        for (axis, _, _, _, _), (fa, fb) in zip(self._edges, self._ends):
            v = pf if axis == 1 else qf
            g.append(0.5 * (np.nan_to_num(v[fb]) + np.nan_to_num(v[fa])))     # mean of the two ends
        out[self.mask] = self._solve_edges(np.concatenate(g), prior)
        return out

    def solve_on_mask(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """:meth:`solve` without a prior from the gradients on the mask's pixels only.

        ``p``, ``q`` : (n,) the gradients at the mask's pixels in row-major order (``p_full[mask]``).
        Returns z (n,) in the same order: ``solve(p_full, q_full)[mask]``, bit for bit (the same
        edge means, sums and solve), without the (H, W) gradient and result grids.
        """
        if not self.n:
            return np.zeros(0)
        pm = np.nan_to_num(np.asarray(p, dtype=np.float64))
        qm = np.nan_to_num(np.asarray(q, dtype=np.float64))
        g = [0.5 * ((pm if axis == 1 else qm)[j] + (pm if axis == 1 else qm)[i])
             for axis, _, i, j, _ in self._edges]
        return self._solve_edges(np.concatenate(g), None)

    def _solve_edges(self, g: np.ndarray, prior: np.ndarray | None) -> np.ndarray:
        """z on the mask's pixels from the edge gradients ``g`` (and the prior values)."""
        b = self._Dt @ (self._we * g)
        if self.has_prior and prior is not None:
            b = b + self._lam * np.nan_to_num(np.asarray(prior, dtype=np.float64)[self.mask])
        z = self._lu.solve(b)
        if not self.has_prior or prior is None:
            if self._ncomp:
                sums = np.bincount(self._comp, weights=z, minlength=self._ncomp + 1)
                cnt = np.maximum(np.bincount(self._comp, minlength=self._ncomp + 1), 1)
                z = z - (sums / cnt)[self._comp]
        return z


def poisson_integrate(p: np.ndarray, q: np.ndarray, mask: np.ndarray | None = None, *,
                      labels: np.ndarray | None = None, weights: np.ndarray | None = None,
                      prior: np.ndarray | None = None, prior_weight: float | np.ndarray = 0.0,
                      x0: np.ndarray | None = None, rtol: float = 1e-7, maxiter: int = 500,
                      method: str = "auto", workers: int | None = None) -> np.ndarray:
    """Weighted least-squares integration of (p, q) on ``mask``, optionally pulled toward a prior.

    Parameters
    ----------
    p, q : (H, W) array_like
        ``dz/du``, ``dz/dv`` (z units per pixel); only values inside the mask are used.
    mask : (H, W) bool, optional
        Pixels to reconstruct (any shape; several components are fine). Default: all.
    labels : (H, W) int, optional
        Segment labels: no edge joins two different labels (each segment is integrated alone).
    weights : (H, W) array_like, optional
        Confidence of each pixel's gradient (>= 0); an edge weighs the smaller of its two pixels'.
    prior : (H, W) array_like, optional
        Values of z to be pulled toward (e.g. the completed absolute log-depth); NaN = none there.
    prior_weight : float or (H, W) array
        lambda of the prior term (per pixel or uniform). Without a prior (or lambda = 0) each
        connected component of the mask is returned with zero mean.
    x0 : (H, W) array_like, optional
        Initial guess for the iterative method.
    rtol, maxiter
        Conjugate-gradient stopping rule (iterative method).
    method : {"auto", "direct", "cg"}
        "direct": :class:`PoissonSystem` (sparse LU on the mask's pixels). "cg": matrix-free
        conjugate gradients preconditioned by the exact DCT solver of the rectangle (converges in a
        few iterations when the mask is the whole rectangle, slowly on irregular masks). "auto":
        "cg" for a full rectangle with uniform weights, else "direct".

    Returns
    -------
    z : (H, W) float64, NaN outside the mask.
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    h, w = p.shape
    m = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    m = m & np.isfinite(p) & np.isfinite(q)
    has_prior = prior is not None
    lam = np.zeros((h, w))
    if has_prior:
        pr = np.asarray(prior, dtype=np.float64)
        lam = np.where(m & np.isfinite(pr), np.broadcast_to(np.asarray(prior_weight, float), (h, w)), 0.0)
    if method == "auto":
        method = "cg" if (m.all() and weights is None and labels is None) else "direct"
    if method == "direct":
        system = PoissonSystem(m, labels=labels, weights=weights, prior_weight=lam)
        return system.solve(p, q, prior=prior)
    if method != "cg":
        raise ValueError(f"method must be 'auto', 'direct' or 'cg', got {method!r}")
    return _poisson_cg(p, q, m, labels=labels, weights=weights, prior=prior, lam=lam, x0=x0,
                       rtol=rtol, maxiter=maxiter, workers=workers)


def _poisson_cg(p, q, m, *, labels, weights, prior, lam, x0, rtol, maxiter, workers) -> np.ndarray:
    """Matrix-free CG with the DCT preconditioner (see :func:`poisson_integrate`)."""
    h, w = p.shape
    wpx = np.ones((h, w)) if weights is None else np.where(m, np.nan_to_num(np.asarray(weights, float)), 0.0)
    wpx = np.where(m, wpx, 0.0)
    wx = np.minimum(wpx[:, 1:], wpx[:, :-1])            # edge (i, j) - (i, j+1)
    wy = np.minimum(wpx[1:, :], wpx[:-1, :])            # edge (i, j) - (i+1, j)
    if labels is not None:
        lab = np.asarray(labels)
        wx = np.where(lab[:, 1:] == lab[:, :-1], wx, 0.0)
        wy = np.where(lab[1:, :] == lab[:-1, :], wy, 0.0)
    gx = 0.5 * (np.where(m, p, 0)[:, 1:] + np.where(m, p, 0)[:, :-1])
    gy = 0.5 * (np.where(m, q, 0)[1:, :] + np.where(m, q, 0)[:-1, :])
    zp = np.zeros((h, w))
    if prior is not None:
        zp = np.where(lam > 0, np.nan_to_num(np.asarray(prior, dtype=np.float64)), 0.0)
    outside = ~m
    lam_full = lam + outside                             # pixels outside: decoupled, z = 0
    b = lam * zp
    b[:, 1:] += wx * gx
    b[:, :-1] -= wx * gx
    b[1:, :] += wy * gy
    b[:-1, :] -= wy * gy

    def matvec(v: np.ndarray) -> np.ndarray:
        z = v.reshape(h, w)
        out = lam_full * z
        dx = wx * (z[:, 1:] - z[:, :-1])
        out[:, 1:] += dx
        out[:, :-1] -= dx
        dy = wy * (z[1:, :] - z[:-1, :])
        out[1:, :] += dy
        out[:-1, :] -= dy
        return out.ravel()

    lam_mean = float(lam[m].mean()) if m.any() else 0.0
    wmean = float(wpx[m].mean()) if m.any() else 1.0
    wmean = wmean if wmean > 0 else 1.0
    dct = _dct_solver(h, w, lam_mean / wmean, workers)

    def precond(r: np.ndarray) -> np.ndarray:
        return dct(r) / wmean

    A = LinearOperator((h * w, h * w), matvec=matvec, dtype=np.float64)
    M = LinearOperator((h * w, h * w), matvec=precond, dtype=np.float64)
    if x0 is None:
        start = np.where(m, zp, 0.0) if prior is not None else np.zeros((h, w))
    else:
        start = np.where(m, np.nan_to_num(np.asarray(x0, float)), 0.0)
    no_prior = not np.any(lam > 0)
    if no_prior:
        # singular (constant per component): make b consistent and fix the level afterwards
        from scipy import ndimage
        lab, nlab = ndimage.label(m) if labels is None else (np.where(m, labels, 0), int(np.max(labels)))
        for k in range(1, nlab + 1):
            sel = lab == k
            b[sel] -= b[sel].mean()
    z, info = cg(A, b.ravel(), x0=start.ravel(), rtol=rtol, maxiter=maxiter, M=M)
    z = z.reshape(h, w)
    if no_prior:
        from scipy import ndimage
        lab, nlab = ndimage.label(m) if labels is None else (np.where(m, labels, 0), int(np.max(labels)))
        if nlab:
            means = ndimage.mean(z, lab, index=np.arange(1, nlab + 1))
            z = z - np.concatenate([[0.0], means])[lab]
    return np.where(m, z, np.nan)
