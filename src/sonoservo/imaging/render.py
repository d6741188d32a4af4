"""Virtual-probe rendering: what a probe at a pose sees in a volume, by cubic interpolation.

One kernel serves every probe: the probe's sampling is a set of affine frames
(:class:`sonoservo.imaging.probes.Frames`), each mapped through the probe pose into
continuous voxel indices and sampled with a separable cubic kernel over the 4×4×4
neighbourhood:

- ``"catmull-rom"`` (default): cubic convolution (Keys, a = −0.5) on the raw voxels —
  interpolating, reproduces polynomials up to degree 2 exactly;
- ``"bspline"``: cubic B-spline on coefficients prefiltered once per volume
  (:func:`bspline_coefficients`, scipy's ``spline_filter``): the same values as
  ``scipy.ndimage.map_coordinates(coefficients, order=3, prefilter=False, mode="nearest")``
  (and as ``map_coordinates(order=3)`` on the raw volume away from the borders).

Points outside the grid (beyond the first/last voxel centre on any axis, by more than
``EDGE_TOL`` = 1e-4 voxel) read 0 (no echo); :attr:`Rendered.outside` is the fraction
of samples outside. Neighbours of a point inside but near the border are clamped to
the edge voxel.

The same kernel can return the exact gradient of the interpolant, expressed in the
probe frame (grey levels per metre): that is the reference ∇I for the interaction
matrix (SPEC §4) and for testing the filter-based estimators.

Performance (numba, float32): each row of a frame is an affine line through the
volume; the columns whose whole 4×4×4 neighbourhood lies inside the grid form one
interval, computed per row. Those columns take two passes with no clamping and no
bounds logic: one that LLVM vectorises (tap weights and neighbourhood offsets into a
scratch), and one that sums the neighbourhoods, four samples at a time, with 16
four-float row loads each (:func:`_cubic_rows_x4`, an LLVM-IR intrinsic: the four x
taps of a row are contiguous, where LLVM's own vectorisation gathers all 64 taps one
by one). The few columns near or beyond the border take a scalar path with clamping.
Rows, in blocks of 8, are dealt round-robin to the numba threads; outputs go into
preallocated buffers (pass ``out=``). The gradient kernel is one LLVM-vectorised
(gather) loop over the interior columns plus the same border path. ``sonoservo
bench`` prints the timings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

from sonoservo.imaging.probes import Frames
from sonoservo.imaging.volume import Volume

__all__ = ["Rendered", "render_frames", "bspline_coefficients", "frames_to_index", "INTERPOLATIONS",
           "EDGE_TOL"]

INTERPOLATIONS = {"catmull-rom": 0, "bspline": 1}

#: a point within this distance (voxels) beyond the first/last voxel centre still counts as inside
EDGE_TOL = 1e-4

# Weight polynomials of the four taps (at offsets −1, 0, 1, 2 from floor(x)) of each
# kernel: _WPOLY[kind, tap, p] is the coefficient of t**p, t = x − floor(x).
_WPOLY = np.array([
    # Catmull-Rom (Keys a = -0.5): 0.5(-t³+2t²-t), 0.5(3t³-5t²+2), 0.5(-3t³+4t²+t), 0.5(t³-t²)
    [[0.0, -0.5, 1.0, -0.5], [1.0, 0.0, -2.5, 1.5], [0.0, 0.5, 2.0, -1.5], [0.0, 0.0, -0.5, 0.5]],
    # cubic B-spline: (1-t)³/6, (3t³-6t²+4)/6, (-3t³+3t²+3t+1)/6, t³/6
    [[1 / 6, -0.5, 0.5, -1 / 6], [2 / 3, 0.0, -1.0, 0.5], [1 / 6, 0.5, 0.5, -0.5], [0.0, 0.0, 0.0, 1 / 6]],
], dtype=np.float64)
_WPOLY32 = _WPOLY.astype(np.float32)
# derivative polynomials d/dt (degree 2), padded to 4 coefficients
_DPOLY = np.zeros_like(_WPOLY)
_DPOLY[:, :, :3] = _WPOLY[:, :, 1:] * np.array([1.0, 2.0, 3.0])
_DPOLY32 = _DPOLY.astype(np.float32)

# margin (voxels) that keeps the vectorised path away from the border under float32 rounding
_FAST_EPS = 1e-3


@dataclass
class Rendered:
    """Result of a render.

    images : float32 (F, nv, nu) — grey levels, frame f, row v, column u of the window.
    outside : fraction (0..1) of the samples that fell outside the volume.
    gradient : float32 (F, nv, nu, 3) or None — ∇I in the probe frame (grey/m).
    """

    images: np.ndarray
    outside: float
    gradient: np.ndarray | None = None


# --------------------------------------------------------------------------------------
# The 4×4×4 weighted sum with 128-bit row loads
# --------------------------------------------------------------------------------------
# The four x taps of a neighbourhood row are contiguous in memory; LLVM's loop
# vectoriser cannot use that (it gathers every tap, 64 per sample), so these intrinsics
# write the per-sample sum in LLVM vector IR: 16 loads of <4 x float> and 20 vector
# multiply-adds per sample. Portable IR (x86 SSE/AVX, ARM NEON); on the AVX-512 dev
# machine 1.6–1.9× faster than the same two-pass scheme with LLVM's 64-gather loop.

_F32 = ir.FloatType()
_V4F = ir.VectorType(_F32, 4)
_I32 = ir.IntType(32)
_I64 = ir.IntType(64)
_FAST = ("fast",)


def _splat4(builder, x):
    v = builder.insert_element(ir.Constant(_V4F, ir.Undefined), x, ir.Constant(_I32, 0))
    return builder.shuffle_vector(v, ir.Constant(_V4F, ir.Undefined), ir.Constant(ir.VectorType(_I32, 4), [0] * 4))


def _c64(x):
    return ir.Constant(_I64, x)


def _load_at(builder, base, idx, ety, vty=None):
    """Load an ``ety`` (or, with vty, a vector of ety) at ``base[idx]`` (align 4, unchecked).

    Element types are explicit so that this works with typed and with opaque pointers.
    """
    ptr = builder.gep(base, [idx], source_etype=ety)
    if vty is None:
        return builder.load(ptr, align=4, typ=ety)
    return builder.load(builder.bitcast(ptr, vty.as_pointer()), align=4, typ=vty)


def _neighbourhood(builder, flat, o, ky, kz, B, C):
    """<4 x float> Σ_k C_k Σ_j B_j flat[o + k·kz + j·ky + (0..3)] (B, C: splatted weights)."""
    acc = None
    for k in range(4):
        pk = builder.add(o, builder.mul(kz, _c64(k)))
        plane = None
        for j in range(4):
            row = _load_at(builder, flat, builder.add(pk, builder.mul(ky, _c64(j))), _F32, _V4F)
            t = builder.fmul(B[j], row, flags=_FAST)
            plane = t if plane is None else builder.fadd(plane, t, flags=_FAST)
        t = builder.fmul(C[k], plane, flags=_FAST)
        acc = t if acc is None else builder.fadd(acc, t, flags=_FAST)
    return acc


def _shuffle(builder, a, b, mask):
    return builder.shuffle_vector(a, b, ir.Constant(ir.VectorType(_I32, 4), mask))


@intrinsic
def _cubic_rows(typingctx, arr_t, o_t, ky_t, kz_t, a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3):
    """``Σ_ijk a_i b_j c_k arr[o + k·kz + j·ky + i]`` (i, j, k in 0..3) as float32.

    arr: 1-D float32 array; o, ky, kz: integers (every index must be in bounds: unchecked).
    """
    if not (isinstance(arr_t, types.Array) and arr_t.ndim == 1 and arr_t.dtype == types.float32):
        return None
    sig = types.float32(arr_t, o_t, ky_t, kz_t, a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3)

    def codegen(context, builder, signature, args):
        flat = context.make_array(signature.args[0])(context, builder, args[0]).data
        o, ky, kz = (context.cast(builder, a, t, types.int64) for a, t in zip(args[1:4], signature.args[1:4]))
        w = [context.cast(builder, a, t, types.float32) for a, t in zip(args[4:], signature.args[4:])]
        A = ir.Constant(_V4F, ir.Undefined)
        for i in range(4):
            A = builder.insert_element(A, w[i], ir.Constant(_I32, i))
        acc = _neighbourhood(builder, flat, o, ky, kz, [_splat4(builder, x) for x in w[4:8]],
                             [_splat4(builder, x) for x in w[8:12]])
        v = builder.fmul(acc, A, flags=_FAST)
        und = ir.Constant(_V4F, ir.Undefined)
        v = builder.fadd(v, _shuffle(builder, v, und, [2, 3, 2, 3]), flags=_FAST)
        v = builder.fadd(v, _shuffle(builder, v, und, [1, 1, 1, 1]), flags=_FAST)
        return builder.extract_element(v, ir.Constant(_I32, 0))

    return sig, codegen


@intrinsic
def _cubic_rows_x4(typingctx, flat_t, wb_t, ob_t, out_t, p_t, m_t, ky_t, kz_t, q_t):
    """Four consecutive samples from the pass-1 scratch, stored to ``out[q .. q+3]``.

    Sample s (0..3) has tap weights ``wb[p + s + r·m]`` (r = 0..3: x, 4..7: y, 8..11: z)
    and neighbourhood offset ``ob[p + s + 12·m]`` into flat. The four x-weighted sums are
    transposed so that the x weights of the four samples are two contiguous vector loads
    and the results one vector store (no horizontal sums). All indices unchecked.
    """
    ok = all(isinstance(t, types.Array) and t.ndim == 1 for t in (flat_t, wb_t, ob_t, out_t))
    if not (ok and flat_t.dtype == wb_t.dtype == out_t.dtype == types.float32 and ob_t.dtype == types.int32):
        return None
    sig = types.void(flat_t, wb_t, ob_t, out_t, p_t, m_t, ky_t, kz_t, q_t)

    def codegen(context, builder, signature, args):
        st = signature.args
        flat, wb, ob, out = (context.make_array(t)(context, builder, a).data for t, a in zip(st[:4], args[:4]))
        p, m, ky, kz, q = (context.cast(builder, a, t, types.int64) for a, t in zip(args[4:], st[4:]))

        def scratch(ptr, ety, row, s):
            return _load_at(builder, ptr, builder.add(builder.add(p, _c64(s)), builder.mul(m, _c64(row))), ety)

        accs = []
        for s in range(4):
            o = builder.sext(scratch(ob, _I32, 12, s), _I64)
            B = [_splat4(builder, scratch(wb, _F32, 4 + j, s)) for j in range(4)]
            C = [_splat4(builder, scratch(wb, _F32, 8 + k, s)) for k in range(4)]
            accs.append(_neighbourhood(builder, flat, o, ky, kz, B, C))
        # transpose: Tr[i] = (acc_0[i], acc_1[i], acc_2[i], acc_3[i])
        t0 = _shuffle(builder, accs[0], accs[1], [0, 4, 1, 5])
        t1 = _shuffle(builder, accs[0], accs[1], [2, 6, 3, 7])
        t2 = _shuffle(builder, accs[2], accs[3], [0, 4, 1, 5])
        t3 = _shuffle(builder, accs[2], accs[3], [2, 6, 3, 7])
        Tr = (_shuffle(builder, t0, t2, [0, 1, 4, 5]), _shuffle(builder, t0, t2, [2, 3, 6, 7]),
              _shuffle(builder, t1, t3, [0, 1, 4, 5]), _shuffle(builder, t1, t3, [2, 3, 6, 7]))
        r = None
        for i in range(4):
            a = _load_at(builder, wb, builder.add(p, builder.mul(m, _c64(i))), _F32, _V4F)
            t = builder.fmul(Tr[i], a, flags=_FAST)
            r = t if r is None else builder.fadd(r, t, flags=_FAST)
        builder.store(r, builder.bitcast(builder.gep(out, [q], source_etype=_F32), _V4F.as_pointer()), align=4)
        return context.get_dummy_value()

    return sig, codegen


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
def _index_frames(T, spacing, nx, ny, nz, origin, du, dv):
    """Frames (probe frame, m) → voxel-index frames: G[0] origin, G[1] du, G[2] dv, each (F, 3).

    Same map as :func:`frames_to_index`; ok is False if any input is non-finite.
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


_ROW_BLOCK = 8  # rows per work item; work items are dealt round-robin to the chunks


@nb.njit(parallel=True, fastmath=True, boundscheck=False, error_model="numpy", cache=True)
def _render_kernel(vol, T, spacing, origin, du, dv, nu, nv, W, D, q, nthreads, out3):
    """Cubic sampling of affine frames.

    vol: float32 (nz, ny, nx) C-contiguous; T: (4, 4) pose; spacing: (3,) m; origin, du,
    dv: (F, 3) frames in the probe frame (m); W, D: (4, 4) float64 weight / derivative
    polynomials (border path); q: W as 16 float32; nthreads: numba threads (sets the
    number of chunks); out3: float32 (F, nv, nu). Returns the number of samples
    outside, or -1 (nothing written) if the pose or the frames are not finite.

    Per row: pass 1 (vectorised by LLVM) computes, for the interior columns, the 12 tap
    weights and the offset of the neighbourhood's first voxel into a per-chunk scratch;
    pass 2 sums the neighbourhoods, four at a time (:func:`_cubic_rows_x4`, the rest with
    :func:`_cubic_rows`); border and outside columns go through :func:`_border_span`.
    """
    nz, ny, nx = vol.shape
    flat = vol.reshape(vol.size)
    out = out3.reshape(out3.size)
    G, ok = _index_frames(T, spacing, nx, ny, nz, origin, du, dv)
    if not ok:
        return -1
    oi = G[0]
    ui = G[1]
    vi = G[2]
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
                    # unchecked loads of _cubic_rows safe whatever the rounding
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
                    _cubic_rows_x4(flat, wb, ob, out, u, m, sy, sz, base + u)
                for u in range(u4, ue):
                    p = u64(u)
                    out[u64(base + u)] = _cubic_rows(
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
def _render_grad_kernel(vol, T, spacing, origin, du, dv, nu, nv, W, D, q, qd, out3, grad4):
    """Value and gradient; grad4 (F, nv, nu, 3) = M @ (dI/di, dI/dj, dI/dk), M = R^T diag(1/s).

    Arguments as :func:`_render_kernel`; qd: the derivative polynomials as 16 float32.
    """
    nz, ny, nx = vol.shape
    flat = vol.reshape(vol.size)
    out = out3.reshape(out3.size)
    grad = grad4.reshape(grad4.size)
    G, ok = _index_frames(T, spacing, nx, ny, nz, origin, du, dv)
    if not ok:
        return -1
    oi = G[0]
    ui = G[1]
    vi = G[2]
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
            ix = min(max(np.int32(x), one), nxm3)  # see _render_kernel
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


# --------------------------------------------------------------------------------------
# Python API
# --------------------------------------------------------------------------------------

def frames_to_index(volume: Volume, T_vol_probe: np.ndarray, frames: Frames):
    """Map probe-frame frames into continuous voxel indices (i, j, k).

    Returns ``(oi, ui, vi)``, each (F, 3) float64: index of window pixel (0, 0) and
    index steps per column and per row.
    """
    T = np.asarray(T_vol_probe, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_vol_probe must be a 4×4 pose, got shape {T.shape}")
    origin, du, dv = _frame_arrays(frames)
    nx, ny, nz = volume.shape_xyz
    G, ok = _index_frames(T, volume.spacing, nx, ny, nz, origin, du, dv)
    if not ok:
        raise ValueError("T_vol_probe or frames (origin, du, dv) have non-finite entries (NaN or inf)")
    return G[0], G[1], G[2]


def bspline_coefficients(volume: Volume) -> Volume:
    """Cubic B-spline coefficients of a volume (scipy ``spline_filter``, once per volume).

    Render the result with ``interpolation="bspline"``.
    """
    from scipy.ndimage import spline_filter

    coef = spline_filter(volume.data, order=3, output=np.float32, mode="mirror")
    v = Volume(coef, volume.spacing, volume.origin, volume.direction, volume.source + " [bspline]")
    return v


_KERNEL_CONSTS = {k: (_WPOLY[k], _DPOLY[k], _WPOLY32[k].reshape(-1).copy(), _DPOLY32[k].reshape(-1).copy())
                  for k in INTERPOLATIONS.values()}


def _frame_arrays(frames: Frames):
    """frames.origin, du, dv as C-contiguous float64 (F, 3) arrays (no copy when they are)."""
    arrs = []
    for name in ("origin", "du", "dv"):
        a = getattr(frames, name)
        if not (type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous):
            a = np.ascontiguousarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"frames.{name} must have shape (F, 3), got {a.shape}")
        arrs.append(a)
    if not (arrs[0].shape == arrs[1].shape == arrs[2].shape):
        raise ValueError(f"frames.origin, du, dv must have the same shape (F, 3), got "
                         f"{arrs[0].shape}, {arrs[1].shape}, {arrs[2].shape}")
    return arrs


def _check_buffer(name, buf, shape):
    if not isinstance(buf, np.ndarray):
        raise ValueError(f"{name} must be a float32 numpy array of shape {shape}, got {type(buf).__name__}")
    if buf.shape != shape or buf.dtype != np.float32 or not buf.flags.c_contiguous or not buf.flags.writeable:
        raise ValueError(f"{name} must be a writeable C-contiguous float32 array of shape {shape}, got "
                         f"{buf.dtype} {buf.shape}"
                         + ("" if buf.flags.c_contiguous else " (not C-contiguous)")
                         + ("" if buf.flags.writeable else " (read-only)"))


def render_frames(volume: Volume, T_vol_probe: np.ndarray, frames: Frames, out: np.ndarray | None = None,
                  gradient: bool = False, grad_out: np.ndarray | None = None,
                  interpolation: str = "catmull-rom") -> Rendered:
    """Render the frames of a probe at pose ``T_vol_probe`` (probe frame in the volume frame).

    Parameters
    ----------
    volume : Volume
    T_vol_probe : (4, 4) pose, m.
    frames : Frames from a probe (``probe.frames(margin=…)``).
    out : optional float32 (F, nv, nu) C-contiguous buffer to write into (allocate once per task).
    gradient : also return the exact gradient of the interpolant in the probe frame (grey/m).
    grad_out : optional float32 (F, nv, nu, 3) C-contiguous buffer for the gradient.
    interpolation : ``"catmull-rom"`` (default) or ``"bspline"`` (volume must hold the
        coefficients from :func:`bspline_coefficients`).

    Returns
    -------
    Rendered

    Examples
    --------
    >>> from sonoservo.imaging.probes import Probe2D
    >>> import numpy as np
    >>> vol = Volume(np.ones((20, 30, 30), np.float32), spacing=(1e-3, 1e-3, 1e-3))
    >>> probe = Probe2D(width=11, height=11, pixel_size=(1e-3, 1e-3), roi_size=(5, 5))
    >>> r = render_frames(vol, np.eye(4), probe.frames())
    >>> float(r.images.mean()), r.outside
    (1.0, 0.0)
    """
    kind = INTERPOLATIONS.get(interpolation) if isinstance(interpolation, str) else None
    if kind is None:
        raise ValueError(f"interpolation must be one of {list(INTERPOLATIONS)}, got {interpolation!r}")
    if not isinstance(volume, Volume):
        raise ValueError(f"volume must be a sonoservo Volume, got {type(volume).__name__}")
    data = volume.data
    if data.dtype != np.float32 or data.ndim != 3 or not data.flags.c_contiguous:
        raise ValueError(f"volume.data must be a C-contiguous 3-D float32 array, got {data.dtype} "
                         f"{data.shape}{'' if data.flags.c_contiguous else ' (not C-contiguous)'}")
    T = np.asarray(T_vol_probe, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_vol_probe must be a 4×4 pose, got shape {T.shape}")
    origin, du, dv = _frame_arrays(frames)
    nu, nv = frames.nu, frames.nv
    if int(nu) != nu or int(nv) != nv or nu < 1 or nv < 1 or origin.shape[0] < 1:
        raise ValueError(f"frames must hold at least one sample (integers nu, nv ≥ 1, F ≥ 1), got "
                         f"F={origin.shape[0]}, nv={nv!r}, nu={nu!r}")
    nu, nv = int(nu), int(nv)
    shape = (origin.shape[0], nv, nu)
    if out is None:
        out = np.empty(shape, np.float32)
    else:
        _check_buffer("out", out, shape)
    W, D, q, qd = _KERNEL_CONSTS[kind]
    if not gradient:
        n_out = _render_kernel(data, T, volume.spacing, origin, du, dv, nu, nv, W, D, q,
                               nb.get_num_threads(), out)
        grad_out = None
    else:
        gshape = shape + (3,)
        if grad_out is None:
            grad_out = np.empty(gshape, np.float32)
        else:
            _check_buffer("grad_out", grad_out, gshape)
        n_out = _render_grad_kernel(data, T, volume.spacing, origin, du, dv, nu, nv, W, D, q, qd, out,
                                    grad_out)
    if n_out < 0:
        raise ValueError("T_vol_probe or frames (origin, du, dv) have non-finite entries (NaN or inf)")
    return Rendered(out, n_out / out.size, grad_out)
