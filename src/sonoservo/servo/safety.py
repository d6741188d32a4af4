"""A safety supervisor between the servo controller and any robot (docs/MODEL.md §8).

Every period the controller's probe twist goes through :meth:`SafetySupervisor.check`,
which returns a :class:`Decision`: the twist to send and why it was changed.

Soft limits — the twist is **saturated** and sent (``ok`` stays True), a warning event
is logged:

- velocity (``VELOCITY_LIMIT``): if ``|v| > max_linear_speed`` or ``|ω| > max_angular_speed``
  the whole twist is scaled by one factor, which keeps its screw direction (the servo's
  path), not each part separately;
- acceleration (``ACCELERATION_LIMIT``): the change from the last sent twist is scaled so
  that ``|Δv| ≤ max_linear_accel·period`` and ``|Δω| ≤ max_angular_accel·period``.

Hard limits — the supervisor **stops**: the twist sent is zero, ``ok`` is False, an
error event is logged, and the stop *latches* (every later check returns the same stop)
until :meth:`SafetySupervisor.reset`:

- ``WORKSPACE``: the probe position (world/base frame) is outside the box, or would leave
  it within one period with the (saturated) command;
- ``FORCE_LIMIT``: the contact force magnitude exceeds ``max_force``;
- ``STALE_IMAGE``: no new image for more than ``stale_periods`` periods (counted in checks,
  or in time when timestamps are given); the watchdog arms with the first frame;
- ``ROI_OUT_OF_VOLUME``: the caller's ROI-outside fraction exceeds ``max_roi_outside``;
- ``DIVERGED``: the caller says so (``diverged=True``), or the visual error stayed above
  ``divergence_ratio ×`` its smallest value for ``divergence_patience`` checks in a row.

A stop is immediate (not acceleration limited): a hard stop is the safe reaction here.

Robot contract (:meth:`SafetySupervisor.supervise`): the robot has ``step(v_probe, dt)``
(apply a probe twist for dt) and ``stop()`` (zero velocity); when the decision is a stop,
only ``stop()`` is called.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sonoservo.servo.stops import StopReason

__all__ = ["SafetyConfig", "Decision", "SafetyEvent", "SafetySupervisor", "SupervisedRobot"]

log = logging.getLogger(__name__)

_TOL = 1e-9  # relative slack so that a command exactly at a limit is not reported as saturated


class SupervisedRobot(Protocol):
    """What :meth:`SafetySupervisor.supervise` needs from a robot."""

    def step(self, v_probe, dt: float): ...

    def stop(self) -> None: ...


@dataclass
class SafetyConfig:
    """Limits (SI). ``None`` disables a check.

    max_linear_speed : m/s (probe origin).      max_angular_speed : rad/s.
    max_linear_accel : m/s².                     max_angular_accel : rad/s².
    workspace_min, workspace_max : (3,) m, corners of the allowed box for the probe
        position in the world/base frame.
    max_force : N, on the norm of the contact force.
    period : control period, s (the acceleration step and the watchdog time unit).
    stale_periods : periods without a new frame before STALE_IMAGE.
    max_roi_outside : fraction of the ROI outside the volume before ROI_OUT_OF_VOLUME.
    divergence_ratio, divergence_patience : the visual-error growth test (see module doc).
    """

    max_linear_speed: float | None = 0.05
    max_angular_speed: float | None = np.deg2rad(30.0)
    max_linear_accel: float | None = 0.5
    max_angular_accel: float | None = np.deg2rad(300.0)
    workspace_min: tuple | None = None
    workspace_max: tuple | None = None
    max_force: float | None = 10.0
    period: float = 0.04
    stale_periods: int | None = 5
    max_roi_outside: float | None = 0.5
    divergence_ratio: float | None = 3.0
    divergence_patience: int = 10

    def __post_init__(self):
        for name in ("max_linear_speed", "max_angular_speed", "max_linear_accel",
                     "max_angular_accel", "max_force", "divergence_ratio"):
            val = getattr(self, name)
            if val is not None and not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be > 0 (or None to disable), got {val!r}")
        if not (np.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be > 0 s, got {self.period!r}")
        if self.stale_periods is not None and (int(self.stale_periods) != self.stale_periods
                                               or self.stale_periods < 1):
            raise ValueError(f"stale_periods must be an integer ≥ 1 (or None), got {self.stale_periods!r}")
        if self.max_roi_outside is not None and not (0 <= self.max_roi_outside <= 1):
            raise ValueError(f"max_roi_outside must be in [0, 1] (or None), got {self.max_roi_outside!r}")
        if int(self.divergence_patience) != self.divergence_patience or self.divergence_patience < 1:
            raise ValueError(f"divergence_patience must be an integer ≥ 1, got {self.divergence_patience!r}")
        if (self.workspace_min is None) != (self.workspace_max is None):
            raise ValueError("workspace_min and workspace_max must be given together")
        if self.workspace_min is not None:
            lo = np.asarray(self.workspace_min, float).reshape(-1)
            hi = np.asarray(self.workspace_max, float).reshape(-1)
            if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
                raise ValueError(f"workspace box must be 3 values each with min < max, got "
                                 f"min={self.workspace_min!r}, max={self.workspace_max!r}")
            self.workspace_min, self.workspace_max = tuple(lo), tuple(hi)


@dataclass
class SafetyEvent:
    """One supervisor event: ``kind`` is "stop" or "saturate"; ``t`` the check time (s)."""

    kind: str
    reason: StopReason
    message: str
    t: float
    check_index: int


@dataclass
class Decision:
    """Result of a check: ``v`` is the twist to send (zero on a stop).

    ``ok`` False means stopped (``reason`` says why, latched until reset);
    ``saturated`` lists the soft limits that changed the twist; ``message`` has the numbers.
    """

    ok: bool
    v: np.ndarray
    reason: StopReason | None = None
    message: str = ""
    saturated: tuple = ()


def _norm(x) -> float:
    return float(np.linalg.norm(x))


class SafetySupervisor:
    """Checks every command against :class:`SafetyConfig` (see the module docstring)."""

    def __init__(self, config: SafetyConfig | None = None):
        self.config = config or SafetyConfig()
        self.events: list[SafetyEvent] = []
        self._last_frame_id = None
        self._last_frame_time: float | None = None
        self._frame_check: int | None = None  # check index of the latest frame; None until one
        self._n_checks = 0
        self._t = 0.0
        self.reset()

    # -- state ------------------------------------------------------------------------
    def reset(self) -> None:
        """Clear a latched stop and restart from rest (the next command ramps up from 0).

        The frame watchdog restarts its count; the divergence history is cleared."""
        self.stopped: StopReason | None = None
        self.stop_message = ""
        self.v_prev = np.zeros(6)
        self._best_error = None
        self._n_above = 0
        if self._frame_check is not None:
            self._frame_check = self._n_checks + 1

    @property
    def periods_since_frame(self) -> int | None:
        """Checks since the latest new frame (None before the first frame)."""
        return None if self._frame_check is None else max(0, self._n_checks - self._frame_check)

    def frame(self, frame_id=None, timestamp: float | None = None) -> None:
        """Report an image between two checks (it feeds the next check): a new ``frame_id``
        (or any call without one) resets the watchdog.

        ``timestamp`` (s, same clock as ``check(now=...)``) is the frame's arrival time."""
        self._new_frame(frame_id, timestamp, self._n_checks + 1)

    def _new_frame(self, frame_id, timestamp, check_index):
        if frame_id is not None and frame_id == self._last_frame_id:
            return
        self._last_frame_id = frame_id
        self._frame_check = check_index
        if timestamp is not None:
            self._last_frame_time = float(timestamp)

    # -- helpers ------------------------------------------------------------------------
    def _event(self, kind, reason, message):
        ev = SafetyEvent(kind, reason, message, self._t, self._n_checks)
        self.events.append(ev)
        if kind == "stop":
            log.error("safety stop (%s): %s", reason.value, message)
        else:
            log.warning("safety %s (%s): %s", kind, reason.value, message)
        return ev

    def _stop(self, reason: StopReason, message: str) -> Decision:
        self.stopped = reason
        self.stop_message = message
        self.v_prev = np.zeros(6)
        self._event("stop", reason, message)
        return Decision(False, np.zeros(6), reason, message)

    def _stop_checks(self, pose, wrench, now, roi_outside, visual_error, diverged):
        c = self.config
        # stale image
        n_stale = self.periods_since_frame
        if c.stale_periods is not None and n_stale is not None:
            if n_stale > c.stale_periods:
                return (StopReason.STALE_IMAGE,
                        f"no new image for {n_stale} periods (limit {c.stale_periods})")
            if now is not None and self._last_frame_time is not None:
                age = now - self._last_frame_time
                if age > c.stale_periods * c.period:
                    return (StopReason.STALE_IMAGE,
                            f"last image {age * 1e3:.0f} ms old (limit "
                            f"{c.stale_periods} × {c.period * 1e3:.0f} ms)")
        # contact force
        if wrench is not None and c.max_force is not None:
            w = np.asarray(wrench, float).reshape(-1)
            if w.shape not in ((6,), (3,)):
                raise ValueError(f"wrench must be 6 (f, τ) or 3 (f) values, got shape {w.shape}")
            f = _norm(w[:3])
            if not np.isfinite(f) or f > c.max_force:
                return StopReason.FORCE_LIMIT, f"contact force {f:.2f} N > {c.max_force:.2f} N"
        # ROI out of the volume
        if roi_outside is not None and c.max_roi_outside is not None:
            if not np.isfinite(roi_outside) or roi_outside > c.max_roi_outside:
                return (StopReason.ROI_OUT_OF_VOLUME,
                        f"{100 * roi_outside:.1f} % of the ROI outside the volume "
                        f"(limit {100 * c.max_roi_outside:.1f} %)")
        # divergence
        if diverged:
            return StopReason.DIVERGED, "the servo reported divergence"
        if visual_error is not None and c.divergence_ratio is not None:
            e = float(visual_error)
            if not np.isfinite(e):
                return StopReason.DIVERGED, f"visual error is {e}"
            if self._best_error is None or e < self._best_error:
                self._best_error = e
            if e > c.divergence_ratio * self._best_error:
                self._n_above += 1
                if self._n_above >= c.divergence_patience:
                    return (StopReason.DIVERGED,
                            f"visual error {e:.4g} > {c.divergence_ratio:g} × its minimum "
                            f"{self._best_error:.4g} for {self._n_above} periods")
            else:
                self._n_above = 0
        # workspace (current position)
        if pose is not None and c.workspace_min is not None:
            p = np.asarray(pose, float)[:3, 3]
            out = self._outside(p)
            if out:
                return StopReason.WORKSPACE, f"probe at {self._mm(p)} mm is outside the workspace: {out}"
        return None

    def _outside(self, p) -> str:
        lo, hi = np.asarray(self.config.workspace_min), np.asarray(self.config.workspace_max)
        bad = []
        for i, ax in enumerate("xyz"):
            if p[i] < lo[i]:
                bad.append(f"{ax} = {p[i] * 1e3:.1f} mm < {lo[i] * 1e3:.1f} mm")
            elif p[i] > hi[i]:
                bad.append(f"{ax} = {p[i] * 1e3:.1f} mm > {hi[i] * 1e3:.1f} mm")
        return ", ".join(bad)

    @staticmethod
    def _mm(p) -> str:
        return "(" + ", ".join(f"{x * 1e3:.1f}" for x in p) + ")"

    # -- the check ------------------------------------------------------------------------
    def check(self, v_cmd, pose=None, wrench=None, now: float | None = None, frame_id=None,
              roi_outside: float | None = None, visual_error: float | None = None,
              diverged: bool = False) -> Decision:
        """Check one command.

        Parameters
        ----------
        v_cmd : (6,) commanded probe twist (F_p; m/s, rad/s).
        pose : 4×4 probe pose in the world/base frame (for the workspace box).
        wrench : (6,) or (3,) contact wrench, N (for the force limit).
        now : current time, s (default: the previous check time + period).
        frame_id : id of the image the command was computed from (a new id feeds the
            watchdog, like :meth:`frame`).
        roi_outside : fraction in [0, 1] of the ROI outside the volume.
        visual_error : a scalar visual error (e.g. ‖s − s*‖), for the divergence test.
        diverged : the caller's own divergence verdict.
        """
        c = self.config
        v = np.asarray(v_cmd, float).reshape(-1)
        if v.shape != (6,):
            raise ValueError(f"v_cmd must be a 6-vector twist (v, ω), got shape {v.shape}")
        self._n_checks += 1
        self._t = float(now) if now is not None else self._t + c.period
        if frame_id is not None:
            self._new_frame(frame_id, now, self._n_checks)

        if self.stopped is not None:
            return Decision(False, np.zeros(6), self.stopped,
                            f"stopped ({self.stopped.value}): {self.stop_message}; call reset()")
        if not np.all(np.isfinite(v)):
            return self._stop(StopReason.ERROR, f"non-finite velocity command {v}")

        hit = self._stop_checks(pose, wrench, now, roi_outside, visual_error, diverged)
        if hit is not None:
            return self._stop(*hit)

        saturated, msgs = [], []
        # velocity: one factor for the whole twist
        s = 1.0
        lin, ang = _norm(v[:3]), _norm(v[3:])
        if c.max_linear_speed is not None and lin > c.max_linear_speed:
            s = min(s, c.max_linear_speed / lin)
        if c.max_angular_speed is not None and ang > c.max_angular_speed:
            s = min(s, c.max_angular_speed / ang)
        if s < 1.0 - _TOL:
            v = v * s
            m = (f"|v| = {lin * 1e3:.1f} mm/s, |ω| = {np.rad2deg(ang):.1f}°/s above the limits "
                 f"({(c.max_linear_speed or np.inf) * 1e3:.1f} mm/s, "
                 f"{np.rad2deg(c.max_angular_speed or np.inf):.1f}°/s): scaled by {s:.3f}")
            saturated.append(StopReason.VELOCITY_LIMIT)
            msgs.append(m)
            self._event("saturate", StopReason.VELOCITY_LIMIT, m)
        # acceleration: limit the change from the last sent twist
        dv = v - self.v_prev
        a = 1.0
        dlin, dang = _norm(dv[:3]), _norm(dv[3:])
        if c.max_linear_accel is not None and dlin > c.max_linear_accel * c.period:
            a = min(a, c.max_linear_accel * c.period / dlin)
        if c.max_angular_accel is not None and dang > c.max_angular_accel * c.period:
            a = min(a, c.max_angular_accel * c.period / dang)
        if a < 1.0 - _TOL:
            v = self.v_prev + a * dv
            m = (f"twist change |Δv| = {dlin * 1e3:.1f} mm/s, |Δω| = {np.rad2deg(dang):.1f}°/s in "
                 f"one period of {c.period * 1e3:.0f} ms above the acceleration limits: scaled by {a:.3f}")
            saturated.append(StopReason.ACCELERATION_LIMIT)
            msgs.append(m)
            self._event("saturate", StopReason.ACCELERATION_LIMIT, m)
        # workspace, predicted one period ahead with the command to send
        if pose is not None and c.workspace_min is not None:
            T = np.asarray(pose, float)
            p_next = T[:3, 3] + c.period * (T[:3, :3] @ v[:3])
            out = self._outside(p_next)
            if out:
                return self._stop(StopReason.WORKSPACE,
                                  f"the command would take the probe to {self._mm(p_next)} mm, "
                                  f"outside the workspace: {out}")
        self.v_prev = v.copy()
        return Decision(True, v, None, "; ".join(msgs), tuple(saturated))

    def supervise(self, robot: SupervisedRobot, v_cmd, dt: float | None = None, pose=None,
                  **check_kw) -> Decision:
        """Check ``v_cmd`` and act on ``robot``: ``robot.step(decision.v, dt)`` if ok, else
        ``robot.stop()``. ``pose`` defaults to ``robot.pose()`` when the robot has one;
        ``dt`` defaults to the configured period. Other keywords go to :meth:`check`."""
        if pose is None and hasattr(robot, "pose"):
            pose = robot.pose()
        d = self.check(v_cmd, pose=pose, **check_kw)
        if d.ok:
            robot.step(d.v, self.config.period if dt is None else dt)
            limited = getattr(robot, "limited_joints", ())
            if limited:
                names = ", ".join(f"q{i + 1}" for i in limited)
                self._event("saturate", StopReason.JOINT_LIMIT, f"robot held {names} at a joint limit")
        else:
            robot.stop()
        return d
