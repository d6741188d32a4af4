"""Fig. 6 of the paper: e–f, the 2-D probe with the on-line gradient (:func:`fig6ef`); g–j,
the motorized probe with weighted vs non-weighted filters (:func:`fig6gj`)."""

from __future__ import annotations

import numpy as np

from sonoservo.features.sensor import FeatureConfig
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig, difference_image
from sonoservo.servo.stops import StopConfig
from sonoservo.studies import report as R
from sonoservo.studies.common import (
    SensorPool,
    Setup,
    _fmt_time,
    _pose_panels,
    _positioning,
    _row,
    _run_dict,
    _sig,
    _v6,
    directness,
    settle_iteration,
)
from sonoservo.tasks.positioning import FIG6_START, PositioningConfig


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
               "series": [{"t": rd.time_s, "y": np.maximum(rd.visual_errors, 1e-3),
                           "label": f"σ = {_sig(sig_default)} mm"},
                          {"t": rr.time_s, "y": np.maximum(rr.visual_errors, 1e-3), "label": "σ = 0 (raw)"}]}]
    panels += _pose_panels([(f"σ={_sig(sig_default)}", rd.time_s, rd.pose_errors)])
    panels += _pose_panels([("σ=0", rr.time_s, rr.pose_errors)],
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
             "with our Gaussian pre-filter (docs/MODEL.md §6.5), not the paper's raw intensities"),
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
def _sign_patterns(n: int) -> list[np.ndarray]:
    """``n`` of the 64 sign patterns of a 6-vector (±1 per axis), in a fixed
    shuffled order (seed 0), so that a small n still mixes the axes."""
    allp = np.array([[1.0 if (i >> b) & 1 == 0 else -1.0 for b in range(6)] for i in range(64)])
    order = np.random.default_rng(0).permutation(64)
    return [allp[i] for i in order[:max(1, min(int(n), 64))]]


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
        dt_, dr_ = directness(r.pose_errors, r.final_pose_error)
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
            k = settle_iteration(r.pose_errors, r.final_pose_error)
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
               "series": [{"t": rw.time_s, "y": np.maximum(rw.visual_errors, 1e-3), "label": "weighted"},
                          {"t": ru.time_s, "y": np.maximum(ru.visual_errors, 1e-3), "label": "non-weighted",
                           "style": "--"}]}]
    panels += _pose_panels([("weighted", rw.time_s, rw.pose_errors),
                            ("non-weighted", ru.time_s, ru.pose_errors)])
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
