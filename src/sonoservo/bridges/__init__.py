"""Bridges to real set-ups: PLUS sequence files (:mod:`.plus`, the sequence itself in
:mod:`.plus_sequence`) and freehand reconstruction (:mod:`.reconstruct`); OpenIGTLink images,
poses and commands (:mod:`.igtl`: wire format :mod:`.igtl_wire`, connection :mod:`.igtl_link`,
image source and sim-server endpoint :mod:`.igtl_endpoints`); robot adapters (:mod:`.robots`:
interface and frame conversions :mod:`.robot_base`, UR / Franka / ROS 2 :mod:`.robot_hardware`);
and the simulated set-up of ``sonoservo serve-sim`` (:mod:`.serve_sim`, :mod:`.serve_sim_model`).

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
