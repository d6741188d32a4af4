"""Interaction matrices of intensity features (docs/MODEL.md §4, paper eq. 10–14 and 27–29).

For a pixel at probe-frame coordinates (x, y, 0) with 3-D image gradient ∇I = (gx, gy, gz)
(grey levels per metre, in the probe frame), the row of the interaction matrix is

    L = [gx, gy, gz, y·gz, −x·gz, x·gy − y·gx]                       (eq. 13)

and for a voxel at (x, y, z)

    L = [gx, gy, gz, y·gz − z·gy, z·gx − x·gz, x·gy − y·gx]          (eq. 29)

so that for a small probe displacement δ = (v, ω)·dt in the probe frame,
``s(T·exp(δ)) − s(T) ≈ L δ``. L_s stacks the rows of all features (eq. 14).

The servo only needs ``H = LᵀL`` (6×6) and ``b = Lᵀe``; :func:`normal_equations`
computes both in one pass without a pseudo-inverse.
"""

from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["interaction_matrix", "interaction_matrix_pixels", "interaction_matrix_voxels",
           "interaction_row", "normal_equations", "normal_equations_mean"]


@nb.njit(parallel=False, fastmath=True, cache=True)
def _build_L(gx, gy, gz, x, y, z, out):
    n = gx.shape[0]
    for i in range(n):
        a = gx[i]
        b = gy[i]
        c = gz[i]
        out[i, 0] = a
        out[i, 1] = b
        out[i, 2] = c
        out[i, 3] = y[i] * c - z[i] * b
        out[i, 4] = z[i] * a - x[i] * c
        out[i, 5] = x[i] * b - y[i] * a
    return out


def interaction_matrix(gx, gy, gz, x, y, z=None, out=None) -> np.ndarray:
    """Interaction matrix (N, 6) of intensity features from their gradient and positions.

    Parameters
    ----------
    gx, gy, gz : array_like (any shape, N elements) — ∇I in the probe frame, grey/m.
    x, y : array_like, same shape — probe-frame coordinates (m) of each feature.
    z : array_like or None — elevation (m); None (or 0) gives eq. 13, else eq. 29.
    out : optional float32/float64 (N, 6) buffer.

    Examples
    --------
    >>> L = interaction_matrix([1.0], [2.0], [3.0], [0.01], [0.02])
    >>> L.round(3).tolist()
    [[1.0, 2.0, 3.0, 0.06, -0.03, 0.0]]
    """
    g = [np.ascontiguousarray(np.asarray(a, dtype=np.float64).reshape(-1)) for a in (gx, gy, gz, x, y)]
    n = g[0].size
    if any(a.size != n for a in g):
        raise ValueError(f"gx, gy, gz, x, y must have the same number of elements, got {[a.size for a in g]}")
    zz = np.zeros(n) if z is None else np.ascontiguousarray(np.asarray(z, dtype=np.float64).reshape(-1))
    if zz.size != n:
        raise ValueError(f"z has {zz.size} elements, expected {n}")
    if out is None:
        out = np.empty((n, 6))
    elif out.shape != (n, 6):
        raise ValueError(f"out must have shape {(n, 6)}, got {out.shape}")
    return _build_L(*g, zz, out)


def interaction_matrix_pixels(gx, gy, gz, x, y, out=None) -> np.ndarray:
    """Eq. 13: rows ``[gx, gy, gz, y·gz, −x·gz, x·gy − y·gx]`` for pixels in the plane z = 0."""
    return interaction_matrix(gx, gy, gz, x, y, None, out)


def interaction_matrix_voxels(gx, gy, gz, x, y, z, out=None) -> np.ndarray:
    """Eq. 29: rows ``[gx, gy, gz, y·gz − z·gy, z·gx − x·gz, x·gy − y·gx]`` for voxels."""
    return interaction_matrix(gx, gy, gz, x, y, z, out)


@nb.njit(fastmath=True, cache=True, inline="always")
def interaction_row(gx, gy, gz, x, y, z, i):
    """Row ``i`` of L (eq. 13 / 29) in float64 from the feature arrays (N,): ``(gx, gy, gz,
    y·gz − z·gy, z·gx − x·gz, x·gy − y·gx)``; inlined into the kernels that accumulate L.

    >>> one = lambda v: np.array([v], np.float32)
    >>> [float(a) for a in interaction_row(one(1), one(2), one(3), one(0.5), one(0.25), one(0), 0)]
    [1.0, 2.0, 3.0, 0.75, -1.5, 0.75]
    """
    l0 = np.float64(gx[i])
    l1 = np.float64(gy[i])
    l2 = np.float64(gz[i])
    xi = np.float64(x[i])
    yi = np.float64(y[i])
    zi = np.float64(z[i])
    return l0, l1, l2, yi * l2 - zi * l1, zi * l0 - xi * l2, xi * l1 - yi * l0


@nb.njit(fastmath=True, cache=True)
def _normal_eq(gx, gy, gz, x, y, z, e, H, b):
    n = gx.shape[0]
    for r in range(6):
        b[r] = 0.0
        for c in range(6):
            H[r, c] = 0.0
    h00 = h01 = h02 = h03 = h04 = h05 = 0.0
    h11 = h12 = h13 = h14 = h15 = 0.0
    h22 = h23 = h24 = h25 = 0.0
    h33 = h34 = h35 = 0.0
    h44 = h45 = 0.0
    h55 = 0.0
    b0 = b1 = b2 = b3 = b4 = b5 = 0.0
    for i in range(n):
        l0, l1, l2, l3, l4, l5 = interaction_row(gx, gy, gz, x, y, z, i)
        ei = np.float64(e[i])
        h00 += l0 * l0
        h01 += l0 * l1
        h02 += l0 * l2
        h03 += l0 * l3
        h04 += l0 * l4
        h05 += l0 * l5
        h11 += l1 * l1
        h12 += l1 * l2
        h13 += l1 * l3
        h14 += l1 * l4
        h15 += l1 * l5
        h22 += l2 * l2
        h23 += l2 * l3
        h24 += l2 * l4
        h25 += l2 * l5
        h33 += l3 * l3
        h34 += l3 * l4
        h35 += l3 * l5
        h44 += l4 * l4
        h45 += l4 * l5
        h55 += l5 * l5
        b0 += l0 * ei
        b1 += l1 * ei
        b2 += l2 * ei
        b3 += l3 * ei
        b4 += l4 * ei
        b5 += l5 * ei
    vals = (h00, h01, h02, h03, h04, h05, h11, h12, h13, h14, h15, h22, h23, h24, h25,
            h33, h34, h35, h44, h45, h55)
    k = 0
    for r in range(6):
        for c in range(r, 6):
            H[r, c] = vals[k]
            H[c, r] = vals[k]
            k += 1
    b[0] = b0
    b[1] = b1
    b[2] = b2
    b[3] = b3
    b[4] = b4
    b[5] = b5


def _flat(a, n=None):
    a = np.asarray(a).reshape(-1)
    if n is not None and a.size != n:
        raise ValueError(f"expected {n} elements, got {a.size}")
    return a


_ZEROS: dict[int, np.ndarray] = {}


def normal_equations(gx, gy, gz, x, y, z, e, H=None, b=None):
    """``H = LᵀL`` (6×6) and ``b = Lᵀe`` (6,) without forming L (fused, one pass).

    ``z`` may be None for pixels (eq. 13). Arrays of any shape with N elements each; e is
    the feature error s − s* (grey levels). Accumulates in float64.
    """
    gx = _flat(gx)
    n = gx.size
    gy, gz, x, y, e = (_flat(a, n) for a in (gy, gz, x, y, e))
    if z is None:
        z = _ZEROS.get(n)
        if z is None:
            z = _ZEROS[n] = np.zeros(n, np.float32)
    else:
        z = _flat(z, n)
    H = np.empty((6, 6)) if H is None else H
    b = np.empty(6) if b is None else b
    _normal_eq(gx, gy, gz, x, y, z, e, H, b)
    return H, b


def normal_equations_mean(L: np.ndarray, L_star: np.ndarray, e: np.ndarray):
    """H and b for the mean matrix ``(L + L*)/2`` given both (N, 6) matrices."""
    Lm = 0.5 * (np.asarray(L) + np.asarray(L_star))
    e = _flat(e, Lm.shape[0])
    return Lm.T @ Lm, Lm.T @ e
