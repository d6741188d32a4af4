"""The simulated world: rigid tissue motions, image and pose noise, the calibration error,
probe carriers (a free-flying probe, the Viper s850 arm) and the tissue contact.
"""

from .motion import (  # noqa: F401
    AXES,
    Motion,
    StaticMotion,
    SinusoidalMotion,
    BreathingMotion,
    TrajectoryMotion,
    ComposedMotion,
    finite_difference_twist,
    twist_in_frame,
)
from .motion_spec import parse_motion  # noqa: F401
from .noise import IntensityNoise, PoseNoise  # noqa: F401
from .calibration import CalibrationError  # noqa: F401
from .arm import (  # noqa: F401
    DHLink,
    SerialArm,
    viper850,
    VIPER850_READY_Q,
    probe_mount,
    JointVelocityInfo,
    joint_velocity,
    inverse_kinematics,
    ArmRobot,
)
from .carriers import CARRIERS, ArmProbe, FreeProbe, ProbeCarrier, make_probe_robot  # noqa: F401
from .contact import Contact, roi_shift  # noqa: F401

__all__ = [
    "CARRIERS", "ArmProbe", "FreeProbe", "ProbeCarrier", "make_probe_robot", "Contact", "roi_shift",
    "AXES",
    "Motion",
    "StaticMotion",
    "SinusoidalMotion",
    "BreathingMotion",
    "TrajectoryMotion",
    "ComposedMotion",
    "parse_motion",
    "finite_difference_twist",
    "twist_in_frame",
    "IntensityNoise",
    "PoseNoise",
    "CalibrationError",
    "DHLink",
    "SerialArm",
    "viper850",
    "VIPER850_READY_Q",
    "probe_mount",
    "JointVelocityInfo",
    "joint_velocity",
    "inverse_kinematics",
    "ArmRobot",
]
