"""Input errors of issue 13 (item 7: inputs; item 6: the domain study's start): each case
is refused with a message that names the file / option / line / field and the limits,
before any expensive work, and leaves nothing behind that blocks the next run."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import SMALL_PROBE

from sonoservo import cli
from sonoservo.imaging.volume import Volume, VolumeError, load_volume, save_volume
from sonoservo.se3 import parse_pose
from sonoservo.sim.motion import TrajectoryMotion
from sonoservo.sim import motion_spec as MS


@pytest.fixture
def small():
    rng = np.random.default_rng(0)
    return Volume((rng.random((6, 7, 8)) * 200).astype(np.float32), (1e-3, 1e-3, 2e-3), source="small")


# ---------------------------------------------------------------------------------------
# volumes
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix,compress", [(".mha", False), (".mha", True), (".nrrd", False),
                                             (".nii", False), (".nii.gz", True)])
def test_truncated_volume_names_file_and_sizes(tmp_path, small, suffix, compress):
    import SimpleITK as sitk

    p = tmp_path / f"v{suffix}"
    img = sitk.GetImageFromArray(small.data)
    sitk.WriteImage(img, str(p), compress)
    b = p.read_bytes()
    p.write_bytes(b[: len(b) - 100])
    with pytest.raises(VolumeError) as ei:
        load_volume(p)
    msg = str(ei.value)
    assert str(p) in msg and "truncated" in msg.replace(str(p), "")
    assert "No such file" not in msg
    if not compress:
        assert f"expected {6 * 7 * 8 * 4} bytes" in msg


def test_truncated_mha_says_expected_and_got(tmp_path, small):
    import SimpleITK as sitk

    p = tmp_path / "v.mha"
    sitk.WriteImage(sitk.GetImageFromArray(small.data), str(p), False)
    b = p.read_bytes()
    p.write_bytes(b[:-100])
    with pytest.raises(VolumeError, match=rf"truncated.*expected {6 * 7 * 8 * 4} bytes of voxel data, got "
                                          rf"{6 * 7 * 8 * 4 - 100}"):
        load_volume(p)


@pytest.mark.parametrize("damage", ["flipped", "short"])
def test_compressed_mha_whose_stream_is_corrupt_or_short_is_refused(tmp_path, small, damage):
    """CompressedDataSize matches the bytes on disk, but they do not inflate to the volume: the
    reader would hand back zeros (it says so only on its stderr), the loader refuses."""
    import zlib

    import SimpleITK as sitk

    p = tmp_path / "v.mha"
    sitk.WriteImage(sitk.GetImageFromArray(small.data), str(p), True)
    head, _, _ = p.read_bytes().partition(b"ElementDataFile = LOCAL\n")
    raw = small.data.astype(np.float32).tobytes()
    body = zlib.compress(raw[: len(raw) // 2] if damage == "short" else raw)
    if damage == "flipped":
        body = body[:2] + bytes(x ^ 0xFF for x in body[2:40]) + body[40:]
    head = b"\n".join(b"CompressedDataSize = %d" % len(body) if x.startswith(b"CompressedDataSize") else x
                       for x in head.split(b"\n"))
    p.write_bytes(head + b"ElementDataFile = LOCAL\n" + body)
    with pytest.raises(VolumeError) as ei:
        load_volume(p)
    msg = str(ei.value)
    assert str(p) in msg and ("once inflated" in msg if damage == "short" else "zlib" in msg), msg
    p.write_bytes(head.replace(b"%d" % len(body), b"%d" % len(zlib.compress(raw))) + b"ElementDataFile = LOCAL\n"
                  + zlib.compress(raw))
    assert np.array_equal(load_volume(p).data, small.data)   # the same header with a whole stream loads


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
def test_volume_with_more_data_than_its_header_is_refused(tmp_path, small, suffix):
    """A header edited to one slice fewer than its data (DimSize 8 7 5 for 6 slices) would load the
    first five and leave the last unread."""
    import SimpleITK as sitk

    p = tmp_path / f"v{suffix}"
    sitk.WriteImage(sitk.GetImageFromArray(small.data), str(p), False)
    b = p.read_bytes()
    field = b"DimSize = 8 7 6" if suffix == ".mha" else b"sizes: 8 7 6"
    assert field in b
    p.write_bytes(b.replace(field, field[:-1] + b"5", 1))
    with pytest.raises(VolumeError, match=rf"{8 * 7 * 6 * 4} bytes of voxel data, {8 * 7 * 4} more than its "
                                          r"header's .* the header and the data disagree"):
        load_volume(p)


def test_mhd_with_missing_or_short_data_file(tmp_path, small):
    p = save_volume(small, tmp_path / "v.mhd")
    data = next(tmp_path.glob("v.*raw"))
    data.write_bytes(data.read_bytes()[:10])
    with pytest.raises(VolumeError, match=r"v\.mhd.*truncated"):
        load_volume(p)
    data.unlink()
    with pytest.raises(VolumeError, match=rf"v\.mhd.*data file .*{data.name}.*not found"):
        load_volume(p)


def test_plus_sequence_is_refused_as_a_volume(tmp_path):
    from sonoservo.bridges.plus import Sequence, write_sequence

    frames = np.random.default_rng(0).integers(0, 255, size=(4, 5, 7)).astype(np.uint8)
    T = np.repeat(np.eye(4)[None], 4, axis=0)
    seq = Sequence(frames, {"ProbeToTracker": T}, {}, timestamps=0.1 * np.arange(4), pixel_spacing=(2e-4, 2e-4))
    for name in ("sweep.igs.mha", "sweep.mha", "sweep.seq.nrrd"):
        p = write_sequence(tmp_path / name, seq)
        with pytest.raises(VolumeError) as ei:
            load_volume(p)
        msg = str(ei.value)
        assert str(p) in msg and "PLUS" in msg and "4" in msg and "reconstruct" in msg


def test_cli_truncated_volume_exit_2(tmp_path, small, capsys):
    p = save_volume(small, tmp_path / "v.mha")
    p.write_bytes(p.read_bytes()[:-50])
    rc = cli.main(["view", "--volume", str(p), "--out", str(tmp_path / "x.png")])
    err = capsys.readouterr().err
    assert rc == 2 and "truncated" in err.replace(str(p), "") and str(p) in err and "Traceback" not in err


@pytest.mark.parametrize("probe", ["2d", "matrix"])
def test_cli_volume_smaller_than_the_roi_is_refused_before_filtering(tmp_path, capsys, probe):
    """A spacing of 0.1 µm (metres written where mm were meant): the volume is 10 µm across, no pose
    holds the ROI. Before this check the 8 mm pre-filter (80 000 voxels of σ) ran for hours."""
    rng = np.random.default_rng(1)
    tiny = Volume((rng.random((40, 40, 40)) * 200).astype(np.float32), (1e-7, 1e-7, 1e-7), source="tiny")
    p = save_volume(tiny, tmp_path / "tiny.mha")
    rc = cli.main(["positioning", "--volume", str(p), "--probe", probe, "--out", str(tmp_path / "o"),
                   "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "smaller than the probe's" in err and "0.0001 mm" in err and "spacing" in err
    assert not (tmp_path / "o" / "result.json").exists()


def test_smoothing_wider_than_the_volume_is_refused(small):
    """σ above the volume's largest side (its escalation's too) blurs it into one grey level."""
    from sonoservo.features import FeatureConfig
    from sonoservo.features.sensor import Sensor
    from sonoservo.imaging.probes import Probe2D

    probe = Probe2D(width=8, height=8, pixel_size=(1e-3, 1e-3), roi_size=(4, 4))
    with pytest.raises(ValueError, match=r"smoothing \(--smoothing\): σ = 20 mm .* largest side \(10 mm\)"):
        Sensor(small, probe, FeatureConfig(smoothing=(0.02,)))
    with pytest.raises(ValueError, match=r"escalation .* σ = 16 mm"):
        Sensor(small, probe, FeatureConfig(smoothing=(0.008, 0.004)))   # auto: 2 × 8 mm
    Sensor(small, probe, FeatureConfig(smoothing=(0.008, 0.004), c2f_escalate=None))   # accepted
    with pytest.raises(ValueError, match=r"smoothing: σ values must be in \[0, 0.5\] m"):
        FeatureConfig(smoothing=(1e308,))


def test_a_probe_too_large_for_the_volume_gets_one_that_fits(tmp_path, capsys):
    """The paper's probe (an ROI of 60 × 90 mm) in a 40 mm volume: exit 2, and the message names a
    smaller probe of the same pixel size that fits at the desired pose; that probe then runs."""
    import re

    from scipy import ndimage

    rng = np.random.default_rng(3)
    data = ndimage.gaussian_filter(rng.random((80, 80, 80)), 3).astype(np.float32) * 400
    p = save_volume(Volume(data, (0.5e-3,) * 3, source="small40"), tmp_path / "v.mha")
    base = ["positioning", "--volume", str(p), "--quiet", "--max-iter", "5", "--initial-error", "1,0,0,0,0,1"]
    assert cli.main(base + ["--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    m = re.search(r"at this pose --image-size (\d+x\d+) --roi-size (\d+x\d+) fits", err)
    assert m and "outside the volume" in err, err
    rc = cli.main(base + ["--image-size", m[1], "--roi-size", m[2], "--out", str(tmp_path / "b")])
    assert rc in (0, 1), capsys.readouterr().err
    assert (tmp_path / "b" / "result.json").exists()


# ---------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("text", ["0,0,0,360,0,0", "0,0,0,0,0,-181", "0,0,0,130,130,0"])
def test_rotation_over_180_is_refused(text):
    with pytest.raises(ValueError, match=r"--initial-error.*180"):
        parse_pose(text, "--initial-error")


def test_rotation_of_180_is_accepted():
    np.testing.assert_array_equal(parse_pose("1,2,3,0,0,180", "--x"), [1, 2, 3, 0, 0, 180])


def test_cli_rotation_over_180_exit_2(capsys):
    rc = cli.main(["positioning", "--initial-error", "0,0,0,360,0,0", "--out", "/nonexistent/never"])
    err = capsys.readouterr().err
    assert rc == 2 and "--initial-error" in err and "180" in err and "Traceback" not in err


# ---------------------------------------------------------------------------------------
# motions
# ---------------------------------------------------------------------------------------
def test_motion_faster_than_nyquist_is_refused():
    with pytest.raises(ValueError, match=r"sin:ty=5mm,period=0\.05s.*ty.*0\.05 s.*0\.08 s.*--period 0\.04"):
        MS.parse_motion("sin:ty=5mm,period=0.05s", period=0.04, duration=12.0)
    with pytest.raises(ValueError, match=r"breath.*period"):
        MS.parse_motion("breath:ty=5mm,period=0.07s", period=0.04, duration=12.0)
    # at or below half the control rate: fine
    MS.parse_motion("sin:ty=5mm,period=0.08s", period=0.04, duration=12.0)
    MS.parse_motion("sin:ty=5mm,period=5s+sin:tz=1mm,period=1s", period=0.04, duration=12.0)
    with pytest.raises(ValueError, match=r"tz"):
        MS.parse_motion("sin:ty=5mm,period=5s+sin:tz=1mm,period=0.01s", period=0.04, duration=12.0)


def test_motion_starting_after_the_tracked_time_is_refused():
    with pytest.raises(ValueError, match=r"start=20s.*after.*12 s"):
        MS.parse_motion("sin:ty=5mm,period=5s,start=20s", period=0.04, duration=12.0)


def test_trajectory_outside_the_tracked_time_is_refused(tmp_path):
    p = tmp_path / "late.csv"
    p.write_text("t,tx,ty,tz,rx,ry,rz\n100,0,0,0,0,0,0\n101,5,0,0,0,0,0\n")
    with pytest.raises(ValueError, match=rf"{p.name}.*\[100, 101\] s.*\[0, 12\] s"):
        MS.parse_motion(str(p), period=0.04, duration=12.0)
    m = TrajectoryMotion.from_csv(p)
    with pytest.raises(ValueError, match=r"outside"):
        MS.check_motion(m, 0.04, 12.0, "--motion")
    early = tmp_path / "early.csv"
    early.write_text("t,tx,ty,tz,rx,ry,rz\n-10,0,0,0,0,0,0\n-5,5,0,0,0,0,0\n")
    with pytest.raises(ValueError, match=r"early\.csv"):
        MS.parse_motion(str(early), period=0.04, duration=12.0)
    ok = tmp_path / "ok.csv"
    ok.write_text("t,tx,ty,tz,rx,ry,rz\n-1,0,0,0,0,0,0\n5,5,0,0,0,0,0\n")
    MS.parse_motion(str(ok), period=0.04, duration=12.0)


def test_trajectory_csv_with_utf8_bom_is_accepted(tmp_path):
    p = tmp_path / "excel.csv"
    p.write_bytes("\ufefft,tx,ty,tz,rx,ry,rz\r\n0,0,0,0,0,0,0\r\n1,2,0,0,0,0,0\r\n".encode("utf-8"))
    m = TrajectoryMotion.from_csv(p)
    np.testing.assert_allclose(m.pose(1.0)[:3, 3], [2e-3, 0, 0])


def test_trajectory_csv_not_utf8_names_file(tmp_path):
    p = tmp_path / "bin.csv"
    p.write_bytes(b"t,tx,ty,tz,rx,ry,rz\n0,\xff\xfe,0,0,0,0,0\n")
    with pytest.raises(ValueError, match=r"bin\.csv.*UTF-8"):
        TrajectoryMotion.from_csv(p)


# ---------------------------------------------------------------------------------------
# the domain study: its store and its start
# ---------------------------------------------------------------------------------------
def _domain_row(**kw):
    from sonoservo.studies.domain_store import CSV_COLUMNS

    row = {c: "0" for c in CSV_COLUMNS}
    row.update(key="t1-r2-0", t_mm="1", r_deg="2", trial="0", signs="++++++", calib_signs="++++++",
               outcome="converged", reason="converged", iterations="10", time_to_converge_s="0.4",
               stage_kept="")
    row.update(kw)
    return ",".join(row[c] for c in CSV_COLUMNS)


@pytest.mark.parametrize("field,value", [("iterations", "ten"), ("t_mm", "1mm"), ("outcome", "maybe"),
                                         ("trial", "1.5")])
def test_domain_csv_bad_value_names_file_line_and_field(tmp_path, field, value):
    from sonoservo.studies.domain_store import CSV_COLUMNS, DomainStore

    st = DomainStore(tmp_path)
    st.csv.write_text(",".join(CSV_COLUMNS) + "\n" + _domain_row() + "\n"
                      + _domain_row(**{"key": "t1-r2-1", "trial": "1", field: value}) + "\n")
    with pytest.raises(ValueError) as ei:
        st.read()
    msg = str(ei.value)
    assert str(st.csv) in msg and "line 3" in msg and field in msg and repr(value) in msg
    assert "delete" in msg  # how to recover


def test_domain_csv_not_utf8_names_file_and_line(tmp_path):
    from sonoservo.studies.domain_store import CSV_COLUMNS, DomainStore

    st = DomainStore(tmp_path)
    st.csv.write_bytes((",".join(CSV_COLUMNS) + "\n" + _domain_row() + "\n").encode() + b"\xff\xfe,1\n")
    with pytest.raises(ValueError, match=r"domain\.csv.*line 3"):
        st.read()


@pytest.mark.parametrize("second,what", [
    (_domain_row(key="t1-r2-1", t_mm="7", trial="1"), r"key 't1-r2-1' is not the run of its fields.*t7-r2-1"),
    (_domain_row(), r"run 't1-r2-0' again \(first on line 2\)"),
    (",".join(_domain_row(key="t1-r2-1", trial="1").split(",")[:-3]), r"fields, expected")])
def test_domain_csv_edited_duplicated_or_short_row_is_refused(tmp_path, second, what):
    """A row whose key and fields tell two runs, a run twice, a row cut short inside the file: each
    would be counted wrong or silently run again; the resume refuses them, naming the line."""
    from sonoservo.studies.domain_store import CSV_COLUMNS, DomainStore

    st = DomainStore(tmp_path)
    st.csv.write_text(",".join(CSV_COLUMNS) + "\n" + _domain_row() + "\n" + second + "\n")
    with pytest.raises(ValueError, match=r"domain\.csv, line 3.*" + what):
        st.read()


def _tiny_settings(**kw):
    from sonoservo.features.sensor import FeatureConfig
    from sonoservo.servo.stops import StopConfig
    from sonoservo.studies.domain import DomainSettings
    from sonoservo.tasks.positioning import PositioningConfig

    base = PositioningConfig(features=FeatureConfig(gradient="filters", smoothing=(0.0,)),
                             stop=StopConfig(max_iter=5), **kw)
    return DomainSettings(base=base, translations_mm=(1.0,), rotations_deg=(2.0,), trials=1)


def test_domain_unreachable_scheduler_is_quick_and_leaves_nothing(tmp_path, small):
    from sonoservo.studies.domain import SchedulerError, run_domain

    out = tmp_path / "study"
    t0 = time.monotonic()
    with pytest.raises(SchedulerError, match=r"tcp://127\.0\.0\.1:1.*1 s"):
        run_domain(_tiny_settings(), small, out, scheduler="tcp://127.0.0.1:1", scheduler_timeout=1.0,
                   progress=False, plot=False, echo=None)
    assert time.monotonic() - t0 < 10
    assert not (out / "domain.json").exists() and not (out / "domain.csv").exists()


def test_domain_roi_check_at_start_leaves_nothing(tmp_path, small):
    from sonoservo.studies.domain import run_domain

    out = tmp_path / "study"
    with pytest.raises(ValueError, match=r"desired ROI|smaller than the probe.s ROI"):
        run_domain(_tiny_settings(), small, out, workers=0, progress=False, plot=False, echo=None)
    assert not (out / "domain.json").exists() and not (out / "domain.csv").exists()


def test_cli_domain_unreachable_scheduler(tmp_path, small, capsys):
    vol = save_volume(small, tmp_path / "v.nrrd")
    out = tmp_path / "study"
    t0 = time.monotonic()
    rc = cli.main(["domain", "--volume", str(vol), "--scheduler", "tcp://127.0.0.1:1", "--scheduler-timeout", "1",
                   "--out", str(out), "--quiet"])
    cap = capsys.readouterr()
    assert time.monotonic() - t0 < 15
    assert rc == 2 and "--scheduler" in cap.err and "tcp://127.0.0.1:1" in cap.err
    assert "Traceback" not in cap.err + cap.out and len(cap.err.strip().splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())
    rc = cli.main(["domain", "--volume", str(vol), "--scheduler-timeout", "0", "--out", str(out)])
    assert rc == 2 and "--scheduler-timeout" in capsys.readouterr().err


def test_trajectory_rotation_over_180_is_refused_not_wrapped(tmp_path):
    p = tmp_path / "spin.csv"
    p.write_text("t,tx,ty,tz,rx,ry,rz\n0,0,0,0,0,0,0\n1,0,0,0,270,0,0\n")
    with pytest.raises(ValueError, match=r"spin\.csv, line 3, columns rx,ry,rz.*270.*180"):
        TrajectoryMotion.from_csv(p)


def test_trajectory_csv_with_nul_byte_names_file_and_line(tmp_path):
    p = tmp_path / "nul.csv"
    p.write_bytes(b"t,tx,ty,tz,rx,ry,rz\n0,0,0,0\x00,0,0,0\n")
    with pytest.raises(ValueError, match=r"nul\.csv, line 2"):
        TrajectoryMotion.from_csv(p)


def test_reproduce_unreachable_scheduler_is_quick(tmp_path, small):
    from sonoservo.studies.common import SchedulerError, Setup
    from sonoservo.studies.reproduce import run_reproduce

    t0 = time.monotonic()
    with pytest.raises(SchedulerError, match=r"--scheduler tcp://127\.0\.0\.1:1: no Dask scheduler answered within 1 s"):
        run_reproduce(small, Setup(out=tmp_path / "r", scheduler="tcp://127.0.0.1:1", scheduler_timeout=1.0),
                      only="fig6ef", echo=lambda *a: None)
    assert time.monotonic() - t0 < 10
    with pytest.raises(ValueError, match="scheduler_timeout"):
        Setup(scheduler_timeout=-1)


# ---------------------------------------------------------------------------------------
# values that were silently dropped, wrapped, ignored or overwritten (the audit of session 10)
# ---------------------------------------------------------------------------------------
_SMALL = [*SMALL_PROBE, "--max-iter", "5", "--quiet"]


@pytest.mark.parametrize("extra,what", [
    (["--smoothing", "4,,2"], r"--smoothing: an empty item in '4,,2'"),
    (["--initial-error", "3,,-2.4,3,-3,-3,1.8"], r"--initial-error: expected 6"),
    (["--pose-noise", "3,1,"], r"--pose-noise: an empty item"),
    (["--calibration-error", "0,0,0,0,0,360"], r"--calibration-error: rotation .* 360°"),
    (["--calibration-error", "0,400"], r"--calibration-error '0,400': 400° on each axis"),
    (["--max-iter", "99999999999"], r"--max-iter 99999999999: expected an iteration limit in \[1, 1000000\]"),
    (["--volume", ""], r"--volume: an empty value"),
    (["--trust-limit", "5"], r"--trust-limit: only with --trust"),
    (["--smoothing", "2", "--escalate", "16"], r"--escalate 16: --smoothing 2 has one level"),
    (["--smoothing", "2", "--coarse-roi", "80x90"], r"--coarse-roi: --smoothing 2 has one level"),
    (["--smoothing", "4,2", "--coarse-roi", "10x10"], r"--coarse-roi 10x10 is not larger than the ROI 60x80"),
    (["--smoothing", "4,2", "--escalate", "none", "--escalate-ratio", "0.5"], r"--escalate-ratio 0.5: only with"),
])
def test_cli_refuses_what_it_would_drop_wrap_or_ignore(tmp_path, capsys, extra, what):
    import re

    rc = cli.main(["positioning", *_SMALL, "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and re.search(what, err), err
    assert "Traceback" not in err and not (tmp_path / "o" / "result.json").exists()


@pytest.mark.parametrize("spec,what", [("sin:ty=7mm,,period=5s", "an empty item"), ("sin:ty=7mm,period=5s,", "an empty item")])
def test_motion_spec_with_an_empty_item_is_refused(spec, what):
    with pytest.raises(ValueError, match=what):
        MS.parse_motion(spec)


def test_reproduce_only_with_an_empty_name_is_refused():
    from sonoservo.studies.reproduce import select_experiments

    with pytest.raises(ValueError, match="an empty experiment name"):
        select_experiments("fig6,,fig7")
    assert "fig7" in select_experiments("fig6, fig7")


def test_two_outputs_on_one_path_are_refused(tmp_path, capsys):
    same = str(tmp_path / "same.mha")
    assert cli.main(["phantom", "--size", "small", "--out", same, "--labels", same]) == 2
    assert "--out and --labels both name" in capsys.readouterr().err and not (tmp_path / "same.mha").exists()
    assert cli.main(["sweep", "--out", same, "--sequence", same]) == 2
    assert "--out and --sequence both name" in capsys.readouterr().err


def test_config_naming_one_option_twice_is_refused(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("max_iter = 3\nmax-iter = 4\n")
    with pytest.raises(SystemExit) as ei:
        cli.main(["positioning", "--config", str(cfg), "--out", str(tmp_path / "o")])
    assert ei.value.code == 2 and "'max_iter' and 'max-iter' set the same option" in capsys.readouterr().err
    cfg.write_text("max_iter = 3\n[positioning]\nmax-iter = 2\n")   # the command's table overrides the top level
    from sonoservo.cli import read_config

    assert read_config(cfg, "positioning", ("positioning",)) == {"max-iter": 2}


@pytest.mark.parametrize("argv,what", [
    (["bench", "--soak-every", "50"], r"--soak-every: only with --soak"),
    (["bench", "--predict", "kalman"], r"--predict kalman: the prediction of a delayed loop"),
    (["positioning", *_SMALL, "--predict", "smith"], r"--predict smith: .* no delay"),
    (["positioning", *_SMALL, "--desired-force", "2"], r"--desired-force 2: .* neither is on"),
    (["tracking", *_SMALL, "--settle", "5", "--duration", "0.2"], r"--settle 5 s: .* choose --settle below"),
    (["run", "--divergence", "0.5,5"], r"--divergence: RATIO .* > 1"),
    (["phantom", "--seed", "-1", "--out", "p.mha"], r"--seed -1: expected a seed in \[0, 2⁶³\)"),
    (["sweep", "--seed", "-1", "--out", "s.mha"], r"--seed -1: expected a seed"),
    (["positioning", *_SMALL, "--pose-noise", "-3,1"], r"--pose-noise -3,1: expected two standard deviations ≥ 0"),
    (["view", "--roi-size", "100x100", "--image-size", "60x60", "--out", "v.png"], r"--roi-size 100x100: larger than"),
    (["tracking", *_SMALL, "--duration", "0.1", "--loss-patience", "0"], r"error: --loss-patience must be an integer ≥ 1"),   # not the field
    (["tracking", *_SMALL, "--duration", "0.1", "--settle", "-1"], r"error: --settle must be ≥ 0 s"),
])
def test_cli_refuses_options_it_would_ignore(tmp_path, capsys, argv, what):
    import re

    rc = cli.main(argv + (["--out", str(tmp_path / "o")] if argv[0] in ("positioning", "tracking") else []))
    err = capsys.readouterr().err
    assert rc == 2 and re.search(what, err), err


def test_run_robot_options_of_another_robot_are_refused():
    import argparse

    from sonoservo.cli.run import make_robot_arg

    ns = argparse.Namespace(robot="sim", robot_host="1.2.3.4", ros2_twist_topic="/sonoservo/probe_twist")
    with pytest.raises(ValueError, match=r"--robot-host 1\.2\.3\.4: the address of a ur or franka robot; --robot is sim"):
        make_robot_arg(ns, None, 0.04)
    ns = argparse.Namespace(robot="igtl", robot_host=None, ros2_twist_topic="/x")
    with pytest.raises(ValueError, match=r"--ros2-twist-topic /x: the topic of --robot ros2"):
        make_robot_arg(ns, None, 0.04)


def test_a_pixel_size_beside_the_files_calibration_is_refused(tmp_path, capsys):
    """--pixel-size is the pixel size of a sequence without calibration: beside the file's ImageToProbe it
    would be ignored (replay) or silently replace the calibration (reconstruct)."""
    from sonoservo.bridges.plus import Sequence, write_sequence

    n = 4
    P = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    P[:, 2, 3] = np.arange(n) * 1e-3
    seq = Sequence((np.arange(n * 30 * 30) % 251).reshape(n, 30, 30).astype(np.uint8),
                   {"ProbeToReference": P, "ImageToProbe": np.diag([2e-4, 2e-4, 2e-4, 1.0])},
                   timestamps=0.04 * np.arange(n))
    f = write_sequence(tmp_path / "s.igs.mha", seq)
    assert cli.main(["reconstruct", str(f), "--pixel-size", "5", "--out", str(tmp_path / "v.mha")]) == 2
    assert "holds its own ImageToProbe calibration" in capsys.readouterr().err
    assert cli.main(["reconstruct", str(f), "--out", str(tmp_path / "v.mha")]) == 0


@pytest.mark.parametrize("extra,rc", [([], 2), (["--intensity-range", "none"], None)])
def test_replay_black_level_above_the_grey_scale_is_refused(extra, rc):
    """On the 0–255 scale the frames are mapped to, a black level of 300 makes every pixel 'no echo'."""
    from sonoservo.cli.replay import build_config

    argv = ["replay", "seq.igs.mha", "--desired-frame", "0", "--black-level", "300", *extra]
    args = cli.build_parser().parse_args(argv)
    if rc == 2:
        with pytest.raises(ValueError, match=r"--black-level 300.0: expected a grey level in \[0, 255\)"):
            build_config(args)
    else:
        assert build_config(args).black_level == 300.0
