"""Convergence domain of the positioning task (paper Fig. 7, docs/MODEL.md §7), on Dask.

A grid of initial errors — translation magnitude t (mm) × rotation magnitude r (deg),
applied on *every* axis with random signs: e₀ = (±t, ±t, ±t mm, ±r, ±r, ±r deg) in the
desired probe frame — with ``trials`` runs per cell, under the chosen noise and
calibration error, for one probe and gradient method. Each run is classified and its
time to converge measured; rows go to ``DIR/domain.csv`` as runs finish, so a rerun of
the same study resumes where it stopped.

Determinism
    Every run is a :class:`RunSpec` whose random draws (the signs of e₀, the signs of
    the calibration error, the seed of the intensity and pose noises) come from
    ``numpy.random.default_rng([seed, round(1000·t), round(1000·r), trial])``: they
    depend on the *values* (t, r) of the cell, not on its place in the grid, so a grid
    can be extended later and the runs already made keep their meaning. Its key is
    ``t{t:g}-r{r:g}-{trial}`` (e.g. ``t5-r8-0``).

Calibration error (``calibration_signs``)
    ``"random"`` (default): ``base.calibration_error`` holds the per-axis magnitudes
    (the paper: 5 mm and 5°) and every run draws their signs from its key, so the map
    averages over the direction of the calibration error instead of depending on one
    arbitrary direction; ``"fixed"``: the 6-vector is used as given in every run.

Classification (thresholds ``converged_mm``, ``converged_deg``; default 1 mm, 1°)
    - *converged*: the final pose error has ‖t‖ ≤ converged_mm and ‖θu‖ ≤
      converged_deg (whatever stopped the run: with image noise the visual stop
      criterion may never fire and a run that sits at the desired pose until the
      iteration limit is converged), and the run did not stop on a failure;
    - *diverged*: the run stopped as diverged / ROI out of the volume / singular
      interaction matrix, or it ended farther than it started, on the normalised
      distance d = √((‖t‖/converged_mm)² + (‖θu‖/converged_deg)²);
    - *local_minimum*: otherwise (it stalled or ran out of iterations somewhere else);
    - *start_outside*: more of the start image's ROI than the run's ``max_outside`` (25 %) lies
      outside the volume (a start no probe on a patient has: a real volume's extent, a thin
      reconstructed sweep): nothing is run, and the run is left out of every rate (the table
      and summary.json count these starts apart).

Time to converge
    The first time (s, iteration × period) after which the pose error stays within the
    thresholds until the run ends; empty (NaN) for runs that did not converge.

Execution
    ``workers=0`` runs in this process (no Dask); otherwise a ``distributed.Client`` on
    ``scheduler`` (an existing cluster's address) or on a ``LocalCluster`` of ``workers``
    single-threaded worker processes (default: one per core) started with ``spawn``
    (numba's OpenMP layer forbids ``fork`` after a parallel kernel ran) and
    ``NUMBA_NUM_THREADS=OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=1``. The volume is sent to
    each worker once (``Client.scatter(..., broadcast=True)``) and every worker keeps one
    :class:`~sonoservo.features.sensor.Sensor` (its prefiltered volumes) for all its runs.

Start checks and failures
    Before any file is written: ``scheduler`` must answer within ``scheduler_timeout`` s
    (else :class:`SchedulerError`, a ValueError naming the address) and the desired ROI
    must lie inside the volume (:func:`check_desired_roi`). A call that fails before its
    first run is recorded removes the domain.json / domain.csv it created, so a rerun with
    other settings is not refused; once runs are recorded they stay (a rerun resumes). A
    domain.csv row with a bad value is a :class:`RowError` naming the file, the line and
    the field (fix or delete that line: its run is made again).

Files in DIR
    ``domain.json`` (the settings; a rerun with other study settings is refused — only
    the grid and the number of trials may change), ``domain.csv`` (one row per run,
    columns :data:`CSV_COLUMNS`), ``summary.json`` (per cell counts and mean time, the
    acceptance figures) and ``domain.png`` (the heat maps).

CSV columns
    key, t_mm, r_deg, trial; signs, calib_signs (6 characters '+'/'-', tx…rz);
    e0_* (initial error, mm / deg); outcome; reason (the StopReason value); iterations;
    time_to_converge_s (empty unless converged); ef_* (final error, mm / deg); wall_s
    (elapsed time of the run in its worker, the first run of a worker includes building
    its sensor); cpu_s (CPU time of the worker thread: the cost of the run on a machine
    shared with other work); stage_time_s, stage_compute_s, handover_mm, handover_deg,
    stage_kept (the global stage of :mod:`.domain_global`, empty without one).

Global-to-local
    ``global_stage="search"`` or ``"prior"`` (with the prior volume given to :func:`run_domain`)
    runs the far-start front end before the law in every run (docs/GLOBAL.md §3); the stage's
    simulated motion time is part of the time to converge.

Modules
    this one (settings, plan, classification, one run, execution, summary),
    :mod:`.domain_store` (the files in DIR, resume, settings check),
    :mod:`.domain_plot` (the text table and the heat maps), :mod:`.domain_global` (the
    global stage) and :mod:`.common` (the Dask cluster); their names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonoservo.imaging.volume import Volume
from sonoservo.se3 import pose_from_vector, vector_from_mm_deg
from sonoservo.servo.stops import StopReason
from sonoservo.sim.calibration import CalibrationError
from sonoservo.studies.common import (  # noqa: F401 (re-exported)
    DEFAULT_SCHEDULER_TIMEOUT,
    WORKER_ENV,
    limit_numba_threads,
    SchedulerError,
    connect_scheduler,
    default_workers,
    local_cluster,
)
from sonoservo.studies.domain_global import GLOBAL_STAGES, check_global_stage, empty_stage_row, run_stage
from sonoservo.studies.domain_plot import ACCEPTANCE_REGIONS, format_table, plot_domain, summarize  # noqa: F401
from sonoservo.studies.domain_store import (  # noqa: F401 (re-exported)
    _AX,
    CSV_COLUMNS,
    OUTCOMES,
    DomainStore,
    RowError,
    SettingsMismatch,
    volume_fingerprint,
)
from sonoservo.tasks.positioning import PositioningConfig, TaskResult, run_positioning, start_image_pose
from sonoservo.tasks.results import json_default, write_json


__all__ = ["ACCEPTANCE_REGIONS", "CSV_COLUMNS", "DEFAULT_SCHEDULER_TIMEOUT", "FAILURE_REASONS", "OUTCOMES",
           "WORKER_ENV", "DomainSettings", "DomainStore", "RowError", "RunSpec", "SchedulerError", "SettingsMismatch",
           "check_desired_roi", "classify", "connect_scheduler", "default_workers", "format_table", "local_cluster", "make_spec", "plan", "plot_domain", "pose_distance", "run_config", "run_domain",
           "run_key", "run_one", "summarize", "time_to_converge", "volume_fingerprint"]

#: stop reasons that make a run "diverged" whatever its final error
FAILURE_REASONS = frozenset({StopReason.DIVERGED, StopReason.ROI_OUT_OF_VOLUME, StopReason.SINGULAR})

# ----------------------------------------------------------------------------------------
# settings and planning
# ----------------------------------------------------------------------------------------
def _values(name, vals, lo, hi):
    v = tuple(float(x) for x in np.atleast_1d(np.asarray(vals, float)))
    if not v:
        raise ValueError(f"{name}: at least one value is needed")
    for x in v:
        if not (np.isfinite(x) and lo <= x < hi):
            raise ValueError(f"{name}: {x:g} is out of range [{lo:g}, {hi:g})")
    if len({round(x * 1000) for x in v}) != len(v):
        raise ValueError(f"{name}: duplicate values (to 0.001) in {v}")
    return v


@dataclass
class DomainSettings:
    """A convergence-domain study.

    base : the positioning task (probe, features, control, stop, period, desired pose,
        noises, calibration error in SI); its ``initial_error`` and ``seed`` are replaced
        per run. With ``calibration_signs="random"`` ``base.calibration_error`` gives the
        per-axis magnitudes (m, rad) and each run draws the signs.
    translations_mm, rotations_deg : the grid of per-axis magnitudes (mm, deg ≥ 0).
    trials : runs per cell (≥ 1). seed : seed of all the per-run draws.
    converged_mm, converged_deg : thresholds on ‖t‖ (mm) and ‖θu‖ (deg) of the final
        pose error that make a run converged.
    global_stage : "none" (the intensity law alone), "search" (the bounded search first) or
        "prior" (registration in a prior volume first; :mod:`.domain_global`): the
        global-to-local pipeline. prior_id : the prior volume's content fingerprint (stage
        "prior"; a resume checks it). global_box : (m, rad) the safety box of the stage's
        move (:class:`~sonoservo.tasks.global_stage.GlobalConfig`), None: its default.
    """

    base: PositioningConfig = field(default_factory=PositioningConfig)
    translations_mm: tuple = (1.0, 3.0, 5.0, 7.0, 9.0, 11.0)
    rotations_deg: tuple = (2.0, 6.0, 10.0, 14.0, 18.0, 22.0)
    trials: int = 5
    seed: int = 0
    calibration_signs: str = "random"
    converged_mm: float = 1.0
    converged_deg: float = 1.0
    global_stage: str = "none"
    prior_id: str = ""
    global_box: tuple | None = None

    def __post_init__(self):
        if not isinstance(self.base, PositioningConfig):
            raise TypeError(f"base must be a PositioningConfig, got {type(self.base).__name__}")
        self.translations_mm = _values("translations_mm", self.translations_mm, 0.0, 1e3)
        # ‖θu‖ = r·√3 must stay below 180°
        self.rotations_deg = _values("rotations_deg", self.rotations_deg, 0.0, 180.0 / math.sqrt(3))
        if int(self.trials) != self.trials or self.trials < 1:
            raise ValueError(f"trials must be an integer ≥ 1, got {self.trials}")
        self.trials = int(self.trials)
        if self.calibration_signs not in ("random", "fixed"):
            raise ValueError(f"calibration_signs must be 'random' or 'fixed', got {self.calibration_signs!r}")
        for name in ("converged_mm", "converged_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        self.seed = int(self.seed)
        if self.global_stage not in GLOBAL_STAGES:
            raise ValueError(f"global_stage must be one of {', '.join(GLOBAL_STAGES)}, got {self.global_stage!r}")
        if (self.global_stage == "prior") != bool(self.prior_id):
            raise ValueError("prior_id (the prior volume's fingerprint) is needed with global_stage 'prior' only")
        if self.global_box is not None:
            if self.global_stage == "none":
                raise ValueError("global_box bounds the global stage's move: it needs global_stage 'prior' or 'search'")
            b = np.asarray(self.global_box, float)
            if b.shape != (2,) or not np.all(np.isfinite(b)) or np.any(b <= 0):
                raise ValueError(f"global_box must be (m, rad) > 0, got {self.global_box!r}")
            self.global_box = (float(b[0]), float(b[1]))
        if self.global_stage != "none" and (self.base.probe != "2d" or self.base.robot != "free"):
            raise ValueError(f"global_stage {self.global_stage!r} needs the 2d probe and the free carrier, got "
                             f"probe {self.base.probe!r} and robot {self.base.robot!r}")

    def study_dict(self) -> dict:
        """The settings that must match to add runs to an existing study (JSON-ready)."""
        base = dataclasses.asdict(self.base)
        base.pop("initial_error")
        base.pop("seed")
        d = {"base": base, "seed": self.seed, "calibration_signs": self.calibration_signs,
             "converged_mm": self.converged_mm, "converged_deg": self.converged_deg}
        if self.global_stage != "none":   # (absent for the law alone: older studies resume)
            d["global_stage"], d["prior_id"] = self.global_stage, self.prior_id
            if self.global_box is not None:   # (absent for the default box: older studies resume)
                d["global_box"] = list(self.global_box)
        return json.loads(json.dumps(d, default=json_default))

    def to_dict(self) -> dict:
        """All settings, JSON-ready (domain.json)."""
        return {**self.study_dict(), "translations_mm": list(self.translations_mm),
                "rotations_deg": list(self.rotations_deg), "trials": self.trials}


@dataclass(frozen=True)
class RunSpec:
    """One run of the study: cell (t_mm, r_deg), trial, and its random draws.

    signs, calib_signs : 6 values ±1 (initial error, calibration error). seed : noise seed.
    """

    key: str
    t_mm: float
    r_deg: float
    trial: int
    signs: tuple
    calib_signs: tuple
    seed: int

    @property
    def initial_error_mm_deg(self) -> np.ndarray:
        """(6,) initial error (mm, deg) in the desired probe frame."""
        return np.asarray(self.signs, float) * np.array([self.t_mm] * 3 + [self.r_deg] * 3)

    @property
    def initial_error(self) -> np.ndarray:
        """(6,) initial error (t m, θu rad)."""
        e = self.initial_error_mm_deg
        return vector_from_mm_deg(e)


def run_key(t_mm: float, r_deg: float, trial: int) -> str:
    """The stable key of a run, e.g. ``t5-r8-0``."""
    return f"t{t_mm:g}-r{r_deg:g}-{int(trial)}"


def make_spec(seed: int, t_mm: float, r_deg: float, trial: int) -> RunSpec:
    """The run of cell (t_mm, r_deg), trial ``trial``; its draws depend on these values only."""
    rng = np.random.default_rng([int(seed), round(t_mm * 1000), round(r_deg * 1000), int(trial)])
    signs = tuple(int(s) for s in rng.choice([-1, 1], size=6))
    calib = CalibrationError.random_signs(rng)
    run_seed = int(rng.integers(2**62))
    return RunSpec(run_key(t_mm, r_deg, trial), float(t_mm), float(r_deg), int(trial), signs, calib, run_seed)


def plan(settings: DomainSettings) -> list[RunSpec]:
    """All runs of the study, cell by cell (translation outer, rotation inner, then trial)."""
    return [make_spec(settings.seed, t, r, k)
            for t in settings.translations_mm for r in settings.rotations_deg for k in range(settings.trials)]


def run_config(settings: DomainSettings, spec: RunSpec) -> PositioningConfig:
    """The positioning task of one run."""
    ce = np.asarray(settings.base.calibration_error, float)
    if settings.calibration_signs == "random":
        ce = np.abs(ce) * np.asarray(spec.calib_signs, float)
    return dataclasses.replace(settings.base, initial_error=tuple(float(x) for x in spec.initial_error),
                               seed=spec.seed, calibration_error=tuple(float(x) for x in ce))


# ----------------------------------------------------------------------------------------
# classification
# ----------------------------------------------------------------------------------------
def pose_distance(err_mm_deg, converged_mm: float, converged_deg: float) -> float:
    """√((‖t‖/converged_mm)² + (‖θu‖/converged_deg)²) of a (6,) error in mm and deg."""
    e = np.asarray(err_mm_deg, float)
    return float(math.hypot(np.linalg.norm(e[:3]) / converged_mm, np.linalg.norm(e[3:]) / converged_deg))


def _within(err, converged_mm, converged_deg) -> np.ndarray:
    e = np.atleast_2d(np.asarray(err, float))
    return (np.linalg.norm(e[:, :3], axis=1) <= converged_mm) & (np.linalg.norm(e[:, 3:6], axis=1) <= converged_deg)


def classify(reason, initial_mm_deg, final_mm_deg, converged_mm: float = 1.0, converged_deg: float = 1.0) -> str:
    """'converged', 'local_minimum' or 'diverged' (rules in the module docstring).

    reason : the run's StopReason (or its string value); errors (6,) in mm and deg.
    """
    reason = StopReason(reason)
    if reason in FAILURE_REASONS:
        return "diverged"
    if bool(_within(final_mm_deg, converged_mm, converged_deg)[0]):
        return "converged"
    if (pose_distance(final_mm_deg, converged_mm, converged_deg)
            > pose_distance(initial_mm_deg, converged_mm, converged_deg)):
        return "diverged"
    return "local_minimum"


def time_to_converge(times, errors, final_mm_deg, converged_mm: float = 1.0, converged_deg: float = 1.0) -> float:
    """First time (s) after which the pose error stays within the thresholds; NaN if it never does.

    times : (n,) s; errors : (n, 6) pose errors (mm, deg) at those times; final_mm_deg :
    (6,) the error at the end of the run (after the last step).
    """
    times = np.asarray(times, float)
    ok = _within(errors, converged_mm, converged_deg) if len(times) else np.zeros(0, bool)
    if not _within(final_mm_deg, converged_mm, converged_deg)[0]:
        return float("nan")
    bad = np.flatnonzero(~ok)
    i = 0 if bad.size == 0 else bad[-1] + 1
    if i >= len(times):  # only the final pose is within: one period after the last row
        return float(times[-1] + (times[1] - times[0] if len(times) > 1 else 0.0)) if len(times) else 0.0
    return float(times[i])


# ----------------------------------------------------------------------------------------
# one run (in a worker)
# ----------------------------------------------------------------------------------------
_local = threading.local()


def _sensor_for(volume: Volume, volume_id: str, cfg: PositioningConfig):
    """The worker thread's sensor for this volume and feature config (built once, ~1 s)."""
    key = (volume_id, cfg.probe, cfg.n_frames, repr(cfg.probe_model), repr(cfg.features), cfg.imaging,
           cfg.imaging_dynamic_range_db)
    cache = getattr(_local, "sensors", None)
    if cache is None:
        cache = _local.sensors = {}
    s = cache.get(key)
    if s is None:
        cache.clear()  # one volume / config at a time per worker
        s = cache[key] = cfg.make_sensor(volume)   # its probe, features and imaging effects
    return s


def run_one(spec: RunSpec, settings: DomainSettings, volume: Volume, volume_id: str, prior: Volume | None = None) -> dict:
    """Run one spec; returns its CSV row (dict over :data:`CSV_COLUMNS`).

    Reuses the calling thread's cached sensor for (volume_id, probe, features): give
    the same ``volume_id`` (e.g. :func:`volume_fingerprint`) only for the same content.
    ``prior``: the prior volume of ``settings.global_stage`` "prior" (:mod:`.domain_global`);
    the stage's motion time is part of the time to converge.
    """
    limit_numba_threads()
    t0 = time.perf_counter()
    c0 = time.thread_time()
    cfg = run_config(settings, spec)
    sensor = _sensor_for(volume, volume_id, cfg)
    e0 = spec.initial_error_mm_deg
    cm, cd = settings.converged_mm, settings.converged_deg
    if sensor.observe(start_image_pose(cfg), gradient=False).outside > cfg.stop.max_outside:
        # the start image is mostly outside the volume: no start a probe on a patient can have,
        # so neither the global stage nor the law is run, and the run is not counted (start_outside)
        outcome, reason, iterations, ttc, ef = "start_outside", StopReason.ROI_OUT_OF_VOLUME.value, 0, float("nan"), e0
        stage = empty_stage_row()
    else:
        cfg, stage = run_stage(volume, cfg, settings.global_stage, prior, settings.prior_id, settings.global_box)
        res: TaskResult = run_positioning(volume, cfg, sensor=sensor)
        ef = np.asarray(res.final_pose_error, float)
        outcome = classify(res.reason, e0, ef, cm, cd)
        reason, iterations = res.reason.value, int(res.iterations)
        ttc = (time_to_converge(res.time_s, res.pose_errors, ef, cm, cd)
               if outcome == "converged" else float("nan"))
        if settings.global_stage != "none" and np.isfinite(ttc):
            ttc += stage["stage_time_s"]
    row = {"key": spec.key, "t_mm": spec.t_mm, "r_deg": spec.r_deg, "trial": spec.trial,
           "signs": _sign_str(spec.signs), "calib_signs": _sign_str(spec.calib_signs)}
    row.update({f"e0_{a}": float(x) for a, x in zip(_AX, e0)})
    row.update({"outcome": outcome, "reason": reason, "iterations": iterations, "time_to_converge_s": ttc})
    row.update({f"ef_{a}": float(x) for a, x in zip(_AX, ef)})
    row.update(stage)
    row["wall_s"] = time.perf_counter() - t0
    row["cpu_s"] = time.thread_time() - c0
    return row


def _sign_str(signs) -> str:
    return "".join("+" if s > 0 else "-" for s in signs)


# ----------------------------------------------------------------------------------------
# execution
# ----------------------------------------------------------------------------------------
def _run_inprocess(todo, settings, volume, volume_id, on_row, prior=None):
    for spec in todo:
        on_row(run_one(spec, settings, volume, volume_id, prior))


def _run_dask(todo, settings, volume, volume_id, client, on_row, prior=None):
    from distributed import as_completed

    [vfut] = client.scatter([volume], broadcast=True)
    [sfut] = client.scatter([settings], broadcast=True)
    [pfut] = client.scatter([prior], broadcast=True) if prior is not None else [None]
    tag = uuid.uuid4().hex[:8]
    futs = [client.submit(run_one, spec, sfut, vfut, volume_id, pfut, key=f"domain-{spec.key}-{tag}", pure=False)
            for spec in todo]
    try:
        for fut in as_completed(futs):
            row = fut.result()
            fut.release()
            on_row(row)
    except BaseException:
        client.cancel(futs)
        raise
    finally:
        client.cancel([f for f in (vfut, sfut, pfut) if f is not None])


def check_desired_roi(settings: DomainSettings, volume: Volume, volume_id: str) -> None:
    """Refuse a study whose desired ROI is partly outside the volume, before any file or
    cluster: ValueError with the positioning task's message. Builds the sensor of the first
    run in this thread (kept for the runs made in this process, :func:`run_one`)."""
    spec = make_spec(settings.seed, settings.translations_mm[0], settings.rotations_deg[0], 0)
    cfg = run_config(settings, spec)
    sensor = _sensor_for(volume, volume_id, cfg)
    T_des = pose_from_vector(np.asarray(cfg.desired_pose, float))
    ob = sensor.observe(T_des, gradient=False)
    msg = sensor.desired_error(ob.outside, T_des)
    if msg:
        raise ValueError(msg)


def _start(scheduler, workers, timeout):
    """(client, cluster, n_workers) for a run on Dask: ``scheduler``'s (bounded wait) or a local cluster."""
    from distributed import Client

    if scheduler is not None:
        client = connect_scheduler(scheduler, timeout)
        return client, None, len(client.nthreads())
    n = workers or default_workers()
    cluster = local_cluster(n)
    return Client(cluster), cluster, n


def _forget_if_empty(store: DomainStore, had_json: bool, had_csv: bool) -> None:
    """Remove the files this call created when it wrote no run (a failed start must not leave
    a study that a rerun with other settings would be refused by)."""
    if not had_json:
        store.json.unlink(missing_ok=True)
    if not had_csv and store.csv.is_file() and len(store.csv.read_bytes().splitlines()) <= 1:
        store.csv.unlink()


def run_domain(settings: DomainSettings, volume: Volume, out, volume_id: str | None = None,
               scheduler: str | None = None, workers: int | None = None, progress: bool = True,
               plot: bool = True, echo=print, scheduler_timeout: float = DEFAULT_SCHEDULER_TIMEOUT,
               prior: Volume | None = None) -> dict:
    """Run (or resume) a study in ``out``; returns the summary (also DIR/summary.json).

    volume_id : a name for the volume in domain.json (its path, or ``phantom:default``);
    the content fingerprint is what a resume checks. scheduler : address of an existing
    Dask scheduler (connected within ``scheduler_timeout`` s, else :class:`SchedulerError`);
    else ``workers`` local processes (None → one per core; 0 → run in this process, no
    Dask). progress : a tqdm bar on stderr. echo : where the table is printed (None:
    nowhere). The scheduler and the desired ROI (:func:`check_desired_roi`) are checked
    before any file is written; a call that fails before its first run is recorded leaves
    no study files behind.
    """
    fp = volume_fingerprint(volume)
    vid = volume_id or volume.source
    client = cluster = None
    if scheduler is not None:
        client, cluster, n_workers = _start(scheduler, workers, scheduler_timeout)
    try:
        check_desired_roi(settings, volume, fp)
        return _run_study(settings, volume, Path(out), fp, vid, client, scheduler, workers, progress, plot, echo,
                          prior)
    finally:
        if client is not None:
            client.close()


def _run_study(settings, volume, out: Path, fp, vid, client, scheduler, workers, progress, plot, echo,
               prior=None) -> dict:
    from tqdm import tqdm

    store = DomainStore(out)
    had_json, had_csv = store.json.is_file(), store.csv.is_file()
    store.check_settings(settings, {"id": vid, "fingerprint": fp, "shape_zyx": list(volume.data.shape),
                                    "spacing_m": [float(s) for s in volume.spacing]})
    specs = plan(settings)
    try:
        rows = store.read()
    except ValueError:
        _forget_if_empty(store, had_json, True)
        raise
    done = {r["key"] for r in rows}
    todo = [s for s in specs if s.key not in done]
    n_done = len(specs) - len(todo)
    wanted = {s.key for s in specs}
    counts = {o: sum(1 for r in rows if r["key"] in wanted and r["outcome"] == o) for o in OUTCOMES}
    t0 = time.perf_counter()
    bar = tqdm(total=len(specs), initial=n_done, desc="domain", unit="run", disable=not progress, smoothing=0.1)
    app = store.open_append() if todo else None
    written = []

    def on_row(row):
        app.write(row)
        rows.append(row)
        written.append(row["key"])
        counts[row["outcome"]] = counts.get(row["outcome"], 0) + 1
        bar.set_postfix(conv=counts["converged"], local=counts["local_minimum"], div=counts["diverged"],
                        refresh=False)
        bar.update(1)

    n_workers = None
    try:
        if todo and client is None and workers == 0:
            n_workers = 0
            _run_inprocess(todo, settings, volume, fp, on_row, prior)
        elif todo:
            own, cluster, n_workers = (client, None, len(client.nthreads())) if client else _start(None, workers, 0)
            try:
                _run_dask(todo, settings, volume, fp, own, on_row, prior)
            finally:
                if client is None:
                    own.close()
                    cluster.close()
    except BaseException:
        if app is not None:
            app.close()
            app = None
        if not written:
            _forget_if_empty(store, had_json, had_csv)
        raise
    finally:
        bar.close()
        if app is not None:
            app.close()
    elapsed = time.perf_counter() - t0
    summary = summarize([r for r in rows if r["key"] in wanted], settings)
    summary["volume"] = {"id": vid, "fingerprint": fp, "intensity_map": getattr(volume, "intensity_map", None)}
    summary["this_call"] = {"runs": len(todo), "resumed_from": n_done, "wall_s": round(elapsed, 3),
                            "workers": n_workers, "scheduler": scheduler}
    write_json(Path(out, "summary.json"), summary)
    if plot:
        plot_domain(summary, Path(out) / "domain.png")
    if echo is not None:
        echo(format_table(summary))
    return summary
