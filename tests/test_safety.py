"""The safety supervisor: one test per stop and per saturation, the latch, and the robot contract."""

import logging

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.sim.arm import VIPER850_READY_Q, ArmRobot, probe_mount, viper850
from sonoservo.servo.safety import SafetyConfig, SafetySupervisor
from sonoservo.servo.stops import StopReason


class FakeRobot:
    """Records every command; a probe that moves by exp(dt·v)."""

    def __init__(self, T=None):
        self.T = np.eye(4) if T is None else T
        self.commands = []

    def step(self, v, dt):
        self.commands.append(("step", np.array(v, float), dt))
        self.T = self.T @ se3.exp_twist(dt * np.asarray(v))
        return self.T

    def stop(self):
        self.commands.append(("stop", np.zeros(6), 0.0))

    def pose(self):
        return self.T


def sup(**kw):
    base = dict(max_linear_speed=0.05, max_angular_speed=np.deg2rad(30), max_linear_accel=None,
                max_angular_accel=None, max_force=10.0, stale_periods=5, max_roi_outside=0.5)
    base.update(kw)
    return SafetySupervisor(SafetyConfig(**base))


V_OK = np.array([0.01, 0.0, -0.005, 0.0, np.deg2rad(2), 0.0])


def test_nominal_command_passes_unchanged():
    s = sup()
    d = s.check(V_OK, pose=np.eye(4), wrench=np.zeros(6), roi_outside=0.0, visual_error=1.0)
    assert d.ok and d.reason is None and d.saturated == ()
    np.testing.assert_array_equal(d.v, V_OK)
    assert s.events == []


def test_velocity_saturation_scales_the_whole_twist(caplog):
    s = sup()
    v = np.array([0.2, 0.0, 0.0, 0.0, 0.0, np.deg2rad(10)])  # 200 mm/s
    with caplog.at_level(logging.WARNING, logger="sonoservo.servo.safety"):
        d = s.check(v)
    assert d.ok and d.saturated == (StopReason.VELOCITY_LIMIT,)
    assert np.linalg.norm(d.v[:3]) == pytest.approx(0.05)
    np.testing.assert_allclose(d.v, v * 0.25)  # same direction, one factor
    assert "200.0 mm/s" in d.message and "scaled by 0.250" in d.message
    assert s.events[-1].kind == "saturate" and "velocity_limit" in caplog.text
    # the angular limit alone
    d = s.check(np.array([0, 0, 0, np.deg2rad(60), 0, 0]))
    assert d.saturated == (StopReason.VELOCITY_LIMIT,)
    assert np.linalg.norm(d.v[3:]) == pytest.approx(np.deg2rad(30))


def test_acceleration_saturation_ramps_the_command():
    s = sup(max_linear_accel=0.25, max_angular_accel=np.deg2rad(100), period=0.04)
    v = np.array([0.04, 0.0, 0.0, 0.0, 0.0, 0.0])
    sent = []
    for _ in range(6):
        d = s.check(v)
        assert d.ok
        sent.append(d.v[0])
    # 0.25 m/s² × 40 ms = 10 mm/s per period, up to the 40 mm/s command
    np.testing.assert_allclose(sent, [0.01, 0.02, 0.03, 0.04, 0.04, 0.04])
    assert [e.reason for e in s.events] == [StopReason.ACCELERATION_LIMIT] * 3
    # angular change limited too
    d = s.check(np.array([0.04, 0, 0, 0, 0, np.deg2rad(20)]))
    assert d.saturated == (StopReason.ACCELERATION_LIMIT,)
    assert np.rad2deg(d.v[5]) == pytest.approx(4.0)


def test_workspace_stop_current_and_predicted():
    s = sup(workspace_min=(-0.1, -0.1, -0.1), workspace_max=(0.1, 0.1, 0.1))
    T = np.eye(4)
    T[:3, 3] = (0.12, 0.0, 0.0)
    d = s.check(V_OK, pose=T)
    assert not d.ok and d.reason is StopReason.WORKSPACE
    assert "x = 120.0 mm > 100.0 mm" in d.message
    np.testing.assert_array_equal(d.v, np.zeros(6))
    s.reset()
    T[:3, 3] = (0.0999, 0.0, 0.0)  # inside, but the command would cross x = 100 mm
    d = s.check(np.array([0.01, 0, 0, 0, 0, 0]), pose=T)
    assert d.reason is StopReason.WORKSPACE and "would take" in d.message
    s.reset()
    assert s.check(np.array([-0.01, 0, 0, 0, 0, 0]), pose=T).ok  # moving back in is fine


def test_force_limit_stop():
    s = sup(max_force=5.0)
    assert s.check(V_OK, wrench=[0, 4.0, 0, 0, 0, 0]).ok
    d = s.check(V_OK, wrench=[0, 6.0, 1.0, 0, 0, 0])
    assert d.reason is StopReason.FORCE_LIMIT and "6.08 N > 5.00 N" in d.message


def test_stale_image_stop_by_frame_id():
    s = sup(stale_periods=3)
    assert s.check(V_OK, frame_id=0).ok  # arms the watchdog
    for _ in range(3):
        assert s.check(V_OK, frame_id=0).ok  # same frame: 1, 2, 3 periods old
    d = s.check(V_OK, frame_id=0)
    assert d.reason is StopReason.STALE_IMAGE and "4 periods" in d.message
    # new frames keep it alive
    s2 = sup(stale_periods=3)
    for i in range(20):
        assert s2.check(V_OK, frame_id=i).ok


def test_stale_image_stop_by_time_and_frame_calls():
    s = sup(stale_periods=5, period=0.04)
    s.frame("a", timestamp=10.0)
    assert s.check(V_OK, now=10.1).ok
    d = s.check(V_OK, now=10.25)  # 250 ms > 5 × 40 ms
    assert d.reason is StopReason.STALE_IMAGE and "250 ms" in d.message
    # no frame ever reported: the watchdog is not armed
    s2 = sup(stale_periods=1)
    for _ in range(10):
        assert s2.check(V_OK).ok


def test_roi_out_of_volume_stop():
    s = sup(max_roi_outside=0.3)
    assert s.check(V_OK, roi_outside=0.2).ok
    d = s.check(V_OK, roi_outside=0.45)
    assert d.reason is StopReason.ROI_OUT_OF_VOLUME and "45.0 %" in d.message


def test_divergence_stop_by_error_growth_and_by_flag():
    s = sup(divergence_ratio=2.0, divergence_patience=3)
    errors = [10, 5, 4, 9, 3, 9, 9, 9]  # 9 > 2 × 4 once (reset by 3), then three times > 2 × 3
    results = [s.check(V_OK, visual_error=e) for e in errors]
    assert all(r.ok for r in results[:-1])
    assert results[-1].reason is StopReason.DIVERGED
    s2 = sup()
    d = s2.check(V_OK, diverged=True)
    assert d.reason is StopReason.DIVERGED


def test_stop_latches_until_reset_and_is_logged(caplog):
    s = sup(max_force=5.0)
    with caplog.at_level(logging.ERROR, logger="sonoservo.servo.safety"):
        d = s.check(V_OK, wrench=[0, 8.0, 0, 0, 0, 0])
    assert not d.ok and "force_limit" in caplog.text
    d = s.check(V_OK, wrench=np.zeros(6))  # the force went away: still stopped
    assert not d.ok and d.reason is StopReason.FORCE_LIMIT and "reset()" in d.message
    assert np.all(d.v == 0)
    assert [e.kind for e in s.events] == ["stop"]
    s.reset()
    assert s.check(V_OK, wrench=np.zeros(6)).ok


def test_supervise_commands_zero_velocity_on_a_stop():
    s = sup(max_force=5.0)
    robot = FakeRobot()
    d = s.supervise(robot, V_OK, wrench=np.zeros(6))
    assert d.ok and robot.commands[-1][0] == "step"
    np.testing.assert_array_equal(robot.commands[-1][1], V_OK)
    assert robot.commands[-1][2] == pytest.approx(0.04)
    d = s.supervise(robot, V_OK, wrench=[0, 9.0, 0, 0, 0, 0])
    assert not d.ok and robot.commands[-1][0] == "stop"
    n = len(robot.commands)
    s.supervise(robot, V_OK, wrench=np.zeros(6))  # latched: stop again, never a step
    assert len(robot.commands) == n + 1 and robot.commands[-1][0] == "stop"
    assert sum(c[0] == "step" for c in robot.commands) == 1


def test_supervise_an_arm_robot_with_workspace_from_its_pose():
    arm = viper850()
    robot = ArmRobot(arm, VIPER850_READY_Q, eMp=probe_mount(0.2))
    p0 = robot.pose()[:3, 3]
    s = sup(workspace_min=p0 - 0.01, workspace_max=p0 + 0.01)
    v = np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])  # 20 mm/s along x_p
    stops = 0
    for _ in range(50):
        d = s.supervise(robot, v)
        stops += not d.ok
    assert stops > 0 and s.stopped is StopReason.WORKSPACE
    p = robot.pose()[:3, 3]
    assert np.all(p >= p0 - 0.01 - 1e-9) and np.all(p <= p0 + 0.01 + 1e-9)  # never left the box
    assert robot.stopped


def test_non_finite_command_stops_and_bad_config_rejected():
    s = sup()
    d = s.check(np.array([np.nan, 0, 0, 0, 0, 0]))
    assert d.reason is StopReason.ERROR
    with pytest.raises(ValueError, match="max_linear_speed"):
        SafetyConfig(max_linear_speed=-1.0)
    with pytest.raises(ValueError, match="workspace"):
        SafetyConfig(workspace_min=(0, 0, 0), workspace_max=(1, -1, 1))
    with pytest.raises(ValueError, match="v_cmd"):
        s.check(np.zeros(3))
