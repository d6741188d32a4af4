"""A Rerun recording (``.rrd``) of a finished run, built from its result: open it with
``rerun FILE.rrd`` (rerun-sdk, the optional extra ``sonoservo[rerun]``).

The recording is made after the run from what the result holds (the trace and the poses), so no
task loop changes; the images are re-rendered with the run's sensor every few iterations, as
:func:`sonoservo.cli.positioning.write_run_video` does. Timelines: ``time`` (the run's time in s;
tracking's initialisation rows are at t < 0) and ``iteration`` (the trace row). Entities:

- ``world/volume`` the volume frame F_v (moving with the target in tracking), with
  ``world/volume/bounds`` (a box: the volume's extent), ``world/volume/desired`` (the desired
  probe pose and its image plane) and ``world/volume/probe`` (the probe pose at each iteration,
  its frame's axes, and ``world/volume/probe/plane`` the image plane);
- ``images/current`` (the whole current image), ``images/current/roi`` (the ROI, a 2-D box),
  ``images/desired`` (the desired ROI image, static), ``images/difference`` ((I − I*)/2 + 127.5);
- ``errors/visual`` (grey levels) and ``errors/pose/<tx_mm|ty_mm|tz_mm|rx_deg|ry_deg|rz_deg>``,
  one row per trace row; ``force/measured_n`` and ``force/set_point_n`` when the run had force
  control (``force/final_n``, one row, where only the final force is known);
- ``log/stop`` the stop reason and message (a text-log entry at the last time).

The live loop (``sonoservo run``) has no sensor to re-render with: it passes ``sensor=None`` and,
optionally, the ROI images it kept as ``images={iteration: roi_image}``::

    from sonoservo.tasks.record import record_run
    from sonoservo.tasks.live import LIVE_TRACE_COLUMNS
    record_run(path, res, None, period=cfg.period, columns=LIVE_TRACE_COLUMNS, images=kept_rois)

(``res.poses`` rows that are NaN, frames without a pose, are left out of the 3-D view.)
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from sonoservo import se3
from sonoservo.tasks.results import TRACE_COLUMNS, TRACKING_TRACE_COLUMNS, TaskResult, TrackingResult

__all__ = ["record_run", "require_rerun", "POSE_SERIES"]

#: the pose-error series of ``errors/pose/…``
POSE_SERIES = ("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg")
EXTRA_HINT = "pip install 'sonoservo[rerun]' (or pip install rerun-sdk)"


def require_rerun(what: str = "a Rerun recording"):
    """The ``rerun`` module, or a ValueError naming the optional extra that provides it."""
    try:
        import rerun as rr
    except ImportError:
        raise ValueError(f"{what}: needs the rerun-sdk package, the optional extra sonoservo[rerun]; "
                         f"install it with {EXTRA_HINT}") from None
    return rr


def _columns(res, columns):
    if columns is not None:
        return list(columns)
    if isinstance(res, TrackingResult):
        return list(TRACKING_TRACE_COLUMNS)
    if res.trace.shape[1] != len(TRACE_COLUMNS):
        from sonoservo.tasks.live import LIVE_TRACE_COLUMNS

        return list(LIVE_TRACE_COLUMNS)
    return list(TRACE_COLUMNS)


def _as_pose(p):
    a = np.asarray(p, float)
    return a if a.shape == (4, 4) else se3.pose_from_vector(a.reshape(6))


def _poses(res, col, desired_pose):
    """(volume poses in the world or None, probe poses in F_v (rows, 4, 4), the desired pose)."""
    tr = res.trace
    if isinstance(res, TrackingResult):
        T_des = _as_pose(desired_pose if desired_pose is not None else np.zeros(6))
        tgt = tr[:, [col["target_" + a] for a in POSE_SERIES]]
        err = tr[:, [col[a] for a in POSE_SERIES]]
        vol = np.array([se3.pose_from_mm_deg(m) for m in tgt])
        return vol, np.array([T_des @ se3.pose_from_mm_deg(e) for e in err]), T_des
    T_des = _as_pose(desired_pose if desired_pose is not None else res.desired_pose)
    return None, np.asarray(res.poses, float)[:len(tr)], T_des


def _u8(a):
    a = np.asarray(a, np.float32)
    if a.ndim == 3:   # a matrix probe's block: its central slice
        a = a[a.shape[0] // 2]
    return np.clip(np.nan_to_num(a), 0, 255).astype(np.uint8)


def _plane(probe):
    """Half sizes (m) of the probe's image plane (or voxel block) in the probe frame."""
    if hasattr(probe, "voxel_size"):
        s = np.asarray(probe.voxel_size, float)
        return [(probe.width - 1) * s[0] / 2, (probe.height - 1) * s[1] / 2, (probe.depth - 1) * s[2] / 2]
    sx, sy = probe.pixel_size
    return [(probe.width - 1) * sx / 2, (probe.height - 1) * sy / 2, 0.0]


def _static(rec, rr, res, sensor, volume, T_des):
    """The bounds, the desired pose and image plane, the probe plane, the desired image."""
    if volume is not None:
        rec.log("world/volume/bounds", rr.Boxes3D(half_sizes=[np.asarray(volume.extent) / 2], centers=[[0, 0, 0]],
                                                  colors=[[200, 200, 200]], labels=["volume"]), static=True)
    rec.log("world/volume/desired", rr.Transform3D(translation=T_des[:3, 3], mat3x3=T_des[:3, :3]),
            rr.TransformAxes3D(0.01), static=True)
    if sensor is not None:
        half = _plane(sensor.probe)
        rec.log("world/volume/desired/plane", rr.Boxes3D(half_sizes=[half], colors=[[0, 200, 0]],
                                                         labels=["desired"]), static=True)
        rec.log("world/volume/probe/plane", rr.Boxes3D(half_sizes=[half], colors=[[255, 80, 0]],
                                                       labels=["probe"]), static=True)
    rec.log("images/desired", rr.Image(_u8(res.desired_roi)), static=True)


def _series(rec, rr, res, col, t, rows, vol, probe_poses):
    """The time series (one row per trace row) and the poses (probe, and the moving volume)."""
    tr = res.trace
    idx = [rr.TimeColumn("time", duration=t), rr.TimeColumn("iteration", sequence=rows)]
    rec.send_columns("errors/visual", indexes=idx, columns=rr.Scalars.columns(scalars=tr[:, col["visual_error"]]))
    for a in POSE_SERIES:
        rec.send_columns(f"errors/pose/{a}", indexes=idx, columns=rr.Scalars.columns(scalars=tr[:, col[a]]))
    force = res.extra.get("force_n") or res.extra.get("force_setpoint_n") or 0
    if "force_n" in col and force > 0:
        rec.send_columns("force/measured_n", indexes=idx, columns=rr.Scalars.columns(scalars=tr[:, col["force_n"]]))
        rec.send_columns("force/set_point_n", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.full(len(t), float(force))))
    elif res.extra.get("final_force_n") is not None and len(t):
        rec.set_time("time", duration=float(t[-1]))
        rec.set_time("iteration", sequence=int(rows[-1]))
        rec.log("force/final_n", rr.Scalars(float(res.extra["final_force_n"])))
    ok = np.all(np.isfinite(probe_poses.reshape(len(probe_poses), -1)), axis=1)
    if ok.any():
        sel = [rr.TimeColumn("time", duration=t[ok]), rr.TimeColumn("iteration", sequence=rows[ok])]
        rec.send_columns("world/volume/probe", indexes=sel, columns=rr.Transform3D.columns(
            translation=probe_poses[ok, :3, 3], mat3x3=probe_poses[ok, :3, :3]))
        rec.log("world/volume/probe", rr.TransformAxes3D(0.01), static=True)
    if vol is not None:
        rec.send_columns("world/volume", indexes=idx, columns=rr.Transform3D.columns(
            translation=vol[:, :3, 3], mat3x3=vol[:, :3, :3]))


def _frames(n: int, every, max_frames: int) -> list[int]:
    step = int(every) if every else max(1, -(-n // max_frames))
    return sorted(set(range(0, n, step)) | ({n - 1} if n else set()))


def _images(rec, rr, res, sensor, col, t, rows, probe_poses, ks, images):
    """The current and difference images (and the ROI) of the iterations ``ks``."""
    roi = None if sensor is None or sensor.kind == "matrix" else sensor.probe.roi
    shift = col.get("roi_shift_px")
    for k in ks:
        rec.set_time("time", duration=float(t[k]))
        rec.set_time("iteration", sequence=int(rows[k]))
        if sensor is not None:
            T = probe_poses[k]
            if not np.all(np.isfinite(T)):
                continue
            sensor.set_acquisition(max(float(t[k]), 0.0))   # the time-dependent imaging effects
            rec.log("images/current", rr.Image(_u8(sensor.full_image(T))))
            current = sensor.observe(T, gradient=False).image
        elif images is not None and k in images:
            current = images[k]
            rec.log("images/current", rr.Image(_u8(current)))
        else:
            continue
        if roi is not None:
            dv = int(res.trace[k, shift]) if shift is not None else 0
            rec.log("images/current/roi", rr.Boxes2D(mins=[[roi.u, roi.v + dv]], sizes=[[roi.width, roi.height]],
                                                     colors=[[255, 0, 0]]))
        if np.shape(current) == np.shape(res.desired_roi):
            from sonoservo.servo.laws import difference_image

            rec.log("images/difference", rr.Image(_u8(difference_image(current, res.desired_roi))))
    if sensor is not None:
        sensor.reset()


def record_run(path, res: TaskResult | TrackingResult, sensor=None, *, volume=None, period: float | None = None,
               desired_pose=None, columns=None, every: int | None = None, max_frames: int = 200, images=None,
               application_id: str = "sonoservo") -> Path:
    """Write the Rerun recording of the finished run ``res`` to ``path`` (module docstring).

    ``sensor``: the run's sensor (re-renders the images; None: ``images`` only); ``volume``: its
    bounds box; ``desired_pose`` (4×4, or 6 values t m, θu rad): needed for a tracking result
    (its config's), default the result's; ``columns``: the trace's columns (default by the type of
    ``res``); images every ``every`` iterations (default: at most ``max_frames`` of them, and the
    last). Written to a temporary file beside ``path``, then renamed: never half-written."""
    rr = require_rerun(f"recording {path}")
    path = Path(path)
    col = {c: i for i, c in enumerate(_columns(res, columns))}
    tr = np.asarray(res.trace, float)
    n = len(tr)
    t = tr[:, col["time_s"]] if "time_s" in col else np.arange(n) * (period or 0.04)
    rows = tr[:, col["iteration"]].astype(np.int64) if "iteration" in col else np.arange(n)
    vol, probe_poses, T_des = _poses(res, col, desired_pose)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        rec = rr.RecordingStream(application_id)
        rec.save(tmp)
        _static(rec, rr, res, sensor, volume, T_des)
        if n:
            _series(rec, rr, res, col, t, rows, vol, probe_poses)
            _images(rec, rr, res, sensor, col, t, rows, probe_poses, _frames(n, every, max_frames), images)
            rec.set_time("time", duration=float(t[-1]))
            rec.set_time("iteration", sequence=int(rows[-1]))
        level = "INFO" if res.reason.value in ("converged", "iteration_limit") else "WARN"
        rec.log("log/stop", rr.TextLog(f"{res.reason.value}: {res.message}", level=level))
        rec.flush()
        rec.disconnect()
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path
