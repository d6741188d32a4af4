"""Control laws and stop criteria of the intensity-based visual servo (SPEC §5, eq. 1).

Gauss–Newton (the paper's law):     v = −λ L̂⁺ (s − s*) = −λ (L̂ᵀL̂)⁻¹ L̂ᵀ (s − s*)
Levenberg–Marquardt:                v = −λ (H + μ·diag H)⁻¹ L̂ᵀ (s − s*),   H = L̂ᵀL̂

L̂ is the current interaction matrix, the desired one L_s* (computed once) or their
mean. Only the 6×6 normal equations are solved. The twist is then saturated
(linear and angular norms) keeping its direction.

:class:`StopMonitor` decides, iteration by iteration, whether the run ends and why
(:class:`sonoservo.servo.stops.StopReason`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sonoservo.servo.stops import StopReason

__all__ = ["ControlConfig", "StopConfig", "control_velocity", "saturate", "visual_error",
           "StopMonitor", "is_singular", "difference_image"]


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


def is_singular(H: np.ndarray, rcond: float = 1e-12) -> bool:
    """Whether the 6×6 ``H = LᵀL`` is numerically singular (eigenvalue ratio below rcond)."""
    w = np.linalg.eigvalsh(H)
    return (not np.all(np.isfinite(w))) or w[-1] <= 0 or w[0] <= rcond * w[-1]


def control_velocity(H: np.ndarray, b: np.ndarray, gain: float, law: str = "gn", mu: float = 0.01) -> np.ndarray:
    """Twist (6,) = −λ (H [+ μ diag H])⁻¹ b, with H = L̂ᵀL̂ and b = L̂ᵀ(s − s*).

    Units: with L in grey/(m or rad) and e in grey, the result is in m/s and rad/s.
    Raises ``np.linalg.LinAlgError`` when H is singular.
    """
    A = H if law == "gn" else H + mu * np.diag(np.diag(H))
    # scale to unit diagonal: the translation and rotation columns differ by ~1/depth²
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    x = np.linalg.solve(A / np.outer(d, d), b / d) / d
    return -gain * x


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
    """C = sqrt((s − s*)ᵀ(s − s*) / N), the RMS of the feature error in grey levels (SPEC §5)."""
    d = np.asarray(s, np.float64).reshape(-1) - np.asarray(s_star, np.float64).reshape(-1)
    return float(np.sqrt(np.dot(d, d) / d.size))


def difference_image(image: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """I_diff = (I − I*)/2 + 127.5, the paper's difference image (uniform grey at the goal)."""
    return (np.asarray(image, np.float32) - np.asarray(desired, np.float32)) / 2.0 + 127.5


@dataclass
class StopConfig:
    """When a servo run ends.

    converged: C ≤ visual_tol and the twist below (linear_tol m/s, angular_tol rad/s) per
    unit gain (‖v‖/λ, i.e. roughly the remaining pose error) for ``hold`` iterations; the
    twist is averaged (exponential moving average over ~``velocity_window`` iterations) so
    that image-noise jitter, which averages out, does not prevent convergence.
    stalled: the same velocity test holds but C stays above visual_tol (a local minimum).
    diverged: C above ``diverge_factor`` × its minimum (+ 1 grey level) for ``diverge_patience``
    iterations. roi_out: more than ``max_outside`` of the samples outside the volume.
    """

    max_iter: int = 2000
    visual_tol: float = 1.0
    linear_tol: float = 2e-5
    angular_tol: float = np.deg2rad(0.02)
    hold: int = 5
    velocity_window: int = 20
    stall_patience: int = 100
    diverge_factor: float = 2.0
    diverge_patience: int = 20
    max_outside: float = 0.25
    rcond: float = 1e-12

    def __post_init__(self):
        if int(self.max_iter) < 1:
            raise ValueError(f"max_iter must be ≥ 1, got {self.max_iter}")
        if not (0 < self.max_outside <= 1):
            raise ValueError(f"max_outside must be in (0, 1], got {self.max_outside}")
        if self.visual_tol < 0:
            raise ValueError(f"visual_tol must be ≥ 0 grey levels, got {self.visual_tol}")


class StopMonitor:
    """Tracks a run and returns a :class:`StopReason` when it must end, else None."""

    def __init__(self, config: StopConfig, gain: float):
        self.cfg = config
        self.gain = gain
        self.c_min = np.inf
        self.n_small = 0
        self.n_grow = 0
        self.message = ""
        self.v_avg = None

    def check_safety(self, outside: float, H: np.ndarray | None = None) -> StopReason | None:
        """Stops that must be taken *before* a velocity is applied."""
        if outside > self.cfg.max_outside:
            self.message = (f"{outside:.0%} of the ROI samples are outside the volume "
                            f"(limit {self.cfg.max_outside:.0%})")
            return StopReason.ROI_OUT_OF_VOLUME
        if H is not None and is_singular(H, self.cfg.rcond):
            self.message = "the interaction matrix L̂ᵀL̂ is singular (no image gradient in the ROI?)"
            return StopReason.SINGULAR
        return None

    def update(self, k: int, C: float, v: np.ndarray) -> StopReason | None:
        """After iteration k with visual error C (grey) and commanded twist v (6,)."""
        cfg = self.cfg
        if not np.isfinite(C) or not np.all(np.isfinite(v)):
            self.message = "non-finite visual error or velocity"
            return StopReason.DIVERGED
        self.c_min = min(self.c_min, C)
        if C > cfg.diverge_factor * self.c_min + 1.0:
            self.n_grow += 1
            if self.n_grow >= cfg.diverge_patience:
                self.message = (f"visual error {C:.2f} grey levels stayed above {cfg.diverge_factor}× "
                                f"its minimum {self.c_min:.2f} for {cfg.diverge_patience} iterations")
                return StopReason.DIVERGED
        else:
            self.n_grow = 0
        # the velocity test runs on a short moving average of the twist, so that noise-driven
        # jitter (which averages out) does not hide a converged run
        a = 2.0 / (cfg.velocity_window + 1.0)
        self.v_avg = np.array(v, dtype=float) if self.v_avg is None else (1 - a) * self.v_avg + a * v
        va = self.v_avg
        small = (np.linalg.norm(va[:3]) / self.gain <= cfg.linear_tol
                 and np.linalg.norm(va[3:]) / self.gain <= cfg.angular_tol)
        self.n_small = self.n_small + 1 if small else 0
        if small and C <= cfg.visual_tol and self.n_small >= cfg.hold:
            self.message = f"visual error {C:.3f} ≤ {cfg.visual_tol} grey levels and velocity below tolerance"
            return StopReason.CONVERGED
        if self.n_small >= cfg.stall_patience:
            self.message = (f"velocity ~0 for {cfg.stall_patience} iterations with visual error "
                            f"{C:.2f} > {cfg.visual_tol} grey levels (local minimum)")
            return StopReason.STALLED
        if k + 1 >= cfg.max_iter:
            self.message = f"iteration limit {cfg.max_iter} reached (visual error {C:.3f})"
            return StopReason.ITERATION_LIMIT
        return None
