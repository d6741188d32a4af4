"""The DH arm (Viper s850), its Jacobians and the probe-twist → joint-velocity mapping (eq. 36)."""

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.sim.arm import (
    VIPER850_READY_Q,
    ArmRobot,
    DHLink,
    SerialArm,
    inverse_kinematics,
    joint_velocity,
    probe_mount,
    viper850,
)

A1, D1, A2, A3, D4, D6 = 0.075, 0.335, 0.365, 0.090, 0.405, 0.080


def closed_form_fMe(q):
    """The Viper's forward model in closed form, as written in ViSP's vpViper documentation."""
    q1, q2, q3, q4, q5, q6 = q
    c1, s1, c2, s2 = np.cos(q1), np.sin(q1), np.cos(q2), np.sin(q2)
    c4, s4, c5, s5 = np.cos(q4), np.sin(q4), np.cos(q5), np.sin(q5)
    c6, s6 = np.cos(q6), np.sin(q6)
    c23, s23 = np.cos(q2 + q3), np.sin(q2 + q3)
    R = np.array([
        [c1 * (c23 * (c4 * c5 * c6 - s4 * s6) - s23 * s5 * c6) - s1 * (s4 * c5 * c6 + c4 * s6),
         -c1 * (c23 * (c4 * c5 * s6 + s4 * c6) - s23 * s5 * s6) + s1 * (s4 * c5 * s6 - c4 * c6),
         c1 * (c23 * c4 * s5 + s23 * c5) - s1 * s4 * s5],
        [-s1 * (c23 * (-c4 * c5 * c6 + s4 * s6) + s23 * s5 * c6) + c1 * (s4 * c5 * c6 + c4 * s6),
         -s1 * (c23 * (c4 * c5 * s6 + s4 * c6) - s23 * s5 * s6) - c1 * (s4 * c5 * s6 - c4 * c6),
         s1 * (c23 * c4 * s5 + s23 * c5) + c1 * s4 * s5],
        [s23 * (s4 * s6 - c4 * c5 * c6) - c23 * s5 * c6,
         s23 * (c4 * c5 * s6 + s4 * c6) + c23 * s5 * s6,
         -s23 * c4 * s5 + c23 * c5],
    ])
    r = c23 * (c4 * s5 * D6 - A3) + s23 * (c5 * D6 + D4) + A1 + A2 * c2
    t = np.array([c1 * r - s1 * s4 * s5 * D6, s1 * r + c1 * s4 * s5 * D6,
                  s23 * (A3 - c4 * s5 * D6) + c23 * (c5 * D6 + D4) - A2 * s2 + D1])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def random_q(arm, rng, shrink=0.9):
    mid = (arm.qmin + arm.qmax) / 2
    half = (arm.qmax - arm.qmin) / 2 * shrink
    return mid + rng.uniform(-1, 1, arm.n) * half


def body_fd_jacobian(arm, q, h=1e-6):
    """Central differences of fkine: column i = log(T(q)⁻¹ T(q ± h e_i)) / 2h (body twist)."""
    Ti = se3.inv(arm.fkine(q))
    J = np.empty((6, arm.n))
    for i in range(arm.n):
        e = np.zeros(arm.n)
        e[i] = h
        J[:, i] = (se3.log_pose(Ti @ arm.fkine(q + e)) - se3.log_pose(Ti @ arm.fkine(q - e))) / (2 * h)
    return J


def test_viper_dh_table_reproduces_visp_closed_form():
    arm = viper850()
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 6)
        np.testing.assert_allclose(arm.fkine(q), closed_form_fMe(q), atol=1e-12)


def test_viper_zero_and_ready_configurations_are_sensible():
    arm = viper850()
    T0 = arm.fkine(np.zeros(6))
    np.testing.assert_allclose(T0[:3, :3], np.eye(3), atol=1e-12)  # flange up
    np.testing.assert_allclose(T0[:3, 3], [A1 + A2 - A3, 0.0, D1 + D4 + D6], atol=1e-12)
    Tr = arm.fkine(VIPER850_READY_Q)
    np.testing.assert_allclose(Tr[:3, 2], [0, 0, -1], atol=1e-12)  # flange pointing down
    assert 0.6 < Tr[0, 3] < 0.9 and 0.1 < Tr[2, 3] < 0.4
    assert arm.within_limits(VIPER850_READY_Q, margin=np.deg2rad(10))
    # limits as in ViSP's vpViper850 (degrees)
    np.testing.assert_allclose(np.rad2deg(arm.qmin), [-170, -190, -29, -190, -120, -360])
    np.testing.assert_allclose(np.rad2deg(arm.qmax), [170, 45, 256, 190, 120, 360])


def test_jacobian_matches_finite_differences_all_columns():
    arm = viper850()
    rng = np.random.default_rng(2)
    for q in [VIPER850_READY_Q] + [random_q(arm, rng) for _ in range(5)]:
        J = arm.jacobian(q)
        np.testing.assert_allclose(J, body_fd_jacobian(arm, q), atol=1e-8)
        # base-frame Jacobian: the same motion in base axes
        R = arm.fkine(q)[:3, :3]
        Jb = arm.jacobian_base(q)
        np.testing.assert_allclose(Jb[:3], R @ J[:3], atol=1e-12)
        np.testing.assert_allclose(Jb[3:], R @ J[3:], atol=1e-12)


def test_modified_dh_jacobian_and_equivalence():
    # a random modified-DH arm: its Jacobian too must match finite differences
    rng = np.random.default_rng(3)
    links = [DHLink(*rng.uniform(-1, 1, 4)) for _ in range(6)]
    arm = SerialArm(links, -np.pi * np.ones(6), np.pi * np.ones(6), convention="modified")
    q = rng.uniform(-2, 2, 6)
    np.testing.assert_allclose(arm.jacobian(q), body_fd_jacobian(arm, q), atol=1e-8)
    # one link of each convention against its elementary transforms
    def rx(a):
        T = np.eye(4)
        T[1:3, 1:3] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        return T

    def rz(a):
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        return T

    def tr(x, y, z):
        T = np.eye(4)
        T[:3, 3] = x, y, z
        return T

    off, d, a, al, th = 0.1, 0.2, 0.3, 0.5, 0.7
    std = SerialArm([DHLink(off, d, a, al)], [-3], [3], convention="standard")
    mod = SerialArm([DHLink(off, d, a, al)], [-3], [3], convention="modified")
    np.testing.assert_allclose(std.fkine([th]), rz(th + off) @ tr(0, 0, d) @ tr(a, 0, 0) @ rx(al),
                               atol=1e-12)
    np.testing.assert_allclose(mod.fkine([th]), rx(al) @ tr(a, 0, 0) @ rz(th + off) @ tr(0, 0, d),
                               atol=1e-12)


def test_commanded_probe_twist_is_realised():
    arm = viper850()
    eMp = probe_mount(0.2)
    rng = np.random.default_rng(4)
    for dt in (1e-3, 0.04):
        robot = ArmRobot(arm, VIPER850_READY_Q, eMp=eMp)
        v = np.concatenate([rng.uniform(-0.01, 0.01, 3), np.deg2rad(rng.uniform(-5, 5, 3))])
        T0 = robot.pose()
        T1 = robot.step(v, dt)
        realised = se3.log_pose(se3.inv(T0) @ T1)
        expected = se3.log_pose(se3.exp_twist(dt * v))
        err = np.linalg.norm(realised - expected) / np.linalg.norm(expected)
        assert err < (1e-3 if dt < 0.01 else 0.02), (dt, err)
        assert robot.limited_joints == ()
    # eq. 36 exactly: eJe q̇ = eW_p v away from singularities
    qdot = joint_velocity(arm, VIPER850_READY_Q, v, eMp)
    np.testing.assert_allclose(arm.jacobian(VIPER850_READY_Q) @ qdot, se3.adjoint(eMp) @ v, atol=1e-12)


def test_damping_keeps_qdot_finite_at_wrist_singularity():
    arm = viper850()
    q = VIPER850_READY_Q.copy()
    q[4] = 0.0  # q5 = 0: joints 4 and 6 aligned
    J = arm.jacobian(q)
    U, s, Vt = np.linalg.svd(J)
    assert s[-1] < 1e-9
    v_e = U[:, -1] * 0.05 + U[:, 0] * 0.01  # includes the unrealisable direction
    lam = 0.04
    qdot, info = joint_velocity(arm, q, v_e, damping=lam, sigma_threshold=0.04,
                                qdot_max=1e9, return_info=True)
    assert np.all(np.isfinite(qdot))
    assert np.linalg.norm(qdot) <= np.linalg.norm(v_e) / (2 * lam) + 1e-9
    assert info.damping == pytest.approx(lam, rel=1e-6)
    undamped = joint_velocity(arm, q, v_e, damping=0.0, qdot_max=1e30)
    assert not np.all(np.isfinite(undamped)) or np.linalg.norm(undamped) > 1e6
    # near (not at) the singularity, damping keeps the speed bounded as σ_min → 0
    for q5 in (1e-2, 1e-4, 1e-6):
        q[4] = q5
        qd = joint_velocity(arm, q, v_e, damping=lam, qdot_max=1e9)
        assert np.linalg.norm(qd) <= np.linalg.norm(v_e) / (2 * lam) + 1e-9


def test_speed_saturation_keeps_direction():
    arm = viper850()
    v = np.array([2.0, 0.0, 1.0, 0.0, 3.0, 0.0])  # far too fast
    qdot, info = joint_velocity(arm, VIPER850_READY_Q, v, probe_mount(), return_info=True)
    assert np.max(np.abs(qdot) / arm.qdot_max) == pytest.approx(1.0)
    assert info.speed_scale < 1.0
    np.testing.assert_allclose(qdot, info.qdot_unlimited * info.speed_scale, atol=1e-12)


def test_joint_limit_stops_the_joint_at_its_limit():
    arm = viper850()
    q0 = VIPER850_READY_Q.copy()
    q0[0] = arm.qmax[0] - np.deg2rad(0.5)
    robot = ArmRobot(arm, q0)
    dt = 0.04
    for _ in range(20):
        # the end-effector twist of a pure +q1 motion at 0.2 rad/s
        v = arm.jacobian(robot.q) @ np.array([0.2, 0, 0, 0, 0, 0])
        robot.step(v, dt)
        assert robot.q[0] <= arm.qmax[0] + 1e-12
    assert robot.q[0] == pytest.approx(arm.qmax[0], abs=1e-12)
    assert robot.limited_joints == (0,)
    assert robot.events and "q1" in robot.events[-1][1]
    assert arm.within_limits(robot.q)
    # moving away from the limit is allowed
    v = arm.jacobian(robot.q) @ np.array([-0.2, 0, 0, 0, 0, 0])
    robot.step(v, dt)
    assert robot.q[0] == pytest.approx(arm.qmax[0] - 0.2 * dt, abs=1e-9)
    assert robot.limited_joints == ()
    # margin: the joint stops short of the limit
    q0[0] = arm.qmax[0] - np.deg2rad(3)
    qd = joint_velocity(arm, q0, arm.jacobian(q0) @ np.array([1.0, 0, 0, 0, 0, 0]), dt=dt,
                        joint_margin=np.deg2rad(2))
    assert q0[0] + qd[0] * dt == pytest.approx(arm.qmax[0] - np.deg2rad(2), abs=1e-12)


def test_stop_and_pose():
    arm = viper850()
    T_wb = se3.pose_from_vector([1.0, 0.5, 0.0, 0.0, 0.0, 0.3])
    robot = ArmRobot(arm, VIPER850_READY_Q, eMp=probe_mount(), T_world_base=T_wb)
    np.testing.assert_allclose(robot.pose(), T_wb @ arm.fkine(VIPER850_READY_Q) @ probe_mount())
    robot.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.04)
    assert np.linalg.norm(robot.qdot) > 0
    robot.stop()
    assert robot.stopped and np.all(robot.qdot == 0)


def test_inverse_kinematics_round_trip():
    arm = viper850()
    rng = np.random.default_rng(5)
    q_true = VIPER850_READY_Q + rng.uniform(-0.3, 0.3, 6)
    q, ok = inverse_kinematics(arm, arm.fkine(q_true), VIPER850_READY_Q)
    assert ok
    np.testing.assert_allclose(arm.fkine(q), arm.fkine(q_true), atol=1e-9)


def test_bad_input_is_rejected():
    arm = viper850()
    with pytest.raises(ValueError, match="q must have 6"):
        arm.fkine(np.zeros(5))
    with pytest.raises(ValueError, match="v_probe"):
        joint_velocity(arm, VIPER850_READY_Q, np.zeros(3))
    with pytest.raises(ValueError, match="outside the joint limits"):
        ArmRobot(arm, np.deg2rad([0, 60, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="qmin must be < qmax"):
        SerialArm([DHLink(0, 0, 1, 0)], [1.0], [0.0])
