"""Time as a real set-up has it: image latency (fixed and jittered), an image rate of its own,
dropped frames and a robot command latency (docs/MODEL.md §12).

The control loop runs at its period dt (ticks t_k = k·dt). The scanner acquires frames at its
own rate, at ``t_acq,i = t0 + i / image_rate`` (default: one frame per control tick, at the
ticks). Each frame is

- dropped with probability ``drop`` (seeded: it never arrives);
- otherwise delivered at ``t_arr,i = t_acq,i + latency + u_i·jitter``, ``u_i ~ U[0, 1)`` (seeded),
  so with jitter frames may arrive out of order.

At tick t the controller takes the newest frame that has *arrived* (``t_arr ≤ t``) and is newer
than the one it used last; a frame that arrives after a newer one was used, or that is overtaken
before it is used, is ``superseded``. When no new frame has arrived, the controller holds its
command (or predicts it, §12). A command sent at t acts from ``t + command_latency`` (a
:class:`CommandQueue`).

Every observation carries its acquisition time and every command its application time; the
:class:`ImageTimeline` counts what happened (frames acquired, dropped, used, superseded) and the
latencies seen (transport ``t_arr − t_acq`` and age at use ``t − t_acq``) in running statistics
(constant memory).

>>> tl = ImageTimeline(TimingConfig(latency=0.1), period=0.04)
>>> [tl.poll(k * 0.04) for k in range(4)]        # the first frame (t_acq = 0) arrives at 0.1 s
[None, None, None, Frame(index=0, t_acq=0.0, t_arr=0.1)]
>>> tl.poll(0.16).t_acq, tl.report()["frames_used"]
(0.04, 2)
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TimingConfig", "Frame", "ImageTimeline", "CommandQueue", "PREDICT_MODES"]

#: the prediction modes: none, smith (the probe's own motion since the image), kalman (smith +
#: the Kalman prediction of the target twist to the time the command acts)
PREDICT_MODES = ("none", "smith", "kalman")


@dataclass(frozen=True)
class TimingConfig:
    """Timing of the simulated set-up (SI: s, Hz).

    latency : fixed image latency (s) from acquisition to arrival at the controller, ≥ 0.
    jitter : random extra latency (s), uniform in [0, jitter), ≥ 0.
    image_rate : frames per second of the scanner (Hz, > 0); None: one frame per control tick.
    drop : fraction of the frames that never arrive, in [0, 1).
    command_latency : delay (s) from a command sent to the robot to the time it acts, ≥ 0.
    odometry_tolerance : a parameter of the method, not of the set-up (it does not make the
        timing ``active``): with the compensated odometry of the on-line gz estimator
        (docs/MODEL.md §12.3), the largest uncertainty of the predicted target motion in
        elevation, accumulated since the estimator's keyframe, as a fraction of its threshold
        distance d0, ≥ 0 (default 0.25: a sample's gz wrong by at most about 25 %); beyond it the
        keyframe restarts at the frame, keeping the gz map. ``math.inf``: never restart.

    >>> TimingConfig().active, TimingConfig(latency=0.1).active
    (False, True)
    >>> TimingConfig(drop=1.0)
    Traceback (most recent call last):
    ...
    ValueError: drop must be a fraction in [0, 1), got 1.0
    """

    latency: float = 0.0
    jitter: float = 0.0
    image_rate: float | None = None
    drop: float = 0.0
    command_latency: float = 0.0
    odometry_tolerance: float = 0.25

    def __post_init__(self):
        for name in ("latency", "jitter", "command_latency"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= 10.0):
                raise ValueError(f"{name} must be in [0, 10] s, got {v!r}")
        r = self.image_rate
        if r is not None and not (isinstance(r, (int, float)) and math.isfinite(r) and 0.01 <= r <= 10000):
            raise ValueError(f"image_rate must be in [0.01, 10000] Hz (or None: one frame per control tick), got {r!r}")
        if not (isinstance(self.drop, (int, float)) and 0 <= self.drop < 1):
            raise ValueError(f"drop must be a fraction in [0, 1), got {self.drop!r}")
        tol = self.odometry_tolerance
        if not (isinstance(tol, (int, float)) and not math.isnan(tol) and tol >= 0):
            raise ValueError(f"odometry_tolerance must be a fraction of d0 ≥ 0 (inf: never restart), got {tol!r}")

    @property
    def active(self) -> bool:
        """Whether anything differs from the ideal loop (an immediate image every tick)."""
        return bool(self.latency or self.jitter or self.image_rate is not None or self.drop
                    or self.command_latency)

    def to_dict(self) -> dict:
        """result.json's record of the settings (ms, Hz)."""
        return {"latency_ms": self.latency * 1e3, "jitter_ms": self.jitter * 1e3,
                "image_rate_hz": self.image_rate, "drop": self.drop,
                "command_latency_ms": self.command_latency * 1e3,
                "odometry_tolerance": self.odometry_tolerance if math.isfinite(self.odometry_tolerance) else None}


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame: its index in the scanner's sequence, acquisition and arrival times (s)."""

    index: int
    t_acq: float
    t_arr: float

    def __repr__(self) -> str:
        return f"Frame(index={self.index}, t_acq={round(self.t_acq, 9)}, t_arr={round(self.t_arr, 9)})"


class _Stats:
    """Running count, mean, min and max (constant memory)."""

    __slots__ = ("n", "total", "lo", "hi")

    def __init__(self):
        self.n, self.total, self.lo, self.hi = 0, 0.0, math.inf, -math.inf

    def add(self, x: float) -> None:
        x = float(x)
        self.n += 1
        self.total += x
        self.lo = min(self.lo, x)
        self.hi = max(self.hi, x)

    def ms(self) -> dict | None:
        if not self.n:
            return None
        return {"mean": round(self.total / self.n * 1e3, 4), "min": round(self.lo * 1e3, 4),
                "max": round(self.hi * 1e3, 4)}


class ImageTimeline:
    """The frames of a simulated scanner as the controller receives them (module docstring).

    ``acquire_until(t)`` returns the frames acquired in (last, t] that will arrive (the caller
    snapshots the world at their ``t_acq``: the image is taken then); ``poll(t)`` returns the
    newest arrived, unused frame or None. Seeded: the same seed gives the same frames.
    """

    def __init__(self, cfg: TimingConfig, period: float, t0: float = 0.0, seed: int = 0):
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.cfg = cfg
        self.interval = 1.0 / cfg.image_rate if cfg.image_rate is not None else float(period)
        self.t0 = float(t0)
        self._rng = np.random.default_rng(seed)
        self._next = 0                        # index of the next frame to acquire
        self._pending = collections.deque()   # acquired, not yet arrived (not dropped)
        self._last_used = None
        self.acquired = self.dropped = self.used = self.superseded = 0
        self.transport = _Stats()
        self.age = _Stats()

    def acq_time(self, i: int) -> float:
        return self.t0 + i * self.interval

    def acquire_until(self, t: float) -> list[Frame]:
        """Frames acquired at times ≤ t since the last call that will arrive (dropped ones are
        counted, not returned), in acquisition order."""
        out = []
        eps = 1e-9 * max(1.0, abs(t))
        while self.acq_time(self._next) <= t + eps:
            i = self._next
            self._next += 1
            ta = self.acq_time(i)
            u_jit, u_drop = self._rng.random(2)
            self.acquired += 1
            if u_drop < self.cfg.drop:
                self.dropped += 1
                continue
            f = Frame(i, ta, ta + self.cfg.latency + u_jit * self.cfg.jitter)
            self._pending.append(f)
            out.append(f)
        return out

    def next_acquisition(self) -> float:
        """Acquisition time of the next frame not yet acquired (s)."""
        return self.acq_time(self._next)

    def poll(self, t: float) -> Frame | None:
        """The newest frame arrived by t and newer than the last used (None: no new frame)."""
        self.acquire_until(t)
        eps = 1e-9 * max(1.0, abs(t))
        arrived = [f for f in self._pending if f.t_arr <= t + eps]
        if not arrived:
            return None
        for f in arrived:
            self._pending.remove(f)
            self.transport.add(f.t_arr - f.t_acq)
        last = self._last_used.index if self._last_used is not None else -1
        newer = [f for f in arrived if f.index > last]
        self.superseded += len(arrived) - min(len(newer), 1)
        if not newer:
            return None
        f = max(newer, key=lambda fr: fr.index)
        self._last_used = f
        self.used += 1
        self.age.add(t - f.t_acq)
        return f

    @property
    def last_used(self) -> Frame | None:
        return self._last_used

    def report(self) -> dict:
        """result.json's record of what was measured: counts and latencies (ms)."""
        return {"frames_acquired": self.acquired, "frames_dropped": self.dropped, "frames_used": self.used,
                "frames_superseded": self.superseded, "transport_latency_ms": self.transport.ms(),
                "latency_at_use_ms": self.age.ms()}


class CommandQueue:
    """Commands sent to the robot, each acting from ``t_sent + latency`` until the next acts.

    ``send(t, v)`` queues one; ``segments(t0, t1)`` the piecewise-constant twist over [t0, t1]
    as (duration, twist) pairs, the commands that became active applied; what was sent is kept
    until it is no longer needed (constant memory).

    >>> q = CommandQueue(0.05)
    >>> q.send(0.0, np.ones(6))
    0.05
    >>> [(round(d, 3), float(v[0])) for d, v in q.segments(0.0, 0.1)]
    [(0.05, 0.0), (0.05, 1.0)]
    """

    def __init__(self, latency: float = 0.0):
        self.latency = float(latency)
        self.active = np.zeros(6)
        self._queue = collections.deque()     # (t_act, twist) not yet active

    def send(self, t: float, v) -> float:
        """Queue twist ``v`` sent at t; returns the time it acts."""
        t_act = t + self.latency
        self._queue.append((t_act, np.array(v, dtype=float)))
        return t_act

    def segments(self, t0: float, t1: float, consume: bool = True) -> list:
        """(duration, twist) over [t0, t1]; ``consume`` makes the commands that act by t1 active."""
        out = []
        t, v = t0, self.active
        eps = 1e-12
        q = list(self._queue)
        n_done = 0
        for t_act, vn in q:
            if t_act > t1 + eps:
                break
            if t_act > t + eps:
                out.append((t_act - t, v))
                t = t_act
            v = vn
            n_done += 1
        if t1 > t + eps:
            out.append((t1 - t, v))
        if consume:
            for _ in range(n_done):
                self._queue.popleft()
            self.active = v
        return out
