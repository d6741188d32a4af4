"""Photometric moments: the coarse levels' features (``FeatureConfig.coarse_moments``;
docs/MODEL.md §6.6, docs/METHOD.md §1d).

At the levels of the schedule coarser than its finest σ the law can servo, instead of the N
grey levels of the ROI, their M moments on the orthonormal polynomials of total degree ≤ K
over the ROI's sample positions (x, y in the probe frame): ``s_m = Qᵀ s`` with Q (N, M) of
orthonormal columns. A moment is linear in the image, so its interaction matrix is the same
combination of the rows of L̂ (eq. 12–13): ``L_m = Qᵀ L̂``, and the law's normal equations
are ``H = L_mᵀ L_m``, ``b = L_mᵀ Qᵀ e``: the Gauss–Newton step on the part of the error that
varies slowly across the ROI. K = 6 (28 moments) in the measurements.

>>> import numpy as np
>>> x, y = [a.ravel() for a in np.meshgrid(np.linspace(-0.03, 0.03, 40), np.linspace(0.02, 0.1, 60))]
>>> Q = moment_basis(x, y, 2)
>>> Q.shape, bool(np.allclose(Q.T @ Q, np.eye(6)))
((2400, 6), True)
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.polynomial import legendre

from sonoservo.servo.interaction import interaction_row

__all__ = ["MAX_MOMENT_ORDER", "check_moment_order", "check_moments_law", "moment_basis", "moment_count",
           "moment_normal_equations", "MomentProjector", "servo_moments"]

#: the largest degree K (2-D: (K + 1)(K + 2)/2 moments; 91 at K = 12)
MAX_MOMENT_ORDER = 12


def check_moment_order(value) -> int:
    """The validated ``coarse_moments``: 0 (off) or a degree K in 2..MAX_MOMENT_ORDER (K = 2
    gives the 6 moments the 6 dof need at least).

    >>> check_moment_order(6)
    6
    >>> check_moment_order(1)
    Traceback (most recent call last):
    ...
    ValueError: coarse_moments must be 0 (off) or a polynomial degree K in 2..12 (K = 2: the 6 moments that 6 dof need), got 1
    """
    try:
        k = int(value)
        ok = k == float(value) and (k == 0 or 2 <= k <= MAX_MOMENT_ORDER)
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ValueError(f"coarse_moments must be 0 (off) or a polynomial degree K in 2..{MAX_MOMENT_ORDER} "
                         f"(K = 2: the 6 moments that 6 dof need), got {value!r}")
    return k


def moment_count(order: int) -> int:
    """M, the number of 2-D polynomials of total degree ≤ ``order``: (K + 1)(K + 2)/2.

    >>> moment_count(6)
    28
    """
    return (order + 1) * (order + 2) // 2


def _unit(a: np.ndarray) -> np.ndarray:
    lo, hi = float(np.min(a)), float(np.max(a))
    if not hi > lo:
        raise ValueError("moment_basis: the ROI's sample positions span no width or no height")
    return (2.0 * a - (lo + hi)) / (hi - lo)


def moment_basis(x, y, order: int) -> np.ndarray:
    """Q (N, M) float64: orthonormal columns spanning the products of Legendre polynomials
    P_i(x̃) P_j(ỹ), i + j ≤ ``order``, over the N sample positions (x, y) (m; x̃, ỹ their range
    mapped to [−1, 1]); a QR on the samples makes them exactly orthonormal there.

    Samples repeated in several frames (the motorized probe's tilted images share x, y) are
    fine: the columns are orthonormal over all N samples.

    >>> x, y = [a.ravel() for a in np.meshgrid(np.arange(10.0), np.arange(12.0))]
    >>> moment_basis(x, y, 3).shape
    (120, 10)
    """
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    if x.size != y.size:
        raise ValueError(f"moment_basis: x and y have {x.size} and {y.size} samples")
    order = check_moment_order(order)
    m = moment_count(order)
    if x.size < 4 * m:
        raise ValueError(f"moment_basis: {x.size} samples are too few for the {m} moments of degree "
                         f"{order} (at least {4 * m}); use a smaller coarse_moments or a larger ROI")
    xs, ys = _unit(x), _unit(y)
    px = [legendre.legval(xs, [0] * i + [1]) for i in range(order + 1)]
    py = [legendre.legval(ys, [0] * j + [1]) for j in range(order + 1)]
    B = np.stack([px[i] * py[d - i] for d in range(order + 1) for i in range(d + 1)], axis=1)
    Q, R = np.linalg.qr(B)
    if np.min(np.abs(np.diag(R))) < 1e-8 * np.max(np.abs(np.diag(R))):
        raise ValueError(f"moment_basis: the {m} polynomials of degree {order} are not independent on "
                         "these samples (too few distinct positions); use a smaller coarse_moments")
    return np.ascontiguousarray(Q)


@nb.njit(fastmath=True, cache=True)
def _moment_kernel(gx, gy, gz, x, y, z, e, Q, W, H, b):
    n = gx.shape[0]
    m = Q.shape[1]
    for j in range(7):
        for k in range(m):
            W[j, k] = 0.0
    for i in range(n):
        l0, l1, l2, l3, l4, l5 = interaction_row(gx, gy, gz, x, y, z, i)
        ei = np.float64(e[i])
        for k in range(m):
            q = Q[i, k]
            W[0, k] += q * l0
            W[1, k] += q * l1
            W[2, k] += q * l2
            W[3, k] += q * l3
            W[4, k] += q * l4
            W[5, k] += q * l5
            W[6, k] += q * ei
    for r in range(6):
        acc = 0.0
        for k in range(m):
            acc += W[r, k] * W[6, k]
        b[r] = acc
        for c in range(r, 6):
            acc = 0.0
            for k in range(m):
                acc += W[r, k] * W[c, k]
            H[r, c] = acc
            H[c, r] = acc


def moment_normal_equations(gx, gy, gz, x, y, z, e, Q, H=None, b=None, work=None):
    """``H = L_mᵀL_m`` (6×6) and ``b = L_mᵀe_m`` (6,) of the moments ``Q`` (from
    :func:`moment_basis`) of the features with gradient (gx, gy, gz) at (x, y, z) (m; z zeros
    for a plane) and error e (grey levels); L_m = QᵀL̂ without forming L̂ (one pass, float64).

    ``work`` (7, M) float64 is scratch (allocated when None). Returns (H, b).

    >>> rng = np.random.default_rng(0)
    >>> x, y = [a.ravel().astype(np.float32) for a in np.meshgrid(np.linspace(-.03, .03, 30), np.linspace(.02, .1, 40))]
    >>> z = np.zeros_like(x); gx, gy, gz, e = (rng.normal(size=x.size).astype(np.float32) for _ in range(4))
    >>> Q = moment_basis(x, y, 3)
    >>> H, b = moment_normal_equations(gx, gy, gz, x, y, z, e, Q)
    >>> from sonoservo.servo.interaction import interaction_matrix
    >>> Lm = Q.T @ interaction_matrix(gx, gy, gz, x, y, z)
    >>> bool(np.allclose(H, Lm.T @ Lm) and np.allclose(b, Lm.T @ (Q.T @ e)))
    True
    """
    H = np.empty((6, 6)) if H is None else H
    b = np.empty(6) if b is None else b
    work = np.empty((7, Q.shape[1])) if work is None else work
    flat = [np.ascontiguousarray(a).ravel() for a in (gx, gy, gz, x, y, z, e)]
    n = flat[0].size
    if any(a.size != n for a in flat) or Q.shape[0] != n:
        raise ValueError(f"moment_normal_equations: {n} features, but the arrays and Q have "
                         f"{[a.size for a in flat]} and {Q.shape[0]} rows")
    _moment_kernel(*flat, Q, work, H, b)
    return H, b


class MomentProjector:
    """The moments of one sensor's coarse levels: the basis Q of its current ROI (made again
    when the ROI changes: a level with ``coarse_roi``, a shifted ROI) and the law's normal
    equations on it (:func:`moment_normal_equations`), allocated once per ROI.

    >>> x, y = [a.ravel().astype(np.float32) for a in np.meshgrid(np.linspace(-.03, .03, 30), np.linspace(.02, .1, 40))]
    >>> p = MomentProjector(4)
    >>> z = np.zeros_like(x)
    >>> H, b = p.normal_equations(x, y, z, x, y, z, y)   # gradient along x, y; error y
    >>> p.count, H.shape
    (15, (6, 6))
    """

    def __init__(self, order: int):
        self.order = check_moment_order(order)
        if self.order == 0:
            raise ValueError("MomentProjector needs a degree K ≥ 2 (0 is off)")
        self.count = moment_count(self.order)
        self._key = None
        self._Q = None
        self._work = np.empty((7, self.count))
        self.H = np.empty((6, 6))
        self.b = np.empty(6)

    def basis(self, x, y) -> np.ndarray:
        """Q for the sample positions (x, y), kept while they are the same positions."""
        xa, ya = np.asarray(x).ravel(), np.asarray(y).ravel()
        n = xa.size
        # the same arrays with the same corners and middle: the same grid (a new ROI makes new arrays)
        key = (id(x), id(y), n, ya.size) + tuple(float(a[i]) for a in (xa, ya) for i in (0, n // 3, n // 2, -1) if n)
        if key != self._key:
            self._Q = moment_basis(x, y, self.order)
            self._key = key
        return self._Q

    def normal_equations(self, gx, gy, gz, x, y, z, e):
        """(H, b) of the moments of error e (arrays of N samples); H and b are reused."""
        return moment_normal_equations(gx, gy, gz, x, y, z, e, self.basis(x, y), self.H, self.b, self._work)


def check_moments_law(coarse_moments: int, trust: str, robust_active: bool) -> None:
    """Refuse the moments of the coarse levels (``FeatureConfig.coarse_moments`` > 0) with a
    trust region or the robust law, which act on the grey levels' error (ValueError).

    >>> check_moments_law(6, "none", False)
    >>> check_moments_law(0, "damping", True)
    >>> check_moments_law(6, "step", False)
    Traceback (most recent call last):
    ...
    ValueError: coarse_moments (--coarse-moments) with trust='step' (--trust): the trust region compares the decrease of the grey levels' error with the one its model predicts; with moments the law minimises another cost (use one or the other)
    """
    if not coarse_moments:
        return
    if trust != "none":
        raise ValueError(f"coarse_moments (--coarse-moments) with trust={trust!r} (--trust): the trust region "
                         "compares the decrease of the grey levels' error with the one its model predicts; with "
                         "moments the law minimises another cost (use one or the other)")
    if robust_active:
        raise ValueError("coarse_moments (--coarse-moments) with weights or an intensity model (--weights, "
                         "--intensity-model): the moments take the place of the per-pixel error those act on "
                         "(use one or the other)")


def servo_moments(coarse_moments: int, trust: str = "none", robust_active: bool = False):
    """The :class:`MomentProjector` of a servo whose features have ``coarse_moments`` (None when
    0), after :func:`check_moments_law`.

    >>> servo_moments(0) is None, servo_moments(6).count
    (True, 28)
    """
    check_moments_law(coarse_moments, trust, robust_active)
    return MomentProjector(coarse_moments) if coarse_moments else None
