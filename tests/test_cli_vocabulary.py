"""One vocabulary on the command line: sizes WxH / NXxNYxNZ through one parser, --smoothing a
coarse-to-fine list on every command that has it, value lists that start with a minus sign,
one set of --odometry names. In-process, on the parsed options and the configs they build (no
servo run)."""

from __future__ import annotations

import numpy as np
import pytest

from sonoservo.cli import build_parser, main
from sonoservo.cli import _common as C


def _args(*argv):
    return build_parser().parse_args(list(argv))


def _config(command, *argv):
    """The config the options of ``command`` build (without running anything)."""
    from sonoservo.cli import domain, phantom, positioning, run, serve_sim, tracking

    args = _args(command, *argv)
    build = {"positioning": positioning.build_config, "tracking": tracking.build_config,
             "domain": domain.build_settings, "serve-sim": serve_sim.build_config,
             "run": run.build_config, "phantom": phantom.build_config}[command]
    return build(args)


def _fails(capsys, argv, *words):
    """main(argv) exits with status 2 and a one-line error naming every word, no traceback."""
    rc = main(list(argv))
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)
    return err


# --- sizes -----------------------------------------------------------------------------------

def test_parse_size_is_the_one_size_syntax():
    assert C.parse_size("250x200", "--image-size") == (250, 200)
    assert C.parse_size(" 80X60×41 ", "--block-size", 3) == (80, 60, 41)
    assert C.parse_size("60,40", "--roi-size", legacy_comma=True) == (60, 40)
    for bad in ("60,40", "60", "60x40x2", "60x-4", "axb", "0x10", "1.5x2", ""):
        with pytest.raises(ValueError) as ex:
            C.parse_size(bad, "--roi-size")
        msg = str(ex.value)
        assert msg.startswith(f"--roi-size {bad!r}: expected WxH") and "e.g. --roi-size 250x250" in msg
    with pytest.raises(ValueError, match=r"--size '3x4': expected 'default', 'small' or NXxNYxNZ"):
        C.parse_size("3x4", "--size", 3, minimum=4, keywords=("default", "small"))


@pytest.mark.parametrize("command", ["positioning", "tracking", "domain"])
def test_probe_sizes_are_wxh_on_every_servo_command(command):
    cfg = _config(command, "--image-size", "120x100", "--roi-size", "50x60", "--pixel-size", "0.5")
    pm = (cfg.base if command == "domain" else cfg).probe_model
    assert (pm.width, pm.height, tuple(pm.roi_size)) == (120, 100, (50, 60))
    assert pm.pixel_size == pytest.approx((0.5e-3, 0.5e-3))
    cfg = _config(command, "--probe", "matrix", "--block-size", "20x16x9", "--voxel-size", "0.5,0.5,0.4")
    pm = (cfg.base if command == "domain" else cfg).probe_model
    assert (pm.width, pm.height, pm.depth) == (20, 16, 9)


def test_serve_sim_run_view_and_phantom_sizes():
    s = _config("serve-sim", "--image-size", "96x80", "--pixel-size", "0.5")
    assert tuple(s.image_size) == (96, 80) and s.pixel_size == pytest.approx((0.5e-3, 0.5e-3))
    assert tuple(_config("serve-sim", "--image-size", "96,80").image_size) == (96, 80)   # older form
    assert tuple(_config("serve-sim").image_size) == (250, 250)
    live, _ = _config("run", "--igtl", "1", "--roi-size", "60x40")
    assert live.roi_size == (60, 40)
    assert _config("run", "--igtl", "1", "--roi-size", "60,40")[0].roi_size == (60, 40)  # older form
    assert _config("run", "--igtl", "1")[0].roi_size == (100, 150)
    assert tuple(_config("phantom", "--out", "p.nrrd", "--size", "40x48x24").shape) == (40, 48, 24)


@pytest.mark.parametrize("argv, option, value, form", [
    (["positioning", "--image-size", "100,100"], "--image-size", "'100,100'", "WxH"),
    (["positioning", "--roi-size", "50"], "--roi-size", "'50'", "WxH"),
    (["positioning", "--probe", "matrix", "--block-size", "10x10"], "--block-size", "'10x10'", "NXxNYxNZ"),
    (["tracking", "--image-size", "100x"], "--image-size", "'100x'", "WxH"),
    (["domain", "--roi-size", "ax10"], "--roi-size", "'ax10'", "WxH"),
    (["serve-sim", "--image-size", "96x96x2"], "--image-size", "'96x96x2'", "WxH"),
    (["run", "--igtl", "1", "--roi-size", "60x-6"], "--roi-size", "'60x-6'", "WxH"),
    (["view", "--image-size", "2x250"], "--image-size", "'2x250'", "WxH"),
    (["view", "--roi-size", "100;150"], "--roi-size", "'100;150'", "WxH"),
    (["phantom", "--size", "40x48"], "--size", "'40x48'", "NXxNYxNZ"),
])
def test_a_bad_size_names_the_option_the_value_and_the_form(capsys, tmp_path, argv, option, value, form):
    out = {"view": "v.png", "phantom": "p.nrrd"}.get(argv[0], "out")
    if argv[0] != "serve-sim":  # no --out there
        argv = argv + ["--out", str(tmp_path / out)]
    err = _fails(capsys, argv, f"{option} {value}: expected", form)
    assert err.count("\n") == 1, err


def test_pixel_sizes_take_one_or_two_values(capsys, tmp_path):
    assert _config("positioning", "--pixel-size", "0.5,0.4").probe_model.pixel_size == pytest.approx((5e-4, 4e-4))
    assert _config("serve-sim", "--pixel-size", "0.5,0.4").pixel_size == pytest.approx((5e-4, 4e-4))
    _fails(capsys, ["serve-sim", "--pixel-size", "0.5,0,4"], "--pixel-size", "> 0 mm")


def test_view_renders_at_a_wxh_size(tmp_path, capsys):
    from sonoservo.imaging.volume import Volume, save_volume

    rng = np.random.default_rng(0)
    path = save_volume(Volume((rng.random((30, 30, 30)) * 255).astype(np.float32), (0.6e-3,) * 3),
                       tmp_path / "v.nrrd")
    img = tmp_path / "img.npy"
    assert main(["view", "--volume", str(path), "--image-size", "24x16", "--roi-size", "10x8",
                 "--pixel-size", "0.5", "--pose", "-1,0,0,0,-5,0", "--out", str(tmp_path / "v.png"),
                 "--image", str(img)]) == 0
    assert np.load(img).shape == (16, 24)


# --- smoothing -------------------------------------------------------------------------------

@pytest.mark.parametrize("command", ["positioning", "tracking", "domain", "run"])
def test_smoothing_is_a_coarse_to_fine_list_on_every_command(command, capsys, tmp_path):
    extra = ["--igtl", "1"] if command == "run" else []
    cfg = _config(command, *extra, "--smoothing", "8,4,2")
    fc = (cfg[0] if command == "run" else cfg.base if command == "domain" else cfg).features
    # run (external images) keeps the finest σ of the list, the others the whole schedule
    want = (2e-3,) if command == "run" else (8e-3, 4e-3, 2e-3)
    assert fc.smoothing == pytest.approx(want)
    cfg = _config(command, *extra, "--smoothing", "3")
    fc = (cfg[0] if command == "run" else cfg.base if command == "domain" else cfg).features
    assert fc.smoothing == pytest.approx((3e-3,))
    _fails(capsys, [command, *extra, "--smoothing", "4,8", "--out", str(tmp_path)], "--smoothing", "non-increasing")
    _fails(capsys, [command, *extra, "--smoothing", "4,-1", "--out", str(tmp_path)], "--smoothing", "in [0, 500] mm")
    _fails(capsys, [command, *extra, "--smoothing", "a", "--out", str(tmp_path)], "--smoothing")


# --- values that start with a minus sign -----------------------------------------------------

def test_value_lists_that_start_with_a_minus_sign():
    a = _args("positioning", "--initial-error", "-10,12,-14,10,20,-14", "--desired-pose", "-1,0,0,0,0,0",
              "--calibration-error", "-5,5", "--pose-noise", "0,0", "--max-speed", "-50,30")
    assert (a.initial_error, a.desired_pose, a.calibration_error) == ("-10,12,-14,10,20,-14", "-1,0,0,0,0,0",
                                                                      "-5,5")
    cfg = _config("positioning", "--initial-error", "-10,12,-14,10,20,-14")
    assert np.allclose(cfg.initial_error[:3], [-0.010, 0.012, -0.014])
    assert np.allclose(np.rad2deg(cfg.initial_error[3:]), [10, 20, -14])
    # the attached form, an abbreviated option and a single negative number still work
    a = _args("positioning", "--initial-error=-1,0,0,0,0,0", "--desired-p", "-2,0,0,0,0,0", "--gain", "-1")
    assert (a.initial_error, a.desired_pose, a.gain) == ("-1,0,0,0,0,0", "-2,0,0,0,0,0", -1.0)
    assert _args("tracking", "--desired-pose", "-1.5,0,0,0,0,0").desired_pose == "-1.5,0,0,0,0,0"
    assert _args("domain", "--desired-pose", "-.5,0,0,0,0,0").desired_pose == "-.5,0,0,0,0,0"
    s = _config("serve-sim", "--desired-pose", "-3,2,1,0,0,0", "--initial-error", "-2,1e-1,0,0,0,-4")
    assert np.allclose(s.pose[:3], [-3e-3, 2e-3, 1e-3]) and np.isclose(s.initial_error[0], -2e-3)
    assert _args("serve-sim", "--pose", "-3,0,0,0,0,0").pose == "-3,0,0,0,0,0"  # older name
    assert _args("view", "--out", "v.png", "--pose", "-5,0,0,0,-10,0").pose == "-5,0,0,0,-10,0"
    live, safety = _config("run", "--igtl", "1", "--roi-offset", "-5,3",
                           "--workspace", "-50,-50,-50,50,50,50")
    assert live.roi_offset == (-5, 3) and np.allclose(safety.workspace_min, [-0.05] * 3)
    # an option string after an option is still an option (a missing value)
    with pytest.raises(SystemExit):
        _args("positioning", "--initial-error", "--quiet")


def test_a_missing_value_shows_the_attached_form(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["positioning", "--initial-error"])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert "--initial-error=-10," in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        main(["positioning", "--initial-error", "-x,1,2,3,4,5"])
    assert "--initial-error=-10," in capsys.readouterr().err


# --- odometry --------------------------------------------------------------------------------

def test_one_set_of_odometry_names():
    # encoders: the robot's own odometry, in every command (tracking's and run's older names map to it)
    assert _config("positioning", "--odometry", "encoders").odometry == "encoders"
    assert _config("positioning", "--odometry", "pose").odometry == "pose"
    assert _config("positioning").odometry == "encoders"
    assert _config("domain", "--odometry", "pose").base.odometry == "pose"
    # the task configs take the same names (their older names are still accepted: see below)
    for name in ("encoders", "probe"):
        assert _args("tracking", "--odometry", name).odometry == "encoders"
        assert _config("tracking", "--odometry", name).odometry == "encoders"
    assert _config("tracking").odometry == "encoders"                           # auto, no Kalman
    assert _config("tracking", "--kalman").odometry == "compensated"            # auto with it
    assert _config("tracking", "--odometry", "tissue").odometry == "tissue"
    assert _config("tracking", "--odometry", "pose").odometry == "pose"
    for name, new, old in (("encoders", "encoders", "robot"), ("robot", "encoders", "robot"),
                           ("pose", "pose", "image"), ("image", "pose", "image"), ("auto", "auto", "auto")):
        assert _args("run", "--igtl", "1", "--odometry", name).odometry == new
        assert _config("run", "--igtl", "1", "--odometry", name)[0].odometry == new


@pytest.mark.parametrize("command, names", [
    ("positioning", ["encoders", "pose"]),
    ("domain", ["encoders", "pose"]),
    ("tracking", ["auto", "encoders", "pose", "tissue", "compensated", "probe (= encoders)"]),
    ("run", ["auto", "encoders", "pose", "robot (= encoders)", "image (= pose)"]),
])
def test_odometry_help_documents_every_name(command, names, capsys):
    with pytest.raises(SystemExit) as ex:
        main([command, "--help"])
    assert ex.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    opt = text[text.index("--odometry {"):]
    for n in names:
        assert (f"{n} = " if "=" not in n else n) in opt, (command, n)


@pytest.mark.parametrize("command, bad", [("positioning", "probe"), ("positioning", "tissue"),
                                          ("tracking", "gps"), ("run", "tissue")])
def test_an_unknown_odometry_name_is_refused(command, bad, capsys):
    extra = ["--igtl", "1"] if command == "run" else []
    with pytest.raises(SystemExit) as ex:
        main([command, *extra, "--odometry", bad])
    assert ex.value.code == 2
    err = capsys.readouterr().err
    assert "--odometry" in err and "invalid choice" in err and "Traceback" not in err


def test_size_metavars_in_the_help(capsys):
    for command, words in (("positioning", ["--image-size WxH", "--roi-size WxH", "--block-size NXxNYxNZ",
                                            "--smoothing MM[,MM...]"]),
                           ("serve-sim", ["--image-size WxH", "--desired-pose X,Y,Z,RX,RY,RZ"]),
                           ("run", ["--roi-size WxH", "--smoothing MM[,MM...]"]),
                           ("view", ["--image-size WxH", "--roi-size WxH"]),
                           ("phantom", ["--size default|small|NXxNYxNZ"])):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = capsys.readouterr().out
        for w in words:
            assert w in text, (command, w)


def test_task_configs_take_the_cli_odometry_names_and_their_older_ones():
    from sonoservo.tasks.live import LiveConfig
    from sonoservo.tasks.tracking import TrackingConfig

    assert TrackingConfig(odometry="probe").odometry == "encoders"
    assert TrackingConfig(odometry="encoders").odometry == "encoders"
    assert LiveConfig(odometry="image").odometry == "pose" and LiveConfig(odometry="robot").odometry == "encoders"
    for bad in (lambda: TrackingConfig(odometry="wheel"), lambda: LiveConfig(odometry="wheel")):
        with pytest.raises(ValueError, match="--odometry names"):
            bad()
