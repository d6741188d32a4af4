"""The settings of the servo iteration (:class:`ServoConfig`): the law, the stop tests, the
control period, the task and the robust law; :class:`~sonoservo.servo.servo.IntensityServo`
runs them (and :mod:`sonoservo.servo.servo` re-exports the class).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.robust import RobustConfig
from sonoservo.servo.stops import StopConfig

__all__ = ["ServoConfig"]


@dataclass
class ServoConfig:
    """Settings of :class:`IntensityServo` (SI units).

    control : gain λ (1/s), law ('gn' or 'lm'), μ, matrix ('current', 'desired', 'mean'),
        twist saturation (m/s, rad/s).
    stop : the stop tests (:class:`~sonoservo.servo.stops.StopConfig`).
    period : control period dt (s): the time one command acts; used by the feed-forward's
        measurement of the target twist.
    task : ``"positioning"`` (reach the desired image: stops on convergence, a local minimum,
        divergence, the iteration limit; coarse-to-fine schedule) or ``"tracking"`` (hold
        it while the tissue moves: no convergence stop, ``TARGET_LOST`` by correlation,
        the finest σ of the schedule).
    noise_aware_stop : widen the convergence tolerances by the noise floor measured at the
        desired frame (two looks at it, and the twist that noise alone commands).
    min_contrast : the smallest standard deviation (grey levels) of the desired ROI: below it
        the image has no texture to servo on (a constant volume, voxels much larger than the
        pixels) and :meth:`IntensityServo.set_desired` refuses it.
    robust : per-pixel weights (M-estimator, confidence map) and the intensity model of the
        law (:class:`~sonoservo.servo.robust.RobustConfig`, docs/MODEL.md §11); the default
        is the paper's law.

    >>> ServoConfig(task="tracking").task
    'tracking'
    """

    control: ControlConfig = field(default_factory=ControlConfig)
    stop: StopConfig = field(default_factory=StopConfig)
    period: float = 0.04
    task: str = "positioning"
    noise_aware_stop: bool = True
    min_contrast: float = 0.05
    robust: RobustConfig = field(default_factory=RobustConfig)

    def __post_init__(self):
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be > 0 s, got {self.period!r}")
        if self.task not in ("positioning", "tracking"):
            raise ValueError(f"task must be 'positioning' or 'tracking', got {self.task!r}")
        if not (math.isfinite(self.min_contrast) and self.min_contrast >= 0):
            raise ValueError(f"min_contrast must be ≥ 0 grey levels, got {self.min_contrast!r}")
