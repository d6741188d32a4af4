"""Why a servo run (or a supervised robot) stopped, and the tests that decide it.

Every run ends with one :class:`StopReason`; :class:`StopMonitor` applies the tests of a
:class:`StopConfig` iteration by iteration (docs/MODEL.md §5).
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from enum import Enum

import numpy as np

from sonoservo.servo.laws import is_singular

__all__ = ["StopReason", "SAFE_STOPS", "StopConfig", "StopMonitor", "EXIT_OK", "EXIT_STOPPED", "EXIT_USAGE",
           "EXIT_FAILURE", "EXIT_INTERRUPTED", "exit_code"]


class StopReason(str, Enum):
    """Reason a servo loop ended; the value is the string written to result.json."""

    CONVERGED = "converged"                  # visual error and velocity below thresholds
    ITERATION_LIMIT = "iteration_limit"      # max iterations / duration reached (not a failure per se)
    ROI_OUT_OF_VOLUME = "roi_out_of_volume"  # too much of the ROI left the volume
    DIVERGED = "diverged"                    # the visual error keeps growing
    SINGULAR = "singular_interaction_matrix" # L̂ᵀL̂ (near) singular
    STALLED = "stalled"                      # velocity ~0 but visual error high: a local minimum
    TARGET_LOST = "target_lost"              # tracking: error beyond the loss threshold
    VELOCITY_LIMIT = "velocity_limit"        # safety: commanded twist above its limit
    ACCELERATION_LIMIT = "acceleration_limit"
    WORKSPACE = "workspace_limit"            # safety: probe left the workspace box
    FORCE_LIMIT = "force_limit"              # safety: contact force above its limit
    CONTACT_LOST = "contact_lost"            # force control: the probe left the skin
    STALE_IMAGE = "stale_image"              # safety: no new frame for too many periods
    UNUSABLE_IMAGE = "unusable_image"        # robust law: too little of the ROI has weight (shadow, contact loss)
    JOINT_LIMIT = "joint_limit"
    USER_STOP = "user_stop"
    INTERRUPTED = "interrupted"              # SIGINT / SIGTERM: the run kept what it had measured
    ERROR = "error"


SAFE_STOPS = frozenset(r for r in StopReason if r not in (StopReason.CONVERGED, StopReason.ITERATION_LIMIT))

# Exit status of every command (docs/OUTCOMES.md): 0 the task did what it was asked (converged; tracked
# the whole duration), 1 a safe stop of the task (any other stop reason), 2 bad input (options, files),
# 3 an environment fault (network, disk) that ended the run, 130 interrupted (SIGINT or SIGTERM).
EXIT_OK = 0
EXIT_STOPPED = 1
EXIT_USAGE = 2
EXIT_FAILURE = 3
EXIT_INTERRUPTED = 130

# tasks whose normal end is their duration or iteration budget (tracking, the live loop): reaching
# it is success; for positioning it means "not converged"
_DURATION_TASKS = frozenset({"tracking", "live"})


def exit_code(reason, task: str = "positioning") -> int:
    """The exit status of a run of ``task`` ('positioning', 'tracking', 'live') that ended with ``reason``.

    >>> exit_code(StopReason.CONVERGED), exit_code("stalled"), exit_code("iteration_limit", "tracking")
    (0, 1, 0)
    >>> exit_code(StopReason.INTERRUPTED), exit_code("error")
    (130, 3)
    """
    r = StopReason(reason)
    if r is StopReason.CONVERGED or (r is StopReason.ITERATION_LIMIT and task in _DURATION_TASKS):
        return EXIT_OK
    if r in (StopReason.INTERRUPTED, StopReason.USER_STOP):
        return EXIT_INTERRUPTED
    if r is StopReason.ERROR:
        return EXIT_FAILURE
    return EXIT_STOPPED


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
    target lost (tracking): the zero-mean normalised cross-correlation ρ(s, s*) below
    ``loss_correlation`` for ``loss_patience`` iterations (0 disables). ρ is 1 at the target
    and ≈ 0 for an unrelated image of the same tissue, whatever the contrast. ``loss_hold``:
    while ρ is below ``loss_correlation`` the law acts on the first such frame and then only
    while ρ rises by more than ``loss_hold_rise`` per frame (the law is bringing the target
    back); otherwise the twist is zero and the probe holds instead of servoing on an image that
    does not match the target (docs/GLOBAL.md §7: without it the probe ran 7–15 mm the wrong
    way before the loss fired).
    rcond : the singularity test of L̂ᵀL̂, relative to its largest eigenvalue.

    >>> StopConfig(max_iter=500).visual_tol
    1.0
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
    loss_correlation: float = 0.0
    loss_patience: int = 10
    loss_hold: bool = True
    loss_hold_rise: float = 0.01

    def __post_init__(self):
        if int(self.max_iter) < 1:
            raise ValueError(f"max_iter must be ≥ 1, got {self.max_iter}")
        if not (0 < self.max_outside <= 1):
            raise ValueError(f"max_outside must be in (0, 1], got {self.max_outside}")
        if not (0.0 <= self.loss_correlation < 1.0):
            raise ValueError(f"loss_correlation must be in [0, 1) (0 disables), got {self.loss_correlation}")
        if int(self.loss_patience) != self.loss_patience or self.loss_patience < 1:
            raise ValueError(f"loss_patience must be an integer ≥ 1 iterations, got {self.loss_patience}")
        self.loss_patience = int(self.loss_patience)
        if not (math.isfinite(self.loss_hold_rise) and 0.0 <= self.loss_hold_rise < 1.0):
            raise ValueError(f"loss_hold_rise must be in [0, 1) (a rise of ρ per frame), got {self.loss_hold_rise}")
        if not (math.isfinite(self.visual_tol) and self.visual_tol >= 0):
            raise ValueError(f"visual_tol must be ≥ 0 grey levels, got {self.visual_tol}")
        for nm, unit in (("linear_tol", "m/s"), ("angular_tol", "rad/s"), ("rcond", "")):
            v = getattr(self, nm)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{nm} must be ≥ 0 {unit}".rstrip() + f", got {v}")
        for nm in ("hold", "velocity_window", "stall_patience", "diverge_patience"):
            v = getattr(self, nm)
            if int(v) != v or v < 1:
                raise ValueError(f"{nm} must be an integer ≥ 1 iterations, got {v}")
        if not (math.isfinite(self.diverge_factor) and self.diverge_factor > 1):
            raise ValueError(f"diverge_factor must be > 1 (× the least visual error), got {self.diverge_factor}")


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
