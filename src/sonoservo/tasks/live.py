"""The servo loop on external images (``sonoservo run``): frames from a scanner or
``sonoservo serve-sim`` over OpenIGTLink, twists to a robot, a safety supervisor between.

Each received frame (:class:`~sonoservo.bridges.igtl.IGTLFrame`: image [v, u], pixel spacing,
measured probe pose) goes through one :meth:`IntensityServo.step
<sonoservo.servo.servo.IntensityServo.step>` on a sensor of external images
(:meth:`Sensor.for_images <sonoservo.features.sensor.Sensor.for_images>`), then the safety
supervisor:

1. the probe geometry comes from the first frame (image size, pixel spacing; docs/MODEL.md §1 frame at the
   image centre); the ROI (``roi_size``, centred + ``roi_offset``, clipped so that the ROI and
   the margin the filters need fit in the image) is cut out with that margin;
2. in-plane Gaussian pre-filter of σ = ``features.smoothing[0]`` (docs/MODEL.md §6.5);
3. features s = the ROI pixels; visual error C = RMS(s − s*) (grey levels);
4. ∇I by the on-line estimator (:class:`~sonoservo.features.online.OnlineGradientEstimator`, keyframe
   reference by default), with the odometry T_k⁻¹·T_{k+1} of the measured poses: the
   TRANSFORM paired with each frame (``odometry="pose"``), the robot's ``pose()``
   (``"encoders"``), or the first available (``"auto"``);
5. the first frames command the open-loop elevation motion that initialises the estimator
   (:func:`~sonoservo.servo.servo.open_loop_init_twist`, as :func:`~sonoservo.tasks.positioning.run_positioning`:
   ``n_init`` frames out, and as many back with ``init_return``; repeated, at most 4 times, until
   the estimator has its first gz sample); then Gauss–Newton (or LM) on the current L̂:
   v = −λ (L̂ᵀL̂)⁻¹ L̂ᵀ(s − s*), saturated;
6. :meth:`SafetySupervisor.check <sonoservo.servo.safety.SafetySupervisor.check>` (velocity and
   acceleration limits, workspace box on ``robot.pose()``, contact force on
   ``robot.wrench()``, the stale-image watchdog fed with each new frame, the fraction of
   "no echo" ROI pixels as the ROI-out measure, the visual error for divergence) →
   ``robot.send_twist(v, "probe", dt=period)``, or ``robot.stop()`` on a stop.

When no new frame arrives within ``frame_timeout`` the supervisor is still checked (with a zero
twist, so the robot decelerates) and its watchdog ends the run with ``STALE_IMAGE`` once the
last image is older than ``stale_periods`` periods. Every run ends with a
:class:`~sonoservo.servo.stops.StopReason` (logged, returned in the result) and a zero-velocity
command to the robot: converged (C ≤ visual_tol and ‖v‖/λ small for ``hold`` frames), stalled,
diverged, iteration limit or ``max_duration``, singular L̂ᵀL̂, or any safety stop.

The desired image is the session's desired view sent by the server (``desired=None``:
:meth:`IGTLImageSource.desired_frame <sonoservo.bridges.igtl.IGTLImageSource.desired_frame>`,
IMAGE ``DesiredImage`` received on this very connection, as ``serve-sim`` sends one to each
client), the first frame received (``desired="first"``: an explicit choice, for servers that
send no desired view), or a given full frame of the frames' size. A frame whose timestamp is not
newer than the last one processed (sent out of order, or an old one again) is not a new image:
it is skipped and counted (``old_frames``), and only new images feed the stale-image watchdog.
A float image with NaN or infinite pixels is dropped the same way and counted (``corrupt_frames``).
SIGINT / SIGTERM (a :class:`KeyboardInterrupt` in the main thread) ends the run with
``INTERRUPTED`` and the frames measured so far; a connection that ends (the server left, reset
it, sent bytes that are not OpenIGTLink) ends it with ``ERROR`` and the link's diagnosis. There is no ground-truth pose here: the trace records the measured pose, and the
pose error columns hold the true error when the peer publishes it (TRANSFORM
``ErrorToDesired``, as ``serve-sim`` does), else the measured pose relative to the pose of the
desired frame when that is known, else NaN (``pose_error_source`` in the result says which).
"""

from __future__ import annotations

import inspect
import logging
import math
import time
import dataclasses
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, FrameError, Sensor
from sonoservo.imaging.intensity import GreyMap, parse_intensity_range
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.robust import RobustConfig
from sonoservo.servo.safety import SafetyConfig, SafetySupervisor
from sonoservo.servo.servo import IntensityServo, ServoConfig
from sonoservo.servo.stops import StopConfig, StopReason
from sonoservo.realtime import steady_heap
from sonoservo.tasks.live_latency import LatencyMonitor
from sonoservo.tasks.positioning import TRACE_COLUMNS, TRACE_GROUPS, TaskResult
from sonoservo.tasks.trace import Trace

__all__ = [
    "ERROR_NAME",
    "LIVE_TRACE_COLUMNS",
    "FrameError",
    "LiveConfig",
    "make_sensor_for",
    "LiveResult",
    "run_live",
    "live_outcome",
]

log = logging.getLogger(__name__)

#: TRANSFORM holding the true pose error T_desired⁻¹·T (published by serve-sim)
ERROR_NAME = "ErrorToDesired"

#: trace columns: those of positioning (tx..rz = pose error, outside = fraction of "no echo"
#: ROI pixels, vx..wz = the twist actually sent), then the frame, the measured pose and the
#: true error published by the peer (NaN when not known)
_POSE = ["pose_x_mm", "pose_y_mm", "pose_z_mm", "pose_rx_deg", "pose_ry_deg", "pose_rz_deg"]
_TRUE = ["true_tx_mm", "true_ty_mm", "true_tz_mm", "true_rx_deg", "true_ry_deg", "true_rz_deg"]
LIVE_TRACE_COLUMNS = TRACE_COLUMNS + ["frame_index", "frame_timestamp_s", "saturated"] + _POSE + _TRUE
_NC = len(LIVE_TRACE_COLUMNS)
LIVE_TRACE_GROUPS = {**TRACE_GROUPS, "pose": _POSE, "true_error": _TRUE}



@dataclass
class LiveConfig:
    """Settings of :func:`run_live` (SI units).

    features : σ (m; the finest of a coarse-to-fine schedule: none here), on-line estimator
        (``n_ls``, ``beta``, ``d0``, ``online_reference``), open-loop start (``n_init``
        frames at ``init_speed`` m/s along z_p, then back with ``init_return``). Its
        ``gradient``/``prefilter`` are ignored: the live loop always filters each image
        in-plane and estimates gz on-line.
    control : gain λ (1/s), law, speed saturation; ``matrix`` must be ``"current"``.
    stop : convergence / stall / divergence tests and ``max_iter`` (frames processed).
    period : nominal control period (s): the frame period of the source; sent with each twist
        as its duration.
    roi_size : (width, height) pixels, centred, shifted by ``roi_offset`` (du, dv); clipped to
        the image minus the filter margin.
    first_frame_timeout : s to wait for the first frame.
    frame_timeout : s to wait for each next frame before a no-image check (None: 1.5·period).
    max_duration : s of servoing (None: unbounded); ends with ITERATION_LIMIT.
    black_level : grey level at or below which an ROI pixel counts as "no echo" (outside the
        volume, lost contact); their fraction is the supervisor's ``roi_outside``.
    odometry : ``"auto"``, ``"pose"`` (the frames' TRANSFORMs) or ``"encoders"`` (``robot.pose()``);
        the older names ``"image"`` and ``"robot"`` are accepted.
    error_name : TRANSFORM name of the true pose error published by the peer (None: ignore).
    weights, intensity_model : the robust law (:class:`~sonoservo.servo.robust.RobustConfig`,
        docs/MODEL.md §11): per-pixel weights ``"none"``, ``"huber"``, ``"tukey"``,
        ``"confidence"`` (or an M-estimator ``+confidence``), and the intensity change estimated
        with the motion ``"constant"`` (the paper), ``"gain"``, ``"affine"``, ``"affine+depth"``.
    latency_warn_growth : s of growth of the image latency (windowed median, last 100 frames
        against the first 100) that logs a warning (:mod:`sonoservo.tasks.live_latency`).
    intensity_range : ``"auto"`` (default), ``"none"`` or (lo, hi): the frames' grey-level map,
        fixed from the desired image (:class:`~sonoservo.imaging.intensity.GreyMap`: ``auto`` maps
        a stream off the 0–255 scale, 16-bit or float, from the desired image's [min, max]);
        ``black_level`` is on the mapped scale.
    freeze_heap : a full garbage collection before the first frame, then ``gc.freeze()``, so that
        the collector's passes in the loop only walk what the run made (:mod:`sonoservo.realtime`;
        docs/METHOD.md §8.4). The collections seen go into result.json (``gc_pauses``).
    """

    features: FeatureConfig = field(default_factory=FeatureConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    stop: StopConfig = field(default_factory=StopConfig)
    period: float = 0.04
    roi_size: tuple = (100, 150)
    roi_offset: tuple = (0, 0)
    first_frame_timeout: float = 10.0
    frame_timeout: float | None = None
    max_duration: float | None = None
    black_level: float = 0.0
    odometry: str = "auto"
    error_name: str | None = ERROR_NAME
    weights: str = "none"
    intensity_model: str = "constant"
    latency_warn_growth: float = 0.05
    freeze_heap: bool = True
    intensity_range: str | tuple = "auto"

    def __post_init__(self):
        if not (math.isfinite(self.latency_warn_growth) and self.latency_warn_growth > 0):
            raise ValueError(f"latency_warn_growth must be > 0 s, got {self.latency_warn_growth!r}")
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be > 0 s, got {self.period!r}")
        if len(self.features.smoothing) != 1:  # no coarse-to-fine on external images: the finest σ
            self.features = dataclasses.replace(self.features, smoothing=(self.features.smoothing[-1],))
        if self.control.matrix != "current":
            raise ValueError(f"control.matrix must be 'current' on external images (no L_s* without "
                             f"the volume), got {self.control.matrix!r}")
        rs = tuple(self.roi_size)
        if len(rs) != 2 or any(int(n) != n or n < 3 for n in rs):
            raise ValueError(f"roi_size must be (width, height) integers ≥ 3 pixels, got {self.roi_size!r}")
        self.roi_size = (int(rs[0]), int(rs[1]))
        ro = tuple(self.roi_offset)
        if len(ro) != 2 or any(int(n) != n for n in ro):
            raise ValueError(f"roi_offset must be (du, dv) integers (pixels), got {self.roi_offset!r}")
        self.roi_offset = (int(ro[0]), int(ro[1]))
        for nm in ("first_frame_timeout", "frame_timeout", "max_duration"):
            x = getattr(self, nm)
            if x is not None and not (math.isfinite(x) and x > 0):
                raise ValueError(f"{nm} must be > 0 s (or None), got {x!r}")
        if not math.isfinite(self.black_level):
            raise ValueError(f"black_level must be a finite grey level, got {self.black_level!r}")
        self.odometry = {"image": "pose", "robot": "encoders"}.get(self.odometry, self.odometry)   # older names
        if self.odometry not in ("auto", "pose", "encoders"):
            raise ValueError(f"odometry must be 'auto', 'pose' (the frames' TRANSFORMs) or 'encoders' (the "
                             f"robot's pose()) — the --odometry names — got {self.odometry!r}")
        self.robust  # ValueError naming a bad weights or intensity model
        # "auto", "none", "MIN,MAX" or (lo, hi): a ValueError names --intensity-range
        self.intensity_range = parse_intensity_range(self.intensity_range)

    @property
    def robust(self) -> RobustConfig:
        """The law's weights and intensity model."""
        return RobustConfig(weights=self.weights, intensity=self.intensity_model)

    @property
    def wait(self) -> float:
        """s to wait for each next frame."""
        return 1.5 * self.period if self.frame_timeout is None else self.frame_timeout


def make_sensor_for(shape, spacing, config: LiveConfig) -> Sensor:
    """The sensor of external frames of ``shape`` (H, W) and ``spacing`` (s_u, s_v) m: ROI crop,
    in-plane pre-filter, on-line gz (:meth:`~sonoservo.features.sensor.Sensor.for_images`)."""
    return Sensor.for_images(shape, spacing, config.features, roi_size=config.roi_size,
                             roi_offset=config.roi_offset, black_level=config.black_level)


@dataclass
class LiveResult(TaskResult):
    """Outcome of :func:`run_live` (a :class:`~sonoservo.tasks.results.TaskResult`): ``trace`` has
    :data:`LIVE_TRACE_COLUMNS`; ``poses`` the measured poses (NaN where none);
    ``final_pose_error`` NaN when unknown; ``events`` the supervisor's events."""

    events: list = field(default_factory=list)

    def summary(self) -> dict:
        s = super().summary()
        e = np.asarray(self.final_pose_error, float)
        if not np.all(np.isfinite(e)):
            s["final_pose_error"] = None
            s["final_translation_error_mm"] = None
            s["final_rotation_error_deg"] = None
        if not np.isfinite(s.get("final_visual_error", np.nan)):
            s["final_visual_error"] = None
        s["safety_events"] = [{"kind": ev.kind, "reason": ev.reason.value, "message": ev.message,
                               "t": round(float(ev.t), 4), "check": int(ev.check_index)}
                              for ev in self.events[:200]]
        if len(self.events) > 200:
            s["safety_events_dropped"] = len(self.events) - 200
        return s


def _true_error(source, frame, name):
    if name is None:
        return None
    fn = getattr(source, "true_error", None)
    if fn is not None:
        return fn(frame)
    link = getattr(source, "link", None)
    if link is None:
        return None
    got = link.transform_at(name, frame.timestamp)
    return None if got is None else got[0]


def run_live(source, robot, config: LiveConfig | None = None, supervisor: SafetySupervisor | None = None,
             desired=None, progress=None, scene=None) -> LiveResult:
    """Servo ``robot`` on the frames of ``source`` (see the module docstring).

    Parameters
    ----------
    source : has ``wait_frame(timeout) -> IGTLFrame`` raising TimeoutError when no new frame
        comes (:class:`~sonoservo.bridges.igtl.IGTLImageSource`, or
        :class:`~sonoservo.bridges.serve_sim.LocalSimSource`).
    robot : a :class:`~sonoservo.bridges.robots.RobotInterface` (``send_twist``, ``stop``,
        ``pose``, ``wrench``).
    config : :class:`LiveConfig`.
    supervisor : a :class:`~sonoservo.servo.safety.SafetySupervisor` (default: one with
        ``SafetyConfig(period=config.period)``); a latched stop is not reset here.
    desired : None (the source's desired view: ``source.desired_frame(first_frame_timeout)``,
        TimeoutError if it sends none), ``"first"`` (the first frame received), a 2-D array (a
        full frame of the source's size) or an IGTLFrame.
    progress : optional ``progress(k, C)`` called every 25 frames.
    scene : optional :class:`~sonoservo.bridges.igtl_endpoints.ScenePublisher` (3D Slicer): each
        processed frame is published in place at its measured pose, with the desired pose.

    Returns a :class:`LiveResult`; the robot has been sent a zero velocity. A
    KeyboardInterrupt (SIGINT, or SIGTERM turned into one by the caller) returns the
    ``INTERRUPTED`` result of what was measured.
    """
    cfg = config or LiveConfig()
    run = _Live(source, robot, cfg, supervisor or SafetySupervisor(SafetyConfig(period=cfg.period)), progress)
    run.scene = scene
    # the heap frozen before the first frame is asked for: the full collection (60–100 ms) then
    # delays no frame of the loop
    with steady_heap(cfg.freeze_heap) as run.gc_pauses:
        return _run(run, source, cfg, desired)


def _run(run, source, cfg, desired) -> LiveResult:
    """The body of :func:`run_live` (its heap frozen)."""
    from sonoservo.bridges.igtl import IGTLError
    from sonoservo.bridges.robots import RobotError
    from sonoservo.servo.servo import NoTextureError

    try:
        if desired is None:
            desired = source.desired_frame(cfg.first_frame_timeout)
        try:
            frame = run.first_frame()
        except TimeoutError as exc:
            return run.finish(StopReason.STALE_IMAGE, f"no first image: {exc}")
        first = isinstance(desired, str) and desired == "first"
        try:
            run.start(frame, None if first else desired)
        except NoTextureError as exc:   # a blank desired image: nothing to servo on
            return run.finish(StopReason.SINGULAR, str(exc))
        with threadpool_limits(1):
            # the newest frame once warmed up: the first one may be old by now (with a given target
            # it only gave the geometry), and catching up on old frames would bunch the commands
            nxt = run.next_frame()
            reason, message = run.loop(nxt if first or nxt is not None else frame)
    except KeyboardInterrupt as exc:  # finish() stops the robot
        return run.finish(StopReason.INTERRUPTED, f"interrupted ({exc or 'SIGINT'}) after {run.k} frames")
    except IGTLError as exc:  # the message names the peer and what it did
        return run.finish(StopReason.ERROR, str(exc))
    except (RobotError, ConnectionError, FrameError) as exc:
        return run.finish(StopReason.ERROR, f"{type(exc).__name__}: {exc}")
    return run.finish(reason, message)


def live_outcome(reason: StopReason, message: str, config: LiveConfig | None = None) -> LiveResult:
    """The :class:`LiveResult` of a live run that ended before it had a source or a robot
    (the server could not be reached, an interrupt while connecting): no frame, no trace."""
    run = _Live(None, None, config or LiveConfig(), SafetySupervisor(SafetyConfig()), None)
    log.info("live servo ended (%s): %s", reason.value, message)
    return run.result(reason, message)


def _link_facts(source, scene) -> dict:
    """What result.json says of the wire: the frames' time source, the messages dropped for a
    bad CRC, the header version sent, the frames published to 3D Slicer."""
    link = getattr(source, "link", None)
    out = {}
    ts = getattr(source, "timestamp_source", None)
    if ts is not None:
        out["frame_timestamps"] = ts if ts == "sender" else "arrival (the sender's timestamps are 0)"
    if link is not None:
        out["bad_crc"] = int(getattr(link, "bad_crc", 0))
        out["igtl_version"] = int(getattr(link, "header_version", 1))
    if scene is not None:
        out["slicer"] = {"address": f"{scene.link.host}:{scene.link.port}", "published": scene.published,
                         "lost": scene.lost}
    return out


class _Live:
    """The state of one live run: the source, the robot, the supervisor, the sensor and servo."""

    def __init__(self, source, robot, cfg: LiveConfig, sup: SafetySupervisor, progress):
        self.source, self.robot, self.cfg, self.sup, self.progress = source, robot, cfg, sup, progress
        self.t_start = time.monotonic()
        self.sensor = self.servo = None
        self.trace = self.poses = None
        self.T_des = self.initial = self.final = None
        self.err_src = "none"
        self.k = 0
        self.t_loop = 0.0
        self.n_missed = 0
        self.n_old = 0
        self.n_corrupt = 0
        self.key_prev = self.M_prev = self.t_prev = None
        self.scene = None
        self.latency = LatencyMonitor(window=100, warn_growth=cfg.latency_warn_growth)
        self.gc_pauses = None

    # -- set-up -------------------------------------------------------------------------
    def first_frame(self):
        # the oldest frame still held: a peer may show the desired view only in its first frame
        if "newest" in inspect.signature(self.source.wait_frame).parameters:
            return self.source.wait_frame(self.cfg.first_frame_timeout, newest=False)
        return self.source.wait_frame(self.cfg.first_frame_timeout)

    def start(self, frame, desired) -> None:
        """Sensor of the frame geometry, warm-up, the desired image, the watchdog armed."""
        cfg = self.cfg
        self.sensor = make_sensor_for(frame.image.shape, frame.spacing, cfg)
        stop = dataclasses.replace(cfg.stop, max_outside=1.0)   # "no echo" is the supervisor's test
        self.servo = IntensityServo(self.sensor, ServoConfig(control=cfg.control, stop=stop, period=cfg.period,
                                                             robust=cfg.robust))
        dimg = frame.image if desired is None else np.asarray(getattr(desired, "image", desired), np.float32)
        self.grey = GreyMap.for_image(dimg, cfg.intensity_range)   # fixed for the run (docs/MODEL.md §2.1)
        first = self.grey(frame.image)
        self.servo.warm_up(first)
        key0 = (frame.message_id, frame.timestamp)
        if desired is None:
            self.servo.set_desired(first)
            self.T_des = None if frame.pose is None else np.asarray(frame.pose, float)
            # the first frame is the desired image, not a servo iteration (as in positioning, the
            # estimator starts from the first image at the start pose)
            self.key_prev, self.t_prev = key0, frame.timestamp
        else:
            shape = (self.sensor.probe.height, self.sensor.probe.width)
            if dimg.ndim != 2 or dimg.shape != shape:
                raise ValueError(f"desired image of shape {dimg.shape}, expected the frames' {shape} [v, u]")
            self.servo.set_desired(self.grey(dimg))
            dp = getattr(desired, "pose", None)
            self.T_des = None if dp is None else np.asarray(dp, float)
        nmax = int(cfg.stop.max_iter)
        self.trace = Trace(LIVE_TRACE_COLUMNS, nmax, groups=LIVE_TRACE_GROUPS, fill=np.nan)
        self.poses = np.full((nmax, 4, 4), np.nan)
        self.sup.frame(key0, timestamp=time.monotonic())  # arms the stale-image watchdog (after the warm-up)

    # -- the loop -------------------------------------------------------------------------
    def next_frame(self):
        try:
            return self.source.wait_frame(self.cfg.wait)
        except TimeoutError:
            return None

    def robot_pose(self):
        try:
            return self.robot.pose()
        except Exception as exc:  # no pose available: no workspace check, no robot odometry
            log.debug("live: robot.pose() unavailable: %s", exc)
            return None

    def stop_robot(self) -> None:
        if self.robot is None:
            return
        try:
            self.robot.stop()
        except Exception as exc:  # a robot gone: the stop is still the right request
            log.error("live: robot.stop() failed: %s", exc)

    def over_time(self) -> bool:
        d = self.cfg.max_duration
        return d is not None and time.monotonic() - self.t_start > d

    def no_frame(self):
        """No new image this period: the supervisor decelerates (or stops) the robot."""
        self.n_missed += 1
        d = self.sup.check(np.zeros(6), pose=self.robot_pose(), wrench=self.robot.wrench(), now=time.monotonic())
        if not d.ok:
            return d.reason, d.message
        self.robot.send_twist(d.v, "probe", dt=self.cfg.period)
        if self.over_time():
            return StopReason.ITERATION_LIMIT, f"duration limit {self.cfg.max_duration:g} s reached"
        return None

    def loop(self, frame):
        """Frames until a stop: (reason, message)."""
        while True:
            if frame is not None and (frame.message_id, frame.timestamp) == self.key_prev:
                frame = None  # the same image again: not a new one
            elif frame is not None and self.t_prev is not None and frame.timestamp <= self.t_prev:
                self.n_old += 1  # out of order or an old one again: not a new image
                log.debug("live: frame %s skipped: timestamp %.6f not newer than %.6f", frame.index,
                          frame.timestamp, self.t_prev)
                frame = None
            elif frame is not None and frame.image.dtype.kind == "f" and not np.isfinite(frame.image).all():
                self.n_corrupt += 1  # NaN / inf pixels (a float stream's processing fault): dropped, counted
                log.warning("live: frame %s dropped: %d non-finite pixel(s)", frame.index,
                            int(np.count_nonzero(~np.isfinite(frame.image))))
                self.key_prev = (frame.message_id, frame.timestamp)
                frame = None
            if frame is None:
                stop = self.no_frame()
                if stop is not None:
                    return stop
                frame = self.next_frame()
                continue
            stop = self.iteration(frame)
            if stop is not None:
                return stop
            if self.over_time():
                return StopReason.ITERATION_LIMIT, f"duration limit {self.cfg.max_duration:g} s reached"
            frame = self.next_frame()

    def measured_pose(self, frame, Tr):
        o = self.cfg.odometry
        M = frame.pose if o == "pose" else Tr if o == "encoders" else (frame.pose if frame.pose is not None else Tr)
        return None if M is None else np.asarray(M, float)

    def iteration(self, frame):
        """One frame: servo step, supervisor, command, trace. Returns (reason, message) or None."""
        cfg, sup = self.cfg, self.sup
        key = (frame.message_id, frame.timestamp)
        self.key_prev, self.t_prev = key, frame.timestamp
        t0 = time.perf_counter()
        Tr = self.robot_pose()
        M = self.measured_pose(frame, Tr)
        if M is None:
            return StopReason.ERROR, (f"no measured probe pose for odometry ({cfg.odometry}): the frames carry "
                                      f"no TRANSFORM and the robot gives no pose")
        odo = None if self.M_prev is None else se3.inv(self.M_prev) @ M
        self.M_prev = M
        cmd = self.servo.step(self.grey(frame.image), odometry=odo)
        roi = self.servo.observation.image
        if self.initial is None:
            self.initial = np.array(roi, np.float32)
        self.final = roi
        sent, sat = np.zeros(6), 0
        reason, message = cmd.reason, cmd.message
        if reason is None or reason in (StopReason.CONVERGED, StopReason.STALLED, StopReason.ITERATION_LIMIT):
            d = sup.check(cmd.twist, pose=Tr, wrench=self.robot.wrench(), now=time.monotonic(), frame_id=key,
                          roi_outside=cmd.outside, visual_error=None if cmd.open_loop else cmd.visual_error)
            if d.ok and reason is None:
                self.robot.send_twist(d.v, "probe", dt=cfg.period)
                sent, sat = d.v, len(d.saturated)
                self.latency.add(frame.arrival, time.time(), frame.timestamp)
            elif not d.ok:
                reason, message = d.reason, d.message
        dt_it = time.perf_counter() - t0
        self.t_loop += dt_it
        self.record(frame, cmd, M, sent, sat, dt_it)
        if self.scene is not None:
            self.scene.publish(frame.image, frame.spacing, M, self.T_des, frame.timestamp)
        if reason is not None:
            return reason, message
        if self.progress is not None and self.k % 25 == 0:
            self.progress(self.k, cmd.visual_error)
        return None

    def record(self, frame, cmd, M, sent, sat, dt_it) -> None:
        tr, k = self.trace, self.k
        Terr = _true_error(self.source, frame, self.cfg.error_name)
        tr[k, "iteration"] = k
        tr[k, "time_s"] = time.monotonic() - self.t_start
        tr[k, "visual_error"] = cmd.visual_error
        tr[k, "sigma_mm"] = cmd.sigma * 1e3
        if Terr is not None:
            tr[k, "pose_error"] = se3.mm_deg_from_pose(Terr)
            self.err_src = self.cfg.error_name
        elif self.T_des is not None:
            tr[k, "pose_error"] = se3.mm_deg_from_pose(se3.inv(self.T_des) @ M)
            if self.err_src == "none":
                self.err_src = "measured"
        tr[k, "twist"] = se3.mm_deg_from_vector(sent)
        tr[k, "outside"] = cmd.outside
        tr[k, "iteration_ms"] = dt_it * 1e3
        tr[k, "frame_index"] = frame.index
        tr[k, "frame_timestamp_s"] = frame.timestamp
        tr[k, "saturated"] = sat
        tr[k, "pose"] = se3.mm_deg_from_pose(M)
        tr[k, "true_error"] = np.nan if Terr is None else se3.mm_deg_from_pose(Terr)
        self.poses[k] = M
        self.k = k + 1

    # -- the result -----------------------------------------------------------------------
    def finish(self, reason, message) -> LiveResult:
        if self.n_old:
            message += (f" ({self.n_old} frames whose timestamp was not newer than the last one "
                        f"processed were skipped)")
        if self.n_corrupt:
            message += f" ({self.n_corrupt} frames with NaN or infinite pixels were dropped)"
        # info: the result carries the reason to the caller (`run` prints it, once)
        log.info("live servo ended (%s): %s", reason.value, message)
        self.stop_robot()
        return self.result(reason, message)

    def result(self, reason, message) -> LiveResult:
        cfg, fc, cc, n = self.cfg, self.cfg.features, self.cfg.control, self.k
        trace = np.zeros((0, _NC)) if self.trace is None else self.trace.rows(n)
        poses = np.zeros((0, 4, 4)) if self.poses is None else self.poses[:n].copy()
        last = trace[-1] if len(trace) else None
        ci = LIVE_TRACE_COLUMNS.index
        fe = last[ci("tx_mm"):ci("tx_mm") + 6].copy() if last is not None else np.full(6, np.nan)
        fC = float(last[ci("visual_error")]) if last is not None else float("nan")
        ex = {"probe": "2d (external images)", "gradient": "online", "matrix": cc.matrix, "law": cc.law,
              "gain": cc.gain, "period_s": cfg.period, "smoothing_mm": [fc.smoothing[-1] * 1e3],
              "online_reference": fc.online_reference, "n_init": fc.n_init,
              "init_return": bool(getattr(fc, "init_return", False)),
              "pose_error_source": self.err_src, "robot": "none" if self.robot is None else getattr(self.robot, "name", type(self.robot).__name__),
              "wall_time_s": round(time.monotonic() - self.t_start, 3), "missed_frames": self.n_missed,
              "old_frames": self.n_old, "corrupt_frames": self.n_corrupt, "weights": cfg.weights, "intensity_model": cfg.intensity_model,
              "intensity_map": None if getattr(self, "grey", None) is None else self.grey.record()}
        ex.update(_link_facts(self.source, self.scene))
        ex.update(self.latency.report())
        if self.gc_pauses is not None:   # the collector's pauses during the run (sonoservo.realtime)
            ex["gc_pauses"] = {**self.gc_pauses.summary(), "heap_frozen": bool(self.cfg.freeze_heap)}
        desired_img = None
        if self.sensor is not None:
            p = self.sensor.probe
            r = p.roi
            ex.update({"image_size": [p.width, p.height],
                       "pixel_size_mm": [s * 1e3 for s in p.pixel_size],
                       "roi": {"u": r.u, "v": r.v, "width": r.width, "height": r.height},
                       "gz_samples": int(self.sensor.estimator.n_samples)})
            desired_img = self.servo.desired_image
        if self.T_des is not None and np.all(np.isfinite(self.T_des)):
            ex["desired_pose"] = [float(x) for x in se3.mm_deg_from_pose(self.T_des)]
        return LiveResult(
            converged=reason == StopReason.CONVERGED, reason=reason, message=message, iterations=int(n),
            final_pose_error=fe, final_visual_error=fC,
            mean_iteration_ms=self.t_loop / max(n, 1) * 1e3, trace=trace, poses=poses,
            desired_pose=np.full((4, 4), np.nan) if self.T_des is None else self.T_des,
            desired_roi=desired_img, initial_roi=self.initial,
            final_roi=None if self.final is None else np.array(self.final, np.float32), extra=ex,
            events=list(self.sup.events))
