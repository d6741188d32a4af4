"""Reproduce the paper's simulation section (Fig. 6–10) and its robotic experiments (§VI)
in simulation, with a report (``sonoservo reproduce``).

Experiments (:data:`EXPERIMENTS`; each is a function ``f(volume, setup, pool=None) -> dict``):

========  ==================================================================================
name      what
========  ==================================================================================
fig6ef    2-D probe, on-line gradient, λ = 1, from FIG6_START; the default pre-filter and
          σ = 0 (raw intensities, the paper's features)
fig6gj    motorized probe (α = 1.4°, 5 frames), weighted vs non-weighted filters
fig7      convergence domain (calibration error 5 mm / 5°, intensity noise variance 3, pose
          noise 3 mm / 1°), 2-D filters and 2-D on-line (:mod:`.domain`, on Dask)
fig8      matrix probe 80×60×41 from FIG8_START, and the single-plane methods from there
fig9      tracking the Fig. 9 sinusoid: λ = 1.5 and 10, L̂ current (on-line) and L_s*, with
          and without the Kalman feed-forward; Fig. 10 (gz of one pixel)
robot3d   §VI-B: force/vision positioning with the motorized probe on the Viper arm
exvivo    §VI-D: the ex-vivo-like tracking (8 s period), with and without the Kalman filter
effects   beyond the paper: each acquisition effect (gain drift, gain + TGC, shadow, contact
          loss, compression) with the robust options off and on (:mod:`.beyond`)
timing    beyond the paper: 100 ms image latency (tracking, positioning), 10 Hz images with
          20 % dropped (tracking), without and with the prediction (:mod:`.latency`)
far       beyond the paper: random starts within ±30 mm / ±30° per axis, the law alone and
          the global-to-local pipeline with a prior volume from a simulated sweep (:mod:`.far`)
========  ==================================================================================

The dict an experiment returns: ``name``, ``title``, ``figures`` (JSON-ready numbers),
``rows`` (the report table, :data:`~.report.ROW_KEYS`), ``plots`` ({label: path relative
to the output folder}), ``settings``, ``text`` (preformatted blocks), and — added by
:func:`run_experiment` — ``wall_s`` and ``cpu_s``.

Sensors (:class:`SensorPool`): the runs of a process share one sensor per (probe
geometry, feature configuration) and all sensors share the prefiltered volumes (one
3-D Gaussian per σ, about 1 s each on the default volume).

Execution (:func:`run_reproduce`): ``workers=0`` runs everything in this process, one
experiment after the other; otherwise a local Dask cluster of single-threaded worker
processes (:func:`~.common.local_cluster`) runs the experiments as tasks while the
Fig. 7 sweep sends its runs to the same cluster, so both cores stay busy.

Modules: :mod:`.common` (Setup, SensorPool, shared measurements and formatting),
:mod:`.fig6`, :mod:`.fig7`, :mod:`.fig8`, :mod:`.fig9` (one per figure), :mod:`.section6`
(robot3d, exvivo), :mod:`.beyond`, :mod:`.latency`, :mod:`.far`; this one selects and runs them. Their public names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import threading
import time
import traceback
import uuid
from pathlib import Path

import numpy as np

from sonoservo.imaging.volume import Volume
from sonoservo.studies import report as R
from sonoservo.studies.common import (  # noqa: F401 (re-exported)
    SensorPool,
    Setup,
    _row,
    directness,
    error_at_time,
    limit_numba_threads,
    settle_iteration,
)
from sonoservo.studies.beyond import effects  # noqa: F401 (re-exported)
from sonoservo.studies.far import far  # noqa: F401 (re-exported)
from sonoservo.studies.latency import timing  # noqa: F401 (re-exported)
from sonoservo.studies.fig6 import fig6ef, fig6gj  # noqa: F401 (re-exported)
from sonoservo.studies.fig7 import fig7  # noqa: F401 (re-exported)
from sonoservo.studies.fig8 import fig8  # noqa: F401 (re-exported)
from sonoservo.studies.fig9 import FIG9_VARIANTS_FULL, FIG9_VARIANTS_QUICK, fig9  # noqa: F401 (re-exported)
from sonoservo.studies.section6 import (  # noqa: F401 (re-exported)
    EXVIVO_MOTION,
    ROBOT3D_PAPER,
    ROBOT3D_START,
    exvivo,
    robot3d,
)


__all__ = [
    "ALIASES",
    "EXPERIMENTS",
    "EXVIVO_MOTION",
    "ROBOT3D_START",
    "SensorPool",
    "Setup",
    "directness",
    "error_at_time",
    "exvivo",
    "fig6ef",
    "fig6gj",
    "fig7",
    "fig8",
    "fig9",
    "robot3d",
    "run_experiment",
    "run_reproduce",
    "select_experiments",
    "settle_iteration",
]


# ----------------------------------------------------------------------------------------
# selection
# ----------------------------------------------------------------------------------------
#: group names accepted by ``--only`` besides the experiment names
ALIASES = {"fig6": ("fig6ef", "fig6gj"), "fig10": ("fig9",), "fig9-10": ("fig9",),
           "robot": ("robot3d", "exvivo"), "sec6": ("robot3d", "exvivo"),
           "beyond": ("effects", "timing", "far"), "all": None}


def select_experiments(only=None) -> list[str]:
    """The experiments named by ``only`` (a comma list or a sequence of names/aliases), in
    the canonical order; None or '' = all. Unknown names raise ValueError."""
    names = list(EXPERIMENTS)
    if only is None or (isinstance(only, str) and not only.strip()):
        return names
    items = [x.strip().lower() for x in (only.split(",") if isinstance(only, str) else only)]
    if "" in items:
        raise ValueError(f"--only {only!r}: an empty experiment name (two commas, or one at an end)")
    want = set()
    bad = []
    for x in items:
        if x in EXPERIMENTS:
            want.add(x)
        elif x in ALIASES:
            want.update(ALIASES[x] or names)
        else:
            bad.append(x)
    if bad:
        raise ValueError(f"--only: unknown experiment(s) {', '.join(repr(b) for b in bad)}; choose from "
                         f"{', '.join(names)} (or the groups {', '.join(ALIASES)})")
    if not want:
        raise ValueError("--only: no experiment named")
    return [n for n in names if n in want]


#: name → (function, one-line description)
EXPERIMENTS = {
    "fig6ef": (fig6ef, "Fig. 6 e–f: 2-D probe, on-line gradient, with and without the pre-filter"),
    "fig6gj": (fig6gj, "Fig. 6 g–j: motorized probe, weighted vs non-weighted filters"),
    "fig7": (fig7, "Fig. 7: convergence domain under noise and calibration error (Dask)"),
    "fig8": (fig8, "Fig. 8: matrix probe vs single-plane methods from a far start"),
    "fig9": (fig9, "Fig. 9–10: tracking a sinusoid, λ, L̂ vs L_s*, Kalman; gz of one pixel"),
    "robot3d": (robot3d, "§VI-B: force/vision positioning with the motorized probe on the arm"),
    "exvivo": (exvivo, "§VI-D: ex-vivo-like tracking with and without the Kalman filter"),
    "effects": (effects, "beyond the paper: acquisition effects (gain, TGC, shadow, contact loss, "
                         "compression), the law plain and robust"),
    "timing": (timing, "beyond the paper: image latency, low frame rate and dropped frames, without and "
                       "with prediction"),
    "far": (far, "beyond the paper: far starts (±30 mm / ±30° per axis), the law alone and the "
                 "global-to-local pipeline"),
}


# ----------------------------------------------------------------------------------------
# running
# ----------------------------------------------------------------------------------------
def run_experiment(name: str, volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """Run one experiment by name; adds ``wall_s`` and ``cpu_s`` (this thread's CPU time) to
    its dict. An exception is recorded (``error``, ``traceback``) instead of raised."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)}")
    fn, desc = EXPERIMENTS[name]
    t0, c0 = time.perf_counter(), time.thread_time()
    try:
        out = fn(volume, setup, pool=pool, log=log)
    except Exception as exc:  # noqa: BLE001 (recorded in the report; the other experiments go on)
        out = {"name": name, "title": desc, "error": f"{type(exc).__name__}: {exc}",
               "traceback": traceback.format_exc(), "rows": [_row(desc.split(":")[0], "experiment", "–", "–",
                                                                  "failed", f"{type(exc).__name__}: {exc}")],
               "plots": {}, "figures": {}}
    out["wall_s"] = time.perf_counter() - t0
    out["cpu_s"] = time.thread_time() - c0
    return out


_POOLS: dict = {}


def _pool_for(volume: Volume, key: str) -> SensorPool:
    """The process's pool for a volume (one volume at a time)."""
    p = _POOLS.get(key)
    if p is None or p.volume is not volume:
        _POOLS.clear()
        p = _POOLS[key] = SensorPool(volume)
    return p


def _worker_task(name: str, volume: Volume, setup: Setup, volume_key: str) -> dict:
    """A Dask task: one experiment in a worker (single-threaded numba, a per-worker pool)."""
    limit_numba_threads()

    def log(msg):
        print(msg, flush=True)

    return run_experiment(name, volume, setup, pool=_pool_for(volume, volume_key), log=log)


def _machine() -> dict:
    info = {"platform": platform.platform(), "python": sys.version.split()[0]}
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        info["cores_available"] = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        info["cores_available"] = os.cpu_count()
    try:
        with open("/proc/meminfo") as fh:
            kb = int(fh.readline().split()[1])
        info["memory_gib"] = round(kb / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    try:
        info["load_average_at_start"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        pass
    import numba

    from sonoservo import __version__

    info["numpy"] = np.__version__
    info["numba"] = numba.__version__
    info["sonoservo"] = __version__
    return info


class _Progress:
    """Counts the finished experiments and prints one line for each."""

    def __init__(self, total: int, echo):
        self.total = total
        self.done = 0
        self.echo = echo

    def __call__(self, name: str, r: dict) -> None:
        self.done += 1
        if r.get("error"):
            self.echo(f"[{self.done}/{self.total}] {name} FAILED after {r['wall_s']:.1f} s: {r['error']}")
        else:
            st = ", ".join(f"{x['status']}" for x in r.get("rows", []))
            self.echo(f"[{self.done}/{self.total}] {name} done in {r['wall_s']:.1f} s (CPU {r['cpu_s']:.1f} s): {st}")


def _run_in_process(names, volume: Volume, setup: Setup, results: dict, progress: _Progress, echo) -> int:
    """Every experiment in this process, one after the other, sharing one sensor pool; returns
    the number of workers (0)."""
    pool = SensorPool(volume)
    for name in names:
        echo(f"[{progress.done + 1}/{progress.total}] {name}: {EXPERIMENTS[name][1]} …")
        r = run_experiment(name, volume, setup, pool=pool, log=echo)
        results[name] = r
        progress(name, r)
    return 0


def _failed_task(name: str, exc: BaseException) -> dict:
    """The dict of an experiment whose task failed in Dask (a worker died, the task was cancelled)."""
    return {"name": name, "title": EXPERIMENTS[name][1], "error": f"{type(exc).__name__}: {exc}",
            "rows": [_row(EXPERIMENTS[name][1].split(":")[0], "experiment", "–", "–", "failed",
                          str(exc))], "plots": {}, "figures": {}, "wall_s": 0.0, "cpu_s": 0.0}


def _run_with_client(client, n_workers: int, names, volume: Volume, setup: Setup, results: dict,
                     progress: _Progress, echo) -> None:
    """The experiments other than Fig. 7 as Dask tasks on ``client``, while Fig. 7 runs here and
    sends its runs to the same cluster; waits for all of them."""
    from distributed import wait

    from sonoservo.studies import domain as D

    address = client.scheduler.address
    wsetup = dataclasses.replace(setup, scheduler=address)
    vkey = D.volume_fingerprint(volume)
    echo(f"  {n_workers} single-threaded worker(s) at {address}; experiments run as tasks")
    others = [n for n in names if n != "fig7"]
    futs = {}
    lock = threading.Lock()

    def collect(f):
        n = futs[f]
        try:
            r = f.result()
        except Exception as exc:  # noqa: BLE001 (a worker died or the task was cancelled)
            r = _failed_task(n, exc)
        with lock:
            results[n] = r
            progress(n, r)

    if others:
        [vfut] = client.scatter([volume], broadcast=True)
        tag = uuid.uuid4().hex[:8]
        for n in others:
            f = client.submit(_worker_task, n, vfut, wsetup, vkey, key=f"reproduce-{n}-{tag}", pure=False)
            futs[f] = n
        for f in futs:
            f.add_done_callback(collect)
    if "fig7" in names:
        echo(f"[…] fig7: {EXPERIMENTS['fig7'][1]} …")
        r = run_experiment("fig7", volume, wsetup, log=echo)
        with lock:
            results["fig7"] = r
            progress("fig7", r)
    if futs:
        wait(list(futs))
        deadline = time.monotonic() + 30.0  # the callbacks run in the client's thread
        while any(futs[f] not in results for f in futs) and time.monotonic() < deadline:
            time.sleep(0.05)
        for f, n in futs.items():
            if n not in results:
                collect(f)


def _run_on_cluster(names, volume: Volume, setup: Setup, results: dict, progress: _Progress, echo) -> int:
    """The experiments on ``setup.scheduler``, or on a local cluster of ``setup.workers``
    single-threaded processes (None: one per core); returns the number of workers."""
    from distributed import Client

    from sonoservo.studies.common import connect_scheduler, default_workers, local_cluster

    cluster = None
    if setup.scheduler is None:
        n_workers = setup.workers or default_workers()
        cluster = local_cluster(n_workers)
        client = Client(cluster)
    else:
        client = connect_scheduler(setup.scheduler, setup.scheduler_timeout)
        n_workers = len(client.nthreads())
    try:
        _run_with_client(client, n_workers, names, volume, setup, results, progress, echo)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return n_workers


def _results(names, results: dict, volume: Volume, setup: Setup, machine: dict, n_workers: int,
             wall: float) -> dict:
    """The results dict of :func:`run_reproduce` (adds the end load and the workers to ``machine``)."""
    try:
        machine["load_average_at_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        pass
    machine["workers"] = n_workers if n_workers else "in process"
    failed = [n for n in names if results[n].get("error")]
    return {"order": names, "experiments": {n: results[n] for n in names},
            "settings": {"quick": setup.quick, "volume_id": setup.volume_id, "volume_shape_zyx": list(volume.data.shape),
                         "volume_spacing_mm": [float(s) * 1e3 for s in volume.spacing],
                         "probes_overridden": sorted(setup.probes), "max_iter_cap": setup.max_iter,
                         "duration_cap_s": setup.duration},
            "machine": machine, "wall_s": wall, "failed": failed}


def run_reproduce(volume: Volume, setup: Setup, only=None, echo=print) -> dict:
    """Run the selected experiments, write ``out/results.json`` and ``out/report.md``; returns
    the results dict (``order``, ``experiments``, ``settings``, ``machine``, ``wall_s``,
    ``failed``).

    ``setup.workers == 0``: everything in this process, one after the other. Otherwise a
    local Dask cluster of ``setup.workers`` single-threaded processes (None: one per core)
    runs the experiments as tasks, and Fig. 7 sends its runs to the same cluster.
    """
    names = select_experiments(only)
    out = Path(setup.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = _machine()
    t0 = time.perf_counter()
    results: dict[str, dict] = {}
    progress = _Progress(len(names), echo)
    echo(f"reproduce ({'quick' if setup.quick else 'full'}): {', '.join(names)} → {out}")
    n_workers = setup.workers or 0
    try:
        if setup.workers == 0 and setup.scheduler is None:
            n_workers = _run_in_process(names, volume, setup, results, progress, echo)
        else:
            n_workers = _run_on_cluster(names, volume, setup, results, progress, echo)
    except KeyboardInterrupt:
        # SIGINT / SIGTERM: the report keeps the experiments that finished, the others say so
        for n in names:
            if n not in results:
                results[n] = _failed_task(n, KeyboardInterrupt("interrupted (SIGINT/SIGTERM) before it finished"))
        res = _results(names, results, volume, setup, machine, n_workers, time.perf_counter() - t0)
        res["interrupted"] = True
        R.write_results_json(out / "results.json", res)
        R.write_report(out, res)
        raise
    res = _results(names, results, volume, setup, machine, n_workers, time.perf_counter() - t0)
    R.write_results_json(out / "results.json", res)
    R.write_report(out, res)
    return res
