"""IntensityServo alone (docs/MODEL.md §4–§6): one step of the law against numpy, the stop
reasons, the saturation, the open-loop start of the on-line estimator, the coarse-to-fine
switch, the feed-forward's measurement and the history.

Most tests drive the servo with a stub sensor whose features are linear in a synthetic pose
ξ (6,): s(ξ) = s*(σ) + L(∇I) ξ + r·d, with L built by ``interaction_matrix`` from synthetic
gradients and d a fixed direction orthogonal to the range of L (a residual the law cannot
reduce: a local minimum). The Gauss–Newton answer with the current matrix is then exactly
−λξ. A few tests use a real small ``Sensor`` on the smooth synthetic volume.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, Observation, make_sensor
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo.interaction import interaction_matrix, normal_equations_mean
from sonoservo.servo.laws import ControlConfig, control_velocity, is_singular, saturate, spectrum
from sonoservo.servo.servo import HISTORY_COLUMNS, Command, IntensityServo, ServoConfig, ServoHistory
from sonoservo.servo.stops import SAFE_STOPS, StopConfig, StopReason

# the stub's ROI: W × H features on a 0.5 mm grid centred on the probe origin
W, H = 12, 10
N = W * H
BIG = dict(max_linear_speed=100.0, max_angular_speed=100.0)   # no saturation
XI0 = np.array([1.0e-3, -0.6e-3, 0.8e-3, 0.02, -0.015, 0.01])  # m, rad


# ---------------------------------------------------------------------------------------
# the stub sensor
# ---------------------------------------------------------------------------------------
@dataclass
class Frame:
    """What the stub 'renders': the pose ξ, a residual r (grey levels RMS along d), the
    fraction outside, zero gradients (flat), an unrelated image (lost)."""

    xi: np.ndarray = None
    r: float = 0.0
    outside: float = 0.0
    flat: bool = False
    lost: bool = False

    def __post_init__(self):
        self.xi = np.zeros(6) if self.xi is None else np.asarray(self.xi, float)


DESIRED = Frame()


class StubSensor:
    """The attributes IntensityServo uses, with features linear in ξ (module docstring)."""

    def __init__(self, kind="2d", seed=0, sigma=None, **fc):
        fc.setdefault("gradient", "filters")
        fc.setdefault("smoothing", (0.0,))
        self.cfg = FeatureConfig(**fc)
        self.kind = kind
        rng = np.random.default_rng(seed)
        u, v = np.meshgrid(np.arange(W) - (W - 1) / 2, np.arange(H) - (H - 1) / 2)
        self.x = (u.reshape(-1) * 0.5e-3).astype(np.float32)
        self.y = (v.reshape(-1) * 0.5e-3 + 10e-3).astype(np.float32)   # 10 mm deep
        self.z = None
        # the current ∇I (the one the law gets) and ∇I* (reference_gradient) differ
        self.g = (rng.normal(size=(3, N)) * 2e4).astype(np.float32)
        self.g_star = (self.g + rng.normal(size=(3, N)) * 1.2e4).astype(np.float32)
        self.L = interaction_matrix(*self.g, self.x, self.y)            # (N, 6) float64
        q, _ = np.linalg.qr(self.L)
        d = rng.normal(size=N)
        d -= q @ (q.T @ d)
        self.d = d / np.sqrt(np.mean(d * d))                             # RMS 1, ⟂ range(L)
        self.base0 = 100.0 + 30.0 * rng.normal(size=N)
        self.pattern = rng.normal(size=N)                                 # how s* changes with σ
        self.other = 100.0 + 30.0 * rng.normal(size=N)                    # an unrelated image
        self.sigma = self.cfg.smoothing[0] if sigma is None else sigma
        self.sigma_calls = []
        self.revision = 0
        self.noisy = False
        self.estimator = SimpleNamespace(n_samples=1)
        self.calls = []           # (frame, odometry, gradient, sigma) of every observe
        self.resets = 0
        self.ref_calls = []
        self.last_s = None

    @property
    def n_features(self):
        return N

    def set_sigma(self, sigma):
        self.sigma = float(sigma)
        self.sigma_calls.append(self.sigma)
        self.revision += 1

    def base(self, sigma=None):
        """s* at the desired frame for the pre-filter σ."""
        sigma = self.sigma if sigma is None else sigma
        return self.base0 + 4000.0 * sigma * self.pattern

    def features(self, f: Frame, sigma=None):
        if f.lost:
            return self.other.astype(np.float32)
        return (self.base(sigma) + self.L @ f.xi + f.r * self.d).astype(np.float32)

    def observe(self, frame, odometry=None, gradient=True):
        self.calls.append((frame, odometry, gradient, self.sigma))
        s = self.features(frame)
        self.last_s = s.copy()
        img = s.reshape(H, W)
        if not gradient:
            return Observation(s, None, None, None, frame.outside, img)
        g = np.zeros_like(self.g) if frame.flat else self.g.copy()
        return Observation(s, g[0], g[1], g[2], frame.outside, img)

    def reset(self):
        self.resets += 1

    def desired_error(self, outside):
        return None if outside <= 0 else f"desired ROI {outside:.0%} outside"

    def reference_gradient(self, frame):
        self.ref_calls.append(frame)
        return tuple(a.copy() for a in self.g_star)


def _servo(sensor=None, gain=2.0, law="gn", mu=0.01, matrix="current", period=0.04, task="positioning",
           predictor=None, sat=BIG, **stop):
    sensor = StubSensor() if sensor is None else sensor
    cfg = ServoConfig(control=ControlConfig(gain=gain, law=law, mu=mu, matrix=matrix, **sat),
                      stop=StopConfig(**stop), period=period, task=task)
    servo = IntensityServo(sensor, cfg, predictor=predictor)
    servo.set_desired(DESIRED)
    return servo, sensor


def _L(g, sensor):
    return interaction_matrix(*g, sensor.x, sensor.y)


def _e(sensor, servo):
    """The feature error the servo saw at its last observation (float32 like the servo)."""
    return (sensor.last_s - servo.s_star).astype(np.float64)


def _gn(L, e, gain):
    return -gain * np.linalg.lstsq(L, e, rcond=None)[0]


def _close(a, b, rtol=1e-5):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.linalg.norm(a - b) <= rtol * np.linalg.norm(b)


# ---------------------------------------------------------------------------------------
# 1–2. one step of the law
# ---------------------------------------------------------------------------------------
def test_gn_current_matrix_answers_minus_gain_times_pose():
    servo, s = _servo(gain=1.7)
    cmd = servo.step(Frame(XI0))
    assert cmd.reason is None and not cmd.saturated and not cmd.open_loop
    assert _close(cmd.twist, -1.7 * XI0, 1e-4), cmd.twist
    assert _close(cmd.twist, _gn(_L(s.g, s), _e(s, servo), 1.7))
    assert np.isfinite(cmd.condition) and cmd.condition >= 1.0
    assert s.calls[-1][2] is True            # the current matrix needs ∇I
    assert s.ref_calls == []                 # and not ∇I*


def test_gn_desired_matrix_uses_the_reference_gradient_at_the_desired_frame():
    servo, s = _servo(gain=1.3, matrix="desired")
    assert len(s.ref_calls) == 1 and s.ref_calls[0] is DESIRED
    cmd = servo.step(Frame(XI0))
    assert s.calls[-1][2] is False           # no gradient in the loop with L_s*
    e = _e(s, servo)
    want = _gn(_L(s.g_star, s), e, 1.3)
    assert _close(cmd.twist, want), (cmd.twist, want)
    assert not _close(cmd.twist, _gn(_L(s.g, s), e, 1.3), 1e-2)   # g ≠ g*: not the current one
    assert len(s.ref_calls) == 1             # computed once


def test_gn_mean_matrix_is_L_of_the_mean_gradient():
    servo, s = _servo(gain=1.3, matrix="mean")
    cmd = servo.step(Frame(XI0))
    e = _e(s, servo)
    gm = [(a.astype(np.float64) + b) / 2 for a, b in zip(s.g, s.g_star)]
    want = _gn(_L(gm, s), e, 1.3)
    assert _close(cmd.twist, want), (cmd.twist, want)
    # (L + L*)/2 is the same matrix
    assert _close(cmd.twist, _gn(0.5 * (_L(s.g, s) + _L(s.g_star, s)), e, 1.3))
    # what a wrong mean would give differs: no ½, only ∇I, only ∇I*
    for wrong in ([a + b for a, b in zip(s.g, s.g_star)], s.g, s.g_star):
        assert not _close(cmd.twist, _gn(_L(wrong, s), e, 1.3), 1e-2)
    # several steps in a row (the buffer of the mean is reused, not accumulated)
    cmd2 = servo.step(Frame(0.5 * XI0))
    assert _close(cmd2.twist, _gn(_L(gm, s), _e(s, servo), 1.3))


def test_lm_step_is_damped_by_mu_diag_H_and_differs_from_gn():
    mu, gain = 0.5, 1.1
    servo, s = _servo(gain=gain, law="lm", mu=mu)
    cmd = servo.step(Frame(XI0))
    L, e = _L(s.g, s), _e(s, servo)
    Hd, b = L.T @ L, L.T @ e
    want = -gain * np.linalg.solve(Hd + mu * np.diag(np.diag(Hd)), b)
    assert _close(cmd.twist, want), (cmd.twist, want)
    gn = _gn(L, e, gain)
    assert not _close(cmd.twist, gn, 1e-2)
    # control_velocity alone, the same numbers; μ = 0 is Gauss–Newton
    assert _close(control_velocity(Hd, b, gain, "lm", mu), want, 1e-8)
    assert _close(control_velocity(Hd, b, gain, "lm", 0.0), gn, 1e-6)
    assert _close(control_velocity(Hd, b, gain, "gn", mu), gn, 1e-6)   # μ ignored by GN


# ---------------------------------------------------------------------------------------
# 3–4. normal equations of the mean matrix, the scale-relative singularity test
# ---------------------------------------------------------------------------------------
def test_normal_equations_mean_is_that_of_the_mean_matrix():
    rng = np.random.default_rng(3)
    L = rng.normal(size=(50, 6)) * [1e4, 1e4, 1e4, 1e2, 1e2, 1e2]
    Ls = L + rng.normal(size=(50, 6)) * [5e3, 5e3, 5e3, 50, 50, 50]
    e = rng.normal(size=50) * 10
    Hm, bm = normal_equations_mean(L, Ls, e)
    Lm = (L + Ls) / 2
    assert np.allclose(Hm, Lm.T @ Lm, rtol=1e-10, atol=0)
    assert np.allclose(bm, Lm.T @ e, rtol=1e-10, atol=0)
    for wrong in (L, Ls, L + Ls):
        assert not np.allclose(Hm, wrong.T @ wrong, rtol=1e-3)
        assert not np.allclose(bm, wrong.T @ e, rtol=1e-3)
    # e of another shape is accepted when it has N elements
    Hm2, bm2 = normal_equations_mean(L, Ls, e.reshape(5, 10))
    assert np.allclose(bm2, bm)


def test_singularity_is_relative_to_the_scale_of_H():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(40, 6))
    Hw = A.T @ A                                      # well conditioned
    sing, cond = spectrum(Hw)
    assert not sing and 1 <= cond < 1e3
    Ad = A.copy()
    Ad[:, 5] = Ad[:, 0] - 2 * Ad[:, 3]                # rank 5
    Hd = Ad.T @ Ad
    assert spectrum(Hd)[0] and is_singular(Hd) and spectrum(Hd)[1] == np.inf
    for c in (1e-20, 1e20):
        s_c, cond_c = spectrum(c * Hw)
        assert s_c is False and is_singular(c * Hw) is False
        assert cond_c == pytest.approx(cond, rel=1e-6)
        assert spectrum(c * Hd)[0] and is_singular(c * Hd)
    # a tiny but well-conditioned H (an absolute threshold would call it singular)
    assert not is_singular(1e-30 * np.eye(6))
    assert not is_singular(1e-25 * Hw)
    assert is_singular(np.zeros((6, 6)))
    assert is_singular(np.diag([1.0, 1, 1, 1, 1, np.nan]))
    assert is_singular(-Hw)
    # rcond is the ratio λ_min/λ_max
    D = np.diag([1e-6, 1, 1, 1, 1, 1.0])
    assert is_singular(D, rcond=1e-5) and not is_singular(D, rcond=1e-7)
    assert is_singular(1e12 * D, rcond=1e-5) and not is_singular(1e-12 * D, rcond=1e-7)


# ---------------------------------------------------------------------------------------
# 5. the stop reasons
# ---------------------------------------------------------------------------------------
def _assert_stop(cmd: Command, reason: StopReason):
    assert cmd.reason == reason, (cmd.reason, cmd.message)
    assert cmd.stop
    assert isinstance(cmd.message, str) and cmd.message.strip()
    assert np.array_equal(cmd.twist, np.zeros(6))


def _closed_loop(servo, xi, period, n, **frame):
    """Apply each twist for one period in the stub's pose coordinates (ξ += dt·v)."""
    xi = np.array(xi, float)
    cmds = []
    for _ in range(n):
        cmd = servo.step(Frame(xi, **frame))
        cmds.append(cmd)
        if cmd.stop:
            break
        xi = xi + period * cmd.twist
    return cmds, xi


def test_converged_when_the_features_reach_s_star():
    servo, s = _servo(gain=5.0, period=0.1, hold=5)
    cmds, xi = _closed_loop(servo, XI0, 0.1, 200)
    _assert_stop(cmds[-1], StopReason.CONVERGED)
    assert StopReason.CONVERGED not in SAFE_STOPS
    assert len(cmds) < 60
    assert np.abs(xi).max() < 1e-6            # pose error ~ 0 (m, rad)
    assert cmds[-1].visual_error <= 1.0
    # each step halves the error (λ·dt = 0.5): the law really is −λξ
    assert _close(cmds[1].twist, 0.5 * cmds[0].twist, 1e-3)


def test_stalled_in_a_local_minimum():
    # the residual lies outside the range of L: the twist is ~0, the error stays at 10
    servo, s = _servo(stall_patience=12, hold=5)
    cmds = [servo.step(Frame(r=10.0)) for _ in range(12)]
    assert all(c.reason is None for c in cmds[:-1])
    assert np.linalg.norm(cmds[0].twist) < 1e-7
    assert cmds[0].visual_error == pytest.approx(10.0, rel=1e-4)
    _assert_stop(cmds[-1], StopReason.STALLED)
    assert cmds[-1].iteration == 11
    # a real twist in between (the pose moved) restarts the count: no stall at step 11
    servo, s = _servo(stall_patience=12, hold=5)
    frames = [Frame(r=10.0)] * 6 + [Frame(XI0, r=10.0)] + [Frame(r=10.0)] * 10
    assert all(servo.step(f).reason is None for f in frames)


def test_diverged_when_the_error_grows():
    servo, s = _servo(diverge_patience=3)
    cmds = []
    for k in range(10):
        cmds.append(servo.step(Frame(r=10.0 * (k + 1))))
        if cmds[-1].stop:
            break
    # C = 10, 20, 30, ...: above 2·C_min + 1 = 21 from k = 2, three times at k = 4
    _assert_stop(cmds[-1], StopReason.DIVERGED)
    assert len(cmds) == 5


def test_diverged_on_a_non_finite_error():
    servo, s = _servo()
    _assert_stop(servo.step(Frame(r=np.nan)), StopReason.DIVERGED)


def test_roi_out_of_volume():
    servo, s = _servo(max_outside=0.25)
    assert servo.step(Frame(XI0, outside=0.2)).reason is None
    cmd = servo.step(Frame(XI0, outside=0.3))
    _assert_stop(cmd, StopReason.ROI_OUT_OF_VOLUME)
    assert cmd.outside == pytest.approx(0.3)


def test_singular_on_zero_gradients():
    servo, s = _servo()
    cmd = servo.step(Frame(XI0, flat=True))
    _assert_stop(cmd, StopReason.SINGULAR)
    assert cmd.condition == np.inf


def test_iteration_limit():
    servo, s = _servo(max_iter=3)
    cmds = [servo.step(Frame(XI0)) for _ in range(3)]   # the pose is not moved
    assert [c.reason for c in cmds[:2]] == [None, None]
    _assert_stop(cmds[2], StopReason.ITERATION_LIMIT)
    assert cmds[2].iteration == 2


def test_target_lost_in_tracking_by_correlation():
    servo, s = _servo(task="tracking", loss_correlation=0.5, loss_patience=3)
    # at the target for longer than hold: tracking never stops on convergence
    for _ in range(12):
        cmd = servo.step(Frame())
        assert cmd.reason is None and cmd.correlation == pytest.approx(1.0, abs=1e-5)
    seq = [True, True, False, True, True, True]     # two low, a good one (counter reset), three low
    cmds = [servo.step(Frame(lost=lost)) for lost in seq]
    assert all(c.reason is None for c in cmds[:-1]), [c.reason for c in cmds]
    assert abs(cmds[0].correlation) < 0.5
    _assert_stop(cmds[-1], StopReason.TARGET_LOST)


def test_no_target_lost_with_loss_correlation_zero():
    servo, s = _servo(task="tracking", loss_correlation=0.0, loss_patience=1, max_iter=50)
    for _ in range(5):
        assert servo.step(Frame(lost=True)).reason is None


# ---------------------------------------------------------------------------------------
# 6. saturation
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("v,lin,ang", [
    ([0.3, 0.4, 0.0, 0.1, 0.0, 0.2], 0.05, 10.0),       # the linear norm binds
    ([0.01, 0.0, 0.02, 1.0, -2.0, 2.0], 0.05, 0.5),     # the angular norm binds
    ([0.3, 0.4, 0.0, 3.0, 0.0, 4.0], 0.1, 0.5),         # both above: the tighter one binds
])
def test_saturation_keeps_the_direction_and_both_norms(v, lin, ang):
    v = np.array(v)
    out, hit = saturate(v, lin, ang)
    assert hit
    k = min(1.0, lin / np.linalg.norm(v[:3]), ang / np.linalg.norm(v[3:]))
    assert np.allclose(out, k * v, rtol=1e-12)           # one common factor: the direction is kept
    assert np.linalg.norm(out[:3]) <= lin * (1 + 1e-12)
    assert np.linalg.norm(out[3:]) <= ang * (1 + 1e-12)
    # the binding norm is at its limit
    assert max(np.linalg.norm(out[:3]) / lin, np.linalg.norm(out[3:]) / ang) == pytest.approx(1.0)
    small, hit2 = saturate(v * 1e-4, lin, ang)
    assert not hit2 and np.array_equal(small, v * 1e-4)


def test_servo_saturates_the_law_twist():
    vmax, wmax = 0.002, 0.01
    servo, s = _servo(gain=2.0, sat=dict(max_linear_speed=vmax, max_angular_speed=wmax))
    cmd = servo.step(Frame(XI0))
    raw = _gn(_L(s.g, s), _e(s, servo), 2.0)            # ~(2, 1.2, 1.6) mm/s, (0.04, ...) rad/s
    assert cmd.saturated
    k = min(vmax / np.linalg.norm(raw[:3]), wmax / np.linalg.norm(raw[3:]))
    assert k < 1
    assert _close(cmd.twist, k * raw)
    assert np.linalg.norm(cmd.twist[:3]) <= vmax * (1 + 1e-9)
    assert np.linalg.norm(cmd.twist[3:]) <= wmax * (1 + 1e-9)


# ---------------------------------------------------------------------------------------
# 7. the open-loop start of the on-line estimator
# ---------------------------------------------------------------------------------------
def _online(n_samples=1, init_return=True):
    s = StubSensor(gradient="online", n_init=3, init_speed=0.02, init_return=init_return)
    s.estimator.n_samples = n_samples
    servo, _ = _servo(s, gain=1.5)
    return servo, s


def test_online_open_loop_start_then_the_law():
    servo, s = _online()
    assert servo.online and servo.n_open == 6
    odo = np.eye(4)
    cmds = [servo.step(Frame(XI0), odometry=odo) for _ in range(8)]
    up, down = np.r_[0, 0, 0.02, 0, 0, 0], np.r_[0, 0, -0.02, 0, 0, 0]
    for k in range(3):
        assert np.array_equal(cmds[k].twist, up), (k, cmds[k].twist)
    for k in range(3, 6):
        assert np.array_equal(cmds[k].twist, down), (k, cmds[k].twist)
    assert all(c.open_loop and np.isnan(c.condition) and c.reason is None for c in cmds[:6])
    for c in cmds[6:]:
        assert not c.open_loop and np.isfinite(c.condition)
        assert _close(c.twist, -1.5 * XI0, 1e-4)
    # the estimator gets no odometry on the first step after a (re)start, then the given one
    assert s.calls[1][1] is None                       # calls[0] is set_desired's
    assert all(c[1] is odo for c in s.calls[2:])
    assert all(c[2] for c in s.calls[1:])              # ∇I on every step


def test_online_open_loop_without_return():
    servo, s = _online(init_return=False)
    assert servo.n_open == 3
    cmds = [servo.step(Frame(XI0)) for _ in range(4)]
    assert all(np.array_equal(c.twist, np.r_[0, 0, 0.02, 0, 0, 0]) for c in cmds[:3])
    assert not cmds[3].open_loop and _close(cmds[3].twist, -1.5 * XI0, 1e-4)


def test_online_open_loop_repeated_until_a_first_sample():
    servo, s = _online(n_samples=0)
    cmds = [servo.step(Frame(XI0)) for _ in range(25)]
    pattern = [0.02] * 3 + [-0.02] * 3
    for k in range(24):                                 # 4 starts at most
        assert cmds[k].open_loop and cmds[k].twist[2] == pattern[k % 6], k
    assert not cmds[24].open_loop and _close(cmds[24].twist, -1.5 * XI0, 1e-4)


def test_desired_matrix_has_no_open_loop_start():
    s = StubSensor(gradient="online", n_init=3)
    servo, _ = _servo(s, matrix="desired")
    assert not servo.online
    assert not servo.step(Frame(XI0)).open_loop


# ---------------------------------------------------------------------------------------
# 8. the coarse-to-fine switch
# ---------------------------------------------------------------------------------------
S1, S2 = 2e-3, 1e-3


def test_coarse_to_fine_after_a_converged_coarse_level():
    s = StubSensor(smoothing=(S1, S2), c2f_patience=1000, sigma=0.0)
    servo, _ = _servo(s, gain=5.0, period=0.1, hold=5)
    assert s.sigma_calls[0] == S1 and s.sigma == S1     # the servo starts at σ1
    assert np.allclose(servo.s_star, s.base(S1).astype(np.float32))
    cmds, xi = _closed_loop(servo, XI0, 0.1, 300)
    sw = [c.iteration for c in cmds if c.switched]
    assert len(sw) == 1, sw
    k1 = sw[0]
    c1 = cmds[k1]
    # the coarse level converged: the switch takes that stop back, at σ1
    assert c1.reason is None and c1.sigma == S1 and c1.message == ""
    assert all(c.sigma == S1 for c in cmds[:k1 + 1])
    assert all(c.sigma == S2 for c in cmds[k1 + 1:])
    assert s.sigma == S2 and servo.schedule.at_finest
    # s* re-measured at the desired frame at the new σ
    again = [c for c in s.calls if c[0] is DESIRED and c[3] == S2]
    assert again and again[0][2] is False
    assert np.array_equal(servo.s_star, s.base(S2).astype(np.float32))
    assert not np.allclose(s.base(S1), s.base(S2), atol=1.0)
    # the stop tests restarted: at least `hold` steps at σ2 before converging again there
    last = cmds[-1]
    _assert_stop(last, StopReason.CONVERGED)
    assert last.sigma == S2 and not last.switched
    assert last.iteration - k1 >= 5
    assert np.allclose(servo.history["sigma_mm"], [c.sigma * 1e3 for c in cmds])


def test_coarse_to_fine_when_the_error_stops_decreasing():
    s = StubSensor(smoothing=(S1, S2), c2f_patience=3, c2f_escalate=None)   # the plain schedule
    servo, _ = _servo(s)                                                      # (escalation: test_wide_basin)
    rev = s.revision
    cmds = [servo.step(Frame(XI0)) for _ in range(10)]   # the pose is held: C is constant
    # k = 0 sets the best error, k = 1, 2, 3 make no progress: the switch is at k = 3
    assert [c.iteration for c in cmds if c.switched] == [3]
    assert [c.sigma for c in cmds] == [S1] * 4 + [S2] * 6
    assert all(c.reason is None for c in cmds)
    assert s.revision > rev
    # s* is that of σ2, so the error after the switch is the pose error alone
    assert np.array_equal(servo.s_star, s.base(S2).astype(np.float32))
    assert _close(cmds[-1].twist, -2.0 * XI0, 1e-4)


def test_coarse_to_fine_restarts_the_online_start_and_ignores_tracking():
    # c2f_online="restart" (the default "carry" keeps the law closed: tests/test_level_switch.py)
    s = StubSensor(gradient="online", n_init=2, smoothing=(S1, S2), c2f_patience=2, c2f_online="restart")
    servo, _ = _servo(s)
    cmds = [servo.step(Frame(XI0)) for _ in range(12)]
    k1 = [c.iteration for c in cmds if c.switched][0]
    assert k1 == 4 + 2                                    # 4 open-loop steps, then 0, 1, 2 at σ1
    assert all(c.open_loop for c in cmds[k1 + 1:k1 + 5])  # the estimator starts again at σ2
    assert not cmds[k1 + 5].open_loop
    # tracking has no schedule: the finest σ from the start
    t = StubSensor(smoothing=(S1, S2), c2f_patience=1)
    servo_t, _ = _servo(t, task="tracking")
    assert servo_t.schedule is None and t.sigma == S2
    assert all(servo_t.step(Frame(XI0)).sigma == S2 for _ in range(4))


# ---------------------------------------------------------------------------------------
# 9. the feed-forward
# ---------------------------------------------------------------------------------------
class Predictor:
    def __init__(self, out):
        self.out = np.asarray(out, float)
        self.measured = []
        self.resets = 0

    def update(self, v_meas):
        self.measured.append(np.array(v_meas, float))
        return self.out

    def reset(self):
        self.resets += 1


FF = np.array([1e-3, -2e-3, 0.5e-3, 0.01, 0.0, -0.02])


@pytest.mark.parametrize("matrix", ["current", "desired"])
def test_feedforward_measurement_and_prediction(matrix):
    dt, gain = 0.05, 1.5
    p = Predictor(FF)
    servo, s = _servo(gain=gain, period=dt, task="tracking", predictor=p, matrix=matrix)
    Lh = _L(s.g if matrix == "current" else s.g_star, s)
    xi = XI0.copy()
    c0 = servo.step(Frame(xi))
    assert p.measured == [] and np.array_equal(c0.feedforward, np.zeros(6))   # nothing to measure yet
    e0 = _e(s, servo)
    assert _close(c0.twist, _gn(Lh, e0, gain))
    s_prev = s.last_s.astype(np.float64)

    def dxi_of_change():
        return np.linalg.lstsq(Lh, s.last_s.astype(np.float64) - s_prev, rcond=None)[0]

    # step 1: the features changed by L·Δ; v_meas = v_applied − L̂⁺Δs/dt
    delta = np.array([0.4e-3, 0.2e-3, -0.3e-3, 0.004, 0.002, -0.003])
    xi = xi + delta
    c1 = servo.step(Frame(xi))
    want = c0.twist - dxi_of_change() / dt
    assert _close(p.measured[-1], want, 1e-4), (p.measured[-1], want)
    if matrix == "current":                              # L̂ = L: the change is Δ exactly
        assert _close(p.measured[-1], c0.twist - delta / dt, 1e-4)
    assert _close(c1.twist, _gn(Lh, _e(s, servo), gain) + FF)
    assert np.array_equal(c1.feedforward, FF)
    assert servo.history["ffy_mm_s"][1] == pytest.approx(FF[1] * 1e3)
    assert servo.history["ffwz_deg_s"][1] == pytest.approx(np.rad2deg(FF[5]))

    # step 2: the applied twist replaces the last command
    s_prev = s.last_s.astype(np.float64)
    va = np.array([2e-3, 0.0, -1e-3, 0.0, 0.01, 0.0])
    xi = xi - 0.5 * delta
    servo.step(Frame(xi), applied_twist=va)
    assert _close(p.measured[-1], va - dxi_of_change() / dt, 1e-4)

    # step 3: the finite entries of target_twist replace the image's measurement
    s_prev = s.last_s.astype(np.float64)
    c2 = servo.history.array[-1]
    v_prev = np.r_[c2[8:11] * 1e-3, np.deg2rad(c2[11:14])]
    xi = xi + delta
    tt = np.array([np.nan, 3e-3, np.nan, np.nan, -0.05, np.nan])
    servo.step(Frame(xi), target_twist=tt)
    img = v_prev - dxi_of_change() / dt
    m = p.measured[-1]
    assert m[1] == 3e-3 and m[4] == -0.05
    keep = [0, 2, 3, 5]
    assert _close(m[keep], img[keep], 1e-4), (m, img)

    # step 4: the feature geometry changed (σ, ROI shift): no image measurement
    s.revision += 1
    servo.step(Frame(xi), target_twist=tt)
    m = p.measured[-1]
    assert m[1] == 3e-3 and m[4] == -0.05 and np.all(np.isnan(m[keep]))

    # reset forgets the predictor
    servo.reset()
    assert p.resets == 1 and np.array_equal(servo.feedforward, np.zeros(6))


def test_feedforward_is_saturated_with_the_law():
    p = Predictor([1.0, 0, 0, 0, 0, 0])                # 1 m/s: far above the limit
    servo, s = _servo(task="tracking", predictor=p, sat=dict(max_linear_speed=0.01, max_angular_speed=1.0))
    servo.step(Frame())
    cmd = servo.step(Frame())                          # at the target: the law gives 0
    assert cmd.saturated and np.allclose(cmd.twist, [0.01, 0, 0, 0, 0, 0], atol=1e-9)


# ---------------------------------------------------------------------------------------
# 10. the history
# ---------------------------------------------------------------------------------------
def test_history_rows_columns_and_csv_round_trip(tmp_path):
    s = StubSensor(gradient="online", n_init=2)
    servo, _ = _servo(s, gain=1.5)
    servo.history = ServoHistory(capacity=3)           # grows past its capacity
    cmds = [servo.step(Frame(XI0 * (1 + 0.1 * k))) for k in range(9)]
    h = servo.history
    assert len(h) == 9 and h.array.shape == (9, len(HISTORY_COLUMNS))
    assert h.columns == HISTORY_COLUMNS and HISTORY_COLUMNS[:2] == ("iteration", "visual_error")
    assert np.array_equal(h["iteration"], np.arange(9))
    assert np.allclose(h["visual_error"], [c.visual_error for c in cmds])
    assert np.allclose(h["correlation"], [c.correlation for c in cmds], equal_nan=True)
    assert np.array_equal(h["open_loop"], [1.0] * 4 + [0.0] * 5)
    assert np.isnan(h["condition"][0]) and np.isfinite(h["condition"][-1])
    tw = np.array([c.twist for c in cmds])
    for i, name in enumerate(("vx_mm_s", "vy_mm_s", "vz_mm_s")):
        assert np.allclose(h[name], tw[:, i] * 1e3, rtol=1e-12)
    for i, name in enumerate(("wx_deg_s", "wy_deg_s", "wz_deg_s")):
        assert np.allclose(h[name], np.rad2deg(tw[:, 3 + i]), rtol=1e-12)
    assert np.array_equal(h["ffx_mm_s"], np.zeros(9))
    path = tmp_path / "servo.csv"
    h.to_csv(path)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(HISTORY_COLUMNS) and len(lines) == 10
    back = np.loadtxt(path, delimiter=",", skiprows=1)
    assert back.shape == h.array.shape
    assert np.allclose(back, h.array, rtol=1e-8, atol=1e-12, equal_nan=True)
    h.clear()
    assert len(h) == 0


# ---------------------------------------------------------------------------------------
# a real Sensor on the smooth synthetic volume
# ---------------------------------------------------------------------------------------
def _real(vol, smoothing=(0.0,), c2f_patience=20, c2f_escalate="auto"):
    fc = FeatureConfig(gradient="filters", smoothing=smoothing, c2f_patience=c2f_patience, c2f_escalate=c2f_escalate)
    probe = Probe2D(width=41, height=41, pixel_size=(0.6e-3, 0.6e-3), roi_size=(24, 30))
    return make_sensor(vol, "2d", fc, probe=probe), fc, probe


POSE = se3.pose_from_mm_deg([0.4, -0.3, 0.5, 1.0, -0.8, 0.6])


@pytest.mark.parametrize("matrix", ["current", "desired", "mean"])
def test_real_sensor_one_step_matches_lstsq(smooth_volume, matrix):
    sensor, fc, probe = _real(smooth_volume)
    servo = IntensityServo(sensor, ServoConfig(control=ControlConfig(gain=0.8, matrix=matrix, **BIG)))
    servo.set_desired(np.eye(4))
    cmd = servo.step(POSE)
    assert cmd.reason is None and cmd.outside == 0.0
    ob = servo.observation
    e = ob.s.astype(np.float64) - servo.s_star
    gs = sensor.reference_gradient(np.eye(4))
    if matrix == "current":
        g = (ob.gx, ob.gy, ob.gz)
    elif matrix == "desired":
        assert ob.gx is None                               # no ∇I in the loop with L_s*
        g = gs
    else:
        g = [(a.astype(np.float64) + b) / 2 for a, b in zip((ob.gx, ob.gy, ob.gz), gs)]
    L = interaction_matrix(*g, sensor.x, sensor.y)
    want = _gn(L, e, 0.8)
    assert _close(cmd.twist, want, 1e-4), (cmd.twist, want)
    # the step goes toward the desired pose (the twist opposes the pose error)
    err = se3.vector_from_pose(POSE)
    assert np.dot(cmd.twist, err) < 0


def test_real_sensor_coarse_to_fine_remeasures_s_star(smooth_volume):
    sensor, fc, probe = _real(smooth_volume, smoothing=(2e-3, 1e-3), c2f_patience=1, c2f_escalate=None)
    servo = IntensityServo(sensor, ServoConfig(control=ControlConfig(gain=0.8)))
    servo.set_desired(np.eye(4))
    s1 = servo.s_star.copy()
    cmds = [servo.step(POSE) for _ in range(3)]          # held still: no progress after k = 0
    assert [c.switched for c in cmds] == [False, True, False]
    assert [c.sigma for c in cmds] == [2e-3, 2e-3, 1e-3]
    assert sensor.sigma == 1e-3
    fresh, _, _ = _real(smooth_volume, smoothing=(1e-3,))
    want = fresh.observe(np.eye(4), gradient=False).s
    assert np.allclose(servo.s_star, want, atol=1e-4)
    assert not np.allclose(s1, want, atol=0.1)


def test_a_desired_roi_without_texture_is_refused():
    """A constant volume: the desired ROI has no texture, set_desired refuses it with the measured
    contrast (it ran to the iteration limit without a word); voxels of 10 m under 0.6 mm pixels
    (it ran to a false 'converged' 0.84 mm off): the sensor refuses the volume's scale."""
    from sonoservo.imaging.volume import Volume

    probe = Probe2D(width=41, height=41, pixel_size=(0.6e-3, 0.6e-3), roi_size=(24, 30))
    fc = FeatureConfig(gradient="filters", smoothing=(0.0,))
    sensor = make_sensor(Volume(np.full((40, 40, 40), 100.0, np.float32), (1e-3,) * 3), "2d", fc, probe=probe)
    with pytest.raises(ValueError, match="no texture.*standard deviation"):
        IntensityServo(sensor, ServoConfig()).set_desired(np.eye(4))
    IntensityServo(sensor, ServoConfig(min_contrast=0.0)).set_desired(np.eye(4))   # the check can be lowered
    with pytest.raises(ValueError, match="min_contrast"):
        ServoConfig(min_contrast=-1.0)
    rng = np.random.default_rng(0)
    huge = Volume(rng.uniform(0, 255, (20, 20, 20)).astype(np.float32), (10.0,) * 3)
    with pytest.raises(ValueError, match=r"voxels \(10000 mm\).*pixels \(0.6 mm\)"):
        make_sensor(huge, "2d", fc, probe=probe)
