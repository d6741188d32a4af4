"""LLVM-IR intrinsics for the renderer: the 4×4×4 weighted sum with 128-bit row loads.

The four x taps of a neighbourhood row are contiguous in memory; LLVM's loop
vectoriser cannot use that (it gathers every tap, 64 per sample), so these intrinsics
write the per-sample sum in LLVM vector IR: 16 loads of <4 x float> and 20 vector
multiply-adds per sample. Portable IR (x86 SSE/AVX, ARM NEON); on the AVX-512 dev
machine 1.6–1.9× faster than the same two-pass scheme with LLVM's 64-gather loop.

Both are numba ``@intrinsic`` functions, callable only from jitted code
(:mod:`sonoservo.imaging.render_kernels`). Data are float32 1-D arrays (the volume
flattened in (nz, ny, nx) order, so an x step is 1, a y step ``ky = nx`` and a z step
``kz = nx·ny`` elements); indices are unchecked.
"""

from __future__ import annotations

from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

__all__ = ["cubic_rows", "cubic_rows_x4"]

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
def cubic_rows(typingctx, arr_t, o_t, ky_t, kz_t, a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3):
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
def cubic_rows_x4(typingctx, flat_t, wb_t, ob_t, out_t, p_t, m_t, ky_t, kz_t, q_t):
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

