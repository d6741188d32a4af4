"""The Gaussian pre-filter (ours, beyond the paper, docs/MODEL.md §6.5).

A Gaussian low-pass of σ metres, applied either in-plane to rendered frames
(:func:`gaussian_prefilter_images`: float32 (nv, nu) or (F, nv, nu) grey levels, σ/s
pixels per axis of pixel size s in m; render the ROI grown by :func:`margin_for`
pixels so that the ROI plus the derivative filter's margin is border-free), or once in
3-D to the volume (:func:`gaussian_prefilter_volume`, σ/spacing voxels per axis). Both
truncate the kernel at :data:`TRUNCATE` standard deviations and clamp at the borders
(mode 'nearest'). σ = 0 returns the input unchanged (the paper's raw intensities).
The coarse-to-fine schedule of σ during a run is
:class:`~sonoservo.servo.schedule.CoarseToFine`.

Speed (2-core development machine, load 2–4): in-plane σ = 1 mm on a 100×150 ROI
0.05–0.15 ms per frame (a serial numba kernel; scipy.ndimage: 0.3–0.4 ms); volume
250×250×335 0.8–1.3 s (scipy.ndimage). The cost of the truncated kernel grows with σ (2.4 s at
8 mm, 4.6 s at 16 mm, 8.9 s at 32 mm on that volume), so a σ of at least
:data:`RECURSIVE_MIN_VOXELS` voxels along every axis uses SimpleITK's recursive (IIR) Gaussian
instead, whose cost does not depend on σ (0.9 s) and which differs from the truncated kernel by
less than 0.1 grey level on the phantom (it is the untruncated Gaussian).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba as nb
import numpy as np
from scipy import ndimage

from sonoservo.features.sobel import _pixel_size, _pos
from sonoservo.imaging.volume import Volume

__all__ = [
    "RECURSIVE_MIN_VOXELS",
    "TRUNCATE",
    "gaussian_prefilter_images",
    "gaussian_prefilter_volume",
    "margin_for",
]

#: Gaussian pre-filter truncation, in standard deviations (kernel radius ``int(3σ/s + 0.5)`` px).
TRUNCATE = 3.0
#: a volume σ of at least this many voxels along every axis is filtered recursively (SimpleITK)
RECURSIVE_MIN_VOXELS = 20.0


def _sigma(sigma):
    sigma = float(sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f"sigma must be a finite number ≥ 0 (m), got {sigma!r}")
    return sigma


def margin_for(sigma, pixel_size, filter_margin=1, truncate=TRUNCATE) -> int:
    """Pixels to add around the ROI so that pre-filter + derivative filter are exact there.

    The Gaussian of σ m truncated at ``truncate``·σ has a radius of
    ``int(truncate·σ/s + 0.5)`` pixels along an axis of pixel size s (scipy's rule);
    the margin is the largest such radius over ``pixel_size`` (2 or 3 sizes, m) plus
    ``filter_margin`` (the derivative filter's, :func:`~.sobel.sobel_margin`). σ = 0 → filter_margin.
    """
    sigma = _sigma(sigma)
    ps = np.asarray(pixel_size, dtype=float).reshape(-1)
    if ps.size not in (2, 3) or np.any(~np.isfinite(ps)) or np.any(ps <= 0):
        raise ValueError(f"pixel_size must be 2 or 3 sizes > 0 (m), got {pixel_size!r}")
    if int(filter_margin) != filter_margin or filter_margin < 0:
        raise ValueError(f"filter_margin must be an integer ≥ 0, got {filter_margin!r}")
    if sigma == 0.0:
        return int(filter_margin)
    return int(max(int(truncate * sigma / s + 0.5) for s in ps)) + int(filter_margin)


@nb.njit(cache=True, fastmath=True)
def _gauss_stack(src, wv, wu, dst, col, acc):
    """Separable Gaussian of every frame of src (F, nv, nu), borders 'nearest' (clamped)."""
    F, nv, nu = src.shape
    rv = wv.shape[0] // 2
    ru = wu.shape[0] // 2
    for f in range(F):
        for v in range(nv):
            for k in range(nu):
                acc[k] = 0.0
            for t in range(2 * rv + 1):
                j = v + t - rv
                j = max(min(j, nv - 1), 0)
                wt = wv[t]
                row = src[f, j]
                for k in range(nu):
                    acc[k] += wt * row[k]
            for k in range(nu):
                col[ru + k] = acc[k]
            for k in range(ru):
                col[k] = acc[0]
                col[ru + nu + k] = acc[nu - 1]
            for k in range(nu):
                acc[k] = 0.0
            for t in range(2 * ru + 1):
                wt = wu[t]
                for k in range(nu):
                    acc[k] += wt * col[k + t]
            drow = dst[f, v]
            for k in range(nu):
                drow[k] = acc[k]



@lru_cache(maxsize=64)
def _gauss_weights(sd, truncate):
    """scipy.ndimage's 1-D Gaussian: radius int(truncate·sd + 0.5), unit sum."""
    r = int(truncate * sd + 0.5)
    x = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sd) ** 2)
    return (w / w.sum()).astype(np.float32)


def gaussian_prefilter_images(images, pixel_size, sigma, out=None, truncate=TRUNCATE):
    """In-plane Gaussian low-pass of σ m on each frame, borders 'nearest'.

    Parameters
    ----------
    images : (nv, nu) or (F, nv, nu) grey levels; render them with
        :func:`margin_for` extra pixels so the ROI (+ filter margin) is border-free.
    pixel_size : (sx, sy) in m; σ/s is the standard deviation in pixels per axis.
    sigma : σ in m (≥ 0). σ = 0 returns ``images`` unchanged (same object).
    out : optional C-contiguous float32 array of the input's shape to write into
        (not the input itself).
    truncate : kernel radius in σ (scipy's rule, radius ``int(truncate·σ/s + 0.5)`` px).

    Returns a float32 array of the input's shape, equal (to float32 rounding) to
    ``scipy.ndimage.gaussian_filter(images, (0, σ/sy, σ/sx), mode="nearest")``; computed
    by a separable numba kernel, about 4× faster than scipy on ROI-sized frames.
    """
    sigma = _sigma(sigma)
    if sigma == 0.0:
        return images
    a = np.asarray(images)
    if a.ndim not in (2, 3) or min(a.shape) < 1:
        raise ValueError(f"images must be (nv, nu) or (F, nv, nu), got shape {a.shape}")
    sx, sy = _pixel_size(pixel_size)
    truncate = _pos("truncate", truncate)
    if a.dtype != np.float32 or not a.flags.c_contiguous:
        a = np.ascontiguousarray(a, dtype=np.float32)
    if out is None:
        out = np.empty(a.shape, np.float32)
    elif (not isinstance(out, np.ndarray) or out.shape != a.shape or out.dtype != np.float32
          or not out.flags.c_contiguous or np.shares_memory(out, a)):
        raise ValueError(f"out must be a separate C-contiguous float32 array of shape {a.shape}")
    wv = _gauss_weights(sigma / sy, truncate)
    wu = _gauss_weights(sigma / sx, truncate)
    nu = a.shape[-1]
    ru = wu.shape[0] // 2
    a3 = a.reshape((-1,) + a.shape[-2:])
    _gauss_stack(a3, wv, wu, out.reshape(a3.shape), np.empty(nu + 2 * ru, np.float32),
                 np.empty(nu, np.float32))
    return out


def _recursive_gaussian(data: np.ndarray, sd_xyz) -> np.ndarray:
    """SimpleITK's recursive Gaussian of ``data`` [k, j, i] with σ ``sd_xyz`` voxels (x, y, z),
    borders extended by their value; float32, the threads of the process's policy."""
    import SimpleITK as sitk

    from sonoservo.threads import threads_for

    img = sitk.GetImageFromArray(np.ascontiguousarray(data, np.float32))   # spacing 1: σ in voxels
    f = sitk.SmoothingRecursiveGaussianImageFilter()
    f.SetSigma([float(x) for x in sd_xyz])
    f.SetNormalizeAcrossScale(False)
    f.SetNumberOfThreads(max(1, int(threads_for(data.size))))
    return sitk.GetArrayFromImage(f.Execute(img)).astype(np.float32, copy=False)


def gaussian_prefilter_volume(volume: Volume, sigma, truncate=TRUNCATE) -> Volume:
    """3-D Gaussian low-pass of σ m on a volume (anisotropic in voxels), once per task.

    σ may be a scalar (m) or (σx, σy, σz) in m; the standard deviation along each index
    axis is σ/spacing. Borders use mode 'nearest'. From :data:`RECURSIVE_MIN_VOXELS` voxels
    on every axis (and the default truncation) the filter is SimpleITK's recursive Gaussian
    (module docstring). σ = 0 returns ``volume`` itself;
    otherwise a new :class:`Volume` with the same spacing, origin, direction, source.
    """
    s = np.asarray(sigma, dtype=float).reshape(-1)
    if s.size == 1:
        s = np.repeat(s, 3)
    if s.size != 3 or np.any(~np.isfinite(s)) or np.any(s < 0):
        raise ValueError(f"sigma must be ≥ 0 m, a scalar or (σx, σy, σz), got {sigma!r}")
    if np.all(s == 0):
        return volume
    sd = s / volume.spacing  # (x, y, z) in voxels
    if np.min(sd) >= RECURSIVE_MIN_VOXELS and truncate == TRUNCATE:
        data = _recursive_gaussian(volume.data, sd)
    else:
        data = ndimage.gaussian_filter(volume.data, (sd[2], sd[1], sd[0]), mode="nearest",
                                       truncate=truncate)
    return Volume(data, volume.spacing.copy(), volume.origin.copy(), volume.direction.copy(),
                  volume.source)
