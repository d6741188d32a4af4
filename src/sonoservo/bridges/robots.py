"""Robot command interface and adapters to real (or simulated) robots.

Every adapter takes probe twists and returns probe poses, in SI units:

- ``send_twist(v, frame="probe", dt=None)``: ``v = (υ, ω)`` in m/s and rad/s. With
  ``frame="probe"`` it is the body twist of the probe frame F_p (docs/MODEL.md §1: the controller's
  output); with ``frame="base"`` it is the same motion expressed in the robot base /
  reference axes, i.e. the velocity of the probe origin and the angular velocity, both in
  base coordinates — the convention of UR ``speedL`` and of Franka Cartesian velocities.
  ``dt`` is the control period the command is meant for (the simulator integrates over it;
  IGTL sends it along; real robots keep the velocity until the next command or their
  watchdog).
- ``pose()``: T_base_probe (4×4, m). ``wrench()``: (f, τ) in N and N·m acting on the probe,
  expressed in F_p at the probe origin, or None without a force sensor.
- ``stop()``, ``close()``; ``step(v, dt)`` (= ``send_twist(v, "probe", dt=dt)``, then returns
  ``pose()``): every adapter is a :class:`~sonoservo.sim.carriers.ProbeCarrier`, the protocol
  of the simulated carriers, and the safety supervisor in :mod:`sonoservo.servo.safety`
  drives it so.

The interface, the frame conversions (``twist_probe_to_base``, ``wrench_to_probe``, …) and the
speed clamp live in :mod:`sonoservo.bridges.robot_base`, the hardware adapters in
:mod:`sonoservo.bridges.robot_hardware`; this module holds the simulated and OpenIGTLink
adapters and the factory, and re-exports the rest.

Adapters: :class:`SimRobot` (free-flying probe, T ← T·exp(dt·v), a
:class:`~sonoservo.sim.carriers.FreeProbe`), :class:`IGTLRobot`
(OpenIGTLink peer such as ``sonoservo serve-sim``), :class:`URRobot` (``ur_rtde``),
:class:`FrankaRobot` (``franky``), :class:`ROS2Robot` (``rclpy`` TwistStamped). The optional
packages are imported when an adapter is created, never at module import. Real-robot
adapters clamp the commanded speeds (``max_linear`` m/s, ``max_angular`` rad/s) keeping the
direction of the twist.
"""

from __future__ import annotations

import logging

import numpy as np

from sonoservo.bridges import robot_base, robot_hardware
from sonoservo.bridges.robot_base import *  # noqa: F401,F403 (the interface and frame conversions)
from sonoservo.bridges.robot_base import _limits, _pose, _twist
from sonoservo.bridges.robot_hardware import *  # noqa: F401,F403 (UR, Franka, ROS 2)
from sonoservo.sim.carriers import FreeProbe

__all__ = ["SimRobot", "IGTLRobot", "make_robot", "ROBOT_NAMES", *robot_base.__all__, *robot_hardware.__all__]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# simulation
# ---------------------------------------------------------------------------------------
class SimRobot(RobotInterface):
    """A free-flying probe: each command moves it by ``T ← T·exp(dt·v_probe)``, integrated
    by a :class:`~sonoservo.sim.carriers.FreeProbe` (:attr:`probe`).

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
        self.probe = FreeProbe(np.eye(4) if pose is None else _pose(pose))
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
            v = twist_base_to_probe(self.probe.T, v)
        v = clamp_twist(v, self.max_linear, self.max_angular)
        h = self.dt if dt is None else float(dt)
        if not np.isfinite(h) or h < 0:
            raise ValueError(f"dt must be ≥ 0 s, got {dt!r}")
        self.probe.step(v, h)
        self.last_twist = v
        self.n_commands += 1

    def pose(self) -> np.ndarray:
        return self.probe.T.copy()

    def set_pose(self, T) -> None:
        self.probe.T = _pose(T).copy()

    def wrench(self):
        return None if self.wrench_fn is None else _twist(self.wrench_fn(self.probe.T.copy()), "wrench")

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
            self.link.close(flush_timeout=1.0)  # the stop command queued last must reach the peer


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
