"""The servo loop on external images (``sonoservo run``): frames from a scanner or
``sonoservo serve-sim`` over OpenIGTLink, twists to a robot, a safety supervisor between.

Each received frame (:class:`~sonoservo.bridges.igtl.IGTLFrame`: image [v, u], pixel spacing,
measured probe pose):

1. the probe geometry comes from the frame (image size, pixel spacing; SPEC §1 frame at the
   image centre); the ROI (``roi_size``, centred + ``roi_offset``, clipped so that the ROI and
   the margin the filters need fit in the image) is cut out with that margin;
2. in-plane Gaussian pre-filter of σ = ``features.smoothing[0]`` (SPEC §6.5);
3. features s = the ROI pixels; visual error C = RMS(s − s*) (grey levels);
4. ∇I by the on-line estimator (:class:`~sonoservo.features.filters.OnlineGradientEstimator`, keyframe
   reference by default), with the odometry T_k⁻¹·T_{k+1} of the measured poses: the
   TRANSFORM paired with each frame (``odometry="image"``), the robot's ``pose()``
   (``"robot"``), or the first available (``"auto"``);
5. the first frames command the open-loop elevation motion that initialises the estimator
   (:func:`~sonoservo.tasks.positioning.open_loop_init_twist`, as :func:`~sonoservo.tasks.positioning.run_positioning`:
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

The desired image is the first frame received unless ``desired`` is given (a full frame of the
same size). There is no ground-truth pose here: the trace records the measured pose, and the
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

from sonoservo import features as ft
from sonoservo import se3
from sonoservo.servo.laws import ControlConfig, control_velocity, is_singular, saturate
from sonoservo.servo.stops import StopConfig, StopMonitor
from sonoservo.servo.interaction import normal_equations
from sonoservo.servo.safety import SafetyConfig, SafetySupervisor
from sonoservo.features.sensor import FeatureConfig
from sonoservo.servo.stops import StopReason
from sonoservo.servo.servo import open_loop_init_twist
from sonoservo.tasks.positioning import TRACE_COLUMNS, TaskResult

__all__ = [
    "ERROR_NAME",
    "LIVE_TRACE_COLUMNS",
    "FrameError",
    "LiveConfig",
    "LiveFeatures",
    "LiveResult",
    "run_live",
]

log = logging.getLogger(__name__)

#: TRANSFORM holding the true pose error T_desired⁻¹·T (published by serve-sim)
ERROR_NAME = "ErrorToDesired"

#: trace columns: those of positioning (tx..rz = pose error, outside = fraction of "no echo"
#: ROI pixels, vx..wz = the twist actually sent), then the frame, the measured pose and the
#: true error published by the peer (NaN when not known)
LIVE_TRACE_COLUMNS = TRACE_COLUMNS + [
    "frame_index", "frame_timestamp_s", "saturated",
    "pose_x_mm", "pose_y_mm", "pose_z_mm", "pose_rx_deg", "pose_ry_deg", "pose_rz_deg",
    "true_tx_mm", "true_ty_mm", "true_tz_mm", "true_rx_deg", "true_ry_deg", "true_rz_deg",
]
_NC = len(LIVE_TRACE_COLUMNS)
_SAFE_REASONS = (StopReason.CONVERGED, StopReason.ITERATION_LIMIT)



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
    odometry : ``"auto"``, ``"image"`` (frame TRANSFORMs) or ``"robot"`` (``robot.pose()``).
    error_name : TRANSFORM name of the true pose error published by the peer (None: ignore).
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

    def __post_init__(self):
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
        if self.odometry not in ("auto", "image", "robot"):
            raise ValueError(f"odometry must be 'auto', 'image' or 'robot', got {self.odometry!r}")

    @property
    def wait(self) -> float:
        """s to wait for each next frame."""
        return 1.5 * self.period if self.frame_timeout is None else self.frame_timeout


class FrameError(ValueError):
    """A received frame does not fit the geometry of the first one."""


class LiveFeatures:
    """ROI features of external frames: crop (ROI + margin), in-plane pre-filter, s, the
    on-line gradient. Geometry from the first frame (image (H, W), spacing (s_u, s_v) m).

    Attributes: ``probe`` (:class:`~sonoservo.imaging.probes.Probe2D` of the frame geometry and the
    clipped ROI), ``x``, ``y`` (N,) probe-frame pixel coordinates (m), ``estimator``.
    """

    def __init__(self, shape, spacing, config: LiveConfig):
        from sonoservo.imaging.probes import Probe2D, ProbeError

        H, W = (int(n) for n in shape)
        sp = np.asarray(spacing, float).reshape(-1)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
            raise ValueError(f"pixel spacing must be (s_u, s_v) > 0 m, got {spacing!r}")
        fc = config.features
        self.sigma = float(fc.smoothing[0])
        self.spacing = (float(sp[0]), float(sp[1]))
        self.em = ft.online_margin(fc.online_reference)
        self.pm = ft.margin_for(self.sigma, self.spacing, 0)
        m = self.em + self.pm
        self.margin = m
        rw = min(config.roi_size[0], W - 2 * m)
        rh = min(config.roi_size[1], H - 2 * m)
        if rw < 3 or rh < 3:
            raise ValueError(f"the {W}×{H} image is too small: the ROI needs a {m}-pixel margin on each "
                             f"side (on-line estimator {self.em} + pre-filter {self.pm} at σ = "
                             f"{self.sigma * 1e3:g} mm)")
        try:
            probe = Probe2D(width=W, height=H, pixel_size=self.spacing, roi_size=(rw, rh),
                            roi_offset=config.roi_offset)
        except ProbeError as exc:
            raise ValueError(f"roi_offset {config.roi_offset}: {exc}") from None
        u_lo, v_lo, nu, nv = probe.window(m)
        if u_lo < 0 or v_lo < 0 or u_lo + nu > W or v_lo + nv > H:
            raise ValueError(f"roi_offset {config.roi_offset} moves the ROI {rw}×{rh} and its {m}-pixel "
                             f"margin out of the {W}×{H} image")
        self.probe = probe
        self.shape = (H, W)
        self.win = (slice(v_lo, v_lo + nv), slice(u_lo, u_lo + nu))
        self.roi_slices = probe.roi.slices
        x, y = probe.roi_xy()
        self.x = np.ascontiguousarray(x, np.float32).reshape(-1)
        self.y = np.ascontiguousarray(y, np.float32).reshape(-1)
        self.estimator = ft.OnlineGradientEstimator(x, y, self.spacing, n_ls=fc.n_ls, beta=fc.beta, d0=fc.d0,
                                                    reference=fc.online_reference)
        self._wbuf = np.empty((nv, nu), np.float32)
        self._fbuf = np.empty((nv, nu), np.float32)
        self.black_level = float(config.black_level)

    @property
    def n_features(self) -> int:
        return self.x.size

    def warm_up(self) -> None:
        """Run every kernel of the loop once on dummy data: numba loads (or compiles) a kernel
        at its first call, which takes from tenths of a second to seconds — not to be paid
        inside the servo loop."""
        e0 = self.estimator
        est = ft.OnlineGradientEstimator(e0.x, e0.y, self.spacing, n_ls=e0.n_ls, beta=e0.beta, eps=e0.eps,
                                         reference=e0.reference)
        img = np.random.default_rng(0).uniform(0, 255, self.shape).astype(np.float32)
        w = self.filtered_window(img).copy()
        est.update(w, None)
        M = np.eye(4)
        M[2, 3] = 2.0 * est.d0 + 1e-4  # one elevation step: a gz sample
        gx, gy, gz = est.update(w, M)
        e = np.zeros(self.n_features, np.float32)
        normal_equations(gx, gy, gz, self.x, self.y, None, e)
        self.black_fraction(img)

    def check(self, image) -> np.ndarray:
        img = np.asarray(image)
        if img.shape != self.shape:
            raise FrameError(f"image of shape {img.shape}, expected {self.shape} (the geometry of the first "
                             f"frame): the image size changed")
        return img

    def filtered_window(self, image) -> np.ndarray:
        """The pre-filtered ROI + estimator margin (float32, (h + 2em, w + 2em)); internal buffer."""
        img = self.check(image)
        self._wbuf[...] = img[self.win]
        f = ft.gaussian_prefilter_images(self._wbuf, self.spacing, self.sigma, out=self._fbuf)
        p = self.pm
        return f[p:f.shape[0] - p, p:f.shape[1] - p] if p else f

    def features(self, image) -> np.ndarray:
        """s (N,) float32 copy: the pre-filtered ROI pixels."""
        w = self.filtered_window(image)
        e = self.em
        return np.ascontiguousarray(w[e:w.shape[0] - e, e:w.shape[1] - e]).reshape(-1).copy()

    def black_fraction(self, image) -> float:
        """Fraction of the raw ROI pixels at or below ``black_level`` ("no echo")."""
        roi = self.check(image)[self.roi_slices]
        return float(np.count_nonzero(roi <= self.black_level)) / roi.size


@dataclass
class LiveResult(TaskResult):
    """Outcome of :func:`run_live` (a :class:`~sonoservo.tasks.positioning.TaskResult`): ``trace`` has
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
             desired=None, progress=None) -> LiveResult:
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
    desired : None (the first frame is the desired image), a 2-D array (a full frame of the
        source's size) or an IGTLFrame.
    progress : optional ``progress(k, C)`` called every 25 frames.

    Returns a :class:`LiveResult`; the robot has been sent a zero velocity.
    """
    cfg = config or LiveConfig()
    sup = supervisor or SafetySupervisor(SafetyConfig(period=cfg.period))
    fc, cc = cfg.features, cfg.control
    dt = cfg.period
    t_start = time.monotonic()
    reason: StopReason | None = None
    message = ""

    def stop_robot():
        try:
            robot.stop()
        except Exception as exc:  # a robot gone: the stop is still the right request
            log.error("live: robot.stop() failed: %s", exc)

    def finish(reason, message, **kw):
        lvl = logging.INFO if reason in _SAFE_REASONS else logging.WARNING
        log.log(lvl, "live servo ended (%s): %s", reason.value, message)
        stop_robot()
        return _result(reason, message, **kw)

    def _result(reason, message, trace=None, poses=None, feats=None, desired_img=None,
                initial=None, final=None, T_des=None, n=0, t_loop=0.0, extra=None, err_src="none"):
        trace = np.zeros((0, _NC)) if trace is None else trace[:n].copy()
        poses = np.zeros((0, 4, 4)) if poses is None else poses[:n].copy()
        last = trace[-1] if len(trace) else None
        fe = last[4:10].copy() if last is not None else np.full(6, np.nan)
        fC = float(last[2]) if last is not None else float("nan")
        ex = {"probe": "2d (external images)", "gradient": "online", "matrix": cc.matrix, "law": cc.law,
              "gain": cc.gain, "period_s": dt, "smoothing_mm": [fc.smoothing[0] * 1e3],
              "online_reference": fc.online_reference, "n_init": fc.n_init,
              "init_return": bool(getattr(fc, "init_return", False)),
              "pose_error_source": err_src, "robot": getattr(robot, "name", type(robot).__name__),
              "wall_time_s": round(time.monotonic() - t_start, 3)}
        if feats is not None:
            r = feats.probe.roi
            ex.update({"image_size": [feats.shape[1], feats.shape[0]],
                       "pixel_size_mm": [s * 1e3 for s in feats.spacing],
                       "roi": {"u": r.u, "v": r.v, "width": r.width, "height": r.height},
                       "gz_samples": int(feats.estimator.n_samples)})
        if T_des is not None and np.all(np.isfinite(T_des)):
            ex["desired_pose"] = [float(x) for x in se3.mm_deg_from_pose(T_des)]
        if extra:
            ex.update(extra)
        return LiveResult(
            converged=reason == StopReason.CONVERGED, reason=reason, message=message, iterations=int(n),
            final_pose_error=fe, final_visual_error=fC,
            mean_iteration_ms=t_loop / max(n, 1) * 1e3, trace=trace, poses=poses,
            desired_pose=np.full((4, 4), np.nan) if T_des is None else T_des,
            desired_roi=desired_img, initial_roi=initial, final_roi=final, extra=ex,
            events=list(sup.events))

    # -- the first frame: geometry and the desired image -------------------------------
    try:
        # the oldest frame still held: a peer may show the desired view only in its first frame
        if "newest" in inspect.signature(source.wait_frame).parameters:
            frame = source.wait_frame(cfg.first_frame_timeout, newest=False)
        else:
            frame = source.wait_frame(cfg.first_frame_timeout)
    except TimeoutError as exc:
        return finish(StopReason.STALE_IMAGE, f"no first image: {exc}")
    key0 = (frame.message_id, frame.timestamp)
    feats = LiveFeatures(frame.image.shape, frame.spacing, cfg)
    feats.warm_up()
    roi_shape = (feats.probe.roi.height, feats.probe.roi.width)
    T_des = None
    if desired is None:
        s_star = feats.features(frame.image)
        T_des = None if frame.pose is None else np.asarray(frame.pose, float)
    else:
        dimg = getattr(desired, "image", desired)
        dimg = np.asarray(dimg, np.float32)
        if dimg.ndim != 2 or dimg.shape != feats.shape:
            raise ValueError(f"desired image of shape {dimg.shape}, expected the frames' {feats.shape} [v, u]")
        s_star = feats.features(dimg)
        dp = getattr(desired, "pose", None)
        T_des = None if dp is None else np.asarray(dp, float)
    desired_img = s_star.reshape(roi_shape).copy()

    nmax = int(cfg.stop.max_iter)
    trace = np.full((nmax, _NC), np.nan)
    poses = np.full((nmax, 4, 4), np.nan)
    monitor = StopMonitor(cfg.stop, cc.gain)
    H = np.empty((6, 6))
    b = np.empty(6)
    e = np.empty(feats.n_features, np.float32)
    M_prev = None
    key_prev = None
    initial = final = None
    err_src = "none"
    k = 0
    t_loop = 0.0
    zero = np.zeros(6)
    n_missed = 0
    closed = False
    n_open = fc.n_init * (2 if getattr(fc, "init_return", False) else 1)

    def robot_pose():
        try:
            return robot.pose()
        except Exception as exc:  # no pose available: no workspace check, no robot odometry
            log.debug("live: robot.pose() unavailable: %s", exc)
            return None

    def next_frame():
        try:
            f = source.wait_frame(cfg.wait)
        except TimeoutError:
            return None
        return f

    kw = {"trace": trace, "poses": poses, "feats": feats, "desired_img": desired_img, "T_des": T_des}
    sup.frame(key0, timestamp=time.monotonic())  # arms the stale-image watchdog (after the warm-up)
    if desired is None:
        # the first frame is the desired image, not a servo iteration (as in positioning, the
        # estimator starts from the first image at the start pose)
        key_prev = key0
        frame = next_frame()
    try:
        with threadpool_limits(1):
            while True:
                if frame is not None:
                    key = (frame.message_id, frame.timestamp)
                    if key == key_prev:
                        frame = None  # the same image again: not a new one
                if frame is None:
                    n_missed += 1
                    Tr = robot_pose()
                    d = sup.check(zero, pose=Tr, wrench=robot.wrench(), now=time.monotonic())
                    if not d.ok:
                        reason, message = d.reason, d.message
                        break
                    robot.send_twist(d.v, "probe", dt=dt)
                    if cfg.max_duration is not None and time.monotonic() - t_start > cfg.max_duration:
                        reason = StopReason.ITERATION_LIMIT
                        message = f"duration limit {cfg.max_duration:g} s reached"
                        break
                    frame = next_frame()
                    continue
                key_prev = key
                t0 = time.perf_counter()
                Tr = robot_pose()
                if cfg.odometry == "image":
                    M = frame.pose
                elif cfg.odometry == "robot":
                    M = Tr
                else:
                    M = frame.pose if frame.pose is not None else Tr
                if M is None:
                    reason = StopReason.ERROR
                    message = (f"no measured probe pose for odometry ({cfg.odometry}): the frames carry no "
                               f"TRANSFORM and the robot gives no pose")
                    break
                M = np.asarray(M, float)
                odo = None if M_prev is None else se3.inv(M_prev) @ M
                M_prev = M
                # features and gradient
                win = feats.filtered_window(frame.image)
                gx, gy, gz = feats.estimator.update(win, odo)
                em = feats.em
                roi = win[em:win.shape[0] - em, em:win.shape[1] - em]
                np.subtract(np.ascontiguousarray(roi).reshape(-1), s_star, out=e)
                C = float(np.sqrt(np.dot(e, e) / e.size))
                black = feats.black_fraction(frame.image)
                if initial is None:
                    initial = np.array(roi, np.float32)
                final = roi
                # control
                # the open-loop elevation start of positioning (n_init frames out, and as many
                # back with init_return), repeated until the estimator has its first gz sample
                # (the robot's latency may delay the motion it needs), at most 4 times
                closed = closed or (k >= n_open and (feats.estimator.n_samples > 0 or k >= 4 * n_open))
                if not closed:
                    v = open_loop_init_twist(k % n_open, fc)
                else:
                    normal_equations(gx, gy, gz, feats.x, feats.y, None, e, H, b)
                    if is_singular(H, cfg.stop.rcond):
                        reason = StopReason.SINGULAR
                        message = "L̂ᵀL̂ is singular (no image gradient in the ROI)"
                        v = zero
                    else:
                        v = control_velocity(H, b, cc.gain, cc.law, cc.mu)
                        v, _ = saturate(v, cc.max_linear_speed, cc.max_angular_speed)
                sent = zero
                sat = 0
                if reason is None:
                    d = sup.check(v, pose=Tr, wrench=robot.wrench(), now=time.monotonic(),
                                  frame_id=key, roi_outside=black, visual_error=C if closed else None)
                    if d.ok:
                        robot.send_twist(d.v, "probe", dt=dt)
                        sent = d.v
                        sat = len(d.saturated)
                    else:
                        reason, message = d.reason, d.message
                dt_it = time.perf_counter() - t0
                t_loop += dt_it
                # trace
                Terr = _true_error(source, frame, cfg.error_name)
                row = trace[k]
                row[0] = k
                row[1] = time.monotonic() - t_start
                row[2] = C
                row[3] = feats.sigma * 1e3
                if Terr is not None:
                    row[4:10] = se3.mm_deg_from_pose(Terr)
                    err_src = cfg.error_name
                elif T_des is not None:
                    row[4:10] = se3.mm_deg_from_pose(se3.inv(T_des) @ M)
                    if err_src == "none":
                        err_src = "measured"
                row[10:16] = se3.mm_deg_from_vector(sent)
                row[16] = black
                row[17] = dt_it * 1e3
                row[18] = frame.index
                row[19] = frame.timestamp
                row[20] = sat
                _pose_cols(row, M, Terr)
                poses[k] = M
                k += 1
                if reason is not None:
                    break
                if progress is not None and k % 25 == 0:
                    progress(k, C)
                if closed:
                    reason = monitor.update(k - 1, C, v)
                    if reason is not None:
                        message = monitor.message
                        break
                elif k >= nmax:
                    reason = StopReason.ITERATION_LIMIT
                    message = f"iteration limit {nmax} reached during the open-loop start"
                    break
                if cfg.max_duration is not None and time.monotonic() - t_start > cfg.max_duration:
                    reason = StopReason.ITERATION_LIMIT
                    message = f"duration limit {cfg.max_duration:g} s reached (visual error {C:.3f})"
                    break
                frame = next_frame()
    except Exception as exc:
        from sonoservo.bridges.igtl import IGTLError
        from sonoservo.bridges.robots import RobotError

        stop_robot()
        if isinstance(exc, (RobotError, IGTLError, ConnectionError, FrameError)):
            return finish(StopReason.ERROR, f"{type(exc).__name__}: {exc}", n=k, t_loop=t_loop,
                          initial=initial, final=None if final is None else np.array(final),
                          err_src=err_src, extra={"missed_frames": n_missed}, **kw)
        raise
    return finish(reason, message, n=k, t_loop=t_loop, initial=initial,
                  final=None if final is None else np.array(final, np.float32), err_src=err_src,
                  extra={"missed_frames": n_missed}, **kw)


def _pose_cols(row, M, Terr):
    """Measured pose (mm, deg) into columns 21–26 and the true error into 27–32."""
    row[21:27] = se3.mm_deg_from_pose(M)
    row[27:33] = np.nan if Terr is None else se3.mm_deg_from_pose(Terr)
