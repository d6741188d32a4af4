"""``sonoservo run``: close the servo loop on external images (OpenIGTLink, or ROS 2 topics with
``--source ros2``: :mod:`sonoservo.cli._ros2`) through a safety supervisor to a robot."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np

from sonoservo.cli import _common as C
from sonoservo.cli import _ros2
from sonoservo.imaging.intensity import parse_intensity_range
from sonoservo.cli import add_record_option, check_record, output_name

DESCRIPTION = """\
Closes the intensity-based servo loop on the images of an OpenIGTLink server (PLUS, 3D
Slicer, a scanner bridge, or `sonoservo serve-sim`; --source igtl, the default) or of ROS 2
topics (--source ros2, below), with a safety supervisor between the controller and the
robot. Units: mm, degrees, seconds (SI in result.json where named).

Images: IMAGE messages (--image-name, any by default); the image size and pixel size come
from each message (--pixel-size overrides the size). The probe pose paired with each image
(TRANSFORM --pose-name, "ProbeToReference", mm) gives the odometry of the on-line gradient
estimator (--odometry pose), else the robot's pose does (--odometry encoders).

The desired image (--desired) is never taken silently: by default (server) it is the desired
view the server sends on this very connection, IMAGE "DesiredImage" (with its pose, TRANSFORM
"DesiredToReference"), as `serve-sim` sends one to each client; a server that sends none (PLUS,
a scanner) is refused with a message, and the target must then be chosen: --desired FILE.npy
(a full frame [v, u], e.g. from `serve-sim --save-desired`) or --desired first (the first
image received on this connection is the target).

Each frame: ROI (--roi-size, centred, clipped to the image minus the filter margin) →
in-plane Gaussian pre-filter (--smoothing σ mm, the finest of a list) → features and on-line
3-D gradient (the first --n-init frames move the probe open-loop along its elevation axis at
--init-speed, and as many back unless --no-init-return) →
Gauss-Newton control law on the current interaction matrix → safety supervisor (velocity
and acceleration limits, workspace box, contact force, stale-image watchdog, "no echo"
ROI fraction, divergence) → robot.

OpenIGTLink header version of what run sends (commands, the 3D Slicer scene): 1 by default,
readable by every OpenIGTLink release; --igtl-version 2 for OpenIGTLink 3 peers.
3D Slicer (--slicer HOST:PORT, docs/SLICER.md): each processed frame is published to an
OpenIGTLinkIF server connector, IMAGE "Image" in place at the measured probe pose with TRANSFORMs
"ProbeToReference" and "DesiredProbe".
Robust law (docs/MODEL.md §11): --weights (huber, tukey, confidence, tukey+confidence) and
--intensity-model (gain: a gain change in dB, affine, affine+depth), as positioning's.

Robots (--robot; default igtl with --source igtl, ros2 with --source ros2): igtl = velocity
commands over the same OpenIGTLink connection (STRING "ProbeVelocity", as serve-sim takes
them); ur = Universal Robots through ur_rtde (speedL); franka = franky; ros2 =
geometry_msgs/TwistStamped on --ros2-twist-topic; sim = a local free-flying probe (a dry run:
the images do not follow it).

Every run ends with a reason (converged, iteration_limit, stalled, diverged, stale_image,
velocity/workspace/force limits, roi_out_of_volume, singular_interaction_matrix, error),
logged, written to DIR/result.json with the trace DIR/trace.csv (--out: one run per folder,
an earlier run's files are refused unless --overwrite) (positioning's columns —
pose error = the true error if the server publishes TRANSFORM "ErrorToDesired", else the
measured pose relative to the desired frame's — then the frame index and timestamp, the
measured pose and the published true error), and the robot is commanded to zero velocity.
A frame whose timestamp is not newer than the last one processed (out of order, old) is
skipped and counted; a sender that gives no timestamps (0, as the official OpenIGTLink example
servers) has each frame take its arrival time and the TRANSFORM received just before it as its
pose (said once in the log, and in result.json "frame_timestamps"); a message whose CRC-64
does not match its body is dropped with one line and counted (result.json "bad_crc"); a server that closes or resets the connection, stalls in the middle of
a message or sends bytes that are not OpenIGTLink ends the run with reason "error" and what
was received from where; an unknown host is reported at once ("cannot resolve host").
Ctrl-C (SIGINT) or SIGTERM: the robot is sent the zero twist, and result.json (reason
"interrupted") and trace.csv keep what was measured.
Exit status: 0 converged or at the iteration/duration limit; 1 any other (safety) stop; 2 bad
options (or no desired image chosen for a server that sends none); 3 a network fault (no
server, unknown host, the connection lost or garbled); 130 interrupted (SIGINT, SIGTERM).
"""


def _seconds(g, name, default, text):
    g.add_argument(name, type=float, default=default, metavar="S",
                   help=text + ("" if default is None else " (default: %(default)s)"))


def register(sub):
    p = sub.add_parser("run", help="servo loop on external images (OpenIGTLink or ROS 2) to a robot, with safety",
                       description=DESCRIPTION + "\n" + _ros2.HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", default="igtl", choices=["igtl", "ros2"],
                   help="where the images come from: an OpenIGTLink server (--igtl) or ROS 2 topics "
                        "(--ros2-image-topic, docs/ROS2.md) (default: %(default)s)")
    g = p.add_argument_group("images (OpenIGTLink)")
    g.add_argument("--igtl", default=None, metavar="HOST:PORT",
                   help="the OpenIGTLink server sending the images (a bare PORT means 127.0.0.1); needed with "
                        "--source igtl")
    g.add_argument("--image-name", default=None, metavar="NAME", help="IMAGE device name (default: any)")
    g.add_argument("--pose-name", default="ProbeToReference", metavar="NAME",
                   help="TRANSFORM with the probe pose (mm); 'none' to ignore poses (default: %(default)s)")
    g.add_argument("--pixel-size", default=None, metavar="MM[,MM]",
                   help="pixel size su[,sv] in mm overriding the IMAGE's (PLUS sends 1 mm unless configured); "
                        "needed with --source ros2 (a sensor_msgs/Image has none)")
    _seconds(g, "--connect-timeout", 5.0, "s to wait for the server")
    _seconds(g, "--first-frame-timeout", 10.0, "s to wait for the desired view and the first image")
    _seconds(g, "--frame-timeout", None, "s to wait for each next image before a no-image safety check "
                                         "(default: 1.5 × --period)")
    g.add_argument("--desired", default="server", metavar="server|first|FILE.npy",
                   help="the target: the server's desired view of this connection (IMAGE DesiredImage), "
                        "the first image received, or a full frame [v, u] (default: %(default)s)")
    C.add_odometry_option(g, "run")
    add_wire_options(g, "the messages run sends (commands, the scene)", "each processed frame at its measured pose")
    g = p.add_argument_group("robot")
    g.add_argument("--robot", default=None, choices=["sim", "igtl", "ur", "franka", "ros2"],
                   help="robot adapter (default: igtl with --source igtl, ros2 with --source ros2)")
    g.add_argument("--robot-host", default=None, metavar="HOST", help="address of the ur / franka robot")
    g.add_argument("--ros2-twist-topic", default="/sonoservo/probe_twist", metavar="TOPIC",
                   help="ros2 robot: geometry_msgs/TwistStamped topic of the probe twists (default: %(default)s)")
    g.add_argument("--ros2-pose-topic", default="/sonoservo/probe_pose", metavar="TOPIC",
                   help="ros2 robot and --source ros2: geometry_msgs/PoseStamped topic of the probe pose (m); "
                        "'none' for none (default: %(default)s)")
    g = p.add_argument_group("features and gradient")
    g.add_argument("--roi-size", default="100x150", metavar="WxH",
                   help="ROI size in pixels, width x height, centred in the image, clipped to fit "
                        "(default: %(default)s)")
    g.add_argument("--roi-offset", default="0,0", metavar="DU,DV", help="ROI shift in pixels (default: %(default)s)")
    g.add_argument("--smoothing", default="4", metavar="MM[,MM...]",
                   help=C.SMOOTHING_HELP + "; each image is filtered in-plane, and the live loop "
                        "uses the finest σ of a list (no coarse-to-fine on external images) "
                        "(default: %(default)s)")
    g.add_argument("--n-ls", type=int, default=3, help="on-line estimator window N_LS (default: %(default)s)")
    g.add_argument("--beta", type=float, default=0.9,
                   help="on-line estimator forgetting factor β in (0, 1] (default: %(default)s)")
    g.add_argument("--d0", type=float, default=None, metavar="MM",
                   help="on-line estimator: elevation motion (mm) between gz samples (default: one pixel)")
    g.add_argument("--online-reference", default="keyframe", choices=["keyframe", "previous"],
                   help="on-line gz estimator reference image (default: %(default)s)")
    g.add_argument("--n-init", type=int, default=5,
                   help="open-loop elevation frames that initialise the estimator (default: %(default)s)")
    g.add_argument("--init-speed", type=float, default=20.0, metavar="MM_S",
                   help="elevation speed of the open-loop start, mm/s (default: %(default)s)")
    g.add_argument("--no-init-return", action="store_true",
                   help="do not move back after the open-loop elevation start (the paper moves one way only)")
    C.add_control_options(p, matrix_choices=("current",))
    _robust_options(p)
    g = p.add_argument_group("stop criteria")
    g.add_argument("--visual-tol", type=float, default=1.0, metavar="GREY",
                   help="converged: visual error (RMS grey levels) below this ... (default: %(default)s)")
    g.add_argument("--speed-tol", default="0.02,0.02", metavar="MM,DEG",
                   help="... and |v|/λ, |ω|/λ below these (mm, deg) for 5 frames (default: %(default)s)")
    _seconds(g, "--duration", None, "servo at most S seconds")
    g.add_argument("--no-freeze-heap", action="store_true",
                   help="leave Python's garbage collector as it is during the loop (default: one full "
                        "collection before it, then gc.freeze(), so that no collection in the loop walks "
                        "the whole heap; docs/METHOD.md §8.4)")
    g = p.add_argument_group("safety supervisor")
    g.add_argument("--safety-speed", default="50,30", metavar="MM_S,DEG_S",
                   help="velocity limits, linear mm/s and angular deg/s (default: %(default)s)")
    g.add_argument("--safety-accel", default="500,300", metavar="MM_S2,DEG_S2",
                   help="acceleration limits, mm/s² and deg/s² (default: %(default)s)")
    g.add_argument("--workspace", default=None, metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                   help="allowed box of the probe position in the robot base frame, mm (default: none)")
    g.add_argument("--max-force", type=float, default=10.0, metavar="N",
                   help="contact force limit in N, 0 = off (default: %(default)s)")
    g.add_argument("--stale-periods", type=int, default=5, metavar="N",
                   help="stop when no new image came for N periods (default: %(default)s)")
    g.add_argument("--max-black", type=float, default=0.5, metavar="FRACTION",
                   help="stop when more than this fraction of the ROI is 'no echo' (default: %(default)s)")
    g.add_argument("--black-level", type=float, default=0.0, metavar="GREY",
                   help="grey level at or below which a pixel is 'no echo', on the scale of --intensity-range "
                        "(default: %(default)s)")
    g.add_argument("--intensity-range", default="auto", metavar="auto|none|MIN,MAX",
                   help="map the frames linearly to grey levels 0-255, fixed for the run (docs/MODEL.md §2.1): "
                        "auto = a stream off that scale (16-bit, float) from the desired image's [min, max]; "
                        "MIN,MAX = those values to 0 and 255; none = as sent (default: %(default)s)")
    g.add_argument("--divergence", default="3,10", metavar="RATIO,FRAMES",
                   help="stop when the visual error stays above RATIO × its minimum for FRAMES frames "
                        "(default: %(default)s)")
    g = p.add_argument_group("output")
    C.add_output_options(g, "out/run")
    g.add_argument("--no-plots", action="store_true", help="write result.json and trace.csv only")
    add_record_option(g)
    g.add_argument("--quiet", action="store_true", help="no progress line")
    _ros2.add_options(p)
    p.set_defaults(func=run)


def add_wire_options(g, sent: str, published: str) -> None:
    """--igtl-version (of ``sent``) and --slicer (publishing ``published``), for run and serve-sim."""
    g.add_argument("--igtl-version", type=int, default=1, choices=[1, 2],
                   help=f"OpenIGTLink header version of {sent}: 1 (every OpenIGTLink release, PLUS-era "
                        "peers) or 2 (OpenIGTLink 3, with the message id) (default: %(default)s)")
    g.add_argument("--slicer", default=None, metavar="HOST:PORT",
                   help=f"publish the scene to a 3D Slicer OpenIGTLinkIF server connector: {published} "
                        "(IMAGE in place), the probe and the desired pose (a bare PORT means 127.0.0.1; "
                        "docs/SLICER.md)")


def _robust_options(p):
    """--weights and --intensity-model as positioning's (their definitions in cli._common)."""
    tmp = argparse.ArgumentParser(add_help=False)
    C.add_imaging_options(tmp)
    g = p.add_argument_group("robust law (docs/MODEL.md §11)")
    for action in tmp._actions:
        if action.dest in ("weights", "intensity_model"):
            g._add_action(action)


def parse_address(text: str, option: str = "--igtl") -> tuple[str, int]:
    """'HOST:PORT' or 'PORT' → (host, port); ValueError naming ``option``."""
    s = str(text).strip()
    host, _, port = s.rpartition(":")
    host = host or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"{option}: expected HOST:PORT (e.g. 127.0.0.1:18944), got {text!r}") from None
    if not 1 <= p <= 65535:
        raise ValueError(f"{option}: port must be in 1..65535, got {p}")
    return host, p


def check_timing(args) -> None:
    """Refuse zero, negative or non-finite durations and counts (named, with the value)."""
    for name in ("connect_timeout", "first_frame_timeout", "frame_timeout", "duration", "period"):
        v = getattr(args, name, None)
        if v is not None and not (0 < v < float("inf")):
            raise ValueError(f"--{name.replace('_', '-')} must be a duration > 0 s, got {v:g}")
    if args.stale_periods < 1:
        raise ValueError(f"--stale-periods must be an integer ≥ 1, got {args.stale_periods}")
    if args.n_init < 0:
        raise ValueError(f"--n-init must be ≥ 0 frames, got {args.n_init}")


def build_config(args):
    from sonoservo.servo.stops import StopConfig
    from sonoservo.tasks.live import LiveConfig
    from sonoservo.servo.safety import SafetyConfig
    from sonoservo.features.sensor import FeatureConfig

    def ints(text, name):
        v = C.parse_floats(text, name, 2)
        if any(int(x) != x for x in v):
            raise ValueError(f"{name}: expected two integers, got {text!r}")
        return int(v[0]), int(v[1])

    check_timing(args)
    C.refuse_coarse_options(args, C.COARSE_LAW_DEFAULTS, "run servos at the finest σ of --smoothing (no "
                            "coarse-to-fine on external images)")
    sig = C.parse_smoothing(args.smoothing)
    C.check_numbers(args, C.ONLINE_RULES + [
        ("--visual-tol", lambda v: math.isfinite(v) and v >= 0, "a visual error ≥ 0 grey levels"),
        ("--max-force", lambda v: math.isfinite(v) and v >= 0, "a force limit ≥ 0 N (0 = none)"),
        C.black_level_rule(args)])
    if args.pixel_size:   # checked before connecting (used once the first frame has come)
        C.parse_spacing(args.pixel_size, "--pixel-size", 2)
    from sonoservo.bridges.igtl_wire import check_device_name

    if args.image_name is not None:
        check_device_name(args.image_name, "--image-name")
    if str(args.pose_name).lower() != "none":
        check_device_name(args.pose_name, "--pose-name", " (--pose-name none: no poses)")
    fc = FeatureConfig(smoothing=tuple(s * 1e-3 for s in sig), prefilter="image", gradient="online",
                       n_ls=args.n_ls, beta=args.beta, d0=None if args.d0 is None else args.d0 * 1e-3,
                       n_init=args.n_init, init_speed=args.init_speed * 1e-3, init_return=not args.no_init_return,
                       online_reference=args.online_reference)
    st = C.parse_floats(args.speed_tol, "--speed-tol", 2)
    stop = StopConfig(max_iter=args.max_iter, visual_tol=args.visual_tol, linear_tol=st[0] * 1e-3,
                      angular_tol=float(np.deg2rad(st[1])))
    live = LiveConfig(features=fc, control=C.control_config(args), stop=stop, period=args.period,
                      roi_size=C.parse_size(args.roi_size, "--roi-size", minimum=3, legacy_comma=True),
                      roi_offset=ints(args.roi_offset, "--roi-offset"),
                      first_frame_timeout=args.first_frame_timeout, frame_timeout=args.frame_timeout,
                      max_duration=args.duration, black_level=args.black_level,
                      odometry=C.odometry_config(args, "run"), weights=_weights(args.weights),
                      intensity_model=args.intensity_model, freeze_heap=not args.no_freeze_heap,
                      intensity_range=parse_intensity_range(args.intensity_range))
    sv = C.parse_floats(args.safety_speed, "--safety-speed", 2)
    sa = C.parse_floats(args.safety_accel, "--safety-accel", 2)
    dv = C.parse_floats(args.divergence, "--divergence", 2)
    if int(dv[1]) != dv[1] or dv[1] < 1:
        raise ValueError(f"--divergence: FRAMES must be an integer ≥ 1, got {args.divergence!r}")
    if not dv[0] > 1:
        raise ValueError(f"--divergence: RATIO is how many times its lowest the visual error may grow, > 1, got "
                         f"{args.divergence!r}")
    ws_min = ws_max = None
    if args.workspace:
        w = np.array(C.parse_floats(args.workspace, "--workspace", 6)) * 1e-3
        ws_min, ws_max = tuple(w[:3]), tuple(w[3:])
    if not 0 <= args.max_black <= 1:
        raise ValueError(f"--max-black: a fraction in [0, 1], got {args.max_black}")
    safety = SafetyConfig(max_linear_speed=sv[0] * 1e-3, max_angular_speed=float(np.deg2rad(sv[1])),
                          max_linear_accel=sa[0] * 1e-3, max_angular_accel=float(np.deg2rad(sa[1])),
                          workspace_min=ws_min, workspace_max=ws_max,
                          max_force=None if args.max_force == 0 else args.max_force,
                          period=args.period, stale_periods=args.stale_periods, max_roi_outside=args.max_black,
                          divergence_ratio=dv[0], divergence_patience=int(dv[1]))
    return live, safety


def _weights(text):
    from sonoservo.servo.robust import RobustConfig

    try:
        RobustConfig(weights=text)
    except ValueError as exc:
        raise ValueError(f"--weights: {exc}") from None
    return text


def make_robot_arg(args, source, period):
    from sonoservo.bridges.robots import make_robot

    name = args.robot or "igtl"
    if args.robot_host and name not in ("ur", "franka"):
        raise ValueError(f"--robot-host {args.robot_host}: the address of a ur or franka robot; --robot is {name}")
    if args.ros2_twist_topic != "/sonoservo/probe_twist" and name != "ros2":
        raise ValueError(f"--ros2-twist-topic {args.ros2_twist_topic}: the topic of --robot ros2; --robot is {name}")
    if name == "igtl":
        return make_robot("igtl", source=source)
    if name == "sim":
        T0 = source.latest_pose() if source.pose_name else None
        return make_robot("sim", pose=T0, dt=period)
    if name in ("ur", "franka"):
        if not args.robot_host:
            raise ValueError(f"--robot {name} needs --robot-host (the robot's address)")
        return make_robot(name, host=args.robot_host)
    return make_robot("ros2", twist_topic=args.ros2_twist_topic, pose_topic=args.ros2_pose_topic)


def load_desired(path):
    """--desired: None for "server", "first", or the frame of FILE.npy (float32 [v, u])."""
    if path in (None, "server"):
        return None
    if path == "first":
        return "first"
    p = Path(path)
    if p.suffix.lower() != ".npy":
        raise ValueError(f"--desired: expected a .npy file with a 2-D frame [v, u], got {path!r}")
    try:
        img = np.load(p)
    except (OSError, ValueError) as exc:
        raise ValueError(f"--desired: cannot read {path}: {exc}") from None
    if img.ndim != 2:
        raise ValueError(f"--desired: {path} holds an array of shape {img.shape}; a 2-D frame [v, u] expected")
    if img.dtype.kind not in "uif" or img.dtype == np.bool_:
        raise ValueError(f"--desired: {path} holds {img.dtype} values; grey levels (integers or floats) expected")
    img = img.astype(np.float32)
    bad = int(np.count_nonzero(~np.isfinite(img)))
    if bad:
        raise ValueError(f"--desired: {path} has {bad} NaN or infinite pixel(s); a desired frame must be finite")
    return img


class _Signals:
    """While armed, SIGINT and SIGTERM raise KeyboardInterrupt (its text: the signal's name)
    in the main thread; once disarmed (the outputs being written) they are only noted."""

    def __init__(self):
        self.armed, self.got, self._old = True, None, {}
        self.phase = "while connecting"

    def _handler(self, signum, _frame):
        self.got = signal.Signals(signum).name
        if self.armed:
            self.armed = False
            raise KeyboardInterrupt(self.got)

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def _session(args, live, safety, host, port, desired, sig):
    """Connect, choose the target, servo: (LiveResult, how the target was chosen). ``sig``
    (:class:`_Signals`) is told the phase, and disarmed once the loop has ended."""
    from sonoservo.bridges.igtl import IGTLError, IGTLImageSource
    from sonoservo.bridges.robots import RobotError
    from sonoservo.servo.safety import SafetySupervisor
    from sonoservo.servo.stops import StopReason
    from sonoservo.tasks.live import live_outcome, run_live

    ps = C.parse_spacing(args.pixel_size, "--pixel-size", 2) if args.pixel_size else None
    pose_name = None if str(args.pose_name).lower() == "none" else args.pose_name
    how = args.desired if isinstance(desired, np.ndarray) else "first image" if desired == "first" else None
    try:
        source = IGTLImageSource(host, port, image_name=args.image_name, pose_name=pose_name,
                                 pixel_spacing=ps, connect_timeout=args.connect_timeout,
                                 header_version=args.igtl_version)
    except IGTLError as exc:
        return live_outcome(StopReason.ERROR, str(exc), live), how
    robot = scene = None
    try:
        if args.slicer is not None:
            try:
                scene = _scene(args, live)
            except IGTLError as exc:
                return live_outcome(StopReason.ERROR, str(exc), live), how
        sig.phase = "while waiting for the desired view"
        if desired is None:
            try:
                desired = C.wait_desired(source, live.first_frame_timeout)
            except IGTLError as exc:
                return live_outcome(StopReason.ERROR, str(exc), live), how
            how = f"server: IMAGE {desired.device_name!r} of this connection, timestamp {desired.timestamp:.6f}"
        sig.phase = "while connecting to the robot"
        try:
            robot = make_robot_arg(args, source, live.period)
        except RobotError as exc:
            raise ValueError(str(exc)) from None
        prog = C.Progress(live.stop.max_iter, "run", enabled=None if not args.quiet else False)
        sig.phase = "as the servo loop ended"  # run_live itself returns an interrupt in the loop
        res = run_live(source, robot, live, SafetySupervisor(safety), desired=desired, progress=prog, scene=scene)
        sig.armed = False  # closing the robot (its zero twist) and writing the outputs: not interrupted
        prog.close()
        return res, how
    finally:
        if robot is not None:
            try:
                robot.close()
            except Exception as exc:  # already reported by the loop
                print(f"sonoservo run: warning: closing the robot: {exc}", file=sys.stderr)
        if scene is not None:
            scene.close()
        source.close()


def _scene(args, live):
    """The 3D Slicer publisher of --slicer; a connection failure is a network fault (named)."""
    from sonoservo.bridges.igtl import IGTLError, ScenePublisher

    host, port = parse_address(args.slicer, "--slicer")
    try:
        return ScenePublisher(host, port, connect_timeout=args.connect_timeout, header_version=args.igtl_version)
    except IGTLError as exc:
        raise IGTLError(f"--slicer: {exc}") from None


def run(args) -> int:
    from sonoservo.servo.stops import StopReason, exit_code
    from sonoservo.tasks.live import LIVE_TRACE_COLUMNS, live_outcome

    live, safety = build_config(args)
    ros = args.source == "ros2"
    if ros:
        _ros2.check(args)
        if args.slicer is not None:
            raise ValueError("--slicer is for --source igtl (the scene goes over OpenIGTLink)")
        where = f"topic {args.ros2_image_topic}"
    elif args.ros_args is not None:
        raise ValueError("--ros-args is for --source ros2 (the ROS 2 node's arguments)")
    elif args.igtl is None:
        raise ValueError("--igtl HOST:PORT is needed with --source igtl (the OpenIGTLink server of the images); "
                         "or --source ros2 for ROS 2 topics")
    else:
        host, port = parse_address(args.igtl)
        where = f"server {host}:{port}"
    if args.slicer is not None:
        parse_address(args.slicer, "--slicer")
    desired = load_desired(args.desired)
    out = C.run_dir(args.out, args.overwrite)
    record = check_record(args.record, args.overwrite)
    t0 = time.time()
    how, facts = None, {}
    with _Signals() as sig:
        try:
            if ros:
                res, how, facts = _ros2.session(args, live, safety, desired, sig)
            else:
                res, how = _session(args, live, safety, host, port, desired, sig)
        except KeyboardInterrupt as exc:  # outside the loop (connecting, waiting for the target)
            res = live_outcome(StopReason.INTERRUPTED, f"interrupted ({exc or 'SIGINT'}) {sig.phase} "
                               f"({where}), 0 frames kept", live)
        sig.armed = False
        C.write_trace(out / "trace.csv", LIVE_TRACE_COLUMNS, res.trace)
        extra = {"outputs": ["result.json", "trace.csv", output_name(out, record)]} if record else {}
        extra.update({"ros2": facts} if ros else {"igtl": f"{host}:{port}"})
        s = C.write_result(out, res, t0, source=args.source, desired_source=how, **extra)
        if not args.no_plots and len(res.trace):
            write_plots(res, out)
        if record:
            _record(record, res, live.period)
    rc = exit_code(res.reason, "live")
    print(f"{'' if rc == 0 else 'sonoservo run: '}{res.reason.value}: {res.message}",
          file=sys.stdout if rc == 0 else sys.stderr)
    e = res.final_pose_error
    pe = ("n/a" if not np.all(np.isfinite(e)) else
          f"({e[0]:.3f}, {e[1]:.3f}, {e[2]:.3f} mm, {e[3]:.3f}, {e[4]:.3f}, {e[5]:.3f} deg, "
          f"{res.extra.get('pose_error_source')})")
    C0 = s.get("initial_visual_error")
    print(f"  {res.iterations} frames, visual error {float('nan') if C0 is None else C0:.3f} → "
          f"{res.final_visual_error:.3f} grey levels, pose error {pe}, {res.mean_iteration_ms:.2f} ms/frame")
    lt, la = res.extra.get("frame_to_twist_ms", {}), res.extra.get("image_latency_ms", {})
    if lt.get("n"):
        print(f"  frame received → twist sent: p50 {lt['p50']:.2f} ms, p99 {lt['p99']:.2f} ms, max {lt['max']:.2f} ms; "
              f"image latency p50 {la['p50']:.1f} ms, p99 {la['p99']:.1f} ms"
              + (f", growth {la['growth_ms']:+.1f} ms (first → last {la['window']} frames)" if "growth_ms" in la else ""))
    gcp = res.extra.get("gc_pauses")
    if gcp and gcp["collections"]:
        print(f"  garbage collections during the run: {gcp['collections']}, longest {gcp['max_ms']:.2f} ms"
              + ("" if gcp["heap_frozen"] else " (heap not frozen: --no-freeze-heap)"))
    print(f"  wrote {out}/result.json, trace.csv" + ("" if args.no_plots or not len(res.trace) else ", plots"))
    return rc


def _record(path, res, period: float) -> None:
    """The Rerun recording of a live run: the series of its trace and the ROI images it kept (the
    first and the last; a live run does not keep every image)."""
    from sonoservo.tasks.live import LIVE_TRACE_COLUMNS
    from sonoservo.tasks.record import record_run

    n = len(res.trace)
    images = {}
    if n and res.initial_roi is not None:
        images[0] = res.initial_roi
    if n and res.final_roi is not None:
        images[n - 1] = res.final_roi
    T_des = res.desired_pose if res.desired_pose is not None else np.eye(4)
    record_run(path, res, None, period=period, columns=LIVE_TRACE_COLUMNS, desired_pose=T_des, images=images)


def write_plots(res, out: Path):
    from sonoservo.tasks import plots
    from sonoservo.servo.laws import difference_image

    t = res.time_s
    plots.plot_visual_error(t, res.visual_errors, out / "visual_error.png", title=f"Visual error ({res.reason.value})")
    if np.any(np.isfinite(res.pose_errors)):
        plots.plot_pose_error(t, res.pose_errors, out / "pose_error.png",
                              title=f"Pose error ({res.extra.get('pose_error_source')})")
    if res.desired_roi is not None and res.initial_roi is not None:
        plots.save_difference(difference_image(res.initial_roi, res.desired_roi), out / "difference_initial.png",
                              "initial difference image")
    if res.desired_roi is not None and res.final_roi is not None:
        plots.save_difference(difference_image(res.final_roi, res.desired_roi), out / "difference_final.png",
                              "final difference image")
