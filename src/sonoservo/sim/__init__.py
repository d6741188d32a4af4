"""The simulated world: rigid tissue motions, image and pose noise, the calibration error,
probe carriers (a free-flying probe, the Viper s850 arm) and the tissue contact.
"""

from . import motion
from . import motion_spec
from . import noise
from . import calibration
from . import arm
from . import carriers
from . import contact
from .motion import *  # noqa: F401,F403
from .motion_spec import *  # noqa: F401,F403
from .noise import *  # noqa: F401,F403
from .calibration import *  # noqa: F401,F403
from .arm import *  # noqa: F401,F403
from .carriers import *  # noqa: F401,F403
from .contact import *  # noqa: F401,F403

from . import timing
from .timing import *  # noqa: F401,F403
from . import sweep
from .sweep import *  # noqa: F401,F403
__all__ = [*motion.__all__, *motion_spec.__all__, *noise.__all__, *calibration.__all__, *arm.__all__, *carriers.__all__, *contact.__all__, *timing.__all__, *sweep.__all__]
