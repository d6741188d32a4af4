"""Features: the Gaussian pre-filter (:mod:`.prefilter`), the image-gradient estimators
(:mod:`.sobel`: 3-D Sobel and tilted-frame filters; :mod:`.online`: the on-line estimator
of gz) and the :class:`~.sensor.Sensor` that turns a probe's frames into an
:class:`~.sensor.Observation` (features s and ∇I). The coarse-to-fine schedule of the
pre-filter is :class:`sonoservo.servo.schedule.CoarseToFine`.
"""

from . import prefilter
from . import sobel
from . import online
from . import sensor
from .prefilter import *  # noqa: F401,F403
from .sobel import *  # noqa: F401,F403
from .online import *  # noqa: F401,F403
from .sensor import *  # noqa: F401,F403

__all__ = [*prefilter.__all__, *sobel.__all__, *online.__all__, *sensor.__all__]
