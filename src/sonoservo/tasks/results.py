"""The results of the tasks: their trace columns and result types, in one module.

:class:`TaskResult` is the outcome of a positioning run (and, as :class:`~sonoservo.tasks.live.LiveResult`,
of the live loop); :class:`TrackingResult` that of a tracking run. Both carry the per-iteration
trace (named columns: :data:`TRACE_COLUMNS`, :data:`TRACKING_TRACE_COLUMNS`) and give the
JSON-ready ``summary()`` written as result.json. Errors are in mm and degrees, visual errors in
grey levels.

>>> TRACE_COLUMNS[:4]
['iteration', 'time_s', 'visual_error', 'sigma_mm']
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonoservo.servo.stops import StopReason

__all__ = ["TRACE_COLUMNS", "TRACE_GROUPS", "POSE_ERROR_COLUMNS", "TWIST_COLUMNS", "TaskResult",
           "TRACKING_TRACE_COLUMNS", "TRACKING_TRACE_GROUPS", "TrackingResult", "json_default",
           "write_json", "atomic_open"]


def json_default(o):
    """The JSON encoder of every file the project writes: numpy scalars and arrays, enums
    (their value) and paths.

    >>> import json, numpy as np
    >>> json.dumps({"e": np.float32(0.5), "a": np.arange(2)}, default=json_default)
    '{"e": 0.5, "a": [0, 1]}'
    """
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "value"):
        return o.value
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


_UMASK = os.umask(0o022)
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_open(path, mode: str = "w"):
    """Open a temporary file beside ``path`` (same folder, ``.NAME.*.tmp``) for writing; on a clean
    exit it replaces ``path`` at once (``os.replace``), on an error it is removed and ``path`` keeps
    its earlier content: a reader never sees a half-written file.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_open(d / "a.txt") as f:
    ...     _ = f.write("done")
    >>> (d / "a.txt").read_text(), sorted(p.name for p in d.iterdir())
    ('done', ['a.txt'])
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)   # mkstemp makes it 0600: the permissions of a plain open()
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_json(path, obj) -> Path:
    """Write ``obj`` as indented JSON (:func:`json_default`) with a final newline, atomically
    (:func:`atomic_open`: a temporary file in the same folder, then ``os.replace``)."""
    path = Path(path)
    text = json.dumps(obj, indent=2, default=json_default) + "\n"
    with atomic_open(path) as f:
        f.write(text)
    return path

POSE_ERROR_COLUMNS = ["tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg"]
TWIST_COLUMNS = ["vx_mm_s", "vy_mm_s", "vz_mm_s", "wx_deg_s", "wy_deg_s", "wz_deg_s"]
#: columns of :attr:`TaskResult.trace` and trace.csv: the pose error is T_des⁻¹·T (mm, deg),
#: the twist the one commanded (mm/s, deg/s, probe frame), outside the fraction of samples
#: outside the volume
TRACE_COLUMNS = (["iteration", "time_s", "visual_error", "sigma_mm"] + POSE_ERROR_COLUMNS + TWIST_COLUMNS
                 + ["outside", "iteration_ms", "compensated_error", "usable"])
#: named groups of trace columns
TRACE_GROUPS = {"pose_error": POSE_ERROR_COLUMNS, "twist": TWIST_COLUMNS}


@dataclass
class TaskResult:
    """Outcome of a servo run. Errors in mm and degrees, visual errors in grey levels."""

    converged: bool
    reason: StopReason
    message: str
    iterations: int
    final_pose_error: np.ndarray
    final_visual_error: float
    mean_iteration_ms: float
    trace: np.ndarray                      # (iterations, len(TRACE_COLUMNS))
    poses: np.ndarray                      # (iterations + 1, 4, 4) probe poses in F_v
    desired_pose: np.ndarray               # 4×4
    desired_roi: np.ndarray                # (h, w) s* as an image
    initial_roi: np.ndarray
    final_roi: np.ndarray
    extra: dict = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        """One trace column by its name in :data:`TRACE_COLUMNS` (iterations,), e.g. ``"sigma_mm"``."""
        return self.trace[:, TRACE_COLUMNS.index(name)]

    @property
    def time_s(self) -> np.ndarray:
        """(iterations,) the time of each iteration, s."""
        return self.column("time_s")

    @property
    def visual_errors(self) -> np.ndarray:
        """(iterations,) the visual error C of each iteration, grey levels."""
        return self.column("visual_error")

    @property
    def pose_errors(self) -> np.ndarray:
        """(iterations, 6) the pose error of each iteration (mm, deg): the "pose_error" group."""
        cols = TRACE_GROUPS["pose_error"]
        i = TRACE_COLUMNS.index(cols[0])
        return self.trace[:, i:i + len(cols)]

    def summary(self) -> dict:
        """A JSON-ready dict (result.json)."""
        e = self.final_pose_error
        return {
            "converged": bool(self.converged),
            "reason": self.reason.value,
            "message": self.message,
            "iterations": int(self.iterations),
            "final_pose_error": [round(float(x), 6) for x in e],
            "final_pose_error_units": ["mm", "mm", "mm", "deg", "deg", "deg"],
            "final_translation_error_mm": float(np.linalg.norm(e[:3])),
            "final_rotation_error_deg": float(np.linalg.norm(e[3:])),
            "final_visual_error": float(self.final_visual_error),
            "initial_visual_error": float(self.trace[0, TRACE_COLUMNS.index("visual_error")]) if len(self.trace) else None,
            "mean_iteration_ms": float(self.mean_iteration_ms),
            "median_iteration_ms": (float(np.median(self.trace[:, TRACE_COLUMNS.index("iteration_ms")]))
                                    if len(self.trace) else None),
            **self.extra,
        }


_AX = ("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg")
_TW = ("vx_mm_s", "vy_mm_s", "vz_mm_s", "wx_deg_s", "wy_deg_s", "wz_deg_s")

#: columns of :attr:`TrackingResult.trace` (and trace.csv). ``phase`` 0 = estimator
#: initialisation (t < 0, static volume), 1 = tracking. ``target_*``: the volume's motion
#: ``motion.pose(t)``; ``tx_mm…``: pose error of the image w.r.t. the target; ``v*``: the
#: commanded twist (end-effector frame); ``vhat_*``: the Kalman feed-forward (0 without);
#: ``vtrue_*``: the true twist that follows the tissue, in the end-effector frame;
#: ``gz_pixel``: gz (grey/mm) used at the monitored ROI pixel; ``gz_updated``: 1 when the
#: on-line estimator re-estimated it this iteration; ``gz_ratio``: ⟨gz, gz*⟩/⟨gz*, gz*⟩ over the
#: ROI, how much of the reference gz* (5 parallel images at the desired pose) the gz used
#: by the controller carries (1 for L_s*). ``force_n``: the measured contact force along y_p
#: (0 without force control); ``roi_shift_px``: rows the ROI was moved to follow the anatomy.
TRACKING_TRACE_COLUMNS = (["iteration", "time_s", "phase", "visual_error", "correlation"]
                 + ["target_" + a for a in _AX] + list(_AX) + list(_TW)
                 + ["vhat_" + a for a in _TW] + ["vtrue_" + a for a in _TW]
                 + ["gz_pixel", "gz_updated", "gz_ratio", "saturated", "outside", "iteration_ms",
                    "force_n", "roi_shift_px", "compensated_error", "usable"])
_COL = {c: i for i, c in enumerate(TRACKING_TRACE_COLUMNS)}
#: named groups of six trace columns
TRACKING_TRACE_GROUPS = {"target": ["target_" + a for a in _AX], "pose_error": list(_AX), "twist": list(_TW),
                "vhat": ["vhat_" + a for a in _TW], "vtrue": ["vtrue_" + a for a in _TW]}


@dataclass
class TrackingResult:
    """Outcome of a tracking run. Pose errors in mm and degrees, visual errors in grey levels.

    ``max_pose_error`` and ``rms_pose_error`` (6,) are per axis over the tracking phase
    (max of the absolute value); ``trace`` (rows, len(TRACKING_TRACE_COLUMNS)) includes the
    initialisation rows (phase 0).
    """

    lost: bool
    reason: StopReason
    message: str
    iterations: int
    tracked_time: float
    max_pose_error: np.ndarray
    rms_pose_error: np.ndarray
    max_visual_error: float
    rms_visual_error: float
    mean_iteration_ms: float
    trace: np.ndarray
    desired_roi: np.ndarray
    final_roi: np.ndarray
    gz_pixel: tuple
    gz_reference: float
    extra: dict = field(default_factory=dict)

    @property
    def tracking(self) -> np.ndarray:
        """The trace rows of the tracking phase (t ≥ 0)."""
        return self.trace[self.trace[:, _COL["phase"]] == 1]

    def column(self, name: str, tracking_only: bool = True) -> np.ndarray:
        """One trace column by name (see :data:`TRACKING_TRACE_COLUMNS`)."""
        rows = self.tracking if tracking_only else self.trace
        return rows[:, _COL[name]]

    def summary(self) -> dict:
        """A JSON-ready dict (result.json)."""
        r6 = lambda a: [round(float(x), 6) for x in a]
        tr = self.tracking
        et = np.linalg.norm(tr[:, [_COL[a] for a in _AX[:3]]], axis=1) if len(tr) else np.zeros(1)
        er = np.linalg.norm(tr[:, [_COL[a] for a in _AX[3:]]], axis=1) if len(tr) else np.zeros(1)
        return {
            "lost": bool(self.lost),
            "reason": self.reason.value,
            "message": self.message,
            "iterations": int(self.iterations),
            "tracked_time_s": float(self.tracked_time),
            "max_pose_error": r6(self.max_pose_error),
            "rms_pose_error": r6(self.rms_pose_error),
            "pose_error_units": ["mm", "mm", "mm", "deg", "deg", "deg"],
            "max_translation_error_mm": float(et.max()),
            "max_rotation_error_deg": float(er.max()),
            "max_visual_error": float(self.max_visual_error),
            "rms_visual_error": float(self.rms_visual_error),
            "mean_iteration_ms": float(self.mean_iteration_ms),
            "gz_pixel": [int(i) for i in self.gz_pixel],
            "gz_reference_grey_per_mm": float(self.gz_reference),
            **self.extra,
        }
