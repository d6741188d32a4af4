"""Kalman predictor of the target's velocity for the tracking task (docs/MODEL.md §7 note, §8; paper §VI).

Model
-----
In tracking, the tissue moves; the probe follows it. Let ``v_target`` (6,) be the twist
the probe must have to follow the tissue (so that its image stays constant), expressed in
the probe frame. The features then vary as

    ds/dt = L_s (v_p − v_target),

so that with ``v_p = v_target`` the image is frozen. Over one control period ``dt`` with
``ds = s_k − s_{k−1}`` and ``v_p`` the velocity applied during that period, the target
velocity is measured as (:func:`measure_target_velocity`)

    v_meas = v_p − L̂⁺ ds / dt,     L̂⁺ ds = (L̂ᵀL̂)⁻¹ L̂ᵀ ds  (6×6 normal equations).

:class:`TargetVelocityKalman` filters these measurements with a per-axis
constant-velocity model of the target *pose* (state ``(v, a)``: velocity and its rate,
the acceleration driven by white jerk; ``order=1`` keeps only ``v`` as a random walk, the
literal "constant velocity" model), and returns ``v̂_target`` predicted ``predict_ahead``
periods later. The measurement ``v_meas`` at iteration k is the mean velocity over
``[t_{k−1}, t_k]``, whereas the command computed at k acts over ``[t_k, t_{k+1}]``: one
period later, hence ``predict_ahead=1`` by default. The control law is then

    v_p = −λ L̂⁺ (s − s*) + v̂_target.

Approximations (documented, not hidden):

- the probe frame moves: ``v_target`` is expressed in the probe frame, which changes
  between iterations. When the probe tracks well, its pose relative to the tissue is
  nearly constant, so the tissue's twist expressed in the probe frame changes only
  through the tissue's own motion; the frame change over one period (mm, degrees) is
  neglected (first order in ``dt``), as is the difference between the probe frames at
  k−1 and k in the twist's coordinates;
- ``L̂`` is an estimate (current or desired) of the interaction matrix, and the finite
  difference ``ds/dt`` is the mean rate over the period (the linearisation
  ``s(t+dt) − s(t) ≈ L dt (v_p − v_target)`` holds for small per-period motions);
- the six axes are filtered independently (block-diagonal model).
"""

from __future__ import annotations

import math

import numpy as np

from sonoservo.servo.laws import scaled_solve

__all__ = ["measure_target_velocity", "target_velocity_from_normal_equations", "TargetVelocityKalman",
           "DelayPredictor"]


def target_velocity_from_normal_equations(H: np.ndarray, Lt_ds: np.ndarray, dt: float,
                                          v_probe: np.ndarray) -> np.ndarray:
    """v_meas = v_probe − H⁻¹ (L̂ᵀ ds) / dt (6,) from the fused normal equations: ``H = L̂ᵀL̂``
    (6, 6) and ``Lt_ds = L̂ᵀ(s_k − s_{k−1})`` (6,), L̂ never formed; the 6×6 system is solved on
    its unit-diagonal scaling (:func:`~sonoservo.servo.laws.scaled_solve`), and a singular one
    by minimum-norm least squares.

    >>> import numpy as np
    >>> v = target_velocity_from_normal_equations(np.eye(6), np.full(6, 0.04), 0.04, np.zeros(6))
    >>> v.tolist()
    [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0]
    """
    try:
        x = scaled_solve(H, Lt_ds)
        if not np.all(np.isfinite(x)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        x = np.linalg.lstsq(H, Lt_ds, rcond=None)[0]
    return np.asarray(v_probe, dtype=float) - x / dt


def measure_target_velocity(
    L: np.ndarray,
    ds: np.ndarray,
    dt: float,
    v_probe: np.ndarray,
    *,
    LtL: np.ndarray | None = None,
    damping: float = 0.0,
) -> np.ndarray:
    """One measurement (6,) of the target twist from a feature variation.

    Parameters
    ----------
    L : (N, 6) array
        Estimated interaction matrix L̂ (grey levels per m and per rad).
    ds : (N,) array
        Feature variation ``s_k − s_{k−1}`` (grey levels) over the period.
    dt : float
        Control period (s), > 0.
    v_probe : (6,) array
        Probe twist (m/s, rad/s, probe frame) applied during that period.
    LtL : (6, 6) array, optional
        ``L̂ᵀL̂`` if already computed (the control law needs it too).
    damping : float
        Optional Levenberg damping μ ≥ 0: solves ``(L̂ᵀL̂ + μ I) x = L̂ᵀ ds``.

    Returns
    -------
    v_meas = v_probe − (L̂ᵀL̂)⁻¹ L̂ᵀ ds / dt, shape (6,). A singular ``L̂ᵀL̂`` falls back to
    the minimum-norm least-squares solution of the 6×6 system.
    """
    L = np.asarray(L)
    ds = np.asarray(ds)
    if L.ndim != 2 or L.shape[1] != 6:
        raise ValueError(f"L: expected an (N, 6) interaction matrix, got shape {L.shape}")
    ds = ds.reshape(-1)
    if ds.shape[0] != L.shape[0]:
        raise ValueError(f"ds: expected {L.shape[0]} feature variations to match L, got {ds.shape[0]}")
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: control period must be > 0 s, got {dt}")
    v_probe = np.asarray(v_probe, dtype=float)
    if v_probe.shape != (6,):
        raise ValueError(f"v_probe: expected a twist of shape (6,), got {v_probe.shape}")
    if not damping >= 0:
        raise ValueError(f"damping: must be ≥ 0, got {damping}")
    Ld = L.astype(np.float64, copy=False)
    N = Ld.T @ Ld if LtL is None else np.asarray(LtL, dtype=float)
    if N.shape != (6, 6):
        raise ValueError(f"LtL: expected shape (6, 6), got {N.shape}")
    b = Ld.T @ ds.astype(np.float64, copy=False)
    if damping > 0:
        N = N + damping * np.eye(6)
    return target_velocity_from_normal_equations(N, b, dt, v_probe)


def _per_axis(value, name: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = np.full(6, float(a))
    if a.shape != (6,) or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"{name}: expected a scalar or 6 values ≥ 0 (one per twist axis), got {value!r}")
    return a


class TargetVelocityKalman:
    """Kalman filter of the target twist with a constant-velocity model (per axis).

    Parameters
    ----------
    dt : float
        Control period (s).
    q : float or (6,) array
        Process-noise spectral density per axis. ``order=2``: of the white jerk driving the
        acceleration, in (m/s³)²·s for translations and (rad/s³)²·s for rotations;
        ``order=1``: of the white acceleration driving the velocity, (m/s²)²·s. Larger q
        follows faster changes, with more noise.
    r : float or (6,) array
        Variance of one velocity measurement per axis, (m/s)² and (rad/s)², > 0.
    predict_ahead : int or float
        Periods ahead of the last measurement at which :meth:`update` returns the
        estimate (1: the period the next command acts over; 0: the filtered value).
    order : {1, 2}
        2: state (v, a), ``v̇ = a``, ``ȧ`` white (default; tracks sinusoids with little lag);
        1: state v, ``v̇`` white (random walk; the estimate lags a varying velocity).
    jerk : with order 2, add the jerk: state (v, a, j), ``ȧ = j``, ``j̇`` white (q: of the
        white snap; ``order`` then reads 3): the quadratic term keeps a long prediction horizon
        (a delayed loop, docs/MODEL.md §12) from overshooting a sinusoid's velocity by h²ω²/2.
    p0_acceleration : float or (6,) array, optional
        Initial variance of the acceleration (order 2); default ``2 r / dt²``, the
        variance of a two-measurement difference.

    Steady state: for ``order=2`` the filter follows a constant velocity or a constant
    acceleration with zero steady-state error.
    """

    def __init__(self, dt: float, q, r, predict_ahead: float = 1, order: int = 2, p0_acceleration=None,
                 jerk: bool = False):
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: control period must be > 0 s, got {dt}")
        if order not in (1, 2):
            raise ValueError(f"order: expected 1 (velocity random walk) or 2 (velocity + acceleration), got {order}")
        if jerk and order != 2:
            raise ValueError(f"jerk: the jerk state extends the order-2 model, got order {order}")
        predict_ahead = float(predict_ahead)
        if not (math.isfinite(predict_ahead) and predict_ahead >= 0):
            raise ValueError(f"predict_ahead: must be ≥ 0 periods, got {predict_ahead}")
        self.dt = dt
        self.q = _per_axis(q, "q (process noise)")
        self.r = _per_axis(r, "r (measurement variance)")
        if np.any(self.r <= 0):
            raise ValueError(f"r (measurement variance): must be > 0 on every axis, got {self.r.tolist()}")
        self.order = 3 if jerk else int(order)   # 3: (v, a, j)
        self.predict_ahead = predict_ahead
        self.F, self.Q = self._transition(dt)   # Q: (6, n, n)
        self.p0_acceleration = (
            2.0 * self.r / dt**2 if p0_acceleration is None else _per_axis(p0_acceleration, "p0_acceleration")
        )
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next :meth:`update` re-initialises from its measurement."""
        self.x = np.zeros((6, self.order))  # per axis: (v[, a])
        self.P = np.zeros((6, self.order, self.order))
        self.initialized = False
        self.n_updates = 0
        self.t = None        # time (s) of the state, for the timestamped steps (update_at)

    # -- filter steps ------------------------------------------------------------------
    def predict(self) -> None:
        """Time update by one period (no measurement)."""
        if not self.initialized:
            return
        self.x = self.x @ self.F.T
        self.P = self.F @ self.P @ self.F.T + self.Q

    def _transition(self, dt: float):
        """(F, Q) of a time update by ``dt`` seconds (the model of the class docstring)."""
        if self.order == 3:
            F = np.array([[1.0, dt, dt**2 / 2.0], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
            Q1 = np.array([[dt**5 / 20.0, dt**4 / 8.0, dt**3 / 6.0], [dt**4 / 8.0, dt**3 / 3.0, dt**2 / 2.0],
                           [dt**3 / 6.0, dt**2 / 2.0, dt]])
        elif self.order == 2:
            F = np.array([[1.0, dt], [0.0, 1.0]])
            Q1 = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
        else:
            F, Q1 = np.array([[1.0]]), np.array([[dt]])
        return F, self.q[:, None, None] * Q1[None]

    def predict_by(self, dt: float) -> None:
        """Time update by ``dt`` ≥ 0 seconds (irregular sampling, missing frames)."""
        if not self.initialized or dt <= 0:
            return
        F, Q = self._transition(float(dt))
        self.x = self.x @ F.T
        self.P = F @ self.P @ F.T + Q

    def update_at(self, t: float, v_meas) -> None:
        """Feed one measurement (6,) of the target twist taken at time ``t`` (s): the state is
        predicted from its own time by the actual Δt, then corrected (NaN components: no
        correction on those axes). Times must not decrease.

        >>> kf = TargetVelocityKalman(0.04, q=1e-2, r=1e-6)
        >>> kf.update_at(0.0, np.full(6, 0.01)); kf.update_at(0.1, np.full(6, 0.02))
        >>> bool(kf.estimate_at(0.2)[0] > 0.02)       # accelerating: predicted beyond the last
        True
        """
        t = float(t)
        z = np.asarray(v_meas, dtype=float).reshape(-1)
        if z.shape != (6,):
            raise ValueError(f"v_meas: expected a twist of shape (6,), got {np.shape(v_meas)}")
        if self.initialized and self.t is not None and t < self.t - 1e-9:
            raise ValueError(f"update_at: measurement time {t} s is before the state's {self.t} s")
        if self._measure(z, t - self.t if self.t is not None else 0.0):
            self.t = t

    def _measure(self, z: np.ndarray, dt: float | None) -> bool:
        """Initialise from z, or predict (by one period, or by ``dt`` s) and correct the finite
        axes; False when nothing was done (not initialised and z incomplete)."""
        mask = np.isfinite(z)
        if not self.initialized:
            if not mask.all():
                return False
            self.x[:, 0] = z
            self.P[:, 0, 0] = self.r
            if self.order >= 2:
                self.P[:, 1, 1] = self.p0_acceleration
            if self.order == 3:   # a three-measurement second difference
                self.P[:, 2, 2] = 3.0 * self.p0_acceleration / self.dt**2
            self.initialized = True
        else:
            if dt is None:
                self.predict()
            else:
                self.predict_by(dt)
            if mask.any():
                self._correct(np.where(mask, z, 0.0), mask)
        self.n_updates += 1
        return True

    def estimate_at(self, t: float) -> np.ndarray:
        """Target twist (6,) predicted at time ``t`` (s) from the last :meth:`update_at`
        (zeros before any measurement)."""
        if not self.initialized:
            return np.zeros(6)
        return self._extrapolate(float(t) - self.t if self.t is not None else 0.0)

    def velocity_std_at(self, t: float) -> np.ndarray:
        """Standard deviation (6,) of the model's velocity predicted at time ``t`` (s) from the
        last :meth:`update_at` (m/s, rad/s): √[F(h) P F(h)ᵀ + Q(h)]₀₀ with h = t − t_state
        (h < 0: the filtered variance); ``inf`` before any measurement. It measures how well the
        target's motion is known where no frame has been seen yet (docs/MODEL.md §12: the
        compensated odometry of the on-line estimator is trusted only when this is small).

        >>> kf = TargetVelocityKalman(0.04, q=1e-2, r=1e-6)
        >>> bool(np.isinf(kf.velocity_std_at(0.0)).all())
        True
        >>> kf.update_at(0.0, np.zeros(6)); kf.update_at(0.1, np.zeros(6))
        >>> s1, s2 = kf.velocity_std_at(0.15)[0], kf.velocity_std_at(0.4)[0]
        >>> bool(0 < s1 < s2)                          # the further ahead, the less known
        True
        """
        if not self.initialized:
            return np.full(6, np.inf)
        h = float(t) - (self.t if self.t is not None else float(t))
        if h <= 0:
            return np.sqrt(np.maximum(self.P[:, 0, 0], 0.0))
        F, Q = self._transition(h)
        P = F @ self.P @ F.T + Q
        return np.sqrt(np.maximum(P[:, 0, 0], 0.0))

    def _extrapolate(self, h: float) -> np.ndarray:
        """The model's velocity h seconds after the state: v + h a (+ h²/2 j)."""
        v = self.x[:, 0].copy()
        if self.order >= 2:
            v += h * self.x[:, 1]
        if self.order == 3:
            v += 0.5 * h * h * self.x[:, 2]
        return v

    def _correct(self, z: np.ndarray, mask: np.ndarray) -> None:
        S = self.P[:, 0, 0] + self.r  # (6,)
        K = self.P[:, :, 0] / S[:, None]  # (6, n)
        innov = z - self.x[:, 0]
        K = np.where(mask[:, None], K, 0.0)
        innov = np.where(mask, innov, 0.0)
        self.x = self.x + K * innov[:, None]
        # Joseph-free form is fine for a scalar measurement: P ← P − K Hᵀ... = P − K P[0,:]
        self.P = self.P - K[:, :, None] * self.P[:, None, 0, :]
        self.P = 0.5 * (self.P + np.swapaxes(self.P, 1, 2))

    def update(self, v_meas) -> np.ndarray:
        """Feed one measurement (6,) of the target twist; return ``v̂_target`` (6,).

        Each call is one control period: the state is first predicted by one period, then
        corrected. ``None`` (or NaN components) means no measurement on those axes: only
        the prediction is made. The returned estimate is :meth:`estimate` at
        ``predict_ahead`` periods (zeros before any measurement).
        """
        if v_meas is None:
            z = np.full(6, np.nan)
        else:
            z = np.asarray(v_meas, dtype=float).reshape(-1)
            if z.shape != (6,):
                raise ValueError(f"v_meas: expected a twist of shape (6,), got {np.shape(v_meas)}")
        self._measure(z, None)
        return self.estimate()

    def estimate(self, ahead: float | None = None) -> np.ndarray:
        """Target twist (6,) predicted ``ahead`` periods after the last update (default predict_ahead)."""
        if not self.initialized:
            return np.zeros(6)
        ahead = self.predict_ahead if ahead is None else float(ahead)
        return self._extrapolate(ahead * self.dt)

    @property
    def velocity(self) -> np.ndarray:
        """Filtered target twist (6,) at the last measurement."""
        return self.x[:, 0].copy()

    @property
    def acceleration(self) -> np.ndarray:
        """Filtered rate of the target twist (6,) (zeros for order 1)."""
        return self.x[:, 1].copy() if self.order >= 2 else np.zeros(6)

    @property
    def velocity_variance(self) -> np.ndarray:
        """Posterior variance (6,) of the filtered velocity."""
        return self.P[:, 0, 0].copy()

    def __repr__(self) -> str:
        return (
            f"TargetVelocityKalman(dt={self.dt}, q={self.q.tolist()}, r={self.r.tolist()}, "
            f"predict_ahead={self.predict_ahead}, order={self.order})"
        )



class DelayPredictor:
    """The Smith-predictor-like prediction of a delayed loop (docs/MODEL.md §12), the servo's
    ``predictor`` when images carry timestamps.

    An image acquired at ``t_img`` gives the error e(t_img); the command computed from it acts
    from ``t_act`` (≥ t_img: image latency, computation, command latency). With x = L̂⁺e the
    pose of the probe relative to the target (§8.3: ṡ = L (v_p − v_target)), over
    [t_img, t_act] the probe moves by Δp (``probe_motion``: known from the robot's odometry and
    the commands in flight, (6,) in the probe frame of the image) and the target by
    ∫ v̂_target dt ≈ τ·v̂((t_img + t_act)/2), τ = t_act − t_img (exact for a linearly varying
    twist). The law at the time the command acts is then

        v = −λ L̂⁺e − λ (Δp − τ v̂_mid) + v̂_target(t_act + (n_a − ½) dt),

    n_a = ``kalman.predict_ahead`` (1: the middle of the period the command acts over).
    Without the filter (``kalman=None``) v̂ = 0: the probe's own motion only (positioning);
    with ``compensate=False`` the latency is not compensated (Δp = τ = 0, v̂ taken at the
    image time as if it were current): the "no prediction" reference.

    The filter is fed timestamped measurements (:meth:`measure`): the mean target twist over
    two consecutive used frames, at the middle of their interval, so that the Kalman filter
    predicts by the actual Δt (irregular sampling, missing frames) and updates only on a new
    frame.

    >>> p = DelayPredictor(None, period=0.04)
    >>> ff, corr = p.terms(0.0, 0.1, np.array([1e-3, 0, 0, 0, 0, 0]), gain=2.0)
    >>> float(corr[0])                                # −λ Δp: the probe already moved 1 mm
    -0.002
    """

    def __init__(self, kalman: TargetVelocityKalman | None, period: float, compensate: bool = True):
        self.kalman = kalman
        self.period = float(period)
        self.compensate = bool(compensate)
        self.reset()

    @property
    def measures(self) -> bool:
        """Whether the servo must measure the target twist (a filter is present)."""
        return self.kalman is not None

    def reset(self) -> None:
        if self.kalman is not None:
            self.kalman.reset()
        self.n = 0
        self.n_measured = 0      # measurements the filter took (measure)
        self.delay_sum = 0.0
        self.delay_max = 0.0

    def update(self, v_meas) -> np.ndarray:
        """The untimed protocol of the servo's predictor (one call per period)."""
        return self.kalman.update(v_meas) if self.kalman is not None else np.zeros(6)

    def measure(self, t_prev: float, t_img: float, v_meas) -> None:
        """A target-twist measurement averaged over [t_prev, t_img] (two frames' times)."""
        if self.kalman is not None and t_img > t_prev:
            n = self.kalman.n_updates
            self.kalman.update_at(0.5 * (t_prev + t_img), v_meas)
            self.n_measured += self.kalman.n_updates > n

    def terms(self, t_img: float, t_act: float, probe_motion, gain: float):
        """(v̂_target at the time the command acts, the delay correction −λ(Δp − τ v̂_mid)), (6,) each."""
        kf = self.kalman
        tau = max(float(t_act) - float(t_img), 0.0)
        self.n += 1
        self.delay_sum += tau
        self.delay_max = max(self.delay_max, tau)
        if not self.compensate:
            ff = kf.estimate_at(t_img + (kf.predict_ahead - 0.5) * self.period) if kf is not None else np.zeros(6)
            return ff, np.zeros(6)
        ahead = kf.predict_ahead if kf is not None else 1.0
        ff = kf.estimate_at(t_act + (ahead - 0.5) * self.period) if kf is not None else np.zeros(6)
        v_mid = kf.estimate_at(0.5 * (t_img + t_act)) if kf is not None else np.zeros(6)
        dp = np.zeros(6) if probe_motion is None else np.asarray(probe_motion, dtype=float)
        return ff, -float(gain) * (dp - tau * v_mid)

    def report(self) -> dict:
        """result.json's record: the commands predicted, the filter's measurements and the prediction
        horizon t_act − t_img it measured (ms)."""
        return {"predicted": self.n, "measurements": self.n_measured, "compensate": self.compensate,
                "mean_horizon_ms": round(self.delay_sum / max(self.n, 1) * 1e3, 4),
                "max_horizon_ms": round(self.delay_max * 1e3, 4)}
