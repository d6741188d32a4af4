"""Re-acquisition of a lost target during tracking (issue 12 item 3; docs/GLOBAL.md §7).

When the intensity servo reports ``TARGET_LOST`` (its correlation test) and the tracking task
has a :class:`ReacquireConfig`, the run does not stop: the loop hands each control period to a
:class:`Reacquirer` until the target is found again, then resets the intensity servo (its
Kalman predictor, its on-line estimator, its loss counter) and tracking resumes. Time goes on
during the re-acquisition: the volume keeps moving, every period is a trace row.

Two global stages (docs/GLOBAL.md §3), both moving the free-flying probe under pose control
(``v = λ log(T⁻¹ T_goal)`` saturated to ``max_speed``, in the end-effector frame, so only the
robot's relative motion is used):

- **prior volume** (``prior``): the current image is registered in the prior
  (:class:`~sonoservo.servo.registration.SliceRegistration`), the desired image once at the
  start of the run; the probe moves by ``ΔT = T̂_prior_cur⁻¹ · T̂_prior_des`` (the tissue moved,
  not the prior: the relative pose is what the probe must move by). The probe holds still for
  ``latency`` s while the registration runs (None: the measured compute time). Up to
  ``attempts`` registrations, each from the pose and time the previous move ended;
- **search** (``prior`` None): the bounded search of
  :func:`~sonoservo.tasks.global_stage.bounded_search` (an elevation sweep, a raster of tilts,
  a finer sweep about the pose at the loss), but executed: the probe visits each pose at the
  search ``speed``, its image is taken there and then (the tissue moving), and the probe goes
  to the best one. One attempt.

The tissue keeps moving: every goal (and the hold during a registration, and the search's poses)
is carried along by a prediction of the target's twist (``predict``): the twists the tracking
applied before the loss (following the tissue, they are its twist at the probe), held or
extrapolated; from the second registration on, the twist between the last two registered target
poses (``registration_velocity``).

Hand-over check: the masked NCC of the full image at the pose reached (at that time) with the
desired image must exceed both ``min_ncc`` and the NCC of the image at the loss, or the ROI's
correlation ρ with the desired ROI (the servo's loss test) be back at ``loss_correlation``; else another
attempt, or the run stops with ``TARGET_LOST`` and a message saying why. A goal outside the
safety box (``box``: translation, rotation of the probe pose relative to its pose at t = 0)
stops the run with ``WORKSPACE`` before the probe moves. At most ``max_reacquisitions`` per run.

``lost_intervals`` ([start_s, end_s]): from the first iteration of the low-correlation run that
fired the loss (t_detect − (loss_patience − 1)·period) to the hand-over. The verdict of a run that
lasts its duration (:func:`verdict`) leaves these intervals out, and the ``settle`` s after each
hand-over (the intensity law's convergence from the hand-over error).
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field

import numpy as np

from sonoservo import se3
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import saturate
from sonoservo.servo.registration import RegistrationConfig, SliceRegistration, batch_ncc
from sonoservo.servo.stops import StopReason
from sonoservo.tasks.global_stage import SearchConfig
from sonoservo.tasks.results import _COL

__all__ = ["ReacquireConfig", "Reacquirer", "verdict", "interval_errors", "reacquire_tick",
           "result_fields"]


@dataclass
class ReacquireConfig:
    """Re-acquisition of a lost target during tracking (SI units: m, rad, s; module docstring).

    prior : the prior :class:`~sonoservo.imaging.volume.Volume` of the region (e.g. from
        ``sonoservo sweep``), or None for the bounded search (``search``).
    registration : the registration's settings (prior); search : the search's limits and speed.
    max_reacquisitions : re-acquisitions allowed per run (≥ 1); attempts : registrations per
        re-acquisition (prior, ≥ 1).
    latency : s the probe holds still per registration (None: the measured compute time).
    min_ncc : the hand-over check's floor on the masked NCC of the full image, in [0, 1).
    gain : 1/s, the pose servo's λ (at most 1/period); max_speed : (m/s, rad/s) its twist bounds;
    tol : (m, rad) a move ends within this of its goal; max_move_time : s per move.
    box : (m, rad) the safety box: the probe pose stays within this translation and rotation of its
        pose at t = 0.
    settle : s after the hand-over left out of the "after" errors (:func:`interval_errors`).
    predict : the tissue motion during the re-acquisition, from the twists the tracking applied before
        the loss (following the tissue, they are its twist at the probe): 'none' (the tissue is
        assumed still), 'velocity' (the last twist, held) or 'acceleration' (plus its rate of change
        over the last ``history`` s, applied for ``horizon`` s, the twist then held). The goals, the
        hold and the search poses move with it. registration_velocity : from the second registration
        of a re-acquisition on, the prediction is the twist between the last two registered target
        poses (the probe's own motion between them from its encoders).

    >>> ReacquireConfig(max_reacquisitions=2).max_reacquisitions
    2
    """

    prior: Volume | None = None
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    search: SearchConfig = field(default_factory=SearchConfig)
    max_reacquisitions: int = 3
    attempts: int = 4
    latency: float | None = None
    min_ncc: float = 0.2
    gain: float = 10.0
    max_speed: tuple = (0.1, float(np.deg2rad(60.0)))
    tol: tuple = (0.2e-3, float(np.deg2rad(0.2)))
    max_move_time: float = 5.0
    box: tuple = (0.08, float(np.deg2rad(45.0)))
    settle: float = 1.0
    predict: str = "acceleration"
    history: float = 0.2
    horizon: float = 1.0
    registration_velocity: bool = True

    def __post_init__(self):
        if self.prior is not None and not isinstance(self.prior, Volume):
            raise ValueError(f"prior must be a Volume or None (the search), got {type(self.prior).__name__}")
        for name in ("max_reacquisitions", "attempts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer ≥ 1, got {v!r}")
        if self.latency is not None and not (np.isfinite(self.latency) and self.latency >= 0):
            raise ValueError(f"latency must be ≥ 0 s or None (the measured compute time), got {self.latency!r}")
        if not (np.isfinite(self.min_ncc) and 0 <= self.min_ncc < 1):
            raise ValueError(f"min_ncc must be in [0, 1), got {self.min_ncc!r}")
        for name in ("gain", "max_move_time"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.predict not in ("none", "velocity", "acceleration"):
            raise ValueError(f"predict must be 'none', 'velocity' or 'acceleration', got {self.predict!r}")
        for name in ("history", "horizon"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0 s, got {getattr(self, name)!r}")
        if not (np.isfinite(self.settle) and self.settle >= 0):
            raise ValueError(f"settle must be ≥ 0 s, got {self.settle!r}")
        for name in ("max_speed", "tol", "box"):
            v = np.asarray(getattr(self, name), float)
            if v.shape != (2,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"{name} must be (translation m, rotation rad) > 0, got {getattr(self, name)!r}")
            setattr(self, name, (float(v[0]), float(v[1])))

    @property
    def stage(self) -> str:
        """'prior volume' or 'search'."""
        return "prior volume" if self.prior is not None else "search"

    def summary(self) -> dict:
        """JSON-ready settings (mm, deg, s)."""
        d = np.rad2deg(1.0)
        return {"stage": self.stage, "max_reacquisitions": self.max_reacquisitions, "attempts": self.attempts,
                "latency_s": self.latency, "min_ncc": self.min_ncc, "gain": self.gain, "predict": self.predict,
                "max_speed": [self.max_speed[0] * 1e3, self.max_speed[1] * d],
                "box": [self.box[0] * 1e3, self.box[1] * d]}


@dataclass
class _Tick:
    """What the trace records of a re-acquisition period (the fields of a servo command it uses)."""

    visual_error: float
    correlation: float
    outside: float
    feedforward: np.ndarray = field(default_factory=lambda: np.zeros(6))
    saturated: bool = False
    usable: float = 1.0

    @property
    def compensated_error(self) -> float:
        return self.visual_error


class _Failed(Exception):
    """The re-acquisition failed: (reason, message)."""

    def __init__(self, reason: StopReason, message: str):
        super().__init__(message)
        self.reason, self.message = reason, message


def _mm_deg(T) -> list:
    return [round(float(x), 3) for x in se3.mm_deg_from_pose(T)]


def _pose_norms(T) -> tuple[float, float]:
    e = se3.log_pose(T)
    return float(np.linalg.norm(T[:3, 3])), float(np.linalg.norm(e[3:]))


class Reacquirer:
    """The re-acquisition state of one tracking run (module docstring).

    volume : the rendering volume (what the scanner sees); probe : the 2-D probe; T_des : (4, 4)
    the desired image pose in the volume frame; T_ee0 : (4, 4) the probe pose at t = 0 (world, the
    centre of the safety box); period : s; loss_patience, loss_correlation : the servo's loss test.

    Use: :meth:`begin` when the servo reports the loss, then :meth:`tick` once per period while
    :attr:`active`; :meth:`summary` for result.json. (Built by the tracking task; example in
    :func:`~sonoservo.tasks.tracking.run_tracking`'s ``reacquire`` and tests/test_reacquire.py.)
    """

    def __init__(self, cfg: ReacquireConfig, volume: Volume, probe, T_des, T_ee0, period: float,
                 loss_patience: int, loss_correlation: float = 0.5):
        self.cfg, self.volume, self.probe, self.dt = cfg, volume, probe, float(period)
        self.loss_correlation, self._rho = float(loss_correlation), float("nan")
        self.T_ee0 = np.asarray(T_ee0, float).copy()
        self.patience = int(loss_patience)
        self._frames = probe.frames(full=True)
        self.T_des = np.asarray(T_des, float)
        self.desired = self._image(self.T_des)
        self._mask = self.desired > 0
        self.reg = self.T_prior_des = None
        if cfg.prior is not None:   # the desired image, registered once before the run
            self.reg = SliceRegistration(cfg.prior, cfg.registration)
            self.T_prior_des = self.reg.register(self.desired, probe.pixel_size).pose
        self.events: list[dict] = []
        self.intervals: list[list[float]] = []
        self.active = False
        self._gen = self._S = None
        self._hist = collections.deque(maxlen=self.patience + int(round(cfg.history / period)) + 3)
        self._v0 = self._a0 = np.zeros(6)
        self._t0 = self._tS = 0.0
        self.t = self.T_ee = self.T_img = None

    @classmethod
    def of_task(cls, cfg, volume: Volume, probe, T_des, T_ee0) -> "Reacquirer | None":
        """The re-acquisition of a :class:`~sonoservo.tasks.tracking.TrackingConfig` ``cfg`` (None
        without ``cfg.reacquire``)."""
        if cfg.reacquire is None:
            return None
        return cls(cfg.reacquire, volume, probe, T_des, T_ee0, cfg.period, cfg.loss_patience, cfg.loss_correlation)

    def _image(self, T_img) -> np.ndarray:
        return render_frames(self.volume, T_img, self._frames).images[0].copy()

    def _ncc(self, T_img) -> float:
        return float(batch_ncc(self._image(T_img)[None], self.desired, self._mask)[0])

    # -- the loop's hooks -------------------------------------------------------------------
    def begin(self, t: float, T_ee, T_img) -> tuple[StopReason | None, str]:
        """The servo lost the target at ``t`` (s): start a re-acquisition, (None, '') — or refuse one
        beyond ``max_reacquisitions``: (TARGET_LOST, why)."""
        n = len(self.events)
        if n >= self.cfg.max_reacquisitions:
            return StopReason.TARGET_LOST, (f"re-acquisition not tried: {n} re-acquisitions already "
                                            f"(max_reacquisitions {self.cfg.max_reacquisitions})")
        start = max(0.0, t - (self.patience - 1) * self.dt)
        self.t, self.T_ee, self.T_img = t, np.asarray(T_ee, float), np.asarray(T_img, float)
        self._prediction(start)
        ev = {"detected_s": round(t, 4), "start_s": round(start, 4), "end_s": None, "stage": self.cfg.stage,
              "ncc_at_loss": round(self._ncc(self.T_img), 4), "attempts": [], "outcome": "running",
              "predicted_twist": [round(float(x), 4) for x in se3.mm_deg_from_vector(self._v0)],
              "predicted_acceleration": [round(float(x), 4) for x in se3.mm_deg_from_vector(self._a0)]}
        self.events.append(ev)
        self._gen = self._prior(ev) if self.cfg.prior is not None else self._search(ev)
        self.active = True
        return None, ""

    def tick(self, t: float, T_ee, T_img, sensor, s_star) -> tuple[_Tick, np.ndarray, StopReason | None, str, bool]:
        """One period at ``t`` (s) with the probe at ``T_ee`` (world) and the image at ``T_img`` (volume
        frame): (trace record, twist (6,) m/s rad/s, stop reason or None, message, resumed). ``resumed``:
        the target is re-acquired, the servo must be reset and tracking goes on next period."""
        self.t, self.T_ee, self.T_img = t, np.asarray(T_ee, float), np.asarray(T_img, float)
        self._advance()
        ob = sensor.observe(T_img, gradient=False)
        e = ob.s.astype(np.float64) - s_star
        sc = ob.s - ob.s.mean(dtype=np.float64)
        ss = s_star - s_star.mean(dtype=np.float64)
        den = math.sqrt(float(np.dot(sc, sc)) * float(np.dot(ss, ss)))
        rec = _Tick(float(np.sqrt(np.mean(e * e))), float(np.dot(sc, ss) / den) if den > 0 else 0.0, ob.outside)
        self._rho = rec.correlation
        ev = self.events[-1]
        try:
            v = next(self._gen)
        except StopIteration:      # re-acquired: hand over to the intensity servo
            self.active = False
            ev["end_s"], ev["outcome"] = round(t, 4), "re-acquired"
            self.intervals.append([ev["start_s"], ev["end_s"]])
            return rec, np.zeros(6), None, "", True
        except _Failed as f:
            self.active = False
            ev["end_s"], ev["outcome"], ev["message"] = round(t, 4), "failed", f.message
            return rec, np.zeros(6), f.reason, f"the target was lost and its re-acquisition failed: {f.message}", False
        rec.saturated = bool(getattr(self, "_sat", False))
        return rec, v, None, "", False

    @property
    def excluded(self) -> list[list[float]]:
        """The lost intervals with the ``settle`` s after each hand-over: what :func:`verdict` leaves out."""
        return [[a, b + self.cfg.settle] for a, b in self.intervals]

    def unfinished(self) -> str | None:
        """The message of a run that ended during a re-acquisition (None if none was under way)."""
        if not self.active:
            return None
        self.active = False
        ev = self.events[-1]
        ev["outcome"] = "unfinished"
        return f"the target was lost at t = {ev['detected_s']:.2f} s and the run ended during its re-acquisition"

    # -- the predicted tissue motion ----------------------------------------------------------
    def note(self, t: float, twist) -> None:
        """The twist (6,) the tracking applied at ``t`` (s): following the tissue, it is the tissue's
        twist at the probe; the last ones before a loss predict the motion during the re-acquisition."""
        self._hist.append((float(t), np.asarray(twist, float).copy()))

    def _prediction(self, start: float) -> None:
        """v̂(t) = v0 + a0 (t − t0) from the twists applied before ``start`` (``predict``)."""
        good = [(t, v) for t, v in self._hist if t < start - 1e-9]
        self._v0, self._a0, self._t0 = np.zeros(6), np.zeros(6), start
        if self.cfg.predict == "none" or not good:
            return
        self._t0, self._v0 = good[-1]
        old = [(t, v) for t, v in good if t <= self._t0 - self.cfg.history + 1e-9]
        if self.cfg.predict == "acceleration" and old:
            t1, v1 = old[-1]
            self._a0 = (self._v0 - v1) / (self._t0 - t1)

    def _vhat(self, t: float) -> np.ndarray:
        return self._v0 + self._a0 * min(t - self._t0, self.cfg.horizon)

    def _anchor(self) -> None:
        """The tissue frame S at the probe's current pose, carried along by the predicted twist."""
        self._S, self._tS = self.T_ee.copy(), self.t

    def _advance(self) -> None:
        if self._S is not None and self.t > self._tS:
            self._S = self._S @ se3.exp_twist((self.t - self._tS) * self._vhat(self._tS))
            self._tS = self.t

    # -- the stages (generators: one yielded twist per period) ------------------------------
    def _check_box(self, rel, what: str) -> None:
        tn, rn = _pose_norms(se3.inv(self.T_ee0) @ self._S @ rel)
        if tn > self.cfg.box[0] or rn > self.cfg.box[1]:
            raise _Failed(StopReason.WORKSPACE,
                          f"{what} is {tn * 1e3:.1f} mm, {np.rad2deg(rn):.1f}° from the probe's pose at t = 0, "
                          f"outside the safety box ({self.cfg.box[0] * 1e3:g} mm, {np.rad2deg(self.cfg.box[1]):g}°, "
                          f"--reacquire-box); the probe was not moved there")

    def _twist_to(self, rel, gain, speed):
        """Pose-servo twist towards ``S · rel`` (moving with the predicted tissue) and its error (6,)."""
        E = se3.inv(self.T_ee) @ self._S @ rel
        e = se3.log_pose(E)
        ff = se3.adjoint(E) @ (se3.adjoint(se3.inv(rel)) @ self._vhat(self.t))   # the goal's own twist
        v, self._sat = saturate(min(gain, 1.0 / self.dt) * e + ff, *speed)
        return v, e

    def _move(self, rel, speed, gain):
        """Pose servo to ``S · rel``: yields twists; returns whether it got within tol."""
        tol_t, tol_r = self.cfg.tol
        t0 = self.t
        while True:
            v, e = self._twist_to(rel, gain, speed)
            if np.linalg.norm(e[:3]) < tol_t and np.linalg.norm(e[3:]) < tol_r:
                return True
            if self.t - t0 >= self.cfg.max_move_time:
                return False
            yield v

    def _hold(self, seconds: float, rel):
        """Stay with the predicted tissue (at S · rel) for ``seconds``."""
        for _ in range(int(math.ceil(seconds / self.dt - 1e-9))):
            yield self._twist_to(rel, self.cfg.gain, self.cfg.max_speed)[0]

    def _handover(self, ev, att) -> bool:
        ncc = self._ncc(self.T_img)
        att["ncc_reached"] = round(ncc, 4)
        att["roi_correlation"] = round(self._rho, 4)
        att["handover_error_mm_deg"] = _mm_deg(se3.inv(self.T_des) @ self.T_img)   # simulation's truth
        return ncc > max(self.cfg.min_ncc, ev["ncc_at_loss"]) or self._rho >= self.loss_correlation

    def _prior(self, ev):
        cfg = self.cfg
        prev = None
        for i in range(cfg.attempts):
            t0 = time.perf_counter()
            cur = self.reg.register(self._image(self.T_img), self.probe.pixel_size)
            compute = time.perf_counter() - t0
            move = se3.inv(cur.pose) @ self.T_prior_des
            G = self.T_ee @ move    # the target frame (world) when the image was taken
            if prev is not None and cfg.registration_velocity:   # two registrations: the target's own twist
                self._v0, self._a0, self._t0 = se3.log_pose(se3.inv(prev[1]) @ G) / (self.t - prev[0]), 0.0, self.t
            prev = (self.t, G)
            self._S, self._tS = G, self.t   # the goal, carried along by the prediction
            att = {"t_s": round(self.t, 4), "score": round(float(cur.score), 4), "compute_time_s": round(compute, 3),
                   "move_mm_deg": _mm_deg(move),   # and its error against the simulation's truth:
                   "registration_error_mm_deg": _mm_deg(se3.inv(se3.inv(self.T_img) @ self.T_des) @ move)}
            ev["attempts"].append(att)
            self._check_box(np.eye(4), f"the registration's goal (attempt {i + 1})")
            yield from self._hold(compute if cfg.latency is None else cfg.latency, se3.inv(move))
            t_move = self.t
            att["reached"] = yield from self._move(np.eye(4), cfg.max_speed, cfg.gain)
            att["motion_time_s"] = round(self.t - t_move, 4)
            if self._handover(ev, att):
                return
        raise _Failed(StopReason.TARGET_LOST,
                      f"after {cfg.attempts} registration(s) in the prior volume the image matches the desired one "
                      f"with NCC {ev['attempts'][-1]['ncc_reached']:.2f}, not above max(min_ncc {cfg.min_ncc:g}, "
                      f"the NCC at the loss {ev['ncc_at_loss']:.2f})")

    def _visit(self, poses, speed, scores):
        """Go through ``poses`` (relative to S) at ``speed``, take the image at each (at its time)."""
        for P in poses:
            yield from self._move(P, speed, 1.0 / self.dt)
            scores.append(self._ncc(self.T_img))

    def _search(self, ev):
        sc = self.cfg.search
        speed = tuple(float(x) for x in sc.speed)
        self._anchor()
        nz = int(np.floor(sc.z_range / sc.z_step + 1e-9))
        zs = np.arange(-nz, nz + 1) * sc.z_step
        na = int(np.floor(sc.tilt_range / sc.tilt_step + 1e-9))
        a = np.arange(-na, na + 1) * sc.tilt_step
        t_start = self.t
        best, best_score = np.eye(4), -np.inf
        tilts = [(rx, ry) for j, rx in enumerate(a) for ry in (a if j % 2 == 0 else a[::-1])]   # a raster
        for make in (lambda B: [B @ se3.pose_from_vector([0, 0, z, 0, 0, 0]) for z in zs],
                     lambda B: [B @ se3.pose_from_vector([0, 0, 0, rx, ry, 0]) for rx, ry in tilts],
                     lambda B: [B @ se3.pose_from_vector([0, 0, z, 0, 0, 0]) for z in zs / 4]):
            poses, scores = make(best), []
            for P in poses:
                self._check_box(P, "a pose of the search")
            yield from self._visit(poses, speed, scores)
            k = int(np.argmax(scores))
            if scores[k] > best_score:
                best, best_score = poses[k], scores[k]
        att = {"t_s": round(t_start, 4), "score": round(float(best_score), 4),
               "move_mm_deg": [round(float(x), 3) for x in se3.mm_deg_from_pose(best)]}
        ev["attempts"].append(att)
        t_move = self.t
        att["reached"] = yield from self._move(best, speed, self.cfg.gain)
        att["motion_time_s"] = round(self.t - t_start, 4)
        att["return_time_s"] = round(self.t - t_move, 4)
        if not self._handover(ev, att):
            raise _Failed(StopReason.TARGET_LOST,
                          f"the search's best image (NCC {best_score:.2f} when taken) matches the desired one with "
                          f"NCC {att['ncc_reached']:.2f} at t = {self.t:.2f} s, not above max(min_ncc "
                          f"{self.cfg.min_ncc:g}, the NCC at the loss {ev['ncc_at_loss']:.2f}); the search took "
                          f"{self.t - t_start:.1f} s")

    def summary(self) -> dict:
        """result.json's re-acquisition fields: the settings and every re-acquisition (mm, deg, s)."""
        return {"reacquire": self.cfg.summary(), "reacquisitions": self.events}


def reacquire_tick(run, t: float, T_ee, T_img):
    """One re-acquisition period of a tracking run (``run``: the task's state, its ``reacq``, ``carrier``,
    ``servo``, ``sensor``): (record, twist (6,), reason, message, new T_ee (4, 4), seconds). On the
    hand-over the intensity servo is reset (Kalman filter, on-line estimator, loss count)."""
    t0 = time.perf_counter()
    rec, v, reason, message, resumed = run.reacq.tick(t, T_ee, T_img, run.sensor, run.servo.s_star)
    T_ee = run.carrier.step(v, run.cfg.period)
    run.v_prev = v
    if resumed:
        run.servo.reset()
        run.M_prev = None
    return rec, v, reason, message, T_ee, time.perf_counter() - t0


def result_fields(reacq: "Reacquirer | None", rows, settle_time: float) -> dict:
    """result.json's fields: ``lost_intervals`` (always; [] without re-acquisition) and, with a
    :class:`Reacquirer`, its :meth:`~Reacquirer.summary` and ``reacquired_errors``
    (:func:`interval_errors` from ``settle_time`` s, the trace ``rows``)."""
    if reacq is None:
        return {"lost_intervals": []}
    return {"lost_intervals": reacq.intervals, **reacq.summary(),
            "reacquired_errors": interval_errors(rows, reacq.intervals, reacq.cfg.settle, settle_time)}


def verdict(cfg, rows, reason, message, t_lost, intervals=()):
    """A run that lasted its duration tracked only if its pose error stayed within ``cfg.lost_error``
    over the tracking phase (rows within the ``intervals`` [start_s, end_s] of a re-acquired loss left
    out) and, with the loss test on, the last correlation ρ is ≥ ``cfg.loss_correlation``; otherwise
    TARGET_LOST at the first time the error was too large (or the end). ``rows`` (n, columns) the
    tracking trace. Returns (reason, message, t_lost)."""
    tr = rows[rows[:, _COL["phase"]] == 1]
    times = tr[:, _COL["time_s"]]
    keep = np.ones(len(tr), bool)
    for a, b in intervals:
        keep &= ~((times >= a - 1e-9) & (times <= b + 1e-9))
    tr, times = tr[keep], times[keep]
    if not len(tr):
        return reason, message, t_lost
    i0 = _COL["tx_mm"]
    et = np.linalg.norm(tr[:, i0:i0 + 3], axis=1)                 # mm
    er = np.linalg.norm(tr[:, i0 + 3:i0 + 6], axis=1)             # deg
    lim_t, lim_r = cfg.lost_error[0] * 1e3, float(np.rad2deg(cfg.lost_error[1]))
    over = np.flatnonzero((et > lim_t) | (er > lim_r))
    rho = float(tr[-1, _COL["correlation"]])
    if len(over):
        i = int(over[0])
        return (StopReason.TARGET_LOST,
                f"the target was lost: the pose error reached {et[i]:.1f} mm, {er[i]:.1f}° at t = {times[i]:.2f} s "
                f"(limit {lim_t:g} mm, {lim_r:g}°, --lost-error) and ended at {et[-1]:.1f} mm, {er[-1]:.1f}°",
                float(times[i]))
    if cfg.loss_correlation > 0 and rho < cfg.loss_correlation:
        return (StopReason.TARGET_LOST,
                f"the target was lost: the duration ran out with the correlation ρ = {rho:.2f} below "
                f"{cfg.loss_correlation:g} (--loss-correlation)", float(times[-1]))
    return reason, message, t_lost


def interval_errors(rows, intervals, settle: float, t0: float = 0.0) -> list[dict]:
    """For each lost interval [start_s, end_s]: the pose error before it (from the previous hand-over
    + ``settle``, or ``t0``, to its start) and after it (from its end + ``settle`` to the next start or
    the end of the trace): max and rms of the translation norm (mm) and of the rotation norm (deg).

    >>> import numpy as np
    >>> rows = np.zeros((10, len(_COL))); rows[:, _COL["phase"]] = 1; rows[:, _COL["time_s"]] = np.arange(10)
    >>> rows[:, _COL["tx_mm"]] = [1, 1, 1, 30, 30, 2, 2, 2, 2, 2]
    >>> interval_errors(rows, [[3, 4]], settle=1.0)[0]["after"]["max_translation_mm"]
    2.0
    """
    tr = rows[rows[:, _COL["phase"]] == 1]
    t = tr[:, _COL["time_s"]]
    i0 = _COL["tx_mm"]
    et = np.linalg.norm(tr[:, i0:i0 + 3], axis=1)
    er = np.linalg.norm(tr[:, i0 + 3:i0 + 6], axis=1)

    def stats(lo, hi):
        m = (t >= lo - 1e-9) & (t < hi - 1e-9)
        if not np.any(m):
            return None
        return {"from_s": round(float(lo), 4), "to_s": round(float(hi), 4),
                "max_translation_mm": round(float(et[m].max()), 4),
                "rms_translation_mm": round(float(np.sqrt(np.mean(et[m] ** 2))), 4),
                "max_rotation_deg": round(float(er[m].max()), 4),
                "rms_rotation_deg": round(float(np.sqrt(np.mean(er[m] ** 2))), 4)}

    out = []
    t_end = float(t[-1]) + 1e-6 if len(t) else 0.0
    for i, (a, b) in enumerate(intervals):
        lo = intervals[i - 1][1] + settle if i else t0
        hi = intervals[i + 1][0] if i + 1 < len(intervals) else t_end
        out.append({"interval": [a, b], "before": stats(lo, a), "after": stats(b + settle, hi)})
    return out
