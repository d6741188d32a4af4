"""The soak benchmark: a long simulated tracking run that checks memory and iteration time
(``sonoservo bench --soak SECONDS``; docs/METHOD.md §8.2).

:func:`run_soak` runs the tracking task of the paper's Fig. 9 (the sinusoidal motion, 25 Hz, the
Kalman feed-forward, the on-line gz estimator) for ``seconds`` of *simulated* time, e.g. 3600 s
= 90 000 iterations, and samples along the run, every ``every`` iterations,

- the resident memory: ``VmRSS`` of ``/proc/self/status`` (MiB; no psutil), and
- the wall-clock time (s), whence the mean loop time per iteration between two samples (ms),
  and the process's CPU time per iteration (ms: ``time.process_time``, which other processes on a
  shared machine do not inflate).

After the run the trace's own per-iteration step time (``iteration_ms``: the control tick, as the
task measures it) gives the median of the first and of the last 10 % of the iterations and a
slope (a line through the medians of ten equal blocks, ms per 10 000 iterations). The report also
states what the task keeps per iteration: its trace (allocated and filled once at the start, a
fixed size) and the servo's history (bounded, :data:`~sonoservo.servo.history.MAX_HISTORY_ROWS`).
Nothing here asserts on time: the figures are measured, for a person to read.

>>> rss_mib() > 0
True
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["rss_mib", "run_soak", "format_soak", "SOAK_MOTION"]

#: the soak's motion: the paper's Fig. 9 sinusoid from rest (periodic: a run of any length)
SOAK_MOTION = "sin:ty=7mm,tz=15mm,period=5s,phase=-90deg"


def rss_mib() -> float:
    """The resident memory of this process (``VmRSS`` of ``/proc/self/status``), MiB; NaN where
    /proc is not available."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0   # kB
    except OSError:
        pass
    return float("nan")


def _stats_ms(x: np.ndarray, step: int = 1) -> dict:
    """Median of the first and last 10 % of a time series (ms; one value every ``step``
    iterations), their ratio and the slope of a line through the medians of ten equal blocks
    (ms per 10 000 iterations)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n < 10:
        return {"n": n, "median": float(np.median(x)) if n else None}
    m = max(n // 10, 1)
    first, last = float(np.median(x[:m])), float(np.median(x[-m:]))
    blocks = np.array_split(x, 10)
    med = np.array([np.median(b) for b in blocks])
    centre = np.array([np.mean(np.arange(len(b))) for b in blocks]) + np.cumsum([0] + [len(b) for b in blocks[:-1]])
    slope = float(np.polyfit(centre, med, 1)[0]) * 10_000 / step
    return {"n": n, "median": round(float(np.median(x)), 4), "p99": round(float(np.percentile(x, 99)), 4),
            "first_10pct_median": round(first, 4), "last_10pct_median": round(last, 4),
            "last_over_first": round(last / first, 4) if first > 0 else None,
            "block_medians": [round(float(v), 4) for v in med],
            "slope_per_10000_iterations": round(slope, 5)}


def _check(seconds, every):
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and 1.0 <= seconds <= 86_400.0):
        raise ValueError(f"soak seconds must be 1 to 86400 s of simulated time, got {seconds!r}")
    if not (isinstance(every, int) and every >= 25 and every % 25 == 0):
        raise ValueError(f"soak sample interval must be a multiple of 25 iterations ≥ 25, got {every!r}")


def run_soak(seconds: float = 3600.0, every: int = 1000, quick: bool = False, volume=None,
             config=None, echo=None, timing=None, predict: str = "none") -> dict:
    """Run the soak (module docstring) for ``seconds`` of simulated time (s, 1 to 86 400) with a
    sample every ``every`` iterations (a multiple of 25: the task's progress calls). ``quick``: the
    small phantom and a 90×90 probe (a smoke test); ``timing`` (a TimingConfig) and ``predict``:
    the delayed loop (docs/MODEL.md §12); ``volume``/``config`` (a TrackingConfig whose duration is
    replaced) override the defaults; ``echo(text)`` prints the progress. Returns the
    JSON-ready report: ``samples`` (iteration, rss_mib, wall_s, loop_ms, cpu_ms), ``rss_mib``
    (first, last, max, growth), ``iteration_ms`` (the trace's step time), ``loop_ms`` (wall clock
    per iteration between samples) and ``cpu_ms`` (CPU time per iteration between samples): first
    and last 10 % medians and slope; ``stores``; ``tracking``.

    >>> r = run_soak(4.0, every=25, quick=True)                 # doctest: +SKIP
    >>> sorted(r["rss_mib"])                                     # doctest: +SKIP
    ['first', 'growth', 'growth_after_first_10pct', 'last', 'max']
    """
    import dataclasses

    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.imaging.probes import Probe2D
    from sonoservo.servo.history import HISTORY_COLUMNS, MAX_HISTORY_ROWS
    from sonoservo.tasks.tracking import TRACE_COLUMNS, TrackingConfig, run_tracking

    _check(seconds, every)
    seconds = float(seconds)
    if config is None:
        config = TrackingConfig(motion=SOAK_MOTION, kalman=True, timing=timing, predict=predict,
                                **({"probe_model": Probe2D(width=90, height=90, roi_size=(60, 80))}
                                   if quick else {}))
    cfg = dataclasses.replace(config, duration=seconds)
    vol = volume if volume is not None else default_phantom("small" if quick else "default")
    samples = {"iteration": [], "rss_mib": [], "wall_s": [], "loop_ms": [], "cpu_ms": []}
    state = {"t0": None, "k": None, "w": None, "c": None}

    def progress(k, C):
        now, cpu = time.perf_counter(), time.process_time()
        if state["t0"] is None:
            state["t0"] = now
        if k % every:
            return
        dk = k - state["k"] if state["k"] is not None else 0
        loop = (now - state["w"]) / dk * 1e3 if dk > 0 else None
        cpu_it = (cpu - state["c"]) / dk * 1e3 if dk > 0 else None
        state["k"], state["w"], state["c"] = k, now, cpu
        samples["iteration"].append(int(k))
        samples["rss_mib"].append(round(rss_mib(), 3))
        samples["wall_s"].append(round(now - state["t0"], 4))
        samples["loop_ms"].append(None if loop is None else round(loop, 4))
        samples["cpu_ms"].append(None if cpu_it is None else round(cpu_it, 4))
        if echo is not None and k % (every * 10) == 0:
            echo(f"  iteration {k}: RSS {samples['rss_mib'][-1]:.1f} MiB, {samples['wall_s'][-1]:.0f} s")

    t_start = time.perf_counter()
    rss_before = rss_mib()
    r = run_tracking(vol, cfg, progress=progress)
    wall = time.perf_counter() - t_start
    rss_after = rss_mib()
    tr = r.trace
    col = {c: i for i, c in enumerate(TRACE_COLUMNS)}
    ph = tr[:, col["phase"]] == 1
    step_ms = tr[ph, col["iteration_ms"]]
    err = np.linalg.norm(tr[ph][:, col["tx_mm"]:col["tx_mm"] + 3], axis=1)
    rss = np.array(samples["rss_mib"], float)
    loops = np.array([x for x in samples["loop_ms"] if x is not None], float)
    cpus = np.array([x for x in samples["cpu_ms"] if x is not None], float)
    rows = len(tr)
    return {
        "kind": "soak", "simulated_s": seconds, "period_s": cfg.period, "iterations": int(r.iterations),
        "sample_every": every, "quick": bool(quick), "wall_s": round(wall, 3),
        "motion": repr(cfg.motion), "gradient": cfg.features.gradient, "kalman": bool(cfg.kalman),
        "timing": r.extra.get("timing"), "predict": cfg.predict,
        "samples": samples,
        "rss_mib": {"first": float(rss[0]), "last": float(rss[-1]), "max": float(rss.max()),
                    "growth": round(float(rss[-1] - rss[0]), 3),
                    "growth_after_first_10pct": round(float(rss[-1] - rss[len(rss) // 10]), 3)} if len(rss) else None,
        "rss_mib_before_after_run": [round(rss_before, 3), round(rss_after, 3)],
        "iteration_ms": _stats_ms(step_ms),
        "loop_ms": _stats_ms(loops, every),
        "cpu_ms": _stats_ms(cpus, every),
        "stores": {"trace_rows": rows, "trace_columns": len(TRACE_COLUMNS),
                   "trace_mib": round(rows * len(TRACE_COLUMNS) * 8 / 2**20, 3),
                   "trace_note": "allocated and filled once before the loop (fixed size); copied once at the end",
                   "history_max_rows": MAX_HISTORY_ROWS,
                   "history_max_mib": round(MAX_HISTORY_ROWS * len(HISTORY_COLUMNS) * 8 / 2**20, 3)},
        "tracking": {"lost": bool(r.lost), "reason": r.reason.value if r.reason is not None else None,
                     "max_translation_error_mm": round(float(err.max()), 4) if len(err) else None,
                     "rms_translation_error_mm": round(float(np.sqrt(np.mean(err * err))), 4) if len(err) else None},
    }


def format_soak(rep: dict) -> str:
    """The soak's summary, a few lines (MiB, ms)."""
    rs, it, lp = rep["rss_mib"] or {}, rep["iteration_ms"], rep["loop_ms"]
    st, tk = rep["stores"], rep["tracking"]
    key = "slope_per_10000_iterations" if "slope_per_10000_iterations" in it else None
    tm = rep.get("timing")
    delayed = "" if not tm else (f" (delayed loop: {tm['latency_ms']:g} ms latency, image rate "
                                 f"{tm['image_rate_hz'] or 1 / rep['period_s']:g} Hz, drop {tm['drop']:g}, "
                                 f"predict {rep['predict']})")
    lines = [f"soak{delayed}: {rep['simulated_s']:g} s simulated, {rep['iterations']} iterations at "
             f"{1 / rep['period_s']:g} Hz in {rep['wall_s']:.0f} s of wall time ({len(rep['samples']['iteration'])} samples, "
             f"every {rep['sample_every']} iterations)"]
    if rs:
        lines.append(f"  RSS (VmRSS): first {rs['first']:.1f} MiB, last {rs['last']:.1f}, max {rs['max']:.1f}, "
                     f"growth {rs['growth']:+.1f} MiB ({rs['growth_after_first_10pct']:+.1f} after the first 10 %)")
    if key is not None:
        lines.append(f"  step time (trace iteration_ms): median of the first 10 % {it['first_10pct_median']:.3f} ms, "
                     f"of the last 10 % {it['last_10pct_median']:.3f} ms, slope {it[key]:+.4f} ms per 10 000 iterations")
    for name, d in (("loop time (wall clock between samples)", lp),
                    ("CPU time of the process per iteration (between samples; insensitive to other load)",
                     rep["cpu_ms"])):
        if "first_10pct_median" in d:
            lines.append(f"  {name}: first 10 % {d['first_10pct_median']:.3f} ms, last 10 % "
                         f"{d['last_10pct_median']:.3f} ms, slope {d['slope_per_10000_iterations']:+.4f} ms per "
                         f"10 000 iterations")
    lines.append(f"  kept per iteration: trace {st['trace_rows']} × {st['trace_columns']} float64 = "
                 f"{st['trace_mib']:.1f} MiB (allocated at the start), servo history bounded at "
                 f"{st['history_max_rows']} rows ({st['history_max_mib']:.1f} MiB)")
    lines.append(f"  tracking: {'lost' if tk['lost'] else 'tracked'} ({tk['reason']}), max translation error "
                 f"{tk['max_translation_error_mm']} mm, RMS {tk['rms_translation_error_mm']} mm")
    return "\n".join(lines)
