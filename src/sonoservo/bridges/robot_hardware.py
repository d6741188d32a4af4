"""Hardware robot adapters: Universal Robots (:class:`URRobot`, ``ur_rtde``), Franka
(:class:`FrankaRobot`, ``franky``) and ROS 2 (:class:`ROS2Robot`, ``rclpy`` TwistStamped).

They implement :class:`~sonoservo.bridges.robot_base.RobotInterface` (the command contract is
in :mod:`sonoservo.bridges.robots`). The optional packages are imported when an adapter is
created, never at module import. Commanded speeds are clamped (``max_linear`` m/s,
``max_angular`` rad/s) keeping the direction of the twist.
"""

from __future__ import annotations

import abc
import logging
import threading

import numpy as np

from sonoservo import se3
from sonoservo.bridges.robot_base import (
    RobotError,
    RobotInterface,
    _limits,
    _pose,
    _twist,
    clamp_twist,
    twist_base_to_probe,
    twist_probe_to_base,
    twist_probe_to_tool,
    wrench_to_probe,
)

__all__ = ["URRobot", "FrankaRobot", "ROS2Robot"]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# Universal Robots (ur_rtde)
# ---------------------------------------------------------------------------------------
def _flange_base_twist(T_b_f, T_f_probe, v, frame, max_linear, max_angular) -> np.ndarray:
    """The flange (TCP / end-effector) twist in base axes that realises ``v``.

    ``v`` is a probe-frame twist (``frame="probe"``) or a base-frame one (``"base"``); it is
    clamped to the speed limits in the probe frame, then carried to the flange and
    expressed in base axes (the velocity interface of UR speedL and franky).
    """
    v = _twist(v)
    if frame == "base":
        v = twist_base_to_probe(T_b_f @ T_f_probe, v)
    v = clamp_twist(v, max_linear, max_angular)
    return twist_probe_to_base(T_b_f, twist_probe_to_tool(T_f_probe, v))


class _FlangeRobot(RobotInterface):
    """An arm commanded by a flange (TCP / end-effector) twist in base axes, with the probe
    at ``T_flange_probe`` on the flange; subclasses read the flange pose and wrench."""

    T_flange_probe: np.ndarray

    @abc.abstractmethod
    def flange_pose(self) -> np.ndarray:
        """T_base_flange (4×4, m)."""

    @abc.abstractmethod
    def _flange_wrench(self) -> np.ndarray:
        """The measured wrench (6,) in base axes at the flange origin (N, N·m)."""

    def _setup(self, flange_to_probe, name: str, max_linear, max_angular) -> None:
        """The probe on the flange (T_flange_probe, identity when None), the speed limits
        (m/s, rad/s) and the open state, as both arms set them up."""
        self.T_flange_probe = np.eye(4) if flange_to_probe is None else _pose(flange_to_probe, name).copy()
        self.max_linear, self.max_angular = _limits(max_linear, max_angular)
        self._closed = False

    def pose(self) -> np.ndarray:
        return self.flange_pose() @ self.T_flange_probe

    def base_twist(self, v, frame: str = "probe", T_base_flange=None) -> np.ndarray:
        """The flange twist in base axes (the arm's velocity command) that realises ``v``."""
        T_b_f = self.flange_pose() if T_base_flange is None else _pose(T_base_flange)
        return _flange_base_twist(T_b_f, self.T_flange_probe, v, self._frame(frame),
                                  self.max_linear, self.max_angular)

    def wrench(self) -> np.ndarray:
        T_b_f = self.flange_pose()
        return wrench_to_probe(T_b_f @ self.T_flange_probe, T_b_f[:3, 3], self._flange_wrench())


class URRobot(_FlangeRobot):
    """A Universal Robots arm through ``ur_rtde``: ``speedL`` with the twist converted to base
    axes at the TCP, pose from ``getActualTCPPose``, wrench from ``getActualTCPForce`` (base
    axes at the TCP, as UR reports it).

    Parameters
    ----------
    host : the robot's address.
    tcp_to_probe : T_tcp_probe (4×4, m), the probe frame on the configured TCP (identity when
        the TCP is set to the probe frame on the teach pendant).
    acceleration : speedL acceleration (m/s²).
    max_linear, max_angular : speed limits (default 0.05 m/s, 0.5 rad/s).
    watchdog_hz : minimum command rate; the controller stops the robot below it (None: off).
    control, receive : already-made ``RTDEControlInterface`` / ``RTDEReceiveInterface`` (or
        stand-ins with the same methods, for tests); made from ``host`` when omitted.
    """

    name = "ur"

    def __init__(self, host: str | None = None, *, tcp_to_probe=None, acceleration: float = 0.5,
                 max_linear: float | None = 0.05, max_angular: float | None = 0.5,
                 watchdog_hz: float | None = 10.0, control=None, receive=None):
        if control is None or receive is None:
            try:
                import rtde_control
                import rtde_receive
            except ImportError:
                raise RobotError("the UR adapter needs the 'ur_rtde' package (pip install ur-rtde, "
                                 "or the project's 'ur' extra)") from None
            if host is None:
                raise ValueError("URRobot needs host= (the robot's IP address)")
            try:
                if receive is None:
                    receive = rtde_receive.RTDEReceiveInterface(host)
                if control is None:
                    control = rtde_control.RTDEControlInterface(host)
            except RuntimeError as exc:
                raise RobotError(f"UR robot at {host}: cannot connect ({exc})") from None
        self.control, self.receive = control, receive
        if not np.isfinite(acceleration) or acceleration <= 0:
            raise ValueError(f"acceleration must be > 0 m/s², got {acceleration!r}")
        self.acceleration = float(acceleration)
        self._setup(tcp_to_probe, "tcp_to_probe", max_linear, max_angular)
        self._watchdog = False
        if watchdog_hz is not None and hasattr(control, "setWatchdog"):
            self._watchdog = bool(control.setWatchdog(float(watchdog_hz)))

    def flange_pose(self) -> np.ndarray:
        """T_base_tcp (4×4, m) from ``getActualTCPPose`` (x, y, z, rx, ry, rz)."""
        return se3.pose_from_vector(np.asarray(self.receive.getActualTCPPose(), dtype=float))

    def _flange_wrench(self) -> np.ndarray:
        return np.asarray(self.receive.getActualTCPForce(), dtype=float)  # base axes, at the TCP

    def send_twist(self, v, frame: str = "probe", dt: float | None = None) -> None:
        xd = self.base_twist(v, frame)   # the speedL vector: TCP velocity in base axes
        if self._watchdog and hasattr(self.control, "kickWatchdog"):
            self.control.kickWatchdog()
        if self.control.speedL([float(x) for x in xd], self.acceleration, 0.0) is False:
            raise RobotError("UR robot refused speedL (is the robot in remote control and running?)")

    def stop(self) -> None:
        if not self._closed:
            self.control.speedStop(10.0 * self.acceleration)

    def _release(self) -> None:
        try:
            if hasattr(self.control, "stopScript"):
                self.control.stopScript()
        finally:
            for c in (self.control, self.receive):
                if hasattr(c, "disconnect"):
                    c.disconnect()


# ---------------------------------------------------------------------------------------
# Franka (franky)
# ---------------------------------------------------------------------------------------
class FrankaRobot(_FlangeRobot):
    """A Franka arm through ``franky``: each twist becomes an asynchronous
    ``CartesianVelocityMotion`` (end-effector velocity in base axes) held for ``hold``
    seconds — the watchdog: the robot stops by itself when commands stop coming.

    Parameters
    ----------
    host : the robot's (or ``franky-sim``'s) address.
    ee_to_probe : T_ee_probe (4×4, m), the probe on franky's end-effector frame.
    dynamics_factor : franky's relative dynamics factor (0, 1].
    hold : s each command is held for.
    max_linear, max_angular : speed limits (default 0.05 m/s, 0.5 rad/s).
    robot : an existing ``franky.Robot`` (or stand-in) instead of connecting to ``host``.
    """

    name = "franka"

    def __init__(self, host: str | None = None, *, ee_to_probe=None, dynamics_factor: float = 0.2,
                 hold: float = 0.1, max_linear: float | None = 0.05, max_angular: float | None = 0.5,
                 robot=None, recover: bool = True):
        try:
            import franky
        except ImportError:
            raise RobotError("the Franka adapter needs the 'franky' package (pip install franky-control, "
                             "or the project's 'franka' extra)") from None
        self._franky = franky
        if robot is None:
            if host is None:
                raise ValueError("FrankaRobot needs host= (the robot's address)")
            try:
                robot = franky.Robot(host, realtime_config=franky.RealtimeConfig.Ignore)
            except Exception as exc:  # franky raises its own NetworkException / IncompatibleVersion
                raise RobotError(f"Franka robot at {host}: cannot connect ({exc})") from None
        self.robot = robot
        if not 0 < dynamics_factor <= 1:
            raise ValueError(f"dynamics_factor must be in (0, 1], got {dynamics_factor!r}")
        self.robot.relative_dynamics_factor = float(dynamics_factor)
        if recover and hasattr(self.robot, "recover_from_errors"):
            self.robot.recover_from_errors()
        if not np.isfinite(hold) or hold <= 0:
            raise ValueError(f"hold must be > 0 s, got {hold!r}")
        self.hold = float(hold)
        self._setup(ee_to_probe, "ee_to_probe", max_linear, max_angular)

    def flange_pose(self) -> np.ndarray:
        """T_base_ee (4×4, m)."""
        return np.asarray(self.robot.current_cartesian_state.pose.end_effector_pose.matrix, dtype=float)

    def _flange_wrench(self) -> np.ndarray:
        """External wrench estimate ``O_F_ext_hat_K`` (base axes, at the stiffness frame K =
        the end effector)."""
        return np.asarray(self.robot.state.O_F_ext_hat_K, dtype=float)

    def send_twist(self, v, frame: str = "probe", dt: float | None = None) -> None:
        fr = self._franky
        xd = self.base_twist(v, frame)
        motion = fr.CartesianVelocityMotion(fr.Twist(xd[:3], xd[3:]),
                                            duration=fr.Duration(int(round(self.hold * 1000))))
        self.robot.move(motion, asynchronous=True)

    def stop(self, timeout: float = 2.0) -> None:
        if self._closed:
            return
        fr = self._franky
        self.robot.move(fr.CartesianVelocityMotion(fr.Twist([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
                                                   duration=fr.Duration(1)), asynchronous=True)
        if hasattr(self.robot, "join_motion"):
            self.robot.join_motion(timeout=timeout)


# ---------------------------------------------------------------------------------------
# ROS 2 (rclpy)
# ---------------------------------------------------------------------------------------
def _matrix_from_pose_msg(p) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    q = [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = [p.position.x, p.position.y, p.position.z]
    return T


class ROS2Robot(RobotInterface):
    """Publishes probe twists as ``geometry_msgs/TwistStamped`` (``header.frame_id`` names the
    frame they are expressed in) and reads the probe pose from a ``geometry_msgs/PoseStamped``
    topic and the wrench from a ``geometry_msgs/WrenchStamped`` topic (F_p, probe origin).

    Uses its own rclpy context and a spinning thread, so it coexists with other nodes.

    Parameters
    ----------
    twist_topic : where twists go (e.g. MoveIt Servo's ``/servo_node/delta_twist_cmds``).
    pose_topic, wrench_topic : optional inputs.
    probe_frame_id, base_frame_id : frame ids written for ``frame="probe"`` / ``"base"``.
    """

    name = "ros2"

    def __init__(self, twist_topic: str = "/sonoservo/probe_twist", *, pose_topic: str | None = "/sonoservo/probe_pose",
                 wrench_topic: str | None = None, probe_frame_id: str = "probe", base_frame_id: str = "base",
                 node_name: str = "sonoservo_robot", qos_depth: int = 10, pose_timeout: float = 2.0,
                 max_linear: float | None = None, max_angular: float | None = None):
        try:
            import rclpy
            from geometry_msgs.msg import PoseStamped, TwistStamped, WrenchStamped

            from sonoservo.bridges.ros2_node import spin_in_thread
        except ImportError as exc:
            raise RobotError(f"the ROS 2 adapter needs rclpy and geometry_msgs (pip install ros-rclpy "
                             f"ros-geometry-msgs ros-rmw-fastrtps-cpp, or a ROS 2 install): {exc}") from None
        self._TwistStamped = TwistStamped
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        try:
            self.node = rclpy.create_node(node_name, context=self.context)
            self.publisher = self.node.create_publisher(TwistStamped, twist_topic, qos_depth)
            self._lock = threading.Lock()
            self._pose = None
            self._wrench = None
            self._pose_event = threading.Event()
            if pose_topic:
                self.node.create_subscription(PoseStamped, pose_topic, self._on_pose, qos_depth)
            if wrench_topic:
                self.node.create_subscription(WrenchStamped, wrench_topic, self._on_wrench, qos_depth)
            self.executor, self._thread = spin_in_thread(self.context, self.node, node_name)
        except Exception:
            rclpy.shutdown(context=self.context)
            raise
        self.twist_topic, self.pose_topic, self.wrench_topic = twist_topic, pose_topic, wrench_topic
        self.probe_frame_id, self.base_frame_id = probe_frame_id, base_frame_id
        self.pose_timeout = float(pose_timeout)
        self.max_linear, self.max_angular = _limits(max_linear, max_angular)
        self._closed = False

    def _on_pose(self, msg):
        with self._lock:
            self._pose = _matrix_from_pose_msg(msg.pose)
        self._pose_event.set()

    def _on_wrench(self, msg):
        f, t = msg.wrench.force, msg.wrench.torque
        with self._lock:
            self._wrench = np.array([f.x, f.y, f.z, t.x, t.y, t.z])

    def send_twist(self, v, frame: str = "probe", dt: float | None = None) -> None:
        frame = self._frame(frame)
        v = clamp_twist(v, self.max_linear, self.max_angular)
        msg = self._TwistStamped()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.header.frame_id = self.probe_frame_id if frame == "probe" else self.base_frame_id
        msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = (float(x) for x in v[:3])
        msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = (float(x) for x in v[3:])
        self.publisher.publish(msg)

    def pose(self) -> np.ndarray:
        if not self.pose_topic:
            raise RobotError("ROS2Robot was made without pose_topic: no pose to read")
        if not self._pose_event.wait(self.pose_timeout):
            raise RobotError(f"ROS2Robot: no PoseStamped on {self.pose_topic!r} within {self.pose_timeout:g} s")
        with self._lock:
            return self._pose.copy()

    def wrench(self):
        with self._lock:
            return None if self._wrench is None else self._wrench.copy()

    def stop(self) -> None:
        if not self._closed:
            self.send_twist(np.zeros(6), "probe")

    def _release(self) -> None:
        from sonoservo.bridges.ros2_node import shutdown_node

        shutdown_node(self.context, self.node, self.executor, self._thread, "ROS2Robot")
