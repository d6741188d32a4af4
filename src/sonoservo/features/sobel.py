"""Derivative filters: the 3-D image gradient ∇I from Sobel filters (docs/MODEL.md §6.1, §6.3,
§6.4; paper §IV).

The interaction matrix of an intensity feature needs ∇I = (gx, gy, gz) at every ROI
pixel, in grey levels per metre, in the probe frame F_p of the current (central) image
I_0. This module estimates it by filtering:

- :func:`sobel_parallel` — 3×3×3 (or 5×5×5) Sobel filters on the current image and
  parallel images on each side at elevations ±dz (±2dz) (docs/MODEL.md §6.1, Fig. 3);
- :func:`sobel_tilted` — the same on the tilted images of a motorized probe
  (angles ±α, ±2α about the motor axis), side samples taken at the point that
  projects orthogonally onto each pixel of I_0, gz divided by the per-row elevation
  distance d(v) = ρ(v)·tan α (*weighted*) or by one constant step (docs/MODEL.md §6.3, eq. 30–31);
- :func:`sobel_3d` — 3×3×3 Sobel on the voxel block of a matrix probe (docs/MODEL.md §6.4);
- :func:`sobel_2d` — the in-plane (gx, gy) of one image, which the on-line estimator
  (:mod:`.online`) completes with a gz estimated from the motion.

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
column u along x_p); images are float32 grey levels, sizes and steps in metres.

The validation helpers (``_pos``, ``_pixel_size``) and the 2-D Sobel kernel are shared
with :mod:`.online` and :mod:`.prefilter`.

Speed: the filters are serial numba kernels (float32, written into preallocated
outputs when ``out=`` is given). Median per call on the 2-core development machine
while other jobs ran (load 2–4), 100×150 ROI: sobel_parallel 3×152×102 0.06–0.07 ms,
sobel_tilted 3 frames 0.08–0.10 ms, 5 frames 5×5×5 0.11–0.14 ms; sobel_3d 80×60×41
0.5–0.7 ms.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numba as nb
import numpy as np

__all__ = [
    "sobel_2d",
    "sobel_3d",
    "sobel_margin",
    "sobel_parallel",
    "sobel_tilted",
]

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


@nb.njit(cache=True, inline="always")
def _scratch(nv, nu):
    """Work arrays of the stack and block kernels: the elevation-smoothed plane Z and the
    elevation derivative D (nv, nu), and the three rows (3, nu) of the in-plane pass."""
    return np.empty((nv, nu), np.float32), np.empty((nv, nu), np.float32), np.empty((3, nu), np.float32)


@nb.njit(cache=True, fastmath=True)
def _inplane(Z, D, taps, inv_sx, inv_sy, gx, gy, gz, rows):
    zs, zd, ds = rows[0], rows[1], rows[2]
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
    Z, D, rows = _scratch(nv, nu)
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
    _inplane(Z, D, taps, inv_sx, inv_sy, gx, gy, gz, rows)


@nb.njit(cache=True, fastmath=True)
def _block_kernel(block, taps, s, d, inv_sx, inv_sy, inv_sz, gx, gy, gz):
    """3-D Sobel of a voxel block (nw, nv, nu): interior (nw−2m, nv−2m, nu−2m).

    Serial: a prange version was 1.4× faster (0.34 vs 0.49 ms) on 2 cores with one
    to spare, but 15.7 ms (median) when the cores were oversubscribed.
    """
    nw, nv, nu = block.shape
    m = taps // 2
    Z, D, rows = _scratch(nv, nu)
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
        _inplane(Z, D, taps, inv_sx, inv_sy, gx[w], gy[w], gz[w], rows)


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
    """3-D gradient from parallel images (docs/MODEL.md §6.1): 3×3×3 or 5×5×5 Sobel filters.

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
    """3-D gradient from the tilted images of a motorized probe (docs/MODEL.md §6.3, eq. 30–31).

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
    """3-D Sobel gradient of a matrix-probe voxel block (docs/MODEL.md §6.4).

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
