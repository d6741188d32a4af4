"""``sonoservo bench``: p99 fields, ``--load`` (its load process starts and always stops),
and the thread policy (:mod:`sonoservo.threads`). No timing assertions."""

from __future__ import annotations

import json
import os

import numba
import numpy as np
import pytest

from sonoservo import threads
from sonoservo.bench import stages as bench
from sonoservo.bench.load import CPULoad
from sonoservo.imaging.probes import Probe2D
from sonoservo.imaging.render import render_frames
from sonoservo.threads import ThreadPolicy, get_thread_policy, set_thread_policy, threads_for


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a reaped or zombie child counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture
def policy():
    old = get_thread_policy()
    yield
    set_thread_policy(old)


@pytest.fixture
def tiny_stage(smooth_volume):
    fr = Probe2D(width=9, height=9, roi_size=(3, 3)).frames()
    st = bench.Stage("test: tiny", lambda ctx: bench.StageRun(
        ours=lambda: render_frames(ctx.volume, ctx.pose, fr), samples=9))
    return st, smooth_volume


# --------------------------------------------------------------------------------------
# the load process
# --------------------------------------------------------------------------------------

def test_cpu_load_starts_pins_and_stops():
    with CPULoad(settle_s=0.05) as load:
        pid = load.pid
        assert load.running and _alive(pid)
        if load.pinned:
            assert os.sched_getaffinity(pid) == {load.cpu}
    assert not load.running and not _alive(pid)
    d = load.describe()
    assert "busy loop" in d["method"] and d["pid"] == pid
    load.stop()   # twice is fine


def test_cpu_load_stops_after_an_exception():
    load = CPULoad(settle_s=0.05)
    with pytest.raises(RuntimeError, match="inside"):
        with load:
            pid = load.pid
            assert _alive(pid)
            raise RuntimeError("inside the run")
    assert not _alive(pid)


def test_cpu_load_refuses_a_cpu_we_may_not_use():
    with pytest.raises(ValueError, match="load cpu"):
        CPULoad(cpu=10**6)


def test_bench_load_stops_its_process_when_a_stage_fails(tiny_stage, monkeypatch):
    st, vol = tiny_stage
    started = []
    real_start = CPULoad.start

    def spy(self):
        real_start(self)
        started.append(self.pid)
        return self

    monkeypatch.setattr(CPULoad, "start", spy)
    calls = {"n": 0}

    def flaky():
        calls["n"] += 1
        if started:               # fails only under load
            raise KeyboardInterrupt
    bad = bench.Stage("test: fails under load", lambda ctx: bench.StageRun(ours=flaky))
    with pytest.raises(KeyboardInterrupt):
        bench.run_bench(repeat=2, stages=[st, bad], volume=vol, load=True)
    assert len(started) == 1 and not _alive(started[0])


# --------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------

def test_bench_report_has_p99_and_loaded_fields(tiny_stage):
    st, vol = tiny_stage
    rep = bench.run_bench(repeat=3, stages=[st], volume=vol, load=True, threads="auto")
    (row,) = rep["stages"]
    for k in ("ours_ms", "ours_p99_ms", "ours_1thread_ms", "ours_1thread_p99_ms", "loaded_ms",
              "loaded_p99_ms", "loaded_1thread_ms", "loaded_1thread_p99_ms"):
        assert row[k] > 0, k
    assert row["ours_ms"] <= row["ours_p99_ms"] and row["loaded_ms"] <= row["loaded_p99_ms"]
    ld = rep["load"]
    assert "busy loop" in ld["method"] and len(ld["load_average_start"]) == 3
    assert not _alive(ld["pid"])
    assert ld["policy_under_load"]["mode"] == "auto"
    assert rep["machine"]["thread_policy"]["mode"] == "auto"
    text = bench.format_report(rep)
    assert "p99" in text and "load average at its start" in text and "test: tiny" in text
    json.dumps(rep)


def test_bench_without_load_has_no_loaded_figures(tiny_stage):
    st, vol = tiny_stage
    rep = bench.run_bench(repeat=2, stages=[st], volume=vol)
    (row,) = rep["stages"]
    assert rep["load"] is None and row["loaded_ms"] is None and row["ours_p99_ms"] > 0


def test_bench_cli_load_and_threads(tmp_path, capsys, monkeypatch, tiny_stage):
    from sonoservo.cli import main

    from sonoservo.bench import servo  # noqa: F401  (registers its stages now, not into the patched list)

    st, _ = tiny_stage
    monkeypatch.setattr(bench, "STAGES", [st])
    path = tmp_path / "b.json"
    assert main(["bench", "--quick", "--repeat", "2", "--load", "--threads", "1", "--json", str(path)]) == 0
    rep = json.loads(path.read_text())
    (row,) = rep["stages"]
    assert row["loaded_p99_ms"] > 0 and rep["machine"]["thread_policy"]["mode"] == 1
    assert not _alive(rep["load"]["pid"])
    assert main(["bench", "--quick", "--threads", "abc"]) == 2
    assert "SONOSERVO_THREADS" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# the thread policy
# --------------------------------------------------------------------------------------

def test_policy_one_thread_below_the_break_even():
    p = ThreadPolicy("auto")
    assert p.threads_for(p.break_even["render"] - 1) == 1
    assert p.threads_for(10, "render_grad") == 1


def test_policy_one_thread_under_load(monkeypatch):
    p = ThreadPolicy("auto")
    ncpu = len(p._cpus)
    monkeypatch.setattr(threads, "_others_between", lambda a, b, n: float(ncpu) - 1.0)
    p.refresh()
    p.refresh()                       # a window: the fake says all but one core are busy
    mid = p.break_even["render"] * 2
    assert mid < p.loaded_break_even["render"]
    assert p.threads_for(mid) == 1
    assert p.threads_for(p.loaded_break_even["render"]) == p._cap   # large calls: all threads
    monkeypatch.setattr(threads, "_others_between", lambda a, b, n: 0.0)
    p.refresh()
    assert p.threads_for(mid) == min(ncpu, numba.config.NUMBA_NUM_THREADS)
    assert p.describe()["free_threads"] >= 1


def test_policy_sees_a_real_load_process():
    import time

    p = ThreadPolicy("auto")
    with CPULoad(settle_s=0.3):
        p.refresh()
        time.sleep(0.5)
        others = p.refresh()
    assert others > 0.5               # the busy child is one whole core (and the machine may be busier)
    assert p.threads_for(p.break_even["render"]) == 1 or len(p._cpus) > 2


def test_policy_override_and_env(monkeypatch):
    monkeypatch.setattr(threads, "_POLICY", threads._POLICY)   # restored at the end, whatever is set
    monkeypatch.delenv("SONOSERVO_THREADS", raising=False)
    set_thread_policy(1)
    assert threads_for(10**7) == 1
    if threads._max_threads() >= 2:
        set_thread_policy("2")
        assert threads_for(1) == 2            # fixed: whatever the size
    monkeypatch.setattr(threads, "_POLICY", None)
    monkeypatch.setenv("SONOSERVO_THREADS", "1")
    assert get_thread_policy().mode == 1
    monkeypatch.setattr(threads, "_POLICY", None)
    monkeypatch.setenv("SONOSERVO_THREADS", "auto")
    assert get_thread_policy().mode == "auto"


@pytest.mark.parametrize("bad", ["abc", "0", "-1", "1.5", str(threads._max_threads() + 1)])
def test_policy_bad_settings_are_refused(bad, monkeypatch):
    monkeypatch.setattr(threads, "_POLICY", threads._POLICY)
    with pytest.raises(ValueError, match="SONOSERVO_THREADS"):
        ThreadPolicy(bad)
    monkeypatch.setattr(threads, "_POLICY", None)
    monkeypatch.setenv("SONOSERVO_THREADS", bad)
    with pytest.raises(ValueError, match="SONOSERVO_THREADS"):
        threads_for(10)


def test_render_is_the_same_with_any_thread_count(smooth_volume, policy):
    fr = Probe2D(width=120, height=120, roi_size=(100, 100)).frames(z_offsets=[-0.3e-3, 0.0, 0.3e-3])
    outs = []
    for mode in (1, threads._max_threads(), "auto"):
        set_thread_policy(mode)
        r = render_frames(smooth_volume, np.eye(4), fr, gradient=True)
        outs.append((r.images.copy(), r.gradient.copy(), r.outside))
    for im, g, o in outs[1:]:
        np.testing.assert_array_equal(im, outs[0][0])
        np.testing.assert_array_equal(g, outs[0][1])
        assert o == outs[0][2]


def test_render_restores_numba_threads(smooth_volume, policy):
    n0 = numba.get_num_threads()
    set_thread_policy(1)
    render_frames(smooth_volume, np.eye(4), Probe2D(width=9, height=9, roi_size=(3, 3)).frames())
    assert numba.get_num_threads() == n0


def test_bench_soak_writes_its_samples(tmp_path, capsys):
    """``sonoservo bench --soak``: a short run (2000 iterations, small phantom) writes the RSS and
    time samples and the summary fields (no timing assertion: the figures are for a person)."""
    from sonoservo.cli import main

    out = tmp_path / "soak.json"
    assert main(["bench", "--soak", "80", "--soak-every", "100", "--quick", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["kind"] == "soak" and rep["iterations"] == 2011 and rep["sample_every"] == 100
    s = rep["samples"]
    n = len(s["iteration"])
    assert n >= 20 and all(len(s[k]) == n for k in ("rss_mib", "wall_s", "loop_ms", "cpu_ms"))
    assert s["iteration"] == sorted(s["iteration"]) and s["iteration"][0] == 0
    assert all(np.isfinite(x) and x > 0 for x in s["rss_mib"])        # VmRSS was read
    assert set(rep["rss_mib"]) == {"first", "last", "max", "growth", "growth_after_first_10pct"}
    assert rep["rss_mib"]["max"] >= max(rep["rss_mib"]["first"], rep["rss_mib"]["last"])
    for key in ("iteration_ms", "cpu_ms", "loop_ms"):
        assert {"first_10pct_median", "last_10pct_median", "slope_per_10000_iterations"} <= set(rep[key])
    assert rep["iteration_ms"]["n"] == 2001
    st = rep["stores"]
    assert st["trace_rows"] == 2011 and st["history_max_rows"] == 16384
    assert rep["tracking"]["lost"] is False
    text = capsys.readouterr().out
    assert "RSS (VmRSS)" in text and "last 10 %" in text


def test_bench_soak_bad_options(capsys):
    from sonoservo.cli import main

    assert main(["bench", "--soak", "0.5"]) == 2
    assert main(["bench", "--soak", "60", "--soak-every", "30"]) == 2
    assert main(["bench", "--soak", "60", "--load"]) == 2
    assert main(["bench", "--quick", "--drop", "0.2"]) == 2          # timing options: with --soak only
    assert "--soak" in capsys.readouterr().err


def test_bench_soak_runs_the_delayed_loop(tmp_path):
    from sonoservo.cli import main

    out = tmp_path / "dsoak.json"
    assert main(["bench", "--soak", "8", "--soak-every", "25", "--quick", "--image-rate", "10", "--drop", "0.2",
                 "--predict", "kalman", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    t = rep["timing"]
    assert rep["predict"] == "kalman" and t["image_rate_hz"] == 10.0 and t["drop"] == 0.2
    assert t["frames_dropped"] > 0 and t["frames_used"] < rep["iterations"]
    assert len(rep["samples"]["rss_mib"]) >= 8


def test_bench_global_stage_times_the_registration(tmp_path, capsys):
    """``bench --global-stage N`` times N registrations and N far-start front ends (a prior made
    from a simulated sweep) and writes them; refused with other modes."""
    from sonoservo import cli

    out = tmp_path / "g.json"
    assert cli.main(["bench", "--global-stage", "1", "--quick", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["calls"] == 1 and rep["register_s"]["median"] > 0
    # (no order between the two times: a test asserts no timing; both are measured and positive)
    assert rep["global_start_s"]["median"] > 0 and rep["register_s"]["median"] > 0 and rep["pyramid_s"] >= 0
    assert "registration of one image" in capsys.readouterr().out
    assert cli.main(["bench", "--global-stage", "1", "--load"]) == 2
    assert "run of its own" in capsys.readouterr().err
