"""``sonoservo run --source ros2``: the options and the session of the live loop on ROS 2
topics (:class:`~sonoservo.bridges.ros2_source.ROS2ImageSource` in, twists out through
:class:`~sonoservo.bridges.robot_hardware.ROS2Robot`); docs/ROS2.md."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from sonoservo.cli import _common as C

HELP = """\
ROS 2 (--source ros2, docs/ROS2.md): frames from the sensor_msgs/Image topic --ros2-image-topic
(mono8, mono16, 32FC1, 8UC1, 16UC1, 64FC1; other encodings are refused, naming the encoding), the
probe pose from the geometry_msgs/PoseStamped topic --ros2-pose-topic (m, quaternion; the pose of
the image's header.stamp), the desired view (--desired server) from the transient-local Image
topic --ros2-desired-topic; header.stamp is each frame's timestamp (the arrival time when it is 0);
--pixel-size MM[,MM] is needed (an Image carries no pixel size). Twists go out as
geometry_msgs/TwistStamped on --ros2-twist-topic (header.frame_id --ros2-frame-id; --robot ros2
is then the default), and the run's state (starting, waiting_for_desired, waiting_for_image,
servoing, no_image, stopped with the stop reason) as JSON std_msgs/String on --ros2-status-topic.
These are the node's ROS parameters (image_topic, pose_topic, desired_topic, status_topic,
twist_topic, probe_frame_id, pixel_size in m), overridable after --ros-args (-p NAME:=VALUE,
--params-file FILE, -r remappings; it must come last). result.json: "source": "ros2", the
topics, and the latency of the stamped frames (s). Needs the extra sonoservo[ros2] (rclpy).
"""


def add_options(p) -> None:
    """The ROS 2 source's options of ``run`` (the pose and twist topics are the robot's)."""
    g = p.add_argument_group("images (ROS 2, --source ros2; docs/ROS2.md)")
    g.add_argument("--ros2-image-topic", default="/sonoservo/image", metavar="TOPIC",
                   help="sensor_msgs/Image topic of the frames (default: %(default)s)")
    g.add_argument("--ros2-desired-topic", default="/sonoservo/desired_image", metavar="TOPIC",
                   help="sensor_msgs/Image topic (durability transient_local) of the desired view, read with "
                        "--desired server (default: %(default)s)")
    g.add_argument("--ros2-status-topic", default="/sonoservo/status", metavar="TOPIC",
                   help="std_msgs/String topic of the run's state as JSON (state, reason, message, frames, "
                        "time); 'none' for none (default: %(default)s)")
    g.add_argument("--ros2-frame-id", default="probe", metavar="FRAME",
                   help="header.frame_id of the TwistStamped probe twists (default: %(default)s)")
    g.add_argument("--ros2-node-name", default="sonoservo_run", metavar="NAME",
                   help="name of the ROS 2 node holding the parameters (default: %(default)s)")
    g.add_argument("--ros-args", nargs=argparse.REMAINDER, default=None, metavar="ARG",
                   help="ROS arguments for the node, the rest of the command line: -p NAME:=VALUE (image_topic, "
                        "pose_topic, desired_topic, status_topic, twist_topic, probe_frame_id, pixel_size in m), "
                        "--params-file FILE.yaml, -r FROM:=TO")


def check(args) -> None:
    """Options of ``--source ros2`` checked before any work: a robot that fits, rclpy importable
    (ValueError naming the option or the package)."""
    from sonoservo.bridges.ros2_source import ROS2SourceError, require_ros2

    if args.igtl is not None:
        raise ValueError("--igtl is for --source igtl: the ROS 2 source reads --ros2-image-topic")
    if args.robot == "igtl":
        raise ValueError("--robot igtl needs --source igtl (its commands go over the image connection); with "
                         "--source ros2 use --robot ros2 (the default), ur, franka or sim")
    for opt in ("ros2_image_topic", "ros2_twist_topic", "ros2_frame_id", "ros2_node_name"):
        if not str(getattr(args, opt)).strip():
            raise ValueError(f"--{opt.replace('_', '-')}: a name is needed, got ''")
    if args.pixel_size is not None:
        C.parse_spacing(args.pixel_size, "--pixel-size", 2)
    try:
        require_ros2()
    except ROS2SourceError as exc:
        raise ValueError(f"--source ros2: {exc}") from None


def ros_args_list(value) -> list[str] | None:
    """--ros-args as a list: the command line's, or a config file's (``--config result.json``
    gives it back as one text joined by commas: split at the commas outside brackets, so that
    ``pixel_size:=[0.0003, 0.0003]`` stays one argument).

    >>> ros_args_list("-p,pixel_size:=[0.0003, 0.0003],-r,a:=b")
    ['-p', 'pixel_size:=[0.0003, 0.0003]', '-r', 'a:=b']
    """
    if value is None or isinstance(value, (list, tuple)):
        return None if value is None else [str(v) for v in value]
    out, cur, depth = [], "", 0
    for ch in str(value):
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    return [a for a in out + [cur] if a != ""]


def _topic(text):
    return None if str(text).strip().lower() in ("", "none") else str(text)


def make_source(args, live):
    """The :class:`~sonoservo.bridges.ros2_source.ROS2ImageSource` of the options."""
    from sonoservo.bridges.ros2_source import ROS2ImageSource

    ps = C.parse_spacing(args.pixel_size, "--pixel-size", 2) if args.pixel_size else None
    return ROS2ImageSource(args.ros2_image_topic, pose_topic=_topic(args.ros2_pose_topic),
                           desired_topic=_topic(args.ros2_desired_topic), status_topic=_topic(args.ros2_status_topic),
                           twist_topic=args.ros2_twist_topic, probe_frame_id=args.ros2_frame_id,
                           pixel_size=None if ps is None else tuple(ps), node_name=args.ros2_node_name,
                           ros_args=ros_args_list(args.ros_args), qos_depth=10)


def make_robot(args, source, period):
    """The robot of ``--robot`` (ros2 by default) for the ROS 2 source: twists on the source's
    ``twist_topic`` parameter, the pose from its ``pose_topic``."""
    from sonoservo.bridges.robots import make_robot as make

    name = args.robot or "ros2"
    p = source.params
    if name == "sim":
        return make("sim", pose=source.latest_pose(), dt=period)
    if name in ("ur", "franka"):
        if not args.robot_host:
            raise ValueError(f"--robot {name} needs --robot-host (the robot's address)")
        return make(name, host=args.robot_host)
    return make("ros2", twist_topic=p["twist_topic"], pose_topic=p["pose_topic"] or None,
                probe_frame_id=p["probe_frame_id"], node_name=f"{args.ros2_node_name}_robot",
                pose_timeout=min(0.5, period))


def _robot(args, source, live):
    from sonoservo.bridges.robots import RobotError

    try:
        return make_robot(args, source, live.period)
    except RobotError as exc:
        raise ValueError(str(exc)) from None


def session(args, live, safety, desired, sig):
    """Subscribe, choose the target, servo: (LiveResult, how the target was chosen, the source's
    facts for result.json). The status topic is told the stop."""
    from sonoservo.bridges.ros2_source import ImageEncodingError, ROS2SourceError
    from sonoservo.servo.safety import SafetySupervisor
    from sonoservo.servo.stops import StopReason
    from sonoservo.tasks.live import live_outcome, run_live

    how = args.desired if isinstance(desired, np.ndarray) else "first image" if desired == "first" else None
    sig.phase = "while starting the ROS 2 node"
    try:
        source = make_source(args, live)
    except ROS2SourceError as exc:
        raise ValueError(str(exc)) from None
    robot = res = None
    try:
        if (args.robot or "ros2") != "sim":  # its publisher made early: DDS discovery while we wait
            sig.phase = "while connecting to the robot"
            robot = _robot(args, source, live)
        sig.phase = "while waiting for the desired view"
        if desired is None:
            try:
                desired = C.wait_desired(source, live.first_frame_timeout)
            except ImageEncodingError as exc:
                res = live_outcome(StopReason.ERROR, str(exc), live)
                return res, how, source.facts()
            how = f"ros2: {desired.device_name!r}, stamp {desired.timestamp:.6f}"
        if robot is None:
            robot = _robot(args, source, live)
        prog = C.Progress(live.stop.max_iter, "run", enabled=None if not args.quiet else False)
        sig.phase = "as the servo loop ended"
        res = run_live(source, robot, live, SafetySupervisor(safety), desired=desired, progress=prog)
        sig.armed = False
        prog.close()
        return res, how, source.facts()
    except (ValueError, KeyboardInterrupt) as exc:
        source.publish_status("stopped", reason="interrupted" if isinstance(exc, KeyboardInterrupt) else "error",
                              message=str(exc) or type(exc).__name__)
        raise
    finally:
        if res is not None:
            source.publish_status("stopped", reason=res.reason.value, message=res.message,
                                  iterations=int(res.iterations))
        if robot is not None:
            try:
                robot.close()
            except Exception as exc:  # already reported by the loop
                print(f"sonoservo run: warning: closing the robot: {exc}", file=sys.stderr)
        source.close()
