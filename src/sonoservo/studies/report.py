"""Plots and the Markdown report of ``sonoservo reproduce`` (see :mod:`.reproduce`).

Nothing here runs a servo loop: the functions take the dicts the experiments return
(figures, table rows, plot paths relative to the output folder) and write files.

A table row is a dict with the keys of :data:`ROW_KEYS`: ``experiment`` (the paper's
figure or section), ``quantity``, ``paper`` (its reported value, docs/MODEL.md §7–8), ``ours``,
``status`` (one of :data:`STATUSES`) and ``note``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from sonoservo.tasks.results import json_default  # the one encoder (re-exported)

__all__ = [
    "ROW_KEYS",
    "STATUSES",
    "json_default",
    "markdown_table",
    "plot_panels",
    "text_table",
    "write_report",
    "write_results_json",
]

ROW_KEYS = ("experiment", "quantity", "paper", "ours", "status", "note")
#: how our value compares with the paper's: matches, partly, MISSES, or info (no figure to compare)
STATUSES = ("matches", "partly", "MISSES", "info", "failed")


# ----------------------------------------------------------------------------------------
# plots
# ----------------------------------------------------------------------------------------
def plot_panels(path, panels: list[dict], title: str | None = None, ncols: int | None = None,
                panel_size=(4.6, 3.3)) -> Path:
    """One figure of several panels of curves against time; writes ``path`` (PNG).

    Each panel: ``{"title", "ylabel", "xlabel" (default "time (s)"), "series": [{"t", "y",
    "label", "style" (matplotlib format, optional), "color" (optional)}], "vlines": [x …],
    "hlines": [y …], "logy": bool, "markers": [{"t", "y", "label"}]}`` (markers: scatter).
    """
    from sonoservo.tasks.plots import _plt

    plt = _plt()
    n = len(panels)
    if n == 0:
        raise ValueError("plot_panels: no panel")
    ncols = ncols or min(n, 3)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(panel_size[0] * ncols, panel_size[1] * nrows),
                             squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= n:
            ax.set_axis_off()
            continue
        p = panels[i]
        for s in p.get("series", []):
            kw = {"label": s.get("label")}
            if s.get("color") is not None:
                kw["color"] = s["color"]
            args = (s["t"], s["y"]) + ((s["style"],) if s.get("style") else ())
            ax.plot(*args, lw=s.get("lw", 1.3), **kw)
        for m in p.get("markers", []):
            ax.scatter(m["t"], m["y"], s=m.get("size", 9), label=m.get("label"), color=m.get("color", "k"),
                       zorder=3)
        for x in p.get("vlines", []):
            ax.axvline(x, color="0.4", ls=":", lw=1)
        for y in p.get("hlines", []):
            ax.axhline(y, color="0.4", ls=":", lw=1)
        if p.get("logy"):
            ax.set_yscale("log")
        ax.set_xlabel(p.get("xlabel", "time (s)"))
        ax.set_ylabel(p.get("ylabel", ""))
        ax.set_title(p.get("title", ""), fontsize=9)
        ax.grid(alpha=0.3)
        if any(s.get("label") for s in p.get("series", [])) or p.get("markers"):
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------
# tables
# ----------------------------------------------------------------------------------------
def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown_table(rows: list[dict]) -> str:
    """The results table in Markdown: experiment | quantity | paper's value | ours | status | note."""
    head = "| experiment | quantity | paper's value | ours | status | note |\n|---|---|---|---|---|---|"
    lines = [head]
    for r in rows:
        lines.append("| " + " | ".join(_cell(r.get(k, "")) for k in ROW_KEYS) + " |")
    return "\n".join(lines)


def text_table(rows: list[dict], width: int = 160) -> str:
    """A plain-text version of the table for the terminal (notes cut to fit ``width``)."""
    cols = ("experiment", "quantity", "paper", "ours", "status")
    w = {c: max([len(c)] + [len(str(r.get(c, ""))) for r in rows]) for c in cols}
    w["quantity"] = min(w["quantity"], 34)
    w["paper"] = min(w["paper"], 34)
    w["ours"] = min(w["ours"], 44)

    def fit(s, n):
        s = str(s)
        return s if len(s) <= n else s[: n - 1] + "…"

    out = ["  ".join(c.ljust(w[c]) for c in cols)]
    out.append("  ".join("-" * w[c] for c in cols))
    for r in rows:
        out.append("  ".join(fit(r.get(c, ""), w[c]).ljust(w[c]) for c in cols))
    return "\n".join(x[:width] for x in out)


# ----------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------
def _no_nan(o):
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, (np.floating,)) and not np.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _no_nan(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_no_nan(v) for v in o]
    if isinstance(o, np.ndarray):
        return _no_nan(o.tolist())
    return o


def write_results_json(path, results: dict) -> Path:
    """DIR/results.json: every figure of every experiment (NaN written as null)."""
    path = Path(path)
    path.write_text(json.dumps(_no_nan(results), indent=2, default=json_default, ensure_ascii=False) + "\n")
    return path


def _fmt_s(x) -> str:
    return "–" if x is None else f"{x:.1f} s"


def write_report(out, results: dict) -> Path:
    """DIR/report.md: the table, then one section per experiment (settings, wall time, plots
    as relative image links), then the machine. ``results`` is what
    :func:`~sonoservo.studies.reproduce.run_reproduce` assembles."""
    out = Path(out)
    exps = results["experiments"]
    rows = [r for name in results["order"] for r in exps[name].get("rows", [])]
    m = results.get("machine", {})
    L = ["# sonoservo: reproduction of Nadeau & Krupa (IEEE T-RO 2013)", ""]
    L.append(f"Mode: **{'quick' if results['settings'].get('quick') else 'full'}**; volume: "
             f"`{results['settings'].get('volume_id')}`; experiments: {', '.join(results['order'])}; "
             f"total wall time {_fmt_s(results.get('wall_s'))}.")
    L.append("")
    L.append("The paper's values are those of docs/MODEL.md §7–8 (its simulation section and robotic "
             "experiments); ours are measured on the volume above, in simulation. *status*: "
             "`matches` — our value meets the paper's; `partly` — the qualitative claim holds but "
             "not the figure (or the reverse); `MISSES` — it does not; `info` — no value to compare.")
    L.append("")
    L.append(markdown_table(rows))
    L.append("")
    L.append("Wall times were measured on a machine shared with other work: they are elapsed "
             "times, not a benchmark (CPU times are given beside them).")
    L.append("")
    for name in results["order"]:
        e = exps[name]
        L.append(f"## {e.get('title', name)}")
        L.append("")
        if e.get("error"):
            L.append(f"**This experiment failed**: `{e['error']}`")
            L.append("")
            continue
        cpu = f"CPU {_fmt_s(e.get('cpu_s'))}"
        if e.get("workers_cpu_s") is not None:
            cpu += f" here, {_fmt_s(e['workers_cpu_s'])} in the workers' runs"
        L.append(f"Wall time {_fmt_s(e.get('wall_s'))} ({cpu}).")
        L.append("")
        if e.get("description"):
            L.append(e["description"])
            L.append("")
        st = e.get("settings")
        if st:
            L.append("Settings: " + "; ".join(f"{k} = {_short(v)}" for k, v in st.items()) + ".")
            L.append("")
        for txt in e.get("text", []):
            L.append("```")
            L.append(txt)
            L.append("```")
            L.append("")
        for label, rel in e.get("plots", {}).items():
            L.append(f"![{label}]({rel})")
            L.append("")
    L.append("## Machine")
    L.append("")
    for k, v in m.items():
        L.append(f"- {k}: {v}")
    L.append("")
    path = out / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_short(x) for x in v) + ")"
    return str(v)
