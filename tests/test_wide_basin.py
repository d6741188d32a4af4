"""A wider local basin (issue 12 item 1, docs/METHOD.md §1d): the multi-resolution ROI
(``FeatureConfig.coarse_roi``) and the trust-region law (``ControlConfig.trust``).

Small phantom and probe of tests/test_level_switch.py (90 × 90 pixels of 0.6 mm, ROI 60 × 80),
schedule 4 → 2 mm.
"""

import argparse
import re

import numpy as np
import pytest
from conftest import SMALL_PROBE

from sonoservo import se3
from sonoservo.cli import _common as C
from sonoservo.features.multires import carry_map, level_probe
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import ROI, Probe2D
from sonoservo.servo import IntensityServo, ServoConfig
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig, StopReason
from sonoservo.servo.trust import TrustRegion
from sonoservo.sim.carriers import FreeProbe

PROBE = dict(width=90, height=90, roi_size=(60, 80))
COARSE = (74, 84)
#: the coarse ROI of each gradient whose window (ROI + the filters' margin) stays in the small phantom
COARSE_OF = {"filters": (80, 90), "online": (80, 80)}


@pytest.fixture(scope="module")
def small():
    return default_phantom("small")


def _sensor(volume, gradient="filters", coarse_roi=COARSE):
    fc = FeatureConfig(gradient=gradient, smoothing=(4e-3, 2e-3), coarse_roi=coarse_roi)
    return make_sensor(volume, "2d", fc, probe=Probe2D(**PROBE))


def _servo_run(volume, gradient, start=(1.5, -1.0, 1.0, -1.0, 1.0, 1.0), max_iter=800, control=None,
               coarse_roi=COARSE, flip=False):
    """Servo a free probe from ``start`` (mm, deg); returns the commands, the feature count of
    each step and the servo. ``flip``: apply the opposite of each twist (a model that is wrong)."""
    sensor = _sensor(volume, gradient, coarse_roi)
    servo = IntensityServo(sensor, ServoConfig(period=0.04, stop=StopConfig(max_iter=max_iter),
                                               control=control or ControlConfig()))
    servo.set_desired(np.eye(4))
    probe = FreeProbe(se3.pose_from_mm_deg(start))
    cmds, sizes, T_prev = [], [], None
    for _ in range(max_iter):
        T = probe.pose().copy()
        cmd = servo.step(T, odometry=None if T_prev is None else se3.inv(T_prev) @ T)
        cmds.append(cmd)
        sizes.append(servo.observation.s.size)
        if cmd.stop:
            break
        probe.step(-cmd.twist if flip else cmd.twist, 0.04)
        T_prev = T
    return cmds, sizes, servo, se3.mm_deg_from_pose(probe.pose())


def test_the_coarse_level_observes_the_coarse_roi_and_the_finest_the_users(small):
    sensor = _sensor(small)
    assert sensor.sigma == 4e-3 and tuple(sensor.probe.roi_size) == COARSE
    assert sensor.n_features == COARSE[0] * COARSE[1]
    assert sensor.observe(np.eye(4)).gz.size == COARSE[0] * COARSE[1]
    sensor.set_sigma(2e-3)
    assert tuple(sensor.probe.roi_size) == (60, 80) and sensor.n_features == 60 * 80
    assert sensor.user_probe.roi_size == (60, 80)
    off = _sensor(small, coarse_roi=None)             # the option off: the user's ROI at every level
    assert off.n_features == 60 * 80


def test_level_probe_never_shrinks_and_keeps_the_image():
    p = Probe2D(**PROBE)
    assert level_probe(p, (40, 200)).roi_size == (60, 90)
    assert level_probe(p, None) is p
    m = np.arange(6.0).reshape(2, 3)
    out = carry_map(m, ROI(0, 0, 3, 2), ROI(1, 1, 3, 2))
    assert out[0, :2].tolist() == [4.0, 5.0] and out[1].tolist() == [m.mean()] * 3


@pytest.mark.parametrize("gradient", ["filters", "online"])
def test_positioning_with_a_coarse_roi_switches_to_the_users_roi_and_converges(small, gradient):
    coarse = COARSE_OF[gradient]
    cmds, sizes, servo, final = _servo_run(small, gradient, coarse_roi=coarse)
    assert cmds[-1].reason == StopReason.CONVERGED, (cmds[-1].reason, cmds[-1].message, final)
    sig = np.array([c.sigma for c in cmds])
    assert sig[0] == 4e-3 and sig[-1] == 2e-3
    sizes = np.array(sizes)
    assert np.all(sizes[sig == 4e-3] == coarse[0] * coarse[1])     # the coarse ROI at 4 mm ...
    assert np.all(sizes[sig == 2e-3] == 60 * 80)                   # ... the user's at the finest
    assert servo.s_star.size == 60 * 80 and servo.desired_image.shape == (80, 60)
    assert np.abs(final[:3]).max() < 0.1 and np.abs(final[3:]).max() < 0.1


def test_positioning_cli_with_a_coarse_roi_writes_its_difference_images(tmp_path):
    """The first image is taken at the coarse level's ROI and σ; the run's initial difference image
    is the start seen at the finest level, the desired image's (it was a broadcast error)."""
    from sonoservo import cli

    out = tmp_path / "o"
    rc = cli.main(["positioning", *SMALL_PROBE, "--smoothing", "4,2", "--coarse-roi", "72x80", "--initial-error",
                   "1.5,-1,1,-1,1,1", "--max-iter", "600", "--quiet", "--out", str(out)])
    assert rc == 0 and (out / "difference_initial.png").is_file() and (out / "difference_final.png").is_file()
    import json

    assert json.loads((out / "result.json").read_text())["reason"] == "converged"   # it reached the finest level


def test_a_coarse_roi_outside_the_volume_is_refused_with_one_that_fits(tmp_path, capsys):
    """The user's ROI fits at the desired pose, the coarse levels' does not: the error names
    --coarse-roi (not the probe) and the largest coarse ROI that fits, which then runs."""
    from sonoservo import cli

    base = ["positioning", *SMALL_PROBE, "--smoothing", "4,2", "--max-iter", "3", "--quiet"]
    assert cli.main(base + ["--coarse-roi", "90x90", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    m = re.search(r"--coarse-roi: the ROI of the coarse levels \(90x90 pixels\) is \d+% outside .* at this pose "
                  r"--coarse-roi (\d+x\d+) fits", err)
    assert m, err
    assert cli.main(base + ["--coarse-roi", m.group(1), "--out", str(tmp_path / "b")]) in (0, 1)


def test_the_trust_region_shrinks_the_step_when_the_cost_grows():
    H, b = np.eye(6), np.ones(6)
    e = np.full(100, 2.0, np.float32)
    for mode in ("step", "damping"):
        tr = TrustRegion(mode, 100.0, gain=1.0, period=0.04)
        v0 = tr.law(H, b, e, revision=1)
        v1 = tr.law(H, b, 1.5 * e, revision=1, v_prev=v0)     # the cost grew: ρ < 0
        assert tr.rho < 0 and np.linalg.norm(v1) < np.linalg.norm(v0)
        assert (tr.scale < 1.0) if mode == "step" else (tr.mu > 0)
        # the step's own predicted decrease: ρ = 1 lets the law relax back
        d = v1 * 0.04
        f_next = 0.5 * float(e @ e) * 1.5 ** 2 / e.size + (b @ d + 0.5 * d @ H @ d) / e.size
        e2 = np.full(100, np.sqrt(2 * f_next), np.float32)
        tr.law(H, b, e2, revision=1, v_prev=v1)
        assert abs(tr.rho - 1.0) < 1e-3 and tr.n_expand == 1
        tr.law(H, b, e2, revision=2, v_prev=v1)                # new features: no ratio
        assert np.isnan(tr.rho) and tr.n_shrink == 1


def test_the_trust_region_damps_a_servo_whose_steps_raise_the_cost(small):
    """The probe moves against the command (a wrong model): the cost grows, ρ < 0, and the
    adaptive damping makes the commanded twist smaller than the fixed law's."""
    runs = {}
    for trust in ("none", "damping"):
        cmds, _, servo, _ = _servo_run(small, "filters", max_iter=12, flip=True, coarse_roi=None,
                                       control=ControlConfig(trust=trust))
        moving = [c for c in cmds if not c.stop]
        runs[trust] = (np.linalg.norm(moving[-1].twist[:3]), servo)
    tr = runs["damping"][1]._trust
    assert runs["none"][1]._trust is None
    assert tr.n_shrink >= 5 and tr.mu >= 1.0
    assert runs["damping"][0] < 0.5 * runs["none"][0]


def test_the_trust_region_law_converges(small):
    cmds, _, servo, final = _servo_run(small, "filters", control=ControlConfig(trust="damping"), coarse_roi=None)
    assert cmds[-1].reason == StopReason.CONVERGED and np.abs(final).max() < 0.1
    assert servo._trust.n_expand > 0     # ρ was measured along the way


def test_options_are_validated_and_reach_the_configs():
    with pytest.raises(ValueError, match="coarse_roi"):
        FeatureConfig(coarse_roi=(0, 10))
    with pytest.raises(ValueError, match="trust must be"):
        ControlConfig(trust="wide")
    with pytest.raises(ValueError, match="trust_limit"):
        ControlConfig(trust_limit=0.5)
    p = argparse.ArgumentParser()
    C.add_feature_options(p)
    C.add_control_options(p)
    a = p.parse_args(["--coarse-roi", "150x200", "--trust", "step", "--trust-limit", "8"])
    assert C.feature_config(a, "2d").coarse_roi == (150, 200)
    cc = C.control_config(a)
    assert (cc.trust, cc.trust_limit) == ("step", 8.0)
    with pytest.raises(ValueError, match="--coarse-roi"):
        C.feature_config(p.parse_args(["--coarse-roi", "10"]), "2d")
    with pytest.raises(ValueError, match="--coarse-roi"):
        C.feature_config(p.parse_args(["--coarse-roi", "10x10"]), "matrix")
    with pytest.raises(ValueError, match="--trust-limit"):
        C.control_config(p.parse_args(["--trust-limit", "0"]))


def test_a_stalled_coarse_level_escalates_once_then_goes_down():
    from sonoservo.servo.schedule import CoarseToFine

    sch = CoarseToFine((8e-3, 4e-3), patience=3, escalate=16e-3, escalate_ratio=0.5)
    seen = [sch.sigma]
    for _ in range(4):                       # no progress at 8 mm: 10 grey levels all along
        if sch.update(10.0):
            seen.append(sch.sigma)
    assert seen == [8e-3, 16e-3] and sch.escalated
    assert sch.advance() and sch.sigma == 8e-3          # the 16 mm level ended: down again
    for _ in range(4):
        sch.update(10.0)
    assert sch.sigma == 4e-3 and sch.at_finest           # only once
    off = CoarseToFine((8e-3, 4e-3), patience=3)         # the option off: down at once
    for _ in range(4):
        off.update(10.0)
    assert off.sigma == 4e-3
    low = CoarseToFine((8e-3, 4e-3), patience=3, escalate=16e-3, escalate_ratio=0.5)
    for c in (10.0, 2.0, 2.0, 2.0, 2.0):              # it went below half its first error: down
        low.update(c)
    assert low.sigma == 4e-3 and not low.escalated
    with pytest.raises(ValueError, match="c2f_escalate"):
        FeatureConfig(smoothing=(8e-3, 4e-3), c2f_escalate=8e-3)
    with pytest.raises(ValueError, match="c2f_escalate_ratio"):
        FeatureConfig(c2f_escalate_ratio=0.0)


def test_the_servo_escalates_from_a_stalled_level_and_converges(small):
    """A coarse level that stalls at once (a schedule that wants 50 % per iteration) goes up to
    8 mm, then down through 4 and 2 mm, and the run converges at the user's finest σ."""
    from sonoservo.servo.schedule import CoarseToFine

    fc = FeatureConfig(gradient="filters", smoothing=(4e-3, 2e-3), c2f_escalate=8e-3)
    sensor = make_sensor(small, "2d", fc, probe=Probe2D(**PROBE))
    servo = IntensityServo(sensor, ServoConfig(period=0.04, stop=StopConfig(max_iter=800)))
    assert servo.schedule.escalate == 8e-3
    servo.schedule = CoarseToFine((4e-3, 2e-3), patience=3, min_rel_decrease=0.5, escalate=8e-3)
    servo.set_desired(np.eye(4))
    probe = FreeProbe(se3.pose_from_mm_deg((1.5, -1.0, 1.0, -1.0, 1.0, 1.0)))
    sig = []
    for _ in range(800):
        cmd = servo.step(probe.pose())
        sig.append(cmd.sigma)
        if cmd.stop:
            break
        probe.step(cmd.twist, 0.04)
    assert cmd.reason == StopReason.CONVERGED, (cmd.reason, cmd.message)
    levels = [s for i, s in enumerate(sig) if i == 0 or s != sig[i - 1]]
    assert levels == [4e-3, 8e-3, 4e-3, 2e-3], levels
    assert np.abs(se3.mm_deg_from_pose(probe.pose())).max() < 0.1
    p = argparse.ArgumentParser()
    C.add_feature_options(p)
    a = p.parse_args(["--escalate", "16", "--escalate-ratio", "0.25"])
    fc = C.feature_config(a, "2d")
    assert (fc.c2f_escalate, fc.c2f_escalate_ratio) == (16e-3, 0.25)
    with pytest.raises(ValueError, match="--escalate"):
        C.feature_config(p.parse_args(["--escalate", "6"]), "2d")
