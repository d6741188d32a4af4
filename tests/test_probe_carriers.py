"""One probe-carrier protocol: the simulated carriers (free probe, Viper arm), the robot adapters
and serve-sim's simulated probe are all :class:`~sonoservo.sim.carriers.ProbeCarrier`, and
``step(v, dt)`` moves the pose by the probe-frame twist, ``T ← T·exp(dt·v)``.

The start pose is far from the identity and the twist rotates, so a carrier composing on the
wrong side (``exp(dt·v)·T``, a twist in the base/world frame) fails."""

from __future__ import annotations

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.bridges.robots import ROBOT_NAMES, RobotInterface, SimRobot
from sonoservo.bridges.serve_sim import SimServerConfig, _Motion
from sonoservo.bridges.igtl import Command
from sonoservo.sim.carriers import ArmProbe, FreeProbe, ProbeCarrier

T0 = se3.pose_from_mm_deg([40.0, -25.0, 60.0, 35.0, -50.0, 120.0])
V = np.array([0.01, -0.02, 0.015, 0.2, -0.1, 0.3])   # m/s, rad/s: within serve-sim's clamps
DT = 0.01

# (pose tolerance on the translation in m, on the rotation entries): exact integrators, and the
# arm, whose joint-space step matches T·exp(dt·v) to second order in dt
EXACT = (1e-12, 1e-12)
ARM = (2e-5, 1e-4)

CARRIERS = {
    "free": (lambda: FreeProbe(T0), EXACT),
    "viper": (lambda: ArmProbe(T0), ARM),
    "sim_robot": (lambda: SimRobot(pose=T0), EXACT),
    "serve_sim": (lambda: _Motion(T0, SimServerConfig()), EXACT),
}


def _assert_pose(T, expected, tol):
    np.testing.assert_allclose(T[:3, 3], expected[:3, 3], rtol=0, atol=tol[0])
    np.testing.assert_allclose(T[:3, :3], expected[:3, :3], rtol=0, atol=tol[1])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_the_wrong_composition_is_outside_every_tolerance():
    good = T0 @ se3.exp_twist(DT * V)
    bad = se3.exp_twist(DT * V) @ T0
    assert np.linalg.norm(bad[:3, 3] - good[:3, 3]) > 10 * ARM[0]
    assert np.abs(bad[:3, :3] - good[:3, :3]).max() > 10 * ARM[1]


@pytest.mark.parametrize("name", list(CARRIERS))
def test_carrier_steps_by_the_body_twist(name):
    make, tol = CARRIERS[name]
    c = make()
    assert isinstance(c, ProbeCarrier)
    P0 = np.array(c.pose())
    np.testing.assert_allclose(P0, T0, atol=1e-12)
    T = P0.copy()
    for k in range(3):  # successive steps compose on the right, each from the pose reached
        expected = T @ se3.exp_twist(DT * V)
        T = np.array(c.step(V, DT))
        _assert_pose(T, expected, tol)
        _assert_pose(np.array(c.pose()), T, EXACT)
    # a different dt scales the step
    expected = T @ se3.exp_twist(0.5 * DT * V)
    _assert_pose(np.array(c.step(V, 0.5 * DT)), expected, tol)


def test_every_robot_adapter_is_a_carrier():
    for cls in ROBOT_NAMES.values():
        assert issubclass(cls, RobotInterface) and issubclass(cls, ProbeCarrier), cls


def test_robot_step_is_send_twist_in_the_probe_frame_then_pose():
    class Recorder(RobotInterface):
        def __init__(self):
            self.calls = []
            self.T = T0.copy()

        def send_twist(self, v, frame="probe", dt=None):
            self.calls.append((np.array(v), frame, dt))
            self.T = self.T @ se3.exp_twist(dt * np.asarray(v))

        def pose(self):
            return self.T.copy()

        def stop(self):
            pass

    r = Recorder()
    T = r.step(V, DT)
    assert len(r.calls) == 1
    v, frame, dt = r.calls[0]
    np.testing.assert_array_equal(v, V)
    assert frame == "probe" and dt == DT
    np.testing.assert_array_equal(T, r.pose())


def test_sim_robot_commands_integrate_through_its_free_probe():
    r = SimRobot(pose=T0, dt=0.04)
    assert isinstance(r.probe, FreeProbe)
    r.send_twist(V)  # the default period
    _assert_pose(r.pose(), T0 @ se3.exp_twist(0.04 * V), EXACT)
    # a base-frame twist is the same motion expressed in the base axes
    r = SimRobot(pose=T0)
    R = T0[:3, :3]
    r.send_twist(np.concatenate([R @ V[:3], R @ V[3:]]), "base", dt=DT)
    _assert_pose(r.pose(), T0 @ se3.exp_twist(DT * V), (1e-12, 1e-12))


def test_serve_sim_commands_integrate_through_its_free_probe():
    # step mode: each twist moves the probe at once by T·exp(d·v)
    m = _Motion(T0, SimServerConfig(integration="step"))
    assert isinstance(m.probe, FreeProbe)
    m.command(Command("twist", 0.0, twist=V, duration=DT), 0.0)
    _assert_pose(m.T, T0 @ se3.exp_twist(DT * V), EXACT)
    # real-time mode: the held twist integrated over the elapsed time
    m = _Motion(T0, SimServerConfig())
    m.advance(0.0)
    m.command(Command("twist", 0.0, twist=V), 0.0)
    m.advance(0.25)
    _assert_pose(m.pose(), T0 @ se3.exp_twist(0.25 * V), (1e-12, 1e-12))
