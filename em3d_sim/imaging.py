"""Depth-varying, occlusion-aware image formation with the DH PSF stack.

The ideal (pinhole) Stokes images are cut into depth layers uniform in 1/z; each layer's Stokes
components and its alpha (coverage) are blurred with that layer's PSF, normalized, and composited
front to back, in the manner of Ikoma et al., "Depth from defocus with learned optics for imaging and
occlusion-aware depth estimation", ICCP 2021 (their Eq. 5-6, after Hasinoff & Kutulakos).

With layers ordered from the back (k = 0, farthest) to the front, alpha_k the layer's coverage,
h_k its PSF and ``*`` convolution::

    N_k = h_k * (alpha_k S)      A_k = h_k * alpha_k      E_k = h_k * (alpha_0 + ... + alpha_k)
    I   = sum_k (N_k / E_k) prod_{j > k} (1 - A_j / E_j)

E_k renormalizes each layer by the blurred coverage of itself and everything behind it, so that an
occluder's blurred edge neither darkens nor brightens the background it half covers. A single layer
of full coverage gives ``E = A = 1`` and ``I = h * S``: an exact convolution with PSF(z).

Stokes images are linear in the field, so each of S0, S1, S2 goes through the same operator (the PSF
of the DH lens is the same for both polarizations: the DOE is polarization-insensitive).

Convolutions are FFT convolutions over each layer's bounding box dilated twice by the kernel's reach
(circular on that box, which equals the zero-padded linear convolution on the box dilated once),
float32, with ``scipy.fft`` workers; empty layers are skipped. The caller renders a margin
of at least the kernel's half-size around the frame, so light from outside the window enters.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.fft as sfft

from em3d_core.psf_stack import PSFStack


@dataclass(frozen=True)
class LayerPlan:
    """The depth layers of one frame: edges uniform in 1/z, each pixel's layer, each layer's depth."""

    edges_m: np.ndarray        # (K + 1,) depths, decreasing 1/z from near to far
    index: np.ndarray          # (H, W) int, layer of each pixel (0 = nearest layer)
    depths_m: np.ndarray       # (K,) representative depth of each layer (mid-point in 1/z)


def plan_layers(z: np.ndarray, n_layers: int, *, z_range: tuple[float, float] | None = None) -> LayerPlan:
    """Cut the depth map ``z`` (m; inf/NaN = background) into ``n_layers`` layers uniform in 1/z.

    Parameters
    ----------
    z : (H, W) ndarray, metres. Non-finite pixels (nothing hit) join the farthest layer.
    n_layers : int
    z_range : (near, far), optional
        Depth span of the layers; default the finite span of ``z``.
    """
    z = np.asarray(z, dtype=np.float64)
    finite = np.isfinite(z) & (z > 0)
    if z_range is None:
        if finite.any():
            z_range = (float(z[finite].min()), float(z[finite].max()))
        else:
            z_range = (1.0, 1.0)
    near, far = z_range
    if far <= near:
        far = near * (1 + 1e-6)
    inv_edges = np.linspace(1 / near, 1 / far, n_layers + 1)
    inv = np.where(finite, 1 / np.where(finite, z, 1.0), 1 / far)
    # layer j holds inv in (inv_edges[j+1], inv_edges[j]]; clamp outside the span
    idx = np.clip(np.floor((1 / near - inv) / (1 / near - 1 / far) * n_layers), 0, n_layers - 1).astype(np.int32)
    inv_mid = 0.5 * (inv_edges[:-1] + inv_edges[1:])
    return LayerPlan(edges_m=1 / inv_edges, index=idx, depths_m=1 / inv_mid)


def _dilate(box: tuple[int, int, int, int], ry: int, rx: int, shape: tuple[int, int]) -> tuple[int, int, int, int]:
    r0, r1, c0, c1 = box
    return max(r0 - ry, 0), min(r1 + ry, shape[0]), max(c0 - rx, 0), min(c1 + rx, shape[1])


def _layer_boxes(index: np.ndarray, k_layers: int) -> list[tuple[int, int, int, int] | None]:
    """Bounding box (r0, r1, c0, c1) of every layer of ``index`` (None where empty), in two passes."""
    h, w = index.shape
    rows = np.zeros((k_layers, h), bool)
    cols = np.zeros((k_layers, w), bool)
    rows[index, np.arange(h)[:, None]] = True
    cols[index, np.arange(w)[None, :]] = True
    boxes: list[tuple[int, int, int, int] | None] = []
    for k in range(k_layers):
        r = np.flatnonzero(rows[k])
        if r.size == 0:
            boxes.append(None)
            continue
        cc = np.flatnonzero(cols[k])
        boxes.append((int(r[0]), int(r[-1]) + 1, int(cc[0]), int(cc[-1]) + 1))
    return boxes


def _circular_blur(stack: np.ndarray, kernel: np.ndarray, *, workers: int | None) -> np.ndarray:
    """Circular convolution of each (fh, fw) image in ``stack`` with ``kernel`` (origin at its centre).

    Exact (equal to the linear convolution) wherever the input is correct within the kernel's reach
    of the output pixel and that reach does not wrap: the caller pads by a kernel half-size.
    """
    fh, fw = stack.shape[-2:]
    kh, kw = kernel.shape
    kp = np.zeros((fh, fw), stack.dtype)
    kp[:kh, :kw] = kernel
    kp = np.roll(kp, (-(kh // 2), -(kw // 2)), axis=(0, 1))
    f = sfft.rfft2(stack, axes=(-2, -1), workers=workers)
    f *= sfft.rfft2(kp, workers=workers)
    return sfft.irfft2(f, s=(fh, fw), axes=(-2, -1), workers=workers)


def fft_convolve_same(images: np.ndarray, kernel: np.ndarray, *, workers: int | None = None) -> np.ndarray:
    """Linear (zero-padded) convolution of each image in ``images`` (..., h, w) with ``kernel`` (kh, kw).

    The kernel's pixel ``(kh // 2, kw // 2)`` is its origin (PSFStack's optical axis): a delta at
    pixel p becomes the kernel centred on p. Returns the (..., h, w) part aligned with the input.
    """
    images = np.asarray(images)
    h, w = images.shape[-2:]
    kh, kw = kernel.shape
    fh, fw = sfft.next_fast_len(h + kh - 1, real=True), sfft.next_fast_len(w + kw - 1, real=True)
    dtype = np.float32 if images.dtype == np.float32 else np.float64
    fk = sfft.rfft2(kernel.astype(dtype), s=(fh, fw), workers=workers)
    fi = sfft.rfft2(images.astype(dtype, copy=False), s=(fh, fw), axes=(-2, -1), workers=workers)
    fi *= fk
    full = sfft.irfft2(fi, s=(fh, fw), axes=(-2, -1), workers=workers)
    ch, cw = kh // 2, kw // 2
    return full[..., ch:ch + h, cw:cw + w]


def layered_imaging(stokes: np.ndarray, z: np.ndarray, kernels: np.ndarray | PSFStack, *,
                    n_layers: int = 32, plan: LayerPlan | None = None, workers: int | None = None,
                    eps: float = 1e-4) -> np.ndarray:
    """Blur ideal Stokes images with depth-dependent PSFs, occlusion-aware (see the module notes).

    Parameters
    ----------
    stokes : (C, H, W) ndarray, radiance (any linear unit), e.g. S0, S1, S2.
    z : (H, W) ndarray, metres; non-finite = background (joins the farthest layer).
    kernels : PSFStack, or (K, kh, kw) ndarray of kernels for the layers of ``plan``
        With a stack, each layer's kernel is ``stack.kernel_at(layer depth)``.
    n_layers : int
        Layers uniform in 1/z over the finite depth span (ignored when ``plan`` is given).
    plan : LayerPlan, optional
    workers : int, optional
        ``scipy.fft`` worker threads.
    eps : float
        A layer counts only where its normalizer E_k exceeds ``eps`` (float32 FFT round-off is
        ~1e-6; where E_k is that small, the layers in front hide it anyway).

    Returns
    -------
    (C, H, W) ndarray of float32, the blurred Stokes images in the same unit.
    """
    stokes = np.asarray(stokes, dtype=np.float32)
    if stokes.ndim != 3 or stokes.shape[1:] != np.shape(z):
        raise ValueError(f"stokes must be (C, H, W) matching z {np.shape(z)}, got {stokes.shape}")
    if plan is None:
        plan = plan_layers(z, n_layers)
    k_layers = len(plan.depths_m)
    if isinstance(kernels, PSFStack):
        get = lambda k: kernels.kernel_at(float(plan.depths_m[k]))  # noqa: E731
    else:
        kern = np.asarray(kernels)
        if kern.shape[0] != k_layers:
            raise ValueError(f"need one kernel per layer ({k_layers}), got {kern.shape[0]}")
        get = lambda k: kern[k]  # noqa: E731
    c, h, w = stokes.shape
    shape = (h, w)
    out = np.zeros((c, h, w), np.float32)
    trans = np.ones((h, w), np.float32)         # product of (1 - A_j / E_j) over the layers in front
    boxes = _layer_boxes(plan.index, k_layers)
    for k in range(k_layers):                   # near to far: front-to-back compositing
        if boxes[k] is None:
            continue                            # empty layer
        kernel = np.asarray(get(k), dtype=np.float32)
        kernel = kernel / kernel.sum()
        ry, rx = kernel.shape[0] // 2 + 1, kernel.shape[1] // 2 + 1
        r_out = _dilate(boxes[k], ry, rx, shape)
        a0, a1, b0, b1 = _dilate(r_out, ry, rx, shape)
        # where the box meets the frame's edge, pad by a kernel reach so that nothing wraps around
        # (elsewhere the box's own kernel-wide rim keeps the wrap out of r_out)
        fh = sfft.next_fast_len(a1 - a0 + (ry if a0 == 0 or a1 == h else 0), real=True)
        fw = sfft.next_fast_len(b1 - b0 + (rx if b0 == 0 or b1 == w else 0), real=True)
        idx = plan.index[a0:a1, b0:b1]
        alpha = (idx == k).astype(np.float32)
        stack = np.zeros((c + 2, fh, fw), np.float32)
        stack[:c, :a1 - a0, :b1 - b0] = stokes[:, a0:a1, b0:b1] * alpha
        stack[c, :a1 - a0, :b1 - b0] = alpha
        # everything at or behind layer k (index 0 is the nearest layer)
        stack[c + 1, :a1 - a0, :b1 - b0] = idx >= k
        blurred = _circular_blur(stack, kernel, workers=workers)
        o0, o1, p0, p1 = r_out
        sl = (slice(o0 - a0, o1 - a0), slice(p0 - b0, p1 - b0))
        num = blurred[:c, sl[0], sl[1]]
        a_bl = blurred[c][sl]
        e_bl = blurred[c + 1][sl]
        good = e_bl > eps
        inv_e = np.where(good, 1.0 / np.where(good, e_bl, 1.0), 0.0).astype(np.float32)
        t = trans[o0:o1, p0:p1]
        out[:, o0:o1, p0:p1] += t * num * inv_e
        t *= np.clip(1.0 - a_bl * inv_e, 0.0, 1.0)
    return out
