"""A ROS 2 image source for the live loop (``sonoservo run --source ros2``): B-mode frames from a
``sensor_msgs/Image`` topic, the probe pose from a ``geometry_msgs/PoseStamped`` topic, and the
run's state on a ``std_msgs/String`` status topic (JSON).

:class:`ROS2ImageSource` offers what :func:`~sonoservo.tasks.live.run_live` takes from a source,
as :class:`~sonoservo.bridges.igtl.IGTLImageSource` does: ``wait_frame(timeout, newest)`` →
:class:`~sonoservo.bridges.igtl_endpoints.IGTLFrame` (image [v, u] float32, pixel spacing m,
timestamp s, measured pose 4×4 m), ``desired_frame(timeout)``, ``latest_pose()``, ``close()``;
the twists go out through :class:`~sonoservo.bridges.robot_hardware.ROS2Robot`
(``geometry_msgs/TwistStamped``).

Units and conventions (SI, as the rest of the API):

- images: encodings ``mono8``/``8UC1``, ``mono16``/``16UC1``, ``32FC1``, ``64FC1`` (values as
  sent, ``is_bigendian`` and the row ``step`` honoured; the live loop maps a stream off the
  0–255 scale, ``LiveConfig.intensity_range``); any other encoding is refused with an error
  naming it. sensor_msgs/Image carries no pixel size: it is a parameter
  (``pixel_size``, (s_u, s_v) m).
- timestamps: ``header.stamp`` (s) is the acquisition time of a frame and of a pose; a zero
  stamp (a driver that sets none) is replaced by the arrival time (``time.time()``), and the
  pose received just before the image is its pose (``timestamp_source`` = ``"arrival"``).
- poses: T_reference_probe from ``PoseStamped.pose`` (position m, unit quaternion x, y, z, w);
  a frame takes the pose of the same stamp (within 1 µs, waiting up to ``pose_wait`` s for it),
  else the newest one not after it.
- the desired view (``desired_frame``): the newest message of the desired-image topic, which is
  subscribed *transient local* (latched: publish it with ``durability: transient_local``).

The node's parameters (``ros2 param list``) are declared with the constructor's arguments as
their defaults, so ``--ros-args -p NAME:=VALUE`` (``ros_args``) or a parameter file overrides
them: ``image_topic``, ``pose_topic`` (``""``: none), ``desired_topic``, ``status_topic``,
``twist_topic``, ``probe_frame_id``, ``pixel_size`` (m).

The rclpy packages are imported when a source is made, never at module import; without them
:class:`ROS2SourceError` says which to install.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque

import numpy as np

from sonoservo.bridges.igtl_endpoints import IGTLFrame, centred_image_to_probe
from sonoservo.features.sensor import FrameError

__all__ = ["ROS2ImageSource", "ROS2SourceError", "ImageEncodingError", "ENCODINGS", "image_from_msg",
           "pose_from_msg", "stamp_seconds", "require_ros2"]

log = logging.getLogger(__name__)

#: sensor_msgs/Image encodings taken (grey levels): name → numpy dtype (little-endian)
ENCODINGS = {"mono8": "u1", "8UC1": "u1", "mono16": "u2", "16UC1": "u2", "32FC1": "f4", "64FC1": "f8"}

#: ROS packages the source needs (import name → pip name)
_PACKAGES = {"rclpy": "ros-rclpy", "sensor_msgs.msg": "ros-sensor-msgs", "std_msgs.msg": "ros-std-msgs",
             "geometry_msgs.msg": "ros-geometry-msgs"}

_STAMP_TOL = 1e-6  # s: a pose "of the same stamp" as an image


class ROS2SourceError(RuntimeError):
    """The ROS 2 source cannot run: rclpy or a message package missing, bad ROS arguments."""


class ImageEncodingError(FrameError):
    """A sensor_msgs/Image whose encoding or layout is not grey levels this source reads."""


def require_ros2() -> None:
    """Import the packages the source needs; :class:`ROS2SourceError` naming the missing ones
    and how to install them (``pip install 'sonoservo[ros2]'``).

    >>> try:
    ...     require_ros2()
    ... except ROS2SourceError as exc:
    ...     assert "pip install" in str(exc)
    """
    import importlib

    missing = []
    for mod, pkg in _PACKAGES.items():
        try:
            importlib.import_module(mod)
        except ImportError as exc:
            missing.append(f"{mod.split('.')[0]} ({pkg}: {exc})")
    if missing:
        raise ROS2SourceError("the ROS 2 source needs " + ", ".join(missing) + ": pip install 'sonoservo[ros2]' "
                              "(ros-rclpy ros-sensor-msgs ros-std-msgs ros-geometry-msgs "
                              "ros-rmw-fastrtps-cpp), or source a ROS 2 install")


def stamp_seconds(stamp) -> float:
    """A ``builtin_interfaces/Time`` (``sec``, ``nanosec``) in seconds (float).

    >>> from types import SimpleNamespace as NS
    >>> stamp_seconds(NS(sec=12, nanosec=500_000_000))
    12.5
    """
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def image_from_msg(msg, topic: str = "image") -> np.ndarray:
    """The grey levels of a ``sensor_msgs/Image`` as float32 [v, u] (shape (height, width)).

    Honours ``encoding`` (:data:`ENCODINGS`), ``is_bigendian`` and the row stride ``step``
    (bytes, ≥ width × bytes per pixel). :class:`ImageEncodingError` names the topic and the
    encoding (or the size) that does not fit.

    >>> from types import SimpleNamespace as NS
    >>> m = NS(height=2, width=3, encoding="mono8", is_bigendian=0, step=4, data=bytes(range(8)))
    >>> image_from_msg(m).tolist()
    [[0.0, 1.0, 2.0], [4.0, 5.0, 6.0]]
    """
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise ImageEncodingError(f"sensor_msgs/Image on {topic!r}: encoding {enc!r} is not supported; grey "
                                 f"levels expected: {', '.join(ENCODINGS)} (convert colour or Bayer images "
                                 f"to mono first, e.g. with image_proc)")
    dt = np.dtype(ENCODINGS[enc]).newbyteorder(">" if msg.is_bigendian else "<")
    H, W, step = int(msg.height), int(msg.width), int(msg.step)
    if H < 1 or W < 1:
        raise ImageEncodingError(f"sensor_msgs/Image on {topic!r}: empty image ({W}×{H} pixels)")
    if step < W * dt.itemsize:
        raise ImageEncodingError(f"sensor_msgs/Image on {topic!r}: step {step} bytes is less than width {W} × "
                                 f"{dt.itemsize} bytes ({enc})")
    try:
        buf = np.frombuffer(msg.data, np.uint8)  # rclpy's array('B'), bytes: no copy
    except TypeError:  # a list of ints
        buf = np.asarray(msg.data, np.uint8).ravel()
    if buf.size < H * step:
        raise ImageEncodingError(f"sensor_msgs/Image on {topic!r}: {buf.size} bytes of data, height {H} × step "
                                 f"{step} = {H * step} expected")
    rows = buf[:H * step].reshape(H, step)[:, :W * dt.itemsize]
    return np.ascontiguousarray(rows).view(dt).reshape(H, W).astype(np.float32)


def pose_from_msg(pose) -> np.ndarray:
    """A ``geometry_msgs/Pose`` (position m, quaternion x, y, z, w) as T (4×4, m). The quaternion
    is normalised; a zero or non-finite one raises ValueError naming it.

    >>> from types import SimpleNamespace as NS
    >>> p = NS(position=NS(x=0.1, y=0.0, z=0.0), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0))
    >>> pose_from_msg(p)[:3, 3].tolist()
    [0.1, 0.0, 0.0]
    """
    from scipy.spatial.transform import Rotation

    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w], float)
    t = np.array([pose.position.x, pose.position.y, pose.position.z], float)
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and n > 1e-9):
        raise ValueError(f"PoseStamped: a finite position and a non-zero quaternion expected, got position "
                         f"{t.tolist()}, quaternion (x, y, z, w) {q.tolist()}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / n).as_matrix()
    T[:3, 3] = t
    return T


def _qos(reliable: bool, depth: int, latched: bool = False):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class _Stats:
    """Latency of the frames (s): transport = arrival − stamp, age = handed to the loop − stamp."""

    def __init__(self):
        self.transport, self.age = [], []

    def add(self, stamp, arrival, used) -> None:
        if len(self.age) < 100_000:
            self.transport.append(arrival - stamp)
            self.age.append(used - stamp)

    def summary(self) -> dict | None:
        if not self.age:
            return None
        tr, ag = np.asarray(self.transport), np.asarray(self.age)
        r = lambda x: round(float(x), 6)  # noqa: E731
        return {"frames": len(ag), "transport_mean": r(tr.mean()), "transport_max": r(tr.max()),
                "age_mean": r(ag.mean()), "age_median": r(np.median(ag)), "age_max": r(ag.max())}


class ROS2ImageSource:
    """Frames and probe poses from ROS 2 topics, for :func:`~sonoservo.tasks.live.run_live`.

    Parameters (each also a ROS parameter of the node, these values its defaults)
    ----------
    image_topic : ``sensor_msgs/Image`` topic of the B-mode frames (best-effort subscription,
        which takes reliable and best-effort publishers alike).
    pose_topic : ``geometry_msgs/PoseStamped`` topic of T_reference_probe (m); None or ``""``:
        no pose (the robot's odometry is then needed).
    desired_topic : ``sensor_msgs/Image`` topic of the desired view (transient local), read by
        :meth:`desired_frame`; None or ``""``: none.
    status_topic : ``std_msgs/String`` topic of the run's state as JSON (``state``, ``reason``,
        ``message``, ``frames``, ``time``); None or ``""``: none.
    twist_topic, probe_frame_id : declared for the robot adapter that sends the twists
        (:attr:`params`; this class publishes no twist).
    pixel_size : (s_u, s_v) m of the image pixels (sensor_msgs/Image has none); None: the ROS
        parameter must give it, else ValueError.
    node_name : the node's name. ros_args : ROS arguments (``["-p", "image_topic:=/us/image"]``,
        ``["--params-file", "p.yaml"]``, remappings), the part of a command line after
        ``--ros-args``.
    pose_wait : s to wait for the pose of an image's stamp once poses come. qos_depth : the
        subscriptions' history depth (frames kept: the ring :meth:`wait_frame` reads).

    Raises :class:`ROS2SourceError` without rclpy or on bad ``ros_args``, ValueError on a bad
    parameter (named with its value).

    Example (with a publisher on ``/us/image``)::

        src = ROS2ImageSource("/us/image", pixel_size=(0.3e-3, 0.3e-3))
        frame = src.wait_frame(2.0)      # IGTLFrame: image [v, u], spacing (m), timestamp (s), pose
        src.publish_status("stopped", reason="converged")
        src.close()
    """

    name = "ros2"

    def __init__(self, image_topic: str = "/sonoservo/image", *, pose_topic: str | None = "/sonoservo/probe_pose",
                 desired_topic: str | None = "/sonoservo/desired_image", status_topic: str | None = "/sonoservo/status",
                 twist_topic: str = "/sonoservo/probe_twist", probe_frame_id: str = "probe", pixel_size=None,
                 node_name: str = "sonoservo_run", ros_args=None, pose_wait: float = 0.05, qos_depth: int = 10):
        require_ros2()
        import rclpy

        from sonoservo.bridges.ros2_node import spin_in_thread

        if not (math.isfinite(pose_wait) and pose_wait >= 0):
            raise ValueError(f"pose_wait must be ≥ 0 s, got {pose_wait!r}")
        if int(qos_depth) != qos_depth or qos_depth < 1:
            raise ValueError(f"qos_depth must be an integer ≥ 1, got {qos_depth!r}")
        self.pose_wait, self.qos_depth = float(pose_wait), int(qos_depth)
        args = ["sonoservo"] + (["--ros-args", *ros_args] if ros_args else [])
        self.context = rclpy.Context()
        try:
            rclpy.init(args=args, context=self.context)
        except Exception as exc:  # rclpy's UnknownROSArgsError, RCLError
            raise ROS2SourceError(f"--ros-args {' '.join(ros_args or [])}: rclpy refused them "
                                  f"({type(exc).__name__}: {exc})") from None
        self._cond = threading.Condition()
        self._frames: deque = deque(maxlen=self.qos_depth)  # (index, msg, arrival wall time, pose seq)
        self._poses: deque = deque(maxlen=max(50, 4 * self.qos_depth))  # (stamp s, T, arrival seq)
        self._desired = None
        self._n_images = self._n_poses = self._bad_poses = 0
        self._last_index: int | None = None
        self.timestamp_source: str | None = None
        self.stats = _Stats()
        self.state = None
        self._returned = 0
        self._closed = False
        try:
            self.node = rclpy.create_node(node_name, context=self.context)
            self.params = self._declare(dict(image_topic=image_topic, pose_topic=pose_topic or "",
                                             desired_topic=desired_topic or "", status_topic=status_topic or "",
                                             twist_topic=twist_topic, probe_frame_id=probe_frame_id),
                                        pixel_size)
            self._subscribe()
            self.executor, self._thread = spin_in_thread(self.context, self.node, node_name)
        except BaseException:
            rclpy.shutdown(context=self.context)
            raise
        self.publish_status("starting")

    # -- set-up ---------------------------------------------------------------------------
    def _declare(self, strings: dict, pixel_size) -> dict:
        """Declare the node's parameters (these defaults, overridden by the ROS arguments) and
        check their values."""
        from rcl_interfaces.msg import ParameterDescriptor
        from rclpy.parameter import Parameter

        text = {"image_topic": "sensor_msgs/Image topic of the frames",
                "pose_topic": "geometry_msgs/PoseStamped topic of the probe pose ('' = none)",
                "desired_topic": "sensor_msgs/Image topic (transient local) of the desired view ('' = none)",
                "status_topic": "std_msgs/String topic of the run's state, JSON ('' = none)",
                "twist_topic": "geometry_msgs/TwistStamped topic of the probe twists",
                "probe_frame_id": "header.frame_id of the twists in the probe frame"}
        out = {}
        for k, v in strings.items():
            out[k] = str(self.node.declare_parameter(k, str(v), ParameterDescriptor(description=text[k])).value)
        if not out["image_topic"]:
            raise ValueError("image_topic: a sensor_msgs/Image topic name is needed, got ''")
        ps = None if pixel_size is None else [float(x) for x in np.broadcast_to(np.asarray(pixel_size, float), (2,))]
        got = self.node.declare_parameter("pixel_size", Parameter.Type.DOUBLE_ARRAY if ps is None else ps,
                                          ParameterDescriptor(description="(s_u, s_v) pixel size in m")).value
        if got is None or len(got) == 0:
            raise ValueError("the pixel size: sensor_msgs/Image carries none; give --pixel-size MM[,MM] (or the "
                             "ROS parameter pixel_size, [s_u, s_v] in m)")
        sp = np.broadcast_to(np.asarray(list(got), float), (2,)) if len(got) in (1, 2) else None
        if sp is None or not np.all(np.isfinite(sp)) or np.any(sp <= 0) or np.any(sp > 0.1):
            raise ValueError(f"pixel_size must be one or two sizes in (0, 0.1] m, got {list(got)!r}")
        self.pixel_spacing = np.array(sp, float)
        out["pixel_size"] = [float(x) for x in sp]
        return out

    def _subscribe(self) -> None:
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import Image
        from std_msgs.msg import String

        p, n = self.params, self.node
        n.create_subscription(Image, p["image_topic"], self._on_image, _qos(False, self.qos_depth))
        if p["pose_topic"]:
            n.create_subscription(PoseStamped, p["pose_topic"], self._on_pose, _qos(False, self._poses.maxlen))
        if p["desired_topic"]:
            n.create_subscription(Image, p["desired_topic"], self._on_desired, _qos(True, 1, latched=True))
        self._status = (n.create_publisher(String, p["status_topic"], _qos(True, 10, latched=True))
                        if p["status_topic"] else None)
        self._String = String

    # -- callbacks (the spinning thread) --------------------------------------------------
    def _on_image(self, msg) -> None:
        with self._cond:
            self._frames.append((self._n_images, msg, time.time(), self._n_poses))
            self._n_images += 1
            self._cond.notify_all()

    def _on_desired(self, msg) -> None:
        with self._cond:
            self._desired = (msg, time.time(), self._n_poses)
            self._cond.notify_all()

    def _on_pose(self, msg) -> None:
        try:
            T = pose_from_msg(msg.pose)
        except ValueError as exc:
            self._bad_poses += 1
            if self._bad_poses == 1:
                log.warning("%s: %s (ignored; said once)", self.params["pose_topic"], exc)
            return
        ts = stamp_seconds(msg.header.stamp)
        with self._cond:
            self._n_poses += 1
            self._poses.append((ts if ts > 0 else time.time(), T, self._n_poses))
            self._cond.notify_all()

    # -- frames ---------------------------------------------------------------------------
    def _pose_for(self, ts: float, seq: int, sender: bool, wait: bool, exact: bool = False):
        """(T, its stamp) for an image of stamp ``ts`` (sender's) or that arrived after pose
        ``seq`` (arrival time), or (None, None); ``exact``: only a pose of the same stamp."""
        if not self.params["pose_topic"] or (exact and not sender):
            return None, None
        end = time.monotonic() + (self.pose_wait if wait else 0.0)
        with self._cond:
            while True:
                poses = list(self._poses)
                if not sender:
                    got = [p for p in poses if p[2] <= seq]
                    return (got[-1][1], got[-1][0]) if got else (None, None)
                same = [p for p in poses if abs(p[0] - ts) <= _STAMP_TOL]
                if same:
                    return same[-1][1], same[-1][0]
                if exact:
                    return None, None
                newer = any(p[0] > ts for p in poses)
                left = end - time.monotonic()
                if newer or not poses or left <= 0:
                    break
                self._cond.wait(left)
        before = [p for p in poses if p[0] <= ts]
        return (before[-1][1], before[-1][0]) if before else (None, None)

    def _frame(self, index: int, msg, arrival: float, seq: int, wait: bool, topic: str) -> IGTLFrame:
        img = image_from_msg(msg, topic)
        ts = stamp_seconds(msg.header.stamp)
        sender = ts > 0
        if topic == self.params["image_topic"]:
            if not sender and self.timestamp_source != "arrival":
                log.info("%s: sensor_msgs/Image carries no stamp (0): each frame takes its arrival time, and the "
                         "pose received just before it", topic)
                self.timestamp_source = "arrival"
            elif sender and self.timestamp_source is None:
                self.timestamp_source = "sender"
        ts = ts if sender else arrival
        T, pts = self._pose_for(ts, seq, sender, wait, exact=topic != self.params["image_topic"])
        H, W = img.shape
        P = centred_image_to_probe(W, H, *self.pixel_spacing)
        return IGTLFrame(img, self.pixel_spacing.copy(), ts, index, None, T, pts,
                         P if T is None else T @ P, topic, "sender" if sender else "arrival", arrival)

    def wait_frame(self, timeout: float = 1.0, newest: bool = True) -> IGTLFrame:
        """The newest frame not yet returned (``newest=False``: the next one in order while the
        ring of ``qos_depth`` frames holds it), waiting up to ``timeout`` s. TimeoutError if none
        comes (saying what did), :class:`ImageEncodingError` for an image this source cannot read."""
        end = time.monotonic() + max(0.0, float(timeout))
        if self.state in (None, "starting", "waiting_for_desired"):
            self.publish_status("waiting_for_image")
        with self._cond:
            while True:
                new = [f for f in self._frames if self._last_index is None or f[0] > self._last_index]
                left = end - time.monotonic()
                if new or left <= 0:
                    break
                self._cond.wait(left)
        if not new:
            if self.state == "servoing":
                self.publish_status("no_image")
            raise TimeoutError(f"no new sensor_msgs/Image on {self.params['image_topic']!r} within {timeout:g} s "
                               f"({self._n_images} received so far)")
        index, msg, arrival, seq = new[-1] if newest else new[0]
        self._last_index = index
        f = self._frame(index, msg, arrival, seq, True, self.params["image_topic"])
        if f.timestamp_source == "sender":
            self.stats.add(f.timestamp, arrival, time.time())
        self._returned += 1
        if self.state != "servoing":
            self.publish_status("servoing")
        return f

    def desired_frame(self, timeout: float = 10.0) -> IGTLFrame:
        """The newest desired view received on ``desired_topic`` (its pose: a PoseStamped of the
        very same stamp on ``pose_topic``, else None), waiting up to ``timeout`` s; TimeoutError if none came."""
        topic = self.params["desired_topic"]
        self.publish_status("waiting_for_desired")
        if not topic:
            raise TimeoutError("no desired-image topic (desired_topic is '')")
        end = time.monotonic() + max(0.0, float(timeout))
        with self._cond:
            while self._desired is None and time.monotonic() < end:
                self._cond.wait(end - time.monotonic())
            got = self._desired
        if got is None:
            raise TimeoutError(f"no sensor_msgs/Image on the desired-image topic {topic!r} within {timeout:g} s "
                               f"(publish it with durability transient_local)")
        return self._frame(-1, got[0], got[1], got[2], False, topic)

    def latest_pose(self) -> np.ndarray | None:
        """The newest T_reference_probe (4×4, m) received, or None."""
        with self._cond:
            return None if not self._poses else self._poses[-1][1].copy()

    # -- status ---------------------------------------------------------------------------
    def publish_status(self, state: str, reason: str | None = None, message: str = "", **extra) -> None:
        """Publish the run's state on ``status_topic`` as JSON: ``{"state", "reason", "message",
        "frames", "time"}`` (+ ``extra``), ``time`` in s (wall clock). States: ``starting``,
        ``waiting_for_desired``, ``waiting_for_image``, ``servoing``, ``no_image``, ``stopped``
        (with the stop ``reason``, a :class:`~sonoservo.servo.stops.StopReason` value)."""
        self.state = state
        if self._status is None or self._closed:
            return
        body = {"state": state, "reason": reason, "message": message, "frames": self._returned,
                "time": round(time.time(), 6), **extra}
        try:
            self._status.publish(self._String(data=json.dumps(body)))
        except Exception as exc:  # the context is gone: nobody to tell
            log.debug("status not published: %s", exc)

    def facts(self) -> dict:
        """What result.json says of the source: topics, parameters, frames, latency (s)."""
        lat = self.stats.summary()
        return {**self.params, "node": self.node.get_fully_qualified_name(), "images_received": self._n_images,
                "poses_received": self._n_poses, "bad_poses": self._bad_poses,
                "latency_s": lat, "latency_note": ("transport = arrival − header.stamp, age = handed to the loop "
                                                   "− header.stamp (the sender's clock: same host or synchronised)"
                                                   if lat else "none measured: no frame with a header.stamp was used")}

    def close(self) -> None:
        """Let the last status reach its readers (≤ 1 s), then shut the node down."""
        if self._closed:
            return
        from rclpy.duration import Duration

        from sonoservo.bridges.ros2_node import shutdown_node

        if self._status is not None:
            try:
                self._status.wait_for_all_acked(Duration(seconds=1.0))
            except Exception as exc:
                log.debug("status not acknowledged: %s", exc)
        self._closed = True
        shutdown_node(self.context, self.node, self.executor, self._thread, "ROS2ImageSource")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
