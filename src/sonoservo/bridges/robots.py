"""Robot command interface and adapters to real (or simulated) robots.

Every adapter takes probe twists and returns probe poses, in SI units:

- ``send_twist(v, frame="probe", dt=None)``: ``v = (υ, ω)`` in m/s and rad/s. With
  ``frame="probe"`` it is the body twist of the probe frame F_p (SPEC §1: the controller's
  output); with ``frame="base"`` it is the same motion expressed in the robot base /
  reference axes, i.e. the velocity of the probe origin and the angular velocity, both in
  base coordinates — the convention of UR ``speedL`` and of Franka Cartesian velocities.
  ``dt`` is the control period the command is meant for (the simulator integrates over it;
  IGTL sends it along; real robots keep the velocity until the next command or their
  watchdog).
- ``pose()``: T_base_probe (4×4, m). ``wrench()``: (f, τ) in N and N·m acting on the probe,
  expressed in F_p at the probe origin, or None without a force sensor.
- ``stop()``, ``close()``; ``step(v, dt)`` (= ``send_twist(v, "probe", dt)``) for the safety
  supervisor in :mod:`sonoservo.servo.safety`.

Frame conversions (the probe mounted at ``T_tool_probe`` on the robot's tool/flange frame):
``ξ_tool = Ad(T_tool_probe) ξ_probe`` (body twists) and ``(υ_b, ω_b) = (R υ, R ω)`` with R the
orientation of the moving frame in the base. A wrench measured at the tool point in base
axes becomes, at the probe origin in probe axes, ``f_p = Rᵀ f``, ``τ_p = Rᵀ (τ + (p_tool − p_probe) × f)``.

Adapters: :class:`SimRobot` (free-flying probe, T ← T·exp(dt·v)), :class:`IGTLRobot`
(OpenIGTLink peer such as ``sonoservo serve-sim``), :class:`URRobot` (``ur_rtde``),
:class:`FrankaRobot` (``franky``), :class:`ROS2Robot` (``rclpy`` TwistStamped). The optional
packages are imported when an adapter is created, never at module import. Real-robot
adapters clamp the commanded speeds (``max_linear`` m/s, ``max_angular`` rad/s) keeping the
direction of the twist.
"""

from __future__ import annotations

import abc
import logging
import threading
import time

import numpy as np

from sonoservo import se3

__all__ = [
    "RobotInterface",
    "RobotError",
    "SimRobot",
    "IGTLRobot",
    "URRobot",
    "FrankaRobot",
    "ROS2Robot",
    "make_robot",
    "ROBOT_NAMES",
    "twist_probe_to_base",
    "twist_base_to_probe",
    "twist_probe_to_tool",
    "twist_tool_to_probe",
    "wrench_to_probe",
    "clamp_twist",
]

log = logging.getLogger(__name__)


class RobotError(RuntimeError):
    """A robot that cannot be reached or used; the message says which and why."""


# ---------------------------------------------------------------------------------------
# frame conversions (pure, tested on their own)
# ---------------------------------------------------------------------------------------
def _twist(v, name="twist") -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (6,):
        raise ValueError(f"{name} must have 6 components (υx, υy, υz, ωx, ωy, ωz), got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite components: {a}")
    return a


def _pose(T, name="pose") -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite 4×4 homogeneous matrix, got shape {T.shape}")
    return T


def twist_probe_to_base(T_base_probe, v_probe) -> np.ndarray:
    """Body twist in F_p → the same motion in base axes: (R υ, R ω)."""
    R = _pose(T_base_probe, "T_base_probe")[:3, :3]
    v = _twist(v_probe)
    return np.concatenate([R @ v[:3], R @ v[3:]])


def twist_base_to_probe(T_base_probe, v_base) -> np.ndarray:
    """Inverse of :func:`twist_probe_to_base`: (Rᵀ υ_b, Rᵀ ω_b)."""
    R = _pose(T_base_probe, "T_base_probe")[:3, :3]
    v = _twist(v_base)
    return np.concatenate([R.T @ v[:3], R.T @ v[3:]])


def twist_probe_to_tool(T_tool_probe, v_probe) -> np.ndarray:
    """Body twist of the probe → body twist of the tool carrying it: Ad(T_tool_probe) ξ_p."""
    return se3.adjoint(_pose(T_tool_probe, "T_tool_probe")) @ _twist(v_probe)


def twist_tool_to_probe(T_tool_probe, v_tool) -> np.ndarray:
    """Inverse of :func:`twist_probe_to_tool`."""
    return se3.adjoint(se3.inv(_pose(T_tool_probe, "T_tool_probe"))) @ _twist(v_tool)


def wrench_to_probe(T_base_probe, p_base_point, w_base) -> np.ndarray:
    """A wrench (f, τ) in base axes, τ taken about ``p_base_point`` → (f, τ) in probe axes
    about the probe origin."""
    T = _pose(T_base_probe, "T_base_probe")
    w = _twist(w_base, "wrench")
    f, tau = w[:3], w[3:]
    tau_p = tau + np.cross(np.asarray(p_base_point, float) - T[:3, 3], f)
    R = T[:3, :3]
    return np.concatenate([R.T @ f, R.T @ tau_p])


def clamp_twist(v, max_linear: float | None = None, max_angular: float | None = None) -> np.ndarray:
    """Scale the whole twist down (keeping its direction) so |υ| ≤ max_linear (m/s) and
    |ω| ≤ max_angular (rad/s); None disables a limit."""
    v = _twist(v)
    s = 1.0
    nl, na = np.linalg.norm(v[:3]), np.linalg.norm(v[3:])
    if max_linear is not None and nl > max_linear:
        s = min(s, max_linear / nl)
    if max_angular is not None and na > max_angular:
        s = min(s, max_angular / na)
    return v * s


# ---------------------------------------------------------------------------------------
# the interface
# ---------------------------------------------------------------------------------------
class RobotInterface(abc.ABC):
    """What the servo loop needs from a robot (SI units; see the module docstring)."""

    name = "robot"

    @abc.abstractmethod
    def send_twist(self, v, frame: str = "probe", dt: float | None = None) -> None:
        """Command the probe twist ``v`` (6,) m/s, rad/s in ``frame`` ("probe" or "base")."""

    @abc.abstractmethod
    def pose(self) -> np.ndarray:
        """T_base_probe (4×4, m)."""

    def wrench(self) -> np.ndarray | None:
        """(f, τ) (6,) N, N·m on the probe in F_p at its origin, or None (no sensor)."""
        return None

    @abc.abstractmethod
    def stop(self) -> None:
        """Command zero velocity."""

    def close(self) -> None:
        """Stop and release the connection (idempotent)."""
        if getattr(self, "_closed", False):
            return
        try:
            self.stop()
        finally:
            self._closed = True
            self._release()

    def _release(self) -> None:
        """Free what the adapter holds (connections, threads) after the final stop."""

    def step(self, v_probe, dt: float) -> None:
        """``send_twist(v_probe, "probe", dt)`` — the call the safety supervisor makes."""
        self.send_twist(v_probe, "probe", dt)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @staticmethod
    def _frame(frame: str) -> str:
        if frame not in ("probe", "base"):
            raise ValueError(f"frame must be 'probe' or 'base', got {frame!r}")
        return frame


def _limits(max_linear, max_angular):
    for nm, x in (("max_linear", max_linear), ("max_angular", max_angular)):
        if x is not None and (not np.isfinite(x) or x <= 0):
            raise ValueError(f"{nm} must be > 0 or None, got {x!r}")
    return max_linear, max_angular


# ---------------------------------------------------------------------------------------
# simulation
# ---------------------------------------------------------------------------------------
class SimRobot(RobotInterface):
    """A free-flying probe: each command moves it by ``T ← T·exp(dt·v_probe)``.

    Parameters
    ----------
    pose : initial T_base_probe (default identity).
    dt : default period (s) a command acts for.
    max_linear, max_angular : optional speed limits (m/s, rad/s).
    wrench_fn : optional ``f(T_base_probe) -> (6,)`` giving the simulated wrench.
    """

    name = "sim"

    def __init__(self, pose=None, dt: float = 0.04, max_linear: float | None = None,
                 max_angular: float | None = None, wrench_fn=None):
        self._T = np.eye(4) if pose is None else _pose(pose).copy()
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self.dt = float(dt)
        self.max_linear, self.max_angular = _limits(max_linear, max_angular)
        self.wrench_fn = wrench_fn
        self.last_twist = np.zeros(6)
        self.n_commands = 0

    def send_twist(self, v, frame: str = "probe", dt: float | None = None) -> None:
        frame = self._frame(frame)
        v = _twist(v)
        if frame == "base":
            v = twist_base_to_probe(self._T, v)
        v = clamp_twist(v, self.max_linear, self.max_angular)
        h = self.dt if dt is None else float(dt)
        if not np.isfinite(h) or h < 0:
            raise ValueError(f"dt must be ≥ 0 s, got {dt!r}")
        self._T = self._T @ se3.exp_twist(h * v)
        self.last_twist = v
        self.n_commands += 1

    def pose(self) -> np.ndarray:
        return self._T.copy()

    def set_pose(self, T) -> None:
        self._T = _pose(T).copy()

    def wrench(self):
        return None if self.wrench_fn is None else _twist(self.wrench_fn(self._T.copy()), "wrench")

    def stop(self) -> None:
        self.last_twist = np.zeros(6)


# ---------------------------------------------------------------------------------------
# OpenIGTLink peer
# ---------------------------------------------------------------------------------------
class IGTLRobot(RobotInterface):
    """Drives an OpenIGTLink peer (``sonoservo serve-sim``, a robot bridge) by ``ProbeVelocity``
    commands and reads the probe pose back from its ``ProbeToReference`` TRANSFORMs (see
    :mod:`sonoservo.bridges.igtl`). "base" is the reference frame of that pose.

    Parameters
    ----------
    host, port : the peer's server (ignored with ``link`` or ``source``).
    link : an :class:`~sonoservo.bridges.igtl.IGTLLink` to share; or
    source : an :class:`~sonoservo.bridges.igtl.IGTLImageSource` whose link to share (a pyigtl
        server serves one client: images and commands must use the same connection).
    pose_timeout : s to wait for the first pose in :meth:`pose`.
    """

    name = "igtl"

    def __init__(self, host: str = "127.0.0.1", port: int | None = None, *, link=None, source=None,
                 pose_name: str | None = None, connect_timeout: float = 5.0, pose_timeout: float = 2.0,
                 max_linear: float | None = None, max_angular: float | None = None):
        from sonoservo.bridges import igtl

        self._igtl = igtl
        if source is not None:
            link = source.link
        self._owns = link is None
        if link is None:
            link = igtl.IGTLLink.connect(host, igtl.DEFAULT_PORT if port is None else port,
                                         timeout=connect_timeout)
        self.link = link
        self.pose_name = pose_name or (getattr(source, "pose_name", None) or igtl.POSE_NAME)
        self.pose_timeout = float(pose_timeout)
        self.max_linear, self.max_angular = _limits(max_linear, max_angular)
        self.seq = 0
        self._closed = False

    def send_twist(self, v, frame: str = "probe", dt: float | None = None) -> None:
        frame = self._frame(frame)
        v = clamp_twist(v, self.max_linear, self.max_angular)
        self.seq += 1
        ok = self.link.send_string(self._igtl.VELOCITY_NAME, self._igtl.encode_twist(v, frame, self.seq, dt))
        if not ok:
            raise RobotError(f"IGTL robot {self.link.host}:{self.link.port}: not connected, "
                             f"command {self.seq} not sent")

    def send_target(self, T) -> None:
        """Send a target probe pose (4×4, m) as TRANSFORM ``TargetToReference``."""
        if not self.link.send_transform(self._igtl.TARGET_NAME, _pose(T)):
            raise RobotError(f"IGTL robot {self.link.host}:{self.link.port}: not connected")

    def pose(self) -> np.ndarray:
        got = self.link.latest_transform(self.pose_name)
        if got is None:
            got = self.link.wait_transform(self.pose_name, self.pose_timeout)
        if got is None:
            raise RobotError(f"IGTL robot {self.link.host}:{self.link.port}: no TRANSFORM "
                             f"{self.pose_name!r} received within {self.pose_timeout:g} s")
        return got[0]

    def pose_timestamp(self) -> float | None:
        got = self.link.latest_transform(self.pose_name)
        return None if got is None else got[1]

    def wrench(self):
        got = self.link.latest_string(self._igtl.WRENCH_NAME)
        if got is None:
            return None
        try:
            return self._igtl.decode_wrench(got[0])
        except ValueError as exc:
            log.warning("IGTL robot: ignoring a bad %s message (%s)", self._igtl.WRENCH_NAME, exc)
            return None

    def stop(self) -> None:
        if self._closed or not self.link.connected:
            return
        self.seq += 1
        self.link.send_string(self._igtl.VELOCITY_NAME, self._igtl.encode_twist(np.zeros(6), "probe", self.seq, None))

    def _release(self) -> None:
        if self._owns:
            time.sleep(0.02)  # let pyigtl's thread flush the stop command
            self.link.close()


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
        self.T_flange_probe = np.eye(4) if tcp_to_probe is None else _pose(tcp_to_probe, "tcp_to_probe").copy()
        if not np.isfinite(acceleration) or acceleration <= 0:
            raise ValueError(f"acceleration must be > 0 m/s², got {acceleration!r}")
        self.acceleration = float(acceleration)
        self.max_linear, self.max_angular = _limits(max_linear, max_angular)
        self._watchdog = False
        if watchdog_hz is not None and hasattr(control, "setWatchdog"):
            self._watchdog = bool(control.setWatchdog(float(watchdog_hz)))
        self._closed = False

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
        self.T_flange_probe = np.eye(4) if ee_to_probe is None else _pose(ee_to_probe, "ee_to_probe").copy()
        if not np.isfinite(hold) or hold <= 0:
            raise ValueError(f"hold must be > 0 s, got {hold!r}")
        self.hold = float(hold)
        self.max_linear, self.max_angular = _limits(max_linear, max_angular)
        self._closed = False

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
            from rclpy.executors import SingleThreadedExecutor
            from geometry_msgs.msg import PoseStamped, TwistStamped, WrenchStamped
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
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
            self._thread = threading.Thread(target=self._spin, name=f"{node_name}-spin", daemon=True)
            self._thread.start()
        except Exception:
            rclpy.shutdown(context=self.context)
            raise
        self.twist_topic, self.pose_topic, self.wrench_topic = twist_topic, pose_topic, wrench_topic
        self.probe_frame_id, self.base_frame_id = probe_frame_id, base_frame_id
        self.pose_timeout = float(pose_timeout)
        self.max_linear, self.max_angular = _limits(max_linear, max_angular)
        self._closed = False

    def _spin(self):
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except Exception as exc:  # the context was shut down under us
            log.debug("ROS2Robot spin ended: %s", exc)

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
        import rclpy

        try:
            rclpy.shutdown(context=self.context)
        except Exception as exc:
            log.debug("ROS2Robot shutdown: %s", exc)
        self._thread.join(timeout=2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


# ---------------------------------------------------------------------------------------
# factory
# ---------------------------------------------------------------------------------------
ROBOT_NAMES = {"sim": SimRobot, "igtl": IGTLRobot, "ur": URRobot, "franka": FrankaRobot, "ros2": ROS2Robot}


def make_robot(name: str, **kw) -> RobotInterface:
    """Make a robot adapter by name: ``sim`` (default), ``igtl``, ``ur``, ``franka``, ``ros2``;
    keywords go to the adapter."""
    key = str(name).strip().lower()
    if key not in ROBOT_NAMES:
        raise ValueError(f"unknown robot {name!r}; expected one of {', '.join(ROBOT_NAMES)}")
    return ROBOT_NAMES[key](**kw)
