"""Tasks built on :class:`~sonoservo.servo.IntensityServo`: positioning, tracking of a moving
volume, and the live loop on external images; their results and plots.
"""

from .positioning import (  # noqa: F401
    SetupConfig,
    PositioningConfig,
    TaskResult,
    run_positioning,
    TRACE_COLUMNS,
    FIG6_START,
    FIG8_START,
)
from .tracking import (  # noqa: F401
    TrackingConfig,
    TrackingResult,
    run_tracking,
    TRACE_COLUMNS,
    FIG9_MOTION,
    proportional_lag,
)
from .live import (  # noqa: F401
    ERROR_NAME,
    LIVE_TRACE_COLUMNS,
    FrameError,
    LiveConfig,
    make_sensor_for,
    warm_up,
    LiveResult,
    run_live,
)

__all__ = [
    "SetupConfig",
    "PositioningConfig",
    "TaskResult",
    "run_positioning",
    "TRACE_COLUMNS",
    "FIG6_START",
    "FIG8_START",
    "TrackingConfig",
    "TrackingResult",
    "run_tracking",
    "TRACE_COLUMNS",
    "FIG9_MOTION",
    "proportional_lag",
    "ERROR_NAME",
    "LIVE_TRACE_COLUMNS",
    "FrameError",
    "LiveConfig",
    "make_sensor_for",
    "warm_up",
    "LiveResult",
    "run_live",
]
