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

from . import timed
from .timed import *  # noqa: F401,F403
from . import replay
from .replay import *  # noqa: F401,F403
from . import global_stage as _global_stage_module
from .global_stage import *  # noqa: F401,F403
from . import record
from .record import *  # noqa: F401,F403
__all__ = [*positioning.__all__, *results.__all__, *tracking.__all__, *live.__all__, *timed.__all__, *replay.__all__, *_global_stage_module.__all__, *record.__all__]
