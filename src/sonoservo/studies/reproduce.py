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
processes (:func:`~.domain.local_cluster`) runs the experiments as tasks while the
Fig. 7 sweep sends its runs to the same cluster, so both cores stay busy.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import sys
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonoservo.servo.laws import ControlConfig, StopConfig, difference_image
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.features.sensor import DEFAULT_SMOOTHING, FeatureConfig, Sensor
from sonoservo.servo.stops import StopReason
from sonoservo.tasks.positioning import (
    FIG6_START,
    FIG8_START,
    PositioningConfig,
    TaskResult,
    run_positioning,
)
from sonoservo.tasks.tracking import FIG9_MOTION, TrackingConfig, TrackingResult, run_tracking
from sonoservo.tasks.tracking import TRACE_COLUMNS as TRACK_COLUMNS
from sonoservo.imaging.volume import Volume
from sonoservo.studies import report as R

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

#: §VI-B initial error (mm, deg) of the force/vision positioning with the motorized probe
ROBOT3D_START = (9.9, -1.1, -13.9, -2.4, 5.8, -2.1)
#: §VI-B final error the paper reports after 15 s (mm, deg)
ROBOT3D_PAPER = (0.1, 0.2, 0.7, -0.1, -0.7, -0.1)
#: §VI-D disturbance: 8 s period, 12 and 15 mm on the horizontal axes (tx, tz), 10 mm vertical
#: (ty), 4° about the probe axis (y_p, the beam)
EXVIVO_MOTION = "sin:tx=12mm,ty=10mm,tz=15mm,ry=4deg,period=8s"

_AXN = ("tx", "ty", "tz", "rx", "ry", "rz")
_TC = {c: i for i, c in enumerate(TRACK_COLUMNS)}


# ----------------------------------------------------------------------------------------
# settings, sensors, selection
# ----------------------------------------------------------------------------------------
@dataclass
class Setup:
    """What every experiment needs besides the volume.

    out : output folder (each experiment writes under ``out/<name>/``).
    quick : the quick mode (smaller Fig. 7 grid, fewer tracking variants, shorter runs).
    probes : probe geometry per kind ('2d', 'motorized', 'matrix') replacing the paper's
        (tests use small probes on the small phantom); Fig. 7 always uses the default
        geometry (the domain study has no probe option).
    max_iter : a cap on the iterations of every positioning run (None: the mode's).
    duration : a cap on the duration (s) of every tracking run (None: the mode's).
    grid : Fig. 7 ((translations mm), (rotations deg), trials) instead of the mode's.
    workers : Dask workers for Fig. 7 (None: one per core, 0: in this process).
    scheduler : address of a Dask scheduler for Fig. 7 (set by :func:`run_reproduce`).
    volume_id : the volume's name in the Fig. 7 study (its path, or ``phantom:default``).
    progress : show the Fig. 7 progress bar.
    """

    out: Path = Path("out/reproduce")
    quick: bool = False
    probes: dict = field(default_factory=dict)
    max_iter: int | None = None
    duration: float | None = None
    grid: tuple | None = None
    workers: int | None = None
    scheduler: str | None = None
    volume_id: str = "phantom:default"
    progress: bool = False

    def __post_init__(self):
        self.out = Path(self.out)
        for k in self.probes:
            if k not in ("2d", "motorized", "matrix"):
                raise ValueError(f"probes: unknown probe kind {k!r} (expected 2d, motorized, matrix)")
        if self.max_iter is not None and (int(self.max_iter) != self.max_iter or self.max_iter < 1):
            raise ValueError(f"max_iter must be an integer ≥ 1, got {self.max_iter}")
        if self.duration is not None and not (np.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration must be > 0 s, got {self.duration}")
        if self.workers is not None and self.workers < 0:
            raise ValueError(f"workers must be ≥ 0, got {self.workers}")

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

    def get(self, probe, features: FeatureConfig, fresh: bool = False) -> Sensor:
        """The sensor for ``probe`` and ``features``; ``fresh`` builds a new one (still sharing
        the prefiltered volumes), for runs that change the sensor (the ROI shift of force
        control)."""
        key = (type(probe).__name__, repr(probe), repr(features))
        if fresh or key not in self._sensors:
            s = Sensor(self.volume, probe, features, volumes=self.volumes)
            if fresh:
                return s
            self._sensors[key] = s
        return self._sensors[key]


_POOLS: dict = {}


def _pool_for(volume: Volume, key: str) -> SensorPool:
    """The process's pool for a volume (one volume at a time)."""
    p = _POOLS.get(key)
    if p is None or p.volume is not volume:
        _POOLS.clear()
        p = _POOLS[key] = SensorPool(volume)
    return p


#: group names accepted by ``--only`` besides the experiment names
ALIASES = {"fig6": ("fig6ef", "fig6gj"), "fig10": ("fig9",), "fig9-10": ("fig9",),
           "robot": ("robot3d", "exvivo"), "sec6": ("robot3d", "exvivo"), "all": None}


def select_experiments(only=None) -> list[str]:
    """The experiments named by ``only`` (a comma list or a sequence of names/aliases), in
    the canonical order; None or '' = all. Unknown names raise ValueError."""
    names = list(EXPERIMENTS)
    if only is None or (isinstance(only, str) and not only.strip()):
        return names
    items = [x.strip().lower() for x in (only.split(",") if isinstance(only, str) else only)]
    items = [x for x in items if x]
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


def _sign_patterns(n: int) -> list[np.ndarray]:
    """``n`` of the 64 sign patterns of a 6-vector (±1 per axis), in a fixed
    shuffled order (seed 0), so that a small n still mixes the axes."""
    allp = np.array([[1.0 if (i >> b) & 1 == 0 else -1.0 for b in range(6)] for i in range(64)])
    order = np.random.default_rng(0).permutation(64)
    return [allp[i] for i in order[:max(1, min(int(n), 64))]]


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


def _sig(smoothing) -> str:
    """σ (m) or a coarse-to-fine schedule as text in mm: '4' or '8→4'."""
    return "→".join(f"{x * 1e3:g}" for x in np.atleast_1d(smoothing))


def _v6(e, nd=2) -> str:
    e = np.asarray(e, float)
    return (f"({e[0]:.{nd}f}, {e[1]:.{nd}f}, {e[2]:.{nd}f} mm, "
            f"{e[3]:.{nd}f}, {e[4]:.{nd}f}, {e[5]:.{nd}f}°)")


def _positioning(volume, cfg, sensor) -> TaskResult:
    """run_positioning; a run cut by its iteration limit inside the open-loop start of the
    on-line estimator (tiny limits) has no stop reason: call it ITERATION_LIMIT."""
    r = run_positioning(volume, cfg, sensor=sensor)
    if r.reason is None:
        r.reason = StopReason.ITERATION_LIMIT
    return r


def _run_dict(res: TaskResult, period: float) -> dict:
    e = np.asarray(res.final_pose_error, float)
    k = settle_iteration(res.trace[:, 4:10], e)
    return {"converged": bool(res.converged), "reason": res.reason.value, "iterations": int(res.iterations),
            "servo_time_s": res.iterations * period, "final_pose_error": [float(x) for x in e],
            "final_translation_mm": float(np.linalg.norm(e[:3])), "final_rotation_deg": float(np.linalg.norm(e[3:])),
            "final_visual_error": float(res.final_visual_error),
            "initial_visual_error": float(res.trace[0, 2]) if len(res.trace) else None,
            "settle_1mm_1deg_iteration": k, "settle_1mm_1deg_s": None if k is None else k * period,
            "mean_iteration_ms": float(res.mean_iteration_ms)}


def _time_series(res: TaskResult, period: float):
    return res.trace[:, 1], res.trace[:, 2], res.trace[:, 4:10]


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


def _f2(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.2f}"


def _mm(x) -> str:
    s = _f2(x)
    return s if s == "–" else s + " mm"


def _fmt_time(k, period):
    return "not reached" if k is None else f"{k} it ({k * period:.1f} s)"


# ----------------------------------------------------------------------------------------
# Fig. 6 e–f
# ----------------------------------------------------------------------------------------
def fig6ef(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """2-D probe, on-line gradient (5 open-loop iterations), λ = 1, from FIG6_START, with
    the default pre-filter and with σ = 0 (raw intensities)."""
    pool = pool or SensorPool(volume)
    d = setup.folder("fig6ef")
    period = 0.04
    sig_default = FeatureConfig().smoothing
    probe = setup.probe("2d")
    runs = {}
    res = {}
    for label, sig in (("default", sig_default), ("raw", (0.0,))):
        fc = FeatureConfig(gradient="online", smoothing=sig)
        cfg = PositioningConfig.from_mm_deg(FIG6_START, probe="2d", features=fc, control=ControlConfig(gain=1.0),
                                            stop=StopConfig(max_iter=setup.iters(2000, 1000)), period=period)
        r = _positioning(volume, cfg, sensor=pool.get(probe, fc))
        res[label] = r
        runs[label] = {"smoothing_mm": [x * 1e3 for x in sig], **_run_dict(r, period)}
        log(f"  fig6ef σ = {_sig(sig)} mm: {r.reason.value} after {r.iterations} iterations, final {_v6(r.final_pose_error, 3)}")
    rd, rr = res["default"], res["raw"]
    panels = [{"title": "visual error C", "ylabel": "grey levels", "logy": True,
               "series": [{"t": rd.trace[:, 1], "y": np.maximum(rd.trace[:, 2], 1e-3),
                           "label": f"σ = {_sig(sig_default)} mm"},
                          {"t": rr.trace[:, 1], "y": np.maximum(rr.trace[:, 2], 1e-3), "label": "σ = 0 (raw)"}]}]
    panels += _pose_panels([(f"σ={_sig(sig_default)}", rd.trace[:, 1], rd.trace[:, 4:10])])
    panels += _pose_panels([("σ=0", rr.trace[:, 1], rr.trace[:, 4:10])],
                           title_t="translation error, σ = 0 (mm)", title_r="rotation error, σ = 0 (deg)")
    p1 = R.plot_panels(d / "fig6ef_errors.png", panels[:3], title="Fig. 6 e–f: 2-D probe, on-line gradient, λ = 1")
    p2 = R.plot_panels(d / "fig6ef_raw_pose_error.png", panels[3:], title="the same with raw intensities (σ = 0)")
    from sonoservo.tasks import plots

    p3 = plots.save_difference(difference_image(rd.final_roi, rd.desired_roi), d / "difference_final.png",
                               "final difference image")
    e = np.asarray(rd.final_pose_error)
    ok = rd.converged and np.all(np.abs(e) < 0.1)
    rows = [
        _row("Fig. 6 e–f", f"final error, on-line gradient, σ = {_sig(sig_default)} mm",
             "converges; < 0.1 mm and 0.1° on every axis",
             f"{rd.reason.value} in {rd.iterations} it ({rd.iterations * period:.1f} s); {_v6(e, 3)}",
             "matches" if ok else "MISSES",
             "with our Gaussian pre-filter (SPEC §6.5), not the paper's raw intensities"),
    ]
    er = np.asarray(rr.final_pose_error)
    okr = rr.converged and np.all(np.abs(er) < 0.1)
    rows.append(_row("Fig. 6 e–f", "same, raw intensities (σ = 0, the paper's features)",
                     "converges; < 0.1 mm and 0.1°",
                     f"{rr.reason.value} after {rr.iterations} it; {_v6(er, 2)}",
                     "matches" if okr else "MISSES",
                     "" if okr else "on our phantom's speckle the raw-intensity gradient is dominated by "
                                    "pixel-scale speckle: a local minimum (what the pre-filter fixes)"))
    return {"name": "fig6ef", "title": "Fig. 6 e–f — 2-D probe, on-line gradient estimation",
            "figures": {"runs": runs, "initial_error_mm_deg": list(FIG6_START)},
            "rows": rows,
            "plots": {"visual and pose error": setup.rel(p1), "pose error with σ = 0": setup.rel(p2),
                      "final difference image": setup.rel(p3)},
            "settings": {"probe": f"2d {probe.width}×{probe.height}, ROI {probe.roi_size[0]}×{probe.roi_size[1]}",
                         "gain": 1.0, "period_s": period, "n_init": FeatureConfig().n_init,
                         "init_return": FeatureConfig().init_return,
                         "initial_error_mm_deg": FIG6_START, "max_iter": setup.iters(2000, 1000),
                         "smoothing_mm": ([x * 1e3 for x in sig_default], 0.0)}}


# ----------------------------------------------------------------------------------------
# Fig. 6 g–j
# ----------------------------------------------------------------------------------------
def fig6gj(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """Motorized probe, α = 1.4°, 5 frames (5×5×5 filters), weighted vs non-weighted, λ = 1,
    from FIG6_START: time to stay within 1 mm and 1° on every axis, final errors, directness."""
    pool = pool or SensorPool(volume)
    d = setup.folder("fig6gj")
    period = 0.04
    probe = setup.probe("motorized", n_frames=5, alpha=np.deg2rad(1.4))
    res, runs = {}, {}
    for g in ("weighted", "unweighted"):
        fc = FeatureConfig(gradient=g)
        cfg = PositioningConfig.from_mm_deg(FIG6_START, probe="motorized", features=fc, n_frames=5,
                                            control=ControlConfig(gain=1.0),
                                            stop=StopConfig(max_iter=setup.iters(2000, 1000)), period=period)
        r = _positioning(volume, cfg, sensor=pool.get(probe, fc))
        res[g] = r
        dt_, dr_ = directness(r.trace[:, 4:10], r.final_pose_error)
        runs[g] = {**_run_dict(r, period), "directness_translation": dt_, "directness_rotation": dr_}
        log(f"  fig6gj {g}: {r.reason.value} after {r.iterations} iterations, within 1 mm/1° from "
            f"{_fmt_time(runs[g]['settle_1mm_1deg_iteration'], period)}")
    rw, ru = res["weighted"], res["unweighted"]
    # one start is one sample: the same magnitudes with every sign pattern (64; quick: 8)
    patterns = _sign_patterns(8 if setup.quick else 64)
    mags = np.abs(np.asarray(FIG6_START, float))
    settle = {"weighted": [], "unweighted": []}
    for sg in patterns:
        for g in ("weighted", "unweighted"):
            if np.array_equal(mags * sg, FIG6_START):   # the paper's start: already run above
                k = runs[g]["settle_1mm_1deg_iteration"]
                settle[g].append(np.nan if k is None else float(k))
                continue
            fc = FeatureConfig(gradient=g)
            cfg = PositioningConfig.from_mm_deg(tuple(mags * sg), probe="motorized", features=fc, n_frames=5,
                                                control=ControlConfig(gain=1.0),
                                                stop=StopConfig(max_iter=setup.iters(2000, 1000)), period=period)
            r = _positioning(volume, cfg, sensor=pool.get(probe, fc))
            k = settle_iteration(r.trace[:, 4:10], r.final_pose_error)
            settle[g].append(np.nan if k is None else float(k))
    kws, kus = np.array(settle["weighted"]), np.array(settle["unweighted"])
    ok_both = np.isfinite(kws) & np.isfinite(kus)
    signs_stats = {
        "patterns": len(patterns), "weighted_settle_iterations": settle["weighted"],
        "unweighted_settle_iterations": settle["unweighted"],
        "weighted_within_1mm_1deg": int(np.isfinite(kws).sum()), "unweighted_within_1mm_1deg": int(np.isfinite(kus).sum()),
        "weighted_mean": float(np.mean(kws[ok_both])) if ok_both.any() else None,
        "unweighted_mean": float(np.mean(kus[ok_both])) if ok_both.any() else None,
        "weighted_faster_in": int(np.sum(kws[ok_both] < kus[ok_both])),
    }
    f1 = lambda x: "–" if x is None else f"{x:.1f}"  # noqa: E731
    log(f"  fig6gj over {len(patterns)} sign patterns: within 1 mm/1° after {f1(signs_stats['weighted_mean'])} "
        f"(weighted) vs {f1(signs_stats['unweighted_mean'])} (non-weighted) iterations on average; weighted "
        f"faster in {signs_stats['weighted_faster_in']}/{int(ok_both.sum())}")
    panels = [{"title": "visual error C", "ylabel": "grey levels", "logy": True,
               "series": [{"t": rw.trace[:, 1], "y": np.maximum(rw.trace[:, 2], 1e-3), "label": "weighted"},
                          {"t": ru.trace[:, 1], "y": np.maximum(ru.trace[:, 2], 1e-3), "label": "non-weighted",
                           "style": "--"}]}]
    panels += _pose_panels([("weighted", rw.trace[:, 1], rw.trace[:, 4:10]),
                            ("non-weighted", ru.trace[:, 1], ru.trace[:, 4:10])])
    p1 = R.plot_panels(d / "fig6gj_combined.png", panels,
                       title="Fig. 6 g–j: motorized probe (α = 1.4°, 5 frames), weighted (solid) vs "
                             "non-weighted (dashed)")
    kw, ku = runs["weighted"]["settle_1mm_1deg_iteration"], runs["unweighted"]["settle_1mm_1deg_iteration"]
    both = rw.converged and ru.converged
    faster = kw is not None and (ku is None or kw <= ku)
    more_direct = (runs["weighted"]["directness_translation"] >= runs["unweighted"]["directness_translation"])
    st = "matches" if (both and faster and more_direct) else ("partly" if both else "MISSES")
    note = []
    if both and not faster:
        note.append("the non-weighted filters were not slower on our phantom")
    if both and not more_direct:
        note.append("the weighted path was not more direct")
    rows = [
        _row("Fig. 6 g–j", "weighted vs non-weighted: both converge, weighted faster and more direct",
             "both converge; weighted faster, more direct",
             f"weighted {rw.reason.value}, within 1 mm/1° from {_fmt_time(kw, period)}, directness "
             f"{runs['weighted']['directness_translation']:.2f}; non-weighted {ru.reason.value}, "
             f"{_fmt_time(ku, period)}, directness {runs['unweighted']['directness_translation']:.2f}",
             st, "; ".join(note) or "directness = straight distance / path length of the translation error"),
        _row("Fig. 6 g–j", f"the same magnitudes with {len(patterns)} sign patterns: mean iterations to stay "
                           f"within 1 mm/1°", "weighted faster",
             f"weighted {f1(signs_stats['weighted_mean'])}, non-weighted {f1(signs_stats['unweighted_mean'])}; "
             f"weighted faster in {signs_stats['weighted_faster_in']}/{int(ok_both.sum())} (both within 1 mm/1° "
             f"in {int(ok_both.sum())}/{len(patterns)})",
             "matches" if (ok_both.any() and signs_stats["weighted_mean"] < signs_stats["unweighted_mean"]) else "MISSES",
             "one start is one sample of a noisy comparison; non-weighted step = the centre-row distance "
             "ρ_c·tan α, the most favourable constant (FeatureConfig.unweighted_step)"),
        _row("Fig. 6 g–j", "final error (weighted / non-weighted)", "desired pose reached in both cases",
             f"{_v6(rw.final_pose_error, 3)} / {_v6(ru.final_pose_error, 3)}",
             "matches" if both else "MISSES"),
    ]
    return {"name": "fig6gj", "title": "Fig. 6 g–j — motorized 3-D probe, weighted vs non-weighted filters",
            "figures": {"runs": runs, "sign_patterns": signs_stats}, "rows": rows,
            "plots": {"visual and pose error": setup.rel(p1)},
            "settings": {"probe": f"motorized {probe.width}×{probe.height}, ROI {probe.roi_size[0]}×"
                                  f"{probe.roi_size[1]}, α = 1.4°, 5 frames",
                         "gain": 1.0, "period_s": period, "smoothing_mm": [x * 1e3 for x in FeatureConfig().smoothing],
                         "initial_error_mm_deg": FIG6_START, "max_iter": setup.iters(2000, 1000)}}


# ----------------------------------------------------------------------------------------
# Fig. 7
# ----------------------------------------------------------------------------------------
def _fig7_grid(setup: Setup):
    if setup.grid is not None:
        t, r, n = setup.grid
        return tuple(t), tuple(r), int(n)
    if setup.quick:
        return (1.0, 5.0, 10.0), (2.0, 8.0, 14.0), 2
    return (1.0, 3.0, 5.0, 7.0, 9.0, 11.0), (2.0, 6.0, 10.0, 14.0, 18.0, 22.0), 3


def fig7(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """The convergence-domain sweep (:mod:`.domain`) for the 2-D filters and the 2-D on-line
    gradient, with calibration error 5 mm / 5° (random signs), intensity noise variance 3 and
    pose noise 3 mm / 1°, λ = 1. Runs on ``setup.scheduler`` / ``setup.workers``."""
    from sonoservo.studies import domain as D

    ts, rs, trials = _fig7_grid(setup)
    period = 0.04
    max_iter = setup.iters(1000)
    cal = tuple([5e-3] * 3 + [float(np.deg2rad(5.0))] * 3)
    sums = {}
    plots_ = {}
    texts = []
    for g in ("filters", "online"):
        base = PositioningConfig(probe="2d", features=FeatureConfig(gradient=g), control=ControlConfig(gain=1.0),
                                 stop=StopConfig(max_iter=max_iter), period=period, intensity_noise=3.0,
                                 pose_noise=(3e-3, float(np.deg2rad(1.0))), calibration_error=cal)
        st = D.DomainSettings(base=base, translations_mm=ts, rotations_deg=rs, trials=trials, seed=0)
        out = setup.folder(f"fig7/{g}")
        s = D.run_domain(st, volume, out, volume_id=setup.volume_id, scheduler=setup.scheduler,
                         workers=setup.workers, progress=setup.progress, plot=True, echo=None)
        sums[g] = s
        plots_[f"domain, {g} gradient"] = setup.rel(out / "domain.png")
        texts.append(D.format_table(s))
        log(f"  fig7 {g}: {s['converged']}/{s['runs']} converged ({s['this_call']['runs']} run now, "
            f"{s['this_call']['wall_s']:.0f} s)")

    def frac(s, region):
        a = s["acceptance"].get(region)
        return None if a is None else a["fraction"]

    def beyond(s, tm, rm):
        cs = [c for c in s["cells"] if (c["t_mm"] > tm + 1e-9 or c["r_deg"] > rm + 1e-9) and c["n"]]
        n = sum(c["n"] for c in cs)
        return (sum(c["converged"] for c in cs) / n if n else None), n

    def max_time(s):
        v = [c["max_time_s"] for c in s["cells"] if c["max_time_s"] is not None]
        return max(v) if v else None

    fF = frac(sums["filters"], "up_to_10mm_14deg")
    fO = frac(sums["online"], "up_to_5mm_8deg")
    bF, nbF = beyond(sums["filters"], 10, 14)
    bO, nbO = beyond(sums["online"], 5, 8)
    pct = lambda x: "n/a" if x is None else f"{100 * x:.0f} %"
    nF = sums["filters"]["acceptance"]["up_to_10mm_14deg"]["n"]
    nO = sums["online"]["acceptance"]["up_to_5mm_8deg"]["n"]
    rows = [
        _row("Fig. 7", "derivative filters: converged within 10 mm / 14° per axis",
             "no divergence up to about 10 mm and 14°",
             f"{pct(fF)} of {nF} runs; " + (f"beyond: {pct(bF)} of {nbF}" if nbF else "no cell beyond in this grid"),
             "matches" if (fF is not None and fF >= 0.9) else ("partly" if fF and fF >= 0.5 else "MISSES"),
             "noise + calibration error as the paper; converged = final ‖t‖ ≤ 1 mm and ‖θu‖ ≤ 1°"),
        _row("Fig. 7", "derivative filters: longest time to converge", "up to about 25 s",
             "n/a" if max_time(sums["filters"]) is None else f"{max_time(sums['filters']):.1f} s",
             "info", f"runs limited to {max_iter * period:.0f} s"),
        _row("Fig. 7", "on-line estimation: converged within 5 mm / 8° per axis",
             "local minima regularly once past 5 mm and 8°",
             f"{pct(fO)} of {nO} runs; " + (f"beyond: {pct(bO)} of {nbO}" if nbO else "no cell beyond in this grid"),
             ("matches" if (fO is not None and fO >= 0.9 and (bO is None or bO < fO)) else
              "partly" if (fO is not None and fO >= 0.5) else "MISSES"),
             "the paper's claim: converges within, local minima beyond"),
    ]
    return {"name": "fig7", "title": "Fig. 7 — convergence domain under calibration error and noise",
            "figures": {g: {k: v for k, v in s.items()} for g, s in sums.items()},
            "rows": rows, "plots": plots_, "text": texts,
            "workers_cpu_s": sum((s.get("mean_cpu_s_per_run") or 0.0) * s["runs"] for s in sums.values()),
            "settings": {"translations_mm": ts, "rotations_deg": rs, "trials": trials, "gain": 1.0,
                         "calibration_error_mm_deg": "5, 5 (random signs per run)",
                         "intensity_noise_variance": 3.0, "pose_noise_mm_deg": (3.0, 1.0),
                         "max_iter": max_iter, "workers": setup.workers if setup.scheduler is None else "cluster",
                         "probe": "2d default (250×250, ROI 100×150)"}}


# ----------------------------------------------------------------------------------------
# Fig. 8
# ----------------------------------------------------------------------------------------
def fig8(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """Matrix probe (80×60×41 voxels, 3-D Sobel) from FIG8_START, and the single-plane methods
    (2-D filters, 2-D on-line) from the same start, λ = 1."""
    pool = pool or SensorPool(volume)
    d = setup.folder("fig8")
    period = 0.04
    cases = (("matrix", "matrix", "filters"), ("2-D filters", "2d", "filters"), ("2-D on-line", "2d", "online"))
    res, runs = {}, {}
    for label, kind, g in cases:
        fc = FeatureConfig(gradient=g)
        probe = setup.probe(kind)
        cfg = PositioningConfig.from_mm_deg(FIG8_START, probe=kind, features=fc, control=ControlConfig(gain=1.0),
                                            stop=StopConfig(max_iter=setup.iters(2000, 1000)), period=period)
        r = _positioning(volume, cfg, sensor=pool.get(probe, fc))
        res[label] = r
        runs[label] = _run_dict(r, period)
        log(f"  fig8 {label}: {r.reason.value} after {r.iterations} iterations, final {_v6(r.final_pose_error, 2)}")
    panels = [{"title": "visual error C", "ylabel": "grey levels", "logy": True,
               "series": [{"t": r.trace[:, 1], "y": np.maximum(r.trace[:, 2], 1e-3), "label": lab}
                          for lab, r in res.items()]},
              {"title": "‖translation error‖ (mm)", "ylabel": "mm",
               "series": [{"t": r.trace[:, 1], "y": np.linalg.norm(r.trace[:, 4:7], axis=1), "label": lab}
                          for lab, r in res.items()]},
              {"title": "‖rotation error θu‖ (deg)", "ylabel": "deg",
               "series": [{"t": r.trace[:, 1], "y": np.linalg.norm(r.trace[:, 7:10], axis=1), "label": lab}
                          for lab, r in res.items()]}]
    rm = res["matrix"]
    panels += _pose_panels([("matrix", rm.trace[:, 1], rm.trace[:, 4:10])],
                           title_t="matrix probe: translation error (mm)", title_r="matrix probe: rotation error (deg)")
    p1 = R.plot_panels(d / "fig8_errors.png", panels, ncols=3,
                       title="Fig. 8: matrix probe 80×60×41 vs single-plane methods, from the Fig. 8 start")
    from sonoservo.tasks import plots

    p2 = plots.save_difference(difference_image(rm.initial_roi, rm.desired_roi), d / "matrix_difference_initial.png",
                               "matrix probe: initial difference (central layer)")
    p3 = plots.save_difference(difference_image(rm.final_roi, rm.desired_roi), d / "matrix_difference_final.png",
                               "matrix probe: final difference (central layer)")
    ok_m = rm.converged
    planes = [lab for lab in ("2-D filters", "2-D on-line") if res[lab].converged]
    rows = [
        _row("Fig. 8", "matrix probe 80×60×41 from (−10, 12, −14 mm, 10, 20, −14°)", "converges",
             f"{rm.reason.value} after {rm.iterations} it; {_v6(rm.final_pose_error, 2)}",
             "matches" if ok_m else "MISSES",
             "" if ok_m else "a local minimum on our phantom (checked by hand at σ = 2 mm: the exact gradient "
                             "of the interpolant stalls there too, and half this start converges)"),
        _row("Fig. 8", "single-plane methods from the same start", "fall into a local minimum",
             "; ".join(f"{lab}: {res[lab].reason.value}, ‖t‖ = {runs[lab]['final_translation_mm']:.2f} mm"
                       for lab in ("2-D filters", "2-D on-line")),
             "matches" if not planes else "MISSES",
             "" if not planes else f"{' and '.join(planes)} {'converge' if len(planes) > 1 else 'converges'} here with the "
                                   "Gaussian pre-filter: "
                                   "the basin the paper's raw features lack"),
    ]
    mp = setup.probe("matrix")
    return {"name": "fig8", "title": "Fig. 8 — matrix-array 3-D probe vs single-plane methods",
            "figures": {"runs": runs, "initial_error_mm_deg": list(FIG8_START)}, "rows": rows,
            "plots": {"errors": setup.rel(p1), "matrix probe, initial difference image": setup.rel(p2),
                      "matrix probe, final difference image": setup.rel(p3)},
            "settings": {"matrix_probe": f"{mp.width}×{mp.height}×{mp.depth} voxels", "gain": 1.0,
                         "period_s": period, "smoothing_mm": [x * 1e3 for x in FeatureConfig().smoothing],
                         "max_iter": setup.iters(2000, 1000)}}


# ----------------------------------------------------------------------------------------
# Fig. 9–10
# ----------------------------------------------------------------------------------------
FIG9_VARIANTS_FULL = tuple((lam, m, k) for lam in (1.5, 10.0) for m in ("current", "desired") for k in (False, True))
FIG9_VARIANTS_QUICK = ((1.5, "current", False), (1.5, "desired", False), (10.0, "current", False),
                       (10.0, "current", True))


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


def _variant_label(lam, m, k):
    return f"λ={lam:g}, {'L̂ on-line' if m == 'current' else 'L_s*'}{', Kalman' if k else ''}"


def fig9(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """Tracking the Fig. 9 sinusoid (ty 7 mm, tz 15 mm, 5 s), 40 ms: λ = 1.5 and 10, L̂
    current (on-line gz) and L_s* (5 parallel images), with and without the Kalman
    feed-forward (quick: a subset, one period); Fig. 10: gz of one ROI pixel."""
    pool = pool or SensorPool(volume)
    d = setup.folder("fig9")
    dur = setup.seconds(10.0, 5.0)
    variants = FIG9_VARIANTS_QUICK if setup.quick else FIG9_VARIANTS_FULL
    probe = setup.probe("2d")
    fc = FeatureConfig(gradient="online", smoothing=DEFAULT_SMOOTHING[-1:])  # tracking: the finest σ
    sensor = pool.get(probe, fc)
    res, runs = {}, {}
    for lam, m, k in variants:
        cfg = TrackingConfig(probe="2d", features=fc, control=ControlConfig(gain=lam, matrix=m), motion=FIG9_MOTION,
                             duration=dur, period=0.04, kalman=k)
        r = run_tracking(volume, cfg, sensor=sensor)
        lab = _variant_label(lam, m, k)
        res[lab] = r
        runs[lab] = {"gain": lam, "matrix": m, "kalman": k, **_track_dict(r)}
        log(f"  fig9 {lab}: {'LOST' if r.lost else 'tracked'}, max ‖t‖ error "
            f"{runs[lab]['max_translation_error_mm']:.2f} mm, max C {r.max_visual_error:.1f}")
    # the same motion from rest (phase −90°: the tissue at an extreme at t = 0), λ = 10, L_s*
    rest = {}
    for k in (False, True):
        cfg = TrackingConfig(probe="2d", features=fc, control=ControlConfig(gain=10.0, matrix="desired"),
                             motion=FIG9_MOTION + ",phase=-90deg", duration=dur, period=0.04, kalman=k)
        rest[k] = _track_dict(run_tracking(volume, cfg, sensor=sensor))
        log(f"  fig9 from rest, λ=10, L_s*{', Kalman' if k else ''}: max ‖t‖ error "
            f"{rest[k]['max_translation_error_mm']:.3f} mm")
    # plots: visual error, translation error norm, the (1.5, current) pose error, Fig. 10
    panels = [{"title": "visual error C", "ylabel": "grey levels",
               "series": [{"t": r.column("time_s"), "y": r.column("visual_error"), "label": lab}
                          for lab, r in res.items()]},
              {"title": "‖translation error‖ w.r.t. the target (mm)", "ylabel": "mm", "logy": True,
               "series": [{"t": r.column("time_s"),
                           "y": np.maximum(np.linalg.norm(np.stack([r.column(a) for a in ("tx_mm", "ty_mm", "tz_mm")],
                                                                    1), axis=1), 1e-4), "label": lab}
                          for lab, r in res.items()]}]
    ref_lab = _variant_label(1.5, "current", False)
    best = min(runs.items(), key=lambda kv: (kv[1]["lost"], kv[1]["max_translation_error_mm"]))
    rb = res[best[0]]
    t = rb.column("time_s")
    panels.append({"title": "motion of the volume (mm)", "ylabel": "mm",
                   "series": [{"t": t, "y": rb.column("target_" + a), "label": a} for a in ("ty_mm", "tz_mm")]})
    panels += _pose_panels([("", t, np.stack([rb.column(a) for a in ("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg",
                                                                      "rz_deg")], 1))],
                           title_t=f"pose error, {best[0]} (mm)", title_r=f"pose error, {best[0]} (deg)")
    p1 = R.plot_panels(d / "fig9_tracking.png", panels, ncols=3,
                       title=f"Fig. 9: tracking the sinusoid ty 7 mm, tz 15 mm, period 5 s ({dur:g} s)")
    # Fig. 10: gz of one pixel, from the paper's run if it tracked, else the first tracked on-line run
    # (runs without the feed-forward first: with it the probe barely moves relative to the
    # tissue, and gz rightly stops updating)
    cands = [ref_lab] + sorted((lab for lab, r in res.items() if runs[lab]["matrix"] == "current"),
                               key=lambda lab: runs[lab]["kalman"])
    g_lab = next((lab for lab in cands if lab in res and not res[lab].lost), ref_lab if ref_lab in res else
                 next(iter(res)))
    rg = res[g_lab]
    ta = rg.column("time_s", tracking_only=False)
    gz = rg.column("gz_pixel", tracking_only=False)
    upd = rg.column("gz_updated", tracking_only=False) > 0.5
    p10 = R.plot_panels(d / "fig10_gz_pixel.png", [{
        "title": f"gz of ROI pixel {tuple(rg.gz_pixel)} ({g_lab})", "ylabel": "gz (grey level / mm)",
        "series": [{"t": ta, "y": gz, "label": "gz used (on-line estimate)"},
                   {"t": ta, "y": np.full(ta.size, rg.gz_reference), "label": "gz* (5 parallel images)",
                    "style": "--"}],
        "markers": [{"t": ta[upd], "y": gz[upd], "label": "updated this iteration", "color": "C3"}],
        "vlines": [0.0]}], panel_size=(8, 3.5), title="Fig. 10: out-of-plane gradient of one pixel")
    trk = rg.tracking
    u = trk[:, _TC["gz_updated"]] > 0.5
    vz = np.abs(trk[:, _TC["vz_mm_s"]])
    upd_frac = float(u.mean()) if len(u) else 0.0
    sp_u = float(vz[u].mean()) if u.any() else None
    sp_n = float(vz[~u].mean()) if (~u).any() else None
    fig10 = {"run": g_lab, "pixel": list(rg.gz_pixel), "gz_reference_grey_per_mm": rg.gz_reference,
             "tracked_time_s": rg.tracked_time, "updated_fraction": upd_frac,
             "mean_abs_vz_updated_mm_s": sp_u, "mean_abs_vz_not_updated_mm_s": sp_n}
    # table rows
    rows = []
    a = runs.get(ref_lab)
    if a is not None:
        lag = a.get("proportional_lag_estimate") or [0, 0, 0]
        lagn = float(np.linalg.norm(lag[:3]))
        rows.append(_row("Fig. 9", "max visual error, λ = 1.5, L̂ on-line (the paper's run)", "4 grey levels",
                         f"{a['max_visual_error']:.1f} grey levels" + (" (LOST)" if a["lost"] else ""),
                         "matches" if a["max_visual_error"] <= 4.0 and not a["lost"] else "MISSES",
                         "C is an RMS over the ROI of grey levels; our phantom's contrast differs"))
        rows.append(_row("Fig. 9", "max pose error, λ = 1.5, L̂ on-line", "0.2 mm",
                         f"{a['max_translation_error_mm']:.2f} mm (after 1 s: {_mm(a['steady_max_translation_error_mm'])})",
                         "matches" if a["max_translation_error_mm"] <= 0.25 else "MISSES",
                         f"a proportional law lags this motion by A·ω/√(λ²+ω²) ≈ {lagn:.1f} mm at λ = 1.5 "
                         "(SPEC §7 note): 0.2 mm is out of reach without prediction"))
    b = runs.get(_variant_label(1.5, "desired", False))
    if a is not None and b is not None:
        ra = b["max_translation_error_mm"] / max(a["max_translation_error_mm"], 1e-9)
        lost = a["lost"] or b["lost"]
        similar = 0.67 <= ra <= 1.5
        rows.append(_row("Fig. 9", "L_s* vs L̂ on-line pose error (λ = 1.5)", "very similar",
                         f"max ‖t‖ {b['max_translation_error_mm']:.2f} vs {a['max_translation_error_mm']:.2f} mm "
                         f"(ratio {ra:.2f})", ("partly" if lost else "matches") if similar else "MISSES",
                         "both lose the target: the errors are compared up to the loss" if (a["lost"] and b["lost"])
                         else ("one run loses the target" if lost else "")))
    rows.append(_row("Fig. 9", "best of our variants (max pose error)", "0.2 mm (λ = 1.5)",
                     f"{best[0]}: {best[1]['max_translation_error_mm']:.2f} mm, after 1 s "
                     f"{_mm(best[1]['steady_max_translation_error_mm'])}, max C "
                     f"{best[1]['max_visual_error']:.1f}",
                     "matches" if best[1]["max_translation_error_mm"] <= 0.25 else "partly"
                     if (best[1]["steady_max_translation_error_mm"] or 1e9) <= 0.25 else "MISSES",
                     "higher gain and the Kalman feed-forward of §VI (beyond the paper's Fig. 9)"))
    k0, k1 = runs.get(_variant_label(10.0, "desired", False)), runs.get(_variant_label(10.0, "desired", True))
    if k0 is not None and k1 is not None:
        r0, r1 = k0["max_translation_error_mm"], k1["max_translation_error_mm"]
        v0 = float(np.linalg.norm(res[_variant_label(10.0, "desired", True)].tracking[0, _TC["vtrue_vx_mm_s"]:
                                                                                    _TC["vtrue_vx_mm_s"] + 3]))
        bound = v0 * 0.04
        rows.append(_row("Fig. 9 (λ = 10)", "Kalman feed-forward, L_s*: max ‖t‖ ≤ 0.5 mm and ≥ 3× lower than "
                                           "without (our acceptance)", "(beyond the paper)",
                         f"{r1:.2f} vs {r0:.2f} mm ({r0 / max(r1, 1e-9):.1f}×); after 1 s "
                         f"{_mm(k1['steady_max_translation_error_mm'])} vs {_mm(k0['steady_max_translation_error_mm'])}",
                         "matches" if (r1 <= 0.5 and r0 >= 3 * r1) else "partly",
                         f"sin(ωt) starts at {v0:.1f} mm/s: the tissue moves {bound:.2f} mm during the first "
                         f"period, before any command can act — the bound of every causal controller"))
        rr0, rr1 = rest[False]["max_translation_error_mm"], rest[True]["max_translation_error_mm"]
        rows.append(_row("Fig. 9 (λ = 10)", "the same from rest (phase −90°), Kalman vs none", "(beyond the paper)",
                         f"{rr1:.3f} vs {rr0:.2f} mm ({rr0 / max(rr1, 1e-9):.0f}×); max C "
                         f"{rest[True]['max_visual_error']:.2f} vs {rest[False]['max_visual_error']:.2f} grey levels",
                         "matches" if (rr1 <= 0.5 and rr0 >= 3 * rr1) else "MISSES",
                         "the paper's 0.2 mm and 4 grey levels"))
    rows.append(_row("Fig. 10", "gz updated only when the probe moves enough", "intermittent updates",
                     f"updated in {100 * upd_frac:.0f} % of the iterations; mean |v_z| "
                     f"{'–' if sp_u is None else f'{sp_u:.1f}'} mm/s when updated vs "
                     f"{'–' if sp_n is None else f'{sp_n:.1f}'} mm/s otherwise",
                     "matches" if (0 < upd_frac < 1 and sp_u is not None and sp_n is not None and sp_u > sp_n)
                     else "partly",
                     f"run {g_lab} ({rg.tracked_time:.1f} s tracked); v_z the commanded elevation speed; "
                     "the estimator updates after one pixel of elevation motion since its last update "
                     "(keyframe reference, ours)"))
    return {"name": "fig9", "title": "Fig. 9–10 — tracking a moving volume with a 2-D probe",
            "figures": {"runs": runs, "fig10": fig10,
                        "from_rest_lambda10_desired": {"motion": FIG9_MOTION + ",phase=-90deg",
                                                       "no_kalman": rest[False], "kalman": rest[True]}},
            "rows": rows,
            "plots": {"tracking": setup.rel(p1), "Fig. 10, gz of one pixel": setup.rel(p10)},
            "settings": {"motion": FIG9_MOTION, "duration_s": dur, "period_s": 0.04,
                         "variants": " | ".join(_variant_label(*v) for v in variants),
                         "smoothing_mm": fc.smoothing[-1] * 1e3, "n_ls": fc.n_ls, "beta": fc.beta}}


# ----------------------------------------------------------------------------------------
# §VI-B force/vision positioning with the motorized probe
# ----------------------------------------------------------------------------------------
def robot3d(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """§VI-B: motorized probe (α = 1.4°, 3 frames, 12 cm depth), 12 Hz, λ = 0.4, on the
    simulated Viper arm, hybrid force/vision with 1 N along y_p, from ROBOT3D_START;
    the pose error at t = 15 s."""
    pool = pool or SensorPool(volume)
    d = setup.folder("robot3d")
    period = 1.0 / 12.0
    if "motorized" in setup.probes:
        probe = setup.probe("motorized", n_frames=3, alpha=np.deg2rad(1.4))
    else:  # 12 cm depth at 0.6 mm
        probe = MotorizedProbe(height=200, n_frames=3, alpha=np.deg2rad(1.4))
    fc = FeatureConfig(gradient="weighted")
    max_iter = setup.iters(math.ceil(25.0 / period))
    cfg = PositioningConfig.from_mm_deg(ROBOT3D_START, probe="motorized", features=fc, n_frames=3,
                                        control=ControlConfig(gain=0.4), stop=StopConfig(max_iter=max_iter),
                                        period=period, robot="viper", force=1.0)
    r = _positioning(volume, cfg, sensor=pool.get(probe, fc, fresh=True))
    e15, how = error_at_time(r, 15.0, period)
    paper = np.array(ROBOT3D_PAPER)
    ok = bool(np.all(np.abs(e15) <= np.abs(paper) + 0.05))
    log(f"  robot3d: {r.reason.value} after {r.iterations} iterations; error at 15 s {_v6(e15, 2)} ({how})")
    # diagnostic: the same task by vision alone on all 6 dof, free-flying probe (no arm, no contact)
    cfg_v = dataclasses.replace(cfg, robot="free", force=0.0)
    rv = _positioning(volume, cfg_v, sensor=pool.get(probe, fc))
    e15v, howv = error_at_time(rv, 15.0, period)
    okv = bool(np.all(np.abs(e15v) <= np.abs(paper) + 0.05))
    log(f"  robot3d (vision only, free probe): {rv.reason.value}; error at 15 s {_v6(e15v, 2)} ({howv})")
    t = r.trace[:, 1]
    panels = [{"title": "visual error C", "ylabel": "grey levels", "logy": True,
               "series": [{"t": t, "y": np.maximum(r.trace[:, 2], 1e-3), "label": "force/vision, arm"},
                          {"t": rv.trace[:, 1], "y": np.maximum(rv.trace[:, 2], 1e-3), "label": "vision only, free",
                           "style": "--"}], "vlines": [15.0]}]
    panels += _pose_panels([("force/vision", t, r.trace[:, 4:10]), ("vision only", rv.trace[:, 1], rv.trace[:, 4:10])],
                           vlines=[15.0])
    p1 = R.plot_panels(d / "robot3d_errors.png", panels,
                       title="§VI-B: force/vision positioning, motorized probe on the Viper arm (1 N, λ = 0.4, 12 Hz); "
                             "dashed: vision only")
    fin = r.extra.get("final_force_n")

    def ended(rr, hw):
        k = settle_iteration(rr.trace[:, 4:10], rr.final_pose_error)
        s1 = f"; within 1 mm/1° from t = {k * period:.1f} s" if k is not None else "; never within 1 mm/1°"
        return ("" if hw == "trace" else f" ({hw} pose, the run ended at {rr.iterations * period:.1f} s)") + s1

    rows = [_row("§VI-B", "pose error at t = 15 s, from (9.9, −1.1, −13.9 mm, −2.4, 5.8, −2.1°)",
                 _v6(paper, 1), _v6(e15, 2) + ended(r, how), "matches" if ok else "MISSES",
                 f"simulated arm and contact (force noise 0.03 N), no image noise; final contact force "
                 f"{'–' if fin is None else f'{fin:.2f}'} N (set-point 1 N)"),
            _row("§VI-B", "same task, vision alone on 6 dof, free-flying probe (diagnostic)", _v6(paper, 1),
                 _v6(e15v, 2) + ended(rv, howv), "matches" if okv else "MISSES",
                 "separates the visual servo from the arm and the force loop")]
    return {"name": "robot3d", "title": "§VI-B — hybrid force/vision positioning with the motorized probe",
            "figures": {**_run_dict(r, period), "error_at_15s": [float(x) for x in e15], "error_at_15s_from": how,
                        "paper_error_at_15s": list(ROBOT3D_PAPER), "final_force_n": fin,
                        "vision_only": {**_run_dict(rv, period), "error_at_15s": [float(x) for x in e15v],
                                        "error_at_15s_from": howv}},
            "rows": rows, "plots": {"visual and pose error": setup.rel(p1)},
            "settings": {"probe": f"motorized {probe.width}×{probe.height} (depth "
                                  f"{probe.height * probe.pixel_size[1] * 100:.0f} cm), ROI "
                                  f"{probe.roi_size[0]}×{probe.roi_size[1]}, α = 1.4°, 3 frames",
                         "gain": 0.4, "period_s": round(period, 5), "force_n": 1.0, "robot": "viper",
                         "initial_error_mm_deg": ROBOT3D_START, "max_iter": max_iter}}


# ----------------------------------------------------------------------------------------
# §VI-D ex-vivo-like tracking
# ----------------------------------------------------------------------------------------
def exvivo(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """§VI-D: tracking a periodic motion (8 s; tx 12 mm, ty 10 mm, tz 15 mm, 4° about y_p) with
    a 2-D probe at 25 Hz, λ = 0.4, L_s* from 5 parallel images, with and without the Kalman
    feed-forward."""
    pool = pool or SensorPool(volume)
    d = setup.folder("exvivo")
    dur = setup.seconds(16.0, 8.0)
    probe = setup.probe("2d")
    fc = FeatureConfig(gradient="online", smoothing=DEFAULT_SMOOTHING[-1:])  # tracking: the finest σ
    sensor = pool.get(probe, fc)
    res, runs = {}, {}
    for k, force in ((False, 0.0), (True, 0.0), (True, 3.0)):
        extra = {"robot": "viper", "force": force} if force > 0 else {}
        cfg = TrackingConfig(probe="2d", features=fc, control=ControlConfig(gain=0.4, matrix="desired"),
                             motion=EXVIVO_MOTION, duration=dur, period=0.04, kalman=k, **extra)
        r = run_tracking(volume, cfg, sensor=sensor)
        lab = ("with Kalman" if k else "without Kalman") + (f", Viper arm, {force:g} N" if force > 0 else "")
        res[lab] = r
        runs[lab] = {"kalman": k, "force_n": force, **_track_dict(r),
                     "final_force_n": r.extra.get("final_force_n"),
                     "steady_max_force_error_n": r.extra.get("steady_max_force_error_n")}
        log(f"  exvivo {lab}: {'LOST at {:.1f} s'.format(r.extra['lost_time_s']) if r.lost else 'tracked'}, "
            f"max ‖t‖ error {runs[lab]['max_translation_error_mm']:.2f} mm")
    panels = []
    for title, cols, unit in (("‖translation error‖ (mm)", ("tx_mm", "ty_mm", "tz_mm"), "mm"),
                              ("‖rotation error θu‖ (deg)", ("rx_deg", "ry_deg", "rz_deg"), "deg")):
        panels.append({"title": title, "ylabel": unit,
                       "series": [{"t": r.column("time_s"),
                                   "y": np.linalg.norm(np.stack([r.column(c) for c in cols], 1), axis=1),
                                   "label": lab} for lab, r in res.items()]})
    panels.append({"title": "visual error C", "ylabel": "grey levels",
                   "series": [{"t": r.column("time_s"), "y": r.column("visual_error"), "label": lab}
                              for lab, r in res.items()]})
    p1 = R.plot_panels(d / "exvivo_tracking.png", panels,
                       title="§VI-D: tracking an 8 s periodic motion (12, 10, 15 mm, 4°), λ = 0.4, L_s*")
    a, b = runs["without Kalman"], runs["with Kalman"]

    def desc(x):
        s = f"max ‖t‖ {x['max_translation_error_mm']:.1f} mm, rms {x['rms_translation_error_mm']:.1f} mm"
        return s + (f", LOST at {x['lost_time_s']:.1f} s" if x["lost"] else "")

    better = ((a["lost"] and not b["lost"]) or (a["lost"] == b["lost"] and
                                                 b["rms_translation_error_mm"] < a["rms_translation_error_mm"]))
    rows = [_row("§VI-D", "ex-vivo-like tracking: the Kalman feed-forward improves the accuracy",
                 "improved with the Kalman filter (no figure given)",
                 f"without: {desc(a)}; with: {desc(b)}", "matches" if better else "MISSES",
                 "rigid sinusoidal motion of our phantom, free-flying probe; tracked-time statistics")]
    c = runs.get("with Kalman, Viper arm, 3 N")
    if c is not None:
        fe = c["steady_max_force_error_n"]
        rows.append(_row("§VI-D", "the same with the Viper arm and hybrid force/vision control (3 N along y_p)",
                         "tracked with 3 N of contact force", f"{desc(c)}; force {_f2(c['final_force_n'])} N at the "
                         f"end, within {_f2(fe)} N of 3 N after 1 s", "matches" if not c["lost"] else "MISSES",
                         "the skin moves with the volume; y_p by the force law, the ROI follows the depth "
                         "change (F − F*)/k̂; the Kalman y from the force"))
    return {"name": "exvivo", "title": "§VI-D — ex-vivo-like tracking with the Kalman feed-forward",
            "figures": {"runs": runs}, "rows": rows, "plots": {"tracking": setup.rel(p1)},
            "settings": {"motion": EXVIVO_MOTION, "duration_s": dur, "period_s": 0.04, "gain": 0.4,
                         "matrix": "L_s* (5 parallel images at the desired pose)",
                         "smoothing_mm": fc.smoothing[-1] * 1e3}}


#: name → (function, one-line description)
EXPERIMENTS = {
    "fig6ef": (fig6ef, "Fig. 6 e–f: 2-D probe, on-line gradient, with and without the pre-filter"),
    "fig6gj": (fig6gj, "Fig. 6 g–j: motorized probe, weighted vs non-weighted filters"),
    "fig7": (fig7, "Fig. 7: convergence domain under noise and calibration error (Dask)"),
    "fig8": (fig8, "Fig. 8: matrix probe vs single-plane methods from a far start"),
    "fig9": (fig9, "Fig. 9–10: tracking a sinusoid, λ, L̂ vs L_s*, Kalman; gz of one pixel"),
    "robot3d": (robot3d, "§VI-B: force/vision positioning with the motorized probe on the arm"),
    "exvivo": (exvivo, "§VI-D: ex-vivo-like tracking with and without the Kalman filter"),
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


def _worker_task(name: str, volume: Volume, setup: Setup, volume_key: str) -> dict:
    """A Dask task: one experiment in a worker (single-threaded numba, a per-worker pool)."""
    import numba

    if numba.get_num_threads() != 1:
        numba.set_num_threads(1)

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


def run_reproduce(volume: Volume, setup: Setup, only=None, echo=print) -> dict:
    """Run the selected experiments, write ``out/results.json`` and ``out/report.md``; returns
    the results dict (``order``, ``experiments``, ``settings``, ``machine``, ``wall_s``,
    ``failed``).

    ``setup.workers == 0``: everything in this process, one after the other. Otherwise a
    local Dask cluster of ``setup.workers`` single-threaded processes (None: one per core)
    runs the experiments as tasks, and Fig. 7 sends its runs to the same cluster.
    """
    from sonoservo.studies import domain as D

    names = select_experiments(only)
    out = Path(setup.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = _machine()
    t0 = time.perf_counter()
    results: dict[str, dict] = {}
    done = [0]

    def report_done(name, r):
        done[0] += 1
        if r.get("error"):
            echo(f"[{done[0]}/{len(names)}] {name} FAILED after {r['wall_s']:.1f} s: {r['error']}")
        else:
            st = ", ".join(f"{x['status']}" for x in r.get("rows", []))
            echo(f"[{done[0]}/{len(names)}] {name} done in {r['wall_s']:.1f} s (CPU {r['cpu_s']:.1f} s): {st}")

    echo(f"reproduce ({'quick' if setup.quick else 'full'}): {', '.join(names)} → {out}")
    if setup.workers == 0 and setup.scheduler is None:
        pool = SensorPool(volume)
        for name in names:
            echo(f"[{done[0] + 1}/{len(names)}] {name}: {EXPERIMENTS[name][1]} …")
            r = run_experiment(name, volume, setup, pool=pool, log=echo)
            results[name] = r
            report_done(name, r)
        n_workers = 0
    else:
        from distributed import Client, wait

        cluster = None
        if setup.scheduler is None:
            n_workers = setup.workers or D.default_workers()
            cluster = D.local_cluster(n_workers)
            client = Client(cluster)
        else:
            client = Client(setup.scheduler)
            n_workers = len(client.nthreads())
        try:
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
                    r = {"name": n, "title": EXPERIMENTS[n][1], "error": f"{type(exc).__name__}: {exc}",
                         "rows": [_row(EXPERIMENTS[n][1].split(":")[0], "experiment", "–", "–", "failed",
                                       str(exc))], "plots": {}, "figures": {}, "wall_s": 0.0, "cpu_s": 0.0}
                with lock:
                    results[n] = r
                    report_done(n, r)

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
                    report_done("fig7", r)
            if futs:
                wait(list(futs))
                deadline = time.monotonic() + 30.0  # the callbacks run in the client's thread
                while any(futs[f] not in results for f in futs) and time.monotonic() < deadline:
                    time.sleep(0.05)
                for f, n in futs.items():
                    if n not in results:
                        collect(f)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    wall = time.perf_counter() - t0
    try:
        machine["load_average_at_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        pass
    machine["workers"] = n_workers if n_workers else "in process"
    failed = [n for n in names if results[n].get("error")]
    res = {"order": names, "experiments": {n: results[n] for n in names},
           "settings": {"quick": setup.quick, "volume_id": setup.volume_id, "volume_shape_zyx": list(volume.data.shape),
                        "volume_spacing_mm": [float(s) * 1e3 for s in volume.spacing],
                        "probes_overridden": sorted(setup.probes), "max_iter_cap": setup.max_iter,
                        "duration_cap_s": setup.duration},
           "machine": machine, "wall_s": wall, "failed": failed}
    R.write_results_json(out / "results.json", res)
    R.write_report(out, res)
    return res
