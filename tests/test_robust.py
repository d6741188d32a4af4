"""The robust law (docs/MODEL.md §11): per-pixel weights (Huber/Tukey on a MAD scale, the
ultrasound confidence map) and the intensity model (gain, affine, affine+depth) inside
IntensityServo, against independent least-squares answers, finite differences and closed
loops under an intensity drift and a shadow that the paper's law does not survive."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo.interaction import interaction_matrix
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.robust import (RobustConfig, confidence_map, mad_scale, m_weights, photometric_columns,
                                    projected_terms)
from sonoservo.servo.servo import IntensityServo, ServoConfig
from sonoservo.servo.stops import StopConfig, StopReason
from sonoservo.sim.carriers import FreeProbe

from test_servo import BIG, DESIRED, XI0, H, W, Frame, StubSensor


def _stub_servo(weights="none", intensity="constant", gain=1.5, photometric=None, outliers=None, **robust):
    """IntensityServo on the stub sensor whose features, after the desired frame, get an
    intensity change s → (1 + c)·s + o + t·y[mm] and optional outliers (index → added value)."""
    sensor = StubSensor()
    sensor.probe = SimpleNamespace(roi=SimpleNamespace(height=H, width=W), pixel_size=(0.5e-3, 0.5e-3))
    base = sensor.features

    def features(f, sigma=None):
        s = base(f, sigma).astype(np.float64)
        if f is not DESIRED and photometric is not None:
            o, c, t = photometric
            s = (1 + c) * s + o + t * sensor.y * 1e3
        if f is not DESIRED and outliers is not None:
            idx, val = outliers
            s[idx] += val
        return s.astype(np.float32)

    sensor.features = features
    cfg = ServoConfig(control=ControlConfig(gain=gain, **BIG),
                      robust=RobustConfig(weights=weights, intensity=intensity, min_usable=0.0, **robust))
    servo = IntensityServo(sensor, cfg)
    servo.set_desired(DESIRED)
    return servo, sensor


def _weighted_lstsq(A, e, w=None):
    sw = np.ones(len(e)) if w is None else np.sqrt(w)
    return np.linalg.lstsq(A * sw[:, None], e * sw, rcond=None)[0]


@pytest.mark.parametrize("model", ["gain", "affine", "affine+depth"])
def test_intensity_model_step_is_the_least_squares_of_the_extended_matrix(model):
    servo, sensor = _stub_servo(intensity=model, photometric=(12.0, 0.08, 0.9))
    cmd = servo.step(Frame(XI0))
    s = sensor.features(Frame(XI0)).astype(np.float64)
    e = s - servo.s_star
    P = photometric_columns(model, s.astype(np.float32), sensor.y).astype(np.float64).T   # (N, m)
    L = interaction_matrix(*sensor.g, sensor.x, sensor.y)
    sol = _weighted_lstsq(np.hstack([L, P]), e)
    assert np.allclose(cmd.twist, -1.5 * sol[:6], rtol=1e-4, atol=1e-9), (cmd.twist, -1.5 * sol[:6])
    assert np.allclose(cmd.photometric, sol[6:], rtol=1e-3, atol=1e-6)
    # and the paper's law is thrown off by the same change
    plain, _ = _stub_servo(photometric=(12.0, 0.08, 0.9))
    assert not np.allclose(plain.step(Frame(XI0)).twist, cmd.twist, rtol=0.05)


def test_affine_model_removes_an_exact_offset_and_contrast():
    """With a pure offset + contrast change the affine law commands the geometric step alone."""
    servo, sensor = _stub_servo(intensity="affine", photometric=(-20.0, 0.1, 0.0), gain=2.0)
    cmd = servo.step(Frame(XI0))
    # e = L ξ + (0.1 s_geom − 20): explained by [L, 1, s] up to the cross term 0.1·Lξ
    assert np.allclose(cmd.twist, -2.0 * XI0, rtol=0.12, atol=1e-6)
    # what is left for the stop tests is the geometric error (×1.1), not the intensity change
    plain, _ = _stub_servo()
    c_geom = plain.step(Frame(XI0)).visual_error
    assert 0.9 * c_geom < cmd.compensated_error < 1.3 * c_geom and cmd.compensated_error < cmd.visual_error


@pytest.mark.parametrize("kind", ["tukey", "huber"])
def test_m_estimator_step_is_one_reweighted_least_squares(kind):
    rng = np.random.default_rng(3)
    idx = rng.choice(120, 25, replace=False)
    servo, sensor = _stub_servo(weights=kind, outliers=(idx, 150.0))
    xi = 0.3 * XI0
    cmd = servo.step(Frame(xi))
    s = sensor.features(Frame(xi)).astype(np.float64)
    e = s - servo.s_star
    scale = max(1.4826 * np.median(np.abs(e - np.median(e))), 0.5)
    c = 4.685 if kind == "tukey" else 1.345
    u = np.abs(e) / (c * scale)
    w = np.where(u < 1, (1 - u ** 2) ** 2, 0.0) if kind == "tukey" else np.where(u <= 1, 1.0, 1.0 / u)
    L = interaction_matrix(*sensor.g, sensor.x, sensor.y)
    want = -1.5 * _weighted_lstsq(L, e, w)
    assert np.allclose(cmd.twist, want, rtol=1e-3, atol=1e-9), (cmd.twist, want)
    assert cmd.usable == pytest.approx(w.mean(), rel=1e-4)
    # the outliers get (almost) no weight with Tukey, and the step is near the clean one
    if kind == "tukey":
        assert np.all(w[idx] == 0)
        assert np.allclose(cmd.twist, -1.5 * xi, rtol=0.05)


def test_weights_and_statistics_helpers():
    r = np.array([0.0, 1.0, -1.0, 2.0, -2.0, 100.0])
    assert mad_scale(r) == pytest.approx(1.4826 * np.median(np.abs(r - np.median(r))))
    assert mad_scale(np.zeros(5), floor=0.5) == 0.5
    out = np.empty(4, np.float32)
    hub = m_weights(np.array([0.5, 1.345, 2.69, -5.38], np.float32), 1.0, "huber", out)
    assert np.allclose(hub, [1.0, 1.0, 0.5, 0.25], rtol=1e-5)
    g = [np.arange(1, 4, dtype=np.float32)] * 3
    x, y = np.array([0.01, 0.0, -0.01], np.float32), np.array([0.02, 0.03, 0.04], np.float32)
    P = np.vstack([np.ones(3), np.arange(3.0)]).astype(np.float32)
    L = interaction_matrix(*g, x, y)
    assert np.allclose(projected_terms(*g, x, y, np.zeros(3, np.float32), P), L.T @ P.T.astype(np.float64), rtol=1e-5)


def test_confidence_map_shadow_contact_loss_and_anechoic_region():
    rng = np.random.default_rng(0)
    img = (100 + 20 * rng.standard_normal((60, 40))).astype(np.float32)
    img[20:40, 5:10] = 5.0                         # anechoic (a vessel) with tissue below it
    img[10:12, 20:28] = 250.0                      # a rib-like strong reflector ...
    img[12:, 20:28] = 4.0                          # ... and its shadow
    img[:, 34:] = rng.uniform(0, 6, (60, 6))       # lost contact: noise down the whole column
    c = confidence_map(img, 0.5e-3)
    assert c[30, 0] > 0.9 and c[45, 15] > 0.9      # ordinary tissue
    assert c[30, 7] > 0.9                          # the vessel: echo comes back from below it
    assert c[30, 24] < 0.1 and c[55, 24] < 0.1     # the shadow under the rib
    assert c[5, 24] > 0.9                          # above the rib
    assert c[:, 36].max() < 0.1                    # no contact
    with pytest.raises(ValueError, match="2-D"):
        confidence_map(np.zeros(5), 1e-3)


@pytest.mark.parametrize("bad, match", [(dict(weights="tukey+huber"), "weights"), (dict(weights="bogus"), "weights"),
                                        (dict(weights="none+confidence"), "weights"),
                                        (dict(intensity="linear"), "intensity"), (dict(tukey_c=0.0), "tukey_c"),
                                        (dict(min_usable=1.0), "min_usable")])
def test_robust_config_rejects_bad_values(bad, match):
    with pytest.raises(ValueError, match=match):
        RobustConfig(**bad)


# ---------------------------------------------------------------------------------------
# the extended interaction matrix by finite differences, on a real sensor
# ---------------------------------------------------------------------------------------
def _sensor(vol, gradient="filters"):
    fc = FeatureConfig(gradient=gradient, smoothing=(0.0,), prefilter="volume")
    probe = Probe2D(width=41, height=41, pixel_size=(0.6e-3, 0.6e-3), roi_size=(24, 30))
    return make_sensor(vol, "2d", fc, probe=probe)


def test_extended_interaction_matrix_by_finite_differences(smooth_volume):
    """s(T exp(δ), θ) with θ = (offset, contrast, depth slope) applied to the rendered image:
    the finite differences match [L, P] (eq. 13 and the photometric columns)."""
    sensor = _sensor(smooth_volume, "exact")
    T = se3.pose_from_mm_deg([0.3, -0.2, 0.4, 0.5, -0.4, 0.3])

    def s_of(delta, theta):
        s = sensor.observe(T @ se3.exp_twist(delta), gradient=False).s.astype(np.float64)
        o, c, t = theta
        return (1 + c) * s + o + t * sensor.y * 1e3

    ob = sensor.observe(T)
    s0 = ob.s.astype(np.float64)
    L = interaction_matrix(ob.gx, ob.gy, ob.gz, sensor.x, sensor.y)
    P = photometric_columns("affine+depth", ob.s, sensor.y).astype(np.float64).T
    J = np.hstack([L, P])
    steps = [1e-5] * 3 + [1e-4] * 3 + [1e-3, 1e-4, 1e-3]
    for j, h in enumerate(steps):
        d = np.zeros(9)
        d[j] = h
        fd = (s_of(d[:6], d[6:]) - s_of(-d[:6], -d[6:])) / (2 * h)
        rel = np.linalg.norm(fd - J[:, j]) / np.linalg.norm(J[:, j])
        assert rel < 0.05, (j, rel)


# ---------------------------------------------------------------------------------------
# closed loops: an intensity drift and a shadow that the paper's law does not survive
# ---------------------------------------------------------------------------------------
def _closed_loop(vol, weights, intensity, effect, start=(1.5, -1, 1, 1.5, -1, 1), n=600, min_usable=0.25):
    sensor = _sensor(vol)
    clock = {"t": 0.0}
    render = sensor.observe

    def observe(T, odometry=None, gradient=True):
        ob = render(T, odometry, gradient)
        effect(ob.s, clock["t"])
        return ob

    sensor.observe = observe
    cfg = ServoConfig(control=ControlConfig(gain=1.0), stop=StopConfig(max_iter=n),
                      robust=RobustConfig(weights=weights, intensity=intensity, min_usable=min_usable))
    servo = IntensityServo(sensor, cfg)
    servo.set_desired(np.eye(4))
    probe = FreeProbe(se3.pose_from_mm_deg(start))
    for _ in range(n):
        cmd = servo.step(probe.pose())
        if cmd.stop:
            break
        probe.step(cmd.twist, 0.04)
        clock["t"] += 0.04
    return cmd, np.abs(se3.mm_deg_from_pose(probe.pose()))


def _drift(s, t):      # contrast ±15 % and offset ±10 grey levels, 10 s and 7 s periods
    s *= np.float32(1 + 0.15 * np.sin(2 * np.pi * t / 10))
    s += np.float32(10 * np.sin(2 * np.pi * t / 7))


def _shadow(s, t):     # a third of the ROI's scan lines fall into a shadow after the desired image
    if t > 0:
        s.reshape(30, 24)[:, :8] *= 0.15


def test_intensity_drift_positioning(smooth_volume):
    cmd, err = _closed_loop(smooth_volume, "none", "affine", _drift)
    assert cmd.reason is StopReason.CONVERGED and err[:3].max() < 0.1 and err[3:].max() < 0.1, (cmd.reason, err)
    plain, err0 = _closed_loop(smooth_volume, "none", "constant", _drift)
    assert plain.reason is not StopReason.CONVERGED or err0.max() > 0.1


def test_shadow_positioning(smooth_volume):
    cmd, err = _closed_loop(smooth_volume, "tukey+confidence", "constant", _shadow)
    assert cmd.reason is StopReason.CONVERGED and err[:3].max() < 0.1 and err[3:].max() < 0.1, (cmd.reason, err)
    plain, err0 = _closed_loop(smooth_volume, "none", "constant", _shadow)
    assert plain.reason is not StopReason.CONVERGED or err0.max() > 0.1


def test_unusable_image_stops_with_its_reason(smooth_volume):
    def blackout(s, t):
        if t > 0:
            s.reshape(30, 24)[:, :20] = 2.0
    cmd, _ = _closed_loop(smooth_volume, "confidence", "constant", blackout, n=20)
    assert cmd.reason is StopReason.UNUSABLE_IMAGE
    assert "usable" in cmd.message and "no echo" in cmd.message
    assert not np.any(cmd.twist)


# ---------------------------------------------------------------------------------------
# the task with the simulator's acquisition effects (--imaging) and the robust law
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", ["constant", "gain"])
def test_positioning_task_under_a_gain_step(model):
    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.tasks.positioning import PositioningConfig, run_positioning

    cfg = PositioningConfig.from_mm_deg(initial_error=(1, -1, 1, 1, -1, 1),
                                        features=FeatureConfig(gradient="filters", smoothing=(2e-3,)),
                                        probe_model=Probe2D(width=90, height=90, roi_size=(60, 80)),
                                        imaging="gain:step=4dB,at=0.5s", intensity_model=model)
    r = run_positioning(default_phantom("small"), cfg)
    assert r.extra["imaging"] == "gain:step=4dB,at=0.5s" and r.extra["intensity_model"] == model
    err = np.abs(r.final_pose_error)
    if model == "gain":
        assert r.reason is StopReason.CONVERGED and err.max() < 0.1, (r.reason, err)
        assert r.final_visual_error > 10      # the raw grey levels did change: +4 dB ≈ 17 grey levels
    else:
        assert r.reason is not StopReason.CONVERGED or err.max() > 0.1, (r.reason, err)


def test_task_configs_refuse_bad_imaging_and_robust_settings():
    from sonoservo.tasks.positioning import PositioningConfig

    with pytest.raises(ValueError, match="imaging"):
        PositioningConfig(imaging="gain:drift=6")
    with pytest.raises(ValueError, match="weights"):
        PositioningConfig(weights="tukey+huber")
    with pytest.raises(ValueError, match="intensity"):
        PositioningConfig(intensity_model="linear")


def test_confidence_weights_are_eroded_by_the_prefilter_reach():
    """Pixels that the pre-filter mixed with a lost scan line are not trusted either: the weight
    map is eroded over confidence_erosion × σ."""
    from sonoservo.servo.robust import RobustLaw

    rng = np.random.default_rng(2)
    img = (100 + 20 * rng.standard_normal((30, 40))).astype(np.float32)
    img[:, :10] = 3.0                                   # ten lost scan lines
    s = img.reshape(-1)
    y = np.repeat(np.arange(30) * 0.5e-3, 40).astype(np.float32)
    law = RobustLaw(RobustConfig(weights="confidence"), s.size, (30, 40), 0.5e-3)
    w0 = law.prepare(s, np.zeros_like(s), s, y, sigma=0.0).reshape(30, 40).copy()
    w1 = law.prepare(s, np.zeros_like(s), s, y, sigma=2e-3).reshape(30, 40)   # r = 1σ = 4 pixels
    assert w0[:, :10].max() < 0.1 and w0[:, 12:].min() > 0.9
    assert w1[:, 10:14].max() < 0.1 and w1[:, 15:].min() > 0.9
    assert law.usable == pytest.approx(0.75, abs=0.02)   # the part with signal (before the erosion): 30 of 40 columns


def test_lost_scan_lines_get_no_weight_at_all():
    """The noise of lost scan lines leaves a trace of 'echo' (a few grey levels above the noise
    floor); below confidence_cut it counts as none: weight exactly 0 (a small weight on their
    huge noise gradients threw off the Kalman feed-forward's lateral measurement)."""
    from scipy import ndimage
    from sonoservo.servo.robust import RobustLaw

    rng = np.random.default_rng(4)
    img = (110 + 25 * rng.standard_normal((60, 50))).astype(np.float32)
    img[:, :12] = 8.0 * np.abs(rng.standard_normal((60, 12)))          # contact lost: |N(0, 8)|
    img = ndimage.gaussian_filter(img, 2.0).astype(np.float32)          # the pre-filter
    s = img.reshape(-1)
    y = np.repeat(np.arange(60) * 0.5e-3, 50).astype(np.float32)
    law = RobustLaw(RobustConfig(weights="confidence"), s.size, (60, 50), 0.5e-3)
    w = law.prepare(s, np.zeros_like(s), s, y, sigma=1e-3).reshape(60, 50)
    assert np.all(w[:, :10] == 0.0) and w[:, 20:].min() > 0.9
    soft = RobustLaw(RobustConfig(weights="confidence", confidence_cut=0.0), s.size, (60, 50), 0.5e-3)
    ws = soft.prepare(s, np.zeros_like(s), s, y, sigma=1e-3).reshape(60, 50)
    assert ws[:, :10].max() > 0.0                                        # the trace the cut removes
