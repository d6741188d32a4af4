"""Control laws and stop criteria of the intensity-based visual servo (docs/MODEL.md §5, eq. 1).

Gauss–Newton (the paper's law):     v = −λ L̂⁺ (s − s*) = −λ (L̂ᵀL̂)⁻¹ L̂ᵀ (s − s*)
Levenberg–Marquardt:                v = −λ (H + μ·diag H)⁻¹ L̂ᵀ (s − s*),   H = L̂ᵀL̂
Steepest descent (coarse levels):   v = −κλ D⁻¹ L̂ᵀ (s − s*),   D = blockdiag(h_t I₃, h_ω I₃)
                                    (ours, docs/MODEL.md §5.7; h = the block's mean diagonal)

L̂ is the current interaction matrix, the desired one L_s* (computed once) or their
mean. Only the 6×6 normal equations are solved. The twist is then saturated
(linear and angular norms) keeping its direction.

The stop criteria are in :mod:`sonoservo.servo.stops`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np


#: the trust-region modes of ``ControlConfig.trust`` (:mod:`sonoservo.servo.trust`)
TRUST_MODES = ("none", "damping", "step")
#: the laws of the levels coarser than the schedule's finest σ (``ControlConfig.coarse_law``)
COARSE_LAWS = ("gn", "descent")

__all__ = ["TRUST_MODES", "COARSE_LAWS", "ControlConfig", "control_velocity", "descent_velocity",
           "check_coarse_law", "saturate", "visual_error", "is_singular",
           "spectrum", "scaled_solve", "difference_image"]


@dataclass
class ControlConfig:
    """Control law settings (SI).

    gain : λ in 1/s. law : ``"gn"`` or ``"lm"``. mu : LM damping μ (dimensionless).
    matrix : ``"current"``, ``"desired"`` or ``"mean"``.
    max_linear_speed : m/s, max_angular_speed : rad/s (saturation of the twist norms).
    trust : ``"none"`` (default: the fixed law), ``"damping"`` (the LM damping μ adapted by the
        ratio ρ of the actual to the predicted decrease of the cost, replacing ``law``/``mu``)
        or ``"step"`` (the law's twist scaled by ρ); :mod:`sonoservo.servo.trust`,
        docs/METHOD.md §1d. trust_limit : the largest μ (damping) or the inverse of the
        smallest scale (step), ≥ 1.
    coarse_law : the law of the schedule's levels coarser than its finest σ: ``"gn"``
        (default: ``law`` at every level) or ``"descent"`` (:func:`descent_velocity`,
        docs/MODEL.md §5.7): at the levels of σ ≥ ``descent_sigma`` (m; None: every coarse
        level) the steepest descent of the cost in the block-scaled metric, with the gain
        ``descent_gain`` × λ, until the level's visual error is below ``descent_until`` × its
        first (then ``law`` finishes the level; 0: descent throughout); the finer levels, and
        the finest always, use ``law``.
    """

    gain: float = 1.0
    law: str = "gn"
    mu: float = 0.01
    matrix: str = "current"
    max_linear_speed: float = 0.05
    max_angular_speed: float = np.deg2rad(30.0)
    trust: str = "none"
    trust_limit: float = 100.0
    coarse_law: str = "gn"
    descent_gain: float = 4.0
    descent_sigma: float | None = 0.016
    descent_until: float = 0.25

    def __post_init__(self):
        if self.coarse_law not in COARSE_LAWS:
            raise ValueError(f"coarse_law must be one of {', '.join(COARSE_LAWS)}, got {self.coarse_law!r}")
        if not (np.isfinite(self.descent_gain) and 0 < self.descent_gain <= 20):
            raise ValueError(f"descent_gain must be in (0, 20] (× λ), got {self.descent_gain!r}")
        if not (np.isfinite(self.descent_until) and 0 <= self.descent_until < 1):
            raise ValueError(f"descent_until must be a fraction in [0, 1), got {self.descent_until!r}")
        if self.descent_sigma is not None and not (np.isfinite(self.descent_sigma) and self.descent_sigma >= 0):
            raise ValueError(f"descent_sigma must be a σ ≥ 0 (m) or None, got {self.descent_sigma!r}")
        if self.coarse_law == "descent" and self.trust != "none":
            raise ValueError(f"coarse_law 'descent' (--coarse-law) with trust={self.trust!r} (--trust): the trust "
                             "region adapts the law's Gauss–Newton / LM model; use one or the other")
        if self.trust not in TRUST_MODES:
            raise ValueError(f"trust must be one of {', '.join(TRUST_MODES)}, got {self.trust!r}")
        if not (np.isfinite(self.trust_limit) and self.trust_limit >= 1):
            raise ValueError(f"trust_limit must be a finite number ≥ 1 (largest μ, or 1/smallest step scale), "
                             f"got {self.trust_limit!r}")
        if not (np.isfinite(self.gain) and self.gain > 0):
            raise ValueError(f"gain λ must be > 0 (1/s), got {self.gain}")
        if self.law not in ("gn", "lm"):
            raise ValueError(f"law must be 'gn' or 'lm', got {self.law!r}")
        if self.mu < 0:
            raise ValueError(f"mu must be ≥ 0, got {self.mu}")
        if self.matrix not in ("current", "desired", "mean"):
            raise ValueError(f"matrix must be 'current', 'desired' or 'mean', got {self.matrix!r}")
        if self.max_linear_speed <= 0 or self.max_angular_speed <= 0:
            raise ValueError("max_linear_speed and max_angular_speed must be > 0")


@nb.njit(cache=True)
def _spectrum_kernel(H, rcond):
    for i in range(6):
        for j in range(6):
            if not np.isfinite(H[i, j]):
                return True, np.inf
    w = np.linalg.eigvalsh(H)
    if w[5] <= 0 or w[0] <= rcond * w[5]:
        return True, np.inf
    return False, w[5] / w[0]


@nb.njit(cache=True)
def _solve_kernel(A, b, mu):
    """x = (A + μ diag A)⁻¹ b on the unit-diagonal scaling of A + μ diag A (μ = 0: A itself)."""
    d = np.empty(6)
    for i in range(6):
        d[i] = np.sqrt(max(A[i, i] + mu * A[i, i], 1e-300))
    As = np.empty((6, 6))
    bs = np.empty(6)
    for i in range(6):
        bs[i] = b[i] / d[i]
        for j in range(6):
            a = A[i, j] + mu * A[i, i] if i == j else A[i, j]
            As[i, j] = a / (d[i] * d[j])
    return np.linalg.solve(As, bs) / d


@nb.njit(cache=True)
def _saturate_kernel(v, max_linear, max_angular):
    nl = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    na = np.sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5])
    k = 1.0
    if nl > max_linear:
        k = min(k, max_linear / nl)
    if na > max_angular:
        k = min(k, max_angular / na)
    if k < 1.0:
        return v * k, True
    return v, False


def _m6(H) -> np.ndarray:
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (6, 6):
        raise ValueError(f"expected a 6×6 normal matrix, got shape {H.shape}")
    return np.ascontiguousarray(H)


def _v6(b) -> np.ndarray:
    b = np.asarray(b, dtype=np.float64)
    if b.shape != (6,):
        raise ValueError(f"expected a 6-vector, got shape {b.shape}")
    return np.ascontiguousarray(b)


def spectrum(H: np.ndarray, rcond: float = 1e-12) -> tuple[bool, float]:
    """(singular, condition number) of the 6×6 ``H = L̂ᵀL̂`` from its eigenvalues.

    Singular when an entry or an eigenvalue is not finite, the largest eigenvalue is ≤ 0,
    or the smallest is ≤ ``rcond`` × the largest: the test is relative to the matrix's own
    scale, so that H and c·H (another grey-level range, another unit) get the same answer
    (docs/MODEL.md §5). The condition number is λ_max/λ_min (inf when singular).

    >>> import numpy as np
    >>> spectrum(np.diag([1.0, 2, 3, 4, 5, 6]))
    (False, 6.0)
    >>> spectrum(1e-30 * np.eye(6))[0]      # tiny but well conditioned: not singular
    False
    """
    singular, cond = _spectrum_kernel(_m6(H), float(rcond))
    return bool(singular), float(cond)


def is_singular(H: np.ndarray, rcond: float = 1e-12) -> bool:
    """Whether the 6×6 ``H = L̂ᵀL̂`` is numerically singular (eigenvalue ratio below rcond;
    see :func:`spectrum`).

    >>> import numpy as np
    >>> is_singular(np.diag([1.0, 1, 1, 1, 1, 0]))
    True
    """
    return spectrum(H, rcond)[0]


def control_velocity(H: np.ndarray, b: np.ndarray, gain: float, law: str = "gn", mu: float = 0.01) -> np.ndarray:
    """Twist (6,) = −λ (H [+ μ diag H])⁻¹ b, with H = L̂ᵀL̂ and b = L̂ᵀ(s − s*).

    Units: with L in grey/(m or rad) and e in grey, the result is in m/s and rad/s.
    Raises ``np.linalg.LinAlgError`` when H is singular.

    >>> import numpy as np
    >>> control_velocity(np.diag([2.0, 2, 2, 1, 1, 1]), np.array([2.0, 0, 0, 0, 0, -1]), 0.5).tolist()
    [-0.5, -0.0, -0.0, -0.0, -0.0, 0.5]
    """
    return -gain * _solve_kernel(_m6(H), _v6(b), float(mu) if law == "lm" else 0.0)


def descent_velocity(H: np.ndarray, b: np.ndarray, gain: float) -> np.ndarray:
    """Twist (6,) = −gain · D⁻¹ b: the steepest descent of ½‖e‖² in the metric
    D = blockdiag(h_t I₃, h_ω I₃), h_t = tr(H_tt)/3 and h_ω = tr(H_ωω)/3 the mean curvatures of the
    translation and rotation blocks of H = L̂ᵀL̂ (docs/MODEL.md §5.7). It ignores the coupling
    of the blocks and the anisotropy within each, which the Gauss–Newton step trusts; the scale
    makes it invariant to the image contrast and the ROI size, as that step is, and equal to it
    when H = D. b = L̂ᵀ(s − s*); units as :func:`control_velocity`. Raises
    ``np.linalg.LinAlgError`` when a block has no curvature (no gradient in the ROI).

    >>> import numpy as np
    >>> descent_velocity(np.diag([2.0, 2, 2, 1, 1, 1]), np.array([2.0, 0, 0, 0, 0, -1]), 0.5).tolist()
    [-0.5, -0.0, -0.0, -0.0, -0.0, 0.5]
    >>> H = np.diag([4.0, 1, 1, 2, 2, 2]); H[0, 3] = H[3, 0] = 1.0     # D = diag(2, 2, 2, 2, 2, 2)
    >>> descent_velocity(H, np.ones(6), 1.0).tolist()
    [-0.5, -0.5, -0.5, -0.5, -0.5, -0.5]
    """
    H, b = _m6(H), _v6(b)
    ht = (H[0, 0] + H[1, 1] + H[2, 2]) / 3.0
    hw = (H[3, 3] + H[4, 4] + H[5, 5]) / 3.0
    if not (np.isfinite(ht) and np.isfinite(hw) and ht > 0 and hw > 0):
        raise np.linalg.LinAlgError(f"descent metric: a block of L̂ᵀL̂ has no curvature (h_t {ht:g}, h_ω {hw:g})")
    v = np.empty(6)
    v[:3] = -gain * b[:3] / ht
    v[3:] = -gain * b[3:] / hw
    return v


def check_coarse_law(control: ControlConfig, smoothing, escalate=None, robust_active: bool = False) -> None:
    """Refuse ``coarse_law`` "descent" where it would never act or cannot (ValueError naming the
    options): a schedule ``smoothing`` (m, coarse to fine) of one level, or none of whose coarse
    levels (nor the level it escalates to, ``escalate`` m or None) is at or above
    ``descent_sigma``; or the robust law, which solves its own weighted system.

    >>> check_coarse_law(ControlConfig(coarse_law="descent"), (0.032, 0.016, 0.004))
    >>> check_coarse_law(ControlConfig(coarse_law="descent"), (0.004,))
    Traceback (most recent call last):
    ...
    ValueError: coarse_law 'descent' (--coarse-law) acts at the levels coarser than the finest σ of --smoothing; this schedule has one level (give a coarse-to-fine list, e.g. --smoothing 32,24,16,8,4)
    """
    if control.coarse_law != "descent":
        return
    s = [float(x) for x in smoothing]
    if len(s) < 2:
        raise ValueError("coarse_law 'descent' (--coarse-law) acts at the levels coarser than the finest σ of "
                         "--smoothing; this schedule has one level (give a coarse-to-fine list, e.g. --smoothing "
                         "32,24,16,8,4)")
    coarse = [x for x in s[:-1] if x > s[-1]] + ([float(escalate)] if escalate else [])
    floor = control.descent_sigma or 0.0
    if not any(x >= floor - 1e-12 for x in coarse):
        raise ValueError(f"coarse_law 'descent' (--coarse-law) acts at the levels of σ ≥ {floor * 1e3:g} mm "
                         f"(--descent-sigma); the coarse levels of this schedule are "
                         f"{', '.join(f'{x * 1e3:g}' for x in coarse) or 'none'} mm: lower --descent-sigma or start "
                         f"the schedule higher (e.g. --smoothing 32,24,16,8,4)")
    if robust_active:
        raise ValueError("coarse_law 'descent' (--coarse-law) with weights or an intensity model (--weights, "
                         "--intensity-model): the robust law solves its own weighted system; use one or the other")


def scaled_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x = A⁻¹ b for a 6×6 normal matrix, solved on its unit-diagonal scaling (the translation
    and rotation columns of L̂ differ by ~1/depth²). Raises ``np.linalg.LinAlgError`` when A
    is singular.

    >>> import numpy as np
    >>> scaled_solve(np.diag([4.0, 1e-6, 1, 1, 1, 1]), np.array([8.0, 1e-6, 0, 0, 0, 1])).round(6).tolist()
    [2.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    """
    return _solve_kernel(_m6(A), _v6(b), 0.0)


def saturate(v: np.ndarray, max_linear: float, max_angular: float) -> tuple[np.ndarray, bool]:
    """Scale the twist so that ‖v‖ ≤ max_linear and ‖ω‖ ≤ max_angular (one common factor);
    returns (twist, whether it was scaled). Limits in m/s and rad/s (inf: none).

    >>> import numpy as np
    >>> v, sat = saturate(np.array([0.3, 0.4, 0, 0, 0, 0.1]), 0.05, 1.0)
    >>> np.round(v, 3).tolist(), sat
    ([0.03, 0.04, 0.0, 0.0, 0.0, 0.01], True)
    """
    out, sat = _saturate_kernel(_v6(v), float(max_linear), float(max_angular))
    return out, bool(sat)


def visual_error(s: np.ndarray, s_star: np.ndarray) -> float:
    """C = sqrt((s − s*)ᵀ(s − s*) / N), the RMS of the feature error in grey levels (docs/MODEL.md §5)."""
    d = np.asarray(s, np.float64).reshape(-1) - np.asarray(s_star, np.float64).reshape(-1)
    return float(np.sqrt(np.dot(d, d) / d.size))


def difference_image(image: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """I_diff = (I − I*)/2 + 127.5, the paper's difference image (uniform grey at the goal)."""
    return (np.asarray(image, np.float32) - np.asarray(desired, np.float32)) / 2.0 + 127.5
