import numpy as np
import pytest

from sonoservo.servo.laws import ControlConfig, control_velocity, difference_image, is_singular, saturate, visual_error
from sonoservo.servo.stops import StopConfig, StopMonitor
from sonoservo.servo.stops import StopReason


def test_gauss_newton_equals_pseudo_inverse():
    rng = np.random.default_rng(0)
    L = rng.normal(size=(300, 6)) * np.array([1e4, 1e4, 1e4, 1e2, 1e2, 1e2])
    e = rng.normal(size=300)
    v = control_velocity(L.T @ L, L.T @ e, gain=0.7)
    assert np.allclose(v, -0.7 * np.linalg.pinv(L) @ e, rtol=1e-8)


def test_levenberg_marquardt_damps_and_tends_to_gn():
    rng = np.random.default_rng(1)
    L = rng.normal(size=(200, 6))
    e = rng.normal(size=200)
    H, b = L.T @ L, L.T @ e
    v_gn = control_velocity(H, b, 1.0)
    assert np.allclose(control_velocity(H, b, 1.0, "lm", 0.0), v_gn)
    v_lm = control_velocity(H, b, 1.0, "lm", 1.0)
    assert np.linalg.norm(v_lm) < np.linalg.norm(v_gn)


def test_saturation_keeps_direction():
    v = np.array([0.3, 0.4, 0.0, 0.0, 0.0, 1.0])
    s, hit = saturate(v, 0.05, 10.0)
    assert hit and np.isclose(np.linalg.norm(s[:3]), 0.05)
    assert np.allclose(s / np.linalg.norm(s), v / np.linalg.norm(v))
    s2, hit2 = saturate(v * 0.01, 0.05, 10.0)
    assert not hit2 and np.allclose(s2, v * 0.01)


def test_visual_error_and_difference_image():
    assert visual_error(np.full(10, 3.0), np.zeros(10)) == pytest.approx(3.0)
    d = difference_image(np.full((2, 2), 100.0), np.full((2, 2), 100.0))
    assert np.allclose(d, 127.5)


def test_singular():
    assert is_singular(np.diag([1, 1, 1, 1, 1, 0.0]))
    assert not is_singular(np.eye(6))


def test_stop_monitor_reasons():
    m = StopMonitor(StopConfig(max_iter=100, hold=3), gain=1.0)
    small = np.zeros(6)
    assert m.update(0, 0.5, small) is None
    assert m.update(1, 0.5, small) is None
    assert m.update(2, 0.5, small) == StopReason.CONVERGED
    m = StopMonitor(StopConfig(max_iter=1000, stall_patience=10), gain=1.0)
    reasons = [m.update(k, 20.0, small) for k in range(10)]
    assert reasons[-1] == StopReason.STALLED and all(r is None for r in reasons[:-1])
    m = StopMonitor(StopConfig(max_iter=1000, diverge_patience=5), gain=1.0)
    m.update(0, 5.0, np.ones(6))
    reasons = [m.update(k, 50.0, np.ones(6)) for k in range(1, 6)]
    assert reasons[-1] == StopReason.DIVERGED
    m = StopMonitor(StopConfig(max_iter=3), gain=1.0)
    assert [m.update(k, 5.0, np.ones(6)) for k in range(3)][-1] == StopReason.ITERATION_LIMIT
    m = StopMonitor(StopConfig(max_outside=0.2), gain=1.0)
    assert m.check_safety(0.5) == StopReason.ROI_OUT_OF_VOLUME and "outside" in m.message
    assert m.check_safety(0.0, np.diag([1, 1, 1, 1, 1, 0.0])) == StopReason.SINGULAR


def test_config_validation():
    with pytest.raises(ValueError, match="gain"):
        ControlConfig(gain=0)
    with pytest.raises(ValueError, match="law"):
        ControlConfig(law="pid")
    with pytest.raises(ValueError, match="matrix"):
        ControlConfig(matrix="best")
