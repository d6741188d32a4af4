"""Tasks built on :class:`~sonoservo.servo.IntensityServo`: positioning, tracking of a moving
volume, and the live loop on external images; their results and plots.
"""

from . import positioning
from . import results
from . import tracking
from . import live
from .positioning import *  # noqa: F401,F403
from .results import *  # noqa: F401,F403
from .tracking import *  # noqa: F401,F403
from .live import *  # noqa: F401,F403

__all__ = [*positioning.__all__, *results.__all__, *tracking.__all__, *live.__all__]
