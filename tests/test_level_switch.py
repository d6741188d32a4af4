"""A coarse-to-fine level switch must not undo convergence (docs/METHOD.md §1c).

At a switch of the pre-filter σ the on-line gz estimator used to start again with its open-loop
elevation motion (n_init periods out and back at init_speed: 4 mm by default) and threw a
converged probe out of the basin; it now carries its gz map to the new σ (rescaled by the ratio
of the in-plane gradient RMS, ``FeatureConfig.c2f_online="carry"``), the law stays closed-loop
and a small elevation excursion (−a, +2a, −a; a = 0.6·d0) gives it one sample at the new σ. The positioning runs use the small phantom and probe of tests/test_positioning.py
with a two-level schedule (4 then 2 mm); the estimator's carry is checked on synthetic images.
"""

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.features.online import OnlineGradientEstimator
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo import IntensityServo, ServoConfig
from sonoservo.servo.schedule import CoarseToFine, switch_excursion
from sonoservo.servo.stops import StopConfig, StopReason
from sonoservo.sim.carriers import FreeProbe

PS = (0.5e-3, 0.5e-3)     # pixel size of the synthetic ROI (m)
MAX_GROWTH = (0.5, 0.5)   # mm, deg: the acceptance of issue 12 item 1


@pytest.fixture(scope="module")
def small():
    return default_phantom("small")


def _run(volume, gradient, start=(1.5, -1.0, 1.0, -1.0, 1.0, 1.0), max_iter=800, schedule=None, **fc):
    """Servo a free probe from ``start`` (mm, deg) with the schedule 4 → 2 mm (or the
    :class:`CoarseToFine` ``schedule`` on these σ); returns the commands, the pose error
    (mm, deg) (n, 6) at each of their frames and the servo."""
    fc = FeatureConfig(gradient=gradient, smoothing=(4e-3, 2e-3), **fc)
    sensor = make_sensor(volume, "2d", fc, probe=Probe2D(width=90, height=90, roi_size=(60, 80)))
    servo = IntensityServo(sensor, ServoConfig(period=0.04, stop=StopConfig(max_iter=max_iter)))
    if schedule is not None:
        servo.schedule = schedule
    servo.set_desired(np.eye(4))
    probe = FreeProbe(se3.pose_from_mm_deg(start))
    cmds, errors, T_prev = [], [], None
    for _ in range(max_iter):
        T = probe.pose().copy()
        cmd = servo.step(T, odometry=None if T_prev is None else se3.inv(T_prev) @ T)
        cmds.append(cmd)
        errors.append(se3.mm_deg_from_pose(T))
        if cmd.stop:
            break
        probe.step(cmd.twist, 0.04)
        T_prev = T
    return cmds, np.array(errors), servo


def switch_growth(errors, sigmas):
    """Per switch of σ: (growth of ‖t‖ in mm, growth of ‖θu‖ in deg) of the largest pose error
    from the switch to the next one (or the end) over the error of the last frame before it.

    >>> e = np.zeros((4, 6)); e[2, 2] = 4.0
    >>> switch_growth(e, [8, 8, 4, 4])
    [(4.0, 0.0)]
    """
    errors = np.asarray(errors, float)
    sw = [i for i in range(1, len(sigmas)) if sigmas[i] != sigmas[i - 1]] + [len(sigmas)]
    out = []
    for i, end in zip(sw[:-1], sw[1:]):
        t = np.linalg.norm(errors[i:end, :3], axis=1).max() - np.linalg.norm(errors[i - 1, :3])
        r = np.linalg.norm(errors[i:end, 3:], axis=1).max() - np.linalg.norm(errors[i - 1, 3:])
        out.append((float(t), float(r)))
    return out


@pytest.mark.parametrize("gradient", ["online", "filters"])
def test_a_level_switch_keeps_the_pose_error(small, gradient):
    cmds, err, servo = _run(small, gradient)
    last = cmds[-1]
    assert last.reason == StopReason.CONVERGED, (last.reason, last.message, err[-1])
    sigmas = [c.sigma for c in cmds]
    assert sigmas[0] == 4e-3 and sigmas[-1] == 2e-3
    growth = switch_growth(err, sigmas)
    assert len(growth) == 1, growth
    dt, dr = growth[0]
    assert dt <= MAX_GROWTH[0] and dr <= MAX_GROWTH[1], (growth, err[[c.switched for c in cmds].index(True)])
    k1 = [c.iteration for c in cmds if c.switched][0]
    # no open-loop motion after the switch: the law commands every step at the new σ
    assert not any(c.open_loop for c in cmds[k1 + 1:])
    assert np.all(np.abs(err[-1, :3]) < 0.05) and np.all(np.abs(err[-1, 3:]) < 0.1), err[-1]
    assert cmds[k1].reason is None and cmds[k1 - 1].visual_error < 1.0   # (the coarse level converged)


def test_a_switch_before_convergence_keeps_the_pose_error_and_resamples_gz(small):
    # a schedule that leaves σ = 4 mm while the probe is still far (it advances after 25
    # iterations that do not divide the error by 100: 25 iterations into the law): the carried
    # gz and the excursion (−a, +2a, −a) that gives the estimator a sample at 2 mm
    sch = CoarseToFine((4e-3, 2e-3), patience=25, min_rel_decrease=0.99)
    cmds, err, servo = _run(small, "online", schedule=sch)
    assert cmds[-1].reason == StopReason.CONVERGED, (cmds[-1].reason, err[-1])
    k1 = [c.iteration for c in cmds if c.switched][0]
    assert np.linalg.norm(err[k1, :3]) > 0.3, err[k1]   # the switch came well before convergence
    growth = switch_growth(err, [c.sigma for c in cmds])
    assert len(growth) == 1 and growth[0][0] <= MAX_GROWTH[0] and growth[0][1] <= MAX_GROWTH[1], growth
    assert not any(c.open_loop for c in cmds[k1 + 1:])
    est = servo.sensor.estimator
    assert est.n_samples >= 1                           # samples at the new σ
    a = 0.6 * est.d0
    vz = [c.twist[2] for c in cmds[k1 + 1:k1 + 4]]      # the law's twist + (−a, +2a, −a)/dt
    assert vz[1] - vz[0] == pytest.approx(3 * a / 0.04, rel=0.2), vz
    assert vz[1] - vz[2] == pytest.approx(3 * a / 0.04, rel=0.2), vz
    assert np.all(np.abs(err[-1, :3]) < 0.05) and np.all(np.abs(err[-1, 3:]) < 0.1), err[-1]


def test_restart_is_still_available(small):
    # c2f_online="restart": the estimator starts again at the new σ with its open-loop motion
    cmds, err, _ = _run(small, "online", c2f_online="restart")
    k1 = [c.iteration for c in cmds if c.switched][0]
    fc = FeatureConfig()
    n_open = 2 * fc.n_init
    assert all(c.open_loop for c in cmds[k1 + 1:k1 + 1 + n_open])
    assert cmds[-1].reason == StopReason.CONVERGED


# -- the estimator's carry (synthetic images) ------------------------------------------------
def _roi(nv=6, nu=8):
    x = (np.arange(nu) - (nu - 1) / 2) * PS[0]
    y = 0.01 + (np.arange(nv) - (nv - 1) / 2) * PS[1]
    return np.meshgrid(x, y)


def _texture(est, scale=1.0, seed=0):
    """A smooth random image of the estimator's input shape (ROI + margin), grey levels."""
    nv, nu = est.shape
    m = est.margin
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:nv + 2 * m, 0:nu + 2 * m]
    a, b, c = rng.normal(size=3)
    img = 100 + 20 * np.sin(0.3 * u + a) + 15 * np.cos(0.25 * v + b) + 5 * np.sin(0.2 * (u + v) + c)
    return (scale * img).astype(np.float32)


def test_carried_state_and_adopt_rescale_by_the_inplane_gradient():
    x, y = _roi()
    old = OnlineGradientEstimator(x, y, PS)
    img = _texture(old)
    gx, gy, _ = old.update(img)
    gz_learnt = np.linspace(1e4, 3e4, x.size, dtype=np.float32).reshape(x.shape)
    old._gz[...] = gz_learnt                    # as if learnt at the old σ
    gz, rms = old.carried_state()
    assert np.array_equal(gz, gz_learnt) and gz is not old.gz
    assert rms == pytest.approx(np.sqrt((np.mean(gx.astype(float) ** 2) + np.mean(gy.astype(float) ** 2)) / 2))
    new = OnlineGradientEstimator(x, y, PS)
    new.adopt(gz, rms)
    assert new.n_samples == 0 and np.array_equal(new.gz, gz_learnt)
    # the first image at the new σ has twice the in-plane gradient: gz doubles, once
    _, _, gz1 = new.update(2.0 * img)
    np.testing.assert_allclose(gz1, 2.0 * gz_learnt, rtol=1e-5)
    _, _, gz2 = new.update(2.0 * img, np.eye(4))   # no motion: kept, not rescaled again
    np.testing.assert_allclose(gz2, 2.0 * gz_learnt, rtol=1e-3)   # (the identity warp blurs the edge a little)
    assert new.n_samples == 0


def test_adopt_without_a_reference_keeps_the_map_and_then_learns():
    x, y = _roi()
    est = OnlineGradientEstimator(x, y, PS)
    _, rms = est.carried_state()
    assert rms == 0.0                           # no image yet: nothing to rescale by
    est.adopt(np.full(x.shape, 5e4, np.float32), rms)
    img = _texture(est)
    np.testing.assert_array_equal(est.update(img)[2], 5e4)
    # an elevation step beyond d0 with a uniform change of 10 grey levels per mm: gz re-estimated
    step = np.eye(4)
    step[2, 3] = 1e-3
    gz = est.update(img + np.float32(10.0), step)[2]
    assert est.n_samples == 1
    np.testing.assert_allclose(gz, 1e4, rtol=1e-3)


def test_adopt_refuses_a_wrong_map():
    x, y = _roi()
    est = OnlineGradientEstimator(x, y, PS)
    with pytest.raises(ValueError, match=r"shape \(6, 8\)"):
        est.adopt(np.zeros((5, 8)))
    with pytest.raises(ValueError, match="finite"):
        est.adopt(np.full(x.shape, np.nan))
    with pytest.raises(ValueError, match="inplane_rms"):
        est.adopt(np.zeros(x.shape), -1.0)


def test_rekey_makes_the_next_image_the_keyframe():
    x, y = _roi()
    est = OnlineGradientEstimator(x, y, PS)
    img = _texture(est)
    est.update(img)
    step = np.eye(4)
    step[2, 3] = 0.3e-3                         # below d0 = 0.5 mm: no sample
    est.update(img + np.float32(3.0), step)
    est.rekey()                                 # this image (at −a) is the new keyframe
    est.update(img + np.float32(3.0), step)     # the odometry of a re-keyed image is ignored
    assert est.n_samples == 0
    est.update(img + np.float32(9.0), step @ step)   # 0.6 mm from the keyframe: one sample
    assert est.n_samples == 1
    np.testing.assert_allclose(est.gz, 6.0 / 0.6e-3, rtol=1e-3)


def test_switch_excursion_goes_out_across_and_back():
    a, dt = 0.36e-3, 0.04
    z = np.cumsum([switch_excursion(j, a, dt) * dt for j in range(6)])
    np.testing.assert_allclose(z, [-a, a, 0, 0, 0, 0], atol=1e-12)
    assert switch_excursion(1, 0.0, dt) == 0.0
    with pytest.raises(ValueError, match="amplitude"):
        switch_excursion(0, -1e-3, dt)
    with pytest.raises(ValueError, match="period"):
        switch_excursion(0, 1e-3, 0.0)
    with pytest.raises(ValueError, match="j"):
        switch_excursion(-1, 1e-3, dt)


def test_c2f_fields_are_checked():
    assert FeatureConfig().c2f_online == "carry" and FeatureConfig().c2f_excursion is None
    with pytest.raises(ValueError, match="c2f_online must be 'carry' or 'restart', got 'keep'"):
        FeatureConfig(c2f_online="keep")
    with pytest.raises(ValueError, match="c2f_excursion must be ≥ 0 m"):
        FeatureConfig(c2f_excursion=-1e-3)
