"""Servo tasks with a free-flying probe (docs/MODEL.md §7): positioning.

Positioning: the desired image s* is recorded at the desired pose; the probe starts at
``T_des · exp(initial error)`` (the error expressed in the desired probe frame) and is
servoed back by the control law, its twist integrated over the control period:
``T ← T · exp(dt · v)``. The pose error reported is ``T_des⁻¹ · T`` as
(tx, ty, tz) mm and θu degrees.

Every run ends with a :class:`~sonoservo.servo.stops.StopReason`; the per-iteration trace
(time, visual error C, pose error, twist, fraction outside) is preallocated once.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, Sensor, make_sensor
from sonoservo.imaging.probes import geometry_mm
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig, check_coarse_law, visual_error
from sonoservo.servo.servo import IntensityServo, ServoConfig
from sonoservo.servo.stops import StopConfig, StopReason
from sonoservo.sim.calibration import CalibrationError
from sonoservo.sim.carriers import CARRIERS, make_probe_robot
from sonoservo.sim.contact import Contact, roi_shift
from sonoservo.tasks.results import TRACE_COLUMNS, TRACE_GROUPS, TaskResult
from sonoservo.tasks.trace import Trace

__all__ = ["SetupConfig", "PositioningConfig", "TaskResult", "run_positioning", "start_image_pose", "TRACE_COLUMNS", "FIG6_START",
           "FIG8_START"]

#: the paper's Fig. 6 initial error (mm, deg)
FIG6_START = (10.0, -8.0, 10.0, -10.0, -10.0, 6.0)
#: the paper's Fig. 8 initial error (mm, deg)
FIG8_START = (-10.0, 12.0, -14.0, 10.0, 20.0, -14.0)

def pair_of(value, name: str) -> tuple[float, float]:
    """(translation, rotation) from one number (both) or two, each finite and ≥ 0."""
    a = np.atleast_1d(np.asarray(value, dtype=float))
    if a.size == 1:
        a = np.repeat(a, 2)
    if a.shape != (2,) or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"{name}: expected (translation, rotation) ≥ 0, got {value!r}")
    return float(a[0]), float(a[1])


@dataclass
class SetupConfig:
    """The simulated set-up of a task (SI units), shared by positioning and tracking.

    probe : '2d', 'motorized' or 'matrix'; n_frames : 3 or 5 tilted frames of the motorized
        probe; seed : of every noise.
    robot : ``"free"`` (a free-flying probe) or ``"viper"`` (the simulated Viper s850).
    intensity_noise : pixel noise variance (grey²); pose_noise : (σ_t m, σ_r rad) of the
        Gaussian noise on the measured probe poses (one number: both); calibration_error :
        (6,) ΔT (t m, θu rad), true image frame = end effector · ΔT, the controller assuming
        ΔT = I.
    force : contact force set point along y_p (N), 0 = vision on all 6 dof; force_gain :
        λ_f (1/s); contact_stiffness : k = k̂ of the simulated tissue (N/m); force_noise : σ
        of the F/T sensor's force noise (N).
    probe_model : the probe's geometry (a :class:`~sonoservo.imaging.probes.Probe2D`,
        :class:`~sonoservo.imaging.probes.MotorizedProbe` or :class:`~sonoservo.imaging.probes.MatrixProbe`
        of kind ``probe``); None → the paper's probe of that kind (:meth:`make_probe`).
    imaging : acquisition effects of the simulated scanner, an ``--imaging`` spec
        (docs/MODEL.md §10, e.g. ``"gain:drift=6dB,period=10s+shadow:rib"``; ``"none"``);
        imaging_dynamic_range_db : the log compression's dynamic range the gains act on (dB);
        desired_force : the contact force (N) under which the desired image was acquired, for
        the effects that depend on it (compression); None: the set point ``force``.
    weights, intensity_model : the robust law (docs/MODEL.md §11): ``"none"``, ``"huber"``,
        ``"tukey"``, ``"confidence"`` or ``"tukey+confidence"``…; ``"constant"``, ``"gain"``,
        ``"affine"`` or ``"affine+depth"``.
    timing : a :class:`~sonoservo.sim.timing.TimingConfig` (image latency and jitter, image
        rate, dropped frames, command latency; docs/MODEL.md §12) or None: the ideal loop (an
        immediate image every period, the results of the untimed loop bit for bit);
        predict : the delayed loop's prediction, ``"none"``, ``"smith"`` (the probe's own
        motion since the image) or, tracking only, ``"kalman"`` (smith + the Kalman prediction
        of the target twist to the time the command acts).
    """

    probe: str = "2d"
    n_frames: int = 5
    seed: int = 0
    robot: str = "free"
    intensity_noise: float = 0.0
    pose_noise: tuple = (0.0, 0.0)
    calibration_error: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    force: float = 0.0
    force_gain: float = 3.0
    contact_stiffness: float = 1000.0
    force_noise: float = 0.03
    probe_model: object = None
    imaging: str = "none"
    imaging_dynamic_range_db: float = 60.0
    desired_force: float | None = None
    weights: str = "none"
    intensity_model: str = "constant"
    timing: object = None
    predict: str = "none"

    #: the prediction modes the task accepts
    _PREDICT = ("none", "smith")

    def __post_init__(self):
        if self.probe not in ("2d", "motorized", "matrix"):
            raise ValueError(f"probe must be '2d', 'motorized' or 'matrix', got {self.probe!r}")
        if self.probe_model is not None:
            kind = getattr(self.probe_model, "kind", None)
            if kind != self.probe:
                raise ValueError(f"probe_model is a {kind!r} probe, the task's probe is {self.probe!r}")
            if kind == "motorized":
                self.n_frames = int(self.probe_model.n_frames)
        if self.n_frames not in (3, 5):
            raise ValueError(f"n_frames must be 3 or 5, got {self.n_frames}")
        if self.robot not in CARRIERS:
            raise ValueError(f"robot must be 'free' or 'viper', got {self.robot!r}")
        if not self.intensity_noise >= 0:
            raise ValueError(f"intensity_noise is a variance in grey², must be ≥ 0, got {self.intensity_noise}")
        self.pose_noise = pair_of(self.pose_noise, "pose_noise")   # (σ_t m, σ_r rad)
        ce = np.asarray(self.calibration_error, float)
        if ce.shape != (6,) or not np.all(np.isfinite(ce)):
            raise ValueError(f"calibration_error must be 6 finite numbers (t m, θu rad), got {self.calibration_error}")
        if not (np.isfinite(self.force) and self.force >= 0):
            raise ValueError(f"force is the desired contact force in N, ≥ 0 (0 = no force control), got {self.force}")
        if self.force > 0 and self.probe == "matrix":
            raise ValueError("force control shifts the ROI inside the image: use the 2d or motorized probe")
        if not (self.contact_stiffness > 0 and self.force_gain > 0 and self.force_noise >= 0):
            raise ValueError("contact_stiffness (N/m) and force_gain (1/s) must be > 0, force_noise (N) ≥ 0")
        if self.desired_force is not None and not (math.isfinite(self.desired_force) and self.desired_force >= 0):
            raise ValueError(f"desired_force is the contact force of the desired image in N, ≥ 0, got {self.desired_force}")
        self.make_effects()    # the spec is read (and refused) now, not in the loop
        self.robust_config()
        from sonoservo.tasks.timed import check_timing

        self.timing, self.predict = check_timing(self.timing, self.predict, self.force, self._PREDICT)

    @property
    def timed(self) -> bool:
        """Whether the task runs the delayed loop (timing options given)."""
        return self.timing is not None and self.timing.active

    def make_sensor(self, volume, features=None):
        """The task's :class:`~sonoservo.features.sensor.Sensor` of ``volume``: its probe, the
        feature settings (``features``, default the config's) and the acquisition effects."""
        return make_sensor(volume, self.probe, self.features if features is None else features,
                           probe=self.make_probe(), effects=self.make_effects())

    def make_effects(self):
        """The :class:`~sonoservo.imaging.effects.ImagingEffects` of ``imaging`` (None without)."""
        from sonoservo.imaging.effects_spec import parse_imaging

        fx = parse_imaging(self.imaging, self.imaging_dynamic_range_db, seed=self.seed)
        return fx if fx else None

    def imaging_fields(self) -> dict:
        """result.json's record of the imaging effects and the robust law of the run."""
        fx = self.make_effects()
        return {"imaging": fx.spec() if fx is not None else "none", "weights": self.weights,
                "intensity_model": self.intensity_model, "desired_force_n": self.desired_force}

    def robust_config(self):
        """The law's :class:`~sonoservo.servo.robust.RobustConfig` (weights, intensity model)."""
        from sonoservo.servo.robust import RobustConfig

        return RobustConfig(weights=self.weights, intensity=self.intensity_model)


    def noise_models(self, sensor, rng):
        """Set the pixel noise on ``sensor`` (None without) and return the pose-measurement
        noise (None without), each seeded from ``rng`` in that order."""
        from sonoservo.sim.noise import IntensityNoise, PoseNoise

        sensor.noise = (functools.partial(IntensityNoise(self.intensity_noise, seed=rng.integers(2**63)).apply,
                                          inplace=True)
                        if self.intensity_noise > 0 else None)
        return PoseNoise(*self.pose_noise, seed=rng.integers(2**63)) if max(self.pose_noise) > 0 else None

    def make_probe(self):
        """The probe model: ``probe_model``, or the paper's probe of kind ``probe``."""
        if self.probe_model is not None:
            return self.probe_model
        from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D

        if self.probe == "motorized":
            return MotorizedProbe(n_frames=self.n_frames)
        return Probe2D() if self.probe == "2d" else MatrixProbe()


@dataclass
class PositioningConfig(SetupConfig):
    """A positioning task (SI units; ``initial_error`` as (t m, θu rad) in the desired frame);
    the set-up fields (probe, robot, noises, calibration, force) are those of :class:`SetupConfig`.

    period : control period dt (s).
    desired_pose : (6,) (t m, θu rad) of the desired probe pose in the volume frame.
    odometry : the probe motion fed to the on-line gz estimator: ``"encoders"`` (default) the
        robot's relative motion between two images (joint encoders: precise, unaffected by
        the absolute pose noise) or ``"pose"`` the difference of two noisy measured poses
        (with 3 mm / 1° noise this swamps the 0.01–0.4 mm motion per period).
    """

    features: FeatureConfig = field(default_factory=FeatureConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    stop: StopConfig = field(default_factory=StopConfig)
    period: float = 0.04
    initial_error: tuple = tuple(se3.vector_from_mm_deg(FIG6_START))
    desired_pose: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    odometry: str = "encoders"

    def __post_init__(self):
        super().__post_init__()
        if not (np.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be > 0 s, got {self.period}")
        for name in ("initial_error", "desired_pose"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (6,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 6 finite numbers (t m, θu rad), got {getattr(self, name)}")
        if self.odometry not in ("encoders", "pose"):
            raise ValueError(f"odometry must be 'encoders' or 'pose', got {self.odometry!r}")
        from sonoservo.features.moments import check_moments_law

        check_moments_law(self.features.coarse_moments, self.control.trust, self.robust_config().active)
        from sonoservo.servo.schedule import escalate_sigma

        fs = self.features
        check_coarse_law(self.control, fs.smoothing, escalate_sigma(fs.c2f_escalate, fs.smoothing),
                         self.robust_config().active)

    @staticmethod
    def from_mm_deg(initial_error=FIG6_START, desired_pose=(0, 0, 0, 0, 0, 0), **kw) -> "PositioningConfig":
        """Build with the initial error and desired pose in mm and degrees."""
        return PositioningConfig(initial_error=tuple(se3.vector_from_mm_deg(initial_error)),
                                 desired_pose=tuple(se3.vector_from_mm_deg(desired_pose)), **kw)


def _record(trace, k, cmd, err, dt, dt_it):
    trace[k, "iteration"] = k
    trace[k, "time_s"] = k * dt
    trace[k, "visual_error"] = cmd.visual_error
    trace[k, "sigma_mm"] = cmd.sigma * 1e3
    trace[k, "pose_error"] = err
    trace[k, "twist"] = se3.mm_deg_from_vector(cmd.twist)
    trace[k, "outside"] = cmd.outside
    trace[k, "iteration_ms"] = dt_it * 1e3
    trace[k, "compensated_error"] = cmd.compensated_error
    trace[k, "usable"] = cmd.usable


def start_image_pose(config: PositioningConfig) -> np.ndarray:
    """(4, 4) the true image pose at the start of ``config``'s run (F_v, m): the end effector at
    ``T_ee_des · exp(initial_error)`` seen through the calibration error, as
    :func:`run_positioning` starts it.

    >>> cfg = PositioningConfig.from_mm_deg(initial_error=(5, 0, 0, 0, 0, 0))
    >>> np.round(start_image_pose(cfg)[:3, 3] * 1e3, 6).tolist()
    [5.0, 0.0, 0.0]
    """
    calib = CalibrationError(tuple(config.calibration_error))
    T_ee_des = calib.ee_pose(se3.pose_from_vector(np.asarray(config.desired_pose)))
    return calib.true_image_pose(T_ee_des @ se3.pose_from_vector(np.asarray(config.initial_error)))


def run_positioning(volume: Volume, config: PositioningConfig, sensor: Sensor | None = None,
                    progress=None) -> TaskResult:
    """Run a positioning task (module docstring); returns a :class:`TaskResult`.

    ``sensor`` may be given to reuse the prefiltered volumes and buffers across runs (it
    must match ``config``). ``progress(k, C)`` is called every 25 iterations if given.

    >>> from sonoservo.imaging.phantom import default_phantom
    >>> from sonoservo.imaging.probes import Probe2D
    >>> from sonoservo.features.sensor import FeatureConfig
    >>> cfg = PositioningConfig.from_mm_deg(initial_error=(1, -1, 1, 1, -1, 1),
    ...     features=FeatureConfig(gradient="filters", smoothing=(2e-3,)),
    ...     probe_model=Probe2D(width=90, height=90, roi_size=(60, 80)))
    >>> r = run_positioning(default_phantom("small"), cfg)
    >>> r.reason.value, bool(abs(r.final_pose_error).max() < 0.1)
    ('converged', True)
    """
    cfg = config
    if sensor is None:
        sensor = cfg.make_sensor(volume)
    rng = np.random.default_rng(cfg.seed)
    pose_noise = cfg.noise_models(sensor, rng)
    sensor.reset()
    geometry = geometry_mm(sensor.user_probe)  # before the force control shifts the ROI
    dt = cfg.period
    calib = CalibrationError(tuple(cfg.calibration_error))   # true image = end effector · ΔT
    T_des = se3.pose_from_vector(np.asarray(cfg.desired_pose))       # desired (true) image pose
    T_ee_des = calib.ee_pose(T_des)
    # T: the end-effector pose (= the image pose the controller believes, nominal calibration)
    T = T_ee_des @ se3.pose_from_vector(np.asarray(cfg.initial_error))
    servo = IntensityServo(sensor, ServoConfig(control=cfg.control, stop=cfg.stop, period=dt,
                                               robust=cfg.robust_config()),
                           predictor=_timed_predictor(cfg))
    robot = make_probe_robot(cfg.robot, T)
    contact = (Contact(sensor.probe, T_ee_des, cfg.force, cfg.contact_stiffness, cfg.force_noise,
                       cfg.force_gain, seed=int(rng.integers(2**31)))
               if cfg.force > 0 else None)
    f_des, tilt_des = contact.acquisition_state(T_ee_des) if contact is not None else (None, None)
    sensor.set_acquisition(0.0, cfg.desired_force if cfg.desired_force is not None else f_des, tilt_des)
    servo.set_desired(T_des)
    roi_v0 = sensor.user_probe.roi_offset[1] if contact is not None else 0
    nmax = cfg.stop.max_iter
    trace = Trace(TRACE_COLUMNS, nmax, groups=TRACE_GROUPS)
    poses = np.zeros((nmax + 1, 4, 4))
    poses[0] = calib.true_image_pose(T)
    loop = _Loop(cfg, servo, robot, calib, contact, pose_noise, T_des, T_ee_des, roi_v0, trace, poses)
    servo.warm_up(T_des)   # outside the timed loop
    with threadpool_limits(1):
        n, reason, message = loop.run(T, progress)
    final_T = poses[max(n - 1, 0)]  # the image pose of the last observation
    final_err = se3.mm_deg_from_pose(se3.inv(T_des) @ final_T)
    last = sensor.observe(final_T, gradient=False)
    final_C = visual_error(last.s, servo.s_star)
    initial_img = loop.initial_img if loop.initial_img is not None else last.image.copy()
    if servo.schedule is not None:
        # the first image was taken at the coarsest σ (and its ROI, §1d): the start seen as s* is
        initial_img = sensor.observe(poses[0], gradient=False).image.copy()
    return TaskResult(
        converged=reason == StopReason.CONVERGED,
        reason=reason,
        message=message,
        iterations=n,
        final_pose_error=final_err,
        final_visual_error=final_C,
        mean_iteration_ms=loop.t_loop / max(n, 1) * 1e3,
        trace=trace.rows(n),
        poses=poses[: n + 1].copy(),
        desired_pose=T_des,
        desired_roi=servo.desired_image,
        initial_roi=initial_img,
        final_roi=last.image.copy(),
        extra=_extra(cfg, geometry, servo.floors, contact, T_des, poses[0], loop),
    )


def ended_by(exc: BaseException, n: int) -> tuple[StopReason, str]:
    """(reason, message) of a loop ended by ``exc`` after ``n`` iterations: INTERRUPTED for
    SIGINT / SIGTERM (KeyboardInterrupt), ERROR (its type and text) for any other exception."""
    if isinstance(exc, KeyboardInterrupt):
        return StopReason.INTERRUPTED, f"interrupted (SIGINT/SIGTERM) after {n} iterations"
    return StopReason.ERROR, f"{type(exc).__name__}: {exc} (after {n} iterations)"


@dataclass
class _Loop:
    """The positioning loop (T ← robot.step(v)); ``run`` ends it into (iterations, reason,
    message) whatever stops it: a stop test, SIGINT/SIGTERM or an exception."""

    cfg: PositioningConfig
    servo: IntensityServo
    robot: object
    calib: CalibrationError
    contact: object
    pose_noise: object
    T_des: np.ndarray
    T_ee_des: np.ndarray
    roi_v0: int
    trace: Trace
    poses: np.ndarray
    initial_img: np.ndarray | None = None
    t_loop: float = 0.0
    n: int = 0               # iterations run
    driver: object = None    # the delayed loop's TimedDriver (docs/MODEL.md §12), made at its first tick

    def run(self, T, progress) -> tuple[int, StopReason, str]:
        n = self.n = 0
        try:
            M_prev = T_prev = None
            for k in range(self.cfg.stop.max_iter):
                cmd, T_prev, M_prev, T = self.step(k, T, T_prev, M_prev)
                n = self.n = k + 1
                if cmd.stop:
                    return n, cmd.reason, cmd.message
                if progress is not None and k % 25 == 0:
                    progress(k, cmd.visual_error)
        except Exception as exc:          # a crash keeps what was measured (reason ERROR)
            if n == 0:
                raise                     # nothing measured: the error itself (e.g. a probe that does not fit)
            return (n, *ended_by(exc, n))
        except KeyboardInterrupt as exc:  # SIGINT / SIGTERM: the run ends into a result
            return (n, *ended_by(exc, n))
        return n, StopReason.ITERATION_LIMIT, f"iteration limit {self.cfg.stop.max_iter} reached"

    def step(self, k, T, T_prev, M_prev):
        """Iteration k at end-effector pose T: observe, command, move, record."""
        if self.cfg.timed and k >= self.servo.n_open:   # after the on-line estimator's open-loop start
            return self._timed_step(k, T, T_prev, M_prev)
        cfg, calib, sensor = self.cfg, self.calib, self.servo.sensor
        t0 = time.perf_counter()
        M = self.pose_noise.perturb(T) if self.pose_noise is not None else T   # measured pose
        if T_prev is None:
            odo = None
        elif cfg.odometry == "pose":
            odo = se3.inv(M_prev) @ M        # differences of the noisy absolute poses
        else:
            odo = se3.inv(T_prev) @ T        # the robot's own (encoder) odometry
        sensor.set_acquisition(k * cfg.period, *(self.contact.acquisition_state(T) if self.contact is not None
                                                 else (None, None)))
        cmd = self.servo.step(calib.true_image_pose(T), odometry=odo)
        if self.initial_img is None:
            self.initial_img = self.servo.observation.image.copy()
        v = cmd.twist
        if self.contact is not None and not cmd.stop:
            v = self.contact.fuse(T, v)
            # the same anatomy stays in the ROI: shift it by the probe's y displacement
            dy = (se3.inv(self.T_ee_des) @ M)[1, 3]
            sensor.set_roi_offset(sensor.user_probe.roi_offset[0], self.roi_v0 + roi_shift(dy, sensor.probe))
        T_next = self.robot.step(v, cfg.period)
        dt_it = time.perf_counter() - t0
        self.t_loop += dt_it
        self.poses[k + 1] = calib.true_image_pose(T_next)
        _record(self.trace, k, cmd, se3.mm_deg_from_pose(se3.inv(self.T_des) @ self.poses[k]), cfg.period, dt_it)
        return cmd, T, M, T_next


    def _timed_step(self, k, T, T_prev, M_prev):
        """Tick k of the delayed loop: the newest arrived frame, the command queued with the
        command latency, the world advanced to the next tick (docs/MODEL.md §12)."""
        from sonoservo.tasks.timed import TimedDriver

        cfg, calib, sensor, dt = self.cfg, self.calib, self.servo.sensor, self.cfg.period
        t0 = time.perf_counter()
        noise = self.pose_noise if cfg.odometry == "pose" else None
        if self.driver is None:
            self.driver = TimedDriver(
                self.servo, self.robot, cfg.timing, dt, k * dt, cfg.seed,
                image_pose=lambda ta, Te: calib.true_image_pose(Te),
                measured=lambda ta, Te: noise.perturb(Te) if noise is not None else Te,
                acquisition=lambda ta, Te: sensor.set_acquisition(ta, None, None))
            if T_prev is not None:   # the untimed open-loop start hands its last image over
                self.driver.prev = ((k - 1) * dt, T_prev, M_prev if noise is not None else T_prev)
        drv = self.driver
        _, v = drv.tick(k * dt)
        cmd = drv.record_command(k)
        if self.initial_img is None and self.servo.observation is not None:
            self.initial_img = self.servo.observation.image.copy()
        T_next = self.robot.pose().copy()
        dt_it = time.perf_counter() - t0
        self.t_loop += dt_it
        self.poses[k + 1] = calib.true_image_pose(T_next)
        _record(self.trace, k, cmd, se3.mm_deg_from_pose(se3.inv(self.T_des) @ self.poses[k]), dt, dt_it)
        return cmd, T, T, T_next


def _extra(cfg, geometry, floors, contact, T_des, pose0, loop=None) -> dict:
    """result.json's fields of a positioning run beside the outcome: its settings and floors."""
    fc = cfg.features
    return {"probe": cfg.probe, "probe_geometry": geometry, "gradient": fc.gradient, "c2f_online": fc.c2f_online,
            "matrix": cfg.control.matrix, "law": cfg.control.law,
            "gain": cfg.control.gain, "period_s": cfg.period, "smoothing_mm": [s * 1e3 for s in fc.smoothing],
            "prefilter": fc.prefilter, "coarse_moments": fc.coarse_moments, "coarse_law": cfg.control.coarse_law,
            **({"descent_gain": cfg.control.descent_gain, "descent_until": cfg.control.descent_until,
                "descent_sigma_mm": None if cfg.control.descent_sigma is None else cfg.control.descent_sigma * 1e3}
               if cfg.control.coarse_law == "descent" else {}),
            "noise_floor": floors[0], "robot": cfg.robot, "odometry": cfg.odometry,
            "noise_velocity_floor": [float(floors[1] * 1e3), float(np.rad2deg(floors[2]))],
            "force_setpoint_n": cfg.force,
            "final_force_n": (contact.last_force if contact is not None else None),
            "intensity_noise_variance": cfg.intensity_noise,
            "pose_noise": [cfg.pose_noise[0] * 1e3, float(np.rad2deg(cfg.pose_noise[1]))],
            "calibration_error": [float(x) for x in se3.mm_deg_from_vector(cfg.calibration_error)],
            "initial_pose_error": [float(x) for x in se3.mm_deg_from_pose(se3.inv(T_des) @ pose0)],
            **cfg.imaging_fields(), **({} if not (cfg.timed or cfg.predict != "none") else _timing_fields(cfg, loop))}


def _timed_predictor(cfg):
    """The delayed loop's predictor (docs/MODEL.md §12; None: the untimed loop or no prediction)."""
    if not cfg.timed:
        return None
    from sonoservo.tasks.timed import make_predictor

    return make_predictor(cfg.predict, None, cfg.period)


def _timing_fields(cfg, loop) -> dict:
    """result.json's timing record and the overshoot of a positioning run (docs/MODEL.md §12)."""
    from sonoservo.tasks.timed import overshoot, timing_report

    rep = timing_report(loop.driver if loop is not None else None, cfg.timing, cfg.predict)
    if loop is not None and loop.n:   # (mm, deg) past zero on the side opposite to the start
        rep["overshoot"] = overshoot(loop.trace.column("pose_error", loop.n), tol=1e-3)
    return rep
