"""Features: the Gaussian pre-filter (:mod:`.prefilter`), the image-gradient estimators
(:mod:`.sobel`: 3-D Sobel and tilted-frame filters; :mod:`.online`: the on-line estimator
of gz) and the :class:`~.sensor.Sensor` that turns a probe's frames into an
:class:`~.sensor.Observation` (features s and ∇I). The coarse-to-fine schedule of the
pre-filter is :class:`sonoservo.servo.schedule.CoarseToFine`.
"""

from .prefilter import (  # noqa: F401
    TRUNCATE,
    gaussian_prefilter_images,
    gaussian_prefilter_volume,
    margin_for,
)
from .sobel import (  # noqa: F401
    sobel_2d,
    sobel_3d,
    sobel_margin,
    sobel_parallel,
    sobel_tilted,
)
from .online import (  # noqa: F401
    OnlineGradientEstimator,
    init_motion_twist,
    online_margin,
)
from .sensor import (  # noqa: F401
    FrameError,
    DEFAULT_SMOOTHING,
    desired_outside_message,
    FeatureConfig,
    Observation,
    Sensor,
    make_sensor,
    GRADIENTS,
)

__all__ = [
    "FrameError",
    "TRUNCATE",
    "OnlineGradientEstimator",
    "gaussian_prefilter_images",
    "gaussian_prefilter_volume",
    "init_motion_twist",
    "online_margin",
    "margin_for",
    "sobel_2d",
    "sobel_3d",
    "sobel_margin",
    "sobel_parallel",
    "sobel_tilted",
    "DEFAULT_SMOOTHING",
    "desired_outside_message",
    "FeatureConfig",
    "Observation",
    "Sensor",
    "make_sensor",
    "GRADIENTS",
]
