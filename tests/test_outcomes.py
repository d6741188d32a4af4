"""Every run's outcome is safe, honest and machine-readable (issue 13, docs/OUTCOMES.md): exit codes,
atomic outputs, one run per output folder, output paths checked before any work, the tracking
verdict that follows the error, clear errors instead of tracebacks."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from sonoservo.cli import main
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.volume import save_volume

# a probe that fits the small phantom (57.6 × 57.6 × 38.4 mm), fast gradient
PROBE = ["--image-size", "90x90", "--roi-size", "60x80", "--gradient", "filters", "--smoothing", "2", "--quiet"]
UNWRITABLE = "/proc/sonoservo-test/out"   # cannot be created, even by root


@pytest.fixture(scope="module")
def vol(tmp_path_factory):
    return str(save_volume(default_phantom("small"), tmp_path_factory.mktemp("v") / "small.nrrd"))


def _err(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def _pos(vol, out, *extra):
    return main(["positioning", "--volume", vol, *PROBE, "--out", str(out), *extra])


# -- item 3: exit codes ----------------------------------------------------------------------------
def test_positioning_safe_stop_is_not_exit_0(vol, tmp_path):
    rc = _pos(vol, tmp_path / "o", "--initial-error", "1e9,0,0,0,0,0")
    assert rc == 1
    assert json.loads((tmp_path / "o" / "result.json").read_text())["reason"] == "roi_out_of_volume"


def test_positioning_iteration_limit_is_exit_1_and_converged_exit_0(vol, tmp_path):
    assert _pos(vol, tmp_path / "a", "--initial-error", "1,-1,1,1,-1,1", "--max-iter", "3") == 1
    assert _pos(vol, tmp_path / "b", "--initial-error", "0.5,-0.5,0.5,0.5,-0.5,0.5") == 0
    assert json.loads((tmp_path / "b" / "result.json").read_text())["reason"] == "converged"


def test_unexpected_exception_is_one_line_exit_3(monkeypatch, capsys, vol, tmp_path):
    import sonoservo.tasks.positioning as P

    def boom(*a, **k):
        raise RuntimeError("something odd")

    monkeypatch.setattr(P, "run_positioning", boom)
    assert _pos(vol, tmp_path / "o") == 3
    err = _err(capsys)
    assert err.strip().splitlines() == [err.strip()] and err.startswith("sonoservo positioning: error:")
    assert "something odd" in err
    monkeypatch.setenv("SONOSERVO_DEBUG", "1")
    with pytest.raises(RuntimeError):
        _pos(vol, tmp_path / "o2")


@pytest.mark.parametrize("exc, words", [
    (PermissionError(13, "Permission denied", "/some/where/trace.csv"), "/some/where/trace.csv"),
    (MemoryError(), "memory"),
    (OSError(28, "No space left on device", "/disk/full"), "/disk/full")])
def test_environment_faults_are_clear_exit_3(monkeypatch, capsys, vol, tmp_path, exc, words):
    import sonoservo.tasks.positioning as P

    def boom(*a, **k):
        raise exc

    monkeypatch.setattr(P, "run_positioning", boom)
    assert _pos(vol, tmp_path / "o") == 3
    err = _err(capsys)
    assert err.startswith("sonoservo positioning: error:") and words in err


def test_a_crash_in_the_loop_keeps_the_record(monkeypatch, capsys, vol, tmp_path):
    from sonoservo.servo.servo import IntensityServo

    step = IntensityServo.step
    calls = []

    def flaky(self, *a, **k):
        calls.append(1)
        if len(calls) > 4:
            raise RuntimeError("renderer fault")
        return step(self, *a, **k)

    monkeypatch.setattr(IntensityServo, "step", flaky)
    out = tmp_path / "o"
    assert _pos(vol, out, "--initial-error", "1,-1,1,1,-1,1") == 3
    r = json.loads((out / "result.json").read_text())
    assert r["reason"] == "error" and r["iterations"] == 4 and "renderer fault" in r["message"]
    assert len((out / "trace.csv").read_text().splitlines()) == 1 + 4
    _err(capsys)


def test_keyboard_interrupt_in_the_loop_ends_into_a_result(monkeypatch):
    from sonoservo.features.sensor import FeatureConfig
    from sonoservo.imaging.probes import Probe2D
    from sonoservo.servo.servo import IntensityServo
    from sonoservo.servo.stops import StopReason
    from sonoservo.tasks.positioning import PositioningConfig, run_positioning
    from sonoservo.tasks.tracking import TrackingConfig, run_tracking

    step = IntensityServo.step
    calls = []

    def interrupted(self, *a, **k):
        calls.append(1)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return step(self, *a, **k)

    monkeypatch.setattr(IntensityServo, "step", interrupted)
    kw = dict(features=FeatureConfig(gradient="filters", smoothing=(2e-3,)),
              probe_model=Probe2D(width=90, height=90, roi_size=(60, 80)))
    r = run_positioning(default_phantom("small"), PositioningConfig.from_mm_deg((1, -1, 1, 1, -1, 1), **kw))
    assert r.reason is StopReason.INTERRUPTED and r.iterations == 5 and len(r.trace) == 5
    calls.clear()
    t = run_tracking(default_phantom("small"), TrackingConfig(motion="sin:ty=1mm,period=2s", duration=2.0, **kw))
    assert t.reason is StopReason.INTERRUPTED and t.iterations == 5 and len(t.trace) == 5


# -- item 4: atomic outputs, one run per folder, paths checked before work -----------------------
def test_outputs_are_written_atomically(monkeypatch, tmp_path):
    from sonoservo.cli import _common as C
    from sonoservo.tasks.results import write_json

    p = tmp_path / "result.json"
    write_json(p, {"run": 1})
    C.write_trace(tmp_path / "trace.csv", ["a", "b"], [[1, 2]])

    def fail(src, dst):
        raise OSError(28, "No space left on device", str(dst))

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        write_json(p, {"run": 2})
    with pytest.raises(OSError):
        C.write_trace(tmp_path / "trace.csv", ["a", "b"], [[3, 4]])
    assert json.loads(p.read_text()) == {"run": 1}
    assert (tmp_path / "trace.csv").read_text().splitlines() == ["a,b", "1,2"]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["result.json", "trace.csv"]  # no temporary left


def test_a_reused_folder_is_refused_then_replaced_with_overwrite(vol, tmp_path, capsys):
    out = tmp_path / "o"
    assert _pos(vol, out, "--initial-error", "1,-1,1,1,-1,1", "--max-iter", "3", "--video", str(out / "run.gif")) == 1
    (out / "notes.txt").write_text("mine")
    before = (out / "result.json").read_text()
    assert _pos(vol, out, "--initial-error", "1e9,0,0,0,0,0") == 2
    err = _err(capsys)
    assert "--overwrite" in err and str(out) in err
    assert (out / "result.json").read_text() == before                 # the earlier run untouched
    assert _pos(vol, out, "--initial-error", "1e9,0,0,0,0,0", "--overwrite") == 1
    names = {f.name for f in out.iterdir()}
    assert "run.gif" not in names and "notes.txt" in names             # its files gone, not the user's
    assert json.loads((out / "result.json").read_text())["reason"] == "roi_out_of_volume"


@pytest.mark.parametrize("how", ["file", "under_file", "uncreatable"])
@pytest.mark.parametrize("command", ["positioning", "tracking", "reproduce", "demo", "phantom"])
def test_bad_out_is_refused_before_any_work(monkeypatch, capsys, tmp_path, vol, command, how):
    import sonoservo.imaging.phantom as ph

    def no_work(*a, **k):
        raise AssertionError("work started before the --out check")

    monkeypatch.setattr(ph, "default_phantom", no_work)
    monkeypatch.setattr(ph, "cached_phantom", no_work)
    f = tmp_path / "a_file"
    f.write_text("x")
    name = "p.nrrd" if command == "phantom" else "dir"
    out = {"file": str(f), "under_file": str(f / name), "uncreatable": f"{UNWRITABLE}/{name}"}[how]
    if command == "phantom" and how == "file":
        out = str(tmp_path)          # an existing folder where a file is expected
    argv = {"positioning": ["--volume", vol], "tracking": ["--volume", vol],
            "reproduce": ["--only", "fig6", "--workers", "0"], "demo": [], "phantom": ["--size", "small"]}[command]
    assert main([command, *argv, "--out", out]) == 2
    err = _err(capsys)
    assert "--out" in err and out in err, err
    assert f.read_text() == "x"


def test_bad_video_is_found_before_any_work(monkeypatch, capsys, vol, tmp_path):
    import sonoservo.tasks.positioning as P

    def no_work(*a, **k):
        raise AssertionError("work started before the --video check")

    monkeypatch.setattr(P, "run_positioning", no_work)
    for video in (f"{UNWRITABLE}/run.gif", str(tmp_path), str(tmp_path / "run.avi")):
        out = tmp_path / "o"
        assert _pos(vol, out, "--video", video) == 2
        assert "--video" in _err(capsys)
        assert not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("option, path", [("--image", "{f}/x.npy"), ("--out", "{f}/x.png")])
def test_view_output_paths_checked_first(capsys, tmp_path, vol, option, path):
    f = tmp_path / "f"
    f.write_text("x")
    argv = {"--out": str(tmp_path / "v.png"), "--image": None}
    argv[option] = path.format(f=f)
    extra = ["--image", argv["--image"]] if argv["--image"] else []
    assert main(["view", "--volume", vol, "--image-size", "24x16", "--roi-size", "10x8",
                 "--out", argv["--out"], *extra]) == 2
    assert option in _err(capsys)
    assert not (tmp_path / "v.png").exists()


def test_bench_json_under_a_file_is_refused(capsys, tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    assert main(["bench", "--quick", "--json", str(f / "b.json")]) == 2
    assert "--json" in _err(capsys)


# -- item 5: the tracking verdict follows the error -----------------------------------------------
def test_tracking_that_loses_the_target_is_not_tracked(vol, tmp_path, capsys):
    out = tmp_path / "t"
    rc = main(["tracking", "--volume", vol, *PROBE, "--motion", "sin:rx=60deg,tz=10mm,period=0.4s",
               "--duration", "1.2", "--loss-correlation", "0", "--max-outside", "1", "--out", str(out)])
    stdout = capsys.readouterr().out
    r = json.loads((out / "result.json").read_text())
    assert rc == 1, stdout
    assert r["lost"] is True and r["reason"] == "target_lost"
    assert "tracked the whole duration" not in r["message"] and "tracked the whole duration" not in stdout
    assert r["lost_time_s"] is not None and "lost_error" in r


def test_tracking_within_the_error_limit_is_tracked(vol, tmp_path):
    out = tmp_path / "t"
    assert main(["tracking", "--volume", vol, *PROBE, "--motion", "sin:ty=0.5mm,period=2s", "--duration", "0.4",
                 "--gain", "10", "--matrix", "desired", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["reason"] == "iteration_limit" and not r["lost"]
    assert main(["tracking", "--volume", vol, *PROBE, "--lost-error", "-1,5", "--out", str(tmp_path / "u")]) == 2


# -- item 6: absurd sizes ---------------------------------------------------------------------------
@pytest.mark.parametrize("argv, option", [
    (["positioning", "--image-size", "100000x100000", "--roi-size", "20000x20000"], "--image-size"),
    (["positioning", "--probe", "matrix", "--block-size", "5000x5000x5000"], "--block-size"),
    (["positioning", "--probe", "matrix", "--block-size", "500x500x500"], "--block-size"),
    (["view", "--image-size", "100000x100000"], "--image-size"),
    (["phantom", "--size", "4000x4000x4000"], "--size")])
def test_absurd_sizes_are_refused(capsys, vol, tmp_path, argv, option):
    """Before: a MemoryError (tens of GB asked) or an out-of-memory kill; now the documented bound."""
    out = str(tmp_path / ("o.png" if argv[0] == "view" else "o.nrrd" if argv[0] == "phantom" else "o"))
    vol_arg = [] if argv[0] == "phantom" else ["--volume", vol]
    assert main([argv[0], *vol_arg, *argv[1:], "--out", out]) == 2
    err = _err(capsys)
    assert option in err and any(b in err for b in ("4096", "512", str(2 ** 24), str(512 ** 3))), err


# -- options that are invalid or do not apply ---------------------------------------------------------
@pytest.mark.parametrize("argv, option", [
    (["--n-init", "-1"], "--n-init"), (["--n-ls", "0"], "--n-ls"), (["--beta", "1.5"], "--beta"),
    (["--gain", "-1"], "--gain"), (["--max-iter", "0"], "--max-iter"), (["--period", "0"], "--period"),
    (["--mu", "-1", "--law", "lm"], "--mu"), (["--max-speed", "-5,30"], "--max-speed"),
    (["--elevation-step", "-1"], "--elevation-step"), (["--force-gain", "0"], "--force-gain"),
    (["--frames", "3"], "--frames"), (["--unweighted-step", "1"], "--unweighted-step"),
    (["--gradient", "filters", "--n-ls", "4"], "--n-ls"), (["--mu", "0.1"], "--mu"),
    (["--probe", "motorized", "--elevation-step", "1"], "--elevation-step"),
    (["--probe", "matrix", "--image-size", "50x50"], "--image-size")])
def test_invalid_or_inapplicable_options_are_refused(capsys, vol, tmp_path, argv, option):
    assert main(["positioning", "--volume", vol, *argv, "--out", str(tmp_path / "o")]) == 2
    assert option in _err(capsys)
    assert not (tmp_path / "o").exists()


# -- item 8: the demo on the small phantom ---------------------------------------------------------
def test_demo_on_the_small_phantom(tmp_path, capsys):
    out = tmp_path / "d"
    assert main(["demo", "--phantom-size", "small", "--no-video", "--out", str(out)]) == 0
    r = json.loads((out / "result.json").read_text())
    assert r["reason"] == "converged" and np.abs(r["final_pose_error"]).max() < 0.1


def test_a_failing_video_after_the_run_keeps_the_result(monkeypatch, capsys, vol, tmp_path):
    from sonoservo.tasks import plots

    def broken(*a, **k):
        raise RuntimeError("ffmpeg died")

    monkeypatch.setattr(plots, "write_video", broken)
    out = tmp_path / "o"
    assert _pos(vol, out, "--initial-error", "1,-1,1,1,-1,1", "--max-iter", "3", "--video", str(out / "run.gif")) == 3
    assert "ffmpeg died" in _err(capsys)
    r = json.loads((out / "result.json").read_text())
    assert r["iterations"] == 3 and (out / "trace.csv").exists()


def test_a_signal_waits_until_the_result_files_are_whole(tmp_path):
    import signal

    from sonoservo.cli import _common as C

    with pytest.raises(KeyboardInterrupt):
        with C.signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            C.write_trace(tmp_path / "trace.csv", ["a"], [[1.0]])
            C.write_json(tmp_path / "result.json", {"reason": "converged"})
    assert json.loads((tmp_path / "result.json").read_text()) == {"reason": "converged"}
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_outcomes_doc_lists_every_stop_reason_and_exit_code():
    from pathlib import Path

    from sonoservo.servo.stops import StopReason, exit_code

    doc = (Path(__file__).resolve().parents[1] / "docs" / "OUTCOMES.md").read_text()
    rows = [line.split("|")[1] for line in doc.splitlines() if line.startswith("| `")]
    for r in StopReason:   # a row of the stop-reason table for each
        assert any(f"`{r.value}`" in cell for cell in rows), r.value
    for code in {exit_code(r) for r in StopReason} | {2}:
        assert f"\n| {code} |" in doc, code


@pytest.mark.parametrize("command", ["positioning", "tracking", "reproduce"])
def test_a_refused_volume_leaves_the_earlier_run_as_it_was(tmp_path, capsys, command):
    """--overwrite removes an earlier run's files only once the inputs are read: a volume that
    cannot be read (exit 2) leaves them, and makes no folder where there was none."""
    out = tmp_path / "o"
    out.mkdir()
    name = "results.json" if command == "reproduce" else "result.json"
    (out / name).write_text('{"earlier": true}')
    extra = ["--only", "fig6", "--workers", "0"] if command == "reproduce" else []
    assert main([command, "--volume", str(tmp_path / "missing.nrrd"), *extra, "--out", str(out), "--overwrite"]) == 2
    assert "missing.nrrd: no such file" in _err(capsys)
    assert (out / name).read_text() == '{"earlier": true}'
    assert main([command, "--volume", str(tmp_path / "missing.nrrd"), *extra, "--out", str(tmp_path / "new")]) == 2
    assert not (tmp_path / "new").exists()
