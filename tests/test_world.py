"""Tests of the simulated world's disturbances: tissue motions (sonoservo.sim.motion,
sonoservo.sim.motion_spec), noise (sonoservo.sim.noise), calibration error (sonoservo.sim.calibration)."""

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.se3 import exp_twist, inv, log_pose, pose_from_mm_deg, vector_from_pose
from sonoservo.sim.calibration import CalibrationError
from sonoservo.sim.motion import (
    BreathingMotion,
    ComposedMotion,
    SinusoidalMotion,
    StaticMotion,
    TrajectoryMotion,
    finite_difference_twist,
    twist_in_frame,
)
from sonoservo.sim.motion_spec import parse_motion
from sonoservo.sim.noise import IntensityNoise, PoseNoise

DEG = np.pi / 180


def _sin():
    return SinusoidalMotion(
        amplitude=[0.004, 0.007, 0.015, 10 * DEG, 20 * DEG, 4 * DEG],
        period=[5, 5, 5, 8, 4, 6],
        phase=[0, 0.3, 0, 1.0, 0, 2.0],
    )


def _breath():
    return BreathingMotion([0.002, 0.010, 0.004, 3 * DEG, 0, 5 * DEG], period=4.0, n=3, inhale_fraction=0.35)


# --------------------------------------------------------------------------------------
# motion profiles
# --------------------------------------------------------------------------------------


def test_static_motion():
    m = StaticMotion()
    np.testing.assert_array_equal(m.pose(3.2), np.eye(4))
    np.testing.assert_array_equal(m.twist(3.2), np.zeros(6))


def test_sinusoid_amplitude_period_and_phase():
    m = SinusoidalMotion([0, 0.007, 0.015, 0, 0, 0], period=5.0)
    np.testing.assert_allclose(m.pose(0.0), np.eye(4), atol=1e-15)
    np.testing.assert_allclose(m.pose(1.25)[:3, 3], [0, 0.007, 0.015], atol=1e-15)  # quarter period
    ts = np.linspace(0, 10, 2001)
    tz = m.poses(ts)[:, 2, 3]
    assert tz.max() == pytest.approx(0.015, rel=1e-6) and tz.min() == pytest.approx(-0.015, rel=1e-6)
    np.testing.assert_allclose(m.pose(0.7), m.pose(5.7), atol=1e-15)
    # rotations: the θu vector follows the sinusoid
    r = SinusoidalMotion([0, 0, 0, 0, 0, 4 * DEG], period=8.0, phase=[0, 0, 0, 0, 0, np.pi / 2])
    np.testing.assert_allclose(vector_from_pose(r.pose(0.0)), [0, 0, 0, 0, 0, 4 * DEG], atol=1e-15)
    np.testing.assert_allclose(vector_from_pose(r.pose(4.0)), [0, 0, 0, 0, 0, -4 * DEG], atol=1e-15)
    # delayed start: held before, moves after
    d = SinusoidalMotion([0, 0, 0.01, 0, 0, 0], period=2.0, start=20.0)
    np.testing.assert_allclose(d.pose(5.0), np.eye(4))
    np.testing.assert_array_equal(d.twist(19.0), np.zeros(6))
    assert d.pose(20.5)[2, 3] == pytest.approx(0.01)


def test_breathing_profile_shape():
    P, f = 4.0, 0.35
    m = BreathingMotion([0, 0.010, 0, 0, 0, 0], period=P, n=2, inhale_fraction=f)
    ts = np.linspace(0, 3 * P, 6001)
    y = m.poses(ts)[:, 1, 3]
    assert y.min() >= -1e-15 and y.max() == pytest.approx(0.010, rel=1e-6)
    np.testing.assert_allclose(m.pose(0.0), np.eye(4), atol=1e-15)  # starts at end-exhale
    assert m.pose(f * P)[1, 3] == pytest.approx(0.010)  # end-inhale after f·P
    np.testing.assert_allclose(y[:2000], y[2000:4000], atol=1e-12)  # periodic
    # asymmetric: the inhale (rise) is shorter than the exhale (fall)
    dy = np.diff(y[:2000])
    assert np.count_nonzero(dy > 0) < 0.4 * 2000 < np.count_nonzero(dy < 0)
    # velocity continuous at end-inhale and end-exhale
    for tc in (f * P, P):
        a, b = m.twist(tc - 1e-7), m.twist(tc + 1e-7)
        assert abs(a[1] - b[1]) < 1e-5
    with pytest.raises(ValueError, match="inhale_fraction"):
        BreathingMotion([0, 0.01, 0, 0, 0, 0], inhale_fraction=1.2)
    with pytest.raises(ValueError, match="n"):
        BreathingMotion([0, 0.01, 0, 0, 0, 0], n=0)


@pytest.mark.parametrize(
    "motion",
    [
        _sin(),
        _breath(),
        ComposedMotion(_sin(), _breath()),
        TrajectoryMotion.from_motion(_sin(), np.linspace(0, 10, 41)),
        SinusoidalMotion([0, 0, 0.01, 0, 0.2, 0], period=3.0, start=1.0),
    ],
    ids=["sin", "breath", "composed", "trajectory", "delayed"],
)
def test_twist_matches_finite_differences(motion):
    for t in (0.13, 1.37, 2.71, 4.44, 7.77):
        fd = finite_difference_twist(motion, t, h=1e-6)
        np.testing.assert_allclose(motion.twist(t), fd, atol=2e-7, err_msg=f"t={t}")
    # and the integration convention M(t+dt) ≈ M(t) exp(dt ξ)
    t, h = 1.9, 1e-4
    pred = motion.pose(t) @ exp_twist(h * motion.twist(t))
    assert np.abs(log_pose(inv(pred) @ motion.pose(t + h))).max() < 1e-7


def test_twist_in_frame_is_the_twist_of_an_attached_frame():
    m = _sin()
    T_vp = pose_from_mm_deg([10, 40, -5, 10, -20, 30])  # probe in the volume
    for t in (0.4, 2.2):
        probe = TrajectoryMotion(np.array([t - 1e-6, t + 1e-6]), np.stack([m.pose(t - 1e-6) @ T_vp,
                                                                            m.pose(t + 1e-6) @ T_vp]))
        np.testing.assert_allclose(twist_in_frame(m.twist(t), T_vp), probe.twist(t), atol=1e-6)


def test_trajectory_csv_round_trip(tmp_path):
    times = np.linspace(0.0, 6.0, 25)
    src = ComposedMotion(_sin(), _breath())
    traj = TrajectoryMotion.from_motion(src, times)
    for fmt in ("pose", "matrix"):
        path = tmp_path / f"traj_{fmt}.csv"
        traj.to_csv(path, fmt=fmt)
        loaded = TrajectoryMotion.from_csv(path)
        for t in times:
            np.testing.assert_allclose(loaded.pose(t), src.pose(t), atol=1e-12)
        # between samples: linear in translation, geodesic (slerp) in rotation
        t0, t1 = times[6], times[7]
        mid = loaded.pose(0.5 * (t0 + t1))
        A, B = src.pose(t0), src.pose(t1)
        np.testing.assert_allclose(mid[:3, 3], 0.5 * (A[:3, 3] + B[:3, 3]), atol=1e-12)
        w = log_pose(np.block([[A[:3, :3].T @ B[:3, :3], np.zeros((3, 1))], [np.zeros((1, 3)), 1]]))[3:]
        expected = A[:3, :3] @ exp_twist(np.concatenate([np.zeros(3), 0.5 * w]))[:3, :3]
        np.testing.assert_allclose(mid[:3, :3], expected, atol=1e-12)
    # parse_motion reads the file too
    assert isinstance(parse_motion(str(tmp_path / "traj_pose.csv")), TrajectoryMotion)
    assert isinstance(parse_motion("csv:" + str(tmp_path / "traj_pose.csv")), TrajectoryMotion)


def test_hand_written_csv_units_comments_and_column_order(tmp_path):
    path = tmp_path / "rec.csv"
    path.write_text("# recorded by hand\n ty, t ,tx,tz,rx,ry,rz\n0,0,0,0,0,0,0\n\n10,2,0,0,0,0,90\n")
    m = TrajectoryMotion.from_csv(path)
    np.testing.assert_allclose(m.pose(1.0)[:3, 3], [0, 0.005, 0])  # 10 mm at t = 2 s, halfway
    np.testing.assert_allclose(vector_from_pose(m.pose(1.0))[3:], [0, 0, 45 * DEG], atol=1e-12)
    np.testing.assert_allclose(m.twist(1.0)[5], 45 * DEG, atol=1e-12)
    # outside the samples: hold, loop or error
    np.testing.assert_allclose(m.pose(5.0), m.pose(2.0))
    np.testing.assert_array_equal(m.twist(5.0), np.zeros(6))
    loop = TrajectoryMotion.from_csv(path, outside="loop")
    np.testing.assert_allclose(loop.pose(3.0), loop.pose(1.0), atol=1e-12)
    with pytest.raises(ValueError, match="outside the recorded range"):
        TrajectoryMotion.from_csv(path, outside="error").pose(2.5)


@pytest.mark.parametrize(
    "text, match",
    [
        ("t,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n1,0,abc,0,0,0,0\n", r"line 3, column 'ty'.*'abc'"),
        ("t,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n1,0,0,0,0,0\n", r"line 3: expected 7 fields, got 6"),
        ("t,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n1,0,0,0,0,0,0\n1,0,0,0,0,0,0\n", r"line 4, column 't'.*increasing"),
        ("t,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n1,0,0,nan,0,0,0\n", r"line 3, column 'tz'.*non-finite"),
        ("t,x,y,z,rx,ry,rz\n0,0,0,0,0,0,0\n", r"line 1: bad header.*unknown column"),
        ("t,tx,ty,tz,rx,ry,rz\n", r"no data line"),
        ("", r"empty"),
        ("t," + ",".join(f"m{r}{c}" for r in range(4) for c in range(4)) + "\n0,2,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1\n",
         r"line 2, columns m00..m22: not a rotation"),
        ("t," + ",".join(f"m{r}{c}" for r in range(4) for c in range(4)) + "\n0,1,0,0,0,0,1,0,0,0,0,1,0,0,0,1,1\n",
         r"line 2, columns m30..m33"),
    ],
)
def test_bad_csv_errors_name_file_line_and_column(tmp_path, text, match):
    path = tmp_path / "bad_motion.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as exc:
        TrajectoryMotion.from_csv(path)
    assert "bad_motion.csv" in str(exc.value)


def test_missing_csv(tmp_path):
    with pytest.raises(ValueError, match="nope.csv"):
        parse_motion(str(tmp_path / "nope.csv"))
    with pytest.raises(ValueError, match="cannot read"):
        TrajectoryMotion.from_csv(tmp_path / "nope.csv")


# --------------------------------------------------------------------------------------
# parse_motion
# --------------------------------------------------------------------------------------


def test_parse_motion_forms():
    assert isinstance(parse_motion("none"), StaticMotion)
    m = parse_motion("sin:ty=7mm,tz=15mm,period=5s")
    assert isinstance(m, SinusoidalMotion)
    np.testing.assert_allclose(m.amplitude, [0, 0.007, 0.015, 0, 0, 0])
    np.testing.assert_allclose(m.period[1:3], 5.0)
    m = parse_motion("sin: tx=1.2cm, rx=4deg, rz=0.1rad, period=8s, phase=90deg, period_rz=2s, phase_tx=0rad, start=20s")
    np.testing.assert_allclose(m.amplitude, [0.012, 0, 0, 4 * DEG, 0, 0.1])
    np.testing.assert_allclose(m.period[[0, 3, 5]], [8, 8, 2])
    np.testing.assert_allclose(m.phase[[0, 3, 5]], [0, np.pi / 2, np.pi / 2])
    assert m.start == 20.0
    b = parse_motion("breath:ty=10mm,period=4000ms,n=3,inhale=0.3")
    assert isinstance(b, BreathingMotion)
    assert (b.period, b.n, b.inhale_fraction) == (4.0, 3, 0.3)
    np.testing.assert_allclose(b.amplitude, [0, 0.01, 0, 0, 0, 0])
    c = parse_motion("breath:ty=10mm,period=4s + sin:tx=2mm,period=30s")
    assert isinstance(c, ComposedMotion) and len(c.motions) == 2


@pytest.mark.parametrize(
    "spec, match",
    [
        ("sin:ty=7,period=5s", r"ty=.*unit"),
        ("sin:ty=7deg,period=5s", r"ty=.*mm"),
        ("sin:rx=7mm,period=5s", r"rx=.*deg"),
        ("sin:ty=7mm", r"missing period"),
        ("sin:ty=7mm,period=-5s", r"must be > 0"),
        ("sin:tw=7mm,period=5s", r"unknown key 'tw'"),
        ("sin:ty=7mm,ty=3mm,period=5s", r"given twice"),
        ("sin:period=5s", r"no non-zero amplitude"),
        ("sin:", r"no parameters"),
        ("wobble:ty=7mm", r"cannot read"),
        ("sin:ty7mm", r"not KEY=VALUE"),
        ("breath:ty=10mm,period=4s,n=1.5", r"n=1.5"),
        ("breath:ty=10mm,period=4s,inhale=2", r"inhale"),
        ("breath:ty=10mm,period=4s,period_ty=2s", r"unknown key"),
    ],
)
def test_parse_motion_errors(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_motion(spec)


# --------------------------------------------------------------------------------------
# noise
# --------------------------------------------------------------------------------------


def test_intensity_noise_statistics_and_determinism():
    img = np.full((4, 200, 250), 100.0, dtype=np.float32)
    noisy = IntensityNoise(3.0, seed=1).apply(img)
    assert noisy.dtype == np.float32 and noisy.shape == img.shape
    assert np.all(img == 100.0)  # input untouched
    d = noisy.astype(np.float64) - 100.0
    assert d.var() == pytest.approx(3.0, rel=0.02)
    assert abs(d.mean()) < 0.01
    np.testing.assert_array_equal(IntensityNoise(3.0, seed=1).apply(img), noisy)
    assert not np.array_equal(IntensityNoise(3.0, seed=2).apply(img), noisy)


def test_intensity_noise_inplace_out_buffer_and_clip():
    n = IntensityNoise(3.0, seed=3)
    img = np.full((50, 60), 10.0, dtype=np.float32)
    res = n.apply(img, inplace=True)
    assert res is img and not np.all(img == 10.0)
    buf = n._buf
    n(img, inplace=True)
    assert n._buf is buf  # noise buffer reused for equal shapes
    out = np.empty((50, 60), dtype=np.float32)
    assert n.apply(np.zeros((50, 60), np.float32), out=out) is out
    c = IntensityNoise(3.0, seed=4, clip=(0, 255)).apply(np.zeros((100, 100), np.float32))
    assert c.min() == 0.0 and c.max() > 0
    assert np.array_equal(IntensityNoise(0.0).apply(img), img)
    with pytest.raises(ValueError, match="float"):
        n.apply(np.zeros((3, 3), np.uint8), inplace=True)
    with pytest.raises(ValueError, match="variance"):
        IntensityNoise(-1.0)


def test_pose_noise_statistics():
    pn = PoseNoise(3e-3, 1 * DEG, seed=5)
    T = pose_from_mm_deg([10, 20, 30, 5, -5, 10])
    samples = np.array([log_pose(inv(T) @ pn.perturb(T)) for _ in range(4000)])
    std = samples.std(axis=0)
    np.testing.assert_allclose(std, [3e-3] * 3 + [DEG] * 3, rtol=0.06)
    assert np.abs(samples.mean(axis=0) / std).max() < 0.1
    a = PoseNoise(seed=9).perturb(T)
    np.testing.assert_array_equal(a, PoseNoise(seed=9).perturb(T))
    with pytest.raises(ValueError, match="sigma_translation"):
        PoseNoise(-1.0)


# --------------------------------------------------------------------------------------
# calibration error
# --------------------------------------------------------------------------------------


def test_calibration_error_transform_and_poses():
    v = se3.vector_from_mm_deg([5, -5, 5, 5, 5, -5])
    err = CalibrationError(v)
    assert err.vector == tuple(float(x) for x in v)
    # bit-identical to the tasks' own ΔT = se3.pose_from_vector(calibration_error)
    np.testing.assert_array_equal(err.transform, se3.pose_from_vector(np.asarray(v)))
    np.testing.assert_allclose(err.transform, pose_from_mm_deg([5, -5, 5, 5, 5, -5]))
    T_ee = pose_from_mm_deg([400, 100, 300, 10, 20, 30])
    T_img = err.true_image_pose(T_ee)
    np.testing.assert_array_equal(T_img, T_ee @ se3.pose_from_vector(np.asarray(v)))
    # the true image frame expressed in the end-effector frame is ΔT
    np.testing.assert_allclose(inv(T_ee) @ T_img, err.transform, atol=1e-12)
    np.testing.assert_array_equal(err.ee_pose(T_img), T_img @ se3.inv(err.transform))
    np.testing.assert_allclose(err.ee_pose(T_img), T_ee, atol=1e-12)
    np.testing.assert_array_equal(CalibrationError().transform, np.eye(4))
    np.testing.assert_array_equal(CalibrationError().true_image_pose(T_ee), T_ee)
    err.transform[0, 3] = 1.0  # a copy: the error is immutable
    np.testing.assert_array_equal(err.transform, se3.pose_from_vector(np.asarray(v)))
    assert CalibrationError(list(v)) == err and hash(CalibrationError(list(v))) == hash(err)
    with pytest.raises(ValueError, match="6 finite numbers"):
        CalibrationError((1, 2))
    with pytest.raises(ValueError, match="6 finite numbers"):
        CalibrationError([0, 0, np.nan, 0, 0, 0])


def test_random_calibration_error():
    errs = [CalibrationError.random(np.random.default_rng(s), 5e-3, 5 * DEG) for s in range(40)]
    for e in errs:
        np.testing.assert_allclose(np.abs(se3.mm_deg_from_vector(e.vector)), 5.0)
    signs = np.sign([e.vector for e in errs])
    assert np.all((signs > 0).any(axis=0)) and np.all((signs < 0).any(axis=0))
    assert CalibrationError.random(3, 5e-3, 5 * DEG) == CalibrationError.random(3, 5e-3, 5 * DEG)
    # the signs are those of random_signs, drawn as the domain study always drew them
    rng_a, rng_b, rng_c = (np.random.default_rng([0, 5000, 8000, 1]) for _ in range(3))
    s = CalibrationError.random_signs(rng_a)
    assert s == tuple(int(x) for x in rng_b.choice([-1, 1], size=6)) and all(type(x) is int for x in s)
    e = CalibrationError.random(rng_c, [1e-3, 2e-3, 3e-3], 0.01)
    np.testing.assert_array_equal(e.vector, np.asarray(s) * [1e-3, 2e-3, 3e-3, 0.01, 0.01, 0.01])
    assert rng_a.integers(2**62) == rng_c.integers(2**62)  # same draws consumed
    with pytest.raises(ValueError, match="≥ 0"):
        CalibrationError.random(0, -1e-3, 0.0)
