"""The steepest descent of the coarse levels (``ControlConfig.coarse_law`` "descent"; docs/MODEL.md
§5.7, docs/METHOD.md §1d): the law against its formula, a descent of the real cost of rendered
images, the servo using it only at the coarse levels of σ ≥ descent_sigma, a run through the
switch that converges, and the options' checks."""

import json

import numpy as np
import pytest
from conftest import SMALL_PROBE

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo import IntensityServo, ServoConfig
from sonoservo.servo.interaction import normal_equations
from sonoservo.servo.laws import ControlConfig, check_coarse_law, control_velocity, descent_velocity
from sonoservo.servo.stops import StopConfig
from sonoservo.tasks.positioning import PositioningConfig

PROBE = dict(width=90, height=90, roi_size=(60, 80))


@pytest.fixture(scope="module")
def small():
    return default_phantom("small")


def test_the_law_is_the_block_scaled_gradient_and_a_descent_direction():
    rng = np.random.default_rng(3)
    for _ in range(20):
        A = rng.standard_normal((50, 6)) * np.r_[[2e3] * 3, [40.0] * 3]   # metres and radians columns
        H, b = A.T @ A, A.T @ rng.standard_normal(50)
        v = descent_velocity(H, b, 0.7)
        ht, hw = np.trace(H[:3, :3]) / 3, np.trace(H[3:, 3:]) / 3
        assert np.allclose(v, -0.7 * np.r_[b[:3] / ht, b[3:] / hw])
        assert b @ v < 0                                       # the cost ½‖e‖² decreases along v
        assert np.allclose(descent_velocity(9 * H, 9 * b, 0.7), v)   # invariant to the image contrast
    D = np.diag([5.0, 5, 5, 2, 2, 2])
    assert np.allclose(descent_velocity(D, np.arange(6.0), 1.0), control_velocity(D, np.arange(6.0), 1.0))
    with pytest.raises(np.linalg.LinAlgError, match="no curvature"):
        descent_velocity(np.diag([0.0, 0, 0, 1, 1, 1]), np.ones(6), 1.0)


def test_a_step_along_it_lowers_the_cost_of_the_rendered_images(small):
    """From 2 mm / 3° away at σ = 4 mm, a small step along the descent twist lowers the mean
    squared grey-level error of the rendered ROI by what its first-order prediction says."""
    fc = FeatureConfig(gradient="filters", smoothing=(4e-3,))
    sensor = make_sensor(small, "2d", fc, probe=Probe2D(**PROBE))
    s_star = sensor.observe(np.eye(4), gradient=False).s.copy()
    T = se3.pose_from_mm_deg([2.0, -1.0, 1.0, 2.0, -2.0, 1.0])
    ob = sensor.observe(T)
    e = (ob.s - s_star).astype(np.float32)
    H, b = normal_equations(ob.gx, ob.gy, ob.gz, sensor.x, sensor.y, np.zeros_like(sensor.x), e)
    v = descent_velocity(H, b, 1.0)
    f = lambda P: float(np.mean((sensor.observe(P, gradient=False).s - s_star) ** 2))   # noqa: E731
    dt = 0.005
    predicted = 2.0 * dt * float(b @ v) / e.size                # d/dt of mean(e²) along v, × dt
    actual = f(T @ se3.exp_twist(dt * v)) - f(T)
    assert actual < 0 and 0.9 < actual / predicted < 1.1, (actual, predicted)


def _servo(volume, smoothing=(4e-3, 2e-3), **control):
    fc = FeatureConfig(gradient="filters", smoothing=smoothing)
    sensor = make_sensor(volume, "2d", fc, probe=Probe2D(**PROBE))
    cc = ControlConfig(**{"coarse_law": "descent", "descent_sigma": 3e-3, **control})
    servo = IntensityServo(sensor, ServoConfig(control=cc, period=0.04, stop=StopConfig(max_iter=900)))
    servo.set_desired(np.eye(4))
    return servo


def _normal_equations(servo):
    ob = servo.observation
    e = (ob.s - servo.s_star).astype(np.float32)
    sx, sy = servo.sensor.x, servo.sensor.y
    return normal_equations(ob.gx, ob.gy, ob.gz, sx, sy, np.zeros_like(sx), e)


def test_the_servo_descends_at_the_coarse_levels_of_sigma_at_least_descent_sigma_only(small):
    T = se3.pose_from_mm_deg([1.5, -1.0, 1.0, -1.0, 1.0, 1.0])
    servo = _servo(small, descent_gain=3.0)
    cmd = servo.step(T)
    assert servo.sensor.sigma == 4e-3
    H, b = _normal_equations(servo)
    assert np.allclose(cmd.twist, descent_velocity(H, b, 3.0), rtol=1e-5, atol=1e-9)
    assert np.linalg.norm(cmd.twist - control_velocity(H, b, 1.0)) > 0.05 * np.linalg.norm(cmd.twist)
    # a coarse level below descent_sigma, and the finest level: Gauss-Newton
    for s in (_servo(small, descent_sigma=5e-3, descent_gain=3.0), _servo(small, smoothing=(4e-3, 2e-3))):
        if s.cfg.control.descent_sigma == 3e-3:
            s.sensor.set_sigma(2e-3)
            s.set_desired(np.eye(4))
        c = s.step(T)
        H, b = _normal_equations(s)
        assert np.allclose(c.twist, control_velocity(H, b, 1.0), rtol=1e-5, atol=1e-9)


def test_a_level_turns_to_gauss_newton_once_its_error_is_below_descent_until_of_its_first(small):
    T = se3.pose_from_mm_deg([1.5, -1.0, 1.0, -1.0, 1.0, 1.0])
    for until, descends in ((0.25, False), (0.0, True)):
        servo = _servo(small, descent_until=until)
        c0 = servo.step(T).visual_error                  # the level's first visual error
        servo.schedule.update(0.2 * c0)                  # the level has come down to 0.2 × it
        assert servo.schedule.level_progress == pytest.approx(0.2)
        cmd = servo.step(T)
        H, b = _normal_equations(servo)
        want = descent_velocity(H, b, 4.0) if descends else control_velocity(H, b, 1.0)
        assert np.allclose(cmd.twist, want, rtol=1e-5, atol=1e-9), until


def test_a_run_descends_then_switches_to_gauss_newton_and_converges(small, run_free_probe):
    servo = _servo(small)
    cmd, sigmas, err = run_free_probe(servo, (2.0, -1.5, 1.5, -2.0, 2.0, 2.0))
    assert cmd.reason.name == "CONVERGED", cmd.message
    assert sigmas[0] == 4e-3 and sigmas[-1] == 2e-3
    assert np.all(np.abs(err[:3]) < 0.1) and np.all(np.abs(err[3:]) < 0.1), err


def test_bad_settings_are_refused():
    for kw, word in (({"coarse_law": "sd"}, "coarse_law"), ({"descent_gain": 0.0}, "descent_gain"),
                     ({"descent_gain": 50.0}, "descent_gain"), ({"descent_sigma": -1.0}, "descent_sigma"),
                     ({"descent_until": 1.0}, "descent_until"),
                     ({"coarse_law": "descent", "trust": "damping"}, "--trust")):
        with pytest.raises(ValueError, match=word):
            ControlConfig(**kw)
    cc = ControlConfig(coarse_law="descent")           # descent_sigma 16 mm
    check_coarse_law(cc, (0.032, 0.016, 0.004))
    check_coarse_law(cc, (0.008, 0.004), escalate=0.016)   # the escalated level is at 16 mm
    with pytest.raises(ValueError, match="one level"):
        check_coarse_law(cc, (0.004,))
    with pytest.raises(ValueError, match="σ ≥ 16 mm"):
        check_coarse_law(cc, (0.008, 0.004))
    with pytest.raises(ValueError, match="--weights"):
        PositioningConfig(features=FeatureConfig(gradient="filters", smoothing=(0.032, 0.004)), control=cc,
                          weights="huber")
    with pytest.raises(ValueError, match="σ ≥ 16 mm"):
        PositioningConfig(features=FeatureConfig(gradient="filters", c2f_escalate=None), control=cc)


def test_the_cli_options(tmp_path, capsys):
    from sonoservo.cli import main

    small = [*SMALL_PROBE, "--gradient", "filters", "--smoothing", "4,2", "--max-iter", "3", "--quiet"]
    assert main(["positioning", *small, "--coarse-law", "descent", "--descent-sigma", "3", "--descent-gain", "2",
                 "--out", str(tmp_path / "p")]) in (0, 1)
    r = json.loads((tmp_path / "p" / "result.json").read_text())
    assert (r["coarse_law"], r["descent_gain"], r["descent_sigma_mm"], r["descent_until"]) == ("descent", 2.0, 3.0,
                                                                                                0.25)
    for argv, word in ((["positioning", "--descent-gain", "2"], "only with --coarse-law descent"),
                       (["positioning", "--coarse-law", "descent", "--descent-gain", "0"], "--descent-gain"),
                       (["positioning", "--coarse-law", "descent", "--descent-until", "1"], "--descent-until"),
                       (["positioning", "--coarse-law", "descent", "--escalate", "none"], "--descent-sigma"),
                       (["tracking", "--coarse-law", "descent", "--duration", "0.1"], "servos at the finest σ"),
                       (["run", "--coarse-law", "descent", "--igtl", "localhost:1"], "servos at the finest σ")):
        assert main([*argv, "--out", str(tmp_path / "x"), "--overwrite"]) == 2, argv
        err = capsys.readouterr().err
        assert word in err and "Traceback" not in err, err
