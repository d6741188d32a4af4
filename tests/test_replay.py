"""Offline replay (issue 14, item 4): the servo run on a recorded tracked sequence. A synthetic
sweep rendered from a volume along a known trajectory and written with the PLUS writer (every
suite), and PLUS's spine-phantom recording when the shared data folder is present."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.bridges.plus import Sequence, matrix_from_plus, read_sequence, write_sequence
from sonoservo.cli import main
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import Probe2D
from sonoservo.tasks.replay import REPLAY_COLUMNS, ReplayConfig, ReplayError, run_replay

N_FRAMES, DESIRED = 11, 5
SP = 0.5e-3


def _trajectory():
    """Probe poses (volume frame = reference) of a sweep through the desired pose: elevation
    −2.5 … 2.5 mm with a lateral drift and a tilt about y."""
    s = np.linspace(-1.0, 1.0, N_FRAMES)
    return np.stack([se3.pose_from_mm_deg([0.4 * x, 0.0, 2.5 * x, 0.0, 1.5 * x, 0.0]) for x in s])


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """The sweep as a PLUS file: ProbeToTracker and ReferenceToTracker (the replay chains them)."""
    probe = Probe2D(width=70, height=70, pixel_size=(SP, SP), roi_size=(40, 40))
    render = make_sensor(default_phantom("small"), "2d", FeatureConfig(gradient="exact", smoothing=(0,)),
                         probe=probe)
    poses = _trajectory()
    frames = np.stack([np.clip(render.full_image(T), 0, 255) for T in poses]).astype(np.uint8)
    ref = se3.pose_from_mm_deg([100.0, -20.0, 300.0, 10.0, -5.0, 30.0])   # the reference marker in the tracker
    seq = Sequence(frames, {"ProbeToTracker": ref @ poses, "ReferenceToTracker": np.broadcast_to(ref, poses.shape)},
                   timestamps=10.0 + 0.05 * np.arange(N_FRAMES), pixel_spacing=(SP, SP))
    return write_sequence(tmp_path_factory.mktemp("replay") / "sweep.igs.mha", seq), poses


def _cfg(**kw):
    return ReplayConfig(desired_frame=DESIRED, roi_size=(40, 40), features=FeatureConfig(smoothing=(1e-3,)), **kw)


def test_replay_commands_a_twist_back_toward_the_desired_frame(sweep):
    path, poses = sweep
    res = run_replay(path, _cfg())
    tr, ci = res.trace, REPLAY_COLUMNS.index
    assert tr.shape == (N_FRAMES, len(REPLAY_COLUMNS))
    np.testing.assert_array_equal(tr[:, ci("frame")], np.arange(N_FRAMES))
    np.testing.assert_allclose(tr[:, ci("time_s")], 0.05 * np.arange(N_FRAMES), atol=1e-9)
    # the recorded pose error and motion are those of the trajectory (chained through the reference)
    err = np.stack([se3.mm_deg_from_pose(se3.inv(poses[DESIRED]) @ T) for T in poses])
    np.testing.assert_allclose(tr[:, ci("tx_mm"):ci("tx_mm") + 6], err, atol=1e-6)
    mz = tr[1:, ci("mz_mm_s")]
    np.testing.assert_allclose(mz, 0.5 / 0.05, rtol=0.05)       # 0.5 mm per 50 ms along the elevation
    # at the desired frame: no error, no twist
    assert tr[DESIRED, ci("visual_error")] == 0 and np.all(tr[DESIRED, ci("vx_mm_s"):ci("vx_mm_s") + 6] == 0)
    s = res.summary()
    assert s["frames"] == N_FRAMES and s["frames_with_twist"] >= N_FRAMES - 3
    # the commanded twist points back: negative correlation with the pose error, pooled and on the
    # two swept axes (elevation ±2.5 mm, tilt ±1.5°: −0.90, −0.66 measured; the 0.4 mm lateral drift
    # is not recovered in one pass, +0.67)
    assert s["twist_pose_error_correlation"] < -0.3
    for axis in ("tz", "ry"):
        assert s["twist_pose_error_correlation_per_axis"][axis] < -0.5, (axis, s["twist_pose_error_correlation_per_axis"])
    assert s["cos_goal_translation_median"] > 0.5 and s["cos_goal_positive_fraction"] > 0.7
    assert s["desired_frame"] == DESIRED and s["transform"] == "ProbeToReference"


def test_a_16_bit_recording_replays_as_its_8_bit_original(sweep, tmp_path):
    """Frames off the 0–255 scale are mapped from the desired frame's range (docs/MODEL.md §2.1):
    the same frames stored ×16 + 5 in 16 bits command the same twists."""
    path, _ = sweep
    seq = read_sequence(path)
    wide = Sequence((seq.frames.astype(np.uint16) * 16 + 5), seq.transforms, timestamps=seq.timestamps,
                    pixel_spacing=(SP, SP))
    p16 = write_sequence(tmp_path / "wide.igs.mha", wide)
    a, b = run_replay(path, _cfg()), run_replay(p16, _cfg())
    assert a.extra["intensity_map"] is None and b.extra["intensity_map"]["mode"] == "auto"
    lo, hi = b.extra["intensity_map"]["from"]
    tw = slice(REPLAY_COLUMNS.index("vx_mm_s"), REPLAY_COLUMNS.index("vx_mm_s") + 6)
    # the desired frame's range is not 0–255 exactly, so the scale differs by (hi − lo)/16/255
    k = (hi - lo) / 16.0 / 255.0
    np.testing.assert_allclose(b.trace[:, tw], a.trace[:, tw], rtol=0.02 + abs(1 - k), atol=1e-3)
    # the visual error is on the grey-level scale (as stored it would be 16 times the 8-bit one)
    ve = REPLAY_COLUMNS.index("visual_error")
    np.testing.assert_allclose(b.trace[:, ve], a.trace[:, ve] / k, rtol=1e-3, atol=1e-4)
    with pytest.raises(ReplayError, match="--intensity-range"):
        _cfg(intensity_range="2,1")


def test_replay_cli_writes_result_and_trace(sweep, tmp_path, capsys):
    path, _ = sweep
    out = tmp_path / "out"
    rc = main(["replay", str(path), "--desired-frame", str(DESIRED), "--roi-size", "40x40", "--smoothing", "1",
               "--gain", "0.5", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    with open(out / "trace.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == REPLAY_COLUMNS and len(rows) == N_FRAMES + 1
    s = json.loads((out / "result.json").read_text())
    assert s["task"] == "replay" and s["reason"] == "iteration_limit" and s["gain"] == 0.5
    assert s["frames"] == N_FRAMES and s["twist_pose_error_correlation"] < 0
    assert "replayed all 11 frames" in capsys.readouterr().out
    # one run per folder: an earlier run is refused without --overwrite
    assert main(["replay", str(path), "--desired-frame", "0", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_replay_bad_input_is_named(sweep, tmp_path, capsys):
    path, _ = sweep

    def fails(argv, *words):
        rc = main(["replay", *argv, "--out", str(tmp_path / f"o{len(words)}{argv[0][-3:]}")])
        err = capsys.readouterr().err
        assert rc == 2 and "Traceback" not in err, err
        for w in words:
            assert w in err, (w, err)

    fails([str(path), "--desired-frame", "11"], "desired frame 11 is out of range", "11 frames (0..10)")
    fails([str(path), "--desired-frame", "-1"], "--desired-frame -1")
    fails([str(path), "--desired-frame", "0", "--roi-size", "40,40"], "--roi-size")
    fails([str(path), "--desired-frame", "0", "--smoothing", "2,4"], "--smoothing", "non-increasing")
    fails([str(path), "--desired-frame", "0", "--transform", "StylusToReference"], "StylusToReference",
          "ProbeToTracker, ReferenceToTracker")
    fails([str(path), "--desired-frame", "0", "--image-to-probe", "1,2,3"], "--image-to-probe")
    bare = write_sequence(tmp_path / "bare.igs.mha", Sequence(read_sequence(path).frames))
    fails([str(bare), "--desired-frame", "0"], "bare.igs.mha", "no recorded probe pose", "none")
    (tmp_path / "notes.txt").write_text("hello")
    fails([str(tmp_path / "notes.txt"), "--desired-frame", "0"], "notes.txt", "unsupported sequence file type")
    with pytest.raises(ReplayError, match="matrix must be 'current'"):
        from sonoservo.servo.laws import ControlConfig

        ReplayConfig(control=ControlConfig(matrix="desired"))


def test_invalid_frames_are_skipped_not_lost(sweep):
    path, _ = sweep
    seq = read_sequence(path)
    seq.transform_status["ProbeToTracker"][2] = "INVALID"
    seq.image_status[7] = "INVALID"
    res = run_replay(seq, _cfg())
    tr, ci = res.trace, REPLAY_COLUMNS.index
    assert tr.shape[0] == N_FRAMES
    assert tr[:, ci("used")].tolist() == [0 if k in (2, 7) else 1 for k in range(N_FRAMES)]
    assert np.all(np.isnan(tr[[2, 7], ci("vx_mm_s")]))
    assert res.summary()["frames_used"] == N_FRAMES - 2
    seq.image_status[DESIRED] = "INVALID"
    with pytest.raises(ReplayError, match="desired frame 5 cannot be the target: its image status is INVALID"):
        run_replay(seq, _cfg())


def _spine():
    from conftest import shared_data_dir

    d = shared_data_dir()
    f = None if d is None else d / "plus_spine_phantom" / "SpinePhantomFreehand.igs.mha"
    return f if f is not None and f.is_file() else None


SPINE_SEQ = _spine()


@pytest.mark.skipif(SPINE_SEQ is None, reason="../shared/data/plus_spine_phantom not present")
def test_replay_on_the_plus_spine_phantom_sequence(tmp_path, capsys):
    from test_plus import PLUS_SPINE_IMAGE_TO_PROBE_MM as CAL

    res = run_replay(SPINE_SEQ, ReplayConfig(desired_frame=10, image_to_probe=matrix_from_plus(CAL, "ImageToProbe")))
    s = res.summary()
    assert res.trace.shape[0] == 21 and s["frames_used"] == 21
    assert s["pixel_size_mm"] == pytest.approx([0.0854, 0.0790], abs=1e-3)   # from PLUS's calibration
    # the sweep is mostly along the elevation: the commanded vz opposes the recorded tz error
    assert s["twist_pose_error_correlation_per_axis"]["tz"] < 0
    assert s["twist_pose_error_correlation"] < 0
    assert s["cos_goal_translation_median"] > 0.5
    cal = ",".join(repr(float(x)) for x in CAL.reshape(-1))
    assert main(["replay", str(SPINE_SEQ), "--desired-frame", "10", "--image-to-probe", cal,
                 "--out", str(tmp_path / "spine")]) == 0
    assert json.loads((tmp_path / "spine" / "result.json").read_text())["frames"] == 21
