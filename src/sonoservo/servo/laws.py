"""Control laws and stop criteria of the intensity-based visual servo (docs/MODEL.md §5, eq. 1).

Gauss–Newton (the paper's law):     v = −λ L̂⁺ (s − s*) = −λ (L̂ᵀL̂)⁻¹ L̂ᵀ (s − s*)
Levenberg–Marquardt:                v = −λ (H + μ·diag H)⁻¹ L̂ᵀ (s − s*),   H = L̂ᵀL̂

L̂ is the current interaction matrix, the desired one L_s* (computed once) or their
mean. Only the 6×6 normal equations are solved. The twist is then saturated
(linear and angular norms) keeping its direction.

The stop criteria are in :mod:`sonoservo.servo.stops`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


__all__ = ["ControlConfig", "control_velocity", "saturate", "visual_error", "is_singular",
           "spectrum", "scaled_solve", "difference_image"]


@dataclass
class ControlConfig:
    """Control law settings (SI).

    gain : λ in 1/s. law : ``"gn"`` or ``"lm"``. mu : LM damping μ (dimensionless).
    matrix : ``"current"``, ``"desired"`` or ``"mean"``.
    max_linear_speed : m/s, max_angular_speed : rad/s (saturation of the twist norms).
    """

    gain: float = 1.0
    law: str = "gn"
    mu: float = 0.01
    matrix: str = "current"
    max_linear_speed: float = 0.05
    max_angular_speed: float = np.deg2rad(30.0)

    def __post_init__(self):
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


def spectrum(H: np.ndarray, rcond: float = 1e-12) -> tuple[bool, float]:
    """(singular, condition number) of the 6×6 ``H = L̂ᵀL̂`` from one eigen-decomposition.

    Singular when an eigenvalue is not finite, the largest is ≤ 0, or the smallest is
    ≤ ``rcond`` × the largest: the test is relative to the matrix's own scale, so that
    H and c·H (another grey-level range, another unit) get the same answer
    (docs/MODEL.md §5). The condition number is λ_max/λ_min (inf when singular).

    >>> import numpy as np
    >>> spectrum(np.diag([1.0, 2, 3, 4, 5, 6]))
    (False, 6.0)
    >>> spectrum(1e-30 * np.eye(6))[0]      # tiny but well conditioned: not singular
    False
    """
    w = np.linalg.eigvalsh(H)
    if (not np.all(np.isfinite(w))) or w[-1] <= 0 or w[0] <= rcond * w[-1]:
        return True, float("inf")
    return False, float(w[-1] / w[0])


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
    """
    A = H if law == "gn" else H + mu * np.diag(np.diag(H))
    return -gain * scaled_solve(A, b)


def scaled_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x = A⁻¹ b for a 6×6 normal matrix, solved on its unit-diagonal scaling (the translation
    and rotation columns of L̂ differ by ~1/depth²). Raises ``np.linalg.LinAlgError`` when A
    is singular.

    >>> import numpy as np
    >>> scaled_solve(np.diag([4.0, 1e-6, 1, 1, 1, 1]), np.array([8.0, 1e-6, 0, 0, 0, 1])).round(6).tolist()
    [2.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    """
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    return np.linalg.solve(A / np.outer(d, d), b / d) / d


def saturate(v: np.ndarray, max_linear: float, max_angular: float) -> tuple[np.ndarray, bool]:
    """Scale the twist so that ‖v‖ ≤ max_linear and ‖ω‖ ≤ max_angular (one common factor)."""
    nl = float(np.linalg.norm(v[:3]))
    na = float(np.linalg.norm(v[3:]))
    k = 1.0
    if nl > max_linear:
        k = min(k, max_linear / nl)
    if na > max_angular:
        k = min(k, max_angular / na)
    return (v * k, True) if k < 1.0 else (v, False)


def visual_error(s: np.ndarray, s_star: np.ndarray) -> float:
    """C = sqrt((s − s*)ᵀ(s − s*) / N), the RMS of the feature error in grey levels (docs/MODEL.md §5)."""
    d = np.asarray(s, np.float64).reshape(-1) - np.asarray(s_star, np.float64).reshape(-1)
    return float(np.sqrt(np.dot(d, d) / d.size))


def difference_image(image: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """I_diff = (I − I*)/2 + 127.5, the paper's difference image (uniform grey at the goal)."""
    return (np.asarray(image, np.float32) - np.asarray(desired, np.float32)) / 2.0 + 127.5
