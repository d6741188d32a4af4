"""Tests of the convergence-domain study (paper Fig. 7) and ``sonoservo domain``.

A small synthetic smooth-speckle volume (1 mm voxels, big enough for the default
100×150-pixel ROI) and a high gain keep each run to about 70–100 iterations.
"""

import csv
import dataclasses
import json
import logging
import math

import numpy as np
import pytest
from scipy import ndimage

from sonoservo import cli
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.features.sensor import FeatureConfig
from sonoservo.servo.stops import StopReason
from sonoservo.studies import domain as D
from sonoservo.tasks.positioning import PositioningConfig
from sonoservo.imaging.volume import Volume, save_volume


@pytest.fixture(scope="module")
def volume():
    rng = np.random.default_rng(1)
    shape = (60, 130, 100)  # z, y, x at 1 mm: 100 × 130 × 60 mm
    a = ndimage.gaussian_filter(rng.standard_normal(shape), 1.5)
    b = ndimage.gaussian_filter(rng.standard_normal(shape), 5.0)
    d = np.clip(128 + 40 * a / a.std() + 40 * b / b.std(), 0, 255).astype(np.float32)
    return Volume(d, (1e-3, 1e-3, 1e-3), source="synthetic")


@pytest.fixture(scope="module")
def volume_file(volume, tmp_path_factory):
    p = tmp_path_factory.mktemp("vol") / "synth.nrrd"
    save_volume(volume, p)
    return p


def settings(**kw):
    base = PositioningConfig(features=FeatureConfig(gradient="filters"), control=ControlConfig(gain=2.0),
                             stop=StopConfig(max_iter=300), calibration_error=(1e-3,) * 3 + (np.deg2rad(1.0),) * 3)
    d = {"base": base, "translations_mm": (1.0, 2.0), "rotations_deg": (2.0, 3.0), "trials": 1}
    d.update(kw)
    return D.DomainSettings(**d)


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


CLI_BASE = ["domain", "--gradient", "filters", "--gain", "2", "--max-iter", "300", "--quiet"]


# ---------------------------------------------------------------------------------
# planning
# ---------------------------------------------------------------------------------
def test_plan_is_deterministic_and_depends_on_cell_values_only():
    s = settings(translations_mm=(1, 3, 5), rotations_deg=(2, 6), trials=3)
    p1, p2 = D.plan(s), D.plan(s)
    assert p1 == p2
    assert len(p1) == 3 * 2 * 3
    keys = [r.key for r in p1]
    assert len(set(keys)) == len(keys)
    assert "t3-r6-2" in keys
    for r in p1:
        assert set(r.signs) <= {-1, 1} and set(r.calib_signs) <= {-1, 1} and len(r.signs) == 6
        e = r.initial_error_mm_deg
        np.testing.assert_allclose(np.abs(e), [r.t_mm] * 3 + [r.r_deg] * 3)
        np.testing.assert_allclose(r.initial_error[:3], e[:3] * 1e-3)
        np.testing.assert_allclose(r.initial_error[3:], np.deg2rad(e[3:]))
    # a larger grid keeps the runs of the shared cells unchanged
    big = {r.key: r for r in D.plan(settings(translations_mm=(0.5, 1, 3, 5, 7), rotations_deg=(2, 4, 6), trials=4))}
    for r in p1:
        assert big[r.key] == r
    # the signs are random: not all equal over the plan, and another seed changes them
    assert len({r.signs for r in p1}) > 5
    other = D.plan(dataclasses.replace(s, seed=1))
    assert [r.signs for r in other] != [r.signs for r in p1]
    assert len({r.seed for r in p1}) == len(p1)


def test_run_config_applies_error_seed_and_calibration_signs():
    s = settings()
    spec = D.plan(s)[3]
    cfg = D.run_config(s, spec)
    np.testing.assert_allclose(cfg.initial_error, spec.initial_error)
    assert cfg.seed == spec.seed
    mag = np.abs(np.asarray(s.base.calibration_error))
    np.testing.assert_allclose(cfg.calibration_error, mag * np.asarray(spec.calib_signs))
    fixed = dataclasses.replace(s, calibration_signs="fixed")
    np.testing.assert_allclose(D.run_config(fixed, spec).calibration_error, s.base.calibration_error)


def test_settings_validation():
    with pytest.raises(ValueError, match="rotations_deg"):
        settings(rotations_deg=(2, 120))
    with pytest.raises(ValueError, match="translations_mm"):
        settings(translations_mm=(-1,))
    with pytest.raises(ValueError, match="duplicate"):
        settings(translations_mm=(1, 1.0))
    with pytest.raises(ValueError, match="trials"):
        settings(trials=0)
    with pytest.raises(ValueError, match="calibration_signs"):
        settings(calibration_signs="some")


# ---------------------------------------------------------------------------------
# classification
# ---------------------------------------------------------------------------------
def test_classification_rules():
    e0 = [5, -5, 5, 8, -8, 8]
    near = [0.3, -0.4, 0.2, 0.3, 0.2, -0.5]       # ‖t‖ 0.54 mm, ‖θu‖ 0.62°
    assert D.classify(StopReason.CONVERGED, e0, near) == "converged"
    # the iteration limit with the pose at the goal (noise keeps C above its tolerance)
    assert D.classify(StopReason.ITERATION_LIMIT, e0, near) == "converged"
    assert D.classify("iteration_limit", e0, near) == "converged"
    # a norm, not a per-axis test: 0.7 mm on each axis is 1.2 mm
    assert D.classify(StopReason.CONVERGED, e0, [0.7, 0.7, 0.7, 0, 0, 0]) != "converged"
    assert D.classify(StopReason.CONVERGED, e0, [0.7, 0.7, 0.7, 0, 0, 0], converged_mm=1.5) == "converged"
    for r in (StopReason.DIVERGED, StopReason.ROI_OUT_OF_VOLUME, StopReason.SINGULAR):
        assert D.classify(r, e0, near) == "diverged"
    assert D.classify(StopReason.STALLED, e0, [2, 1, 0, 3, 0, 1]) == "local_minimum"
    assert D.classify(StopReason.ITERATION_LIMIT, e0, [2, 1, 0, 3, 0, 1]) == "local_minimum"
    # ended farther than it started
    assert D.classify(StopReason.ITERATION_LIMIT, [1, 1, 1, 2, 2, 2], [4, 1, 0, 3, 0, 1]) == "diverged"
    assert math.isclose(D.pose_distance([3, 0, 4, 0, 0, 2], 1.0, 1.0), math.hypot(5, 2))


def test_time_to_converge():
    t = np.arange(6) * 0.5
    err = np.zeros((6, 6))
    err[:, 0] = [5, 0.5, 3, 0.8, 0.2, 0.1]          # within from t = 1.5 s on
    final = np.zeros(6)
    assert D.time_to_converge(t, err, final) == pytest.approx(1.5)
    err[:, 4] = [9, 0.5, 0.5, 2, 0.5, 0.5]          # rotation out at t = 1.5 s
    assert D.time_to_converge(t, err, final) == pytest.approx(2.0)
    assert math.isnan(D.time_to_converge(t, err, [2, 0, 0, 0, 0, 0]))
    err[:, 0] = 9.0                                  # only the final pose is within
    assert D.time_to_converge(t, err, final) == pytest.approx(3.0)
    assert D.time_to_converge(t, np.zeros((6, 6)), final) == 0.0


# ---------------------------------------------------------------------------------
# summary and heat map
# ---------------------------------------------------------------------------------
def _row(t, r, k, outcome, ttc):
    return {"key": D.run_key(t, r, k), "t_mm": t, "r_deg": r, "trial": k, "outcome": outcome,
            "time_to_converge_s": ttc, "wall_s": 1.0, "cpu_s": 0.9}


def test_summary_table_and_heat_map(tmp_path):
    s = settings(translations_mm=(5.0, 11.0), rotations_deg=(8.0, 22.0), trials=2)
    rows = [_row(5, 8, 0, "converged", 2.0), _row(5, 8, 1, "converged", 4.0),
            _row(5, 22, 0, "converged", 6.0), _row(5, 22, 1, "local_minimum", math.nan),
            _row(11, 8, 0, "diverged", math.nan), _row(11, 8, 1, "local_minimum", math.nan),
            _row(11, 22, 0, "diverged", math.nan)]
    sm = D.summarize(rows, s)
    cells = {(c["t_mm"], c["r_deg"]): c for c in sm["cells"]}
    c = cells[(5.0, 8.0)]
    assert (c["n"], c["converged"], c["rate"], c["mean_time_s"], c["max_time_s"]) == (2, 2, 1.0, 3.0, 4.0)
    c = cells[(11.0, 8.0)]
    assert (c["n"], c["diverged"], c["local_minimum"], c["rate"], c["mean_time_s"]) == (2, 1, 1, 0.0, None)
    assert cells[(11.0, 22.0)]["n"] == 1
    assert (sm["runs"], sm["expected_runs"], sm["converged"], sm["diverged"]) == (7, 8, 3, 2)
    acc = sm["acceptance"]
    assert acc["up_to_10mm_14deg"] == {"cells": 1, "n": 2, "converged": 2, "start_outside": 0, "fraction": 1.0,
                                       "worst_cell_rate": 1.0, "grid_reaches": True}
    assert acc["up_to_5mm_8deg"]["fraction"] == 1.0
    # up to 20 mm / 30°: all four cells, the worst at 0 %
    assert acc["up_to_20mm_30deg"]["cells"] == 4 and acc["up_to_20mm_30deg"]["worst_cell_rate"] == 0.0
    assert sm["time_to_converge_s"] == {"median": 4.0, "p90": pytest.approx(5.6), "max": 6.0}
    s2 = settings(translations_mm=(5.0, 11.0), rotations_deg=(8.0, 14.0, 22.0), trials=2)
    rows2 = rows + [_row(5, 14, 0, "converged", 1.0), _row(5, 14, 1, "diverged", math.nan)]
    acc2 = D.summarize(rows2, s2)["acceptance"]["up_to_10mm_14deg"]
    assert acc2["fraction"] == pytest.approx(3 / 4) and acc2["worst_cell_rate"] == 0.5
    table = D.format_table(sm)
    assert "100% (3.0)" in table and "0% (-)" in table and "50% (6.0)" in table
    # a grid that stops at 11 mm / 22° says so beside the 20 mm / 30° figure, not beside 10 / 14
    assert not acc["up_to_20mm_30deg"]["grid_reaches"]
    line = next(x for x in table.splitlines() if "up to 20mm 30deg" in x)
    assert "the grid stops at 11 mm / 22 deg, short of this region" in line
    assert "short of" not in next(x for x in table.splitlines() if "up to 10mm 14deg" in x)
    png = D.plot_domain(sm, tmp_path / "d.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


# ---------------------------------------------------------------------------------
# running, appending, resuming
# ---------------------------------------------------------------------------------
def test_run_appends_and_resumes_only_missing_runs(volume, tmp_path):
    s = settings()
    out = tmp_path / "d"
    sm = D.run_domain(s, volume, out, volume_id="synthetic", workers=0, progress=False, echo=None)
    rows = read_csv(out / "domain.csv")
    assert [r["key"] for r in rows] == [p.key for p in D.plan(s)]
    assert list(rows[0]) == D.CSV_COLUMNS
    assert sm["this_call"] == {"runs": 4, "resumed_from": 0, "wall_s": sm["this_call"]["wall_s"],
                               "workers": 0, "scheduler": None}
    assert {r["outcome"] for r in rows} <= set(D.OUTCOMES)
    # small initial errors on this smooth volume: every run converges, with a time
    assert all(r["outcome"] == "converged" for r in rows)
    for r in rows:
        ef = np.array([float(r[f"ef_{a}"]) for a in D._AX])
        assert np.linalg.norm(ef[:3]) <= 1.0 and np.linalg.norm(ef[3:]) <= 1.0
        assert 0 < float(r["time_to_converge_s"]) <= int(r["iterations"]) * 0.04
    assert sm["converged"] == 4 and sm["acceptance"]["up_to_5mm_8deg"]["fraction"] == 1.0
    assert (out / "domain.png").is_file() and (out / "summary.json").is_file()
    assert json.loads((out / "summary.json").read_text())["runs"] == 4

    # delete two rows and leave a half-written one (a run killed mid-write)
    lines = (out / "domain.csv").read_text().splitlines(keepends=True)
    kept = [lines[0], lines[1], lines[3]]
    (out / "domain.csv").write_text("".join(kept) + "t2-r3-0,2,3,0,+-")
    sm2 = D.run_domain(s, volume, out, volume_id="synthetic", workers=0, progress=False, echo=None)
    assert sm2["this_call"]["runs"] == 2 and sm2["this_call"]["resumed_from"] == 2
    rows2 = read_csv(out / "domain.csv")
    keys = [r["key"] for r in rows2]
    assert sorted(keys) == sorted(p.key for p in D.plan(s)) and len(set(keys)) == len(keys)
    # the rerun made the deleted runs again, with the same (noise-free, seeded) outcome
    before = {r["key"]: r for r in rows}
    for r in rows2:
        assert r["iterations"] == before[r["key"]]["iterations"]
        assert r["ef_tx_mm"] == before[r["key"]]["ef_tx_mm"]
    # a third call has nothing left to do
    sm3 = D.run_domain(s, volume, out, volume_id="synthetic", workers=0, progress=False, echo=None, plot=False)
    assert sm3["this_call"]["runs"] == 0 and sm3["runs"] == 4
    # the grid may grow: only the new cells run
    s4 = settings(translations_mm=(1.0, 2.0), rotations_deg=(2.0, 3.0, 1.0))
    sm4 = D.run_domain(s4, volume, out, volume_id="synthetic", workers=0, progress=False, echo=None, plot=False)
    assert sm4["this_call"]["runs"] == 2 and sm4["runs"] == 6
    assert len(read_csv(out / "domain.csv")) == 6


def test_settings_mismatch_is_refused(volume, tmp_path):
    out = tmp_path / "d"
    s = settings(translations_mm=(1.0,), rotations_deg=(2.0,))
    D.run_domain(s, volume, out, workers=0, progress=False, echo=None, plot=False)
    n = len(read_csv(out / "domain.csv"))
    other = dataclasses.replace(s, base=dataclasses.replace(s.base, control=ControlConfig(gain=1.0)))
    with pytest.raises(D.SettingsMismatch, match="gain"):
        D.run_domain(other, volume, out, workers=0, progress=False, echo=None)
    with pytest.raises(D.SettingsMismatch, match="calibration_signs"):
        D.run_domain(dataclasses.replace(s, calibration_signs="fixed"), volume, out, workers=0, progress=False,
                     echo=None)
    v2 = Volume(volume.data[::-1].copy(), volume.spacing, source="flipped")
    with pytest.raises(D.SettingsMismatch, match="volume"):
        D.run_domain(s, v2, out, workers=0, progress=False, echo=None)
    assert len(read_csv(out / "domain.csv")) == n  # nothing was added
    # a study made before a setting existed (the key absent from its file) resumes when the setting
    # is at its default, and is refused when it is not
    st = json.loads((out / "domain.json").read_text())
    del st["study"]["base"]["control"]["trust"], st["study"]["base"]["stop"]["loss_hold"]
    (out / "domain.json").write_text(json.dumps(st))
    assert D.run_domain(s, volume, out, workers=0, progress=False, echo=None, plot=False)["this_call"]["runs"] == 0
    (out / "domain.json").write_text(json.dumps(st))
    with pytest.raises(D.SettingsMismatch, match="trust"):
        D.run_domain(dataclasses.replace(s, base=dataclasses.replace(s.base, control=dataclasses.replace(
            s.base.control, trust="damping"))), volume, out, workers=0, progress=False, echo=None)
    # a setting whose default changed when it came (c2f_escalate: None before, "auto" now): the
    # old study resumes only with the old value
    del st["study"]["base"]["features"]["c2f_escalate"]
    (out / "domain.json").write_text(json.dumps(st))
    with pytest.raises(D.SettingsMismatch, match="c2f_escalate"):
        D.run_domain(s, volume, out, workers=0, progress=False, echo=None)
    old_fc = dataclasses.replace(s.base.features, c2f_escalate=None)
    s_old = dataclasses.replace(s, base=dataclasses.replace(s.base, features=old_fc))
    assert D.run_domain(s_old, volume, out, workers=0, progress=False, echo=None, plot=False)["this_call"]["runs"] == 0
    # a CSV without its settings file is refused too
    (out / "domain.json").unlink()
    with pytest.raises(D.SettingsMismatch, match="without"):
        D.run_domain(s, volume, out, workers=0, progress=False, echo=None)


# ---------------------------------------------------------------------------------
# CLI, local cluster, --scheduler
# ---------------------------------------------------------------------------------
def test_cli_local_cluster_end_to_end(volume_file, tmp_path, capsys):
    out = tmp_path / "cli"
    argv = CLI_BASE + ["--volume", str(volume_file), "--translations", "1", "--rotations", "2,3",
                       "--trials", "1", "--workers", "2", "--intensity-noise", "3", "--pose-noise", "0.5,0.2",
                       "--calibration-error", "2,2", "--out", str(out)]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "convergence domain: probe 2d, gradient filters, 2/2 runs" in text
    assert "2 worker(s)" in text
    rows = read_csv(out / "domain.csv")
    assert sorted(r["key"] for r in rows) == ["t1-r2-0", "t1-r3-0"]
    assert all(r["outcome"] == "converged" for r in rows)
    st = json.loads((out / "domain.json").read_text())
    assert st["study"]["base"]["intensity_noise"] == 3.0
    assert st["study"]["base"]["calibration_error"] == pytest.approx([2e-3] * 3 + [np.deg2rad(2)] * 3)
    assert st["grid"] == {"translations_mm": [1.0], "rotations_deg": [2.0, 3.0], "trials": 1}
    assert (out / "domain.png").is_file()
    sm = json.loads((out / "summary.json").read_text())
    assert sm["runs"] == 2 and sm["this_call"]["workers"] == 2
    # the same command again: nothing to run, no duplicates
    assert cli.main(argv) == 0
    assert "0 runs in" in capsys.readouterr().out
    assert len(read_csv(out / "domain.csv")) == 2
    # other settings in the same folder: a clear error, exit status 2
    argv2 = list(argv)
    argv2[argv2.index("--gain") + 1] = "2.5"
    assert cli.main(argv2) == 2
    assert "other settings" in capsys.readouterr().err


def test_cli_scheduler_address(volume_file, tmp_path, capsys):
    from distributed import LocalCluster

    out = tmp_path / "sched"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://", host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        argv = CLI_BASE + ["--volume", str(volume_file), "--translations", "1", "--rotations", "2,3",
                           "--trials", "1", "--scheduler", addr, "--out", str(out)]
        assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "2 runs in" in text and "1 worker(s)" in text
    rows = read_csv(out / "domain.csv")
    assert sorted(r["key"] for r in rows) == ["t1-r2-0", "t1-r3-0"]
    assert json.loads((out / "summary.json").read_text())["this_call"]["scheduler"] == addr


def test_cli_bad_input(tmp_path, capsys):
    assert cli.main(["domain", "--translations", "1,-2", "--out", str(tmp_path)]) == 2
    assert "--translations" in capsys.readouterr().err
    assert cli.main(["domain", "--converged-within", "1", "--out", str(tmp_path)]) == 2
    assert "--converged-within" in capsys.readouterr().err
    assert cli.main(["domain", "--probe", "matrix", "--gradient", "online", "--out", str(tmp_path)]) == 2
    assert "not available" in capsys.readouterr().err


def test_domain_runs_with_the_imaging_effects_and_the_robust_law():
    """--imaging, --weights and --intensity-model reach the study's base config, its settings
    (domain.json) and the workers' sensors (which then carry the effects)."""
    from sonoservo.cli.domain import build_settings

    args = cli.build_parser().parse_args(["domain", "--imaging", "shadow:rib", "--weights", "tukey+confidence",
                                          "--intensity-model", "gain", "--workers", "0"])
    s = build_settings(args)
    assert (s.base.imaging, s.base.weights, s.base.intensity_model) == ("shadow:rib", "tukey+confidence", "gain")
    assert s.study_dict()["base"]["imaging"] == "shadow:rib"
    rng = np.random.default_rng(0)
    vol = Volume(ndimage.gaussian_filter(rng.uniform(0, 255, (60, 80, 80)), 2).astype(np.float32), (1e-3,) * 3)
    sensor = D._sensor_for(vol, "v", D.run_config(s, D.plan(s)[0]))
    assert sensor.effects is not None and sensor.effects.spec() == "shadow:rib"


def test_domain_timing_options_reach_the_runs(volume, tmp_path):
    """--latency / --image-rate / --drop give every run of the study the delayed loop (its
    settings are part of the study: a resume with other timing is refused)."""
    from sonoservo.cli.domain import build_settings

    args = cli.build_parser().parse_args(["domain", "--latency", "100", "--image-rate", "12", "--drop", "0.2",
                                          "--predict", "smith", "--workers", "0"])
    s = build_settings(args)
    assert s.base.timing.latency == pytest.approx(0.1) and s.base.timing.drop == pytest.approx(0.2)
    assert s.base.predict == "smith" and s.study_dict()["base"]["timing"]["image_rate"] == 12.0
    plain = settings(translations_mm=(1.0,), rotations_deg=(2.0,))
    timed = settings(translations_mm=(1.0,), rotations_deg=(2.0,),
                     base=dataclasses.replace(plain.base, timing=s.base.timing, predict="smith"))
    r0 = D.run_one(D.plan(plain)[0], plain, volume, "synthetic")
    r1 = D.run_one(D.plan(timed)[0], timed, volume, "synthetic")
    assert r0["outcome"] == r1["outcome"] == "converged"
    assert r1["iterations"] != r0["iterations"]   # the delayed loop is another run
    D.run_domain(plain, volume, tmp_path / "d", volume_id="synthetic", workers=0, progress=False, echo=None,
                 plot=False)
    with pytest.raises(D.SettingsMismatch, match="timing"):
        D.run_domain(timed, volume, tmp_path / "d", volume_id="synthetic", workers=0, progress=False, echo=None)


def test_domain_global_to_local_with_the_search(tmp_path):
    """global_stage 'search': every run starts with the bounded search; the rows carry the
    stage's motion time (in the time to converge), its compute time and hand-over error, and
    the summary the stage's figures. The stage moves the probe (hand-over ≠ start)."""
    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.imaging.probes import Probe2D

    vol = default_phantom("small")
    base = PositioningConfig(features=FeatureConfig(gradient="filters", smoothing=(2e-3,)),
                             stop=StopConfig(max_iter=200), probe_model=Probe2D(width=64, height=64, roi_size=(32, 32)))
    with pytest.raises(ValueError, match="global_stage"):
        D.DomainSettings(base=base, global_stage="prior")   # no prior_id
    with pytest.raises(ValueError, match="2d probe"):
        D.DomainSettings(base=PositioningConfig(probe="matrix", features=FeatureConfig(gradient="filters")),
                         global_stage="search")
    s = D.DomainSettings(base=base, translations_mm=(0.5,), rotations_deg=(5.0,), trials=1, global_stage="search")
    sm = D.run_domain(s, vol, tmp_path / "g", volume_id="small", workers=0, progress=False, echo=None, plot=False)
    [row] = read_csv(tmp_path / "g" / "domain.csv")
    assert row["stage_kept"] in ("yes", "no")
    assert float(row["stage_time_s"]) > 0 and float(row["stage_compute_s"]) > 0
    e0 = np.array([float(row[f"e0_{a}"]) for a in D._AX])
    hand = np.array([float(row["handover_mm"]), float(row["handover_deg"])])
    assert not np.allclose(hand, [np.linalg.norm(e0[:3]), np.linalg.norm(e0[3:])], atol=1e-3)
    if row["outcome"] == "converged":
        assert float(row["time_to_converge_s"]) > float(row["stage_time_s"])
    g = sm["global_stage"]
    assert g["stage"] == "search" and g["runs"] == 1 and g["motion_time_s"]["median"] > 0
    # a safety box smaller than the search's best move: the move is not made, the law starts
    # where the probe was (hand-over = start); the box is a setting a resume checks
    sb = dataclasses.replace(s, global_box=(1e-4, np.deg2rad(0.01)))
    assert sb.study_dict()["global_box"] == [1e-4, pytest.approx(np.deg2rad(0.01))]
    assert "global_box" not in s.study_dict()
    D.run_domain(sb, vol, tmp_path / "b", volume_id="small", workers=0, progress=False, echo=None, plot=False)
    [rb] = read_csv(tmp_path / "b" / "domain.csv")
    assert rb["stage_kept"] == "no"
    assert np.allclose([float(rb["handover_mm"]), float(rb["handover_deg"])],
                       [np.linalg.norm(e0[:3]), np.linalg.norm(e0[3:])], atol=1e-3)
    with pytest.raises(ValueError, match="global_box"):
        D.DomainSettings(base=base, global_box=(0.05, 1.0))   # no stage to bound
    # the law alone: empty stage fields, no stage summary
    s0 = D.DomainSettings(base=base, translations_mm=(0.5,), rotations_deg=(5.0,), trials=1)
    sm0 = D.run_domain(s0, vol, tmp_path / "l", volume_id="small", workers=0, progress=False, echo=None, plot=False)
    [row0] = read_csv(tmp_path / "l" / "domain.csv")
    assert row0["stage_kept"] == "" and row0["stage_time_s"] == "" and sm0["global_stage"] is None


def test_domain_cli_global_stage_options(tmp_path, capsys):
    assert cli.main(["domain", "--search", "--prior-volume", "x.mha", "--out", str(tmp_path / "a")]) == 2
    assert "choose one" in capsys.readouterr().err
    assert cli.main(["domain", "--search", "--probe", "matrix", "--gradient", "filters",
                     "--out", str(tmp_path / "b")]) == 2
    assert "--probe 2d" in capsys.readouterr().err
    assert cli.main(["domain", "--prior-volume", str(tmp_path / "missing.mha"), "--out", str(tmp_path / "c")]) == 2
    assert "missing.mha" in capsys.readouterr().err
    assert cli.main(["domain", "--global-box", "30,20", "--out", str(tmp_path / "d")]) == 2
    assert "--global-box bounds the global stage" in capsys.readouterr().err
    assert cli.main(["domain", "--search", "--global-box", "-1,20", "--out", str(tmp_path / "e")]) == 2
    assert "--global-box: expected two values > 0" in capsys.readouterr().err


def _compile_after_pool_launch():
    """In a worker: launch numba's pool, then compile a new function (no cache), as the
    first study of a fresh install does; returns numba's thread count."""
    import numba

    numba.get_num_threads()   # launches the pool (the tasks' limit_numba_threads does so)

    @numba.njit
    def fresh(x):
        return x + 1

    assert fresh(1) == 2
    return numba.get_num_threads()


def test_local_cluster_worker_compiles_after_its_pool_started():
    """The worker environment set after spawn used to hold NUMBA_NUM_THREADS=1: the first
    compile after the pool started then raised "Cannot set NUMBA_NUM_THREADS ... once the
    threads have been launched" (every `sonoservo domain` of a fresh install)."""
    from distributed import Client

    cluster = D.local_cluster(1)
    try:
        with Client(cluster) as client:
            client.submit(_compile_after_pool_launch, pure=False).result(timeout=120)
            assert client.submit(_limit_and_count, pure=False).result(timeout=60) == 1
    finally:
        cluster.close()


def _limit_and_count():
    import numba

    D.limit_numba_threads()
    return numba.get_num_threads()


def test_a_start_outside_the_volume_is_not_run_and_not_counted(volume, tmp_path):
    """A start whose ROI lies mostly outside the volume (40 mm of elevation in this 60 mm thick
    volume) is classified start_outside: nothing runs (0 iterations), it is left out of the
    cell's and the regions' rates and counted apart in the summary and the table."""
    s = settings(translations_mm=(1.0, 40.0), rotations_deg=(2.0,))
    out = tmp_path / "o"
    sm = D.run_domain(s, volume, out, volume_id="synthetic", workers=0, progress=False, echo=None)
    rows = {r["key"]: r for r in read_csv(out / "domain.csv")}
    far, near = rows["t40-r2-0"], rows["t1-r2-0"]
    assert far["outcome"] == "start_outside" and far["iterations"] == "0" and far["reason"] == "roi_out_of_volume"
    assert near["outcome"] == "converged"
    cell = {c["t_mm"]: c for c in sm["cells"]}
    assert cell[40.0]["n"] == 0 and cell[40.0]["runs"] == 1 and cell[40.0]["rate"] is None
    assert sm["start_outside"] == 1 and sm["runs"] == 2
    a = sm["acceptance"]["up_to_30mm_30deg"]          # the 40 mm cell lies beyond it: only the 1 mm run
    assert a["fraction"] == 1.0 and a["n"] == 1
    table = D.format_table(sm)
    assert "1 started outside the volume, not counted" in table and "40 mm × 2°: 1 of 1" in table
    # the rows read back (resume) with the new outcome
    sm2 = D.run_domain(s, volume, out, volume_id="synthetic", workers=0, progress=False, echo=None, plot=False)
    assert sm2["this_call"]["runs"] == 0 and sm2["start_outside"] == 1
