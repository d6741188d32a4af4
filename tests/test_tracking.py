"""Tests of the tracking task (sonoservo.tasks.tracking) and of ``sonoservo tracking``.

Everything runs on the small embedded phantom (96×96×64 voxels of 0.6 mm) with a small
2-D probe (ROI 30×40 pixels of 0.6 mm) and motions of a few millimetres, so that each
run is a few hundred fast iterations.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

from sonoservo import se3
from sonoservo.servo.laws import ControlConfig
from sonoservo.imaging.probes import Probe2D
from sonoservo.features.sensor import FeatureConfig, Sensor
from sonoservo.servo.stops import StopReason
from sonoservo.tasks.tracking import (TRACE_COLUMNS, TrackingConfig, proportional_lag, run_tracking)
from sonoservo.imaging.volume import Volume, save_volume
from sonoservo.sim.motion import SinusoidalMotion, TrajectoryMotion

COL = {c: i for i, c in enumerate(TRACE_COLUMNS)}
ERR = slice(COL["tx_mm"], COL["tx_mm"] + 6)


@pytest.fixture(scope="module")
def phantom() -> Volume:
    from sonoservo.imaging.phantom import default_phantom

    return default_phantom(size="small", seed=0)


@pytest.fixture(scope="module")
def probe() -> Probe2D:
    return Probe2D(width=60, height=60, roi_size=(30, 40))


def _run(vol, probe, gradient="online", **kw):
    fc = kw.pop("features", FeatureConfig(gradient=gradient))
    cc = kw.pop("control", ControlConfig(gain=10.0, matrix=kw.pop("matrix", "desired")))
    cfg = TrackingConfig(features=fc, control=cc, **kw)
    return run_tracking(vol, cfg, sensor=Sensor(vol, probe, fc))


@pytest.mark.parametrize("matrix", ["current", "desired"])
def test_static_volume_gives_zero_error(phantom, probe, matrix):
    res = _run(phantom, probe, matrix=matrix, motion="none", duration=1.0)
    assert not res.lost and res.reason == StopReason.ITERATION_LIMIT
    assert res.iterations == res.extra["init_iterations"] + 26
    assert np.all(res.max_pose_error < 1e-6)
    assert res.max_visual_error < 1e-3
    # the on-line initialisation went out and back (phase 0 rows) only with the current L̂
    pre = res.trace[res.trace[:, COL["phase"]] == 0]
    if matrix == "current":
        assert len(pre) == 10 and np.abs(pre[:, COL["tz_mm"]]).max() > 1.0
    else:
        assert len(pre) == 0


@pytest.mark.parametrize("matrix, odometry", [("desired", "probe"), ("current", "tissue")])
def test_tracks_a_sinusoid_with_the_proportional_lag(phantom, probe, matrix, odometry):
    # 4 mm out of plane, 2 mm vertical, period 5 s, λ = 10: lag ≈ A ω / √(λ² + ω²) ≈ 0.5 mm
    res = _run(phantom, probe, matrix=matrix, odometry=odometry, motion="sin:ty=2mm,tz=4mm,period=5s",
               duration=3.0)
    assert not res.lost, res.message
    lag = proportional_lag(4.0, 5.0, 10.0)
    tz = res.extra["steady_max_pose_error"][2]
    assert 0.6 * lag < tz < 1.6 * lag
    assert res.summary()["max_translation_error_mm"] < 1.5
    assert res.max_visual_error < 10.0
    # without servo the probe would be 4 mm away at the motion's peak: it did follow
    assert np.abs(res.column("target_tz_mm")).max() > 3.5


def test_online_gradient_with_probe_odometry_loses_gz(phantom, probe):
    # H1 violated: the robot odometry does not see the tissue move, so the on-line gz
    # estimate decays towards nonsense once the probe follows the tissue out of plane
    kw = dict(matrix="current", motion="sin:ty=2mm,tz=4mm,period=5s", duration=3.0)
    bad = _run(phantom, probe, odometry="probe", **kw)
    good = _run(phantom, probe, odometry="tissue", **kw)
    gb, gg = bad.column("gz_ratio"), good.column("gz_ratio")
    assert gb[0] == pytest.approx(gg[0])            # the same initialisation
    assert gb[-1] < 0.3 and gg[-1] > 0.7
    assert bad.extra["steady_max_pose_error"][2] > 3 * good.extra["steady_max_pose_error"][2]


def test_compensated_odometry_keeps_the_online_gz_with_the_kalman_filter(phantom, probe):
    # the probe odometry less the Kalman prediction of the target twist: the on-line estimator
    # sees (an estimate of) the motion relative to the tissue, measurable on a real set-up
    kw = dict(matrix="current", motion="sin:ty=2mm,tz=4mm,period=5s", duration=3.0, kalman=True)
    bad = _run(phantom, probe, odometry="probe", **kw)
    comp = _run(phantom, probe, **kw)                # auto → compensated with the Kalman filter
    assert comp.extra["odometry"] == "compensated" and bad.extra["odometry"] == "encoders"   # "probe" is its older name
    assert not comp.lost, comp.message
    assert comp.column("gz_ratio")[-1] > 0.7
    assert comp.extra["steady_max_translation_error_mm"] < 0.3 * bad.extra["steady_max_translation_error_mm"]
    with pytest.raises(ValueError, match="kalman"):
        TrackingConfig(odometry="compensated")


def test_kalman_feed_forward_divides_the_error(phantom, probe):
    # start from rest (cosine) so that no controller suffers a start-up jump
    motion = "sin:ty=2mm,tz=4mm,period=5s,phase=-90deg"
    base = _run(phantom, probe, motion=motion, duration=3.0)
    kal = _run(phantom, probe, motion=motion, duration=3.0, kalman=True)
    assert not base.lost and not kal.lost
    e0 = np.linalg.norm(base.tracking[:, ERR][:, :3], axis=1).max()
    e1 = np.linalg.norm(kal.tracking[:, ERR][:, :3], axis=1).max()
    assert e1 < e0 / 3.0, (e0, e1)
    # the feed-forward is the target velocity: compare with the truth after 0.5 s
    tr = kal.tracking[kal.tracking[:, COL["time_s"]] > 0.5]
    vh, vt = tr[:, COL["vhat_vz_mm_s"]], tr[:, COL["vtrue_vz_mm_s"]]
    assert np.sqrt(np.mean((vh - vt) ** 2)) < 0.15 * np.abs(vt).max()
    assert np.all(base.column("vhat_vz_mm_s") == 0)


def test_kalman_with_a_motion_at_speed_at_t0(phantom, probe):
    # sin(ωt) is at full speed at t = 0: the first period moves the target by v·dt before
    # any command acts; the steady error with the feed-forward stays far below the lag
    res = _run(phantom, probe, motion="sin:tz=4mm,period=5s", duration=3.0, kalman=True)
    first = abs(res.tracking[1, COL["tz_mm"]])
    v0 = 4.0 * 2 * np.pi / 5.0
    assert first == pytest.approx(v0 * 0.04, rel=0.1)
    assert res.extra["steady_max_pose_error"][2] < 0.3 * proportional_lag(4.0, 5.0, 10.0)


def test_roi_pushed_out_of_the_volume_stops_safely(phantom, probe):
    # the desired image 12 mm below the centre (the volume is ±19 mm deep), then the volume
    # jumps 20 mm in 40 ms: the probe (saturated at 50 mm/s) cannot follow
    times = [0.0, 0.2, 0.24, 2.0]
    poses = [np.eye(4), np.eye(4), se3.pose_from_mm_deg([0, 0, 20, 0, 0, 0]),
             se3.pose_from_mm_deg([0, 0, 20, 0, 0, 0])]
    res = _run(phantom, probe, motion=TrajectoryMotion(times, poses), duration=2.0,
               desired_pose=(0.0, 0.0, -12e-3, 0.0, 0.0, 0.0))
    assert res.lost and res.reason == StopReason.ROI_OUT_OF_VOLUME
    assert "outside the volume" in res.message
    last = res.trace[-1]
    assert last[COL["outside"]] > 0.25
    assert np.all(last[COL["vx_mm_s"]:COL["vx_mm_s"] + 6] == 0)  # stopped: zero twist
    assert 0.2 < res.extra["lost_time_s"] < 0.4
    assert res.summary()["lost"] is True


def test_lag_beyond_the_speckle_loses_the_target(phantom, probe):
    # λ = 0.5 against 8 mm at 2 s: the lag (≈ 7.8 mm) decorrelates the image
    res = _run(phantom, probe, motion="sin:tz=8mm,period=2s", duration=2.0,
               control=ControlConfig(gain=0.5, matrix="desired"), loss_patience=5)
    assert res.lost and res.reason == StopReason.TARGET_LOST
    rho = res.column("correlation")
    assert np.all(rho[-5:] < 0.5) and rho[0] > 0.99
    # disabled loss test: the same run goes on to the end, and its verdict follows the pose error
    # (issue 13: it ends 28° off, it did not track the whole duration)
    res2 = _run(phantom, probe, motion="sin:tz=8mm,period=2s", duration=2.0,
                control=ControlConfig(gain=0.5, matrix="desired"), loss_correlation=0.0)
    assert res2.reason in (StopReason.TARGET_LOST, StopReason.ROI_OUT_OF_VOLUME) and res2.lost
    assert res2.reason is StopReason.ROI_OUT_OF_VOLUME or res2.tracked_time == pytest.approx(2.0)


def test_config_rejects_bad_input():
    with pytest.raises(ValueError, match="motion"):
        TrackingConfig(motion="sin:tz=4mm")            # no period
    with pytest.raises(ValueError, match="odometry"):
        TrackingConfig(odometry="gps")
    with pytest.raises(ValueError, match="loss_correlation"):
        TrackingConfig(loss_correlation=1.5)
    with pytest.raises(ValueError, match="period"):
        TrackingConfig(period=0.0)
    with pytest.raises(ValueError, match="kalman_r"):
        TrackingConfig(kalman_r=(0.0, 1.0))
    assert TrackingConfig(duration=1.0, period=0.04).n_iterations == 26
    assert isinstance(TrackingConfig().motion, SinusoidalMotion)
    w = 2 * np.pi / 5.0
    assert proportional_lag(15.0, 5.0, 1.5) == pytest.approx(15 * w / np.hypot(1.5, w))  # ≈ 9.6 mm
    assert proportional_lag(15.0, 5.0, 1e6) < 1e-4


def test_cli_writes_result_and_plots(tmp_path):
    from sonoservo.cli import main

    # a synthetic speckle volume large enough for the default probe's 60 × 90 mm ROI
    rng = np.random.default_rng(3)
    d = ndimage.gaussian_filter(rng.standard_normal((40, 180, 130)), (2.0, 1.5, 1.5))
    d = (d - d.min()) / (d.max() - d.min()) * 255.0
    path = tmp_path / "vol.nrrd"
    save_volume(Volume(d.astype(np.float32), (0.6e-3, 0.6e-3, 0.6e-3)), path)
    out = tmp_path / "run"
    rc = main(["tracking", "--volume", str(path), "--motion", "sin:ty=1mm,tz=2mm,period=2s",
               "--duration", "0.6", "--gain", "10", "--kalman", "--matrix", "desired",
               "--smoothing", "1", "--intensity-noise", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    r = json.loads((out / "result.json").read_text())
    for key in ("lost", "reason", "max_pose_error", "rms_pose_error", "max_visual_error",
                "rms_visual_error", "mean_iteration_ms"):
        assert key in r
    assert r["lost"] is False and r["reason"] == "iteration_limit"
    assert len(r["max_pose_error"]) == 6 and len(r["rms_pose_error"]) == 6
    assert r["kalman"] is True and r["noise_floor"] > 0
    for f in ("trace.csv", "target_motion.png", "visual_error.png", "pose_error.png", "gz_pixel.png"):
        assert (out / f).stat().st_size > 0
    trace = np.loadtxt(out / "trace.csv", delimiter=",", skiprows=1)
    assert trace.shape == (16, len(TRACE_COLUMNS))
    # hybrid force/vision on moving tissue from the command line
    out2 = tmp_path / "force"
    assert main(["tracking", "--volume", str(path), "--motion", "sin:ty=1mm,period=2s", "--duration", "0.4",
                 "--gain", "10", "--kalman", "--matrix", "desired", "--smoothing", "1", "--force", "2",
                 "--out", str(out2), "--quiet"]) == 0
    rf = json.loads((out2 / "result.json").read_text())
    assert rf["force_n"] == 2.0 and abs(rf["final_force_n"] - 2.0) < 0.3
    assert (out2 / "force.png").stat().st_size > 0
    # a bad motion is a clear error (exit status 2)
    assert main(["tracking", "--volume", str(path), "--motion", "sin:tz=2mm", "--out", str(out)]) == 2


@pytest.mark.slow
def test_fig9_acceptance_on_the_default_phantom():
    """Fig. 9 (7 mm vertical, 15 mm out of plane, 5 s, 40 ms) at λ = 10 with L_s*."""
    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.features.sensor import make_sensor

    vol = default_phantom(size="default", seed=0)
    fc = FeatureConfig()
    sensor = make_sensor(vol, "2d", fc)
    res = {}
    for phase in ("0", "-90"):
        for kal in (False, True):
            cfg = TrackingConfig(features=fc, control=ControlConfig(gain=10.0, matrix="desired"),
                                 motion=f"sin:ty=7mm,tz=15mm,period=5s,phase={phase}deg",
                                 duration=10.0, kalman=kal)
            res[phase, kal] = run_tracking(vol, cfg, sensor=sensor)
    for r in res.values():
        assert not r.lost, r.message
    mt = {k: r.summary()["max_translation_error_mm"] for k, r in res.items()}
    st = {k: r.extra["steady_max_translation_error_mm"] for k, r in res.items()}
    # from rest: the feed-forward keeps the target within 0.5 mm, ≥ 3× better than without
    assert mt["-90", True] <= 0.5 and mt["-90", True] * 3 <= mt["-90", False]
    # at speed at t = 0: the first period costs v·dt ≈ 0.8 mm, then the same accuracy
    assert mt["0", True] < 1.0 and st["0", True] <= 0.5 and st["0", True] * 3 <= st["0", False]


def test_viper_arm_carries_the_probe(phantom, probe):
    # the same tracking with the probe on the simulated Viper s850: q̇ = J⁻¹ eW_p v realises the twist
    motion = "sin:ty=2mm,tz=4mm,period=5s,phase=-90deg"
    free = _run(phantom, probe, motion=motion, duration=2.0, kalman=True)
    arm = _run(phantom, probe, motion=motion, duration=2.0, kalman=True, robot="viper")
    assert not arm.lost and arm.summary()["robot"] == "viper"
    e_free = np.linalg.norm(free.tracking[:, ERR][:, :3], axis=1).max()
    e_arm = np.linalg.norm(arm.tracking[:, ERR][:, :3], axis=1).max()
    assert e_arm < 2.0 * e_free + 0.05, (e_free, e_arm)


def test_force_tracking_keeps_the_contact_and_the_target(phantom, probe):
    # hybrid force/vision on moving tissue: y_p to the force law, the Kalman feed-forward
    # on all six axes (y from the force: skin velocity = probe velocity − d(penetration)/dt)
    res = _run(phantom, probe, motion="sin:ty=3mm,tz=3mm,period=5s", duration=3.0, kalman=True, force=1.0)
    assert not res.lost, res.message
    f = res.column("force_n")
    assert abs(f[-1] - 1.0) < 0.15 and res.extra["steady_max_force_error_n"] < 0.3
    assert res.extra["steady_max_translation_error_mm"] < 0.3
    # vision alone on y: the force column stays 0
    assert np.all(_run(phantom, probe, motion="none", duration=0.2).column("force_n") == 0)


def test_force_tracking_roi_follows_the_depth_relative_to_the_skin(phantom, probe):
    # no feed-forward: the proportional force law lags the skin by v/λ_f in depth (about
    # 2 mm here), the ROI follows that depth change (measured by the force, (F − F*)/k̂)
    res = _run(phantom, probe, motion="sin:ty=3mm,period=3s", duration=3.0, force=3.0)
    assert not res.lost, res.message
    shift = res.column("roi_shift_px")
    depth = res.column("ty_mm")      # the image's y relative to the target = depth change
    assert np.abs(shift).max() >= 2
    assert np.all(np.abs(shift + np.round(depth / 0.6)) <= 1)


def test_force_tracking_stops_when_the_contact_is_lost(phantom, probe):
    # a skin moving away at 16 mm/s with λ_f = 1/s: F − F* would have to reach −16 N
    res = _run(phantom, probe, motion="sin:ty=5mm,period=2s", duration=3.0, force=1.0, force_gain=1.0)
    assert res.lost and res.reason == StopReason.CONTACT_LOST
    assert "contact lost" in res.message
    assert np.all(res.trace[-1, COL["vx_mm_s"]:COL["vx_mm_s"] + 6] == 0)
    with pytest.raises(ValueError, match="force"):
        TrackingConfig(force=-1.0)
    with pytest.raises(ValueError, match="ROI"):
        TrackingConfig(probe="matrix", force=1.0)


def test_tracking_refuses_a_motion_it_cannot_see(capsys):
    """A sinusoid faster than half the control rate, or a profile that starts after the tracked
    time, is refused by the task config and by the CLI (exit 2, one line naming --motion)."""
    from sonoservo.cli import main
    from sonoservo.tasks.tracking import TrackingConfig

    with pytest.raises(ValueError, match="half the control rate"):
        TrackingConfig(motion="sin:ty=5mm,period=0.05s", period=0.04, duration=2.0)
    with pytest.raises(ValueError, match="motion"):
        TrackingConfig(motion="sin:ty=5mm,period=2s,start=5s", period=0.04, duration=2.0)
    assert main(["tracking", "--motion", "sin:ty=5mm,period=0.05s", "--out", "/nonexistent-never-made"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--motion" in err[0] and "Traceback" not in err[0]
