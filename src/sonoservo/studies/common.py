"""What the experiments of :mod:`.reproduce` and the domain study share: the Dask cluster
(:func:`local_cluster`, :func:`connect_scheduler`), the settings (:class:`Setup`), the
sensors (:class:`SensorPool`), measurements on traces (:func:`settle_iteration`,
:func:`directness`, :func:`error_at_time`), the JSON summaries of runs, the pose-error
plot panels and the formatting of the report's rows."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonoservo.features.sensor import FeatureConfig, Sensor
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.imaging.volume import Volume
from sonoservo.servo.stops import StopReason
from sonoservo.studies import report as R
from sonoservo.tasks.positioning import TaskResult, run_positioning
from sonoservo.tasks.tracking import TRACE_COLUMNS as TRACK_COLUMNS, TrackingResult


_AXN = ("tx", "ty", "tz", "rx", "ry", "rz")

#: how long (s) to wait for an existing Dask scheduler (``--scheduler``) to answer
DEFAULT_SCHEDULER_TIMEOUT = 10.0

#: environment of the local worker processes (BLAS on one thread). Not NUMBA_NUM_THREADS:
#: the Nanny sets this environment inside the worker after the spawned process has imported
#: numba, so numba's next compile would see the variable change under a launched thread pool
#: and refuse ("Cannot set NUMBA_NUM_THREADS ... once the threads have been launched"): the
#: first study in a fresh install, with no compiled cache, failed so. Each task limits numba
#: with ``numba.set_num_threads(1)`` instead (:func:`limit_numba_threads`).
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def limit_numba_threads() -> None:
    """One numba thread for the calling thread (a study's task in a worker)."""
    import numba

    if numba.get_num_threads() != 1:
        numba.set_num_threads(1)


# ----------------------------------------------------------------------------------------
# the Dask cluster
# ----------------------------------------------------------------------------------------
class SchedulerError(ValueError):
    """No Dask scheduler answered at the given address in time (or the address is malformed)."""


def default_workers() -> int:
    """One worker per core available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


def local_cluster(workers: int):
    """A LocalCluster of ``workers`` single-threaded spawned processes on 127.0.0.1."""
    import logging

    import dask
    from distributed import LocalCluster

    # spawn: numba's OpenMP layer aborts in workers forked after a parallel kernel ran;
    # no statistical profiler: it wakes every 10 ms to take the GIL from the servo loop
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                          "distributed.worker.profile.enabled": False}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address=None, silence_logs=logging.CRITICAL, env=dict(WORKER_ENV))


def check_scheduler_timeout(timeout, option: str = "--scheduler-timeout") -> float:
    """``timeout`` (s) as a float > 0 and finite, else ValueError naming ``option``."""
    try:
        t = float(timeout)
    except (TypeError, ValueError):
        t = float("nan")
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"{option}: must be a time > 0 s, got {timeout!r}")
    return t


def connect_scheduler(address: str, timeout: float = DEFAULT_SCHEDULER_TIMEOUT, option: str = "--scheduler"):
    """A ``distributed.Client`` on the existing scheduler at ``address``, waiting at most
    ``timeout`` s; :class:`SchedulerError` naming the option and the address otherwise."""
    import logging

    from distributed import Client

    timeout = check_scheduler_timeout(timeout)
    quiet = [logging.getLogger(n) for n in ("distributed.client", "distributed.comm", "distributed.core")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.CRITICAL)
    try:
        return Client(address, timeout=timeout)
    except (OSError, TimeoutError) as exc:
        raise SchedulerError(f"{option} {address}: no Dask scheduler answered within {timeout:g} s ({exc}); check "
                             f"the address and that the scheduler runs, raise --scheduler-timeout, or leave "
                             f"out {option} to start a local cluster") from None
    except (ValueError, TypeError) as exc:
        raise SchedulerError(f"{option} {address!r}: not a scheduler address ({exc}); expected e.g. "
                             f"tcp://HOST:8786") from None
    finally:
        for lg, lv in zip(quiet, levels):
            lg.setLevel(lv)

_TC = {c: i for i, c in enumerate(TRACK_COLUMNS)}


# ----------------------------------------------------------------------------------------
# settings, sensors
# ----------------------------------------------------------------------------------------
@dataclass
class Setup:
    """What every experiment needs besides the volume.

    out : output folder (each experiment writes under ``out/<name>/``).
    quick : the quick mode (smaller Fig. 7 grid, fewer tracking variants, shorter runs).
    probes : probe geometry per kind ('2d', 'motorized', 'matrix') replacing the paper's
        (tests use small probes on the small phantom; `reproduce --image-size …` a probe that
        fits a real volume); Fig. 7 uses the 2d one.
    max_iter : a cap on the iterations of every positioning run (None: the mode's).
    duration : a cap on the duration (s) of every tracking run (None: the mode's).
    grid : Fig. 7 ((translations mm), (rotations deg), trials) instead of the mode's.
    workers : Dask workers for Fig. 7 (None: one per core, 0: in this process).
    scheduler : address of a Dask scheduler for Fig. 7 (set by :func:`run_reproduce`).
    scheduler_timeout : how long (s) to wait for ``scheduler`` to answer.
    volume_id : the volume's name in the Fig. 7 study (its path, or ``phantom:default``).
    progress : show the Fig. 7 progress bar.
    timing : a :class:`~sonoservo.sim.timing.TimingConfig` replacing the conditions of the
        ``timing`` experiment (None: its default cases, :mod:`.latency`).
    far : (mm, deg) per-axis bound of the random starts of the ``far`` experiment (:mod:`.far`).
    """

    out: Path = Path("out/reproduce")
    quick: bool = False
    probes: dict = field(default_factory=dict)
    max_iter: int | None = None
    duration: float | None = None
    grid: tuple | None = None
    workers: int | None = None
    scheduler: str | None = None
    scheduler_timeout: float = DEFAULT_SCHEDULER_TIMEOUT
    volume_id: str = "phantom:default"
    progress: bool = False
    timing: object = None
    far: tuple = (30.0, 30.0)

    def __post_init__(self):
        self.out = Path(self.out)
        far = np.asarray(self.far, float)
        if far.shape != (2,) or not np.all(np.isfinite(far)) or np.any(far <= 0) or far[1] >= 90:
            raise ValueError(f"far must be (mm > 0, deg in (0, 90)), got {self.far!r}")
        self.far = (float(far[0]), float(far[1]))
        for k in self.probes:
            if k not in ("2d", "motorized", "matrix"):
                raise ValueError(f"probes: unknown probe kind {k!r} (expected 2d, motorized, matrix)")
        if self.max_iter is not None and (int(self.max_iter) != self.max_iter or self.max_iter < 1):
            raise ValueError(f"max_iter must be an integer ≥ 1, got {self.max_iter}")
        if self.duration is not None and not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration must be > 0 s, got {self.duration}")
        if self.workers is not None and self.workers < 0:
            raise ValueError(f"workers must be ≥ 0, got {self.workers}")
        self.scheduler_timeout = check_scheduler_timeout(self.scheduler_timeout, "scheduler_timeout")

    def iters(self, full: int, quick: int | None = None) -> int:
        """Iteration limit of a positioning run: the mode's, capped by ``max_iter``."""
        n = quick if (self.quick and quick is not None) else full
        return min(n, self.max_iter) if self.max_iter is not None else n

    def seconds(self, full: float, quick: float | None = None) -> float:
        """Duration of a tracking run: the mode's, capped by ``duration``."""
        d = quick if (self.quick and quick is not None) else full
        return min(d, self.duration) if self.duration is not None else d

    def probe(self, kind: str, **changes):
        """The probe geometry of ``kind`` (the override or the paper's), with ``changes``."""
        p = self.probes.get(kind)
        if p is None:
            p = {"2d": Probe2D, "motorized": MotorizedProbe, "matrix": MatrixProbe}[kind]()
        return dataclasses.replace(p, **changes) if changes else p

    def folder(self, name: str) -> Path:
        d = self.out / name
        d.mkdir(parents=True, exist_ok=True)
        return d

    def rel(self, path) -> str:
        """A path relative to the output folder (for the report's links)."""
        return Path(path).resolve().relative_to(self.out.resolve()).as_posix()


class SensorPool:
    """Sensors shared between runs: one per (probe geometry, feature config), all sharing
    the prefiltered volumes (one per σ)."""

    def __init__(self, volume: Volume):
        self.volume = volume
        self.volumes: dict = {}
        self._sensors: dict = {}

    def get(self, probe, features: FeatureConfig, fresh: bool = False, effects=None) -> Sensor:
        """The sensor for ``probe`` and ``features``; ``fresh`` builds a new one (still sharing
        the prefiltered volumes), for runs that change the sensor (the ROI shift of force
        control); so do ``effects`` (acquisition effects, docs/MODEL.md §10): such a sensor
        is never shared."""
        key = (type(probe).__name__, repr(probe), repr(features))
        fresh = fresh or effects is not None
        if fresh or key not in self._sensors:
            s = Sensor(self.volume, probe, features, volumes=self.volumes, effects=effects)
            if fresh:
                return s
            self._sensors[key] = s
        return self._sensors[key]


# ----------------------------------------------------------------------------------------
# measurements on traces
# ----------------------------------------------------------------------------------------
def settle_iteration(errors, final, mm: float = 1.0, deg: float = 1.0) -> int | None:
    """First trace row from which every axis stays within (mm, deg) to the end of the run.

    errors : (n, 6) pose errors (mm, deg) per iteration; final : (6,) the error after the
    last step. Returns the row index (n if only the final pose is within), or None when
    the final error is not within the thresholds.
    """
    e = np.abs(np.atleast_2d(np.asarray(errors, float)))
    thr = np.array([mm] * 3 + [deg] * 3)
    if np.any(np.abs(np.asarray(final, float)) > thr):
        return None
    bad = np.flatnonzero(np.any(e > thr, axis=1))
    return 0 if bad.size == 0 else int(bad[-1]) + 1


def directness(errors, final) -> tuple[float, float]:
    """How direct the path to the goal is: straight distance / path length of the translation
    error and of the rotation error (1 = a straight line), from the (n, 6) trace errors."""
    e = np.vstack([np.asarray(errors, float), np.asarray(final, float)[None]])
    out = []
    for sl in (slice(0, 3), slice(3, 6)):
        p = e[:, sl]
        path = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
        straight = float(np.linalg.norm(p[-1] - p[0]))
        out.append(straight / path if path > 0 else 1.0)
    return out[0], out[1]


def error_at_time(res: TaskResult, t: float, period: float) -> tuple[np.ndarray, str]:
    """Pose error (6,) mm/deg of a positioning run at time ``t`` (s) and how it was read:
    'trace' (the row at t), 'final' (the run stopped converged before t: the probe stays),
    or 'last' (the run ended otherwise before t: its last pose)."""
    tr = res.trace
    k = round(t / period)
    if k < len(tr):
        return tr[k, 4:10].copy(), "trace"
    how = "final" if res.converged else "last"
    return np.asarray(res.final_pose_error, float).copy(), how


# ----------------------------------------------------------------------------------------
# runs, plots, report rows
# ----------------------------------------------------------------------------------------
def _positioning(volume, cfg, sensor) -> TaskResult:
    """run_positioning; a run cut by its iteration limit inside the open-loop start of the
    on-line estimator (tiny limits) has no stop reason: call it ITERATION_LIMIT."""
    r = run_positioning(volume, cfg, sensor=sensor)
    if r.reason is None:
        r.reason = StopReason.ITERATION_LIMIT
    return r


def _run_dict(res: TaskResult, period: float) -> dict:
    e = np.asarray(res.final_pose_error, float)
    k = settle_iteration(res.pose_errors, e)
    return {"converged": bool(res.converged), "reason": res.reason.value, "iterations": int(res.iterations),
            "servo_time_s": res.iterations * period, "final_pose_error": [float(x) for x in e],
            "final_translation_mm": float(np.linalg.norm(e[:3])), "final_rotation_deg": float(np.linalg.norm(e[3:])),
            "final_visual_error": float(res.final_visual_error),
            "initial_visual_error": float(res.visual_errors[0]) if len(res.trace) else None,
            "settle_1mm_1deg_iteration": k, "settle_1mm_1deg_s": None if k is None else k * period,
            "mean_iteration_ms": float(res.mean_iteration_ms)}


def _track_dict(r: TrackingResult) -> dict:
    s = r.summary()
    keep = ("lost", "reason", "message", "tracked_time_s", "max_pose_error", "rms_pose_error",
            "max_translation_error_mm", "max_rotation_error_deg", "max_visual_error", "rms_visual_error",
            "mean_iteration_ms", "steady_max_translation_error_mm", "steady_max_pose_error",
            "steady_max_visual_error", "proportional_lag_estimate", "saturated_fraction", "lost_time_s",
            "kalman_rms_velocity_error", "min_correlation")
    out = {k: s.get(k) for k in keep}
    tr = r.tracking
    et = np.linalg.norm(tr[:, _TC["tx_mm"]:_TC["tx_mm"] + 3], axis=1) if len(tr) else np.zeros(1)
    out["rms_translation_error_mm"] = float(np.sqrt(np.mean(et ** 2)))
    return out


_COLORS = ("C0", "C1", "C2", "C3", "C4", "C5")


def _pose_panels(runs: list[tuple[str, np.ndarray, np.ndarray]], title_t="translation error (mm)",
                 title_r="rotation error θu (deg)", vlines=()):
    """Two panels (translation, rotation); one line style per run, one colour per axis."""
    styles = ("-", "--", ":", "-.")
    pt = {"title": title_t, "ylabel": "mm", "series": [], "vlines": list(vlines)}
    pr = {"title": title_r, "ylabel": "deg", "series": [], "vlines": list(vlines)}
    for j, (name, t, e) in enumerate(runs):
        st = styles[j % len(styles)]
        for i in range(3):
            pt["series"].append({"t": t, "y": e[:, i], "style": st, "color": _COLORS[i],
                                 "label": f"{_AXN[i]} {name}"})
            pr["series"].append({"t": t, "y": e[:, 3 + i], "style": st, "color": _COLORS[i],
                                 "label": f"θu{_AXN[3 + i][1]} {name}"})
    return [pt, pr]


def _row(experiment, quantity, paper, ours, status, note="") -> dict:
    if status not in R.STATUSES:
        raise ValueError(f"status {status!r} not in {R.STATUSES}")
    return {"experiment": experiment, "quantity": quantity, "paper": paper, "ours": ours,
            "status": status, "note": note}


def _sig(smoothing) -> str:
    """σ (m) or a coarse-to-fine schedule as text in mm: '4' or '8→4'."""
    return "→".join(f"{x * 1e3:g}" for x in np.atleast_1d(smoothing))


def _v6(e, nd=2) -> str:
    e = np.asarray(e, float)
    return (f"({e[0]:.{nd}f}, {e[1]:.{nd}f}, {e[2]:.{nd}f} mm, "
            f"{e[3]:.{nd}f}, {e[4]:.{nd}f}, {e[5]:.{nd}f}°)")


def _f2(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.2f}"


def _mm(x) -> str:
    s = _f2(x)
    return s if s == "–" else s + " mm"


def _fmt_time(k, period):
    return "not reached" if k is None else f"{k} it ({k * period:.1f} s)"
