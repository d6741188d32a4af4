"""The global stage (docs/GLOBAL.md): the simulated sweep and its reconstruction, slice-to-volume
registration (with and without its coarse search), the global-to-local hand-over, the bounded
search, and the `sweep` / `reconstruct` commands. Small phantom, small probes."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.bridges.plus import Sequence, read_sequence, write_sequence
from sonoservo.cli import main
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import Probe2D
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import load_volume, save_volume
from sonoservo.servo.registration import RegistrationConfig, SliceRegistration, register_slice
from sonoservo.sim.sweep import SweepConfig, SweepError, prior_to_volume, simulate_sweep, sweep_prior, volume_ncc
from sonoservo.tasks.global_stage import GlobalConfig, SearchConfig, bounded_search, global_stage

SWEEP_PROBE = Probe2D(width=90, height=90, roi_size=(40, 40))
PROBE = Probe2D(width=64, height=64, roi_size=(32, 32))
#: a start 9 mm / 17° from the pose to find
TRUE_POSE_MM_DEG = (6.0, -4.0, 5.0, 12.0, -10.0, 8.0)


def _reg_config(**kw):
    return RegistrationConfig(rot_range=np.deg2rad(15), rot_step=np.deg2rad(7.5), z_range=8e-3, xy_range=8e-3,
                              finest_pixel=0.6e-3, **kw)


@pytest.fixture(scope="module")
def vol():
    return default_phantom("small")


@pytest.fixture(scope="module")
def prior(vol):
    """A sweep of the small phantom (pose noise, 0.6 mm steps) reconstructed."""
    p, _ = sweep_prior(vol, SweepConfig(probe=SWEEP_PROBE, length=0.026, step=0.6e-3))
    return p


def _image(vol, T, probe=PROBE):
    return render_frames(vol, T, probe.frames(full=True)).images[0].copy()


# --- the sweep -------------------------------------------------------------------------------

def test_sweep_reconstructs_a_volume_close_to_the_source(vol, prior):
    assert volume_ncc(vol, prior) > 0.8
    # the prior sits where the sweep was: its frame is the volume's, shifted by the grid only
    T = prior_to_volume(vol, prior)
    assert np.allclose(T[:3, :3], np.eye(3)) and np.abs(T[:3, 3]).max() < 3e-3
    # the pose noise is real: a sweep tracked 3 mm / 3° off reconstructs a worse volume
    noisy, _ = sweep_prior(vol, SweepConfig(probe=SWEEP_PROBE, length=0.026, step=0.6e-3,
                                            tracker_noise=(3e-3, np.deg2rad(3.0))))
    assert volume_ncc(vol, noisy) < volume_ncc(vol, prior) - 0.1


def test_sweep_of_another_speckle_seed_is_not_the_source(vol):
    other = default_phantom("small", seed=1)
    cfg = SweepConfig(probe=SWEEP_PROBE, length=0.01, step=1e-3)
    same, _ = sweep_prior(vol, cfg)
    diff, s = sweep_prior(vol, cfg, render_volume=other)
    assert volume_ncc(vol, diff) < volume_ncc(vol, same) - 0.3
    assert s.sequence.n_frames == 11 and s.tracked_poses.shape == (11, 4, 4)
    assert not np.allclose(s.tracked_poses, s.true_poses)


def test_a_sweep_outside_the_volume_is_refused(vol):
    with pytest.raises(SweepError, match="leaves the volume") as e:
        simulate_sweep(vol, SweepConfig(probe=SWEEP_PROBE, length=0.2, step=2e-3))
    assert "smaller image" not in str(e.value)   # 200 mm: no image size helps, the sweep is too long
    # an image wider than the volume: the error names one that fits, and that one is accepted
    wide = Probe2D(width=200, height=200, pixel_size=SWEEP_PROBE.pixel_size, roi_size=(40, 40))
    with pytest.raises(SweepError, match=r"--image-size (\d+)x(\d+) --roi-size (\d+)x(\d+)") as e:
        simulate_sweep(vol, SweepConfig(probe=wide, length=0.01, step=2e-3))
    W, H, rw, rh = (int(x) for x in re.search(r"--image-size (\d+)x(\d+) --roi-size (\d+)x(\d+)", str(e.value)).groups())
    fit = Probe2D(width=W, height=H, pixel_size=SWEEP_PROBE.pixel_size, roi_size=(rw, rh))
    assert simulate_sweep(vol, SweepConfig(probe=fit, length=0.01, step=2e-3)).sequence.n_frames == 6
    with pytest.raises(SweepError, match="2-D probe"):
        SweepConfig(probe=object())


# --- registration ----------------------------------------------------------------------------

def test_registration_recovers_a_known_pose_and_needs_the_coarse_search(vol, prior):
    T = se3.pose_from_mm_deg(TRUE_POSE_MM_DEG)
    T_true = se3.inv(prior_to_volume(vol, prior)) @ T       # the pose in the prior's frame
    img = _image(vol, T)
    reg = SliceRegistration(prior, _reg_config())
    r = reg.register(img, PROBE.pixel_size)
    err = se3.mm_deg_from_pose(se3.inv(T_true) @ r.pose)
    assert np.abs(err[:3]).max() < 0.5 and np.abs(err[3:]).max() < 0.5, err
    assert r.candidates.shape[1:] == (4, 4) and r.evaluations > 1000 and r.score > 0.8
    # the coarse search switched off: the refinement alone, from the search centre, does not get there
    local = register_slice(img, PROBE.pixel_size, prior, _reg_config(coarse=False))
    err = se3.mm_deg_from_pose(se3.inv(T_true) @ local.pose)
    assert np.abs(err[:3]).max() > 1.0 or np.abs(err[3:]).max() > 1.0, err
    assert local.score < r.score


def test_registration_refuses_bad_inputs(prior):
    with pytest.raises(ValueError, match="2-D array"):
        register_slice(np.zeros(10), (1e-3, 1e-3), prior)
    with pytest.raises(ValueError, match="rot_range"):
        RegistrationConfig(rot_range=4.0)


# --- the global-to-local stage ---------------------------------------------------------------

def test_global_stage_moves_into_the_basin_and_the_intensity_law_finishes(vol, prior):
    from sonoservo.features.sensor import FeatureConfig
    from sonoservo.tasks.global_stage import positioning_from
    from sonoservo.tasks.positioning import PositioningConfig, run_positioning

    T_des = np.eye(4)
    T0 = se3.pose_from_mm_deg(TRUE_POSE_MM_DEG)
    reg = SliceRegistration(prior, _reg_config())
    # desired given as an image: registered in the prior too
    g = global_stage(vol, reg, T0, _image(vol, T_des), PROBE, GlobalConfig())
    err = se3.mm_deg_from_pose(se3.inv(T_des) @ g.pose)
    assert g.reached and g.desired is not None and len(g.path) > 10
    assert np.abs(err[:3]).max() < 1.0 and np.abs(err[3:]).max() < 1.0, err
    base = PositioningConfig(features=FeatureConfig(gradient="filters", smoothing=(2e-3,)),
                             probe_model=Probe2D(width=64, height=64, roi_size=(40, 40)))
    r = run_positioning(vol, positioning_from(g.pose, T_des, base))
    assert r.reason.value == "converged" and np.abs(r.final_pose_error).max() < 0.1


def test_global_stage_refuses_a_desired_of_the_wrong_shape(vol, prior):
    with pytest.raises(ValueError, match="desired must be"):
        global_stage(vol, SliceRegistration(prior, _reg_config()), np.eye(4), np.zeros((3, 3)), PROBE)


def test_bounded_search_finds_the_elevation_and_tilt(vol):
    want = _image(vol, np.eye(4))
    start = se3.pose_from_mm_deg([0, 0, 6, 4, -4, 0])
    r = bounded_search(vol, start, want, PROBE, SearchConfig(z_range=10e-3, tilt_range=np.deg2rad(8)))
    before = se3.mm_deg_from_pose(start)
    after = se3.mm_deg_from_pose(r.pose)
    assert abs(after[2]) < 1.0 < abs(before[2])
    assert np.abs(after[3:5]).max() < 1.5 and r.motion_time > 0 and len(r.scores) == len(r.poses)


# --- the commands ----------------------------------------------------------------------------

SMALL = ["--phantom-size", "small", "--image-size", "80x80", "--roi-size", "40x40"]


def test_sweep_and_reconstruct_commands_write_their_outputs(tmp_path, capsys):
    out, seq = tmp_path / "prior.mha", tmp_path / "sweep.igs.mha"
    assert main(["sweep", *SMALL, "--length", "12", "--step", "1", "--out", str(out), "--sequence", str(seq)]) == 0
    prior = load_volume(out)
    s = read_sequence(seq)
    assert s.n_frames == 13 and "ProbeToReference" in s.transforms and prior.data.max() > 0
    out2 = tmp_path / "again.nrrd"
    assert main(["reconstruct", str(seq), "--out", str(out2)]) == 0
    again = load_volume(out2)
    assert again.data.shape == prior.data.shape
    assert np.allclose(again.origin, prior.origin, atol=1e-6)
    assert "from 13 of 13 frames" in capsys.readouterr().out
    # a frame whose tracked transform is NaN is left out, and the count says so
    text = seq.read_bytes()
    key = b"Seq_Frame0004_ProbeToReferenceTransform = "
    i = text.index(key) + len(key)
    seq.write_bytes(text[:i] + b"nan" + text[text.index(b" ", i):])
    assert main(["reconstruct", str(seq), "--out", str(tmp_path / "holed.mha")]) == 0
    said = capsys.readouterr().out
    assert "from 12 of 13 frames" in said and "no valid, finite tracked transform" in said


def _fails(capsys, argv, *words):
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)


def test_the_commands_refuse_bad_inputs_with_exit_2(tmp_path, capsys):
    _fails(capsys, ["reconstruct", tmp_path / "none.igs.mha", "--out", tmp_path / "p.mha"], "no such file")
    bare = write_sequence(tmp_path / "bare.igs.mha", Sequence(np.zeros((3, 8, 8), np.uint8)))
    _fails(capsys, ["reconstruct", bare, "--out", tmp_path / "p.mha"], "no transform")
    _fails(capsys, ["sweep", *SMALL, "--length", "200", "--out", tmp_path / "p.mha"], "leaves the volume")
    _fails(capsys, ["sweep", *SMALL, "--out", tmp_path / "p.txt"], "--out", "unsupported file type")
    _fails(capsys, ["sweep", "--volume", tmp_path / "none.mha", "--phantom-seed", "2", "--out", tmp_path / "p.mha"],
           "--phantom-seed")
    _fails(capsys, ["sweep", *SMALL, "--step", "0", "--out", tmp_path / "p.mha"], "--step")
    assert not (tmp_path / "p.mha").exists()


def test_positioning_cli_with_a_prior_volume_or_a_search(tmp_path, prior, capsys):
    """`positioning --prior-volume FILE` and `--search`: the global stage before the intensity law,
    recorded in result.json; both at once, or with another probe, are refused (exit 2)."""
    pv = save_volume(prior, tmp_path / "prior.nrrd")
    small = ["--phantom-size", "small", "--image-size", "64x64", "--roi-size", "32x32", "--gradient", "filters",
             "--smoothing", "2", "--quiet"]
    assert main(["positioning", *small, "--initial-error", "6,-4,5,12,-10,8", "--prior-volume", str(pv),
                 "--out", str(tmp_path / "p")]) == 0, capsys.readouterr()
    r = json.loads((tmp_path / "p" / "result.json").read_text())
    assert r["global_stage"]["stage"] == "prior volume" and r["reason"] == "converged"
    assert max(abs(x) for x in r["global_stage"]["handover_error_mm_deg"]) < 3.0
    assert main(["positioning", *small, "--initial-error", "0,0,6,4,0,0", "--search",
                 "--out", str(tmp_path / "s")]) == 0
    assert json.loads((tmp_path / "s" / "result.json").read_text())["global_stage"]["stage"] == "search"
    capsys.readouterr()
    # a hand-over that matches the desired image worse than the start (a wrong registration) is
    # discarded: here a prior of unrelated speckle
    rng = np.random.default_rng(5)
    junk = save_volume(type(prior)(rng.uniform(1, 255, prior.data.shape).astype(np.float32), prior.spacing),
                       tmp_path / "junk.nrrd")
    main(["positioning", *small[:-1], "--max-iter", "300", "--initial-error", "1,-1,1,1,-1,1", "--prior-volume",
          str(junk), "--out", str(tmp_path / "j")])
    j = json.loads((tmp_path / "j" / "result.json").read_text())["global_stage"]
    assert j["kept"] is False and j["handover_error_mm_deg"] == j["start_error_mm_deg"]
    said = capsys.readouterr()
    assert "the intensity law starts where the probe was" in said.out and "Traceback" not in said.err
    assert main(["positioning", *small, "--search", "--prior-volume", str(pv), "--out", str(tmp_path / "b")]) == 2
    assert main(["positioning", "--probe", "matrix", "--search", "--out", str(tmp_path / "m")]) == 2
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("fill", [0.0, 40.0])
def test_a_prior_with_nothing_to_register_on_is_refused(tmp_path, capsys, prior, fill):
    """A prior volume of one grey level (or all 0, i.e. all outside): exit 2 before any work, the
    file named; the library's SliceRegistration refuses it too."""
    flat = save_volume(type(prior)(np.full((20, 20, 20), fill, np.float32), prior.spacing), tmp_path / "flat.mha")
    for argv in (["positioning"], ["tracking", "--reacquire"]):
        out = tmp_path / argv[0]
        assert main([*argv, "--prior-volume", str(flat), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert str(flat) in err and ("no texture" in err or "no voxel above 0" in err) and "Traceback" not in err
        assert not (out / "result.json").exists()
    with pytest.raises(ValueError, match="prior volume"):
        SliceRegistration(load_volume(flat))


class _WrongFirst(SliceRegistration):
    """A registration whose best pose is wrong (one of its coarse candidates is right): the prior
    is the rendering volume itself, so the true pose of an image is its pose in F_v."""

    def __init__(self, truth, wrong):
        self.truth, self.wrong, self.calls = truth, wrong, []

    def register(self, image, pixel_size, T_init=None, coarse=None):
        from sonoservo.servo.registration import RegistrationResult

        self.calls.append(coarse)
        if coarse is False:              # refinement from a candidate: that candidate
            pose = np.asarray(T_init, float)
        elif np.allclose(image, _image(self.vol, np.eye(4))):
            pose = np.eye(4)             # the desired image, at the volume's centre
        else:
            pose = self.wrong
        cands = np.stack([self.wrong, self.wrong @ se3.pose_from_mm_deg([0.5, 0, 0, 0, 0, 0]), self.truth])
        return RegistrationResult(pose, 0.5, cands, np.full(3, 0.5), 1, (1e-3,), {})


def test_a_discarded_registration_tries_the_other_candidates(vol):
    """The best registration is 15 mm / 20° wrong: the check discards its move, the other coarse
    candidates are refined and tried in turn (one refining to the pose already tried is skipped),
    and the right one is kept; every move made, there and back, is in the motion time. Without
    the cascade (a single candidate) the probe stays at the start."""
    from sonoservo.tasks.global_stage import global_start
    from sonoservo.tasks.positioning import PositioningConfig

    e0 = (4.0, -3.0, 5.0, 6.0, -5.0, 4.0)
    cfg = PositioningConfig.from_mm_deg(e0, probe_model=PROBE)
    T0 = se3.pose_from_mm_deg(e0)
    reg = _WrongFirst(truth=T0, wrong=se3.pose_from_mm_deg([-15, 10, -8, 20, -15, 10]))
    reg.vol = vol
    new, info = global_start(vol, cfg, prior=reg)
    assert info["kept"] and len(info["alternatives"]) == 1        # the near-duplicate was skipped
    assert np.abs(np.asarray(new.initial_error)).max() < 3e-4        # at the desired pose (the servo's tol)
    assert info["motion_time_s"] > 2 * 3.0                            # the wrong move, back, then the right one
    assert reg.calls.count(False) == 3

    class _One(_WrongFirst):
        def register(self, image, pixel_size, T_init=None, coarse=None):
            r = super().register(image, pixel_size, T_init, coarse)
            r.candidates = r.candidates[:1]
            return r

    one = _One(truth=T0, wrong=reg.wrong)
    one.vol = vol
    new1, info1 = global_start(vol, cfg, prior=one)
    assert not info1["kept"] and info1["alternatives"] == []
    assert np.allclose(np.asarray(new1.initial_error), np.asarray(cfg.initial_error))


def test_a_move_outside_the_safety_box_is_not_made(vol):
    """GlobalConfig.box bounds the global stage's move about the start: the wrong registration's
    goal (tens of mm away) is refused without moving (no motion time for it) and the right
    candidate, inside the box, is kept; a box smaller than the right move refuses every candidate
    and the probe never moves. The library's outside_box says why."""
    from sonoservo.tasks.global_stage import global_start, outside_box
    from sonoservo.tasks.positioning import PositioningConfig

    e0 = (4.0, -3.0, 5.0, 6.0, -5.0, 4.0)                       # the right move: 7.1 mm, 8.8°
    cfg = PositioningConfig.from_mm_deg(e0, probe_model=PROBE)
    T0 = se3.pose_from_mm_deg(e0)
    wrong = se3.pose_from_mm_deg([-15, 10, -8, 20, -15, 10])
    reg = _WrongFirst(truth=T0, wrong=wrong)
    reg.vol = vol
    new, info = global_start(vol, cfg, prior=reg, stage_config=GlobalConfig(box=(0.012, np.deg2rad(15))))
    assert "outside the safety box (12 mm, 15°)" in info["refused"] and info["kept"]
    assert np.abs(np.asarray(new.initial_error)).max() < 3e-4
    right_move_s = info["motion_time_s"]
    _, unboxed = global_start(vol, cfg, prior=reg)                # default box: the wrong move is made, and undone
    assert "refused" not in unboxed and unboxed["motion_time_s"] > right_move_s + 2.0
    new2, tight = global_start(vol, cfg, prior=reg, stage_config=GlobalConfig(box=(0.005, np.deg2rad(5))))
    assert not tight["kept"] and tight["motion_time_s"] == 0.0
    assert all("refused" in a for a in tight["alternatives"]) and tight["alternatives"]
    assert np.allclose(np.asarray(new2.initial_error), np.asarray(cfg.initial_error))
    assert outside_box(np.eye(4), T0, (0.012, np.deg2rad(15))) == ""
    assert "7.1 mm" in outside_box(np.eye(4), T0, (0.005, 1.0))
    with pytest.raises(ValueError, match="box"):
        GlobalConfig(box=(0.0, 1.0))


def test_global_box_option(tmp_path, capsys):
    """`--global-box MM,DEG` needs a global stage and two values > 0 (exit 2, named); a search
    whose best pose lies outside the box is not moved to."""
    assert main(["positioning", "--global-box", "30,20", "--out", str(tmp_path / "a")]) == 2
    assert "--global-box bounds the global stage" in capsys.readouterr().err
    assert main(["positioning", "--search", "--global-box", "30,0", "--out", str(tmp_path / "b")]) == 2
    assert "--global-box: expected two values > 0" in capsys.readouterr().err
    small = ["--phantom-size", "small", "--image-size", "64x64", "--roi-size", "32x32", "--gradient", "filters",
             "--smoothing", "2", "--quiet", "--max-iter", "5"]
    main(["positioning", *small, "--initial-error", "0,0,6,4,0,0", "--search", "--global-box", "1,1",
          "--out", str(tmp_path / "s")])
    g = json.loads((tmp_path / "s" / "result.json").read_text())["global_stage"]
    assert "outside the safety box (1 mm, 1°)" in g["refused"] and g["handover_error_mm_deg"] == g["start_error_mm_deg"]
