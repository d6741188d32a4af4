"""Image pre-filter and 3-D image-gradient estimators (SPEC §4, §6; paper §IV).

The interaction matrix of an intensity feature needs the 3-D image gradient
∇I = (gx, gy, gz) at every ROI pixel, in grey levels per metre, in the probe frame
F_p of the current (central) image I_0. This module estimates it four ways:

- :func:`sobel_parallel` — 3×3×3 (or 5×5×5) Sobel filters on the current image and
  parallel images on each side at elevations ±dz (±2dz) (SPEC §6.1, Fig. 3);
- :func:`sobel_tilted` — the same on the tilted images of a motorized probe
  (angles ±α, ±2α about the motor axis), side samples taken at the point that
  projects orthogonally onto each pixel of I_0, gz divided by the per-row elevation
  distance d(v) = ρ(v)·tan α (*weighted*) or by one constant step (SPEC §6.3, eq. 30–31);
- :class:`OnlineGradientEstimator` — (gx, gy) from a 2-D Sobel, gz per pixel by sliding
  least squares on the image sequence and the odometry (SPEC §6.2, eq. 17–26);
- :func:`sobel_3d` — 3×3×3 Sobel on the voxel block of a matrix probe (SPEC §6.4).

Filter definition (all estimators). Along the derivative axis a central difference,
along each other axis a binomial smoothing normalised to unit sum:

====== ====================== ==========================
taps   smoothing s            derivative d (per step h)
====== ====================== ==========================
3      [1 2 1] / 4            [−1 0 1] / (2h)
5      [1 4 6 4 1] / 16       [−1 −2 0 2 1] / (8h)
====== ====================== ==========================

so the 3×3×3 filter is the paper's Sobel kernel divided by 16·2h and a linear field
gives its exact gradient. The filters output the *interior* pixels only: an input
window of (nv, nu) pixels gives (nv − 2m, nu − 2m) with m = taps // 2
(:func:`sobel_margin`); the caller renders the ROI grown by that margin
(``probe.frames(margin=m)``). Arrays are indexed [frame, v, u] (row v along y_p,
column u along x_p); images are float32 grey levels.

The pre-filter (ours, beyond the paper, SPEC §6.5) is a Gaussian low-pass of σ metres,
in-plane on rendered frames (:func:`gaussian_prefilter_images`, render the extra margin
:func:`margin_for`) or once in 3-D on the volume (:func:`gaussian_prefilter_volume`);
σ = 0 returns the input unchanged (the paper's raw intensities). :class:`CoarseToFine`
schedules a decreasing σ during a servo run.

Speed: the filters are serial numba kernels (float32, written into preallocated
outputs when ``out=`` is given). Median per call on the 2-core development machine
while other jobs ran (load 2–4), 100×150 ROI: sobel_parallel 3×152×102 0.06–0.07 ms,
sobel_tilted 3 frames 0.08–0.10 ms, 5 frames 5×5×5 0.11–0.14 ms,
OnlineGradientEstimator.update 0.07–0.11 ms, in-plane pre-filter σ = 1 mm
0.05–0.15 ms per frame (scipy.ndimage: 0.3–0.4 ms); sobel_3d 80×60×41 0.5–0.7 ms;
volume pre-filter 250×250×335 0.8–1.3 s (scipy.ndimage).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba as nb
import numpy as np
from scipy import ndimage

from sonoservo.imaging.volume import Volume

__all__ = [
    "TRUNCATE",
    "CoarseToFine",
    "OnlineGradientEstimator",
    "gaussian_prefilter_images",
    "gaussian_prefilter_volume",
    "init_motion_twist",
    "online_margin",
    "margin_for",
    "sobel_2d",
    "sobel_3d",
    "sobel_margin",
    "sobel_parallel",
    "sobel_tilted",
]

#: Gaussian pre-filter truncation, in standard deviations (kernel radius ``int(3σ/s + 0.5)`` px).
TRUNCATE = 3.0

_SMOOTH = {
    3: np.array([1.0, 2.0, 1.0], np.float32) / 4.0,
    5: np.array([1.0, 4.0, 6.0, 4.0, 1.0], np.float32) / 16.0,
}
_DERIV = {  # per unit step
    3: np.array([-1.0, 0.0, 1.0], np.float32) / 2.0,
    5: np.array([-1.0, -2.0, 0.0, 2.0, 1.0], np.float32) / 8.0,
}
# 5-tap derivative = mean of the ±1 and ±2 central differences; 3-tap = the ±1 one.
_PAIR_WEIGHTS = {3: np.array([1.0]), 5: np.array([0.5, 0.5])}


# ---------------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------------
def _pos(name, value):
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def _pixel_size(pixel_size, n=2, name="pixel_size"):
    try:
        ps = tuple(float(s) for s in pixel_size)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of {n} sizes in m, got {pixel_size!r}") from None
    if len(ps) != n:
        raise ValueError(f"{name} must have {n} values (m), got {len(ps)}: {pixel_size!r}")
    for s in ps:
        if not math.isfinite(s) or s <= 0.0:
            raise ValueError(f"{name} values must be finite and > 0 m, got {pixel_size!r}")
    return ps


def _taps(inplane, n_frames):
    t = n_frames if inplane is None else int(inplane)
    if t not in (3, 5):
        raise ValueError(f"inplane must be 3 or 5 taps (or None = number of frames), got {inplane!r}")
    return t


def _stack(images, name="images"):
    a = np.asarray(images)
    if a.ndim != 3 or a.shape[0] not in (3, 5):
        raise ValueError(
            f"{name} must be a (3 or 5, nv, nu) stack ordered by elevation, got shape {a.shape}")
    if a.dtype != np.float32 or not a.flags.c_contiguous:
        a = np.ascontiguousarray(a, dtype=np.float32)
    return a


def _outputs(out, shape, n=3, name="out"):
    if out is None:
        return tuple(np.empty(shape, np.float32) for _ in range(n))
    if len(out) != n:
        raise ValueError(f"{name} must be a tuple of {n} arrays ({'gx, gy, gz'[:4 * n - 2]}), "
                         f"got {len(out)}")
    for o in out:
        if (not isinstance(o, np.ndarray) or o.shape != shape or o.dtype != np.float32
                or not o.flags.c_contiguous):
            raise ValueError(
                f"{name} arrays must be C-contiguous float32 of shape {shape}, got "
                f"{getattr(o, 'shape', None)} {getattr(o, 'dtype', type(o))}")
    return tuple(out)


def sobel_margin(inplane: int = 3) -> int:
    """Pixels lost on each side by an in-plane filter of ``inplane`` taps (3 → 1, 5 → 2)."""
    return _taps(inplane, 3) // 2


# ---------------------------------------------------------------------------------
# numba kernels
# ---------------------------------------------------------------------------------
@nb.njit(cache=True, fastmath=True)
def _inplane3(Z, D, inv_sx, inv_sy, gx, gy, gz, zs, zd, ds):
    """3×3 in-plane pass: gx = [1 2 1]_v ⊗ [−1 0 1]_u (Z) / (8 sx),
    gy = [−1 0 1]_v ⊗ [1 2 1]_u (Z) / (8 sy), gz = [1 2 1]_v ⊗ [1 2 1]_u (D) / 16."""
    nv, nu = Z.shape
    cx = np.float32(0.125 * inv_sx)
    cy = np.float32(0.125 * inv_sy)
    cz = np.float32(0.0625)
    for i in range(nv - 2):
        z0 = Z[i]
        z1 = Z[i + 1]
        z2 = Z[i + 2]
        d0 = D[i]
        d1 = D[i + 1]
        d2 = D[i + 2]
        for u in range(nu):
            zs[u] = z0[u] + 2.0 * z1[u] + z2[u]
            zd[u] = z2[u] - z0[u]
            ds[u] = d0[u] + 2.0 * d1[u] + d2[u]
        ox = gx[i]
        oy = gy[i]
        oz = gz[i]
        for k in range(nu - 2):
            ox[k] = cx * (zs[k + 2] - zs[k])
            oy[k] = cy * (zd[k] + 2.0 * zd[k + 1] + zd[k + 2])
            oz[k] = cz * (ds[k] + 2.0 * ds[k + 1] + ds[k + 2])


@nb.njit(cache=True, fastmath=True)
def _inplane5(Z, D, inv_sx, inv_sy, gx, gy, gz, zs, zd, ds):
    """5×5 in-plane pass: smoothing [1 4 6 4 1]/16, derivative [−1 −2 0 2 1]/(8 s)."""
    nv, nu = Z.shape
    cx = np.float32(inv_sx / 128.0)
    cy = np.float32(inv_sy / 128.0)
    cz = np.float32(1.0 / 256.0)
    for i in range(nv - 4):
        z0 = Z[i]
        z1 = Z[i + 1]
        z2 = Z[i + 2]
        z3 = Z[i + 3]
        z4 = Z[i + 4]
        d0 = D[i]
        d1 = D[i + 1]
        d2 = D[i + 2]
        d3 = D[i + 3]
        d4 = D[i + 4]
        for u in range(nu):
            zs[u] = z0[u] + 4.0 * (z1[u] + z3[u]) + 6.0 * z2[u] + z4[u]
            zd[u] = (z4[u] - z0[u]) + 2.0 * (z3[u] - z1[u])
            ds[u] = d0[u] + 4.0 * (d1[u] + d3[u]) + 6.0 * d2[u] + d4[u]
        ox = gx[i]
        oy = gy[i]
        oz = gz[i]
        for k in range(nu - 4):
            ox[k] = cx * ((zs[k + 4] - zs[k]) + 2.0 * (zs[k + 3] - zs[k + 1]))
            oy[k] = cy * (zd[k] + 4.0 * (zd[k + 1] + zd[k + 3]) + 6.0 * zd[k + 2] + zd[k + 4])
            oz[k] = cz * (ds[k] + 4.0 * (ds[k + 1] + ds[k + 3]) + 6.0 * ds[k + 2] + ds[k + 4])


@nb.njit(cache=True, fastmath=True)
def _inplane(Z, D, taps, inv_sx, inv_sy, gx, gy, gz, zs, zd, ds):
    if taps == 3:
        _inplane3(Z, D, inv_sx, inv_sy, gx, gy, gz, zs, zd, ds)
    else:
        _inplane5(Z, D, inv_sx, inv_sy, gx, gy, gz, zs, zd, ds)


@nb.njit(cache=True, fastmath=True)
def _stack_kernel(images, tilted, rho, sec_m1, zcoef, per_row, pair_w, cz, taps,
                  inv_sx, inv_sy, gx, gy, gz):
    """Gradient of a stack of F = 2c+1 frames ordered by elevation.

    Frame f's sample aligned with window row v is read at fractional row
    v + ρ(v)·sec_m1[f]/s_y (linear interpolation along v, extrapolated past the last
    row), at elevation z_f = ρ(v)·zcoef[f] (per_row) or zcoef[f]. Z = Σ cz_f S_f is the
    elevation-smoothed plane, D = Σ_k pair_w[k] (S_{c+k} − S_{c−k}) / (z_{c+k} − z_{c−k})
    the elevation derivative (grey/m); then the separable in-plane pass.
    """
    F, nv, nu = images.shape
    c = F // 2
    Z = np.empty((nv, nu), np.float32)
    D = np.empty((nv, nu), np.float32)
    cd = np.empty(F, np.float32)
    zf = np.empty(F, np.float64)
    idx = np.empty(F, np.int64)
    wt = np.empty(F, np.float32)
    for v in range(nv):
        r = rho[v] if tilted else 0.0
        for f in range(F):
            vf = v + r * sec_m1[f] * inv_sy
            a = max(min(math.floor(vf), nv - 2), 0)
            idx[f] = a
            wt[f] = vf - a
            zf[f] = r * zcoef[f] if per_row else zcoef[f]
        cd[c] = 0.0
        for k in range(1, c + 1):
            g = pair_w[k - 1] / (zf[c + k] - zf[c - k])
            cd[c + k] = g
            cd[c - k] = -g
        zrow = Z[v]
        drow = D[v]
        for u in range(nu):
            zrow[u] = 0.0
            drow[u] = 0.0
        for f in range(F):
            a = idx[f]
            w1 = wt[f]
            w0 = 1.0 - w1
            c1 = cz[f]
            c2 = cd[f]
            r0 = images[f, a]
            r1 = images[f, a + 1]
            if w1 == 0.0:
                for u in range(nu):
                    sv = r0[u]
                    zrow[u] += c1 * sv
                    drow[u] += c2 * sv
            else:
                for u in range(nu):
                    sv = w0 * r0[u] + w1 * r1[u]
                    zrow[u] += c1 * sv
                    drow[u] += c2 * sv
    zs = np.empty(nu, np.float32)
    zd = np.empty(nu, np.float32)
    ds = np.empty(nu, np.float32)
    _inplane(Z, D, taps, inv_sx, inv_sy, gx, gy, gz, zs, zd, ds)


@nb.njit(cache=True, fastmath=True)
def _block_kernel(block, taps, s, d, inv_sx, inv_sy, inv_sz, gx, gy, gz):
    """3-D Sobel of a voxel block (nw, nv, nu): interior (nw−2m, nv−2m, nu−2m).

    Serial: a prange version was 1.4× faster (0.34 vs 0.49 ms) on 2 cores with one
    to spare, but 15.7 ms (median) when the cores were oversubscribed.
    """
    nw, nv, nu = block.shape
    m = taps // 2
    Z = np.empty((nv, nu), np.float32)
    D = np.empty((nv, nu), np.float32)
    zs = np.empty(nu, np.float32)
    zd = np.empty(nu, np.float32)
    ds = np.empty(nu, np.float32)
    for w in range(nw - 2 * m):
        Z[:] = 0.0
        D[:] = 0.0
        for j in range(taps):
            sj = s[j]
            dj = np.float32(d[j] * inv_sz)
            for v in range(nv):
                brow = block[w + j, v]
                zrow = Z[v]
                drow = D[v]
                for u in range(nu):
                    bb = brow[u]
                    zrow[u] += sj * bb
                    drow[u] += dj * bb
        _inplane(Z, D, taps, inv_sx, inv_sy, gx[w], gy[w], gz[w], zs, zd, ds)


@nb.njit(cache=True, fastmath=True)
def _sobel2d_kernel(img, inv_sx, inv_sy, gx, gy):
    nv, nu = img.shape
    ax = 0.125 * inv_sx
    ay = 0.125 * inv_sy
    for i in range(nv - 2):
        for k in range(nu - 2):
            gx[i, k] = ax * ((img[i, k + 2] - img[i, k]) + 2.0 * (img[i + 1, k + 2] - img[i + 1, k])
                             + (img[i + 2, k + 2] - img[i + 2, k]))
            gy[i, k] = ay * ((img[i + 2, k] - img[i, k]) + 2.0 * (img[i + 2, k + 1] - img[i, k + 1])
                             + (img[i + 2, k + 2] - img[i, k + 2]))


@nb.njit(cache=True, fastmath=True)
def _online_kernel(img, x, y, M, has_prev, c1, c0, inv_sx, inv_sy, I0, gx, gy, Fb, Yb, slot,
                   bw, eps, theta, upd):
    """One step of the on-line estimator (see OnlineGradientEstimator.update).

    In-plane gradient used in Y: c1·g(k+1) + c0·g(k). Row-wise passes so that the
    inner loops vectorise.
    """
    nv, nu = x.shape
    n_ls = Fb.shape[0]
    ax = np.float32(0.125 * inv_sx)
    ay = np.float32(0.125 * inv_sy)
    m00 = np.float32(M[0, 0] - 1.0)
    m01 = np.float32(M[0, 1])
    m03 = np.float32(M[0, 3])
    m10 = np.float32(M[1, 0])
    m11 = np.float32(M[1, 1] - 1.0)
    m13 = np.float32(M[1, 3])
    m20 = np.float32(M[2, 0])
    m21 = np.float32(M[2, 1])
    m23 = np.float32(M[2, 3])
    c1 = np.float32(c1)
    c0 = np.float32(c0)
    eps = np.float32(eps)
    g1x = np.empty(nu, np.float32)
    g1y = np.empty(nu, np.float32)
    R = np.empty(nu, np.float32)
    Q = np.empty(nu, np.float32)
    for i in range(nv):
        for k in range(nu):
            g1x[k] = ax * ((img[i, k + 2] - img[i, k]) + 2.0 * (img[i + 1, k + 2] - img[i + 1, k])
                           + (img[i + 2, k + 2] - img[i + 2, k]))
            g1y[k] = ay * ((img[i + 2, k] - img[i, k]) + 2.0 * (img[i + 2, k + 1] - img[i, k + 1])
                           + (img[i + 2, k + 2] - img[i, k + 2]))
        if has_prev:
            for k in range(nu):
                xx = x[i, k]
                yy = y[i, k]
                ddx = m00 * xx + m01 * yy + m03
                ddy = m10 * xx + m11 * yy + m13
                gxm = c1 * g1x[k] + c0 * gx[i, k]
                gym = c1 * g1y[k] + c0 * gy[i, k]
                Fb[slot, i, k] = m20 * xx + m21 * yy + m23
                Yb[slot, i, k] = img[i + 1, k + 1] - I0[i, k] - gxm * ddx - gym * ddy
            for k in range(nu):
                R[k] = 0.0
                Q[k] = 0.0
            for l in range(n_ls):
                w = np.float32(bw[l])
                for k in range(nu):
                    fl = Fb[l, i, k]
                    R[k] += w * fl * fl
                    Q[k] += w * fl * Yb[l, i, k]
            for k in range(nu):
                ok = R[k] > eps
                upd[i, k] = ok
                theta[i, k] = Q[k] / R[k] if ok else theta[i, k]
        for k in range(nu):
            I0[i, k] = img[i + 1, k + 1]
            gx[i, k] = g1x[k]
            gy[i, k] = g1y[k]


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


# ---------------------------------------------------------------------------------
# public filters
# ---------------------------------------------------------------------------------
def sobel_2d(image, pixel_size, out=None):
    """2-D Sobel gradient (gx, gy) of one image, grey levels per metre, interior pixels.

    Parameters
    ----------
    image : float32 (nv, nu) — the ROI grown by a 1-pixel margin.
    pixel_size : (sx, sy) in m.
    out : optional (gx, gy), C-contiguous float32 (nv − 2, nu − 2), written in place.

    Returns (gx, gy), each (nv − 2, nu − 2): ([1 2 1]/4 smoothing) ⊗ ([−1 0 1]/2s).
    """
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 3:
        raise ValueError(f"image must be 2-D with at least 3×3 pixels, got shape {img.shape}")
    if img.dtype != np.float32 or not img.flags.c_contiguous:
        img = np.ascontiguousarray(img, dtype=np.float32)
    sx, sy = _pixel_size(pixel_size)
    shape = (img.shape[0] - 2, img.shape[1] - 2)
    out = _outputs(out, shape, 2)
    _sobel2d_kernel(img, 1.0 / sx, 1.0 / sy, out[0], out[1])
    return out


@lru_cache(maxsize=64)
def _parallel_coefs(F, dz):
    c = F // 2
    return np.zeros(F), np.arange(-c, c + 1, dtype=np.float64) * dz


_EMPTY = np.zeros(1)


def _stack_args(images, inplane, pixel_size):
    """The checked (F, nv, nu) float32 stack, in-plane taps, margin m = taps // 2 and (sx, sy)."""
    imgs = _stack(images)
    F, nv, nu = imgs.shape
    taps = _taps(inplane, F)
    m = taps // 2
    if nv < 2 * m + 1 or nu < 2 * m + 1:
        raise ValueError(f"images of {nv}×{nu} px are too small for {taps}-tap filters")
    return imgs, taps, m, _pixel_size(pixel_size)


def sobel_parallel(images, pixel_size, dz, inplane=None, out=None):
    """3-D gradient from parallel images (SPEC §6.1): 3×3×3 or 5×5×5 Sobel filters.

    Parameters
    ----------
    images : float32 (F, nv, nu), F = 3 (elevations −dz, 0, +dz) or 5 (−2dz … +2dz),
        each the ROI grown by the filter margin; the central one is the current image.
    pixel_size : (sx, sy) in m.
    dz : elevation step between consecutive images, m (> 0).
    inplane : in-plane taps, 3 or 5; None → F (3×3×3 for 3 images, 5×5×5 for 5).
        The margin lost on each side is ``inplane // 2``; along z a 5-image stack
        uses the 5-tap filters whatever ``inplane`` is.
    out : optional (gx, gy, gz) C-contiguous float32 of the output shape.

    Returns
    -------
    (gx, gy, gz) : float32, each (nv − 2m, nu − 2m), grey levels per metre in the
    frame of the central image, m = inplane // 2.
    """
    imgs, taps, m, (sx, sy) = _stack_args(images, inplane, pixel_size)
    F, nv, nu = imgs.shape
    dz = _pos("dz", dz)
    shape = (nv - 2 * m, nu - 2 * m)
    gx, gy, gz = _outputs(out, shape)
    sec_m1, zc = _parallel_coefs(F, dz)
    _stack_kernel(imgs, False, _EMPTY, sec_m1, zc, False, _PAIR_WEIGHTS[F], _SMOOTH[F],
                  taps, 1.0 / sx, 1.0 / sy, gx, gy, gz)
    return gx, gy, gz


@lru_cache(maxsize=64)
def _tilt_coefs(F, alpha):
    c = F // 2
    a = alpha * np.arange(-c, c + 1, dtype=np.float64)
    return 1.0 / np.cos(a) - 1.0, np.tan(a)


def sobel_tilted(images, pixel_size, rho, alpha, weighted=True, step=None, inplane=None,
                 out=None):
    """3-D gradient from the tilted images of a motorized probe (SPEC §6.3, eq. 30–31).

    Parameters
    ----------
    images : float32 (F, nv, nu), F = 3 (tilt −α, 0, +α) or 5 (−2α, −α, 0, α, 2α),
        as rendered from ``MotorizedProbe.frames(margin=m)``: every frame covers the
        same window rows/columns (the ROI grown by m = inplane // 2), the central one is I_0.
    pixel_size : (sx, sy) in m.
    rho : float (nv,) — radius (m, > 0) from the motor axis of each window row v,
        ``probe.rho(frames.v_lo + np.arange(nv))``; it must grow by s_y per row.
    alpha : motor step α in rad (> 0).
    weighted : True — divide the elevation differences by the per-row distance
        d_k(v) = ρ(v)·tan(kα) (the paper's weighted filters); False — by the constant
        k·``step`` (non-weighted filters).
    step : constant elevation step (m) of the non-weighted filters; None → ρ of the
        window's centre row × tan α (the image centre row for a centred ROI).
    inplane : in-plane taps, 3 or 5; None → F (3×3×3 for 3 frames, 5×5×5 for 5).
    out : optional (gx, gy, gz) C-contiguous float32 of the output shape.

    The sample of frame I_a aligned with pixel P(u, v) of I_0 is the point of I_a that
    projects orthogonally onto P: same column u, radius ρ(v)/cos a, i.e. the fractional
    row v + ρ(v)(1/cos a − 1)/s_y of the tilted image, read by linear interpolation
    along v (extrapolated from the last two rows when it falls past the window, at
    most ρ(1/cos 2α − 1)/s_y rows, about 0.3 px for the paper's probe). Its elevation
    above P is ρ(v)·tan a. The 3-D filter is then the Sobel filter of
    :func:`sobel_parallel` on the aligned stack; (gx, gy) smooth over the aligned side
    samples (their tilt terms cancel between ±a).

    Returns
    -------
    (gx, gy, gz) : float32, each (nv − 2m, nu − 2m), grey levels per metre in the
    probe frame of I_0.
    """
    imgs, taps, m, (sx, sy) = _stack_args(images, inplane, pixel_size)
    F, nv, nu = imgs.shape
    alpha = _pos("alpha", alpha)
    if alpha >= math.radians(20.0):
        raise ValueError(f"alpha must be in (0°, 20°), got {math.degrees(alpha):.3g}°")
    rho = np.asarray(rho, dtype=np.float64)
    if rho.shape != (nv,):
        raise ValueError(f"rho must have one radius per window row, shape ({nv},), got {rho.shape}")
    if not (rho[0] > 0.0) or not math.isfinite(rho[0]):
        raise ValueError(f"rho must be > 0 m (radius from the motor axis), got rho[0] = {rho[0]!r}")
    span = rho[-1] - rho[0]
    if not abs(span - (nv - 1) * sy) <= 1e-6 * max(abs(span), (nv - 1) * sy):
        raise ValueError(
            f"rho must grow by s_y = {sy} m per row (rho = probe.rho(v_lo + arange(nv))); "
            f"it spans {span} m over {nv} rows")
    sec_m1, tans = _tilt_coefs(F, alpha)
    if weighted:
        if step is not None:
            raise ValueError("step is only used by the non-weighted filters (weighted=False)")
        zc, per_row = tans, True
    else:
        if step is None:
            step = 0.5 * (rho[(nv - 1) // 2] + rho[nv // 2]) * math.tan(alpha)
        step = _pos("step", step)
        zc, per_row = _parallel_coefs(F, step)[1], False
    shape = (nv - 2 * m, nu - 2 * m)
    gx, gy, gz = _outputs(out, shape)
    _stack_kernel(imgs, True, rho, sec_m1, zc, per_row, _PAIR_WEIGHTS[F], _SMOOTH[F],
                  taps, 1.0 / sx, 1.0 / sy, gx, gy, gz)
    return gx, gy, gz


def sobel_3d(block, voxel_size, inplane=3, out=None):
    """3-D Sobel gradient of a matrix-probe voxel block (SPEC §6.4).

    Parameters
    ----------
    block : float32 (nw, nv, nu) — voxels [w, v, u] (elevation, row, column), the block
        grown by a margin m = inplane // 2 on every side (``MatrixProbe.frames(margin=m)``).
    voxel_size : (sx, sy, sz) in m.
    inplane : 3 (3×3×3 Sobel, default) or 5 (5×5×5).
    out : optional (gx, gy, gz) C-contiguous float32 of the output shape.

    Returns (gx, gy, gz), float32, each (nw − 2m, nv − 2m, nu − 2m), grey levels per metre.
    """
    b = np.asarray(block)
    taps = _taps(inplane, 3)
    m = taps // 2
    if b.ndim != 3 or min(b.shape) < 2 * m + 1:
        raise ValueError(f"block must be 3-D with at least {2 * m + 1} voxels per axis, got shape {b.shape}")
    if b.dtype != np.float32 or not b.flags.c_contiguous:
        b = np.ascontiguousarray(b, dtype=np.float32)
    sx, sy, sz = _pixel_size(voxel_size, 3, "voxel_size")
    shape = tuple(n - 2 * m for n in b.shape)
    gx, gy, gz = _outputs(out, shape)
    _block_kernel(b, taps, _SMOOTH[taps], _DERIV[taps], 1.0 / sx, 1.0 / sy, 1.0 / sz, gx, gy, gz)
    return gx, gy, gz


# ---------------------------------------------------------------------------------
# on-line estimation of gz (SPEC §6.2)
# ---------------------------------------------------------------------------------
_MODES = {"mean": (0.5, 0.5), "current": (1.0, 0.0), "previous": (0.0, 1.0)}


class OnlineGradientEstimator:
    """Per-pixel on-line estimate of the out-of-plane gradient gz (SPEC §6.2, eq. 17–26).

    Parameters
    ----------
    x, y : float (nv, nu) — probe-frame coordinates (m) of the ROI pixels
        (``probe.roi_xy()``; see :meth:`from_probe`).
    pixel_size : (sx, sy) in m.
    n_ls : sliding-window length N_LS (≥ 1; paper 3).
    beta : forgetting factor β in (0, 1] (paper 0.9).
    eps : threshold ε on R_k (m²); default d0².
    d0 : minimal relevant out-of-plane distance (m); default the mean pixel size.
        Give eps or d0, not both.
    gz0 : initial gz (grey/m), scalar or (nv, nu); default 0.
    in_plane : which (gx, gy) predict the in-plane part of the intensity change:
        ``"mean"`` (default) the mean of the Sobel gradients at k and k+1 (trapezoidal,
        second-order in the displacement), ``"current"`` those at k+1 (the paper's
        choice), ``"previous"`` those at k.
    reference : ``"keyframe"`` (default, ours) or ``"previous"`` (the paper read literally).
        With ``"previous"`` each sample compares two consecutive images, so at a 25 Hz
        servo rate (0.01–0.4 mm of elevation motion per period) R_k rarely exceeds
        ε = d0² and gz stays frozen at its initial estimate. With ``"keyframe"`` the
        sample compares the current image with the image at the last update (the
        *keyframe*), using the odometry accumulated since: a sample is taken, and the
        keyframe moved to the current image, once the RMS elevation displacement z' of
        the ROI pixels since the keyframe reaches d0 ("enough out-of-plane motion
        since the last update"), or the in-plane displacement exceeds
        ``max_inplane_px`` pixels (then the keyframe is refreshed without a sample,
        since the first-order in-plane prediction would be poor).
    max_inplane_px : see ``reference``.
    track : keyframe mode only — warp the gz map and the stored samples by the in-plane
        part of each measured motion, so that they stay attached to the tissue rather
        than to the pixel (a pixel sees another physical point once the probe moves
        in-plane; without this the estimate lags by the in-plane displacement).

    Model. Between iterations k and k+1, T_k_k1 = (R, t) is the pose of the frame at
    k+1 in the frame at k (odometry). Pixel P = (x, y, 0) at k+1 sees the physical
    point P' = R·P + t of frame k, so (eq. 20–22)
    Y = I_{k+1}(P) − I_k(P) − gx (x' − x) − gy (y' − y) = gz · z',   F = z',
    and (eq. 25–26) R_k = Σ β^(k−j) F_j², Q_k = Σ β^(k−j) F_j Y_j over the last N_LS
    samples, gz = Q_k / R_k where R_k > ε, else gz is kept. The samples live in a ring
    buffer (N_LS, nv, nu) allocated once.
    """

    def __init__(self, x, y, pixel_size, n_ls=3, beta=0.9, eps=None, d0=None, gz0=0.0,
                 in_plane="mean", reference="keyframe", max_inplane_px=6.0,
                 track=True):
        if reference not in ("keyframe", "previous"):
            raise ValueError(f"reference must be 'keyframe' or 'previous', got {reference!r}")
        self.reference = reference
        self.max_inplane_px = float(max_inplane_px)
        #: margin (pixels) of the images to feed: 1 for the Sobel, plus the in-plane
        #: displacement the keyframe warp may need
        self.margin = online_margin(reference, self.max_inplane_px)
        self.track = bool(track) and reference == "keyframe"
        x = np.asarray(x, dtype=np.float32)
        y = np.asarray(y, dtype=np.float32)
        if x.ndim != 2 or x.shape != y.shape:
            raise ValueError(f"x and y must be 2-D arrays of the same shape, got {x.shape} and {y.shape}")
        self.x = np.ascontiguousarray(x)
        self.y = np.ascontiguousarray(y)
        self.shape = x.shape
        self.pixel_size = _pixel_size(pixel_size)
        if int(n_ls) != n_ls or n_ls < 1:
            raise ValueError(f"n_ls must be an integer ≥ 1, got {n_ls!r}")
        self.n_ls = int(n_ls)
        beta = float(beta)
        if not (0.0 < beta <= 1.0):
            raise ValueError(f"beta must be in (0, 1], got {beta!r}")
        self.beta = beta
        if eps is not None and d0 is not None:
            raise ValueError("give either eps or d0, not both")
        if eps is None:
            d0 = float(np.mean(self.pixel_size)) if d0 is None else _pos("d0", d0)
            eps = d0 * d0
        else:
            eps = float(eps)
            if not math.isfinite(eps) or eps < 0:
                raise ValueError(f"eps must be a finite number ≥ 0 (m²), got {eps!r}")
        self.eps = eps
        if in_plane not in _MODES:
            raise ValueError(f"in_plane must be one of {sorted(_MODES)}, got {in_plane!r}")
        self.in_plane = in_plane
        gz0 = np.asarray(gz0, dtype=np.float32)
        if gz0.shape not in ((), self.shape) or not np.all(np.isfinite(gz0)):
            raise ValueError(f"gz0 must be a finite scalar or an array of shape {self.shape}")
        self._gz0 = gz0
        # weights β^(age) of ring slot l when the newest sample is in slot s: row s
        ages = (np.arange(self.n_ls)[:, None] - np.arange(self.n_ls)[None, :]) % self.n_ls
        self._bw = beta ** ages.astype(np.float64)
        nv, nu = self.shape
        self._I0 = np.zeros((nv, nu), np.float32)
        self._gx = np.zeros((nv, nu), np.float32)
        self._gy = np.zeros((nv, nu), np.float32)
        self._upd = np.zeros((nv, nu), np.bool_)
        # one array holding θ and the ring samples, warped together (track=True)
        self._maps = np.zeros((1 + 2 * self.n_ls, nv, nu), np.float32)
        self._wtmp = np.empty_like(self._maps)
        self._gz = self._maps[0]
        self._F = self._maps[1:1 + self.n_ls]
        self._Y = self._maps[1 + self.n_ls:]
        self._cgx = np.zeros((nv, nu), np.float32)
        self._cgy = np.zeros((nv, nu), np.float32)
        self.d0 = math.sqrt(self.eps)
        # corners/RMS helpers for the keyframe test: moments of the pixel coordinates
        xx = self.x.astype(np.float64)
        yy = self.y.astype(np.float64)
        self._mom = np.array([np.mean(xx * xx), np.mean(yy * yy), np.mean(xx * yy), np.mean(xx), np.mean(yy)])
        self._xy_max = float(np.max(np.abs(xx))), float(np.max(np.abs(yy)))
        self.reset()

    @classmethod
    def from_probe(cls, probe, **kwargs) -> OnlineGradientEstimator:
        """Estimator for the ROI of a :class:`~sonoservo.imaging.probes.Probe2D` (its pixel x, y)."""
        x, y = probe.roi_xy()
        return cls(x, y, probe.pixel_size, **kwargs)

    def reset(self) -> None:
        """Forget every sample and the previous image; gz back to gz0."""
        self._F.fill(0.0)
        self._Y.fill(0.0)
        self._gz[...] = self._gz0
        self._upd.fill(False)
        self._slot = -1
        self._has_prev = False
        self.n_images = 0
        self._M_acc = np.eye(4)
        self.n_samples = 0

    @property
    def gz(self) -> np.ndarray:
        """Current gz estimate (nv, nu), grey/m (internal array: copy to keep)."""
        return self._gz

    @property
    def gx(self) -> np.ndarray:
        """Sobel gx of the last image (nv, nu), grey/m (internal array)."""
        return self._gx if self.reference == "previous" else self._cgx

    @property
    def gy(self) -> np.ndarray:
        """Sobel gy of the last image (nv, nu), grey/m (internal array)."""
        return self._gy if self.reference == "previous" else self._cgy

    def _rms_z(self, M) -> float:
        """RMS over the ROI of z' = m20 x + m21 y + m23 (m)."""
        a, b, c = M[2, 0], M[2, 1], M[2, 3]
        mxx, myy, mxy, mx, my = self._mom
        v = a * a * mxx + b * b * myy + 2 * a * b * mxy + 2 * a * c * mx + 2 * b * c * my + c * c
        return math.sqrt(max(v, 0.0))

    def _max_inplane(self, M) -> float:
        """Largest in-plane displacement (m) of an ROI corner."""
        xm, ym = self._xy_max
        best = 0.0
        for sx_ in (-xm, xm):
            for sy_ in (-ym, ym):
                dx = (M[0, 0] - 1) * sx_ + M[0, 1] * sy_ + M[0, 3]
                dy = M[1, 0] * sx_ + (M[1, 1] - 1) * sy_ + M[1, 3]
                best = max(best, math.hypot(dx, dy))
        return best

    @property
    def updated(self) -> np.ndarray:
        """Boolean (nv, nu): pixels whose gz was re-estimated (R > ε) at the last update."""
        return self._upd

    def update(self, image, T_k_k1=None):
        """Feed the image at iteration k+1 and the motion since the previous image.

        Parameters
        ----------
        image : float32 (nv + 2, nu + 2) — the ROI grown by a 1-pixel margin.
        T_k_k1 : 4×4 pose of the frame of this image in the frame of the previous one
            (m); ignored for the first image after construction/reset (may be None).

        Returns (gx, gy, gz), each (nv, nu) grey/m: the Sobel in-plane gradient of this
        image and the current gz estimate. They are the estimator's internal arrays,
        overwritten by the next update: copy them to keep them.
        """
        img = np.asarray(image)
        nv, nu = self.shape
        m = self.margin
        if img.shape != (nv + 2 * m, nu + 2 * m):
            raise ValueError(
                f"image must be the ROI + {m}-pixel margin (estimator.margin), shape "
                f"{(nv + 2 * m, nu + 2 * m)}, got {img.shape}")
        if img.dtype != np.float32 or not img.flags.c_contiguous:
            img = np.ascontiguousarray(img, dtype=np.float32)
        if self._has_prev:
            if T_k_k1 is None:
                raise ValueError("T_k_k1 (4×4 relative pose) is required after the first image")
            M = np.asarray(T_k_k1, dtype=np.float64)
            if M.shape != (4, 4) or not np.all(np.isfinite(M)):
                raise ValueError(f"T_k_k1 must be a finite 4×4 pose, got shape {M.shape}")
            slot = (self._slot + 1) % self.n_ls
        else:
            M = np.eye(4)
            slot = max(self._slot, 0)
        sx, sy = self.pixel_size
        c1, c0 = _MODES[self.in_plane]
        if self.reference == "keyframe":
            return self._update_keyframe(img, M)
        _online_kernel(img, self.x, self.y, M, self._has_prev, c1, c0,
                       1.0 / sx, 1.0 / sy, self._I0, self._gx, self._gy, self._F, self._Y,
                       slot, self._bw[slot], self.eps, self._gz, self._upd)
        if self._has_prev:
            self._slot = slot
            self.n_samples += 1
        self._has_prev = True
        self.n_images += 1
        return self._gx, self._gy, self._gz

    def _update_keyframe(self, img, M):
        """Keyframe mode: Y = I_{k}(P) − I_key(x', y') with the keyframe image warped to the
        in-plane position (x', y') of P' = M·P (bilinear), F = z'."""
        sx, sy = self.pixel_size
        m = self.margin
        nv, nu = self.shape
        self.n_images += 1
        core = img[m - 1:m + nv + 1, m - 1:m + nu + 1]
        _sobel2d_kernel(core, 1.0 / sx, 1.0 / sy, self._cgx, self._cgy)
        self._upd.fill(False)
        if not self._has_prev:
            self._key = img.copy()
            self._has_prev = True
            self._M_acc = np.eye(4)
            return self._cgx, self._cgy, self._gz
        self._M_acc = self._M_acc @ M
        Ma = self._M_acc
        if self.track:
            # keep θ attached to the tissue: warp it by this period's in-plane motion
            _warp_maps(self._maps[:1], self.x, self.y, M, 1.0 / sx, 1.0 / sy, self._wtmp[:1])
        take = self._rms_z(Ma) >= self.d0
        refresh = take or self._max_inplane(Ma) > self.max_inplane_px * min(sx, sy)
        if refresh and self.track and self.n_samples > 0:
            # the stored samples were taken at the keyframe: bring them to this frame
            _warp_maps(self._maps[1:], self.x, self.y, Ma, 1.0 / sx, 1.0 / sy, self._wtmp[1:])
        if take and self._max_inplane(Ma) <= (m - 1.5) * min(sx, sy):
            slot = (self._slot + 1) % self.n_ls
            _keyframe_kernel(img, self._key, self.x, self.y, Ma, m, 1.0 / sx, 1.0 / sy,
                             self._F[slot], self._Y[slot])
            _ls_kernel(self._F, self._Y, self._bw[slot], self.eps, self._gz, self._upd)
            self._slot = slot
            self.n_samples += 1
        if refresh:  # the keyframe moves to this image (with or without a sample)
            self._key[...] = img
            self._M_acc = np.eye(4)
        return self._cgx, self._cgy, self._gz


@nb.njit(cache=True, fastmath=True)
def _warp_maps(maps, x, y, M, inv_sx, inv_sy, tmp):
    """maps[:, P] ← maps[:, (x', y')] (bilinear), P' = M·P; pixels mapped outside keep theirs."""
    K, nv, nu = maps.shape
    if K == 1:
        _warp_one(maps[0], x[0, 0], y[0, 0], (x[0, nu - 1] - x[0, 0]) / max(nu - 1, 1),
                  (y[nv - 1, 0] - y[0, 0]) / max(nv - 1, 1), M, inv_sx, inv_sy,
                  tmp[0])
        return
    # regular pixel grid: the source position is affine in (i, k); one position, K maps
    # the grid step from the whole span: float32 neighbours differ by ~1e-5 of a step
    dx = (x[0, nu - 1] - x[0, 0]) / max(nu - 1, 1)
    dy = (y[nv - 1, 0] - y[0, 0]) / max(nv - 1, 1)
    x00 = x[0, 0]
    y00 = y[0, 0]
    a00 = M[0, 0] * dx * inv_sx
    a01 = M[0, 1] * dy * inv_sx
    a10 = M[1, 0] * dx * inv_sy
    a11 = M[1, 1] * dy * inv_sy
    b0 = (M[0, 0] * x00 + M[0, 1] * y00 + M[0, 3] - x00) * inv_sx
    b1 = (M[1, 0] * x00 + M[1, 1] * y00 + M[1, 3] - y00) * inv_sy
    for i in range(nv):
        for k in range(nu):
            uu = b0 + a01 * i + a00 * k
            vv = b1 + a11 * i + a10 * k
            if uu < 0.0 or vv < 0.0 or uu >= nu - 1 or vv >= nv - 1:
                for c in range(K):
                    tmp[c, i, k] = maps[c, i, k]
                continue
            iu = int(uu)
            iv = int(vv)
            fu = np.float32(uu - iu)
            fv = np.float32(vv - iv)
            w00 = (1 - fu) * (1 - fv)
            w01 = fu * (1 - fv)
            w10 = (1 - fu) * fv
            w11 = fu * fv
            for c in range(K):
                tmp[c, i, k] = (w00 * maps[c, iv, iu] + w01 * maps[c, iv, iu + 1]
                                + w10 * maps[c, iv + 1, iu] + w11 * maps[c, iv + 1, iu + 1])
    maps[...] = tmp


@nb.njit(cache=True, fastmath=True)
def _warp_one(m, x00, y00, dx, dy, M, inv_sx, inv_sy, tmp):
    """One map, regular pixel grid (x = x00 + k·dx, y = y00 + i·dy): branch-free bilinear,
    source positions clamped to the grid (a pixel mapped outside takes the edge value)."""
    nv, nu = m.shape
    umax = np.float32(nu - 1.001)
    vmax = np.float32(nv - 1.001)
    a00 = np.float32(M[0, 0] * dx * inv_sx)
    a01 = np.float32(M[0, 1] * dy * inv_sx)
    a10 = np.float32(M[1, 0] * dx * inv_sy)
    a11 = np.float32(M[1, 1] * dy * inv_sy)
    b0 = (M[0, 0] * x00 + M[0, 1] * y00 + M[0, 3] - x00) * inv_sx
    b1 = (M[1, 0] * x00 + M[1, 1] * y00 + M[1, 3] - y00) * inv_sy
    for i in range(nv):
        ru = np.float32(b0 + a01 * i)
        rv = np.float32(b1 + a11 * i)
        for k in range(nu):
            uu = min(max(ru + a00 * k, np.float32(0.0)), umax)
            vv = min(max(rv + a10 * k, np.float32(0.0)), vmax)
            iu = np.int32(uu)
            iv = np.int32(vv)
            fu = uu - iu
            fv = vv - iv
            tmp[i, k] = ((1 - fv) * ((1 - fu) * m[iv, iu] + fu * m[iv, iu + 1])
                         + fv * ((1 - fu) * m[iv + 1, iu] + fu * m[iv + 1, iu + 1]))
    m[...] = tmp


@nb.njit(cache=True, fastmath=True)
def _keyframe_kernel(img, key, x, y, M, m, inv_sx, inv_sy, F, Y):
    """F = z' and Y = img(P) − key(x', y') (bilinear) for every ROI pixel P."""
    nv, nu = x.shape
    x00 = x[0, 0]
    y00 = y[0, 0]
    H, W = key.shape
    for i in range(nv):
        for k in range(nu):
            xx = x[i, k]
            yy = y[i, k]
            xp = M[0, 0] * xx + M[0, 1] * yy + M[0, 3]
            yp = M[1, 0] * xx + M[1, 1] * yy + M[1, 3]
            zp = M[2, 0] * xx + M[2, 1] * yy + M[2, 3]
            uu = (xp - x00) * inv_sx + m
            vv = (yp - y00) * inv_sy + m
            iu = int(np.floor(uu))
            iv = int(np.floor(vv))
            if iu < 0 or iv < 0 or iu >= W - 1 or iv >= H - 1:
                F[i, k] = 0.0
                Y[i, k] = 0.0
                continue
            fu = uu - iu
            fv = vv - iv
            kv = ((1 - fv) * ((1 - fu) * key[iv, iu] + fu * key[iv, iu + 1])
                  + fv * ((1 - fu) * key[iv + 1, iu] + fu * key[iv + 1, iu + 1]))
            F[i, k] = zp
            Y[i, k] = img[i + m, k + m] - kv


@nb.njit(cache=True, fastmath=True)
def _ls_kernel(Fb, Yb, bw, eps, theta, upd):
    """Sliding least squares (eq. 24–26) over the ring: θ = Q/R where R > ε."""
    n_ls, nv, nu = Fb.shape
    for i in range(nv):
        for k in range(nu):
            R = 0.0
            Q = 0.0
            for l in range(n_ls):
                f = Fb[l, i, k]
                R += bw[l] * f * f
                Q += bw[l] * f * Yb[l, i, k]
            ok = R > eps
            upd[i, k] = ok
            if ok:
                theta[i, k] = Q / R


def online_margin(reference="keyframe", max_inplane_px=6.0) -> int:
    """Image margin (pixels) the on-line estimator needs around the ROI."""
    return 1 if reference == "previous" else 2 + int(math.ceil(max_inplane_px))


def init_motion_twist(k, n_init=5, speed=0.02):
    """Open-loop initialisation of the on-line estimator (paper §V: 5 iterations).

    Returns the probe twist (vx, vy, vz, wx, wy, wz) = (0, 0, speed, 0, 0, 0) (m/s,
    probe frame) for iterations 0 ≤ k < n_init, and None afterwards (closed loop).
    For the first samples to count, the elevation step speed·dt must exceed d0 (about
    one pixel): e.g. 0.6 mm pixels at dt = 40 ms need speed ≥ 15 mm/s; the default
    20 mm/s moves 0.8 mm per iteration there.
    """
    if int(k) != k or k < 0:
        raise ValueError(f"k (iteration index) must be an integer ≥ 0, got {k!r}")
    if int(n_init) != n_init or n_init < 0:
        raise ValueError(f"n_init must be an integer ≥ 0, got {n_init!r}")
    speed = float(speed)
    if not math.isfinite(speed) or speed == 0.0:
        raise ValueError(f"speed must be a finite non-zero elevation speed (m/s), got {speed!r}")
    if k >= n_init:
        return None
    return np.array([0.0, 0.0, speed, 0.0, 0.0, 0.0])


# ---------------------------------------------------------------------------------
# Gaussian pre-filter (SPEC §6.5)
# ---------------------------------------------------------------------------------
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
    ``filter_margin`` (the derivative filter's, :func:`sobel_margin`). σ = 0 → filter_margin.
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


def gaussian_prefilter_volume(volume: Volume, sigma, truncate=TRUNCATE) -> Volume:
    """3-D Gaussian low-pass of σ m on a volume (anisotropic in voxels), once per task.

    σ may be a scalar (m) or (σx, σy, σz) in m; the standard deviation along each index
    axis is σ/spacing. Borders use mode 'nearest'. σ = 0 returns ``volume`` itself;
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
    data = ndimage.gaussian_filter(volume.data, (sd[2], sd[1], sd[0]), mode="nearest",
                                   truncate=truncate)
    return Volume(data, volume.spacing.copy(), volume.origin.copy(), volume.direction.copy(),
                  volume.source)


class CoarseToFine:
    """Coarse-to-fine schedule of the pre-filter σ during a servo run.

    Parameters
    ----------
    sigmas : non-increasing sequence of σ (m, ≥ 0), e.g. (2e-3, 1e-3, 0.5e-3).
    patience : number of consecutive updates without enough decrease before moving on.
    min_rel_decrease : an error counts as a decrease when below best·(1 − this).

    :meth:`update` takes the visual error of the current iteration (grey levels) and
    returns True when it switched to the next σ (the caller then re-filters, and
    recomputes s* and the desired-pose gradient if it uses them). The best error is
    reset at each switch since errors at different σ are not comparable.
    """

    def __init__(self, sigmas, patience=20, min_rel_decrease=0.01):
        s = np.asarray(sigmas, dtype=float).reshape(-1)
        if s.size == 0 or np.any(~np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"sigmas must be a non-empty sequence of σ ≥ 0 (m), got {sigmas!r}")
        if np.any(np.diff(s) > 0):
            raise ValueError(f"sigmas must be non-increasing (coarse to fine), got {sigmas!r}")
        if int(patience) != patience or patience < 1:
            raise ValueError(f"patience must be an integer ≥ 1, got {patience!r}")
        min_rel_decrease = float(min_rel_decrease)
        if not (0.0 <= min_rel_decrease < 1.0):
            raise ValueError(f"min_rel_decrease must be in [0, 1), got {min_rel_decrease!r}")
        self.sigmas = tuple(float(x) for x in s)
        self.patience = int(patience)
        self.min_rel_decrease = min_rel_decrease
        self.reset()

    def reset(self) -> None:
        """Back to the coarsest σ."""
        self.index = 0
        self._best = math.inf
        self._stall = 0

    @property
    def sigma(self) -> float:
        """Current σ (m)."""
        return self.sigmas[self.index]

    @property
    def at_finest(self) -> bool:
        return self.index == len(self.sigmas) - 1

    def update(self, visual_error) -> bool:
        """Record this iteration's visual error; True when the schedule moved to the next σ."""
        e = float(visual_error)
        if not math.isfinite(e) or e < 0:
            raise ValueError(f"visual_error must be a finite number ≥ 0, got {visual_error!r}")
        if e < self._best * (1.0 - self.min_rel_decrease):
            self._best = e
            self._stall = 0
            return False
        self._stall += 1
        if self._stall >= self.patience:
            return self.advance()
        return False

    def advance(self) -> bool:
        """Move to the next σ now (e.g. the coarse task converged); False at the finest."""
        if self.at_finest:
            return False
        self.index += 1
        self._best = math.inf
        self._stall = 0
        return True
