"""Tests of the timing model (sonoservo.sim.timing), the delayed loop (sonoservo.tasks.timed) and
the prediction that cancels it (docs/MODEL.md §12). Small phantom, short runs; nothing here
asserts on wall-clock time."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo.kalman import DelayPredictor, TargetVelocityKalman
from sonoservo.sim.carriers import FreeProbe
from sonoservo.sim.timing import CommandQueue, ImageTimeline, TimingConfig
from sonoservo.tasks.positioning import PositioningConfig, run_positioning
from sonoservo.tasks.timed import TimedDriver
from sonoservo.tasks.tracking import TRACE_COLUMNS, TrackingConfig, run_tracking

COL = {c: i for i, c in enumerate(TRACE_COLUMNS)}


@pytest.fixture(scope="module")
def phantom():
    from sonoservo.imaging.phantom import default_phantom

    return default_phantom(size="small", seed=0)


def _probe():
    return Probe2D(width=90, height=90, roi_size=(60, 80))


def _features():
    return FeatureConfig(gradient="filters", smoothing=(2e-3,))


# -- the timing model -------------------------------------------------------------------------
def test_latency_frames_arrive_after_the_latency_one_per_tick():
    tl = ImageTimeline(TimingConfig(latency=0.1), period=0.04)
    used = [(round(k * 0.04, 6), tl.poll(k * 0.04)) for k in range(50)]
    got = [(t, f) for t, f in used if f is not None]
    assert got[0][0] == 0.12 and got[0][1].t_acq == 0.0           # first at the tick after 100 ms
    for t, f in got:
        assert f.t_acq <= t - 0.1 + 1e-9                            # acquired at least 100 ms ago
        assert t - f.t_acq < 0.1 + 0.04                             # and the newest that arrived
    assert len(got) == 47 and tl.report()["frames_dropped"] == 0
    assert tl.report()["latency_at_use_ms"]["min"] == pytest.approx(120.0)


def test_image_rate_separate_from_control_rate():
    tl = ImageTimeline(TimingConfig(image_rate=10.0), period=0.04)
    acq = [f.t_acq for f in (tl.poll(k * 0.04) for k in range(26)) if f is not None]
    np.testing.assert_allclose(acq, np.arange(11) * 0.1, atol=1e-9)   # 10 Hz, each used once
    assert tl.report()["frames_used"] == 11


def test_drop_fraction_and_seed():
    cfg = TimingConfig(drop=0.2, image_rate=100.0)
    a = ImageTimeline(cfg, 0.04, seed=1)
    fa = [f.index for f in a.acquire_until(99.995)]
    assert a.acquired == 10000 and a.dropped == 10000 - len(fa)
    assert 0.18 < a.dropped / a.acquired < 0.22
    b = ImageTimeline(cfg, 0.04, seed=1)
    assert [f.index for f in b.acquire_until(99.995)] == fa                # seeded: the same frames
    c = ImageTimeline(cfg, 0.04, seed=2)
    assert [f.index for f in c.acquire_until(99.995)] != fa


def test_jitter_bounds_and_newest_arrived_frame_only():
    cfg = TimingConfig(latency=0.05, jitter=0.1, image_rate=50.0)   # jitter > frame interval: out of order
    tl = ImageTimeline(cfg, 0.04, seed=3)
    last, times = -1, []
    for k in range(500):
        t = k * 0.04
        f = tl.poll(t)
        if f is not None:
            assert f.index > last and f.t_arr <= t + 1e-9
            assert 0.05 - 1e-12 <= f.t_arr - f.t_acq < 0.15
            last = f.index
            times.append(t - f.t_acq)
    r = tl.report()
    assert r["frames_superseded"] > 0                       # overtaken frames are never used
    assert r["frames_used"] + r["frames_superseded"] <= r["frames_acquired"]
    assert 50.0 <= r["transport_latency_ms"]["min"] and r["transport_latency_ms"]["max"] < 150.0


def test_timing_config_validation():
    with pytest.raises(ValueError, match="drop"):
        TimingConfig(drop=1.0)
    with pytest.raises(ValueError, match="image_rate"):
        TimingConfig(image_rate=0.0)
    with pytest.raises(ValueError, match="latency"):
        TimingConfig(latency=-0.01)
    assert not TimingConfig().active
    with pytest.raises(ValueError, match="force"):
        TrackingConfig(timing=TimingConfig(latency=0.1), force=2.0)
    with pytest.raises(ValueError, match="predict"):
        PositioningConfig(predict="kalman")


def test_command_latency_segments():
    q = CommandQueue(0.05)
    q.send(0.0, np.full(6, 1.0))
    q.send(0.04, np.full(6, 2.0))
    seg = q.segments(0.0, 0.1)
    assert [round(d, 6) for d, _ in seg] == [0.05, 0.04, 0.01]
    assert [float(v[0]) for _, v in seg] == [0.0, 1.0, 2.0]


# -- the delayed loop ---------------------------------------------------------------------------
class _RecordingServo:
    """A stand-in servo: records what each step is given, commands a constant twist."""

    def __init__(self):
        self.steps, self.feedforward, self.predictor = [], np.zeros(6), None
        self.sensor = None

    def step(self, frame, odometry=None, applied_twist=None, image_time=None, act_time=None,
             probe_motion=None):
        self.steps.append((frame.copy(), image_time, act_time, probe_motion))

        class Cmd:
            twist = np.array([0.01, 0, 0, 0, 0, 0])
        return Cmd()

    def hold(self, act_time, probe_motion):
        return None


def test_driver_uses_the_newest_arrived_frame_taken_at_its_acquisition_pose():
    servo = _RecordingServo()
    carrier = FreeProbe(np.eye(4))
    tm = TimingConfig(latency=0.1, image_rate=12.0, command_latency=0.02)
    drv = TimedDriver(servo, carrier, tm, 0.04, 0.0, seed=0, image_pose=lambda ta, T: T,
                      measured=lambda ta, T: T)
    for k in range(60):
        drv.tick(k * 0.04)
    assert len(servo.steps) == drv.timeline.used > 20
    def x(t):   # the first frame (t_acq = 0) arrives at 0.1, is used at the tick 0.12, acts at 0.14
        return 0.01 * max(t - 0.14, 0.0)
    assert servo.steps[0][1] == 0.0
    for frame, t_img, t_act, dp in servo.steps:
        assert frame[0, 3] == pytest.approx(x(t_img), abs=1e-9)   # rendered where the probe was then
        assert t_act - t_img >= 0.1 + 0.02 - 1e-9
        # the motion from the image to the time the command acts: odometry + commands in flight
        assert dp[0] == pytest.approx(x(t_act) - x(t_img), abs=1e-9)
    acq = [s[1] for s in servo.steps]
    np.testing.assert_allclose(np.diff(acq), 1 / 12.0, atol=1e-9)


def test_kalman_timestamped_irregular_sampling():
    kf = TargetVelocityKalman(0.04, q=1e-2, r=1e-8)
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(80):                   # irregular intervals, a constant acceleration of 0.02
        t += rng.uniform(0.05, 0.3)
        kf.update_at(t, np.full(6, 0.02 * t))
    assert kf.estimate_at(t + 0.2)[0] == pytest.approx(0.02 * (t + 0.2), rel=1e-3)
    with pytest.raises(ValueError, match="before"):
        kf.update_at(t - 1.0, np.zeros(6))


def test_kalman_order_3_extrapolates_a_quadratic_velocity():
    # v(t) = 0.01 + 0.02 t − 0.05 t²: order 3 predicts it 0.3 s ahead, order 2 overshoots
    est = {}
    for order in (2, 3):
        kf = TargetVelocityKalman(0.04, q=1e-1, r=1e-10, jerk=order == 3)
        for i in range(100):
            t = i * 0.04
            kf.update_at(t, np.full(6, 0.01 + 0.02 * t - 0.05 * t * t))
        est[order] = kf.estimate_at(t + 0.3)[0] - (0.01 + 0.02 * (t + 0.3) - 0.05 * (t + 0.3) ** 2)
    assert abs(est[3]) < 1e-4 < abs(est[2])


def test_delay_predictor_terms():
    p = DelayPredictor(None, 0.04)
    ff, corr = p.terms(1.0, 1.12, np.array([0.002, 0, 0, 0, 0, 0]), gain=1.5)
    assert np.all(ff == 0) and corr[0] == pytest.approx(-0.003)
    off = DelayPredictor(None, 0.04, compensate=False)
    assert np.all(off.terms(1.0, 1.12, np.ones(6), 1.5)[1] == 0)
    assert p.report()["max_horizon_ms"] == pytest.approx(120.0)


# -- the tasks ----------------------------------------------------------------------------------
def _track(phantom, duration=3.0, **kw):
    cfg = TrackingConfig(motion="sin:ty=2mm,tz=3mm,period=5s,phase=-90deg", duration=duration,
                         features=_features(), probe_model=_probe(), **kw)
    return run_tracking(phantom, cfg)


def test_inactive_timing_is_the_untimed_loop_bit_for_bit(phantom):
    a = _track(phantom, kalman=True, duration=1.0)
    b = _track(phantom, kalman=True, duration=1.0, timing=TimingConfig())
    cols = [c for c in TRACE_COLUMNS if c != "iteration_ms"]
    idx = [COL[c] for c in cols]
    np.testing.assert_array_equal(a.trace[:, idx], b.trace[:, idx])
    assert b.extra.get("timing") is None


def test_prediction_reduces_the_error_under_latency(phantom):
    tm = TimingConfig(latency=0.1)
    off = _track(phantom, timing=tm, kalman=True, predict="none")   # the Kalman feed-forward, uncompensated
    on = _track(phantom, timing=tm, predict="kalman")
    assert not off.lost and not on.lost
    rms_off = np.linalg.norm(off.rms_pose_error[:3])
    rms_on = np.linalg.norm(on.rms_pose_error[:3])
    assert rms_on < 0.5 * rms_off
    t = on.extra["timing"]
    assert t["predict"] == "kalman" and t["prediction"]["compensate"] is True
    assert t["latency_at_use_ms"]["min"] >= 100.0 and t["frames_used"] < on.iterations
    # the error is measured at the ticks: the pose now, not the pose the delayed image shows
    tr = on.trace
    assert np.all(np.isfinite(tr[:, COL["tx_mm"]]))


def test_low_rate_and_drops_still_track(phantom):
    r = _track(phantom, timing=TimingConfig(latency=0.1, image_rate=10.0, drop=0.2), predict="kalman")
    assert not r.lost
    t = r.extra["timing"]
    assert t["frames_dropped"] > 0 and t["frames_used"] <= 0.8 * t["frames_acquired"] + 3
    assert np.linalg.norm(r.max_pose_error[:3]) < 1.0


def test_positioning_converges_with_latency(phantom):
    cfg = PositioningConfig.from_mm_deg(initial_error=(2, -1, 1, 1, -1, 1), features=_features(),
                                        probe_model=_probe(), timing=TimingConfig(latency=0.1),
                                        predict="smith")
    r = run_positioning(phantom, cfg)
    assert r.reason.value == "converged" and np.abs(r.final_pose_error).max() < 0.1
    t = r.extra["timing"]
    assert t["latency_ms"] == 100.0 and t["frames_used"] > 10 and len(r.extra["overshoot"]["overshoot"]) == 6


def test_options_reach_result_json(tmp_path):
    from sonoservo.cli import main

    out = tmp_path / "run"
    rc = main(["tracking", "--phantom-size", "small", "--image-size", "90x90", "--roi-size", "60x80",
               "--gradient", "filters", "--motion", "sin:ty=1mm,period=2s", "--duration", "0.6",
               "--latency", "100,20", "--image-rate", "12", "--drop", "0.2", "--command-latency", "10",
               "--predict", "kalman", "--out", str(out), "--quiet"])
    assert rc == 0
    r = json.loads((out / "result.json").read_text())
    t = r["timing"]
    assert (t["latency_ms"], t["jitter_ms"], t["image_rate_hz"], t["drop"], t["command_latency_ms"]) == \
        (100.0, 20.0, 12.0, 0.2, 10.0)
    assert r["predict"] == "kalman" and r["kalman"] is True
    for key in ("frames_acquired", "frames_dropped", "frames_used", "transport_latency_ms", "latency_at_use_ms"):
        assert key in t
    assert main(["tracking", "--phantom-size", "small", "--latency", "abc", "--out", str(tmp_path / "b")]) == 2
    assert main(["positioning", "--phantom-size", "small", "--drop", "1.5", "--out", str(tmp_path / "c")]) == 2


@pytest.mark.slow
def test_long_delayed_tracking_keeps_a_flat_memory(phantom):
    """A 10-minute simulated delayed tracking run (15 000 iterations, small phantom): the resident
    memory sampled along the run does not grow (no per-iteration allocation that is kept)."""
    import os

    page = os.sysconf("SC_PAGE_SIZE")
    rss = []

    def sample(k, C):
        if k % 500 == 0:
            rss.append(int(open("/proc/self/statm").read().split()[1]) * page / 2**20)

    cfg = TrackingConfig(motion="sin:ty=2mm,tz=3mm,period=5s,phase=-90deg", duration=600.0,
                         features=_features(), probe_model=_probe(), timing=TimingConfig(latency=0.1),
                         predict="kalman")
    r = run_tracking(phantom, cfg, progress=sample)
    assert not r.lost and r.iterations == 15001
    assert len(rss) > 20 and max(rss[5:]) - rss[5] < 5.0     # MiB, after the warm-up


# -- low image rates: the hand-over and the compensated odometry's trust (docs/MODEL.md §12.3) ----
def test_hand_over_time_only_fills_a_missing_frame_time():
    from sonoservo.servo.servo import IntensityServo
    from sonoservo.tasks.timed import hand_over_time

    class S:   # the servo's state that IntensityServo.hand_over reads
        _has_prev, _t_prev = True, None
        hand_over = IntensityServo.hand_over
    s = S()
    assert hand_over_time(s, -0.04) and s._t_prev == -0.04
    assert not hand_over_time(s, 1.0) and s._t_prev == -0.04        # a frame time is kept
    s2 = S()
    s2._has_prev = False
    assert not hand_over_time(s2, 0.0) and s2._t_prev is None       # no previous frame: none given


def test_first_timed_frame_measures_the_target_against_the_open_loop_image(phantom):
    # the on-line estimator's untimed open-loop start hands its last image over: every frame used,
    # the first included, gives the filter a measurement (as in the untimed loop)
    feats = FeatureConfig(gradient="online", smoothing=(2e-3,))
    cfg = TrackingConfig(motion="sin:ty=2mm,tz=3mm,period=5s,phase=-90deg", duration=0.6, features=feats,
                         probe_model=_probe(), timing=TimingConfig(image_rate=10.0), predict="kalman")
    t = run_tracking(phantom, cfg).extra["timing"]
    assert t["frames_used"] == 7 and t["prediction"]["measurements"] == t["frames_used"]


class _Estimator:
    """A stand-in on-line estimator without ``rekey``: its sample count, threshold d0 and gz map;
    adopt() recorded."""

    def __init__(self):
        self.n_samples, self.d0, self.gz, self.adopted = 4, 6e-4, np.full((2, 2), 3e4), []

    def adopt(self, gz):
        self.adopted.append(gz.copy())
        self.n_samples = 0          # as the real one: its samples dropped


class _RekeyEstimator(_Estimator):
    """One with ``rekey`` (the next image is the keyframe, samples kept): recorded as a None."""

    def rekey(self):
        self.adopted.append(None)


def _gated_driver(tolerance, make_estimator=_Estimator):
    servo = _RecordingServo()

    class Sensor:
        x, y, estimator = np.full((2, 2), 0.01), np.full((2, 2), 0.04), make_estimator()
    servo.sensor = Sensor()
    tm = TimingConfig(image_rate=10.0, odometry_tolerance=tolerance)
    return TimedDriver(servo, FreeProbe(np.eye(4)), tm, 0.04, 0.0, seed=0, image_pose=lambda ta, T: T,
                       measured=lambda ta, T: T, compensated=True), Sensor.estimator


def test_odometry_gate_restarts_the_keyframe_when_the_target_motion_is_not_known():
    drv, est = _gated_driver(0.25)
    drv._gate_odometry(None, 0.0, 0.1)                 # no filter: the target's motion is unknown
    assert drv.odometry_restarts == 1 and len(est.adopted) == 1
    assert est.n_samples == 4                            # the count the servo's open-loop test reads
    kf = TargetVelocityKalman(0.04, q=1e-8, r=1e-14)     # a well-known, slowly varying target twist
    for i in range(20):
        kf.update_at(i * 0.04, np.full(6, 0.01))
    drv._gate_odometry(kf, 0.76, 0.80)
    assert drv.odometry_restarts == 1                    # trusted: the estimator keeps its keyframe
    loose = TargetVelocityKalman(0.04, q=1e-2, r=1e-6)   # σ ≈ 1 mm/s: 0.04 mm of elevation a period
    loose.update_at(0.0, np.zeros(6))
    calls = 0
    while drv.odometry_restarts == 1 and calls < 20:     # the uncertainty adds up until a restart
        drv._gate_odometry(loose, 0.0, 0.04)
        calls += 1
    assert 2 <= calls < 20 and drv.odometry_restarts == 2 and np.array_equal(est.adopted[-1], est.gz)
    drv, est = _gated_driver(0.25, _RekeyEstimator)
    drv._gate_odometry(None, 0.0, 0.1)
    assert drv.odometry_restarts == 1 and est.adopted == [None] and est.n_samples == 4   # rekey()


def test_odometry_gate_off_with_an_infinite_tolerance():
    import math

    drv, est = _gated_driver(math.inf)
    drv._gate_odometry(None, 0.0, 0.4)
    assert drv.odometry_restarts == 0 and not est.adopted
    with pytest.raises(ValueError, match="odometry_tolerance"):
        TimingConfig(odometry_tolerance=-1.0)
    assert not TimingConfig(odometry_tolerance=0.5).active       # a method parameter, not a set-up one


def test_odometry_tolerance_option():
    import argparse

    from sonoservo.cli._timing import add_timing_options, timing_kwargs

    p = argparse.ArgumentParser()
    add_timing_options(p, "tracking")
    tm = timing_kwargs(p.parse_args(["--image-rate", "10", "--odometry-tolerance", "inf"]))["timing"]
    assert tm.odometry_tolerance == float("inf") and tm.to_dict()["odometry_tolerance"] is None
    assert timing_kwargs(p.parse_args(["--image-rate", "10"]))["timing"].odometry_tolerance == 0.25
    with pytest.raises(ValueError, match="--odometry-tolerance"):
        timing_kwargs(p.parse_args(["--image-rate", "10", "--odometry-tolerance", "-0.1"]))
    q = argparse.ArgumentParser()
    add_timing_options(q, "positioning")                  # positioning has no on-line tracking odometry
    assert "odometry_tolerance" not in vars(q.parse_args([]))
