"""The servo: interaction matrices (eq. 13, 29), control laws, stop criteria, the
coarse-to-fine schedule, the target-velocity Kalman filter, the hybrid force/vision law,
the safety supervisor, and :class:`IntensityServo`, the one servo iteration every loop calls.
"""

from . import stops
from . import laws
from . import interaction
from . import kalman
from . import force
from . import servo
from . import safety
from . import schedule
from .stops import *  # noqa: F401,F403
from .laws import *  # noqa: F401,F403
from .interaction import *  # noqa: F401,F403
from .kalman import *  # noqa: F401,F403
from .force import *  # noqa: F401,F403
from .servo import *  # noqa: F401,F403
from .safety import *  # noqa: F401,F403
from .schedule import *  # noqa: F401,F403

from . import history
from .history import *  # noqa: F401,F403
from . import robust
from .robust import *  # noqa: F401,F403
from . import registration
from .registration import *  # noqa: F401,F403
__all__ = [*stops.__all__, *laws.__all__, *interaction.__all__, *kalman.__all__, *force.__all__, *servo.__all__, *safety.__all__, *schedule.__all__, *history.__all__, *robust.__all__, *registration.__all__]
