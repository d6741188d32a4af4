"""The delayed loop of the simulated tasks (docs/MODEL.md §12): the world between control ticks,
the frames as the controller receives them, the commands as the robot applies them.

:class:`TimedDriver` runs one control tick at t: the newest frame that has arrived (its image
rendered at the world's state at its acquisition time ``t_acq``) goes to
:meth:`~sonoservo.servo.servo.IntensityServo.step` with its timestamp, the time the command will
act (``t + command_latency``) and the probe's motion between the two (the robot's odometry up to
t, then the commands in flight); without a new frame the servo's :meth:`hold` predicts the
command, or the last twist is held. The command is queued, and the world (the probe carrier,
piecewise-constant twists between the times the commands act) advances to the next tick, taking
a snapshot of the probe at each acquisition time.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sonoservo import se3
from sonoservo.servo.kalman import DelayPredictor
from sonoservo.servo.servo import Command
from sonoservo.sim.timing import PREDICT_MODES, CommandQueue, ImageTimeline, TimingConfig

__all__ = ["TimedDriver", "make_predictor", "hand_over_time", "check_timing", "timing_report", "overshoot", "tracking_tick"]


def check_timing(timing, predict: str, force: float, modes=PREDICT_MODES):
    """The timing fields of a task config, checked: (TimingConfig or None, predict)."""
    if timing is not None and not isinstance(timing, TimingConfig):
        if isinstance(timing, dict):
            timing = TimingConfig(**timing)
        else:
            raise ValueError(f"timing must be a TimingConfig (or None), got {type(timing).__name__}")
    if predict not in modes:
        raise ValueError(f"predict must be one of {', '.join(modes)}, got {predict!r}")
    if timing is not None and timing.active and force > 0:
        raise ValueError("the timing options (latency, image rate, drop, command latency) are not "
                         "simulated with force control (force > 0)")
    return timing, predict


def make_predictor(predict: str, kalman, period: float):
    """The servo's predictor of a timed task: a :class:`DelayPredictor` (None: predict 'none'
    without a filter)."""
    if predict == "none":
        return DelayPredictor(kalman, period, compensate=False) if kalman is not None else None
    return DelayPredictor(kalman if predict == "kalman" else None, period, compensate=True)


class TimedDriver:
    """One control tick of a delayed loop (module docstring).

    image_pose(t_acq, T_ee) : the true image pose of a frame (the simulated sensor renders it);
    measured(t_acq, T_ee) : the pose the odometry of the on-line estimator differences;
    compensated : the odometry less the predicted target motion (``T_odo · exp(−Δ·v̂)``).
    """

    def __init__(self, servo, carrier, timing: TimingConfig, period: float, t0: float, seed: int,
                 image_pose, measured, compensated: bool = False, acquisition=None):
        self.servo, self.carrier, self.timing, self.dt = servo, carrier, timing, float(period)
        self.timeline = ImageTimeline(timing, period, t0=t0, seed=seed)
        self.commands = CommandQueue(timing.command_latency)
        self.t = float(t0)
        self.image_pose, self.measured, self.compensated = image_pose, measured, compensated
        self.acquisition = acquisition
        self._snap = {}            # frame index → end-effector pose at its acquisition
        self.prev = None           # (t_acq, T_ee, measured pose) of the last frame used
        self.v = np.zeros(6)
        self.cmd = None
        self.frame = None
        self.odometry_restarts = 0   # keyframe restarts of the on-line estimator (_gate_odometry)
        self._odo_sigma, self._n_samples, self._xy_rms = 0.0, -1, None
        self._advance(t0)

    def _advance(self, t1: float) -> None:
        """Integrate the carrier to t1 over the command segments; snapshot the acquisitions."""
        tl = self.timeline
        eps = 1e-9 * max(1.0, abs(t1))
        while True:
            ta = tl.next_acquisition()
            due = ta <= t1 + eps
            stop = ta if due else t1
            if stop > self.t:
                for d, v in self.commands.segments(self.t, stop):
                    self.carrier.step(v, d)
                self.t = stop
            if not due:
                return
            for f in tl.acquire_until(ta):
                self._snap[f.index] = self.carrier.pose().copy()

    def _gate_odometry(self, kf, t0: float, t1: float) -> None:
        """The compensated odometry's trust (docs/MODEL.md §12.3): the uncertainty of the predicted
        target motion over [t0, t1] in elevation, σ_z' = Δ·√(σ_vz² + (y_rms σ_ωx)² + (x_rms σ_ωy)²)
        (m; x_rms, y_rms the RMS ROI coordinates), is added up since the on-line estimator's last
        sample (systematic: linearly); beyond ``odometry_tolerance``·d0 the estimator's keyframe
        restarts at this frame (its gz map kept, no sample from motion it was not told
        correctly) and ``odometry_restarts`` counts it."""
        est = getattr(self.servo.sensor, "estimator", None)
        if est is None or not hasattr(est, "adopt") or not math.isfinite(self.timing.odometry_tolerance):
            return
        if self._xy_rms is None:
            sx, sy = self.servo.sensor.x, self.servo.sensor.y
            self._xy_rms = (float(np.sqrt(np.mean(np.square(sx, dtype=float)))),
                            float(np.sqrt(np.mean(np.square(sy, dtype=float)))))
        if est.n_samples != self._n_samples:      # a sample was taken: the keyframe moved there
            self._odo_sigma, self._n_samples = 0.0, est.n_samples
        sd = kf.velocity_std_at(0.5 * (t0 + t1)) if kf is not None else np.full(6, np.inf)
        xr, yr = self._xy_rms
        self._odo_sigma += (t1 - t0) * math.sqrt(sd[2] ** 2 + (yr * sd[3]) ** 2 + (xr * sd[4]) ** 2)
        if self._odo_sigma > self.timing.odometry_tolerance * est.d0:
            if hasattr(est, "rekey"):    # the next image is the keyframe; gz and the samples kept
                est.rekey()
            else:                        # an estimator without rekey: samples and keyframe dropped
                n = est.n_samples
                est.adopt(est.gz.copy())
                est.n_samples = n        # (samples taken so far: the servo's open-loop test reads it)
            self._odo_sigma = 0.0
            self.odometry_restarts += 1

    def probe_motion(self, T_img_ee, t: float, t_act: float) -> np.ndarray:
        """(6,) probe motion from the image's pose to its predicted pose at t_act (image frame):
        the odometry up to t, then the commands already sent that act before t_act."""
        T = self.carrier.pose()
        for d, v in self.commands.segments(t, t_act, consume=False):
            T = T @ se3.exp_twist(np.asarray(v) * d)
        return se3.log_pose(se3.inv(T_img_ee) @ T)

    def tick(self, t: float):
        """Control tick at t: returns (command of a new frame or None, twist sent)."""
        servo = self.servo
        t_act = t + self.timing.command_latency
        f = self.timeline.poll(t)
        cmd = None
        if f is not None:
            T_ee = self._snap.pop(f.index)
            for i in [i for i in self._snap if i < f.index]:   # overtaken frames: never used
                del self._snap[i]
            M = self.measured(f.t_acq, T_ee)
            odo = applied = None
            if self.prev is not None:
                tp, Tp, Mp = self.prev
                odo = se3.inv(Mp) @ M
                span = f.t_acq - tp
                applied = se3.log_pose(se3.inv(Tp) @ T_ee) / span if span > 0 else None
                if self.compensated and span > 0:   # less the target's motion over the frames' interval
                    kf = getattr(servo.predictor, "kalman", None)
                    v_t = kf.estimate_at(0.5 * (tp + f.t_acq)) if kf is not None else servo.feedforward
                    odo = odo @ se3.exp_twist(-span * v_t)
                    self._gate_odometry(kf, tp, f.t_acq)
            if self.acquisition is not None:
                self.acquisition(f.t_acq, T_ee)
            cmd = servo.step(self.image_pose(f.t_acq, T_ee), odometry=odo, applied_twist=applied,
                             image_time=f.t_acq, act_time=t_act, probe_motion=self.probe_motion(T_ee, t, t_act))
            self.prev, self.frame, self.cmd = (f.t_acq, T_ee, M), f, cmd
            v = cmd.twist
        else:
            held = (servo.hold(t_act, self.probe_motion(self.prev[1], t, t_act))
                    if self.prev is not None and self.cmd is not None else None)
            v = held[0] if held is not None else self.v
        self.commands.send(t, v)
        self.v = np.asarray(v, float)
        self._advance(t + self.dt)
        return cmd, self.v

    def record_command(self, k: int):
        """The last frame's command with the twist actually sent at tick k (for the trace); before
        the first frame a command of no image (NaN errors, no stop)."""
        if self.cmd is None:
            nan = float("nan")
            return Command(self.v.copy(), None, "", nan, nan, nan, self.servo.sensor.sigma, 0.0, False, False,
                           np.zeros(6), k)
        return dataclasses.replace(self.cmd, twist=self.v.copy(), feedforward=self.servo.feedforward.copy())


def hand_over_time(servo, t_prev: float) -> bool:
    """Give the servo the acquisition time ``t_prev`` (s) of the last untimed image (the on-line
    estimator's open-loop start) so that its first timed step measures the target twist over
    [t_prev, t_img], as the untimed loop does at its first closed-loop step: the filter then starts
    from two measurements (the tissue at rest during the start, then the first interval) instead
    of one, and knows the target's acceleration one frame earlier (docs/MODEL.md §12.3). Returns
    whether it was given (False: the servo already has a frame time, or keeps none)."""
    return bool(servo.hand_over(float(t_prev)))


def tracking_tick(run, t: float, T_ee, M_prev, v_prev):
    """One tick of the tracking task's delayed loop (``run`` a tracking ``_Run``); the driver is
    made at the first tick (t = 0, after the estimator's untimed open-loop start, which hands its
    last image over). Returns (command to record, twist sent, end-effector pose at the next tick,
    seconds the tick took)."""
    import time

    cfg, motion, calib = run.cfg, run.motion, run.calib
    t0 = time.perf_counter()
    if run.driver is None:
        noise = run.pose_noise if cfg.odometry == "pose" else None

        def in_volume(ta, Te):
            return se3.inv(motion.pose(max(ta, 0.0))) @ Te

        def measured(ta, Te):
            if cfg.odometry == "tissue":
                return in_volume(ta, Te)
            return noise.perturb(Te) if noise is not None else Te

        run.driver = TimedDriver(run.servo, run.carrier, cfg.timing, cfg.period, t, cfg.seed,
                                 image_pose=lambda ta, Te: calib.true_image_pose(in_volume(ta, Te)),
                                 measured=measured, compensated=cfg.odometry == "compensated",
                                 acquisition=lambda ta, Te: run.sensor.set_acquisition(max(ta, 0.0), None, None))
        if M_prev is not None:   # the last image of the open-loop start, one period before
            run.driver.prev = (t - cfg.period, T_ee @ se3.exp_twist(-cfg.period * np.asarray(v_prev)), M_prev)
            hand_over_time(run.servo, t - cfg.period)
    drv = run.driver
    k = run.servo.k
    drv.tick(t)
    return drv.record_command(k), drv.v, run.carrier.pose().copy(), time.perf_counter() - t0


def timing_report(driver: TimedDriver | None, timing, predict: str) -> dict:
    """result.json's ``timing`` record: the settings, what the timeline measured and the horizon
    the prediction worked with."""
    if timing is None or not timing.active:
        return {"timing": None, "predict": predict}
    rep = {**timing.to_dict(), "predict": predict}
    if driver is not None:
        rep.update(driver.timeline.report())
        if driver.compensated:
            rep["odometry_restarts"] = driver.odometry_restarts
        pr = driver.servo.predictor
        if isinstance(pr, DelayPredictor):
            rep["prediction"] = pr.report()
    return {"timing": rep, "predict": predict}


def overshoot(err: np.ndarray, tol: float = 0.0) -> dict:
    """Overshoot of a converging error trace (rows × axes): per axis the largest excursion past
    zero on the side opposite to the initial error, and the sign changes beyond ``tol``.

    >>> overshoot(np.array([[2.0], [0.5], [-0.1], [0.0]]))
    {'overshoot': [0.1], 'sign_changes': [1]}
    """
    e = np.asarray(err, float)
    if not len(e):
        return {"overshoot": [], "sign_changes": []}
    s0 = np.sign(e[0])
    past = np.maximum(-(e * s0), 0.0).max(axis=0)
    sig = np.where(np.abs(e) > tol, np.sign(e), 0.0)
    changes = []
    for j in range(e.shape[1]):
        nz = sig[:, j][sig[:, j] != 0]
        changes.append(int(np.count_nonzero(np.diff(nz) != 0)) if len(nz) > 1 else 0)
    return {"overshoot": [round(float(x), 6) for x in past], "sign_changes": changes}
