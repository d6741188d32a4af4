"""Tests of the target-velocity Kalman predictor (sonoservo.servo.kalman)."""

import numpy as np
import pytest

from sonoservo.servo.kalman import TargetVelocityKalman, measure_target_velocity

DT = 0.04


# --------------------------------------------------------------------------------------
# measurement
# --------------------------------------------------------------------------------------


def test_measure_target_velocity_recovers_exact_twist():
    rng = np.random.default_rng(1)
    L = rng.normal(size=(2000, 6)) * [50, 50, 50, 5, 5, 5]
    v_p = rng.normal(size=6) * 0.01
    v_t = rng.normal(size=6) * 0.01
    ds = DT * L @ (v_p - v_t)
    got = measure_target_velocity(L, ds, DT, v_p)
    np.testing.assert_allclose(got, v_t, atol=1e-12)
    # same with a precomputed normal matrix and a float32 L
    got2 = measure_target_velocity(L.astype(np.float32), ds, DT, v_p, LtL=L.T @ L)
    np.testing.assert_allclose(got2, v_t, atol=1e-6)
    # no feature change: the target moved with the probe
    np.testing.assert_allclose(measure_target_velocity(L, np.zeros(2000), DT, v_p), v_p)


def test_measure_target_velocity_matches_least_squares_with_noise():
    rng = np.random.default_rng(2)
    L = rng.normal(size=(500, 6))
    ds = rng.normal(size=500)
    v_p = np.arange(6.0)
    ref = v_p - np.linalg.lstsq(L, ds, rcond=None)[0] / DT
    np.testing.assert_allclose(measure_target_velocity(L, ds, DT, v_p), ref, rtol=1e-10, atol=1e-10)
    # damping shrinks the correction towards zero
    damped = measure_target_velocity(L, ds, DT, v_p, damping=1e6)
    assert np.linalg.norm(damped - v_p) < 0.01 * np.linalg.norm(ref - v_p)


def test_measure_target_velocity_singular_and_bad_input():
    L = np.zeros((10, 6))
    L[:, 0] = 1.0  # only tx observable
    v = measure_target_velocity(L, np.full(10, 0.4), DT, np.zeros(6))
    assert np.all(np.isfinite(v))
    assert v[0] == pytest.approx(-0.4 / DT)
    with pytest.raises(ValueError, match="L"):
        measure_target_velocity(np.zeros((10, 5)), np.zeros(10), DT, np.zeros(6))
    with pytest.raises(ValueError, match="ds"):
        measure_target_velocity(np.zeros((10, 6)), np.zeros(9), DT, np.zeros(6))
    with pytest.raises(ValueError, match="dt"):
        measure_target_velocity(np.zeros((10, 6)), np.zeros(10), 0.0, np.zeros(6))
    with pytest.raises(ValueError, match="v_probe"):
        measure_target_velocity(np.zeros((10, 6)), np.zeros(10), DT, np.zeros(3))


# --------------------------------------------------------------------------------------
# filter
# --------------------------------------------------------------------------------------


def test_constant_velocity_and_ramp_are_followed_without_steady_state_error():
    v0 = np.array([0.01, -0.02, 0.005, 0.1, 0.0, -0.05])
    kf = TargetVelocityKalman(DT, q=1e-3, r=1e-6, predict_ahead=0)
    for _ in range(200):
        out = kf.update(v0)
    np.testing.assert_allclose(out, v0, atol=1e-12)
    # a velocity ramp (constant acceleration): order 2 has no steady-state error
    acc = np.array([0.02, 0.0, -0.01, 0.0, 0.05, 0.0])
    kf2 = TargetVelocityKalman(DT, q=1e-3, r=1e-6, predict_ahead=1, order=2)
    kf1 = TargetVelocityKalman(DT, q=1e-3, r=1e-6, predict_ahead=1, order=1)
    for k in range(300):
        z = v0 + acc * k * DT
        o2, o1 = kf2.update(z), kf1.update(z)
    truth_next = v0 + acc * 300 * DT
    np.testing.assert_allclose(o2, truth_next, atol=1e-9)
    assert np.abs(o1 - truth_next).max() > 10 * np.abs(o2 - truth_next).max()
    assert np.abs(o1 - truth_next).max() > 1e-4


def _sinusoidal_truth(n):
    t = np.arange(n) * DT
    amp = np.array([0.019, 0.012, 0.015, 0.05, 0.03, 0.02])  # m/s, rad/s
    per = np.array([5.0, 5.0, 8.0, 8.0, 4.0, 6.0])
    ph = np.linspace(0, 2, 6)
    return amp * np.sin(2 * np.pi * t[:, None] / per + ph)


def test_noisy_sinusoid_is_tracked_with_small_error_and_lag():
    n = 1500
    truth = _sinusoidal_truth(n)
    sigma = np.array([2e-3, 2e-3, 2e-3, 5e-3, 5e-3, 5e-3])
    rng = np.random.default_rng(7)
    meas = truth + sigma * rng.standard_normal((n, 6))
    kf = TargetVelocityKalman(DT, q=[1e-4] * 3 + [1e-3] * 3, r=sigma**2, predict_ahead=0)
    est = np.array([kf.update(z) for z in meas])
    k0 = 250  # after the transient
    rms = np.sqrt(np.mean((est[k0:] - truth[k0:]) ** 2, axis=0))
    # measured: 0.45-0.57 sigma per axis (25 Hz samples of 4-8 s sinusoids bound the smoothing)
    assert np.all(rms < 0.62 * sigma), rms / sigma
    assert np.mean(rms / sigma) < 0.55
    # lag: the delay that best aligns the estimate with the truth is at most 1 period
    for j in range(6):
        errs = [np.mean((est[k0:, j] - truth[k0 - d:n - d, j]) ** 2) for d in range(0, 10)]
        assert int(np.argmin(errs)) <= 1, (j, errs)


def test_predict_ahead_compensates_one_period():
    n = 800
    truth = _sinusoidal_truth(n + 1)
    kf0 = TargetVelocityKalman(DT, q=1e-2, r=1e-8, predict_ahead=0)
    kf1 = TargetVelocityKalman(DT, q=1e-2, r=1e-8, predict_ahead=1)
    e0, e1 = [], []
    for k in range(n):
        a, b = kf0.update(truth[k]), kf1.update(truth[k])
        if k > 100:
            e0.append(a - truth[k + 1])
            e1.append(b - truth[k + 1])
    e0, e1 = np.abs(e0).max(axis=0), np.abs(e1).max(axis=0)
    assert np.all(e1 < 0.1 * e0), e1 / e0  # measured 0.03-0.05


def test_missing_measurements_reset_and_validation():
    kf = TargetVelocityKalman(DT, q=1e-3, r=1e-6, predict_ahead=0)
    np.testing.assert_array_equal(kf.update(None), np.zeros(6))  # nothing yet
    assert not kf.initialized
    for k in range(100):
        kf.update(np.full(6, 0.01 * k * DT))  # ramp, slope 0.01/s
    v_before = kf.velocity
    out = kf.update(None)  # prediction only: continues the ramp
    np.testing.assert_allclose(out, v_before + 0.01 * DT, atol=1e-9)
    z = np.full(6, np.nan)
    z[2] = 5.0
    out = kf.update(z)  # only axis 2 corrected
    assert out[2] > 1.0 and abs(out[0] - (v_before[0] + 0.02 * DT)) < 1e-9
    kf.reset()
    assert not kf.initialized and np.all(kf.estimate() == 0)
    np.testing.assert_allclose(kf.update(np.full(6, 0.3)), 0.3)
    for bad in (dict(dt=0), dict(r=0.0), dict(q=-1.0), dict(order=3), dict(predict_ahead=-1)):
        args = dict(dt=DT, q=1e-3, r=1e-6)
        args.update(bad)
        with pytest.raises(ValueError):
            TargetVelocityKalman(**args)
    with pytest.raises(ValueError, match="v_meas"):
        kf.update(np.zeros(3))


# --------------------------------------------------------------------------------------
# closed loop
# --------------------------------------------------------------------------------------


def _toy_loop(feed_forward: bool, meas_sigma: float, lam=10.0, amp=0.015, period=5.0, T=20.0, seed=0):
    """e_{k+1} = e_k + dt (v_p − v_target), v_p = −λ e + v̂; returns max |e| after 5 s (m)."""
    rng = np.random.default_rng(seed)
    w = 2 * np.pi / period
    kf = TargetVelocityKalman(DT, q=1e-3, r=max(meas_sigma, 1e-4) ** 2, predict_ahead=1)
    e, e_prev, v_prev, vhat = 0.0, None, 0.0, 0.0
    errs = []
    for k in range(int(T / DT)):
        t = k * DT
        if e_prev is not None:
            # measured target velocity over the last period (L = identity), plus noise
            v_meas = measure_target_velocity(np.eye(6), np.full(6, e - e_prev), DT, np.full(6, v_prev))
            vhat = kf.update(v_meas + meas_sigma * rng.standard_normal())[0]
        v_p = -lam * e + (vhat if feed_forward else 0.0)
        target_disp = amp * (np.sin(w * (t + DT)) - np.sin(w * t))  # exact over the period
        e_prev, v_prev = e, v_p
        e = e + DT * v_p - target_disp
        errs.append(e)
    return np.abs(np.array(errs)[int(5.0 / DT):]).max()


def test_feed_forward_reduces_tracking_error_of_first_order_plant():
    no_ff = _toy_loop(False, 0.0)
    # proportional lag: about A ω / sqrt(λ² + ω²) = 1.87 mm
    assert no_ff == pytest.approx(0.015 * 1.2566 / np.hypot(10, 1.2566), rel=0.1)
    ff_clean = _toy_loop(True, 0.0)
    ff_noisy = _toy_loop(True, 2e-3)  # 2 mm/s noise on a 19 mm/s velocity
    assert ff_clean < no_ff / 50, (no_ff, ff_clean)
    assert ff_noisy < no_ff / 3, (no_ff, ff_noisy)



def test_velocity_std_at_is_infinite_before_a_measurement_and_grows_ahead():
    kf = TargetVelocityKalman(DT, q=1e-2, r=1e-6)
    assert np.all(np.isinf(kf.velocity_std_at(0.0)))
    for i in range(10):
        kf.update_at(i * 0.1, np.zeros(6))
    t = 0.9
    s0, s1, s2 = (kf.velocity_std_at(t + h) for h in (0.0, 0.1, 0.3))
    np.testing.assert_allclose(s0, np.sqrt(kf.velocity_variance))     # at the state: the filtered σ
    assert np.all(s0 < s1) and np.all(s1 < s2)
    np.testing.assert_allclose(kf.velocity_std_at(t - 0.5), s0)        # before the state: not less
