"""Tests of ``sonoservo reproduce`` (studies/reproduce.py, studies/report.py) at tiny sizes.

The experiments run on the small phantom with small probes and capped iterations (they do
not converge from the paper's far starts there: these tests check the plumbing — what is
measured, reported, linked and selected — not the paper's numbers). Fig. 7 uses the
default probe geometry, so it runs on a synthetic 1-mm volume big enough for it.
"""

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from sonoservo import cli
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.studies import reproduce as RP
from sonoservo.studies.report import ROW_KEYS, STATUSES, markdown_table, text_table
from sonoservo.imaging.volume import Volume, save_volume

TINY_PROBES = {"2d": Probe2D(width=90, height=90, roi_size=(60, 80)),
               "motorized": MotorizedProbe(width=70, height=70, roi_size=(40, 50), n_frames=5, motor_offset=0.02),
               "matrix": MatrixProbe(width=30, height=26, depth=15)}
SMALL_SET = "fig6ef,fig6gj,fig8,fig9,robot3d,exvivo"


@pytest.fixture(scope="module")
def small():
    return default_phantom("small")


@pytest.fixture(scope="module")
def synthetic():
    """Smooth speckle at 1 mm voxels, 100 × 130 × 60 mm: the default probes fit."""
    rng = np.random.default_rng(1)
    shape = (60, 130, 100)
    a = ndimage.gaussian_filter(rng.standard_normal(shape), 1.5)
    b = ndimage.gaussian_filter(rng.standard_normal(shape), 5.0)
    d = np.clip(128 + 40 * a / a.std() + 40 * b / b.std(), 0, 255).astype(np.float32)
    return Volume(d, (1e-3, 1e-3, 1e-3), source="synthetic")


def tiny_setup(out, **kw):
    d = {"out": out, "quick": True, "probes": TINY_PROBES, "max_iter": 30, "duration": 0.5, "workers": 0}
    d.update(kw)
    return RP.Setup(**d)


@pytest.fixture(scope="module")
def small_run(small, tmp_path_factory):
    import numba

    out = tmp_path_factory.mktemp("repro")
    n = numba.get_num_threads()
    numba.set_num_threads(1)  # tiny images: threads only cost synchronisation on a busy machine
    try:
        res = RP.run_reproduce(small, tiny_setup(out), only=SMALL_SET, echo=lambda *a: None)
    finally:
        numba.set_num_threads(n)
    return out, res


# ---------------------------------------------------------------------------------------
# selection
# ---------------------------------------------------------------------------------------
def test_select_experiments_names_aliases_and_order():
    assert RP.select_experiments(None) == list(RP.EXPERIMENTS)
    assert RP.select_experiments("") == list(RP.EXPERIMENTS)
    # canonical order whatever the order given; groups expand
    assert RP.select_experiments("fig8,fig6") == ["fig6ef", "fig6gj", "fig8"]
    assert RP.select_experiments(["exvivo", "FIG10"]) == ["fig9", "exvivo"]
    assert RP.select_experiments("robot") == ["robot3d", "exvivo"]
    assert RP.select_experiments("fig7, fig7") == ["fig7"]


@pytest.mark.parametrize("bad", ["fig11", "fig6,nope", ","])
def test_select_experiments_rejects_bad_names(bad):
    with pytest.raises(ValueError) as ei:
        RP.select_experiments(bad)
    msg = str(ei.value)
    assert "--only" in msg
    if bad != ",":
        assert repr(bad.split(",")[-1]) in msg and "fig6ef" in msg  # names the bad one and the choices


def test_cli_bad_only_is_a_clear_error(tmp_path, capsys):
    rc = cli.main(["reproduce", "--only", "fig6,fig99", "--out", str(tmp_path / "o"), "--workers", "0"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "unknown experiment" in err and "'fig99'" in err and "fig6ef" in err
    assert not (tmp_path / "o" / "report.md").exists()


# ---------------------------------------------------------------------------------------
# measurements
# ---------------------------------------------------------------------------------------
def test_settle_iteration_per_axis():
    e = np.zeros((6, 6))
    e[:, 0] = [5, 0.5, 2, 0.5, 0.2, 0.1]   # tx dips below 1 mm at row 1 but comes back above
    e[:, 5] = [3, 2, 0.5, 0.9, 0.1, 0.0]   # rz below 1° from row 2
    assert RP.settle_iteration(e, np.zeros(6)) == 3
    assert RP.settle_iteration(np.zeros((4, 6)), np.zeros(6)) == 0
    # only the final pose within: n; final outside: None
    assert RP.settle_iteration(np.full((4, 6), 2.0), np.zeros(6)) == 4
    assert RP.settle_iteration(np.zeros((4, 6)), [0, 0, 1.5, 0, 0, 0]) is None
    # the thresholds are per axis, not on the norm: 0.9 on each translation axis is within
    assert RP.settle_iteration(np.full((2, 6), 0.9), np.full(6, 0.9)) == 0


def test_directness():
    t = np.linspace(1, 0, 11)
    straight = np.zeros((11, 6))
    straight[:, 0] = 10 * t
    straight[:, 3] = 4 * t
    dt, dr = RP.directness(straight[:-1], straight[-1])
    assert dt == pytest.approx(1.0) and dr == pytest.approx(1.0)
    detour = straight.copy()
    detour[:, 1] = 5 * np.sin(np.pi * t)   # a bow out of the line
    dt2, dr2 = RP.directness(detour[:-1], detour[-1])
    assert dt2 < 0.9 and dr2 == pytest.approx(1.0)


def test_tables_escape_and_keep_every_row():
    rows = [{"experiment": "Fig. 1", "quantity": "a|b", "paper": "1", "ours": "2", "status": "MISSES",
             "note": "x"}, {"experiment": "Fig. 2", "quantity": "q", "paper": "p", "ours": "o",
                            "status": "matches", "note": ""}]
    md = markdown_table(rows)
    assert md.count("\n") == 3 and "a\\|b" in md
    txt = text_table(rows)
    assert "MISSES" in txt and "Fig. 2" in txt


# ---------------------------------------------------------------------------------------
# the experiments at tiny sizes, the report
# ---------------------------------------------------------------------------------------
def _links(md: str):
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)


def test_report_table_and_links(small_run):
    out, res = small_run
    md = (out / "report.md").read_text()
    assert res["failed"] == []
    assert res["order"] == SMALL_SET.split(",")
    # one table row per row of every experiment, with the paper's value and ours
    rows = [r for n in res["order"] for r in res["experiments"][n]["rows"]]
    assert len(rows) >= 2 * len(res["order"])
    for r in rows:
        assert set(ROW_KEYS) <= set(r) and r["status"] in STATUSES
        assert r["paper"] and r["ours"]
        assert f"| {r['experiment']} |" in md
    for tag in ("Fig. 6 e–f", "Fig. 6 g–j", "Fig. 8", "Fig. 9", "Fig. 10", "§VI-B", "§VI-D"):
        assert f"| {tag} |" in md
    # every image link is relative and points to an existing PNG
    links = _links(md)
    assert len(links) >= 10
    for rel in links:
        assert not Path(rel).is_absolute()
        p = out / rel
        assert p.is_file() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", rel
    # settings, wall times and the machine are reported
    assert "## Machine" in md and "cores_available" in md
    for n in res["order"]:
        assert res["experiments"][n]["wall_s"] > 0
    assert md.count("Wall time") >= len(res["order"])


def test_results_json_holds_the_figures(small_run):
    out, res = small_run
    js = json.loads((out / "results.json").read_text())
    assert js["order"] == res["order"]
    e = js["experiments"]
    # Fig. 6 e–f: both runs, capped at the test's max_iter, with their final errors
    runs = e["fig6ef"]["figures"]["runs"]
    assert set(runs) == {"default", "raw"} and runs["raw"]["smoothing_mm"] == [0.0]
    for r in runs.values():
        assert 1 <= r["iterations"] <= 30 and len(r["final_pose_error"]) == 6
        assert r["servo_time_s"] == pytest.approx(r["iterations"] * 0.04)
    # Fig. 9: the quick subset of variants, Fig. 10 figures
    f9 = e["fig9"]["figures"]
    assert len(f9["runs"]) == len(RP.FIG9_VARIANTS_QUICK)
    assert 0.0 <= f9["fig10"]["updated_fraction"] <= 1.0
    # §VI-B: the error at 15 s cannot come from the trace of a 30-iteration run (2.5 s)
    rb = e["robot3d"]["figures"]
    assert rb["error_at_15s_from"] in ("final", "last") and len(rb["error_at_15s"]) == 6
    assert "ended at" in e["robot3d"]["rows"][0]["ours"]
    # the §VI-D pair
    assert set(e["exvivo"]["figures"]["runs"]) == {"without Kalman", "with Kalman", "with Kalman, Viper arm, 3 N"}
    # the table's numbers are the figures' numbers
    fin = runs["default"]["final_pose_error"]
    assert f"{fin[0]:.3f}" in e["fig6ef"]["rows"][0]["ours"]


def test_only_selects_and_failures_are_reported(small, tmp_path):
    out = tmp_path / "one"
    res = RP.run_reproduce(small, tiny_setup(out, max_iter=10), only="fig6gj", echo=lambda *a: None)
    assert res["order"] == ["fig6gj"]
    md = (out / "report.md").read_text()
    assert "Fig. 6 g–j" in md and "Fig. 8" not in md and "Fig. 6 e–f" not in md
    assert (out / "fig6gj").is_dir() and not (out / "fig8").exists()
    # an experiment that cannot run (default probes do not fit the small phantom) is reported
    # as failed while the others still run
    out2 = tmp_path / "fail"
    s = tiny_setup(out2, probes={"2d": TINY_PROBES["2d"]}, max_iter=5)
    res2 = RP.run_reproduce(small, s, only="fig6ef,fig6gj", echo=lambda *a: None)
    assert res2["failed"] == ["fig6gj"]
    assert res2["experiments"]["fig6ef"].get("error") is None
    md2 = (out2 / "report.md").read_text()
    assert "failed" in md2 and "outside the volume" in md2


def test_cli_reports_a_failed_experiment(small, tmp_path, capsys):
    vol = tmp_path / "small.nrrd"
    save_volume(small, vol)
    out = tmp_path / "cli"
    rc = cli.main(["reproduce", "--only", "robot3d", "--volume", str(vol), "--out", str(out), "--workers", "0",
                   "--quick"])
    o = capsys.readouterr()
    assert rc == 1 and "robot3d" in o.err
    assert "total wall time" in o.out and "§VI-B" in o.out
    assert (out / "report.md").is_file() and json.loads((out / "results.json").read_text())["failed"] == ["robot3d"]


# ---------------------------------------------------------------------------------------
# Fig. 7, in process and with the Dask cluster shared with other experiments
# ---------------------------------------------------------------------------------------
def _fraction_from_csv(path, tm, rm):
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if float(r["t_mm"]) <= tm and float(r["r_deg"]) <= rm]
    return sum(r["outcome"] == "converged" for r in rows) / len(rows), len(rows)


def test_fig7_in_process(synthetic, tmp_path):
    s = RP.Setup(out=tmp_path, grid=((1.0, 12.0), (2.0,), 1), max_iter=30, workers=0, volume_id="synthetic")
    r = RP.run_experiment("fig7", synthetic, s, log=lambda *a: None)
    assert r.get("error") is None, r.get("traceback")
    f = r["figures"]
    for g, (tm, rm) in (("filters", (10, 14)), ("online", (5, 8))):
        assert f[g]["runs"] == 2 and f[g]["gradient"] == g
        assert f[g]["intensity_noise_variance"] == 3.0
        np.testing.assert_allclose(f[g]["calibration_error_mm_deg"], [5, 5, 5, 5, 5, 5])
        frac, n = _fraction_from_csv(tmp_path / "fig7" / g / "domain.csv", tm, rm)
        acc = f[g]["acceptance"][f"up_to_{tm}mm_{rm}deg"]
        assert acc["n"] == n == 1 and acc["fraction"] == pytest.approx(frac)
        assert (tmp_path / "fig7" / g / "domain.png").is_file()
    assert "fig7/filters/domain.png" in r["plots"].values()
    assert [x["experiment"] for x in r["rows"]] == ["Fig. 7"] * 3


@pytest.mark.filterwarnings("ignore:Port .* is already in use")
def test_dask_cluster_runs_experiments_beside_fig7(synthetic, tmp_path):
    s = RP.Setup(out=tmp_path, quick=True, grid=((1.0,), (2.0,), 1), max_iter=20, duration=0.4, workers=1,
                 volume_id="synthetic")
    lines = []
    res = RP.run_reproduce(synthetic, s, only="fig7,exvivo", echo=lines.append)
    assert res["failed"] == [], [res["experiments"][n].get("traceback") for n in res["failed"]]
    assert res["machine"]["workers"] == 1
    assert sum("done in" in x for x in lines) == 2
    assert res["experiments"]["exvivo"]["figures"]["runs"]["with Kalman"]["tracked_time_s"] <= 0.4 + 1e-9
    md = (tmp_path / "report.md").read_text()
    for rel in _links(md):
        assert (tmp_path / rel).is_file()


def test_beyond_the_paper_effects(small, tmp_path):
    """The "effects" experiment runs each acquisition effect with the law plain and robust: one
    report row per case, both variants recorded (compression: the plain law only), the robust
    options change the run, and the error plot is written."""
    from sonoservo.studies.beyond import CASES

    res = RP.run_reproduce(small, tiny_setup(tmp_path / "o", max_iter=40, duration=0.6), only="effects",
                           echo=lambda *a: None)
    ex = res["experiments"]["effects"]
    assert "error" not in ex, ex.get("error")
    assert [r["experiment"] for r in ex["rows"]] == ["beyond"] * len(CASES)
    assert all(r["status"] in ("matches", "MISSES", "failed") for r in ex["rows"])
    runs = ex["figures"]["runs"]
    for name, (_, spec, kind, task, robust) in CASES.items():
        if "force" in task and "error" in runs[name]:   # the tiny probe's ROI cannot follow the force
            assert "roi_offset" in runs[name]["error"]
            continue
        assert set(runs[name]) == ({"plain", "robust"} if robust else {"plain"}), name
        if robust:
            assert runs[name]["plain"]["figures"] != runs[name]["robust"]["figures"], name
    assert (tmp_path / "o" / ex["plots"]["error norms"]).is_file()


def test_beyond_the_paper_timing_and_far(small, tmp_path):
    """The "timing" experiment runs each case without and with the prediction (which changes
    the run) and reports the measured latency; "far" draws starts inside the volume, runs the
    law alone and the global-to-local pipeline from each (the stage hands over elsewhere than
    the start) and reports both. Plumbing at tiny sizes, not the acceptance figures."""
    from sonoservo.studies.latency import cases

    s = tiny_setup(tmp_path / "o", max_iter=40, duration=0.6, far=(3.0, 3.0))
    res = RP.run_reproduce(small, s, only="timing,far", echo=lambda *a: None)
    ex = res["experiments"]["timing"]
    assert "error" not in ex, ex.get("error")
    names = [c[0] for c in cases(None)]
    assert [r["experiment"] for r in ex["rows"]] == ["timing"] * len(names)
    runs = ex["figures"]["runs"]
    for name, _, kind, _, modes, _ in cases(None):
        assert set(runs[name]) == set(modes), name
        a, b = (runs[name][m]["figures"] for m in modes)
        assert a != b, name
    lat = runs["tracking_latency"]["kalman"]["figures"]["timing"]
    assert lat["latency_ms"] == 100.0 and lat["frames_used"] > 0
    assert (tmp_path / "o" / ex["plots"]["error norms"]).is_file()
    fx = res["experiments"]["far"]
    assert "error" not in fx, fx.get("error")
    assert [r["experiment"] for r in fx["rows"]] == ["far", "far"]
    fr = fx["figures"]["runs"]
    assert len(fr) == 3 and all(np.max(np.abs(x["start_mm_deg"])) <= 3.0 for x in fr)
    for x in fr:
        assert set(x) >= {"local", "global"} and "handover_mm_deg" in x["global"]
        assert x["global"]["handover_mm_deg"] != x["start_mm_deg"]
    assert fx["figures"]["prior"].startswith("sweep of the small phantom")
    # a user timing condition replaces the default cases
    from sonoservo.sim.timing import TimingConfig

    assert [c[0] for c in cases(TimingConfig(latency=0.05))] == ["tracking_user", "positioning_user"]


def test_cli_reproduce_far_and_timing_options_are_checked(tmp_path, capsys):
    assert cli.main(["reproduce", "--only", "far", "--far", "0,30", "--out", str(tmp_path / "a")]) == 2
    assert "--far" in capsys.readouterr().err
    assert cli.main(["reproduce", "--only", "timing", "--drop", "1.5", "--out", str(tmp_path / "b")]) == 2
    assert "--drop" in capsys.readouterr().err


def test_cli_probe_options_reach_the_experiments(small, tmp_path, capsys):
    """`reproduce --image-size … --roi-size …` sets the 2d and motorized probes (the matrix one
    keeps the paper's); the far experiment on a volume the paper's probe does not fit fails with
    the probe that fits, not with 'no start inside', and runs with that probe."""
    from argparse import Namespace

    from sonoservo.cli.reproduce import probe_overrides

    none = dict.fromkeys(("image_size", "pixel_size", "roi_size", "alpha", "motor_offset", "block_size",
                          "voxel_size"))
    p = probe_overrides(Namespace(**{**none, "image_size": "90x90", "roi_size": "60x80"}))
    assert set(p) == {"2d", "motorized"} and p["2d"] == Probe2D(width=90, height=90, roi_size=(60, 80))
    assert p["motorized"].width == 90 and p["motorized"].roi_size == (60, 80)
    assert set(probe_overrides(Namespace(**{**none, "block_size": "30x26x15"}))) == {"matrix"}
    assert probe_overrides(Namespace(**none)) == {}
    # the paper's probe on the small phantom: the far experiment names the probe that fits
    s = RP.Setup(out=tmp_path / "a", quick=True, max_iter=5, workers=0, far=(3.0, 3.0))
    r = RP.run_experiment("far", small, s, log=lambda *a: None)
    assert "desired ROI is" in r["error"] and "--image-size" in r["error"] and "no start" not in r["error"]
    vol = save_volume(small, tmp_path / "small.nrrd")
    rc = cli.main(["reproduce", "--only", "fig6ef", "--quick", "--volume", str(vol), "--image-size", "90x90",
                   "--roi-size", "60x80", "--workers", "0", "--out", str(tmp_path / "c")])
    assert rc in (0, 1)   # a MISSES row is no failure; the experiment ran with the given probe
    res = json.loads((tmp_path / "c" / "results.json").read_text())
    assert res["failed"] == [] and "Traceback" not in capsys.readouterr().err
