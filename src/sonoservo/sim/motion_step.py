"""A sudden step of the target pose (issue 12 item 3: testing the re-acquisition of a lost target).

:class:`StepMotion` holds the volume at its initial pose until ``at`` (s), then at
``M = pose_from_vector(offset)`` (the same pose-vector convention as
:class:`~sonoservo.sim.motion.SinusoidalMotion`: translation in m of the volume origin in its
initial frame, θu rotation in rad about it). Its twist is zero everywhere (the step is an
impulse no control period can see). The CLI form is ``step:tz=20mm,rx=10deg,at=5s``
(:func:`sonoservo.sim.motion_spec.parse_motion`), joined to another profile by ``+``.
"""

from __future__ import annotations

import math

import numpy as np

from sonoservo.se3 import pose_from_vector
from sonoservo.sim.motion import AXES, Motion

__all__ = ["StepMotion"]


class StepMotion(Motion):
    """A step of the volume pose at time ``at``: ``M(t) = I`` for t < at, ``exp(offset)`` from ``at`` on.

    Parameters
    ----------
    offset : (6,) pose vector (tx, ty, tz m, θu rad) of the step.
    at : s, the time of the step (finite).

    >>> m = StepMotion([0.02, 0, 0, 0, 0, np.deg2rad(10)], at=5.0)
    >>> float(m.pose(4.99)[0, 3]), round(float(m.pose(5.0)[0, 3]), 3), m.twist(5.0).tolist() == [0.0] * 6
    (0.0, 0.02, True)
    """

    def __init__(self, offset, at: float):
        off = np.asarray(offset, dtype=float)
        if off.shape != (6,) or not np.all(np.isfinite(off)):
            raise ValueError(f"offset: expected 6 finite numbers ({', '.join(AXES)}; m, rad), got {offset!r}")
        at = float(at)
        if not math.isfinite(at):
            raise ValueError(f"at: the time of the step must be finite (s), got {at}")
        self.offset, self.at = off, at
        self._M = pose_from_vector(off)

    def pose(self, t: float) -> np.ndarray:
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"time t: must be finite, got {t}")
        return self._M.copy() if t >= self.at else np.eye(4)

    def twist(self, t: float) -> np.ndarray:
        return np.zeros(6)

    def __repr__(self) -> str:
        return f"StepMotion(offset={self.offset.tolist()}, at={self.at})"
