"""The servo: interaction matrices (eq. 13, 29), control laws, stop criteria, the
coarse-to-fine schedule, the target-velocity Kalman filter, the hybrid force/vision law,
the safety supervisor, and :class:`IntensityServo`, the one servo iteration every loop calls.
"""

from .stops import (  # noqa: F401
    StopReason,
    SAFE_STOPS,
    StopConfig,
    StopMonitor,
)
from .laws import (  # noqa: F401
    ControlConfig,
    control_velocity,
    saturate,
    visual_error,
    is_singular,
    spectrum,
    difference_image,
)
from .interaction import (  # noqa: F401
    interaction_matrix,
    interaction_matrix_pixels,
    interaction_matrix_voxels,
    normal_equations,
    normal_equations_mean,
)
from .kalman import (  # noqa: F401
    measure_target_velocity,
    TargetVelocityKalman,
)
from .force import (  # noqa: F401
    GRAVITY,
    force_transform,
    contact_frame,
    transducer_face,
    ContactModel,
    gravity_wrench,
    ForceTorqueSensor,
    gravity_compensate,
    contact_wrench,
    force_control_velocity,
    SELECT_Y,
    fuse,
    roi_shift_pixels,
)
from .servo import (  # noqa: F401
    ServoConfig,
    Command,
    ServoHistory,
    IntensityServo,
    open_loop_init_twist,
    HISTORY_COLUMNS,
)
from .safety import (  # noqa: F401
    SafetyConfig,
    Decision,
    SafetyEvent,
    SafetySupervisor,
    SupervisedRobot,
)
from .schedule import CoarseToFine  # noqa: F401

__all__ = [
    "ServoConfig",
    "Command",
    "ServoHistory",
    "IntensityServo",
    "open_loop_init_twist",
    "HISTORY_COLUMNS",
    "StopReason",
    "SAFE_STOPS",
    "ControlConfig",
    "StopConfig",
    "control_velocity",
    "saturate",
    "visual_error",
    "StopMonitor",
    "is_singular",
    "spectrum",
    "difference_image",
    "interaction_matrix",
    "interaction_matrix_pixels",
    "interaction_matrix_voxels",
    "normal_equations",
    "normal_equations_mean",
    "measure_target_velocity",
    "TargetVelocityKalman",
    "GRAVITY",
    "force_transform",
    "contact_frame",
    "transducer_face",
    "ContactModel",
    "gravity_wrench",
    "ForceTorqueSensor",
    "gravity_compensate",
    "contact_wrench",
    "force_control_velocity",
    "SELECT_Y",
    "fuse",
    "roi_shift_pixels",
    "SafetyConfig",
    "Decision",
    "SafetyEvent",
    "SafetySupervisor",
    "SupervisedRobot",
    "CoarseToFine",
]
