"""Contact, force sensing, gravity compensation and the force/vision law (eq. 32–35)."""

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo.force import (
    GRAVITY,
    SELECT_Y,
    ContactModel,
    ForceTorqueSensor,
    contact_frame,
    contact_wrench,
    force_control_velocity,
    force_transform,
    fuse,
    gravity_compensate,
    roi_shift_pixels,
    transducer_face,
)


def random_pose(rng, t_scale=0.2):
    return se3.pose_from_vector(np.concatenate([rng.uniform(-t_scale, t_scale, 3),
                                                rng.uniform(-2, 2, 3)]))


# Probe pointing down: y_p = −z_world, x_p = x_world, z_p = y_world (right-handed).
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def probe_down(height_of_tip, tip_p):
    T = np.eye(4)
    T[:3, :3] = R_DOWN
    T[:3, 3] = np.array([0.0, 0.0, height_of_tip]) - R_DOWN @ tip_p
    return T


def test_force_transform_is_the_dual_of_the_twist_transform():
    rng = np.random.default_rng(0)
    Tab, Tbc = random_pose(rng), random_pose(rng)
    F = force_transform(Tab)
    np.testing.assert_allclose(F, se3.adjoint(se3.inv(Tab)).T, atol=1e-12)
    np.testing.assert_allclose(force_transform(Tab @ Tbc), F @ force_transform(Tbc), atol=1e-12)
    H_b, xi_b = rng.normal(size=6), rng.normal(size=6)
    # power is frame independent: H_a · ξ_a = H_b · ξ_b
    assert (F @ H_b) @ (se3.adjoint(Tab) @ xi_b) == pytest.approx(H_b @ xi_b, rel=1e-12)


def test_wrench_transfer_contact_to_sensor_and_back():
    rng = np.random.default_rng(1)
    T_s_p = random_pose(rng, 0.1)
    tip_p = np.array([0.0, -0.075, 0.0])
    T_s_pc = T_s_p @ contact_frame(tip_p)
    f_pc = np.array([0.3, 2.0, -0.5])
    H_pc = np.concatenate([f_pc, np.zeros(3)])  # a pure force at the contact point
    sensor = ForceTorqueSensor(mass=0.0, force_noise=0.0, torque_noise=0.0)
    H_s = sensor.measure(np.eye(3), H_pc, T_s_pc)
    R, t = T_s_pc[:3, :3], T_s_pc[:3, 3]
    np.testing.assert_allclose(H_s[:3], R @ f_pc, atol=1e-12)
    np.testing.assert_allclose(H_s[3:], np.cross(t, R @ f_pc), atol=1e-12)  # lever arm
    assert np.linalg.norm(H_s[3:]) > 0.01
    back = contact_wrench(H_s, T_s_pc, np.eye(3), 0.0, np.zeros(3))
    np.testing.assert_allclose(back, H_pc, atol=1e-12)


@pytest.mark.parametrize("seed", [2, 3, 4, 5, 6])
def test_gravity_compensation_removes_the_probe_weight(seed):
    rng = np.random.default_rng(seed)
    R_ws = random_pose(rng)[:3, :3]
    mass, com = 0.35, np.array([0.01, -0.02, 0.06])
    sensor = ForceTorqueSensor(mass=mass, com_s=com, force_noise=0.0, torque_noise=0.0)
    raw = sensor.measure(R_ws)
    assert np.linalg.norm(raw[:3]) == pytest.approx(mass * 9.81, rel=1e-12)
    np.testing.assert_allclose(raw[:3], R_ws.T @ (mass * GRAVITY), atol=1e-12)
    np.testing.assert_allclose(gravity_compensate(raw, R_ws, mass, com), np.zeros(6), atol=1e-12)
    # with a contact force too, only the contact remains (eq. 32)
    T_s_pc = contact_frame([0.0, 0.0, 0.15])
    H_pc = np.array([0.0, 0.0, 1.5, 0.0, 0.0, 0.0])
    meas = sensor.measure(R_ws, H_pc, T_s_pc)
    np.testing.assert_allclose(contact_wrench(meas, T_s_pc, R_ws, mass, com), H_pc, atol=1e-12)


def test_gravity_compensation_with_noise_is_unbiased():
    rng = np.random.default_rng(7)
    R_ws = random_pose(rng)[:3, :3]
    sensor = ForceTorqueSensor(mass=0.3, com_s=(0, 0, 0.05), force_noise=0.05, torque_noise=0.003,
                               seed=8)
    H = np.array([gravity_compensate(sensor.measure(R_ws), R_ws, 0.3, (0, 0, 0.05))
                  for _ in range(2000)])
    assert np.all(np.abs(H.mean(0)[:3]) < 4 * 0.05 / np.sqrt(2000))
    assert H.std(0)[:3] == pytest.approx([0.05] * 3, rel=0.1)


def test_contact_model_force_direction_and_magnitude():
    tip = np.array([0.0, -0.07, 0.0])
    contact = ContactModel(point=(0, 0, 0), normal=(0, 0, 2.0), stiffness=1000.0, damping=0.0,
                           tip_p=tip)
    assert contact.wrench(probe_down(0.001, tip)) == pytest.approx(np.zeros(6))  # 1 mm above
    H = contact.wrench(probe_down(-0.005, tip))  # 5 mm deep
    np.testing.assert_allclose(H, [0, 5.0, 0, 0, 0, 0], atol=1e-12)  # pressing along +y_p
    # tilted probe: the force stays along the surface normal (friction-free)
    T = probe_down(-0.005, tip) @ se3.exp_twist([0, 0, 0, 0, 0, np.deg2rad(20)])
    H = contact.wrench(T)
    f_world = T[:3, :3] @ H[:3]
    np.testing.assert_allclose(f_world / np.linalg.norm(f_world), [0, 0, -1], atol=1e-12)
    assert abs(H[0]) > 0.1  # a lateral component in F_p
    # damping adds c·δ̇ while pressing in
    c = ContactModel(stiffness=1000.0, damping=3.0, tip_p=tip)
    v_in = np.array([0, 0.01, 0, 0, 0, 0])  # 10 mm/s along +y_p, into the tissue
    assert c.force_magnitude(probe_down(-0.005, tip), v_in) == pytest.approx(5.0 + 0.03)
    with pytest.raises(ValueError, match="stiffness"):
        ContactModel(stiffness=-1.0)


def simulate_force_loop(F_star, k, k_hat=1000.0, gain=5.0, dt=0.04, T_end=15.0, c=2.0,
                        noise=0.0, seed=0):
    """Probe in free flight above the phantom, driven along y_p by eq. 34 through the F/T
    sensor (gravity + noise), gravity compensation and eq. 32, at 25 Hz."""
    tip_p = np.array([0.0, -0.075, 0.0])
    contact = ContactModel(stiffness=k, damping=c, tip_p=tip_p)
    T_s_p = se3.pose_from_vector([0.0, -0.12, 0.0, 0.0, 0.0, 0.0])  # sensor behind the probe
    T_s_pc = T_s_p @ contact_frame(tip_p)
    T_p_s = se3.inv(T_s_p)
    mass, com = 0.3, np.array([0.0, 0.06, 0.0])
    sensor = ForceTorqueSensor(mass=mass, com_s=com, force_noise=noise, torque_noise=noise / 20,
                               seed=seed)
    T = probe_down(0.003, tip_p)  # tip 3 mm above the surface
    v = np.zeros(6)
    forces = []
    for _ in range(int(round(T_end / dt))):
        H_pc = contact.wrench(T, v)
        R_ws = (T @ T_p_s)[:3, :3]
        H_s = sensor.measure(R_ws, H_pc, T_s_pc)
        H = contact_wrench(H_s, T_s_pc, R_ws, mass, com)
        v = fuse(force_control_velocity(H, F_star, gain, k_hat), np.zeros(6))
        T = T @ se3.exp_twist(dt * v)
        forces.append(contact.force_magnitude(T, v))
    return np.array(forces)


@pytest.mark.parametrize("F_star", [1.0, 3.0])
@pytest.mark.parametrize("k", [200.0, 2000.0])
def test_contact_force_settles_at_the_set_point_without_oscillation(F_star, k):
    f = simulate_force_loop(F_star, k)  # k̂ = 1000 N/m: stiffness off by 5× either way
    touch = int(np.argmax(f > 0))
    assert touch > 0  # it started in free flight
    assert np.max(f) <= F_star * 1.01  # overshoot below 1 %
    assert np.all(np.diff(f[touch:]) >= -1e-3 * F_star)  # monotone approach
    assert abs(f[-1] - F_star) < 0.005 * F_star
    settle = touch + int(np.argmax(np.abs(f[touch:] - F_star) < 0.02 * F_star))
    assert settle * 0.04 < 8.0


def test_contact_force_with_sensor_noise():
    F_star = 1.0
    f = simulate_force_loop(F_star, 1000.0, noise=0.03, seed=3)
    tail = f[-100:]
    assert abs(tail.mean() - F_star) < 0.02
    assert tail.std() < 0.05
    assert np.max(f) < F_star + 0.2


def test_force_law_sign_and_fusion():
    v = force_control_velocity(np.array([0, 0.5, 0, 0, 0, 0]), 1.0, gain=2.0, k_hat=500.0)
    np.testing.assert_allclose(v, [0, 2.0 / 500.0 * 0.5, 0, 0, 0, 0])  # too light: push in (+y)
    assert force_control_velocity(1.5, np.array([0, 1.0, 0, 0, 0, 0]), 2.0, 500.0)[1] < 0
    v_p = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    v_f = np.array([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    np.testing.assert_allclose(fuse(v_f, v_p), [1.0, 20.0, 3.0, 4.0, 5.0, 6.0])
    np.testing.assert_allclose(fuse(v_f, v_p, np.eye(6)), v_f)
    np.testing.assert_allclose(SELECT_Y, np.diag([0, 1, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="k_hat"):
        force_control_velocity(0.0, 1.0, 1.0, 0.0)


def test_roi_shift_follows_the_anatomy():
    probe = Probe2D()
    sy = probe.pixel_size[1]
    # an anatomical point imaged at row 140
    v_row = 140
    y = sy * (v_row - probe.v0)
    dy = 0.0061  # the probe advances 6.1 mm along +y_p
    new_row = (y - dy) / sy + probe.v0  # the fixed point's row afterwards
    shift = roi_shift_pixels(dy, sy)
    assert shift == -10  # 6.1 mm / 0.6 mm = 10.2 rows up
    assert abs((v_row + shift) - new_row) <= 0.5 + 1e-12
    assert roi_shift_pixels(-0.003, sy) == 5  # probe lifted: anatomy moves down
    assert probe.roi.shifted(dv=shift).v == probe.roi.v - 10
    np.testing.assert_allclose(transducer_face(probe), [0, -probe.v0 * sy, 0])
