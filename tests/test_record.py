"""Rerun recordings (issue 14 item 2): ``--record FILE.rrd`` on positioning and tracking, read back
with rerun's own reader: its entities, one error row per iteration, the images every few
iterations, the poses in 3-D, the stop reason; the path checked before any work and counted
among the run's outputs."""

from __future__ import annotations

import csv
import json
import sys

import numpy as np
import pytest

from sonoservo.cli import main

SMALL = ["--phantom-size", "small", "--image-size", "90x90", "--roi-size", "60x80", "--gradient", "filters",
         "--smoothing", "2", "--quiet"]
POSE = ["tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg"]


def _read(path):
    """{entity path: (rows in time, static rows)} and the batches of each entity, by rerun's reader."""
    pytest.importorskip("rerun", reason="rerun-sdk (the extra sonoservo[rerun]) is not installed")
    from rerun.chunk import RrdReader

    rows, batches = {}, {}
    for c in RrdReader(str(path)).store().stream():
        t, s = rows.get(c.entity_path, (0, 0))
        rows[c.entity_path] = (t + (0 if c.is_static else c.num_rows), s + (c.num_rows if c.is_static else 0))
        batches.setdefault(c.entity_path, []).append(c.to_record_batch())
    return rows, batches


def _column(batches, name):
    return [v for b in batches if name in b.schema.names for v in b.column(name).to_pylist()]


def _trace(path):
    with open(path) as f:
        r = list(csv.DictReader(f))
    return r


def test_positioning_recording_has_its_entities_and_one_row_per_iteration(tmp_path, capsys):
    pytest.importorskip("rerun", reason="rerun-sdk (the extra sonoservo[rerun]) is not installed")
    out, rec = tmp_path / "o", tmp_path / "o" / "run.rrd"
    main(["positioning", *SMALL, "--initial-error", "1,-1,1,1,-1,1", "--max-iter", "12", "--out", str(out),
          "--record", str(rec)])
    res = json.loads((out / "result.json").read_text())
    n = res["iterations"]
    assert n == 12 and "run.rrd" in res["outputs"]
    rows, batches = _read(rec)
    assert rows["/errors/visual"] == (n, 0)
    assert all(rows[f"/errors/pose/{a}"] == (n, 0) for a in POSE)
    tr = _trace(out / "trace.csv")
    vis = [v[0] for v in _column(batches["/errors/visual"], "Scalars:scalars")]
    assert np.allclose(vis, [float(r["visual_error"]) for r in tr], rtol=1e-5)
    assert _column(batches["/errors/visual"], "iteration") == list(range(n))
    assert rows["/world/volume/probe"][0] == n                       # the probe pose at every iteration
    for e in ("/world/volume/bounds", "/world/volume/desired", "/world/volume/desired/plane",
              "/world/volume/probe/plane", "/images/desired"):
        assert rows[e][1] == 1, e
    assert rows["/images/current"][0] == rows["/images/difference"][0] == rows["/images/current/roi"][0] == n
    # the probe translation logged is the pose error's (the desired pose is the volume centre)
    t0 = np.array(_column(batches["/world/volume/probe"], "Transform3D:translation")[0]).reshape(3)
    assert np.allclose(t0 * 1e3, [float(tr[0][a]) for a in POSE[:3]], atol=1e-3)
    half = np.array(_column(batches["/world/volume/bounds"], "Boxes3D:half_sizes")[0]).reshape(3)
    assert np.all(half > 0.01)                                        # the small phantom's box, in m
    assert _column(batches["/log/stop"], "TextLog:text") == [[f"iteration_limit: {res['message']}"]]
    assert "/force/measured_n" not in rows
    # one run per folder: the recording is one of the run's files
    assert main(["positioning", *SMALL, "--max-iter", "2", "--out", str(out)]) == 2
    assert "earlier run" in capsys.readouterr().err


def test_tracking_recording_moves_the_volume_and_logs_the_force(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (the extra sonoservo[rerun]) is not installed")
    out, rec = tmp_path / "t", tmp_path / "elsewhere" / "track.rrd"
    main(["tracking", *SMALL, "--motion", "sin:ty=0.5mm,period=2s", "--duration", "0.4", "--gain", "10",
          "--matrix", "desired", "--force", "1", "--out", str(out), "--record", str(rec)])
    res = json.loads((out / "result.json").read_text())
    assert str(rec) in res["outputs"]
    tr = _trace(out / "trace.csv")
    n = len(tr)
    rows, batches = _read(rec)
    assert rows["/errors/visual"][0] == rows["/world/volume"][0] == rows["/world/volume/probe"][0] == n
    assert rows["/force/measured_n"][0] == rows["/force/set_point_n"][0] == n
    f = [v[0] for v in _column(batches["/force/measured_n"], "Scalars:scalars")]
    assert np.allclose(f, [float(r["force_n"]) for r in tr], rtol=1e-5)
    ty = [np.reshape(v, 3)[1] * 1e3 for v in _column(batches["/world/volume"], "Transform3D:translation")]
    assert np.allclose(ty, [float(r["target_ty_mm"]) for r in tr], atol=1e-4) and max(ty) > 0.1
    assert 0 < rows["/images/current"][0] <= n and rows["/log/stop"] == (1, 0)


def test_record_is_checked_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "o"
    for bad, words in ((tmp_path / "run.mp4", "unsupported file type"), (tmp_path, "is a folder")):
        assert main(["positioning", *SMALL, "--out", str(out), "--record", str(bad)]) == 2
        err = capsys.readouterr().err
        assert "--record" in err and words in err and "Traceback" not in err
    (tmp_path / "old.rrd").write_bytes(b"x")
    assert main(["tracking", *SMALL, "--out", str(out), "--record", str(tmp_path / "old.rrd")]) == 2
    assert "--overwrite" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "rerun", None)        # rerun-sdk absent
    assert main(["positioning", *SMALL, "--out", str(out), "--record", str(tmp_path / "r.rrd")]) == 2
    err = capsys.readouterr().err
    assert "sonoservo[rerun]" in err and "rerun-sdk" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()                                # nothing done


def test_record_run_without_a_sensor_as_run_calls_it(tmp_path):
    """The live loop's way (sonoservo run): no sensor to re-render, the kept ROI images, poses NaN
    where a frame had none."""
    pytest.importorskip("rerun", reason="rerun-sdk (the extra sonoservo[rerun]) is not installed")
    from sonoservo.servo.stops import StopReason
    from sonoservo.tasks.live import LIVE_TRACE_COLUMNS, LiveResult
    from sonoservo.tasks.record import record_run

    n, col = 8, {c: i for i, c in enumerate(LIVE_TRACE_COLUMNS)}
    trace = np.zeros((n, len(LIVE_TRACE_COLUMNS)))
    trace[:, col["iteration"]] = np.arange(n)
    trace[:, col["time_s"]] = 0.04 * np.arange(n)
    trace[:, col["visual_error"]] = np.linspace(9, 1, n)
    poses = np.repeat(np.eye(4)[None], n + 1, axis=0)
    poses[3] = np.nan
    roi = np.full((6, 5), 100.0)
    res = LiveResult(converged=True, reason=StopReason.CONVERGED, message="converged", iterations=n,
                     final_pose_error=np.full(6, np.nan), final_visual_error=1.0, mean_iteration_ms=1.0, trace=trace,
                     poses=poses, desired_pose=np.eye(4), desired_roi=roi, initial_roi=roi, final_roi=roi)
    path = record_run(tmp_path / "live.rrd", res, None, period=0.04, columns=LIVE_TRACE_COLUMNS,
                      images={0: roi + 10, 7: roi})
    rows, batches = _read(path)
    assert rows["/errors/visual"] == (n, 0) and rows["/world/volume/probe"][0] == n - 1
    assert rows["/images/current"] == rows["/images/difference"] == (2, 0)
    assert _column(batches["/log/stop"], "TextLog:level") == [["INFO"]]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.rrd"]      # no temporary file left
