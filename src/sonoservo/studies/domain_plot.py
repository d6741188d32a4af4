"""The text table (:func:`format_table`) and the heat maps (:func:`plot_domain`, as the
paper's Fig. 7) of a convergence-domain summary (:func:`.domain.summarize`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def format_table(summary: dict) -> str:
    """A text table: rotations (rows, largest on top) × translations (columns) of
    'rate% mean-time' per cell, then the acceptance fractions."""
    ts, rs = summary["translations_mm"], summary["rotations_deg"]
    cells = {(c["t_mm"], c["r_deg"]): c for c in summary["cells"]}
    w = 12
    lines = [(f"convergence domain: probe {summary['probe']}, gradient {summary['gradient']}, "
              f"{summary['runs']}/{summary['expected_runs']} runs "
              f"({summary['converged']} converged, {summary['local_minimum']} local minimum, "
              f"{summary['diverged']} diverged)"),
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
    for name, a in summary["acceptance"].items():
        fr = "n/a" if a["fraction"] is None else f"{100 * a['fraction']:.1f} %"
        lines.append(f"converged {name.replace('_', ' ')}: {fr} ({a['converged']}/{a['n']} runs, "
                     f"{a['cells']} cells)")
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
