"""Re-acquisition of a lost target during tracking (issue 12 item 3; sonoservo.tasks.reacquire),
the ``step:`` motion profile that tests it, and ``sonoservo tracking --reacquire``.

Small embedded phantom (96×96×64 voxels of 0.6 mm), a small 2-D probe (60×60 pixels, ROI
40×30), steps of a few millimetres and degrees: each run is a few hundred fast iterations. The
acceptance case (the default phantom, a 20 mm / 10° step of the Fig. 9 motion) is under
``@pytest.mark.slow``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, Sensor
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.registration import RegistrationConfig
from sonoservo.servo.stops import StopReason
from sonoservo.sim.motion import ComposedMotion
from sonoservo.sim.motion_spec import parse_motion
from sonoservo.sim.motion_step import StepMotion
from sonoservo.sim.sweep import SweepConfig, sweep_prior
from sonoservo.tasks.global_stage import SearchConfig
from sonoservo.tasks.reacquire import ReacquireConfig
from sonoservo.tasks.tracking import TRACE_COLUMNS, TrackingConfig, run_tracking

COL = {c: i for i, c in enumerate(TRACE_COLUMNS)}
PROBE = Probe2D(width=60, height=60, roi_size=(30, 40))
FC = FeatureConfig(gradient="filters", smoothing=(2e-3,))
#: a step out of the image plane that the intensity law does not recover from by itself
STEP = "step:tz=8mm,rx=6deg,at=1.5s"
#: the bounded search, small enough for the small phantom, at a robot's speed
SEARCH = SearchConfig(z_range=6e-3, z_step=1e-3, tilt_range=np.deg2rad(6.0), tilt_step=np.deg2rad(2.0),
                      speed=(0.05, np.deg2rad(60.0)))


@pytest.fixture(scope="module")
def vol():
    return default_phantom("small")


def _run(vol, motion, duration, reacquire=None, **kw):
    cfg = TrackingConfig(features=FC, control=ControlConfig(gain=10.0, matrix="desired"), motion=motion,
                         duration=duration, kalman=True, probe_model=PROBE, reacquire=reacquire, **kw)
    return run_tracking(vol, cfg, sensor=Sensor(vol, PROBE, FC))


def _translation_error(res):
    return np.linalg.norm(res.trace[:, COL["tx_mm"]:COL["tx_mm"] + 3], axis=1)


# --- the step motion ---------------------------------------------------------------------

def test_the_step_spec_parses_composes_and_refuses_bad_input():
    m = parse_motion("step:tx=3mm,rz=10deg,at=2s")
    assert isinstance(m, StepMotion)
    assert np.allclose(m.pose(1.99), np.eye(4))
    assert np.allclose(m.pose(2.0), se3.pose_from_vector([3e-3, 0, 0, 0, 0, np.deg2rad(10.0)]))
    assert np.allclose(m.pose(9.0), m.pose(2.0)) and np.all(m.twist(2.0) == 0)
    fig9 = parse_motion("sin:ty=7mm,tz=15mm,period=5s,phase=-90deg+step:tz=20mm,rx=10deg,at=5s")
    assert isinstance(fig9, ComposedMotion) and isinstance(fig9.motions[1], StepMotion)
    jump = se3.inv(fig9.pose(5.0 - 1e-6)) @ fig9.pose(5.0)
    assert abs(jump[2, 3] - 0.02) < 1e-4 and abs(np.rad2deg(se3.log_pose(jump)[3]) - 10.0) < 1e-3
    for bad, word in (("step:tz=2mm", "missing at"), ("step:at=1s", "no non-zero"), ("step:tz=2,at=1s", "unit"),
                      ("step:tz=2mm,at=1s,period=2s", "unknown key 'period'"), ("step:tz=2mm,at=-1s", "≥ 0"),
                      ("step:rx=400deg,at=1s", "more than 180°"), ("sin:ry=-3.2rad,period=5s", "more than 180°")):
        with pytest.raises(ValueError, match=word):
            parse_motion(bad)
    with pytest.raises(ValueError, match="after the end of the tracked time"):
        parse_motion("step:tz=2mm,at=20s", period=0.04, duration=12.0)


def test_the_step_moves_the_target_and_without_reacquire_the_run_stops_target_lost(vol):
    res = _run(vol, STEP, 3.0)
    t = res.trace[:, COL["time_s"]]
    assert np.all(res.trace[t < 1.5, COL["target_tz_mm"]] == 0)
    assert np.allclose(res.trace[t >= 1.5, COL["target_tz_mm"]], 8.0)
    assert res.lost and res.reason == StopReason.TARGET_LOST and res.extra["lost_intervals"] == []
    assert 1.5 < res.extra["lost_time_s"] < 2.5



def test_the_probe_holds_while_the_correlation_is_below_the_loss_threshold(vol):
    """loss_hold (default): after the first frame with ρ below loss_correlation, the twist is zero
    on every low frame whose ρ did not rise by more than loss_hold_rise; with loss_hold off the
    servo keeps moving on the wrong image."""
    held = _run(vol, STEP, 3.0)
    free = _run(vol, STEP, 3.0, loss_hold=False)
    for res, hold in ((held, True), (free, False)):
        tr = res.trace
        rho = tr[:, COL["correlation"]]
        low = np.flatnonzero((tr[:, COL["time_s"]] >= 1.5) & (rho < 0.5))
        assert len(low) >= 5 and res.reason == StopReason.TARGET_LOST
        flat = [i for i in low[1:-1] if rho[i] <= rho[i - 1] + 0.01]   # the last: the loss itself
        assert len(flat) >= 3, rho[low]
        v = np.abs(tr[flat][:, COL["vx_mm_s"]:COL["vx_mm_s"] + 6]).max()
        assert (v == 0.0) if hold else (v > 1.0), (hold, v)
    assert held.extra["loss_hold"] is True and free.extra["loss_hold"] is False


# --- re-acquisition ------------------------------------------------------------------------

def test_the_search_reacquires_the_target_and_tracking_resumes(vol):
    res = _run(vol, STEP, 7.0, ReacquireConfig(search=SEARCH))
    assert not res.lost and res.reason == StopReason.ITERATION_LIMIT, res.message
    (a, b), = res.extra["lost_intervals"]
    assert 1.5 <= a < 2.0 < b < 7.0
    ev, = res.extra["reacquisitions"]
    assert ev["stage"] == "search" and ev["outcome"] == "re-acquired" and ev["end_s"] == b
    err, = res.extra["reacquired_errors"]
    assert err["after"]["max_translation_mm"] < 0.1 and err["before"]["max_translation_mm"] < 0.1
    t = res.trace[:, COL["time_s"]]
    assert _translation_error(res)[(t > a) & (t < b)].max() > 5.0      # it was lost meanwhile
    assert res.iterations == 176                                          # the run did not stop


def test_a_prior_volume_reacquires_a_step_during_a_sinusoid(vol):
    prior, _ = sweep_prior(vol, SweepConfig(probe=Probe2D(width=64, height=64, roi_size=(32, 32)), length=0.026,
                                            step=0.6e-3))
    reg = RegistrationConfig(rot_range=np.deg2rad(15), rot_step=np.deg2rad(7.5), z_range=8e-3, xy_range=8e-3,
                             finest_pixel=0.6e-3)
    motion = "sin:ty=2mm,period=4s+step:tx=5mm,tz=6mm,rx=8deg,at=1.5s"
    res = _run(vol, motion, 4.0, ReacquireConfig(prior=prior, registration=reg, latency=0.2))
    assert not res.lost and res.reason == StopReason.ITERATION_LIMIT, res.message
    (a, b), = res.extra["lost_intervals"]
    ev, = res.extra["reacquisitions"]
    assert ev["stage"] == "prior volume" and ev["outcome"] == "re-acquired" and b - a < 1.5
    assert ev["attempts"][0]["ncc_reached"] > ev["ncc_at_loss"]
    assert res.extra["reacquired_errors"][0]["after"]["max_translation_mm"] < 0.1


def test_a_failed_reacquisition_stops_safely(vol):
    # far out of the search's range: the best image does not match, the run stops (target_lost, zero twist)
    narrow = SearchConfig(z_range=2e-3, z_step=1e-3, tilt_range=np.deg2rad(2.0), tilt_step=np.deg2rad(2.0),
                          speed=SEARCH.speed)
    res = _run(vol, "step:tz=10mm,at=1s", 6.0, ReacquireConfig(search=narrow))
    assert res.lost and res.reason == StopReason.TARGET_LOST
    assert "re-acquisition failed" in res.message and res.extra["lost_intervals"] == []
    assert res.extra["reacquisitions"][0]["outcome"] == "failed"
    assert np.all(res.trace[-1, COL["vx_mm_s"]:COL["vx_mm_s"] + 6] == 0) and res.iterations < 151
    # a search that would leave the safety box is not made
    res = _run(vol, STEP, 3.0, ReacquireConfig(search=SEARCH, box=(4e-3, np.deg2rad(30.0))))
    assert res.lost and res.reason == StopReason.WORKSPACE and "safety box" in res.message
    # the limit on the number of re-acquisitions
    res = _run(vol, STEP + "+step:tz=-8mm,at=6s", 8.0, ReacquireConfig(search=SEARCH, max_reacquisitions=1))
    assert res.lost and res.reason == StopReason.TARGET_LOST and "not tried" in res.message
    assert len(res.extra["lost_intervals"]) == 1 and res.extra["lost_time_s"] > 6.0


def test_bad_reacquire_settings_are_refused():
    for kw, word in (({"max_reacquisitions": 0}, "max_reacquisitions"), ({"min_ncc": 1.5}, "min_ncc"),
                     ({"box": (0.05, -1.0)}, "box"), ({"latency": -1.0}, "latency"), ({"prior": "x.mha"}, "prior")):
        with pytest.raises(ValueError, match=word):
            ReacquireConfig(**kw)
    from sonoservo.tasks.global_stage import SearchConfig

    for kw, word in (({"z_range": 1e6}, "≤ 100 mm"), ({"tilt_range": 7.0}, "≤ 90°"),
                     ({"z_range": 0.1, "z_step": 1e-6}, "images"), ({"speed": (0.0, 1.0)}, "speed")):
        with pytest.raises(ValueError, match=word):
            SearchConfig(**kw)
    with pytest.raises(ValueError, match="robot 'viper'"):
        TrackingConfig(reacquire=ReacquireConfig(), robot="viper")
    with pytest.raises(ValueError, match="loss_correlation 0"):
        TrackingConfig(reacquire=ReacquireConfig(), loss_correlation=0.0)


SMALL = ["--phantom-size", "small", "--image-size", "60x60", "--roi-size", "40x30", "--gradient", "filters",
         "--smoothing", "2", "--gain", "10", "--matrix", "desired", "--kalman", "--quiet"]


def test_the_tracking_command_reacquires_and_records_the_lost_intervals(tmp_path, capsys):
    from sonoservo.cli import main

    out = tmp_path / "r"
    assert main(["tracking", *SMALL, "--motion", STEP, "--duration", "7", "--reacquire", "--search",
                 "--search-range", "6,6", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["reason"] == "iteration_limit" and len(r["lost_intervals"]) == 1
    assert r["reacquisitions"][0]["outcome"] == "re-acquired" and r["reacquire"]["stage"] == "search"
    assert "re-acquired" in capsys.readouterr().out
    for argv, word in ((["--search"], "--reacquire"), (["--reacquire", "--search", "--prior-volume", "p.mha"],
                                                       "choose one"),
                       (["--reacquire", "--reacquire-latency", "soon"], "--reacquire-latency"),
                       (["--reacquire", "--reacquire-box", "0,10"], "--reacquire-box"),
                       (["--reacquire", "--search-range", "1e9,1"], "--search-range 1e9,1: the search's half-ranges"),
                       (["--reacquire", "--search-range", "20,400"], "≤ 90°")):
        assert main(["tracking", *SMALL, "--out", str(tmp_path / "x"), "--overwrite", *argv]) == 2
        assert word in capsys.readouterr().err


@pytest.mark.slow
def test_acceptance_a_20mm_10deg_step_of_the_fig9_motion_is_reacquired_with_a_prior(tmp_path):
    """The default phantom, the Fig. 9 motion from rest (λ = 10, L_s*, Kalman), a 20 mm / 10° step at
    t = 5 s; the prior from the default sweep (docs/GLOBAL.md §7)."""
    vol = default_phantom("default")
    prior, _ = sweep_prior(vol, SweepConfig(), render_volume=default_phantom("default", seed=1))
    cfg = TrackingConfig(control=ControlConfig(gain=10.0, matrix="desired"), kalman=True, duration=12.0,
                         motion="sin:ty=7mm,tz=15mm,period=5s,phase=-90deg+step:tz=20mm,rx=10deg,at=5s",
                         loss_patience=5, reacquire=ReacquireConfig(prior=prior, latency=0.2))
    res = run_tracking(vol, cfg)
    assert not res.lost and res.reason == StopReason.ITERATION_LIMIT, res.message
    (a, b), = res.extra["lost_intervals"]
    assert b - a < 3.0
    err, = res.extra["reacquired_errors"]
    assert err["after"]["max_translation_mm"] < 2 * err["before"]["max_translation_mm"] + 0.05
    assert err["after"]["max_rotation_deg"] < 0.05
