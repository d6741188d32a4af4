"""Fig. 9–10 of the paper: tracking a sinusoidal motion with the 2-D probe — λ, L̂ current vs
L_s*, the Kalman feed-forward — and the out-of-plane gradient of one pixel (:func:`fig9`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sonoservo.features.sensor import DEFAULT_SMOOTHING, FeatureConfig
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig
from sonoservo.studies import report as R
from sonoservo.studies.common import _TC, SensorPool, Setup, _mm, _pose_panels, _row, _track_dict
from sonoservo.tasks.tracking import FIG9_MOTION, TrackingConfig, run_tracking


FIG9_VARIANTS_FULL = tuple((lam, m, k) for lam in (1.5, 10.0) for m in ("current", "desired") for k in (False, True))

FIG9_VARIANTS_QUICK = ((1.5, "current", False), (1.5, "desired", False), (10.0, "current", False),
                       (10.0, "current", True))


def _variant_label(lam, m, k):
    return f"λ={lam:g}, {'L̂ on-line' if m == 'current' else 'L_s*'}{', Kalman' if k else ''}"


def _fig9_runs(volume: Volume, sensor, fc: FeatureConfig, variants, dur: float, log) -> tuple[dict, dict]:
    """The tracking variants (λ, matrix, Kalman) of Fig. 9: their results and JSON summaries."""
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
    return res, runs


def _fig9_from_rest(volume: Volume, sensor, fc: FeatureConfig, dur: float, log) -> dict:
    """The same motion from rest (phase −90°: the tissue at an extreme at t = 0), λ = 10, L_s*,
    without and with the Kalman feed-forward: {kalman: summary}."""
    rest = {}
    for k in (False, True):
        cfg = TrackingConfig(probe="2d", features=fc, control=ControlConfig(gain=10.0, matrix="desired"),
                             motion=FIG9_MOTION + ",phase=-90deg", duration=dur, period=0.04, kalman=k)
        rest[k] = _track_dict(run_tracking(volume, cfg, sensor=sensor))
        log(f"  fig9 from rest, λ=10, L_s*{', Kalman' if k else ''}: max ‖t‖ error "
            f"{rest[k]['max_translation_error_mm']:.3f} mm")
    return rest


def _fig9_plot(d: Path, res: dict, runs: dict, dur: float):
    """The Fig. 9 plot (visual error, translation error norm, the motion, the pose error of the
    best variant); returns (its path, the best (label, summary))."""
    panels = [{"title": "visual error C", "ylabel": "grey levels",
               "series": [{"t": r.column("time_s"), "y": r.column("visual_error"), "label": lab}
                          for lab, r in res.items()]},
              {"title": "‖translation error‖ w.r.t. the target (mm)", "ylabel": "mm", "logy": True,
               "series": [{"t": r.column("time_s"),
                           "y": np.maximum(np.linalg.norm(np.stack([r.column(a) for a in ("tx_mm", "ty_mm", "tz_mm")],
                                                                    1), axis=1), 1e-4), "label": lab}
                          for lab, r in res.items()]}]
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
    return p1, best


def _fig10(d: Path, res: dict, runs: dict):
    """Fig. 10: gz of one pixel, from the paper's run if it tracked, else the first tracked
    on-line run (runs without the feed-forward first: with it the probe barely moves relative
    to the tissue, and gz rightly stops updating). Returns (the plot's path, the figures)."""
    ref_lab = _variant_label(1.5, "current", False)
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
    return p10, fig10


def _fig9_paper_rows(runs: dict, best) -> list[dict]:
    """The rows on the paper's claims: λ = 1.5 with L̂ on-line, L_s* vs L̂, and our best variant."""
    rows = []
    a = runs.get(_variant_label(1.5, "current", False))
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
                         "(docs/MODEL.md §7 note): 0.2 mm is out of reach without prediction"))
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
    return rows


def _fig9_kalman_rows(res: dict, runs: dict, rest: dict) -> list[dict]:
    """The rows on the Kalman feed-forward at λ = 10 with L_s* (beyond the paper), when both
    runs are in the variants."""
    rows = []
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
    return rows


def _fig10_row(fig10: dict) -> dict:
    """The Fig. 10 row: gz updated only when the probe moves enough."""
    upd_frac, sp_u, sp_n = (fig10["updated_fraction"], fig10["mean_abs_vz_updated_mm_s"],
                            fig10["mean_abs_vz_not_updated_mm_s"])
    return _row("Fig. 10", "gz updated only when the probe moves enough", "intermittent updates",
                f"updated in {100 * upd_frac:.0f} % of the iterations; mean |v_z| "
                f"{'–' if sp_u is None else f'{sp_u:.1f}'} mm/s when updated vs "
                f"{'–' if sp_n is None else f'{sp_n:.1f}'} mm/s otherwise",
                "matches" if (0 < upd_frac < 1 and sp_u is not None and sp_n is not None and sp_u > sp_n)
                else "partly",
                f"run {fig10['run']} ({fig10['tracked_time_s']:.1f} s tracked); v_z the commanded elevation speed; "
                "the estimator updates after one pixel of elevation motion since its last update "
                "(keyframe reference, ours)")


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
    res, runs = _fig9_runs(volume, sensor, fc, variants, dur, log)
    rest = _fig9_from_rest(volume, sensor, fc, dur, log)
    p1, best = _fig9_plot(d, res, runs, dur)
    p10, fig10 = _fig10(d, res, runs)
    rows = _fig9_paper_rows(runs, best) + _fig9_kalman_rows(res, runs, rest) + [_fig10_row(fig10)]
    return {"name": "fig9", "title": "Fig. 9–10 — tracking a moving volume with a 2-D probe",
            "figures": {"runs": runs, "fig10": fig10,
                        "from_rest_lambda10_desired": {"motion": FIG9_MOTION + ",phase=-90deg",
                                                       "no_kalman": rest[False], "kalman": rest[True]}},
            "rows": rows,
            "plots": {"tracking": setup.rel(p1), "Fig. 10, gz of one pixel": setup.rel(p10)},
            "settings": {"motion": FIG9_MOTION, "duration_s": dur, "period_s": 0.04,
                         "variants": " | ".join(_variant_label(*v) for v in variants),
                         "smoothing_mm": fc.smoothing[-1] * 1e3, "n_ls": fc.n_ls, "beta": fc.beta}}
