"""Benchmarks of the hot paths, ours against a reference (scipy), as a registry of stages.

A *stage* is a named piece of work with a setup and an optional speed target::

    from sonoservo.bench.stages import register_stage, StageRun

    def setup(ctx):                       # ctx: BenchContext (volume, pose, quick, …)
        ...                               # allocate once, outside the timing
        return StageRun(ours=lambda: ..., reference=lambda: ..., samples=n)

    register_stage("my stage", setup, target_ms=1.0, description="what it does")

:func:`run_bench` builds one :class:`BenchContext` (the volume: the embedded phantom
when :mod:`sonoservo.imaging.phantom` is importable, else a synthetic speckle volume; a fixed
oblique pose), runs every stage's ``ours`` and ``reference`` callables after a
warm-up, and reports the median, p10, p90 and p99 of the wall-clock times (ms). BLAS is
limited to one thread (threadpoolctl) while it runs; numba's threads are chosen per call
by the thread policy (:mod:`sonoservo.threads`, reported). With ``load=True`` every stage
runs again beside a CPU-bound process on another core (:mod:`sonoservo.bench.load`).
``sonoservo bench`` prints the table and writes the JSON.

The reference for the rendering stages is ``scipy.ndimage.map_coordinates(order=3,
prefilter=False)`` on B-spline coefficients prefiltered once (the prefilter is not
timed), including the mapping of the probe points into voxel indices, as ours does.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sonoservo.imaging.probes import MatrixProbe, Probe2D
from sonoservo.imaging.render import bspline_coefficients, render_frames
from sonoservo.se3 import pose_from_mm_deg
from sonoservo.imaging.volume import Volume

__all__ = ["BenchContext", "StageRun", "Stage", "STAGES", "register_stage", "time_ms", "run_bench",
           "machine_info", "format_report", "synthetic_volume", "BENCH_POSE_MM_DEG"]

#: the oblique probe pose of the rendering stages: x, y, z (mm), θu (degrees)
BENCH_POSE_MM_DEG = (2.0, -3.0, 1.0, 5.0, -4.0, 10.0)

# full-size volume of the paper (x, y, z voxels) and its spacing (m)
_FULL_SHAPE_XYZ = (250, 250, 335)
_FULL_SPACING = (0.6e-3, 0.6e-3, 0.3e-3)
# quick mode: a small volume of the same physical extent (so the probes cover as much of it)
_QUICK_SHAPE_XYZ = (64, 64, 84)


@dataclass
class BenchContext:
    """What every stage's setup receives.

    volume : the raw volume (Catmull-Rom rendering); source : where it came from.
    pose : (4, 4) probe pose in the volume frame (m) used by the rendering stages.
    quick : smoke-test mode (small volume, few runs).
    extras : a dict where stages may cache shared things (e.g. a servo state).
    """

    volume: Volume
    source: str
    pose: np.ndarray
    quick: bool = False
    extras: dict = field(default_factory=dict)
    _coefficients: Volume | None = None

    @property
    def coefficients(self) -> Volume:
        """Cubic B-spline coefficients of :attr:`volume` (computed once, on first use)."""
        if self._coefficients is None:
            self._coefficients = bspline_coefficients(self.volume)
        return self._coefficients


@dataclass
class StageRun:
    """The callables a stage's setup returns: ``ours()`` and, optionally, ``reference()``.

    samples : size of the work (e.g. number of interpolated samples), for the table.
    reference_name : what the reference is (shown in the table).
    """

    ours: Callable[[], Any]
    reference: Callable[[], Any] | None = None
    samples: int | None = None
    reference_name: str = "scipy"


@dataclass
class Stage:
    """A registered benchmark stage: ``setup(ctx) -> StageRun``; target median in ms (or None)."""

    name: str
    setup: Callable[[BenchContext], StageRun]
    target_ms: float | None = None
    description: str = ""


#: the registry, in run order; append with :func:`register_stage`
STAGES: list[Stage] = []


def register_stage(name: str, setup: Callable[[BenchContext], StageRun], target_ms: float | None = None,
                   description: str = "", replace: bool = False) -> Stage:
    """Add a stage to :data:`STAGES` (run in registration order) and return it.

    A name already registered raises ``ValueError`` unless ``replace=True`` (then the
    stage keeps its place).
    """
    if not name or not isinstance(name, str):
        raise ValueError(f"stage name must be a non-empty string, got {name!r}")
    if not callable(setup):
        raise ValueError(f"stage {name!r}: setup must be callable, got {type(setup).__name__}")
    if target_ms is not None and not (np.isfinite(target_ms) and target_ms > 0):
        raise ValueError(f"stage {name!r}: target_ms must be > 0 or None, got {target_ms!r}")
    stage = Stage(name, setup, None if target_ms is None else float(target_ms), description)
    for i, s in enumerate(STAGES):
        if s.name == name:
            if not replace:
                raise ValueError(f"stage {name!r} is already registered (pass replace=True)")
            STAGES[i] = stage
            return stage
    STAGES.append(stage)
    return stage


# --------------------------------------------------------------------------------------
# timing and machine
# --------------------------------------------------------------------------------------

def time_ms(fn: Callable[[], Any], repeat: int, warmup: int = 5) -> np.ndarray:
    """Wall-clock times (ms, shape (repeat,)) of ``repeat`` calls of ``fn`` after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    ts = np.empty(repeat)
    clock = time.perf_counter
    for i in range(repeat):
        t0 = clock()
        fn()
        ts[i] = clock() - t0
    return ts * 1e3


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """CPU model, cores, numba version/threads/threading layer, library versions, load average."""
    import numba
    import scipy

    info = {
        "cpu_model": _cpu_model(),
        "llvm_cpu": None,
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
        "numba_threads": numba.get_num_threads(),
        "numba_threading_layer": None,
        "blas_threads": 1,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        import llvmlite.binding as ll

        info["llvm_cpu"] = ll.get_host_cpu_name()
    except (ImportError, RuntimeError):  # pragma: no cover - informative only
        info["llvm_cpu"] = None
    try:
        info["numba_threading_layer"] = numba.threading_layer()
    except ValueError:  # no parallel function has run yet
        pass
    return info


# --------------------------------------------------------------------------------------
# volumes
# --------------------------------------------------------------------------------------

def synthetic_volume(shape_xyz=_FULL_SHAPE_XYZ, spacing=_FULL_SPACING, seed: int = 0) -> Volume:
    """A speckle-like float32 volume (0–255): Rayleigh speckle modulated by a smooth
    echogenicity map, blurred by a small PSF and log-compressed.

    shape_xyz : voxels along x, y, z; spacing : (sx, sy, sz) in m.
    """
    from scipy.ndimage import gaussian_filter

    nx, ny, nz = (int(n) for n in shape_xyz)
    rng = np.random.default_rng(seed)
    shape = (nz, ny, nx)
    sp = np.asarray(spacing, float)
    sig_mm = 8.0  # correlation length of the echogenicity map
    sig = tuple(max(sig_mm * 1e-3 / s, 0.5) for s in sp[::-1])
    echo = gaussian_filter(rng.standard_normal(shape, dtype=np.float32), sig)
    echo *= 1.5 / (echo.std() + 1e-12)
    np.exp(echo, out=echo)
    speckle = rng.rayleigh(1.0, size=shape).astype(np.float32)
    speckle *= echo
    psf = tuple(max(f * 1e-3 / s, 0.3) for f, s in zip((0.3, 0.25, 0.4), sp[::-1]))
    env = gaussian_filter(speckle, psf)
    env = np.log1p(env / np.median(env))
    env *= 255.0 / env.max()
    return Volume(env.astype(np.float32), sp, source=f"synthetic speckle (seed {seed})")


def _bench_volume(quick: bool) -> tuple[Volume, str]:
    if quick:
        ext = (np.array(_FULL_SHAPE_XYZ) - 1) * np.array(_FULL_SPACING)
        sp = ext / (np.array(_QUICK_SHAPE_XYZ) - 1)
        v = synthetic_volume(_QUICK_SHAPE_XYZ, sp)
        return v, f"{v.source}, quick {_QUICK_SHAPE_XYZ[0]}×{_QUICK_SHAPE_XYZ[1]}×{_QUICK_SHAPE_XYZ[2]}"
    try:
        from sonoservo.imaging.phantom import default_phantom
    except ImportError:
        v = synthetic_volume()
        return v, v.source + " (sonoservo.imaging.phantom not importable)"
    v = default_phantom()
    return v, "phantom (sonoservo.imaging.phantom.default_phantom())"


# --------------------------------------------------------------------------------------
# the rendering stages
# --------------------------------------------------------------------------------------

def _scipy_render(coef: Volume, T: np.ndarray, points: np.ndarray):
    """Reference render: points (N, 3) in the probe frame → map_coordinates on coefficients."""
    from scipy.ndimage import map_coordinates

    R, t = T[:3, :3], T[:3, 3]
    inv_s = 1.0 / coef.spacing
    center = coef.center_index
    out = np.empty(points.shape[0], np.float32)

    def run():
        idx = (points @ R.T + t) * inv_s + center          # (N, 3) in (i, j, k)
        map_coordinates(coef.data, idx[:, ::-1].T, output=out, order=3, mode="nearest",
                        prefilter=False)
        return out

    return run


def _render_setup(make_frames: Callable[[], Any], interpolation: str = "catmull-rom",
                  gradient: bool = False, reference: bool = True):
    def setup(ctx: BenchContext) -> StageRun:
        frames = make_frames()
        vol = ctx.volume if interpolation == "catmull-rom" else ctx.coefficients
        shape = (frames.n_frames, frames.nv, frames.nu)
        out = np.empty(shape, np.float32)
        gout = np.empty(shape + (3,), np.float32) if gradient else None
        T = ctx.pose

        def ours():
            return render_frames(vol, T, frames, out=out, gradient=gradient, grad_out=gout,
                                 interpolation=interpolation)

        ref = _scipy_render(ctx.coefficients, T, frames.points().reshape(-1, 3)) if reference else None
        return StageRun(ours, ref, samples=int(np.prod(shape)),
                        reference_name="scipy map_coordinates order=3" if reference else "")

    return setup


def _roi3():
    return Probe2D().frames(margin=1, z_offsets=[-0.3e-3, 0.0, 0.3e-3])


register_stage("render ROI 100×150+1, 3 slices", _render_setup(_roi3), target_ms=0.6,
               description="Probe2D ROI with a 1-px margin and its two parallel side slices (±0.3 mm), "
                           "Catmull-Rom")
register_stage("render full 250×250 plane", _render_setup(lambda: Probe2D().frames(full=True)),
               target_ms=1.2, description="the whole oblique 2-D image, Catmull-Rom")
register_stage("render block 80×60×41", _render_setup(lambda: MatrixProbe().frames()), target_ms=2.5,
               description="matrix-probe voxel block, Catmull-Rom")
register_stage("render ROI 3 slices, B-spline", _render_setup(_roi3, interpolation="bspline"),
               description="as the first stage, cubic B-spline on the prefiltered coefficients "
                           "(the same interpolant as the scipy reference)")
register_stage("render ROI 3 slices + exact gradient", _render_setup(_roi3, gradient=True, reference=False),
               description="value and exact gradient of the interpolant in the probe frame")


# --------------------------------------------------------------------------------------
# running and reporting
# --------------------------------------------------------------------------------------

def _stats(ts: np.ndarray) -> dict:
    p10, med, p90, p99 = np.percentile(ts, [10, 50, 90, 99])
    return {"median": float(med), "p10": float(p10), "p90": float(p90), "p99": float(p99)}


def _time_ours(run: StageRun, repeat: int, warm: int, nthreads: int) -> tuple[dict, dict | None]:
    """Stats (ms) of ``run.ours`` with numba's threads (chosen per call by the thread
    policy) and, when numba has more than one, with one thread.

    The two settings alternate call by call (``repeat`` calls each), so that both see the
    same moments of the machine: timed one after the other, a p99 of one setting could be
    another process's burst that the other setting never met (docs/METHOD.md §8.3)."""
    import numba

    if nthreads <= 1:
        return _stats(time_ms(run.ours, repeat, warmup=warm)), None
    fn = run.ours
    clock = time.perf_counter
    both = np.empty((2, repeat))
    try:
        for j in range(warm):
            numba.set_num_threads(1 if j % 2 else nthreads)
            fn()
        for i in range(repeat):
            for j in (0, 1) if i % 2 == 0 else (1, 0):   # which goes first alternates too
                numba.set_num_threads(1 if j else nthreads)
                t0 = clock()
                fn()
                both[j, i] = clock() - t0
    finally:
        numba.set_num_threads(nthreads)
    return _stats(both[0] * 1e3), _stats(both[1] * 1e3)


def _quiet_row(st: Stage, run: StageRun, ours: dict, one: dict | None, ref: dict | None, nthreads: int,
               repeat: int, ref_repeat: int) -> dict:
    one = one or ours
    return {
        "name": st.name,
        "description": st.description,
        "samples": run.samples,
        "ours_ms": ours["median"], "ours_p10_ms": ours["p10"], "ours_p90_ms": ours["p90"],
        "ours_p99_ms": ours["p99"],
        "threads": nthreads,
        "ours_1thread_ms": one["median"], "ours_1thread_p10_ms": one["p10"],
        "ours_1thread_p90_ms": one["p90"], "ours_1thread_p99_ms": one["p99"],
        "loaded_ms": None, "loaded_p99_ms": None, "loaded_1thread_ms": None, "loaded_1thread_p99_ms": None,
        "reference": run.reference_name if ref else None,
        "scipy_ms": ref["median"] if ref else None,
        "scipy_p10_ms": ref["p10"] if ref else None,
        "scipy_p90_ms": ref["p90"] if ref else None,
        "scipy_p99_ms": ref["p99"] if ref else None,
        "speedup": (ref["median"] / ours["median"]) if ref and ours["median"] > 0 else None,
        "target_ms": st.target_ms,
        "meets_target": None if st.target_ms is None else bool(ours["median"] <= st.target_ms),
        "repeat": repeat,
        "reference_repeat": ref_repeat if ref else 0,
    }


def _loaded_pass(stages, runs, rows, repeat, warm, nthreads, progress) -> dict:
    """Each stage again with a CPU-bound process on another core (:class:`CPULoad`,
    stopped on any exit); fills the ``loaded_*`` fields of ``rows``; returns the load's
    description and the thread policy's view of it."""
    from sonoservo.bench.load import CPULoad
    from sonoservo.threads import get_thread_policy

    policy = get_thread_policy()
    with CPULoad(settle_s=0.3) as load:
        policy.refresh()                 # a fresh 0.3 s window: the policy sees the load now,
        time.sleep(0.3)                  # not at its next refresh
        policy.refresh()
        seen = policy.describe()
        for st, run, row in zip(stages, runs, rows):
            ours, one = _time_ours(run, repeat, warm, nthreads)
            one = one or ours
            row.update(loaded_ms=ours["median"], loaded_p10_ms=ours["p10"], loaded_p90_ms=ours["p90"],
                       loaded_p99_ms=ours["p99"], loaded_1thread_ms=one["median"],
                       loaded_1thread_p99_ms=one["p99"])
            if progress is not None:
                progress(_format_row(row))
        desc = load.describe()
    time.sleep(0.6)
    policy.refresh()
    desc["load_average_after"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    desc["policy_under_load"] = seen
    return desc


def run_bench(repeat: int | None = None, quick: bool = False, stages: list[Stage] | None = None,
              volume: Volume | None = None, progress: Callable[[str], None] | None = None,
              load: bool = False, threads: str | int | None = None) -> dict:
    """Run the stages and return the report (a JSON-ready dict).

    repeat : timed runs of ``ours`` per stage (default 200, 5 with ``quick``), with the
        thread policy (:mod:`sonoservo.threads`: threads per call by size and free cores)
        and again with one thread (``ours_1thread_ms``); the reference runs
        ``max(3, repeat // 10)`` times (it is 10–50× slower; once in quick mode). Each
        figure is the median, p10, p90 and p99 (ms).
    quick : small synthetic volume and few runs — a smoke test, timings not meaningful.
    stages : subset to run (default :data:`STAGES`); volume : override the volume.
    progress : called with a line of text per stage (e.g. ``print``).
    load : after the quiet pass, run every stage again (``ours``, both thread settings)
        with a CPU-bound process pinned to another core (:class:`sonoservo.bench.load.CPULoad`,
        started and stopped here, also on errors): ``loaded_ms``, ``loaded_p99_ms``,
        ``loaded_1thread_ms``, ``loaded_1thread_p99_ms``; ``report["load"]`` says how.
    threads : thread policy for this run (``"auto"`` or a count, as ``SONOSERVO_THREADS``;
        default: the process's policy); restored afterwards.
    """
    import numba
    from threadpoolctl import threadpool_limits

    from sonoservo.threads import get_thread_policy, set_thread_policy

    if repeat is None:
        repeat = 5 if quick else 200
    if int(repeat) != repeat or repeat < 1:
        raise ValueError(f"repeat must be an integer ≥ 1, got {repeat!r}")
    repeat = int(repeat)
    stages = list(STAGES if stages is None else stages)
    old_policy = set_thread_policy(threads) if threads is not None else None
    try:
        if volume is None:
            volume, source = _bench_volume(quick)
        else:
            source = volume.source
        ctx = BenchContext(volume, source, pose_from_mm_deg(list(BENCH_POSE_MM_DEG)), quick)
        warm = 2 if quick else 10
        ref_repeat = 1 if quick else max(3, repeat // 10)
        ref_warm = 0 if quick else 2
        nthreads = numba.get_num_threads()
        rows, runs, load_desc = [], [], None
        with threadpool_limits(limits=1):
            for st in stages:
                run = st.setup(ctx)
                ours, one = _time_ours(run, repeat, warm, nthreads)
                ref = None
                if run.reference is not None:
                    ref = _stats(time_ms(run.reference, ref_repeat, warmup=ref_warm))
                rows.append(_quiet_row(st, run, ours, one, ref, nthreads, repeat, ref_repeat))
                runs.append(run)
                if progress is not None:
                    progress(_format_row(rows[-1]))
            if load:
                load_desc = _loaded_pass(stages, runs, rows, repeat, warm, nthreads, progress)
            info = machine_info()
        info["thread_policy"] = get_thread_policy().describe()
    finally:
        if old_policy is not None:
            set_thread_policy(old_policy)
    return {
        "machine": info,
        "volume": {"source": source, "shape_xyz": list(volume.shape_xyz),
                   "spacing_mm": [float(s) * 1e3 for s in volume.spacing]},
        "pose_mm_deg": list(BENCH_POSE_MM_DEG),
        "quick": bool(quick),
        "repeat": repeat,
        "load": load_desc,
        "stages": rows,
    }


def _fmt_ms(med, p99) -> str:
    if med is None:
        return "—"
    return f"{med:7.3f} / {p99:.3f}"


def _format_row(r: dict) -> str:
    ours = _fmt_ms(r["ours_ms"], r["ours_p99_ms"])
    one = _fmt_ms(r["ours_1thread_ms"], r["ours_1thread_p99_ms"])
    lo = _fmt_ms(r.get("loaded_ms"), r.get("loaded_p99_ms"))
    lo1 = _fmt_ms(r.get("loaded_1thread_ms"), r.get("loaded_1thread_p99_ms"))
    ref = _fmt_ms(r["scipy_ms"], r.get("scipy_p99_ms"))
    sp = f"{r['speedup']:6.1f}×" if r["speedup"] else "      —"
    tg = f"{r['target_ms']:.2f}" if r["target_ms"] else "—"
    ok = "" if r["meets_target"] is None else ("ok" if r["meets_target"] else "MISSED")
    return f"{r['name']:<38} {ours:>17} {one:>17} {lo:>17} {lo1:>17} {ref:>17} {sp} {tg:>6} {ok}"


def format_report(report: dict) -> str:
    """The report as a text table: median / p99 in ms per stage — ours (thread policy), ours
    with one thread, the same two under load (``--load``), the reference (scipy)."""
    m = report["machine"]
    v = report["volume"]
    spacing = "×".join(f"{s:.3g}" for s in v["spacing_mm"])
    load = ", ".join(f"{x:.2f}" for x in m["load_average"]) if m.get("load_average") else "n/a"
    nx, ny, nz = v["shape_xyz"]
    pol = m.get("thread_policy") or {}
    lines = [
        f"volume: {v['source']}, {nx}×{ny}×{nz} voxels of {spacing} mm",
        (f"machine: {m['cpu_model']} ({m['logical_cpus']} logical CPUs), numba {m['numba']} with "
         f"{m['numba_threads']} threads ({m['numba_threading_layer']}), BLAS 1 thread, load average {load}"),
        f"thread policy: {pol.get('mode', '?')} (SONOSERVO_THREADS; break-even {pol.get('break_even_samples')})",
    ]
    ld = report.get("load")
    if ld:
        la = ", ".join(f"{x:.2f}" for x in ld["load_average_start"] or [])
        seen = ld.get("policy_under_load") or {}
        lines.append(f"load: {ld['method']}; load average at its start {la}; the policy saw "
                     f"{seen.get('other_load_cores')} busy cores and chose {seen.get('free_threads')} thread(s)")
    lines.append(f"{'stage':<38} {'ours p50 / p99':>17} {'ours, 1 thread':>17} {'loaded':>17} "
                 f"{'loaded, 1 thread':>17} {'scipy p50 / p99':>17} {'speedup':>7} {'target':>6}")
    lines += [_format_row(r) for r in report["stages"]]
    lines.append("(ms: median / p99; 'ours' uses the thread policy, '1 thread' forces one)")
    if report.get("quick"):
        lines.append("(quick mode: small volume and few runs — the timings are a smoke test, not a measurement)")
    return "\n".join(lines)
