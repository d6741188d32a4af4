"""Servo tasks with a free-flying probe (SPEC §7): positioning.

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
import time
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from sonoservo import se3
from sonoservo.servo.laws import (ControlConfig, StopConfig, StopMonitor, control_velocity, is_singular,
                      saturate, visual_error)
from sonoservo.features.filters import CoarseToFine, init_motion_twist
from sonoservo.servo.interaction import interaction_matrix, normal_equations
from sonoservo.imaging.probes import geometry_mm
from sonoservo.features.sensor import FeatureConfig, Sensor, desired_outside_message, make_sensor
from sonoservo.servo.stops import StopReason
from sonoservo.imaging.volume import Volume
from sonoservo.sim.carriers import make_probe_robot
from sonoservo.sim.contact import Contact, roi_shift

__all__ = ["SetupConfig", "PositioningConfig", "TaskResult", "run_positioning", "TRACE_COLUMNS", "FIG6_START",
           "FIG8_START"]

#: the paper's Fig. 6 initial error (mm, deg)
FIG6_START = (10.0, -8.0, 10.0, -10.0, -10.0, 6.0)
#: the paper's Fig. 8 initial error (mm, deg)
FIG8_START = (-10.0, 12.0, -14.0, 10.0, 20.0, -14.0)

TRACE_COLUMNS = ["iteration", "time_s", "visual_error", "sigma_mm",
                 "tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg",
                 "vx_mm_s", "vy_mm_s", "vz_mm_s", "wx_deg_s", "wy_deg_s", "wz_deg_s",
                 "outside", "iteration_ms"]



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
        if self.robot not in ("free", "viper"):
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

    @staticmethod
    def from_mm_deg(initial_error=FIG6_START, desired_pose=(0, 0, 0, 0, 0, 0), **kw) -> "PositioningConfig":
        """Build with the initial error and desired pose in mm and degrees."""
        return PositioningConfig(initial_error=tuple(se3.vector_from_mm_deg(initial_error)),
                                 desired_pose=tuple(se3.vector_from_mm_deg(desired_pose)), **kw)


@dataclass
class TaskResult:
    """Outcome of a servo run. Errors in mm and degrees, visual errors in grey levels."""

    converged: bool
    reason: StopReason
    message: str
    iterations: int
    final_pose_error: np.ndarray
    final_visual_error: float
    mean_iteration_ms: float
    trace: np.ndarray                      # (iterations, len(TRACE_COLUMNS))
    poses: np.ndarray                      # (iterations + 1, 4, 4) probe poses in F_v
    desired_pose: np.ndarray               # 4×4
    desired_roi: np.ndarray                # (h, w) s* as an image
    initial_roi: np.ndarray
    final_roi: np.ndarray
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """A JSON-ready dict (result.json)."""
        e = self.final_pose_error
        return {
            "converged": bool(self.converged),
            "reason": self.reason.value,
            "message": self.message,
            "iterations": int(self.iterations),
            "final_pose_error": [round(float(x), 6) for x in e],
            "final_pose_error_units": ["mm", "mm", "mm", "deg", "deg", "deg"],
            "final_translation_error_mm": float(np.linalg.norm(e[:3])),
            "final_rotation_error_deg": float(np.linalg.norm(e[3:])),
            "final_visual_error": float(self.final_visual_error),
            "initial_visual_error": float(self.trace[0, 2]) if len(self.trace) else None,
            "mean_iteration_ms": float(self.mean_iteration_ms),
            "median_iteration_ms": (float(np.median(self.trace[:, TRACE_COLUMNS.index("iteration_ms")]))
                                    if len(self.trace) else None),
            **self.extra,
        }


def open_loop_init_twist(k: int, fc: FeatureConfig) -> np.ndarray:
    """The open-loop elevation motion that initialises the on-line estimator.

    ``n_init`` periods at +init_speed along z_p (the paper's start), then, with
    ``init_return``, ``n_init`` periods back at −init_speed so that the probe ends where it
    started (otherwise the start adds n_init·speed·dt, 4 mm by default, to the elevation
    error, and doubles it when that error has the same sign).
    """
    if k < fc.n_init:
        return init_motion_twist(k, fc.n_init, fc.init_speed)
    return -init_motion_twist(k - fc.n_init, fc.n_init, fc.init_speed)


def run_positioning(volume: Volume, config: PositioningConfig, sensor: Sensor | None = None,
                    progress=None) -> TaskResult:
    """Run a positioning task; returns a :class:`TaskResult`.

    ``sensor`` may be given to reuse the prefiltered volumes and buffers across runs (it
    must match ``config``). ``progress(k, C)`` is called every 25 iterations if given.
    """
    cfg = config
    fc = cfg.features
    if sensor is None:
        sensor = make_sensor(volume, cfg.probe, fc, probe=cfg.make_probe())
    from sonoservo.sim.world import IntensityNoise, PoseNoise

    rng = np.random.default_rng(cfg.seed)
    sensor.noise = (functools.partial(IntensityNoise(cfg.intensity_noise, seed=rng.integers(2**63)).apply,
                                      inplace=True)
                    if cfg.intensity_noise > 0 else None)
    pose_noise = (PoseNoise(*cfg.pose_noise, seed=rng.integers(2**63))
                  if max(cfg.pose_noise) > 0 else None)
    dT = se3.pose_from_vector(np.asarray(cfg.calibration_error))  # true image = end effector · dT
    sensor.reset()
    geometry = geometry_mm(sensor.probe)  # before the force control shifts the ROI
    schedule = CoarseToFine(fc.smoothing, patience=fc.c2f_patience) if len(fc.smoothing) > 1 else None
    if sensor.sigma != fc.smoothing[0]:
        sensor.set_sigma(fc.smoothing[0])
    cc = cfg.control
    dt = cfg.period
    online = cfg.probe == "2d" and fc.gradient == "online"
    n_open = fc.n_init * (2 if fc.init_return else 1)
    k_open = 0  # first iteration of the current open-loop start (re-run after a σ switch)

    T_des = se3.pose_from_vector(np.asarray(cfg.desired_pose))       # desired (true) image pose
    T_ee_des = T_des @ se3.inv(dT)
    # T: the end-effector pose (= the image pose the controller believes, nominal calibration)
    T = T_ee_des @ se3.pose_from_vector(np.asarray(cfg.initial_error))

    def desired():
        ob = sensor.observe(T_des, gradient=False)
        if ob.outside > 0:
            raise ValueError(desired_outside_message(ob.outside, sensor))
        s_star = ob.s.copy()
        img = ob.image.copy()
        L_star = gstar = None
        if cc.matrix in ("desired", "mean"):
            gstar = sensor.reference_gradient(T_des)
            L_star = interaction_matrix(*gstar, sensor.x, sensor.y, sensor.z)
        sensor.reset()
        return s_star, img, L_star, gstar

    s_star, desired_img, L_star, gstar = desired()
    H_star = L_star.T @ L_star if L_star is not None else None
    if H_star is not None and is_singular(H_star, cfg.stop.rcond):
        raise ValueError("the desired interaction matrix is singular: the desired ROI has no texture")

    def noise_aware_stop(s_star, gstar):
        """The stop tests widened by the noise floor at the current σ: two noisy looks at the
        desired pose, and the twist the law commands from that noise alone at the goal.
        Returns (stop config, (visual grey, linear m/s, angular rad/s) floors)."""
        if sensor.noise is None:
            return cfg.stop, (0.0, 0.0, 0.0)
        s2 = sensor.observe(T_des, gradient=False).s.copy()
        nf = visual_error(s2, s_star)
        g0 = gstar if gstar is not None else sensor.reference_gradient(T_des)
        L0 = interaction_matrix(*g0, sensor.x, sensor.y, sensor.z)
        vn = control_velocity(L0.T @ L0, L0.T @ (s2 - s_star), 1.0, cc.law, cc.mu)
        sensor.reset()
        fl = (nf, float(np.linalg.norm(vn[:3])), float(np.linalg.norm(vn[3:])))
        if not nf > 0:
            return cfg.stop, fl
        import dataclasses

        return dataclasses.replace(cfg.stop, visual_tol=cfg.stop.visual_tol + 1.5 * fl[0],
                                   linear_tol=cfg.stop.linear_tol + 2.0 * fl[1],
                                   angular_tol=cfg.stop.angular_tol + 2.0 * fl[2]), fl

    stop_cfg, floors = noise_aware_stop(s_star, gstar)
    monitor = StopMonitor(stop_cfg, cc.gain)
    robot = make_probe_robot(cfg.robot, T)
    contact = (Contact(sensor.probe, T_ee_des, cfg.force, cfg.contact_stiffness, cfg.force_noise,
                       cfg.force_gain, seed=int(rng.integers(2**31)))
               if cfg.force > 0 else None)
    T_meas_des = T_ee_des
    roi_v0 = sensor.probe.roi_offset[1] if contact is not None else 0
    nmax = cfg.stop.max_iter
    trace = np.zeros((nmax, len(TRACE_COLUMNS)))
    poses = np.zeros((nmax + 1, 4, 4))
    poses[0] = T @ dT
    M_prev = None
    e = np.empty(sensor.n_features, np.float32)
    gm = np.empty((3, sensor.n_features), np.float32) if cc.matrix == "mean" else None
    H = np.empty((6, 6))
    b = np.empty(6)
    T_prev = None
    reason = None
    initial_img = None
    k = -1
    t_loop = 0.0
    # warm-up outside the timed loop: the first call of each compiled kernel loads it
    wob = sensor.observe(T_des)
    if online:  # the estimator's paths: no motion, then enough elevation for a sample
        wob = sensor.observe(T_des, odometry=np.eye(4))
        step = se3.pose_from_vector(np.array([0.0, 0.0, 1e-3, 0.0, 0.0, 0.0]))
        sensor.observe(T_des @ step, odometry=step)
        wob = sensor.observe(T_des, odometry=se3.inv(step))
    normal_equations(wob.gx, wob.gy, wob.gz, sensor.x, sensor.y, sensor.z, np.zeros_like(e), H, b)
    sensor.reset()
    with threadpool_limits(1):
        for k in range(nmax):
            t0 = time.perf_counter()
            M = pose_noise.perturb(T) if pose_noise is not None else T   # measured pose
            if T_prev is None:
                odo = None
            elif cfg.odometry == "pose":
                odo = se3.inv(M_prev) @ M        # differences of the noisy absolute poses
            else:
                odo = se3.inv(T_prev) @ T        # the robot's own (encoder) odometry
            M_prev = M
            ob = sensor.observe(T @ dT, odometry=odo)
            if initial_img is None:
                initial_img = ob.image.copy()
            np.subtract(ob.s, s_star, out=e)
            C = float(np.sqrt(np.dot(e, e) / e.size))
            reason = monitor.check_safety(ob.outside)
            if reason is not None:
                v = np.zeros(6)
            elif online and k - k_open < n_open:
                v = open_loop_init_twist(k - k_open, fc)
            else:
                if cc.matrix == "current":
                    normal_equations(ob.gx, ob.gy, ob.gz, sensor.x, sensor.y, sensor.z, e, H, b)
                    Hk = H
                elif cc.matrix == "desired":
                    Hk = H_star
                    b[:] = L_star.T @ e
                else:
                    np.add(ob.gx, gstar[0], out=gm[0])
                    np.add(ob.gy, gstar[1], out=gm[1])
                    np.add(ob.gz, gstar[2], out=gm[2])
                    gm *= 0.5
                    normal_equations(gm[0], gm[1], gm[2], sensor.x, sensor.y, sensor.z, e, H, b)
                    Hk = H
                if cc.matrix != "desired" and is_singular(Hk, cfg.stop.rcond):
                    reason = StopReason.SINGULAR
                    monitor.message = "L̂ᵀL̂ is singular (no image gradient in the ROI)"
                    v = np.zeros(6)
                else:
                    v = control_velocity(Hk, b, cc.gain, cc.law, cc.mu)
                    v, _ = saturate(v, cc.max_linear_speed, cc.max_angular_speed)
            if contact is not None:
                v = contact.fuse(T, v)
                # the same anatomy stays in the ROI: shift it by the probe's y displacement
                dy = (se3.inv(T_meas_des) @ M)[1, 3]
                sensor.set_roi_offset(sensor.probe.roi_offset[0], roi_v0 + roi_shift(dy, sensor.probe))
            T_prev = T
            T = robot.step(v, dt)
            dt_it = time.perf_counter() - t0
            t_loop += dt_it
            poses[k + 1] = T @ dT
            err = se3.mm_deg_from_pose(se3.inv(T_des) @ T_prev @ dT)
            row = trace[k]
            row[0] = k
            row[1] = k * dt
            row[2] = C
            row[3] = sensor.sigma * 1e3
            row[4:10] = err
            row[10:16] = se3.mm_deg_from_vector(v)
            row[16] = ob.outside
            row[17] = dt_it * 1e3
            if reason is not None:
                break
            if online and k - k_open < n_open:
                continue
            reason = monitor.update(k, C, v)
            if schedule is not None:
                switched = schedule.update(C)
                if not switched and reason in (StopReason.CONVERGED, StopReason.STALLED):
                    switched = schedule.advance()   # the coarse task ended: go on at the next σ
                if switched:
                    sensor.set_sigma(schedule.sigma)
                    s_star, desired_img, L_star, gstar = desired()
                    H_star = L_star.T @ L_star if L_star is not None else None
                    e = np.empty(sensor.n_features, np.float32)
                    stop_cfg, floors = noise_aware_stop(s_star, gstar)
                    monitor = StopMonitor(stop_cfg, cc.gain)
                    T_prev = None  # the estimator was reset: it needs its open-loop start again
                    k_open = k + 1
                    reason = None if reason != StopReason.ITERATION_LIMIT else reason
            if reason is not None:
                break
            if progress is not None and k % 25 == 0:
                progress(k, C)
    n = k + 1
    if reason is None:  # the loop ended inside the open-loop start
        reason = StopReason.ITERATION_LIMIT
        monitor.message = f"iteration limit {nmax} reached during the open-loop start"
    final_T = poses[n - 1]  # the image pose of the last observation
    final_err = se3.mm_deg_from_pose(se3.inv(T_des) @ final_T)
    last = sensor.observe(final_T, gradient=False)
    final_C = visual_error(last.s, s_star)
    final_img = last.image.copy()
    return TaskResult(
        converged=reason == StopReason.CONVERGED,
        reason=reason,
        message=monitor.message,
        iterations=n,
        final_pose_error=final_err,
        final_visual_error=final_C,
        mean_iteration_ms=t_loop / max(n, 1) * 1e3,
        trace=trace[:n].copy(),
        poses=poses[: n + 1].copy(),
        desired_pose=T_des,
        desired_roi=desired_img,
        initial_roi=initial_img,
        final_roi=final_img,
        extra={"probe": cfg.probe, "probe_geometry": geometry, "gradient": fc.gradient, "matrix": cc.matrix,
               "law": cc.law,
               "gain": cc.gain, "period_s": dt, "smoothing_mm": [s * 1e3 for s in fc.smoothing],
               "prefilter": fc.prefilter, "noise_floor": floors[0], "robot": cfg.robot, "odometry": cfg.odometry,
               "noise_velocity_floor": [float(floors[1] * 1e3), float(np.rad2deg(floors[2]))],
               "force_setpoint_n": cfg.force,
               "final_force_n": (contact.last_force if contact is not None else None),
               "intensity_noise_variance": cfg.intensity_noise,
               "pose_noise": [cfg.pose_noise[0] * 1e3, float(np.rad2deg(cfg.pose_noise[1]))],
               "calibration_error": [float(x) for x in se3.mm_deg_from_vector(cfg.calibration_error)],
               "initial_pose_error": [float(x) for x in se3.mm_deg_from_pose(se3.inv(T_des) @ poses[0])]},
    )
