"""Features: the Gaussian pre-filter, the image-gradient estimators (3-D Sobel filters,
tilted-frame filters, the on-line estimator) and the :class:`~.sensor.Sensor` that turns a
probe's frames into an :class:`~.sensor.Observation` (features s and ∇I).
"""

from .filters import (  # noqa: F401
    TRUNCATE,
    CoarseToFine,
    OnlineGradientEstimator,
    gaussian_prefilter_images,
    gaussian_prefilter_volume,
    init_motion_twist,
    online_margin,
    margin_for,
    sobel_2d,
    sobel_3d,
    sobel_margin,
    sobel_parallel,
    sobel_tilted,
)
from .sensor import (  # noqa: F401
    DEFAULT_SMOOTHING,
    desired_outside_message,
    FeatureConfig,
    Observation,
    Sensor,
    make_sensor,
    GRADIENTS,
)

__all__ = [
    "TRUNCATE",
    "CoarseToFine",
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
