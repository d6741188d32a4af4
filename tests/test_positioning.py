"""Positioning tasks that really converge (small phantom), stop safely, and the CLI outputs."""

import json

import numpy as np
import pytest

from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.servo.stops import StopReason
from sonoservo.tasks.positioning import PositioningConfig, run_positioning


@pytest.fixture(scope="module")
def small():
    return default_phantom("small")


def _probe(kind):
    if kind == "2d":
        return Probe2D(width=90, height=90, roi_size=(60, 80))
    if kind == "motorized":
        return MotorizedProbe(width=70, height=70, roi_size=(40, 50), n_frames=5, motor_offset=0.02)
    return MatrixProbe(width=30, height=26, depth=15)


def _run(vol, kind, gradient, err=(2, -2, 2, -2, 2, 2), max_iter=800, **kw):
    fc = FeatureConfig(gradient=gradient, smoothing=(2e-3,))
    cfg = PositioningConfig.from_mm_deg(initial_error=err, probe=kind, features=fc,
                                        stop=StopConfig(max_iter=max_iter), **kw)
    sensor = make_sensor(vol, kind, fc, probe=_probe(kind))
    return run_positioning(vol, cfg, sensor=sensor)


@pytest.mark.parametrize("kind,gradient", [("2d", "filters"), ("2d", "online"), ("motorized", "weighted"),
                                           ("motorized", "unweighted"), ("matrix", "filters")])
def test_positioning_converges(small, kind, gradient):
    r = _run(small, kind, gradient)
    assert r.reason == StopReason.CONVERGED, (r.reason, r.message, r.final_pose_error)
    assert np.all(np.abs(r.final_pose_error[:3]) < 0.1), r.final_pose_error
    assert np.all(np.abs(r.final_pose_error[3:]) < 0.1), r.final_pose_error
    # the visual error fell from its initial value
    assert r.trace[-1, 2] < 0.1 * r.trace[0, 2]


def test_mean_and_desired_matrices_and_lm(small):
    for kw in ({"control": ControlConfig(matrix="desired")}, {"control": ControlConfig(matrix="mean")},
               {"control": ControlConfig(law="lm", mu=0.01)}):
        r = _run(small, "2d", "filters", err=(1.5, -1, 1, -1, 1, 1), **kw)
        assert r.converged, (kw, r.reason, r.final_pose_error)


def test_noise_and_calibration_error(small):
    r = _run(small, "2d", "filters", err=(1.5, -1, 1, -1, 1, 1), intensity_noise=3.0,
             calibration_error=tuple(np.r_[[2e-3, -2e-3, 2e-3], np.deg2rad([2, -2, 2])]))
    assert r.reason == StopReason.CONVERGED, (r.reason, r.message)
    # the desired image is reached in the true image frame despite the calibration error
    assert np.linalg.norm(r.final_pose_error[:3]) < 0.3 and np.linalg.norm(r.final_pose_error[3:]) < 0.3
    assert r.extra["noise_floor"] > 0.05


@pytest.mark.parametrize("gradient", ["filters", "online"])
def test_coarse_to_fine_ends_at_the_finest_sigma(small, gradient):
    # the default kind of schedule, with pixel noise: the coarse level ends (converged or no
    # more progress), the task goes on at the finest σ (the on-line estimator re-initialised)
    fc = FeatureConfig(gradient=gradient, smoothing=(4e-3, 2e-3))
    cfg = PositioningConfig.from_mm_deg(initial_error=(2, -2, 2, -2, 2, 2), probe="2d", features=fc,
                                        stop=StopConfig(max_iter=1500), intensity_noise=3.0)
    r = run_positioning(small, cfg, sensor=make_sensor(small, "2d", fc, probe=_probe("2d")))
    assert r.reason == StopReason.CONVERGED, (r.reason, r.message, r.final_pose_error)
    sig = r.trace[:, 3]
    assert sig[0] == 4.0 and sig[-1] == 2.0 and np.all(np.diff(sig) <= 0)
    assert np.linalg.norm(r.final_pose_error[:3]) < 0.3 and np.linalg.norm(r.final_pose_error[3:]) < 0.3


def test_leaving_the_volume_stops_safely(small):
    # desired image near the elevation border, start beyond it: a safe stop, zero twist
    fc = FeatureConfig(gradient="filters", smoothing=(2e-3,))
    cfg = PositioningConfig(probe="2d", features=fc, initial_error=(0, 0, 2.5e-3, 0, 0, 0),
                            desired_pose=(0, 0, 0.018, 0, 0, 0))
    r = run_positioning(small, cfg, sensor=make_sensor(small, "2d", fc, probe=_probe("2d")))
    assert r.reason == StopReason.ROI_OUT_OF_VOLUME
    assert not r.converged and "outside the volume" in r.message
    assert r.iterations == 1 and np.all(r.trace[0, 10:16] == 0)


def test_viper_and_force_control(small):
    r = _run(small, "motorized", "weighted", err=(1.5, -0.5, -2, -1, 1, -1), robot="viper", force=1.0,
             period=1 / 12, control=ControlConfig(gain=0.8))
    assert r.reason == StopReason.CONVERGED, (r.reason, r.message, r.final_pose_error)
    assert abs(r.extra["final_force_n"] - 1.0) < 0.15
    assert np.all(np.abs(r.final_pose_error) < 0.2)


def test_bad_config():
    with pytest.raises(ValueError, match="probe"):
        PositioningConfig(probe="3d")
    with pytest.raises(ValueError, match="period"):
        PositioningConfig(period=0)
    with pytest.raises(ValueError, match="not available"):
        make_sensor(default_phantom("small"), "2d", FeatureConfig(gradient="weighted"), probe=_probe("2d"))


def test_cli_positioning_writes_outputs(tmp_path, small):
    from sonoservo.cli import main
    from sonoservo.imaging.volume import save_volume

    vol_path = save_volume(small, tmp_path / "v.nrrd")
    out = tmp_path / "run"
    rc = main(["positioning", "--volume", str(vol_path), "--initial-error", "1,-1,1,-1,1,1",
               "--gradient", "filters", "--max-iter", "60", "--out", str(out), "--quiet",
               "--video", str(out / "run.gif")])
    # the default 250×250 probe does not fit the small volume: a clear error, not a crash
    assert rc == 2
    rc = main(["positioning", "--volume", str(vol_path), "--desired-pose", "0,0,0,0,0,0",
               "--initial-error", "1,-1,1,-1,1,1", "--probe", "matrix", "--max-iter", "40",
               "--out", str(out), "--quiet", "--video", str(out / "run.gif")])
    assert rc in (0, 1)   # converged, or the iteration limit (not converged: exit 1, docs/OUTCOMES.md)
    res = json.loads((out / "result.json").read_text())
    for key in ("converged", "reason", "iterations", "final_pose_error", "final_visual_error",
                "mean_iteration_ms"):
        assert key in res
    assert len(res["final_pose_error"]) == 6
    for f in ("trace.csv", "visual_error.png", "pose_error.png", "difference_initial.png",
              "difference_final.png", "run.gif"):
        assert (out / f).stat().st_size > 0, f
    header = (out / "trace.csv").read_text().splitlines()[0]
    assert header.startswith("iteration,time_s,visual_error")


def test_force_vision_positioning_reaches_the_paper_error_in_15_s():
    """§VI-B on the default phantom: motorized probe (α = 1.4°, 3 frames, 12 cm deep), 12 Hz,
    λ = 0.4, the Viper arm, 1 N along y_p, from (9.9, −1.1, −13.9 mm, −2.4, 5.8, −2.1°): the
    error at t = 15 s within the paper's (0.1, 0.2, 0.7 mm, 0.1, 0.7, 0.1°)."""
    from sonoservo.studies.reproduce import ROBOT3D_PAPER, ROBOT3D_START, error_at_time

    vol = default_phantom()
    probe = MotorizedProbe(height=200, n_frames=3, alpha=np.deg2rad(1.4))
    fc = FeatureConfig(gradient="weighted")      # the default pre-filter: 8 → 4 mm
    period = 1.0 / 12.0
    cfg = PositioningConfig.from_mm_deg(ROBOT3D_START, probe="motorized", features=fc, n_frames=3,
                                        control=ControlConfig(gain=0.4), stop=StopConfig(max_iter=190),
                                        period=period, robot="viper", force=1.0)
    r = run_positioning(vol, cfg, sensor=make_sensor(vol, "motorized", fc, probe=probe))
    e15, how = error_at_time(r, 15.0, period)
    assert how == "trace", (r.reason, r.message)
    assert np.all(np.abs(e15) <= np.abs(ROBOT3D_PAPER)), e15
    assert abs(r.extra["final_force_n"] - 1.0) < 0.1


def test_cli_probe_geometry_on_a_real_volume(tmp_path):
    """Positioning on PLUS's reconstruction of a real tracked sweep (73 × 53 × 52 mm, 0.5 mm
    voxels, 71 % empty) with a probe sized for it from the command line."""
    from conftest import shared_data_dir

    from sonoservo.cli import main

    d = shared_data_dir()
    vol = None if d is None else d / "plus_spine_phantom" / "SpinePhantomFreehandReconstructed.mha"
    if vol is None or not vol.exists():
        pytest.skip("shared/data/plus_spine_phantom not present")
    out = tmp_path / "spine"
    assert main(["positioning", "--volume", str(vol), "--image-size", "100x100", "--pixel-size", "0.5",
                 "--roi-size", "50x60", "--initial-error", "2,-2,2,-2,2,2", "--out", str(out), "--quiet"]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["converged"], r["reason"]
    assert np.all(np.abs(r["final_pose_error"]) < 0.1)
    g = r["probe_geometry"]
    assert g["image_size"] == [100, 100] and g["pixel_size_mm"] == [0.5, 0.5] and g["roi_size"] == [50, 60]
    # the paper's default probe does not fit in this volume: a clear error, exit status 2
    assert main(["positioning", "--volume", str(vol), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    # an option of another probe kind is refused
    assert main(["positioning", "--volume", str(vol), "--block-size", "10x10x10", "--out",
                 str(tmp_path / "y"), "--quiet"]) == 2


def test_probe_model_in_the_config():
    from sonoservo.tasks.positioning import SetupConfig

    mp = MotorizedProbe(n_frames=3, alpha=np.deg2rad(2.0))
    cfg = PositioningConfig(probe="motorized", probe_model=mp)
    assert cfg.make_probe() is mp and cfg.n_frames == 3
    assert isinstance(SetupConfig(probe="matrix").make_probe(), MatrixProbe)
    with pytest.raises(ValueError, match="probe_model"):
        PositioningConfig(probe="2d", probe_model=mp)


def test_task_result_columns_by_name():
    """The trace is read by column name (TRACE_COLUMNS, TRACE_GROUPS), never by index."""
    from sonoservo.tasks.results import TRACE_COLUMNS, TRACE_GROUPS, TaskResult
    from sonoservo.servo.stops import StopReason

    tr = np.arange(3 * len(TRACE_COLUMNS), dtype=float).reshape(3, len(TRACE_COLUMNS))
    r = TaskResult(True, StopReason.CONVERGED, "", 3, np.zeros(6), 0.0, 1.0, tr, np.zeros((4, 4, 4)),
                   np.eye(4), np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)))
    assert np.array_equal(r.time_s, tr[:, TRACE_COLUMNS.index("time_s")])
    assert np.array_equal(r.visual_errors, tr[:, TRACE_COLUMNS.index("visual_error")])
    assert np.array_equal(r.pose_errors, tr[:, [TRACE_COLUMNS.index(c) for c in TRACE_GROUPS["pose_error"]]])
    assert np.array_equal(r.column("sigma_mm"), tr[:, TRACE_COLUMNS.index("sigma_mm")])
