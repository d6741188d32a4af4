"""Photometric moments of the coarse levels (``FeatureConfig.coarse_moments``; docs/MODEL.md
§6.6, docs/METHOD.md §1d): the basis, their interaction matrix against finite differences of
rendered images, the law that uses them only at the coarse levels, and the options' checks."""

import argparse
import json

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.cli import _common as C
from sonoservo.features.moments import (MomentProjector, check_moment_order, moment_basis, moment_count,
                                        moment_normal_equations)
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo import IntensityServo, ServoConfig
from sonoservo.servo.laws import ControlConfig, control_velocity
from sonoservo.servo.stops import StopConfig
from sonoservo.tasks.positioning import PositioningConfig

PROBE = dict(width=90, height=90, roi_size=(60, 80))


@pytest.fixture(scope="module")
def small():
    return default_phantom("small")


def _grid(w=30, h=40):
    x, y = np.meshgrid(np.linspace(-0.03, 0.03, w), np.linspace(0.02, 0.1, h))
    return x.ravel().astype(np.float32), y.ravel().astype(np.float32)


def test_the_basis_is_orthonormal_and_spans_the_polynomials_of_degree_k():
    x, y = _grid()
    for k in (2, 4, 6):
        Q = moment_basis(x, y, k)
        assert Q.shape == (x.size, moment_count(k))
        assert np.allclose(Q.T @ Q, np.eye(Q.shape[1]), atol=1e-10)
    Q = moment_basis(x, y, 3)
    xs, ys = x / 0.03, (y - 0.06) / 0.04
    inside = xs ** 2 * ys - 0.5 * xs * ys + ys ** 3            # degree 3: projected onto itself
    assert np.allclose(Q @ (Q.T @ inside), inside, atol=1e-8)
    outside = xs ** 4                                            # degree 4: not in the span
    assert np.linalg.norm(Q @ (Q.T @ outside) - outside) > 0.1 * np.linalg.norm(outside)


def test_bad_degrees_and_too_few_samples_are_refused():
    for bad in (1, -3, 13, 2.5, "x", None, float("nan")):
        with pytest.raises(ValueError, match="coarse_moments must be 0"):
            check_moment_order(bad)
    assert check_moment_order(0) == 0 and check_moment_order("6") == 6
    x, y = _grid(5, 5)
    with pytest.raises(ValueError, match="too few"):
        moment_basis(x, y, 6)
    with pytest.raises(ValueError, match="span no width"):
        moment_basis(np.zeros(400), np.arange(400.0), 2)
    with pytest.raises(ValueError, match="coarse_moments"):
        FeatureConfig(coarse_moments=1)
    with pytest.raises(ValueError, match="matrix probe"):
        make_sensor(default_phantom("small"), "matrix", FeatureConfig(gradient="filters", coarse_moments=6))


def test_the_moments_interaction_matrix_matches_finite_differences(pixel_L_case):
    """L_m = QᵀL̂ predicts the change of the moments Qᵀs of images rendered at T·exp(±δ)."""
    c = pixel_L_case
    r, g, x, y = c.rendered, c.g, c.x, c.y
    Q = moment_basis(x, y, 4)
    Lm = Q.T @ c.L
    Lm_fd = Q.T @ c.L_fd   # the moments are linear in s
    err = np.linalg.norm(Lm - Lm_fd, axis=0) / np.linalg.norm(Lm_fd, axis=0)
    assert np.all(err < 2e-2), err
    bad = Lm.copy()
    bad[:, 4] *= -1                                             # a wrong sign fails
    assert np.linalg.norm(bad[:, 4] - Lm_fd[:, 4]) > np.linalg.norm(Lm_fd[:, 4])
    # the fused kernel gives the normal equations of those moments
    e = (r.images[0].ravel() - 100.0).astype(np.float32)
    z = np.zeros_like(x)
    H, b = moment_normal_equations(g[..., 0], g[..., 1], g[..., 2], x, y, z, e, Q)
    assert np.allclose(H, Lm.T @ Lm, rtol=1e-6) and np.allclose(b, Lm.T @ (Q.T @ e), rtol=1e-6)


def test_the_projector_keeps_its_basis_until_the_roi_changes():
    x, y = _grid()
    p = MomentProjector(4)
    Q1 = p.basis(x, y)
    assert p.basis(x, y) is Q1
    x2, y2 = _grid(32, 40)
    assert p.basis(x2, y2).shape == (32 * 40, 15)
    with pytest.raises(ValueError, match="2 is off|K ≥ 2"):
        MomentProjector(0)


def _servo(volume, moments, smoothing=(4e-3, 2e-3)):
    fc = FeatureConfig(gradient="filters", smoothing=smoothing, coarse_moments=moments)
    sensor = make_sensor(volume, "2d", fc, probe=Probe2D(**PROBE))
    servo = IntensityServo(sensor, ServoConfig(period=0.04, stop=StopConfig(max_iter=900)))
    servo.set_desired(np.eye(4))
    return servo


def test_the_law_servos_the_moments_at_the_coarse_level_and_the_grey_levels_at_the_finest(small):
    servo = _servo(small, 4)
    sensor = servo.sensor
    T = se3.pose_from_mm_deg([1.5, -1.0, 1.0, -1.0, 1.0, 1.0])
    cmd = servo.step(T)
    assert sensor.sigma == 4e-3
    ob = servo.observation
    e = (ob.s - servo.s_star).astype(np.float32)
    z = np.zeros_like(sensor.x)
    Q = moment_basis(sensor.x, sensor.y, 4)
    Hm, bm = moment_normal_equations(ob.gx, ob.gy, ob.gz, sensor.x, sensor.y, z, e, Q)
    from sonoservo.servo.interaction import normal_equations

    Hp, bp = normal_equations(ob.gx, ob.gy, ob.gz, sensor.x, sensor.y, z, e)
    v_m, v_p = control_velocity(Hm, bm, 1.0), control_velocity(Hp, bp, 1.0)
    assert np.allclose(cmd.twist, v_m, rtol=1e-5, atol=1e-9)
    assert np.linalg.norm(v_m - v_p) > 0.05 * np.linalg.norm(v_p)     # not the grey levels' twist
    servo2 = _servo(small, 4, smoothing=(2e-3,))
    cmd2 = servo2.step(T)
    ob2 = servo2.observation
    e2 = (ob2.s - servo2.s_star).astype(np.float32)
    Hp2, bp2 = normal_equations(ob2.gx, ob2.gy, ob2.gz, servo2.sensor.x, servo2.sensor.y, z, e2)
    assert np.allclose(cmd2.twist, control_velocity(Hp2, bp2, 1.0), rtol=1e-5, atol=1e-9)


def test_a_servo_run_on_moments_switches_level_and_converges(small, run_free_probe):
    servo = _servo(small, 6)
    cmd, sigmas, err = run_free_probe(servo, (2.0, -1.5, 1.5, -2.0, 2.0, 2.0))
    assert cmd.reason.name == "CONVERGED", cmd.message
    assert sigmas[0] == 4e-3 and sigmas[-1] == 2e-3
    assert np.all(np.abs(err[:3]) < 0.1) and np.all(np.abs(err[3:]) < 0.1), err


def _args(**kw):
    base = dict(gradient="filters", smoothing="8,4", elevation_step=None, unweighted_step=None, n_ls=3, beta=0.9,
                n_init=5, online_reference="keyframe", prefilter="volume", coarse_roi=None, coarse_moments=0,
                escalate="auto", escalate_ratio=0.25)
    base.update(kw)
    return argparse.Namespace(**base)


def test_the_option_reaches_the_config_and_bad_uses_are_refused():
    assert C.feature_config(_args(coarse_moments="6"), "2d").coarse_moments == 6
    assert C.feature_config(_args(), "2d").coarse_moments == 0
    for bad in ("1", "x", "2.5", "13"):
        with pytest.raises(ValueError, match="--coarse-moments: expected 0"):
            C.feature_config(_args(coarse_moments=bad), "2d")
    with pytest.raises(ValueError, match="one level"):
        C.feature_config(_args(coarse_moments="6", smoothing="4"), "2d")
    with pytest.raises(ValueError, match="--probe 2d or motorized"):
        C.feature_config(_args(coarse_moments="6"), "matrix")
    fc = FeatureConfig(gradient="filters", coarse_moments=6)
    with pytest.raises(ValueError, match="--trust"):
        PositioningConfig(features=fc, control=ControlConfig(trust="damping"))
    with pytest.raises(ValueError, match="--weights"):
        PositioningConfig(features=fc, weights="huber")
    PositioningConfig(features=fc)                                       # alone it is fine


def test_the_cli_refuses_before_touching_the_output_and_tracking_refuses_coarse_options(tmp_path, capsys):
    from sonoservo.cli import main

    out = tmp_path / "run"
    out.mkdir()
    (out / "result.json").write_text("{}")
    rc = main(["positioning", "--coarse-moments", "6", "--weights", "huber", "--max-iter", "2",
               "--out", str(out), "--overwrite", "--quiet"])
    assert rc == 2 and (out / "result.json").read_text() == "{}"
    good = tmp_path / "good"
    assert main(["positioning", "--coarse-moments", "4", "--phantom-size", "small", "--image-size", "90x90",
                 "--roi-size", "60x80", "--gradient", "filters", "--smoothing", "4,2", "--max-iter", "3",
                 "--out", str(good), "--quiet"]) in (0, 1)
    assert json.loads((good / "result.json").read_text())["coarse_moments"] == 4
    assert "--weights" in capsys.readouterr().err
    for opts in (["--coarse-moments", "6"], ["--coarse-roi", "150x150"], ["--escalate", "16"]):
        rc = main(["tracking", *opts, "--duration", "0.1", "--out", str(tmp_path / "t"), "--quiet"])
        assert rc == 2
        assert "servos at the finest σ" in capsys.readouterr().err
