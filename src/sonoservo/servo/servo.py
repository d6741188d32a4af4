"""The intensity-based visual servo: one iteration, ``IntensityServo.step()``, that every loop
calls (positioning, tracking, the live loop on external images, the benchmark).

One step (docs/MODEL.md §5–§7):

1. the sensor measures the frame (a pose in simulation, an image from a scanner): features
   s and, when the law needs it, ∇I (the on-line estimator gets the odometry);
2. visual error e = s − s*, C = √(eᵀe/N), correlation ρ(s, s*);
3. safety first: the ROI outside the volume (``ROI_OUT_OF_VOLUME``), a non-finite error;
4. the open-loop elevation start of the on-line estimator (``n_init`` periods out and, with
   ``init_return``, as many back; repeated, at most 4 times, until the estimator has its
   first gz sample), or the law: L̂ = L(∇I) (current), L_s* (desired) or L((∇I + ∇I*)/2)
   (mean), the fused normal equations H = L̂ᵀL̂, b = L̂ᵀe (L̂ is never formed), the
   scale-relative singularity test, Gauss–Newton v = −λH⁻¹b or Levenberg–Marquardt
   v = −λ(H + μ diag H)⁻¹b (eq. 1), an optional feed-forward of the predicted target twist
   (tracking: ``predictor``, e.g. the Kalman filter of :mod:`sonoservo.servo.kalman`), and the
   saturation of the twist keeping its direction;
5. the stop monitor: positioning stops on convergence, a local minimum, divergence or the
   iteration limit; tracking on losing the target (ρ low; the probe holds meanwhile);
6. the coarse-to-fine schedule (positioning): at a level switch the sensor changes σ, s* (and
   L_s*) are re-measured, the stop tests start again and the on-line estimator carries its gz
   map to the new σ (``FeatureConfig.c2f_online="carry"``) or restarts its open-loop motion.

The servo never moves anything: it returns a :class:`Command` whose twist the caller applies for
one period (a carrier's ``step(v, dt)``, a robot's ``send_twist``); :attr:`history` records it.

Example: servo a simulated probe back to the desired image (your own loop, SI units).

>>> import numpy as np
>>> from sonoservo import se3
>>> from sonoservo.imaging.phantom import default_phantom
>>> from sonoservo.features.sensor import FeatureConfig, make_sensor
>>> from sonoservo.imaging.probes import Probe2D
>>> from sonoservo.servo import IntensityServo, ServoConfig
>>> from sonoservo.sim.carriers import FreeProbe
>>> volume = default_phantom("small")                  # 57 × 57 × 38 mm
>>> probe_model = Probe2D(width=90, height=90, roi_size=(60, 80))
>>> sensor = make_sensor(volume, "2d", FeatureConfig(gradient="filters", smoothing=(2e-3,)), probe=probe_model)
>>> servo = IntensityServo(sensor, ServoConfig(period=0.04))
>>> servo.set_desired(np.eye(4))                       # s* at the desired pose
>>> probe = FreeProbe(se3.pose_from_mm_deg([2, -1, 1, 1, -2, 1]))
>>> for _ in range(400):
...     cmd = servo.step(probe.pose())
...     if cmd.stop:
...         break
...     _ = probe.step(cmd.twist, 0.04)
>>> cmd.reason.value
'converged'
>>> bool(np.abs(se3.mm_deg_from_pose(probe.pose())).max() < 0.1)
True
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sonoservo import se3
from sonoservo.features.multires import carry_map
from sonoservo.features.online import init_motion_twist
from sonoservo.servo.interaction import normal_equations
from sonoservo.servo.kalman import target_velocity_from_normal_equations
from sonoservo.servo.laws import (check_coarse_law, control_velocity, descent_velocity, saturate, scaled_solve, spectrum,
                                  visual_error)
from sonoservo.servo.robust import RobustLaw
from sonoservo.servo.config import ServoConfig  # noqa: F401 (re-exported: the settings live in servo/config.py)
from sonoservo.servo.schedule import EXCURSION_STEPS, CoarseToFine, escalate_sigma, switch_excursion
from sonoservo.servo.history import HISTORY_COLUMNS, Command, ServoHistory  # noqa: F401 (re-exported)
from sonoservo.servo.stops import StopConfig, StopMonitor, StopReason
from sonoservo.servo.trust import TrustRegion

__all__ = ["ServoConfig", "IntensityServo", "NoTextureError", "open_loop_init_twist"]   # Command, ServoHistory: .history

class NoTextureError(ValueError):
    """The desired image has no texture to servo on (its contrast is below ``min_contrast``)."""


_OPEN_LOOP_REPEATS = 4   # open-loop starts tried before closing the loop without a gz sample


def open_loop_init_twist(k: int, fc) -> np.ndarray:
    """The open-loop elevation motion that initialises the on-line estimator (step k ≥ 0).

    ``n_init`` periods at +init_speed along z_p (the paper's start), then, with
    ``init_return``, ``n_init`` periods back at −init_speed so that the probe ends where it
    started (otherwise the start adds n_init·speed·dt, 4 mm by default, to the elevation
    error).

    >>> from sonoservo.features.sensor import FeatureConfig
    >>> fc = FeatureConfig(n_init=2, init_speed=0.02)
    >>> [float(open_loop_init_twist(k, fc)[2]) for k in range(4)]
    [0.02, 0.02, -0.02, -0.02]
    """
    if k < fc.n_init:
        return init_motion_twist(k, fc.n_init, fc.init_speed)
    return -init_motion_twist(k - fc.n_init, fc.n_init, fc.init_speed)


class IntensityServo:
    """The servo iteration (module docstring) on one sensor.

    Parameters
    ----------
    sensor : a :class:`~sonoservo.features.sensor.Sensor` (simulated renders, or external
        images with :meth:`~sonoservo.features.sensor.Sensor.for_images`).
    config : :class:`ServoConfig`.
    predictor : optional target-twist predictor with ``update(v_meas (6,)) -> (6,)`` and
        ``reset()`` (e.g. :class:`~sonoservo.servo.kalman.TargetVelocityKalman`); its
        prediction is fed forward (tracking).

    Use: :meth:`set_desired` once (the frame of the desired image), then :meth:`step` once
    per period with the current frame; apply ``Command.twist`` until ``Command.stop``.
    """

    def __init__(self, sensor, config: ServoConfig | None = None, predictor=None):
        self.sensor = sensor
        self.cfg = config or ServoConfig()
        self.predictor = predictor
        fc = sensor.cfg
        cc = self.cfg.control
        tracking = self.cfg.task == "tracking"
        self.schedule = self._new_schedule()
        sigma0 = fc.smoothing[-1] if tracking else fc.smoothing[0]
        if sensor.sigma != sigma0:
            sensor.set_sigma(sigma0)
        self.need_gradient = cc.matrix != "desired"
        self.online = sensor.kind == "2d" and fc.gradient == "online" and self.need_gradient
        self.n_open = fc.n_init * (2 if fc.init_return else 1) if self.online else 0
        self.history = ServoHistory()
        self.s_star = None
        self.desired_image = None
        self.floors = (0.0, 0.0, 0.0)
        self.feedforward = np.zeros(6)
        self.observation = None
        self._frame_star = None
        self._g_star = None
        self._robust = None
        self.k = 0
        self._H = np.empty((6, 6))
        self._b = np.empty(6)
        self._H2 = np.empty((6, 6))
        self._b2 = np.empty(6)
        self._trust = (None if cc.trust == "none" else
                       TrustRegion(cc.trust, cc.trust_limit, cc.gain, self.cfg.period, cc.law, cc.mu))
        from sonoservo.features.moments import servo_moments   # (it imports this package's kernels)

        self._moments = servo_moments(fc.coarse_moments, cc.trust, self.cfg.robust.active)   # §6.6
        if not tracking:   # (tracking servos at the finest σ only: no coarse level)
            check_coarse_law(cc, fc.smoothing, escalate_sigma(fc.c2f_escalate, fc.smoothing),
                             self.cfg.robust.active)   # §5.7

    def _new_schedule(self) -> CoarseToFine | None:
        """The coarse-to-fine schedule of a positioning task (None: one σ, or tracking)."""
        fc = self.sensor.cfg
        if len(fc.smoothing) == 1 or self.cfg.task == "tracking":
            return None
        return CoarseToFine(fc.smoothing, patience=fc.c2f_patience,
                            escalate=escalate_sigma(fc.c2f_escalate, fc.smoothing), escalate_ratio=fc.c2f_escalate_ratio)

    # -- the desired image ----------------------------------------------------------------
    def set_desired(self, frame) -> None:
        """Measure s* (and, for the desired/mean matrix, ∇I*) at ``frame``; reset the stop
        tests and the on-line estimator. Raises ValueError when the desired ROI is unusable."""
        sensor = self.sensor
        self._frame_star = frame
        ob = sensor.observe(frame, gradient=False)
        msg = sensor.desired_error(ob.outside)
        if msg:
            raise ValueError(msg)
        contrast = float(np.std(ob.s, dtype=np.float64))
        if not contrast >= self.cfg.min_contrast:
            raise NoTextureError(f"the desired ROI has no texture to servo on: its grey levels vary by {contrast:.2f} "
                             f"(standard deviation) < min_contrast {self.cfg.min_contrast:g} grey levels — a "
                             "constant volume, voxels much larger than the pixels (check the volume's spacing), or "
                             "intensities on another scale than grey levels 0-255 (--intensity-range)")
        self.s_star = ob.s.astype(np.float32, copy=True)
        self.desired_image = ob.image.copy()
        n = self.s_star.size
        sc = self.s_star - self.s_star.mean(dtype=np.float64)
        self._sc = sc.astype(np.float32)
        self._sc_norm = float(np.sqrt(np.dot(self._sc, self._sc)))
        self._e = np.empty(n, np.float32)
        self._ds = np.empty(n, np.float32)
        self._ds_rho = np.empty(n, np.float32)
        self._s_prev = np.empty(n, np.float32)
        self._zeros = np.zeros(n, np.float32)
        self._g_star = None
        if self.cfg.control.matrix != "current":
            gs = self.desired_gradient
            H_star = normal_equations(*gs, sensor.x, sensor.y, self._z(), self._zeros)[0]
            singular, self._cond_star = spectrum(H_star, self.cfg.stop.rcond)
            if singular:
                raise ValueError("the desired interaction matrix is singular: the desired ROI has no texture")
            self._gm = np.empty((3, n), np.float32) if self.cfg.control.matrix == "mean" else None
        self._robust = self._new_robust_law(n)
        if self.online and self.cfg.robust.intensity != "constant":
            # the estimator's samples compare two images: the same intensity model there
            sensor.estimator.set_photometric(self.cfg.robust.intensity)
        self.monitor = StopMonitor(self._stop_config(), self.cfg.control.gain)
        self._want_rho = self.cfg.task == "tracking" or self.cfg.stop.loss_correlation > 0
        self._restart()

    def _new_robust_law(self, n: int) -> RobustLaw | None:
        """The weighted / photometric law's state for this geometry (None: the paper's law)."""
        rc = self.cfg.robust
        if not rc.active:
            return None
        p = self.sensor.probe
        if self.sensor.kind == "matrix":
            shape, dy = (p.depth, p.height, p.width), p.voxel_size[1]
        else:
            shape, dy = (p.roi.height, p.roi.width), p.pixel_size[1]
        return RobustLaw(rc, n, shape, dy)

    @property
    def desired_gradient(self):
        """(gx, gy, gz) float32 (N,) ∇I at the desired frame by 3-D filters (L_s*), made once."""
        if self._g_star is None:
            self._g_star = self.sensor.reference_gradient(self._frame_star)
            self.sensor.reset()
        return self._g_star

    def _z(self):
        z = self.sensor.z
        return z if z is not None else self._zeros

    def _stop_config(self) -> StopConfig:
        """The stop tests, widened by the noise floor at the desired frame (positioning)."""
        cfg = self.cfg
        self.floors = (0.0, 0.0, 0.0)
        if not (self.sensor.noisy and cfg.noise_aware_stop):
            return cfg.stop
        sensor = self.sensor
        s2 = sensor.observe(self._frame_star, gradient=False).s.copy()
        nf = visual_error(s2, self.s_star)
        if cfg.task == "tracking":
            self.floors = (nf, 0.0, 0.0)
            return cfg.stop
        g0 = self.desired_gradient
        H0, b0 = normal_equations(*g0, sensor.x, sensor.y, self._z(), (s2 - self.s_star).astype(np.float32))
        vn = control_velocity(H0, b0, 1.0, cfg.control.law, cfg.control.mu)
        self.floors = (nf, float(np.linalg.norm(vn[:3])), float(np.linalg.norm(vn[3:])))
        if not nf > 0:
            return cfg.stop
        return dataclasses.replace(cfg.stop, visual_tol=cfg.stop.visual_tol + 1.5 * nf,
                                   linear_tol=cfg.stop.linear_tol + 2.0 * self.floors[1],
                                   angular_tol=cfg.stop.angular_tol + 2.0 * self.floors[2])

    def _restart(self) -> None:
        """A new start for the estimator: its open-loop motion, no odometry on the first step."""
        self.sensor.reset()
        self._k_open = self.k
        self._fresh = True
        self._has_prev = False
        self._n_low = 0
        self._rho_prev = 1.0
        self._carried = False   # True after a level switch that carried the gz estimate
        if getattr(self, "_trust", None) is not None:
            self._trust.reset()

    def warm_up(self, frame) -> None:
        """Run every kernel of a step once at ``frame``: numba loads (or compiles) a kernel at its
        first call, tenths of a second to seconds that must not fall inside a timed loop. The
        on-line estimator takes its no-motion and its sample paths; it is reset afterwards, and
        the servo's own state is untouched."""
        sensor = self.sensor
        sensor.reset()
        ob = sensor.observe(frame)
        if self.online:
            sensor.observe(frame, odometry=np.eye(4))
            step = np.eye(4)
            step[2, 3] = 2.0 * sensor.estimator.d0 + 1e-4   # one elevation step beyond d0: a gz sample
            sensor.observe(frame, odometry=step)
            ob = sensor.observe(frame, odometry=se3.inv(step))
        if ob.gx is not None:
            zeros = np.zeros(sensor.n_features, np.float32)
            normal_equations(ob.gx, ob.gy, ob.gz, sensor.x, sensor.y,
                             sensor.z if sensor.z is not None else zeros, zeros)
        sensor.reset()

    def reset(self) -> None:
        """Forget the run (steps, history, predictor); keep the desired image."""
        self.k = 0
        self.history.clear()
        self.feedforward = np.zeros(6)
        if self.predictor is not None:
            self.predictor.reset()
        if self.schedule is not None:
            self.schedule = self._new_schedule()
            self.sensor.set_sigma(self.schedule.sigma)
        if self._frame_star is not None:
            self.set_desired(self._frame_star)

    # -- one iteration ----------------------------------------------------------------------
    def step(self, frame, odometry=None, applied_twist=None, target_twist=None, image_time=None,
             act_time=None, probe_motion=None) -> Command:
        """One servo iteration on ``frame`` (a true image pose for a simulated sensor, an
        image (H, W) for external frames); returns the :class:`Command` for this period.

        odometry : (4, 4) measured motion of the probe since the previous frame (on-line
            estimator), ignored on the first step after a (re)start.
        applied_twist : (6,) the twist actually applied over the last period when it differs
            from the last command (force fusion, a safety clamp); the feed-forward measures the
            target twist against it.
        target_twist : (6,) external measurement of the target twist (m/s, rad/s; e.g. from a
            force sensor); its finite entries replace the image-based measurement.
        image_time, act_time, probe_motion : a delayed loop (docs/MODEL.md §12, with a
            :class:`~sonoservo.servo.kalman.DelayPredictor`): the frame's acquisition time and
            the time the command will act (s), and the probe's motion (6,) between them (probe
            frame of the image); ``applied_twist`` is then the mean probe twist since the
            previous frame. None: the untimed loop.
        """
        self._timing, self._v_fb = (image_time, act_time, probe_motion), None
        if self.s_star is None:
            raise RuntimeError("set_desired() must be called before step()")
        sensor = self.sensor
        k = self.k
        if self._carried and k - self._k_open == 1 and self._excursion > 0:
            sensor.estimator.rekey()   # at −a: the sample of the excursion spans 2a
        ob = sensor.observe(frame, odometry=None if self._fresh else odometry, gradient=self.need_gradient)
        self.observation = ob
        self._fresh = False
        s = ob.s
        e = self._e
        np.subtract(s, self.s_star, out=e)
        C = float(np.sqrt(np.dot(e, e) / e.size))
        rho = self._correlation(s) if self._want_rho else float("nan")
        j = k - self._k_open
        open_loop = self.online and not self._carried and j < _OPEN_LOOP_REPEATS * self.n_open and (
            j < self.n_open or sensor.estimator.n_samples == 0)
        v, cond, sat = None, float("nan"), False
        if applied_twist is not None and self._has_prev:
            self._v_prev = np.asarray(applied_twist, float)
        reason = self.monitor.check_safety(ob.outside)
        message = self.monitor.message if reason is not None else ""
        if reason is None and not math.isfinite(C):
            reason, message = StopReason.DIVERGED, "non-finite visual error"
        if reason is None and open_loop:
            v = open_loop_init_twist(j % self.n_open, sensor.cfg)
        elif reason is None:
            v, reason, message, cond, sat = self._law(ob, e, target_twist)
            if self._carried and v is not None and j < EXCURSION_STEPS and self._excursion > 0:
                v = v + np.array([0.0, 0.0, switch_excursion(j, self._excursion, self.cfg.period), 0, 0, 0])
        rl = self._robust
        Cs = rl.compensated_error(e, rl.last) if (rl is not None and v is not None and not open_loop) else C
        if reason is None and not open_loop:
            reason, message = self._closed_loop_stops(k, Cs, rho, v)
            if reason is None and self._n_low > 1 and self.cfg.stop.loss_hold and rho <= self._rho_prev + \
                    self.cfg.stop.loss_hold_rise:
                v = np.zeros(6)   # ρ low and not rising: hold rather than servo on a wrong image
        self._rho_prev = rho
        if reason is None and open_loop and k + 1 >= self.cfg.stop.max_iter:
            reason = StopReason.ITERATION_LIMIT
            message = f"iteration limit {self.cfg.stop.max_iter} reached during the open-loop start"
        sigma = sensor.sigma
        switched = False
        if self.schedule is not None and not open_loop and reason in (None, StopReason.CONVERGED,
                                                                     StopReason.STALLED,
                                                                     StopReason.ITERATION_LIMIT):
            switched = self._schedule(Cs, reason)
            if switched and reason != StopReason.ITERATION_LIMIT:
                reason, message = None, ""
        if reason is not None or v is None:
            v = np.zeros(6)
        if self.predictor is not None:   # the feed-forward's next measurement compares with s
            np.copyto(self._s_prev, s)
            self._rev_prev = sensor.revision
            self._t_prev = image_time
        self._has_prev = True
        self._v_prev = v
        cmd = Command(v, reason, message, C, rho, cond, sigma, ob.outside, bool(open_loop), bool(sat),
                      self.feedforward.copy() if (self.predictor is not None and not open_loop
                                                  and reason is None) else _ZERO6, k, switched, Cs,
                      1.0 if rl is None else rl.usable, tuple(rl.theta) if rl is not None else ())
        self.history.append(cmd)
        self.k = k + 1
        return cmd

    def _correlation(self, s) -> float:
        """Zero-mean normalised cross-correlation ρ between s and s* (1 at the target)."""
        d = self._ds_rho
        np.subtract(s, np.float32(s.mean(dtype=np.float64)), out=d)   # centred: no cancellation
        var_s = float(np.dot(d, d))
        return float(np.dot(d, self._sc)) / (math.sqrt(max(var_s, 1e-30)) * self._sc_norm + 1e-30)

    def _gradient_for_law(self, ob):
        """(gx, gy, gz) of L̂: the current ∇I, ∇I* or their mean."""
        m = self.cfg.control.matrix
        if m == "current":
            return ob.gx, ob.gy, ob.gz
        gs = self._g_star
        if m == "desired":
            return gs
        gm = self._gm
        np.add(ob.gx, gs[0], out=gm[0])
        np.add(ob.gy, gs[1], out=gm[1])
        np.add(ob.gz, gs[2], out=gm[2])
        gm *= 0.5
        return gm[0], gm[1], gm[2]

    def _law(self, ob, e, target_twist):
        """(v, reason, message, condition, saturated) of the law with the optional weights,
        intensity model and feed-forward."""
        cc = self.cfg.control
        sensor = self.sensor
        gL = self._gradient_for_law(ob)
        H, b = self._H, self._b
        rl = self._robust
        if rl is not None:
            return self._robust_law(rl, ob, e, gL, target_twist)
        normal_equations(*gL, sensor.x, sensor.y, self._z(), e, H, b)
        Hc, bc = H, b    # the law's: the grey levels', or their moments' at a coarse level (§6.6)
        if self._moments is not None and self._coarse_level():
            Hc, bc = self._moments.normal_equations(*gL, sensor.x, sensor.y, self._z(), e)
            singular, cond = spectrum(Hc, self.cfg.stop.rcond)
            if singular:
                return None, StopReason.SINGULAR, "the moments' L̂ᵀL̂ is singular (no image gradient in the ROI)", cond, False
        elif cc.matrix == "desired":
            cond = self._cond_star
        else:
            singular, cond = spectrum(H, self.cfg.stop.rcond)
            if singular:
                return None, StopReason.SINGULAR, "L̂ᵀL̂ is singular (no image gradient in the ROI)", cond, False
        if self._descent_level():   # the coarse levels' steepest descent (docs/MODEL.md §5.7)
            v = descent_velocity(Hc, bc, cc.gain * cc.descent_gain)
        else:
            v = (control_velocity(Hc, bc, cc.gain, cc.law, cc.mu) if self._trust is None else   # §1d
                 self._trust.law(H, b, e, sensor.revision, self._v_prev if self._has_prev else None, self.floors[0]))
        if self.predictor is not None:
            v = v + self._predict(gL, H, target_twist, v_fb=v)
        v, sat = saturate(v, cc.max_linear_speed, cc.max_angular_speed)
        return v, None, "", cond, sat

    def _descent_level(self) -> bool:
        """Whether this level's law is the steepest descent: ``coarse_law`` "descent", a level
        coarser than the schedule's finest σ, at or above ``descent_sigma``, whose visual error
        is still above ``descent_until`` × its first (docs/MODEL.md §5.7)."""
        cc = self.cfg.control
        if cc.coarse_law != "descent" or self.schedule is None:
            return False
        return (self._coarse_level()
                and (cc.descent_sigma is None or self.sensor.sigma >= cc.descent_sigma - 1e-12)
                and self.schedule.level_progress > cc.descent_until)

    def _coarse_level(self) -> bool:
        """Whether the sensor's σ is coarser than the schedule's finest (the moments' and the
        descent's levels, §6.6 and §5.7)."""
        return self.sensor.sigma > self.sensor.cfg.smoothing[-1] + 1e-12

    def _robust_law(self, rl, ob, e, gL, target_twist):
        """The law on √w-scaled rows, with the photometric parameters eliminated
        (docs/MODEL.md §11); stops when too little of the ROI is usable."""
        cc = self.cfg.control
        sensor = self.sensor
        H, b = self._H, self._b
        w = rl.prepare(ob.s, e, ob.s, sensor.y, sensor.sigma)
        rc = self.cfg.robust
        if rc.min_usable > 0 and rl.usable < rc.min_usable:
            return None, StopReason.UNUSABLE_IMAGE, rl.unusable_message(), float("nan"), False
        ew = e
        if w is not None:
            *gL, ew = rl.scaled(*gL, e, w)
        normal_equations(*gL, sensor.x, sensor.y, self._z(), ew, H, b)
        Hw = H
        if rl.m:
            H, b, _ = rl.reduce(H, b, gL, sensor.x, sensor.y, self._z(), ew, w)
        singular, cond = spectrum(H, self.cfg.stop.rcond)
        if singular:
            return None, StopReason.SINGULAR, ("the weighted L̂ᵀL̂ is singular (no usable image gradient "
                                               "in the ROI)"), cond, False
        if rl.m:
            rl.estimate_theta(scaled_solve(H, b))
        v = control_velocity(H, b, cc.gain, cc.law, cc.mu)
        if self.predictor is not None:
            v = v + self._predict(gL, Hw, target_twist, rl._sw if w is not None else None, v_fb=v)
        v, sat = saturate(v, cc.max_linear_speed, cc.max_angular_speed)
        return v, None, "", cond, sat

    def _predict(self, gL, H, target_twist, sw=None, v_fb=None) -> np.ndarray:
        """The predicted target twist: measured as v_meas = v_applied − (L̂ᵀL̂)⁻¹L̂ᵀ(s_k − s_k−1)/dt
        (docs/MODEL.md §7), filtered by the predictor. A timed step (``image_time``) measures over
        the frames' own interval and adds the delay correction (:meth:`_predict_timed`)."""
        t_img = getattr(self, "_timing", (None,))[0]
        if t_img is not None and hasattr(self.predictor, "terms"):
            return self._predict_timed(gL, H, target_twist, sw, v_fb)
        if self._has_prev:
            vm = self._measured_target_twist(gL, H, target_twist, sw, self.cfg.period)
            self.feedforward = np.asarray(self.predictor.update(vm), float)
        return self.feedforward

    def _measured_target_twist(self, gL, H, target_twist, sw, dt) -> np.ndarray:
        """v_meas over the last interval dt (NaN where the ROI moved), external entries first."""
        sensor = self.sensor
        if self._rev_prev == sensor.revision and dt > 0:
            np.subtract(self.observation.s, self._s_prev, out=self._ds)
            if sw is not None:
                self._ds *= sw
            normal_equations(*gL, sensor.x, sensor.y, self._z(), self._ds, self._H2, self._b2)
            vm = target_velocity_from_normal_equations(H, self._b2, dt, self._v_prev)
        else:
            vm = np.full(6, np.nan)
        if target_twist is not None:
            tt = np.asarray(target_twist, float)
            vm = np.where(np.isfinite(tt), tt, vm)
        return vm

    def _predict_timed(self, gL, H, target_twist, sw, v_fb) -> np.ndarray:
        """The delayed loop (docs/MODEL.md §12): the filter measures over the frames' interval, then
        v̂_target at the time the command acts plus the correction −λ(Δp − τ v̂) are returned."""
        pr, (t_img, t_act, dp) = self.predictor, self._timing
        t_prev = getattr(self, "_t_prev", None)
        if pr.measures and self._has_prev and t_prev is not None:
            pr.measure(t_prev, t_img, self._measured_target_twist(gL, H, target_twist, sw, t_img - t_prev))
        self._v_fb, self._t_img_last = v_fb, t_img   # the feedback part, for hold()
        return self._timed_terms(t_act if t_act is not None else t_img, dp)

    def _timed_terms(self, t_act, dp) -> np.ndarray:
        ff, corr = self.predictor.terms(self._t_img_last, t_act, dp, self.cfg.control.gain)
        self.feedforward, self.delay_correction = np.asarray(ff, float), np.asarray(corr, float)
        return self.feedforward + self.delay_correction

    def hold(self, act_time, probe_motion):
        """A tick without a new frame (docs/MODEL.md §12): the last image's feedback with the
        prediction brought to ``act_time`` and the probe motion (6,) since that image; returns
        (twist, saturated), or None without a closed-loop last step (the caller holds its twist)."""
        if getattr(self, "_v_fb", None) is None or not hasattr(self.predictor, "terms"):
            return None
        cc = self.cfg.control
        return saturate(self._v_fb + self._timed_terms(act_time, probe_motion), cc.max_linear_speed,
                        cc.max_angular_speed)

    def hand_over(self, image_time: float) -> bool:
        """Give the first timed step the acquisition time (s) of the last untimed frame (the
        on-line estimator's open-loop start), so that it measures the target twist over the
        interval since that frame (docs/MODEL.md §12.3). Returns whether it was taken (False:
        the servo already has a frame time, or has no previous frame)."""
        if self._has_prev and getattr(self, "_t_prev", None) is None:
            self._t_prev = float(image_time)
            return True
        return False

    def _closed_loop_stops(self, k, C, rho, v) -> tuple[StopReason | None, str]:
        """The task's stop tests after a closed-loop step: (reason or None, message)."""
        st = self.cfg.stop
        if self.cfg.task == "tracking":   # (positioning: the monitor's update tests the same)
            if not np.all(np.isfinite(v)):
                return StopReason.DIVERGED, "non-finite twist"
            if st.loss_correlation > 0:
                self._n_low = self._n_low + 1 if rho < st.loss_correlation else 0
                if self._n_low >= st.loss_patience:
                    return StopReason.TARGET_LOST, (f"image correlation to the desired one ρ = {rho:.2f} stayed "
                                                    f"below {st.loss_correlation} for {st.loss_patience} "
                                                    f"iterations (visual error {C:.1f} grey levels)")
            if k + 1 >= st.max_iter:
                return StopReason.ITERATION_LIMIT, f"iteration limit {st.max_iter} reached"
            return None, ""
        reason = self.monitor.update(k, C, v)
        return reason, (self.monitor.message if reason is not None else "")

    def _schedule(self, C, reason) -> bool:
        """Advance the coarse-to-fine schedule; on a switch re-measure the desired image and carry
        the on-line gz across (``FeatureConfig.c2f_online``): the excursion that gives it a sample
        at the new σ only when the coarse level had not converged (docs/METHOD.md §1c: from a
        converged level it only adds a to the error to take back)."""
        sch = self.schedule
        switched = sch.update(C)
        if not switched and reason in (StopReason.CONVERGED, StopReason.STALLED):
            switched = sch.advance(C if reason == StopReason.STALLED else None)   # the coarse task ended
        if switched:
            est = self.sensor.estimator if self.online else None
            carry = (est.carried_state() if est is not None and self.sensor.cfg.c2f_online == "carry"
                     else None)
            k, roi = self.k, (self.sensor.probe.roi if carry is not None else None)
            self.sensor.set_sigma(sch.sigma)
            self.k = k + 1             # the estimator's restart counts from the next step
            self.set_desired(self._frame_star)
            self.k = k
            if carry is not None:      # the gz learnt at the old σ (and ROI, §1d), rescaled; the law stays closed
                est = self.sensor.estimator
                est.adopt(carry_map(carry[0], roi, self.sensor.probe.roi), carry[1])
                a = self.sensor.cfg.c2f_excursion
                a = 0.0 if reason == StopReason.CONVERGED else (0.6 * est.d0 if a is None else a)
                self._carried, self._excursion = True, a
        return switched


_ZERO6 = np.zeros(6)
_ZERO6.flags.writeable = False
