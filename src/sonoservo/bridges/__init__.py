"""Bridges to real set-ups: PLUS sequence files and freehand reconstruction (:mod:`.plus`),
OpenIGTLink images, poses and commands (:mod:`.igtl`), and robot adapters (:mod:`.robots`).

Optional packages (pyigtl, pynrrd, ur_rtde, franky, rclpy) are imported only when the part
that needs them is used, so ``import sonoservo.bridges`` works without any of them.
"""

from sonoservo.bridges.igtl import (  # noqa: F401
    Command,
    IGTLError,
    IGTLFrame,
    IGTLImageSource,
    IGTLLink,
    IGTLSimServerEndpoint,
    decode_command,
    encode_twist,
)
from sonoservo.bridges.plus import (  # noqa: F401
    Sequence,
    SequenceError,
    SequenceRecorder,
    image_to_probe_centered,
    matrix_from_plus,
    matrix_to_plus,
    read_sequence,
    reconstruct_volume,
    write_sequence,
)
from sonoservo.bridges.robots import (  # noqa: F401
    ROBOT_NAMES,
    FrankaRobot,
    IGTLRobot,
    RobotError,
    RobotInterface,
    ROS2Robot,
    SimRobot,
    URRobot,
    make_robot,
)

__all__ = [
    "Command", "IGTLError", "IGTLFrame", "IGTLImageSource", "IGTLLink", "IGTLSimServerEndpoint",
    "decode_command", "encode_twist",
    "Sequence", "SequenceError", "SequenceRecorder", "image_to_probe_centered", "matrix_from_plus",
    "matrix_to_plus", "read_sequence", "reconstruct_volume", "write_sequence",
    "ROBOT_NAMES", "FrankaRobot", "IGTLRobot", "RobotError", "RobotInterface", "ROS2Robot",
    "SimRobot", "URRobot", "make_robot",
]
