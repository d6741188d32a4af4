"""The summary of a convergence-domain study (:func:`summarize`: per-cell counts and times, the
acceptance fractions), its text table (:func:`format_table`) and its heat maps
(:func:`plot_domain`, as the paper's Fig. 7)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sonoservo.studies.domain_store import OUTCOMES

#: cells (t ≤ mm, r ≤ deg) whose converged fraction the acceptance criteria name (docs/MODEL.md §7 Fig. 7)
ACCEPTANCE_REGIONS = ((10.0, 14.0), (5.0, 8.0), (20.0, 30.0), (30.0, 30.0))

if TYPE_CHECKING:
    from sonoservo.studies.domain import DomainSettings


def format_table(summary: dict) -> str:
    """A text table: rotations (rows, largest on top) × translations (columns) of
    'rate% mean-time' per cell, then the acceptance fractions."""
    ts, rs = summary["translations_mm"], summary["rotations_deg"]
    cells = {(c["t_mm"], c["r_deg"]): c for c in summary["cells"]}
    w = 12
    lines = [(f"convergence domain: probe {summary['probe']}, gradient {summary['gradient']}, "
              f"{summary['runs']}/{summary['expected_runs']} runs "
              f"({summary['converged']} converged, {summary['local_minimum']} local minimum, "
              f"{summary['diverged']} diverged"
              + (f", {summary['start_outside']} started outside the volume, not counted"
                 if summary.get("start_outside") else "") + ")"),
             ("cell: converged % (mean time to converge s); rows: rotation per axis (deg), "
              "columns: translation per axis (mm)"),
             "r\\t".rjust(6) + "".join(f"{t:g}".rjust(w) for t in ts)]
    for r in reversed(rs):
        s = f"{r:g}".rjust(6)
        for t in ts:
            c = cells[(t, r)]
            if not c["n"]:
                s += "-".rjust(w)
                continue
            tm = f"({c['mean_time_s']:.1f})" if c["mean_time_s"] is not None else "(-)"
            s += f"{100 * c['rate']:.0f}% {tm}".rjust(w)
        lines.append(s)
    outside = [c for c in summary["cells"] if c.get("start_outside")]
    if outside:
        lines.append("starts outside the volume (more of the start's ROI outside than the run's limit; not "
                     "counted): " + ", ".join(f"{c['t_mm']:g} mm × {c['r_deg']:g}°: {c['start_outside']} of "
                                              f"{c['runs']}" for c in outside))
    for name, a in summary["acceptance"].items():
        fr = "n/a" if a["fraction"] is None else f"{100 * a['fraction']:.1f} %"
        short = ("" if a.get("grid_reaches", True) or not a["n"] else
                 f"; the grid stops at {max(ts):g} mm / {max(rs):g} deg, short of this region")
        out = f", {a['start_outside']} starts outside not counted" if a.get("start_outside") else ""
        lines.append(f"converged {name.replace('_', ' ')}: {fr} ({a['converged']}/{a['n']} runs, "
                     f"{a['cells']} cells{out}{short})")
    return "\n".join(lines)


def plot_domain(summary: dict, path) -> Path:
    """Heat maps of the domain (as Fig. 7): (a) convergence rate annotated with the mean
    time to converge; (b) the mean time to converge (colour) in cells where at least half
    the runs converged, else orange (local minimum) or brown (diverged), whichever is more
    frequent. Writes ``path`` (PNG)."""
    from matplotlib.colors import ListedColormap

    from sonoservo.tasks.plots import _plt

    plt = _plt()
    ts, rs = summary["translations_mm"], summary["rotations_deg"]
    nt, nr = len(ts), len(rs)
    rate = np.full((nr, nt), np.nan)
    mtime = np.full((nr, nt), np.nan)
    major = np.full((nr, nt), -1)
    for c in summary["cells"]:
        i, j = rs.index(c["r_deg"]), ts.index(c["t_mm"])
        if c["n"]:
            rate[i, j] = c["rate"]
            if c["converged"] >= 0.5 * c["n"]:
                major[i, j] = 0
            else:
                major[i, j] = 1 if c["local_minimum"] >= c["diverged"] else 2
            if c["mean_time_s"] is not None:
                mtime[i, j] = c["mean_time_s"]
    fig, axes = plt.subplots(1, 2, figsize=(max(10.0, 4.0 + 1.1 * nt), max(3.8, 1.8 + 0.45 * nr)), squeeze=False)
    ax = axes[0, 0]
    im = ax.imshow(rate * 100, origin="lower", cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    fig.colorbar(im, ax=ax, label="converged (%)")
    fs = 8 if max(nt, nr) <= 8 else 6
    for i in range(nr):
        for j in range(nt):
            if np.isfinite(rate[i, j]):
                txt = f"{100 * rate[i, j]:.0f}%"
                if np.isfinite(mtime[i, j]):
                    txt += f"\n{mtime[i, j]:.1f}s"
                ax.text(j, i, txt, ha="center", va="center", fontsize=fs)
    ax.set_title("(a) converged (%), mean time to converge (s)", fontsize=9)
    ax2 = axes[0, 1]
    tmax = np.nanmax(mtime) if np.any(np.isfinite(mtime)) else 1.0
    tim = np.where(major == 0, mtime, np.nan)
    im2 = ax2.imshow(tim, origin="lower", cmap="viridis", vmin=0, vmax=max(tmax, 1e-3), aspect="auto")
    fig.colorbar(im2, ax=ax2, label="time to converge (s)")
    cat = np.where(major == 1, 0.0, np.where(major == 2, 1.0, np.nan))
    ax2.imshow(cat, origin="lower", cmap=ListedColormap(["#ff8c00", "#8b4513"]), vmin=0, vmax=1, aspect="auto")
    ax2.set_title("(b) time to converge where ≥ 50 % of the runs converge,\nelse the more frequent failure",
                  fontsize=9)
    from matplotlib.patches import Patch

    ax2.legend(handles=[Patch(color="#ff8c00", label="local minimum"), Patch(color="#8b4513", label="diverged")],
               loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8, frameon=False)
    for a in (ax, ax2):
        a.set_xticks(range(nt), [f"{t:g}" for t in ts])
        a.set_yticks(range(nr), [f"{r:g}" for r in rs])
        a.set_xlabel("translation error per axis (mm)")
        a.set_ylabel("rotation error per axis (deg)")
    fig.suptitle(f"Convergence domain: {summary['probe']} probe, {summary['gradient']} gradient, "
                 f"{summary['runs']} runs", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summarize(rows: list[dict], settings: DomainSettings) -> dict:
    """Per-cell counts and times, the acceptance fractions and the overall figures."""
    cells = []
    by = {}
    for r in rows:
        by.setdefault((round(r["t_mm"] * 1000), round(r["r_deg"] * 1000)), []).append(r)
    for t in settings.translations_mm:
        for rd in settings.rotations_deg:
            rs = by.get((round(t * 1000), round(rd * 1000)), [])
            c = {o: sum(1 for r in rs if r["outcome"] == o) for o in OUTCOMES}
            tt = [r["time_to_converge_s"] for r in rs
                  if r["outcome"] == "converged" and np.isfinite(r["time_to_converge_s"])]
            n = len(rs) - c["start_outside"]   # the runs counted: starts inside the volume
            cells.append({"t_mm": t, "r_deg": rd, "n": n, "runs": len(rs), **c,
                          "rate": c["converged"] / n if n else None,
                          "mean_time_s": float(np.mean(tt)) if tt else None,
                          "max_time_s": float(np.max(tt)) if tt else None,
                          "mean_wall_s": float(np.mean([r["wall_s"] for r in rs])) if rs else None})
    acc = {}
    t_top = max(settings.translations_mm, default=0.0)
    r_top = max(settings.rotations_deg, default=0.0)
    for tm, rm in ACCEPTANCE_REGIONS:
        sel = [c for c in cells if c["t_mm"] <= tm + 1e-9 and c["r_deg"] <= rm + 1e-9]
        n = sum(c["n"] for c in sel)
        k = sum(c["converged"] for c in sel)
        rates = [c["rate"] for c in sel if c["n"]]
        acc[f"up_to_{tm:g}mm_{rm:g}deg"] = {"cells": len(sel), "n": n, "converged": k,
                                              "start_outside": sum(c["start_outside"] for c in sel),
                                              "fraction": k / n if n else None,
                                              "worst_cell_rate": min(rates) if rates else None,
                                              # False: the grid stops short of this region's corner,
                                              # so its figure covers a smaller region
                                              "grid_reaches": bool(t_top >= tm - 1e-9 and r_top >= rm - 1e-9)}
    n = sum(c["runs"] for c in cells)
    walls = [r["wall_s"] for r in rows]
    ttc = [r["time_to_converge_s"] for r in rows if r["outcome"] == "converged"
           and np.isfinite(r["time_to_converge_s"])]
    b = settings.base
    return {
        "probe": b.probe, "gradient": b.features.gradient,
        "smoothing_mm": [s * 1e3 for s in b.features.smoothing],
        "intensity_noise_variance": b.intensity_noise,
        "pose_noise_mm_deg": [b.pose_noise[0] * 1e3, float(np.rad2deg(b.pose_noise[1]))],
        "calibration_error_mm_deg": [float(x) for x in np.concatenate(
            [np.asarray(b.calibration_error[:3]) * 1e3, np.rad2deg(b.calibration_error[3:])])],
        "calibration_signs": settings.calibration_signs,
        "converged_within_mm_deg": [settings.converged_mm, settings.converged_deg],
        "max_iter": b.stop.max_iter, "period_s": b.period,
        "translations_mm": list(settings.translations_mm), "rotations_deg": list(settings.rotations_deg),
        "trials": settings.trials, "runs": n, "expected_runs": len(cells) * settings.trials,
        "converged": sum(c["converged"] for c in cells),
        "local_minimum": sum(c["local_minimum"] for c in cells),
        "diverged": sum(c["diverged"] for c in cells),
        "start_outside": sum(c["start_outside"] for c in cells),
        "mean_wall_s_per_run": float(np.mean(walls)) if walls else None,
        "mean_cpu_s_per_run": float(np.mean([r["cpu_s"] for r in rows])) if rows else None,
        "time_to_converge_s": ({"median": float(np.median(ttc)), "p90": float(np.percentile(ttc, 90)),
                                "max": float(np.max(ttc))} if ttc else None),
        "global_stage": _stage_summary(rows, settings),
        "acceptance": acc,
        "cells": cells,
    }


def _stage_summary(rows, settings) -> dict | None:
    """The global stage's figures over the runs (None without a stage)."""
    if settings.global_stage == "none":
        return None
    st = [r for r in rows if r.get("stage_kept") in ("yes", "no")]
    if not st:
        return {"stage": settings.global_stage, "runs": 0}

    def q(name):
        v = np.array([r[name] for r in st], float)
        v = v[np.isfinite(v)]
        return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))} if v.size else None

    return {"stage": settings.global_stage, "runs": len(st), "kept": sum(r["stage_kept"] == "yes" for r in st),
            "motion_time_s": q("stage_time_s"), "compute_s": q("stage_compute_s"),
            "handover_mm": q("handover_mm"), "handover_deg": q("handover_deg")}
