"""Tracking task: keep the desired image while the volume (the patient) moves (docs/MODEL.md §7, §8).

World model
-----------
The volume moves rigidly: ``T_world_volume(t) = motion.pose(t)`` (a
:class:`~sonoservo.sim.motion.Motion`). The free-flying end effector has pose ``T_world_ee``;
the true image frame is ``T_world_ee · ΔT`` (ΔT the calibration error, identity when
there is none), so the image rendered at time t is taken at

    T_vol_image(t) = motion.pose(t)⁻¹ · T_world_ee · ΔT.

The probe starts where the image is the desired one, ``T_vol_image(0) = T_des``: the
initial image is the desired image s*. The control twist v (end-effector frame) is
integrated over each period: ``T_world_ee ← T_world_ee · exp(dt·v)`` while the volume
moves from ``motion.pose(t_k)`` to ``motion.pose(t_k+1)`` (sample and hold, no
computation delay). The target pose is ``T_world_target(t) = motion.pose(t) · T_des``
and the pose error reported is ``T_world_target⁻¹ · T_world_image = T_des⁻¹ ·
T_vol_image`` as (tx, ty, tz) mm and θu degrees.

Control law
-----------
``v = −λ L̂⁺ (s − s*) + v̂_target`` (the feed-forward only with the Kalman predictor), then
saturated (:func:`~sonoservo.servo.laws.saturate`). ``L̂`` is

- ``current``: recomputed each iteration from the sensor's gradient method (2-D probe:
  the on-line estimator by default, whose odometry is the measured *probe* motion —
  the robot does not see the tissue move, hypothesis H1 is violated, as in the paper;
  with the Kalman filter the default odometry is ``compensated``, the probe motion less
  the predicted target motion, which restores H1 to the accuracy of the prediction);
- ``desired``: ``L_s*`` computed once at the desired pose (2-D probe: 5 parallel
  images, the small back-and-forth motion of §IV-A1); the loop then renders only the
  ROI and computes no gradient;
- ``mean``: (L̂ + L_s*)/2.

On-line estimator initialisation (2-D probe, ``online`` gradient, matrix current or
mean): before the motion starts (t < 0, the volume held at ``motion.pose(0)``) the probe
makes ``n_init`` open-loop elevation steps out at ``init_speed`` and ``n_init`` back, so
it is back at the desired pose at t = 0 with a learnt gz. These rows are in the trace
with phase 0 and negative times; the statistics cover the tracking phase (t ≥ 0) only.

Kalman predictor (``kalman=True``; :mod:`sonoservo.servo.kalman`): each iteration measures the
target twist from the feature variation and the twist applied during the last period,
``v_meas = v_applied − (L̂ᵀL̂)⁻¹ L̂ᵀ (s_k − s_k−1) / dt``, filters it with a per-axis
constant-velocity model and feeds forward its prediction one period ahead.

Losing the target
-----------------
The run stops safely (zero twist, ``lost = True``) when

- ``ROI_OUT_OF_VOLUME``: more than ``max_outside`` of the rendered samples fall outside
  the volume (they read 0: no echo);
- ``TARGET_LOST``: the zero-mean normalised cross-correlation ρ between s and s* stays
  below ``loss_correlation`` for ``loss_patience`` consecutive tracking iterations (the probe
  holds meanwhile, ``loss_hold``). ρ is 1 at the target and ≈ 0 for an unrelated image of the
  same tissue, whatever the contrast or the pre-filter. 0 disables it;
- ``DIVERGED``: a non-finite visual error or twist; ``SINGULAR``: L̂ᵀL̂ singular.

A run that lasts its whole duration ends with ``ITERATION_LIMIT`` and ``lost = False`` only if it
tracked: its pose error stayed within ``lost_error`` (translation, rotation norms) and its last
ρ ≥ ``loss_correlation``; else the verdict is ``TARGET_LOST`` (the correlation test can recover, or
never fire, while the probe looks at other tissue). SIGINT / SIGTERM end the loop with
``INTERRUPTED``, an exception after the first iteration with ``ERROR``: the trace so far is kept.
With ``reacquire`` a ``TARGET_LOST`` of the correlation test starts a re-acquisition instead
(:mod:`sonoservo.tasks.reacquire`: the global stage, a fresh servo; ``lost_intervals``).

Speed: every per-iteration buffer is allocated before the loop; BLAS runs single-threaded.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, Sensor
from sonoservo.imaging.probes import geometry_mm
from sonoservo.servo.kalman import TargetVelocityKalman
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.servo import IntensityServo, ServoConfig
from sonoservo.servo.stops import StopConfig, StopReason
from sonoservo.sim.calibration import CalibrationError
from sonoservo.sim.carriers import make_probe_robot
from sonoservo.sim.contact import Contact, roi_shift
from sonoservo.tasks.positioning import SetupConfig, ended_by, pair_of
from sonoservo.tasks.reacquire import ReacquireConfig, Reacquirer, reacquire_tick, result_fields, verdict
from sonoservo.tasks.results import TRACKING_TRACE_COLUMNS as TRACE_COLUMNS
from sonoservo.tasks.results import TRACKING_TRACE_GROUPS as TRACE_GROUPS
from sonoservo.tasks.results import TrackingResult, _AX, _COL, _TW  # noqa: F401
from sonoservo.tasks.timed import make_predictor, timing_report, tracking_tick
from sonoservo.tasks.trace import Trace
from sonoservo.tasks.tracking_stats import proportional_lag, trace_statistics
from sonoservo.imaging.volume import Volume
from sonoservo.sim.motion import Motion, StaticMotion, twist_in_frame
from sonoservo.sim.motion_spec import check_motion, parse_motion
from sonoservo.sim.timing import PREDICT_MODES

__all__ = ["TrackingConfig", "TrackingResult", "run_tracking", "TRACE_COLUMNS", "FIG9_MOTION",
           "proportional_lag"]

#: the paper's Fig. 9 disturbance: 7 mm vertical (y) and 15 mm out-of-plane (z), period 5 s
FIG9_MOTION = "sin:ty=7mm,tz=15mm,period=5s"

@dataclass
class TrackingConfig(SetupConfig):
    """A tracking task (SI units: m, rad, s); the set-up fields (probe, robot, noises,
    calibration, force) are those of :class:`~sonoservo.tasks.positioning.SetupConfig`.

    features : its pre-filter is the finest σ of
        ``features.smoothing`` (the task starts at the desired image: no coarse-to-fine).
    motion : a :class:`~sonoservo.sim.motion.Motion` or a
        spec for :func:`~sonoservo.sim.motion_spec.parse_motion` (e.g. :data:`FIG9_MOTION`).
    duration : tracked time (s); iterations at t = 0, dt, …, ≤ duration.
    period : control period dt (s). desired_pose : (6,) (t m, θu rad) of the desired image
        in the volume frame (at t = 0).
    kalman : feed the Kalman prediction of the target twist forward.
    kalman_q : process-noise densities (translation (m/s³)²·s, rotation (rad/s³)²·s) of
        the white jerk (order 2) or acceleration (order 1); kalman_r : measurement
        variances ((m/s)², (rad/s)²); only q/r matters without noise (default 10⁴ s⁻³,
        chosen on the Fig. 9 motion); kalman_order : 1, 2 or 3 (§12); kalman_ahead : periods of
        prediction (1: the period the command acts over).
    odometry : what the on-line gz estimator is told about the motion since the last
        image: 'auto' (default: 'compensated' with the Kalman predictor, else 'probe'),
        'probe' (the robot's encoder odometry of the probe motion, blind to the
        tissue: the paper's set-up), 'pose' (differences of the noisy measured
        probe poses, ``pose_noise``), 'tissue' (the probe motion relative to the moving
        volume, what H1 assumes; a diagnostic, not measurable on a real set-up), 'compensated'
        (the probe odometry less the Kalman prediction of the target twist over the period,
        ``T_odo · exp(−dt·v̂_target)``: an estimate of the motion relative to the tissue that
        a real set-up can compute; needs ``kalman``).
    loss_correlation, loss_patience : the TARGET_LOST test (module docstring); loss_hold: the
        probe holds while ρ is low and not rising (StopConfig.loss_hold).
    lost_error : (translation m, rotation rad) the verdict of a run that lasts its duration: it
        tracked only if the norms of its translation and θu rotation errors stayed within these
        over the tracking phase (and its last ρ ≥ ``loss_correlation``), else TARGET_LOST
        (default 20 mm, 20°: the image then shows other tissue).
    max_outside : fraction of samples outside the volume that stops the run.
    settle_time : the ``steady_*`` statistics leave out t < settle_time (s): the start-up
        transient (a motion already at speed at t = 0 moves the target by v·dt before the
        first command acts, whatever the controller).
    gz_pixel : (row, col) of the ROI pixel whose gz is traced (matrix probe: (layer,
        row, col)); None picks the largest |gz*| in the central third of the ROI.
    force : with a set point (N), the skin
        is a plane attached to the moving volume (through the transducer face at the
        desired pose, pushed in by F*/k), y_p goes to the force law (eq. 34–35) and the ROI
        is shifted by the probe's depth change relative to the skin, measured by the force
        itself: Δy = (F − F*)/k̂ (the robot's own odometry does not see the tissue move).
        With ``kalman`` the predicted target twist is fed
        forward on y_p as well (a proportional force law alone lags a skin moving at v by
        F − F* = v·k/λ_f and leaves it when that exceeds F*: ``CONTACT_LOST``).
    reacquire : a :class:`~sonoservo.tasks.reacquire.ReacquireConfig` to re-acquire a lost target
        instead of stopping (2-D probe, free carrier, no force, the untimed loop), or None.
    """

    features: FeatureConfig = field(default_factory=FeatureConfig)
    control: ControlConfig = field(default_factory=lambda: ControlConfig(gain=1.5))
    motion: object = FIG9_MOTION
    duration: float = 12.0
    period: float = 0.04
    desired_pose: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    kalman: bool = False
    kalman_q: tuple = (1e-2, 1e-1)
    kalman_r: tuple = (1e-6, 1e-5)
    kalman_order: int = 2
    kalman_ahead: float = 1.0
    odometry: str = "auto"
    loss_correlation: float = 0.5
    loss_patience: int = 10
    loss_hold: bool = True
    lost_error: tuple = (0.02, float(np.deg2rad(20.0)))
    max_outside: float = 0.25
    settle_time: float = 1.0
    rcond: float = 1e-12
    gz_pixel: tuple | None = None
    reacquire: ReacquireConfig | None = None

    _PREDICT = PREDICT_MODES

    def __post_init__(self):
        super().__post_init__()
        if self.kalman and self.predict == "smith":   # smith with the filter is 'kalman' (§12)
            self.predict = "kalman"
        self.kalman = self.kalman or self.predict == "kalman"
        if isinstance(self.motion, str):
            self.motion = parse_motion(self.motion)
        elif self.motion is None:
            self.motion = StaticMotion()
        if not isinstance(self.motion, Motion):
            raise ValueError(f"motion must be a Motion or a motion spec string, got {type(self.motion).__name__}")
        if not (np.isfinite(self.duration) and self.duration >= 0):
            raise ValueError(f"duration must be ≥ 0 s, got {self.duration}")
        if not (np.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be > 0 s, got {self.period}")
        if self.duration / self.period >= 1e9:   # the servo's own bound (stop_config's max_iter)
            raise ValueError(f"duration {self.duration:g} s at period {self.period:g} s needs 1e9 iterations or more")
        # a motion faster than half the control rate, or outside the tracked time, is not seen
        check_motion(self.motion, self.period, self.duration, "motion")
        dp = np.asarray(self.desired_pose, dtype=float)
        if dp.shape != (6,) or not np.all(np.isfinite(dp)):
            raise ValueError(f"desired_pose must be 6 finite numbers (t m, θu rad), got {self.desired_pose}")
        self.kalman_q = pair_of(self.kalman_q, "kalman_q")
        self.kalman_r = pair_of(self.kalman_r, "kalman_r")
        if min(self.kalman_r) <= 0:
            raise ValueError(f"kalman_r: measurement variances must be > 0, got {self.kalman_r}")
        if self.kalman_order not in (1, 2, 3):
            raise ValueError(f"kalman_order must be 1, 2 or 3, got {self.kalman_order}")
        if not (np.isfinite(self.kalman_ahead) and self.kalman_ahead >= 0):
            raise ValueError(f"kalman_ahead must be ≥ 0 periods, got {self.kalman_ahead}")
        if self.odometry == "auto":
            self.odometry = "compensated" if self.kalman else "encoders"
        self.odometry = {"probe": "encoders"}.get(self.odometry, self.odometry)   # the older name
        if self.odometry not in ("encoders", "pose", "tissue", "compensated"):
            raise ValueError(f"odometry must be 'encoders', 'pose', 'tissue' or 'compensated' (the --odometry "
                             f"names), got {self.odometry!r}")
        if self.odometry == "compensated" and not self.kalman:
            raise ValueError("odometry 'compensated' subtracts the Kalman estimate of the target twist: "
                             "it needs kalman=True")
        self.loss_patience = self.stop_config().loss_patience   # the stop tests' own checks
        self.lost_error = pair_of(self.lost_error, "lost_error")
        if min(self.lost_error) <= 0:
            raise ValueError(f"lost_error: (translation m, rotation rad) limits must be > 0, got {self.lost_error}")
        if not (np.isfinite(self.settle_time) and self.settle_time >= 0):
            raise ValueError(f"settle_time must be ≥ 0 s, got {self.settle_time}")
        if self.reacquire is not None and (not isinstance(self.reacquire, ReacquireConfig) or self.probe != "2d"
                                           or self.robot != "free" or self.force > 0 or self.timed
                                           or self.loss_correlation <= 0):
            raise ValueError(f"reacquire needs a ReacquireConfig, the 2d probe, the free carrier, no force, the untimed "
                             f"loop and loss_correlation > 0; got {type(self.reacquire).__name__}, probe "
                             f"{self.probe!r}, robot {self.robot!r}, force {self.force:g} N, timed {bool(self.timed)}, "
                             f"loss_correlation {self.loss_correlation:g}")

    def stop_config(self) -> StopConfig:
        """The servo's stop tests for this task: ROI out, singular, non-finite, target lost."""
        return StopConfig(max_iter=10**9, max_outside=self.max_outside, rcond=self.rcond,
                          loss_correlation=self.loss_correlation, loss_patience=self.loss_patience,
                          loss_hold=self.loss_hold)

    @property
    def n_iterations(self) -> int:
        """Tracking iterations (t = 0 … duration)."""
        return int(math.floor(self.duration / self.period + 1e-9)) + 1


def _pick_pixel(gz: np.ndarray, shape: tuple) -> tuple:
    """Largest |gz| in the central third of the feature grid (index tuple in ``shape``)."""
    g = np.abs(np.asarray(gz).reshape(shape))
    sl = tuple(slice(n // 3, max(n // 3 + 1, 2 * n // 3)) for n in shape)
    sub = g[sl]
    idx = np.unravel_index(int(np.argmax(sub)), sub.shape)
    return tuple(int(i + s.start) for i, s in zip(idx, sl, strict=True))


@dataclass
class _Run:
    """The state of one tracking run (set-up, then the loop's bookkeeping)."""

    cfg: TrackingConfig
    sensor: Sensor
    servo: IntensityServo
    motion: Motion
    calib: CalibrationError
    T_des: np.ndarray
    carrier: object
    contact: object
    kf: object
    pose_noise: object
    n_pre: int
    pix: tuple
    pflat: int
    gz_ref: float
    gzs_norm2: float
    roi0: tuple = (0, 0)
    geometry: dict | None = None
    n_free: int = 0       # consecutive iterations with the force below 10 % of its set point
    t_loop: float = 0.0
    n_loop: int = 0
    n_sat: int = 0
    rows: int = 0         # trace rows recorded so far
    driver: object = None  # the delayed loop's TimedDriver (docs/MODEL.md §12)
    reacq: object = None   # the Reacquirer (tasks/reacquire.py), with cfg.reacquire
    v_prev: np.ndarray = field(default_factory=lambda: np.zeros(6))   # the twist applied last period
    M_prev: object = None  # the last measured pose (odometry); f_prev: the last contact force (N)
    f_prev: float = 0.0


def _setup(volume, cfg: TrackingConfig, sensor) -> _Run:
    """Sensor, noise, servo (with the Kalman predictor), desired image, carrier and contact."""
    fc = cfg.features
    if len(fc.smoothing) > 1:  # the task starts at the goal: the finest σ of a schedule
        fc = dataclasses.replace(fc, smoothing=(fc.smoothing[-1],))
    if sensor is None:
        sensor = cfg.make_sensor(volume, fc)
    elif sensor.kind != cfg.probe:
        raise ValueError(f"sensor: a {sensor.kind} probe sensor was given for a {cfg.probe} task")
    rng = np.random.default_rng(cfg.seed)
    pose_noise = cfg.noise_models(sensor, rng)
    dt = cfg.period
    kf = (TargetVelocityKalman(dt, q=np.repeat(cfg.kalman_q, 3), r=np.repeat(cfg.kalman_r, 3),
                               predict_ahead=cfg.kalman_ahead, order=min(cfg.kalman_order, 2),
                               jerk=cfg.kalman_order == 3)
          if cfg.kalman else None)
    calib = CalibrationError(tuple(cfg.calibration_error))        # true image = ee · ΔT
    T_des = se3.pose_from_vector(np.asarray(cfg.desired_pose, float))    # desired image in F_v
    servo = IntensityServo(sensor, ServoConfig(control=cfg.control, period=dt, task="tracking",
                                               stop=cfg.stop_config(), robust=cfg.robust_config()),
                           predictor=make_predictor(cfg.predict, kf, dt) if cfg.timed else kf)
    f_des = cfg.desired_force if cfg.desired_force is not None else (cfg.force if cfg.force > 0 else None)
    sensor.set_acquisition(0.0, f_des, 0.0 if f_des is not None else None)
    servo.set_desired(T_des)
    n_pre = servo.n_open
    gstar = servo.desired_gradient
    shape = servo.desired_image.shape
    fshape = shape if sensor.kind != "matrix" else (sensor.n_features // int(np.prod(shape)),) + shape
    if cfg.gz_pixel is None:
        pix = _pick_pixel(gstar[2], fshape)
    else:
        pix = tuple(int(i) for i in cfg.gz_pixel)
        if len(pix) != len(fshape) or any(not (0 <= i < m) for i, m in zip(pix, fshape, strict=True)):
            raise ValueError(f"gz_pixel {cfg.gz_pixel} is outside the feature grid {fshape}")
    pflat = int(np.ravel_multi_index(pix, fshape))
    T_ee = cfg.motion.pose(0.0) @ calib.ee_pose(T_des)     # the image is the desired one at t = 0
    contact = None
    if cfg.force > 0:   # the skin moves with the volume: the contact is evaluated in the volume frame
        contact = Contact(sensor.probe, calib.ee_pose(T_des), cfg.force, cfg.contact_stiffness,
                          cfg.force_noise, cfg.force_gain, seed=int(rng.integers(2**31)))
    reacq = Reacquirer.of_task(cfg, volume, sensor.probe, T_des, T_ee)
    return _Run(cfg=cfg, sensor=sensor, servo=servo, motion=cfg.motion, calib=calib, T_des=T_des,
                carrier=make_probe_robot(cfg.robot, T_ee), contact=contact, kf=kf, pose_noise=pose_noise,
                n_pre=n_pre, pix=pix, pflat=pflat, gz_ref=float(gstar[2][pflat]) * 1e-3,
                gzs_norm2=float(np.dot(gstar[2], gstar[2])) + 1e-30, reacq=reacq, f_prev=cfg.force,
                roi0=tuple(int(x) for x in sensor.probe.roi_offset), geometry=geometry_mm(sensor.probe))


def _force_step(run: _Run, cmd, Hc):
    """Eq. 34–35 on y_p (with the feed-forward of the target's y twist), the contact-lost test
    and the ROI shift that follows the anatomy. Returns (twist, reason or None, message)."""
    cfg, contact, sensor = run.cfg, run.contact, run.sensor
    v = contact.law(Hc, cmd.twist)
    if run.kf is not None:  # the predicted target twist is fed forward on y_p too
        v[1] += cmd.feedforward[1]
    run.n_free = run.n_free + 1 if contact.last_force < 0.1 * cfg.force else 0
    reason = message = None
    if run.n_free >= cfg.loss_patience:
        reason = StopReason.CONTACT_LOST
        message = (f"contact lost: the measured force stayed below "
                   f"{0.1 * cfg.force:.2g} N (10 % of the {cfg.force:g} N set point) for "
                   f"{cfg.loss_patience} iterations; the proportional force law needs "
                   f"F − F* = v·k/λ_f to follow a skin moving at v: raise --force-gain or "
                   f"feed the target velocity forward (--kalman)")   # the loop adds the time
        v = np.zeros(6)
    # the anatomy stays in the ROI: follow the depth change relative to the skin
    sensor.set_roi_offset(run.roi0[0], run.roi0[1] + roi_shift(contact.depth_change(), sensor.probe))
    return v, reason, message


def _record(run: _Run, trace: Trace, k, t, phase, Mt, T_vol_ee, T_img, cmd, v, dt_it) -> None:
    """One trace row: the target, the pose error, the twists, gz at the monitored pixel."""
    ob = run.servo.observation
    trace[k, "iteration"] = k
    trace[k, "time_s"] = t
    trace[k, "phase"] = phase
    trace[k, "visual_error"] = cmd.visual_error
    trace[k, "correlation"] = cmd.correlation
    trace[k, "target"] = se3.mm_deg_from_pose(Mt)
    trace[k, "pose_error"] = se3.mm_deg_from_pose(se3.inv(run.T_des) @ T_img)
    trace[k, "twist"] = se3.mm_deg_from_vector(v)
    trace[k, "vhat"] = se3.mm_deg_from_vector(cmd.feedforward)
    xi = run.motion.twist(t) if phase else np.zeros(6)
    trace[k, "vtrue"] = se3.mm_deg_from_vector(twist_in_frame(xi, T_vol_ee))
    if ob is not None and ob.gz is not None:   # (None: the delayed loop before its first frame)
        trace[k, "gz_pixel"] = float(ob.gz[run.pflat]) * 1e-3
        trace[k, "gz_ratio"] = float(np.dot(ob.gz, run.servo.desired_gradient[2])) / run.gzs_norm2
        if run.servo.online:
            trace[k, "gz_updated"] = float(run.sensor.estimator.updated.reshape(-1)[run.pflat])
    else:
        trace[k, "gz_pixel"] = run.gz_ref
        trace[k, "gz_ratio"] = 1.0
    trace[k, "saturated"] = float(cmd.saturated)
    trace[k, "outside"] = cmd.outside
    trace[k, "compensated_error"] = cmd.compensated_error
    trace[k, "usable"] = cmd.usable
    trace[k, "iteration_ms"] = dt_it * 1e3
    if run.contact is not None:
        trace[k, "force_n"] = run.contact.last_force
        trace[k, "roi_shift_px"] = run.sensor.probe.roi_offset[1] - run.roi0[1]


def _servo_tick(run: _Run, t, phase, T_ee, T_vol_ee, T_img):
    """One intensity-servo period (untimed): (command, twist, reason, message, new T_ee, seconds)."""
    cfg, servo, motion, dt = run.cfg, run.servo, run.motion, run.cfg.period
    t0 = time.perf_counter()
    # odometry: measured probe motion (robot side) or relative to the tissue
    P = T_vol_ee if cfg.odometry == "tissue" else T_ee
    Mm = run.pose_noise.perturb(P) if (run.pose_noise is not None and cfg.odometry == "pose") else P
    odo = se3.inv(run.M_prev) @ Mm if run.M_prev is not None else None
    if odo is not None and cfg.odometry == "compensated" and phase:
        # the motion relative to the tissue: the probe's, less the predicted target twist
        odo = odo @ se3.exp_twist(-dt * servo.feedforward)
    run.M_prev = Mm
    tt = Hc = None
    if run.contact is not None and phase:   # the F/T reading of this image's pose
        v_rel = run.v_prev - twist_in_frame(motion.twist(t), T_vol_ee)  # relative to the skin
        Hc = run.contact.measure(T_vol_ee, T_world=T_ee, v_rel=v_rel)
        if run.kf is not None:
            # y_p is under force control and the ROI follows the depth: the image no longer
            # sees the target's y motion, the force does: skin velocity = probe velocity −
            # d(penetration)/dt
            tt = np.full(6, np.nan)
            tt[1] = run.v_prev[1] - (run.contact.last_force - run.f_prev) / (run.contact.k_hat * dt)
    run.sensor.set_acquisition(max(t, 0.0), *(run.contact.acquisition_state(T_vol_ee)
                                              if run.contact is not None else (None, None)))
    cmd = servo.step(T_img, odometry=odo, applied_twist=run.v_prev, target_twist=tt)
    v, reason, message = cmd.twist, cmd.reason, cmd.message
    if reason is None and run.contact is not None and phase:
        v, reason, message = _force_step(run, cmd, Hc)
        run.f_prev = run.contact.last_force
    if reason == StopReason.TARGET_LOST and run.reacq is not None:   # re-acquire instead of stopping
        reason, more = run.reacq.begin(t, T_ee, T_img)
        message, v = (f"{message}; {more}" if reason is not None else ""), np.zeros(6)
    T_ee = run.carrier.step(v, dt)
    run.v_prev = v
    if run.reacq is not None:   # the twists applied before a loss predict the tissue's motion after
        run.reacq.note(t, v)
    return cmd, v, reason, message, T_ee, time.perf_counter() - t0


def _loop(run: _Run, progress):
    """The tracking loop; returns (trace, rows, reason, message, t_lost, last image pose)."""
    cfg, motion, calib = run.cfg, run.motion, run.calib
    dt = cfg.period
    nmax = run.n_pre + cfg.n_iterations
    trace = Trace(TRACE_COLUMNS, nmax, groups=TRACE_GROUPS)
    M0 = motion.pose(0.0)
    T_ee = run.carrier.pose()
    reason = message = t_lost = T_img = None
    try:
        for k in range(nmax):
            phase = 0 if k < run.n_pre else 1
            t = (k - run.n_pre) * dt
            Mt = motion.pose(t) if phase else M0
            T_vol_ee = se3.inv(Mt) @ T_ee
            T_img = calib.true_image_pose(T_vol_ee)
            if phase and cfg.timed:   # the delayed loop (docs/MODEL.md §12)
                cmd, v, T_ee, dt_it = tracking_tick(run, t, T_ee, run.M_prev, run.v_prev)
                reason, message = cmd.reason, cmd.message
            elif run.reacq is not None and run.reacq.active:
                cmd, v, reason, message, T_ee, dt_it = reacquire_tick(run, t, T_ee, T_img)
            else:
                cmd, v, reason, message, T_ee, dt_it = _servo_tick(run, t, phase, T_ee, T_vol_ee, T_img)
            if phase:
                run.t_loop += dt_it
                run.n_loop += 1
                run.n_sat += int(cmd.saturated)
            _record(run, trace, k, t, phase, Mt, T_vol_ee, T_img, cmd, v, dt_it)
            run.rows = k + 1
            if reason is not None:
                if reason in (StopReason.TARGET_LOST, StopReason.ROI_OUT_OF_VOLUME, StopReason.CONTACT_LOST,
                              StopReason.WORKSPACE):
                    t_lost = t
                if reason != StopReason.ITERATION_LIMIT:
                    message = f"{message} (t = {t:.2f} s)"
                break
            if progress is not None and k % 25 == 0:
                progress(k, cmd.visual_error)
    except Exception as exc:          # a crash keeps what was measured (reason ERROR)
        if run.rows == 0:
            raise                     # nothing measured: the error itself
        reason, message = ended_by(exc, run.rows)
    except KeyboardInterrupt as exc:  # SIGINT / SIGTERM: the run ends into a result
        reason, message = ended_by(exc, run.rows)
    if reason in (None, StopReason.ITERATION_LIMIT) and run.reacq is not None and run.reacq.active:
        reason, message, t_lost = StopReason.TARGET_LOST, run.reacq.unfinished(), t
    if reason in (None, StopReason.ITERATION_LIMIT):
        reason = StopReason.ITERATION_LIMIT
        message = f"tracked the whole duration ({cfg.duration:g} s, {cfg.n_iterations} iterations)"
    return trace, run.rows, reason, message, t_lost, T_img


def run_tracking(volume: Volume, config: TrackingConfig, sensor: Sensor | None = None,
                 progress=None) -> TrackingResult:
    """Run a tracking task (module docstring); returns a :class:`TrackingResult`.

    ``sensor`` may be given to reuse the prefiltered volumes and buffers across runs (it
    must match ``config``; its noise is replaced). ``progress(k, C)`` is called every 25
    iterations if given.

    >>> from sonoservo.imaging.phantom import default_phantom
    >>> from sonoservo.imaging.probes import Probe2D
    >>> from sonoservo.features.sensor import FeatureConfig
    >>> cfg = TrackingConfig(motion="sin:ty=1mm,period=4s", duration=2.0, kalman=True,
    ...     control=ControlConfig(gain=10.0, matrix="desired"),
    ...     features=FeatureConfig(gradient="filters", smoothing=(2e-3,)),
    ...     probe_model=Probe2D(width=90, height=90, roi_size=(60, 80)))
    >>> r = run_tracking(default_phantom("small"), cfg)
    >>> r.lost, bool(r.extra["steady_max_translation_error_mm"] < 0.1)
    (False, True)
    """
    run = _setup(volume, config, sensor)
    with threadpool_limits(1):
        trace, nrows, reason, message, t_lost, T_img = _loop(run, progress)
    rows = trace.rows(nrows)
    if reason is StopReason.ITERATION_LIMIT:
        reason, message, t_lost = verdict(run.cfg, rows, reason, message, t_lost,
                                          run.reacq.excluded if run.reacq is not None else ())
    return _result(run, rows, nrows, reason, message, t_lost, T_img)


def _result(run: _Run, trace, nrows, reason, message, t_lost, T_img) -> TrackingResult:
    """Statistics of the tracking phase, result.json's extra fields."""
    cfg, sensor, contact, motion = run.cfg, run.sensor, run.contact, run.motion
    cc, fc, dt, n_pre = cfg.control, sensor.cfg, cfg.period, run.n_pre
    col = _COL
    c_err, c_vt = col["tx_mm"], col["vtrue_vx_mm_s"]
    geometry = run.geometry
    noise_floor = run.servo.floors[0]
    n_sat, n_loop, t_loop = run.n_sat, run.n_loop, run.t_loop
    pix, gz_ref, desired_img = run.pix, run.gz_ref, run.servo.desired_image
    tr = trace[trace[:, col["phase"]] == 1]
    if len(tr):
        err = tr[:, c_err:c_err + 6]
        max_err = np.abs(err).max(axis=0)
        rms_err = np.sqrt(np.mean(err * err, axis=0))
        Cs = tr[:, col["visual_error"]]
        max_C, rms_C = float(np.nanmax(Cs)), float(np.sqrt(np.nanmean(Cs * Cs)))   # (NaN: no frame yet, §12)
        tracked = float(tr[-1, col["time_s"]])
    else:
        max_err = rms_err = np.zeros(6)
        max_C = rms_C = 0.0
        tracked = 0.0
    final_img = (sensor.observe(T_img, gradient=False).image.copy() if T_img is not None   # the last image seen
                 else desired_img.copy())
    sensor.reset()
    lost = reason in (StopReason.TARGET_LOST, StopReason.ROI_OUT_OF_VOLUME, StopReason.DIVERGED,
                      StopReason.SINGULAR, StopReason.CONTACT_LOST, StopReason.UNUSABLE_IMAGE, StopReason.WORKSPACE)
    vt = tr[:, c_vt:c_vt + 6] if len(tr) else np.zeros((1, 6))
    extra = {
        "probe": cfg.probe, "probe_geometry": geometry, "gradient": fc.gradient, "matrix": cc.matrix,
        "law": cc.law,
        "gain": cc.gain, "period_s": dt, "duration_s": cfg.duration, "motion": repr(motion),
        "kalman": bool(cfg.kalman), "odometry": cfg.odometry, "robot": cfg.robot,
        "smoothing_mm": fc.smoothing[-1] * 1e3, "prefilter": fc.prefilter,
        "init_iterations": n_pre, "lost_time_s": t_lost,
        "min_correlation": float(np.nanmin(tr[:, col["correlation"]])) if len(tr) else None,
        "loss_correlation": cfg.loss_correlation, "loss_patience": cfg.loss_patience, "loss_hold": cfg.loss_hold,
        "lost_error": [cfg.lost_error[0] * 1e3, float(np.rad2deg(cfg.lost_error[1]))],
        "noise_floor": noise_floor, "intensity_noise_variance": cfg.intensity_noise,
        "pose_noise": [cfg.pose_noise[0] * 1e3, float(np.rad2deg(cfg.pose_noise[1]))],
        "calibration_error": [float(x) for x in se3.mm_deg_from_vector(cfg.calibration_error)],
        "saturated_fraction": n_sat / max(n_loop, 1), **cfg.imaging_fields(),
        "force_n": cfg.force,
        "median_iteration_ms": float(np.median(tr[:, col["iteration_ms"]])) if len(tr) else None,
        "max_target_speed_mm_s": float(np.linalg.norm(vt[:, :3], axis=1).max()),
        **({} if not (cfg.timed or cfg.predict != "none") else timing_report(run.driver, cfg.timing, cfg.predict)),
    }
    extra.update(trace_statistics(tr, cfg, col, contact is not None))   # steady_*, force, Kalman, lag
    extra.update(result_fields(run.reacq, trace, cfg.settle_time))   # lost_intervals, the re-acquisitions
    return TrackingResult(
        lost=lost, reason=reason, message=message, iterations=nrows, tracked_time=tracked,
        max_pose_error=max_err, rms_pose_error=rms_err, max_visual_error=max_C, rms_visual_error=rms_C,
        mean_iteration_ms=t_loop / max(n_loop, 1) * 1e3, trace=trace, desired_roi=desired_img,
        final_roi=final_img, gz_pixel=pix, gz_reference=gz_ref, extra=extra)
