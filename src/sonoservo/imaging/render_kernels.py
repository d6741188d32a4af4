"""Numba kernels of the renderer (:mod:`sonoservo.imaging.render`): cubic sampling of
affine frames, with or without the exact gradient of the interpolant.

Inputs: the volume as float32 (nz, ny, nx) C-contiguous; the pose T (4, 4) and the
spacing (3,) in m; frames as float64 (F, 3) origin / du / dv in the probe frame (m);
the tap-weight polynomials W, D as float64 (4, 4) (border path) and q, qd as 16
float32 (fast path). Outputs go into preallocated float32 buffers, (F, nv, nu) for
the images and (F, nv, nu, 3) for the gradient (grey levels per metre, probe frame).
Voxel indices (i, j, k) are continuous, along (x, y, z), 0 at the first voxel centre.

Performance (numba, float32): each row of a frame is an affine line through the
volume; the columns whose whole 4×4×4 neighbourhood lies inside the grid form one
interval, computed per row. Those columns take two passes with no clamping and no
bounds logic: one that LLVM vectorises (tap weights and neighbourhood offsets into a
scratch), and one that sums the neighbourhoods, four samples at a time, with 16
four-float row loads each (:func:`~sonoservo.imaging.render_ir.cubic_rows_x4`, an
LLVM-IR intrinsic: the four x taps of a row are contiguous, where LLVM's own
vectorisation gathers all 64 taps one by one). The few columns near or beyond the
border take a scalar path with clamping. Rows, in blocks of 8, are dealt round-robin
to the numba threads. The gradient kernel is one LLVM-vectorised (gather) loop over
the interior columns plus the same border path. ``sonoservo bench`` prints the
timings.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from sonoservo.imaging.render_ir import cubic_rows, cubic_rows_x4

__all__ = ["EDGE_TOL", "index_frames", "render_grad_kernel", "render_kernel"]

#: a point within this distance (voxels) beyond the first/last voxel centre still counts as inside
EDGE_TOL = 1e-4

# margin (voxels) that keeps the vectorised path away from the border under float32 rounding
_FAST_EPS = 1e-3


# --------------------------------------------------------------------------------------
# numba helpers
# --------------------------------------------------------------------------------------

@nb.njit(inline="always", fastmath=True)
def _poly4(q, t):
    """The four tap weights (q: 16 coefficients, tap-major) at t."""
    return (((q[3] * t + q[2]) * t + q[1]) * t + q[0],
            ((q[7] * t + q[6]) * t + q[5]) * t + q[4],
            ((q[11] * t + q[10]) * t + q[9]) * t + q[8],
            ((q[15] * t + q[14]) * t + q[13]) * t + q[12])


@nb.njit(inline="always", fastmath=True)
def _row4d(flat, p, a0, a1, a2, a3, d0, d1, d2, d3):
    s0 = flat[p]
    s1 = flat[p + np.uint64(1)]
    s2 = flat[p + np.uint64(2)]
    s3 = flat[p + np.uint64(3)]
    return a0 * s0 + a1 * s1 + a2 * s2 + a3 * s3, d0 * s0 + d1 * s1 + d2 * s2 + d3 * s3


@nb.njit(fastmath=True, cache=True)
def _interval(b, d, lo, hi, n):
    """Columns ``[ia, ie)`` of ``0..n-1`` where ``lo <= b + u·d <= hi`` (an affine coordinate)."""
    big = 1e30
    if hi < lo:
        return 0, 0
    if d > 0.0:
        a = (lo - b) / d
        e = (hi - b) / d
    elif d < 0.0:
        a = (hi - b) / d
        e = (lo - b) / d
    elif b >= lo and b <= hi:
        a = -big
        e = big
    else:
        a = big
        e = -big
    a = min(max(a, -1.0), n + 1.0)
    e = min(max(e, -1.0), n + 1.0)
    ia = min(max(int(np.ceil(a)), 0), n)
    ie = min(int(np.floor(e)) + 1, n)
    return ia, max(ie, ia)


@nb.njit(fastmath=True, cache=True)
def _interior_span(bx, by, bz, ux, uy, uz, nx, ny, nz, nu):
    """Columns ``[ua, ue)`` of a row whose 4×4×4 neighbourhoods lie inside the grid."""
    lo = 1.0 + _FAST_EPS
    ax, ex = _interval(bx, ux, lo, nx - 2.0 - _FAST_EPS, nu)
    ay, ey = _interval(by, uy, lo, ny - 2.0 - _FAST_EPS, nu)
    az, ez = _interval(bz, uz, lo, nz - 2.0 - _FAST_EPS, nu)
    ua = max(ax, max(ay, az))
    ue = max(min(ex, min(ey, ez)), ua)
    return ua, ue


@nb.njit(fastmath=True, cache=True, inline="always")
def _row(oi, vi, ui, f, v, fast, nx, ny, nz, nu):
    """Row v of frame f: its start (bx, by, bz) and column step (ux, uy, uz) in voxel
    indices, and the interior columns [ua, ue) (none when the grid is too small)."""
    bx = oi[f, 0] + v * vi[f, 0]
    by = oi[f, 1] + v * vi[f, 1]
    bz = oi[f, 2] + v * vi[f, 2]
    ux = ui[f, 0]
    uy = ui[f, 1]
    uz = ui[f, 2]
    if fast:
        ua, ue = _interior_span(bx, by, bz, ux, uy, uz, nx, ny, nz, nu)
    else:
        ua, ue = 0, 0
    return bx, by, bz, ux, uy, uz, ua, ue


@nb.njit(fastmath=True, cache=True)
def _inside_clamped(x, n):
    """Whether index x is on the grid (within EDGE_TOL) and x clamped to [0, n-1]."""
    ok = (x >= -EDGE_TOL) and (x <= n - 1 + EDGE_TOL)
    return ok, min(max(x, 0.0), n - 1.0)


@nb.njit(fastmath=True, cache=True)
def _border_sample(flat, nx, ny, nz, x, y, z, W, D, grad):
    """One sample with edge clamping; (x, y, z) on the grid. Returns (value, di, dj, dk)."""
    ix = min(int(x), nx - 2)
    iy = min(int(y), ny - 2)
    iz = min(int(z), nz - 2)
    tx = x - ix
    ty = y - iy
    tz = z - iz
    val = 0.0
    gi = 0.0
    gj = 0.0
    gk = 0.0
    for c in range(4):
        wz = ((W[c, 3] * tz + W[c, 2]) * tz + W[c, 1]) * tz + W[c, 0]
        dz = ((D[c, 3] * tz + D[c, 2]) * tz + D[c, 1]) * tz + D[c, 0]
        zz = min(max(iz - 1 + c, 0), nz - 1)
        for b in range(4):
            wy = ((W[b, 3] * ty + W[b, 2]) * ty + W[b, 1]) * ty + W[b, 0]
            dy = ((D[b, 3] * ty + D[b, 2]) * ty + D[b, 1]) * ty + D[b, 0]
            p = (zz * ny + min(max(iy - 1 + b, 0), ny - 1)) * nx
            r = 0.0
            rd = 0.0
            for a in range(4):
                wx = ((W[a, 3] * tx + W[a, 2]) * tx + W[a, 1]) * tx + W[a, 0]
                s = flat[p + min(max(ix - 1 + a, 0), nx - 1)]
                r += wx * s
                if grad:
                    rd += (((D[a, 3] * tx + D[a, 2]) * tx + D[a, 1]) * tx + D[a, 0]) * s
            val += wz * wy * r
            if grad:
                gi += wz * wy * rd
                gj += wz * dy * r
                gk += dz * wy * r
    return val, gi, gj, gk


@nb.njit(fastmath=True, cache=True)
def _border_span(flat, nx, ny, nz, bx, by, bz, ux, uy, uz, u0, u1, W, D, out, base):
    """Scalar path for columns [u0, u1) of a row: clamping at the border, 0 outside.

    Returns the number of samples outside.
    """
    cnt = 0
    for u in range(u0, u1):
        okx, x = _inside_clamped(bx + u * ux, nx)
        oky, y = _inside_clamped(by + u * uy, ny)
        okz, z = _inside_clamped(bz + u * uz, nz)
        if okx and oky and okz:
            val, _, _, _ = _border_sample(flat, nx, ny, nz, x, y, z, W, D, False)
            out[base + u] = val
        else:
            out[base + u] = 0.0
            cnt += 1
    return cnt


@nb.njit(fastmath=True, cache=True)
def _border_span_grad(flat, nx, ny, nz, bx, by, bz, ux, uy, uz, u0, u1, W, D, M, out, grad, base):
    """:func:`_border_span` with the gradient ``M @ (dI/di, dI/dj, dI/dk)`` into grad (3 per sample)."""
    cnt = 0
    for u in range(u0, u1):
        okx, x = _inside_clamped(bx + u * ux, nx)
        oky, y = _inside_clamped(by + u * uy, ny)
        okz, z = _inside_clamped(bz + u * uz, nz)
        g = 3 * (base + u)
        if okx and oky and okz:
            val, gi, gj, gk = _border_sample(flat, nx, ny, nz, x, y, z, W, D, True)
            out[base + u] = val
            grad[g] = M[0, 0] * gi + M[0, 1] * gj + M[0, 2] * gk
            grad[g + 1] = M[1, 0] * gi + M[1, 1] * gj + M[1, 2] * gk
            grad[g + 2] = M[2, 0] * gi + M[2, 1] * gj + M[2, 2] * gk
        else:
            out[base + u] = 0.0
            grad[g] = 0.0
            grad[g + 1] = 0.0
            grad[g + 2] = 0.0
            cnt += 1
    return cnt


# --------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------

@nb.njit(fastmath=False, cache=True)
def index_frames(T, spacing, nx, ny, nz, origin, du, dv):
    """Frames (probe frame, m) → voxel-index frames: G[0] origin, G[1] du, G[2] dv, each (F, 3).

    Same map as :func:`~sonoservo.imaging.render.frames_to_index`; ok is False if any input is non-finite.
    """
    F = origin.shape[0]
    G = np.empty((3, F, 3))
    c = ((nx - 1) / 2.0, (ny - 1) / 2.0, (nz - 1) / 2.0)
    ok = True
    for a in range(4):
        for b in range(4):
            ok = ok and np.isfinite(T[a, b])
    for f in range(F):
        for a in range(3):
            so = T[a, 3]
            su = 0.0
            sv = 0.0
            for b in range(3):
                so += T[a, b] * origin[f, b]
                su += T[a, b] * du[f, b]
                sv += T[a, b] * dv[f, b]
            G[0, f, a] = so / spacing[a] + c[a]
            G[1, f, a] = su / spacing[a]
            G[2, f, a] = sv / spacing[a]
            ok = ok and np.isfinite(G[0, f, a]) and np.isfinite(G[1, f, a]) and np.isfinite(G[2, f, a])
    return G, ok


@nb.njit(cache=True, inline="always")
def _kernel_inputs(vol, out3, T, spacing, origin, du, dv):
    """What both render kernels start from: the volume and the output flat (views), the
    voxel-index frames oi, ui, vi (F, 3) of :func:`index_frames` and its ok flag."""
    nz, ny, nx = vol.shape
    G, ok = index_frames(T, spacing, nx, ny, nz, origin, du, dv)
    return vol.reshape(vol.size), out3.reshape(out3.size), G[0], G[1], G[2], ok


_ROW_BLOCK = 8  # rows per work item; work items are dealt round-robin to the chunks


@nb.njit(parallel=True, fastmath=True, boundscheck=False, error_model="numpy", cache=True)
def render_kernel(vol, T, spacing, origin, du, dv, nu, nv, W, D, q, nthreads, out3):
    """Cubic sampling of affine frames.

    vol: float32 (nz, ny, nx) C-contiguous; T: (4, 4) pose; spacing: (3,) m; origin, du,
    dv: (F, 3) frames in the probe frame (m); W, D: (4, 4) float64 weight / derivative
    polynomials (border path); q: W as 16 float32; nthreads: numba threads (sets the
    number of chunks); out3: float32 (F, nv, nu). Returns the number of samples
    outside, or -1 (nothing written) if the pose or the frames are not finite.

    Per row: pass 1 (vectorised by LLVM) computes, for the interior columns, the 12 tap
    weights and the offset of the neighbourhood's first voxel into a per-chunk scratch;
    pass 2 sums the neighbourhoods, four at a time (:func:`cubic_rows_x4`, the rest with
    :func:`cubic_rows`); border and outside columns go through :func:`_border_span`.
    """
    nz, ny, nx = vol.shape
    flat, out, oi, ui, vi, ok = _kernel_inputs(vol, out3, T, spacing, origin, du, dv)
    if not ok:
        return -1
    F = oi.shape[0]
    f32 = np.float32
    u64 = np.uint64
    sy = nx
    sz = nx * ny
    sy32 = np.int32(sy)
    sz32 = np.int32(sz)
    # int32 offsets in the scratch: larger volumes take the border path everywhere
    fast = flat.size < 2 ** 31 and min(nx, min(ny, nz)) >= 4
    one = np.int32(1)
    nxm3 = np.int32(nx - 3)
    nym3 = np.int32(ny - 3)
    nzm3 = np.int32(nz - 3)
    qq = (q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8], q[9], q[10], q[11], q[12], q[13],
          q[14], q[15])
    nrows = F * nv
    nblocks = (nrows + _ROW_BLOCK - 1) // _ROW_BLOCK
    nch = max(min(nblocks, 4 * nthreads), 1)
    n_out = 0
    for ch in nb.prange(nch):
        # scratch: 12 weight rows of nu float32, then nu int32 offsets (one allocation, so
        # that LLVM sees a single object and vectorises pass 1 without alias checks)
        wb = np.empty(13 * nu, np.float32)
        ob = wb.view(np.int32)
        m = u64(nu)
        cnt = 0
        for blk in range(ch, nblocks, nch):
            for r in range(blk * _ROW_BLOCK, min((blk + 1) * _ROW_BLOCK, nrows)):
                f = r // nv
                v = r % nv
                bx, by, bz, ux, uy, uz, ua, ue = _row(oi, vi, ui, f, v, fast, nx, ny, nz, nu)
                fbx, fby, fbz, fux, fuy, fuz = f32(bx), f32(by), f32(bz), f32(ux), f32(uy), f32(uz)
                for u in range(ua, ue):
                    fu = f32(u)
                    x = fbx + fu * fux
                    y = fby + fu * fuy
                    z = fbz + fu * fuz
                    # the span guarantees 1 <= floor <= n-3; the clamp only makes the
                    # unchecked loads of cubic_rows safe whatever the rounding
                    ix = min(max(np.int32(x), one), nxm3)
                    iy = min(max(np.int32(y), one), nym3)
                    iz = min(max(np.int32(z), one), nzm3)
                    a0, a1, a2, a3 = _poly4(qq, x - f32(ix))
                    b0, b1, b2, b3 = _poly4(qq, y - f32(iy))
                    c0, c1, c2, c3 = _poly4(qq, z - f32(iz))
                    p = u64(u)
                    wb[p] = a0
                    wb[p + m] = a1
                    wb[p + u64(2) * m] = a2
                    wb[p + u64(3) * m] = a3
                    wb[p + u64(4) * m] = b0
                    wb[p + u64(5) * m] = b1
                    wb[p + u64(6) * m] = b2
                    wb[p + u64(7) * m] = b3
                    wb[p + u64(8) * m] = c0
                    wb[p + u64(9) * m] = c1
                    wb[p + u64(10) * m] = c2
                    wb[p + u64(11) * m] = c3
                    ob[p + u64(12) * m] = np.int32((iz - 1) * sz32 + (iy - 1) * sy32 + (ix - 1))
                base = r * nu
                u4 = ua + (ue - ua) // 4 * 4
                for u in range(ua, u4, 4):
                    cubic_rows_x4(flat, wb, ob, out, u, m, sy, sz, base + u)
                for u in range(u4, ue):
                    p = u64(u)
                    out[u64(base + u)] = cubic_rows(
                        flat, ob[p + u64(12) * m], sy, sz,
                        wb[p], wb[p + m], wb[p + u64(2) * m], wb[p + u64(3) * m],
                        wb[p + u64(4) * m], wb[p + u64(5) * m], wb[p + u64(6) * m], wb[p + u64(7) * m],
                        wb[p + u64(8) * m], wb[p + u64(9) * m], wb[p + u64(10) * m], wb[p + u64(11) * m])
                cnt += _border_span(flat, nx, ny, nz, bx, by, bz, ux, uy, uz, 0, ua, W, D, out, base)
                cnt += _border_span(flat, nx, ny, nz, bx, by, bz, ux, uy, uz, ue, nu, W, D, out, base)
        n_out += cnt
    return n_out


@nb.njit(inline="always", fastmath=True)
def _plane_grad(flat, p, ky1, ky2, ky3, a0, a1, a2, a3, d0, d1, d2, d3, b0, b1, b2, b3, e0, e1, e2, e3):
    """One z-plane of the 4×4×4 neighbourhood: (Σ b·r, Σ b·r', Σ b'·r) over its 4 rows."""
    r0, s0 = _row4d(flat, p, a0, a1, a2, a3, d0, d1, d2, d3)
    r1, s1 = _row4d(flat, p + ky1, a0, a1, a2, a3, d0, d1, d2, d3)
    r2, s2 = _row4d(flat, p + ky2, a0, a1, a2, a3, d0, d1, d2, d3)
    r3, s3 = _row4d(flat, p + ky3, a0, a1, a2, a3, d0, d1, d2, d3)
    return (b0 * r0 + b1 * r1 + b2 * r2 + b3 * r3,
            b0 * s0 + b1 * s1 + b2 * s2 + b3 * s3,
            e0 * r0 + e1 * r1 + e2 * r2 + e3 * r3)


@nb.njit(parallel=True, fastmath=True, boundscheck=False, error_model="numpy", cache=True)
def render_grad_kernel(vol, T, spacing, origin, du, dv, nu, nv, W, D, q, qd, out3, grad4):
    """Value and gradient; grad4 (F, nv, nu, 3) = M @ (dI/di, dI/dj, dI/dk), M = R^T diag(1/s).

    Arguments as :func:`render_kernel`; qd: the derivative polynomials as 16 float32.
    """
    nz, ny, nx = vol.shape
    flat, out, oi, ui, vi, ok = _kernel_inputs(vol, out3, T, spacing, origin, du, dv)
    if not ok:
        return -1
    grad = grad4.reshape(grad4.size)
    M = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            M[a, b] = T[b, a] / spacing[b]
    F = oi.shape[0]
    f32 = np.float32
    u64 = np.uint64
    sy = nx
    sz = nx * ny
    ky1 = u64(sy)
    ky2 = u64(2 * sy)
    ky3 = u64(3 * sy)
    kz1 = u64(sz)
    kz2 = u64(2 * sz)
    kz3 = u64(3 * sz)
    qq = (q[0], q[1], q[2], q[3], q[4], q[5], q[6], q[7], q[8], q[9], q[10], q[11], q[12], q[13],
          q[14], q[15])
    dd = (qd[0], qd[1], qd[2], qd[3], qd[4], qd[5], qd[6], qd[7], qd[8], qd[9], qd[10], qd[11],
          qd[12], qd[13], qd[14], qd[15])
    m00, m01, m02 = f32(M[0, 0]), f32(M[0, 1]), f32(M[0, 2])
    m10, m11, m12 = f32(M[1, 0]), f32(M[1, 1]), f32(M[1, 2])
    m20, m21, m22 = f32(M[2, 0]), f32(M[2, 1]), f32(M[2, 2])
    fast = min(nx, min(ny, nz)) >= 4
    one = np.int32(1)
    nxm3 = np.int32(nx - 3)
    nym3 = np.int32(ny - 3)
    nzm3 = np.int32(nz - 3)
    n_out = 0
    for r in nb.prange(F * nv):
        f = r // nv
        v = r % nv
        bx, by, bz, ux, uy, uz, ua, ue = _row(oi, vi, ui, f, v, fast, nx, ny, nz, nu)
        fbx, fby, fbz, fux, fuy, fuz = f32(bx), f32(by), f32(bz), f32(ux), f32(uy), f32(uz)
        base = r * nu
        for u in range(ua, ue):
            fu = f32(u)
            x = fbx + fu * fux
            y = fby + fu * fuy
            z = fbz + fu * fuz
            ix = min(max(np.int32(x), one), nxm3)  # see render_kernel
            iy = min(max(np.int32(y), one), nym3)
            iz = min(max(np.int32(z), one), nzm3)
            tx = x - f32(ix)
            ty = y - f32(iy)
            tz = z - f32(iz)
            a0, a1, a2, a3 = _poly4(qq, tx)
            d0, d1, d2, d3 = _poly4(dd, tx)
            b0, b1, b2, b3 = _poly4(qq, ty)
            e0, e1, e2, e3 = _poly4(dd, ty)
            c0, c1, c2, c3 = _poly4(qq, tz)
            g0, g1, g2, g3 = _poly4(dd, tz)
            o = u64((iz - 1) * sz + (iy - 1) * sy + (ix - 1))
            s0, t0, w0 = _plane_grad(flat, o, ky1, ky2, ky3, a0, a1, a2, a3, d0, d1, d2, d3,
                                     b0, b1, b2, b3, e0, e1, e2, e3)
            s1, t1, w1 = _plane_grad(flat, o + kz1, ky1, ky2, ky3, a0, a1, a2, a3, d0, d1, d2, d3,
                                     b0, b1, b2, b3, e0, e1, e2, e3)
            s2, t2, w2 = _plane_grad(flat, o + kz2, ky1, ky2, ky3, a0, a1, a2, a3, d0, d1, d2, d3,
                                     b0, b1, b2, b3, e0, e1, e2, e3)
            s3, t3, w3 = _plane_grad(flat, o + kz3, ky1, ky2, ky3, a0, a1, a2, a3, d0, d1, d2, d3,
                                     b0, b1, b2, b3, e0, e1, e2, e3)
            gi = c0 * t0 + c1 * t1 + c2 * t2 + c3 * t3
            gj = c0 * w0 + c1 * w1 + c2 * w2 + c3 * w3
            gk = g0 * s0 + g1 * s1 + g2 * s2 + g3 * s3
            out[u64(base + u)] = c0 * s0 + c1 * s1 + c2 * s2 + c3 * s3
            g = u64(3 * (base + u))
            grad[g] = m00 * gi + m01 * gj + m02 * gk
            grad[g + u64(1)] = m10 * gi + m11 * gj + m12 * gk
            grad[g + u64(2)] = m20 * gi + m21 * gj + m22 * gk
        cnt = _border_span_grad(flat, nx, ny, nz, bx, by, bz, ux, uy, uz, 0, ua, W, D, M, out, grad, base)
        cnt += _border_span_grad(flat, nx, ny, nz, bx, by, bz, ux, uy, uz, ue, nu, W, D, M, out, grad, base)
        n_out += cnt
    return n_out

