"""Fig. 8 of the paper: the matrix-array probe vs the single-plane methods from a far start
(:func:`fig8`)."""

from __future__ import annotations

import numpy as np

from sonoservo.features.sensor import FeatureConfig
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig, difference_image
from sonoservo.servo.stops import StopConfig
from sonoservo.studies import report as R
from sonoservo.studies.common import SensorPool, Setup, _pose_panels, _positioning, _row, _run_dict, _v6
from sonoservo.tasks.positioning import FIG8_START, PositioningConfig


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
               "series": [{"t": r.time_s, "y": np.maximum(r.visual_errors, 1e-3), "label": lab}
                          for lab, r in res.items()]},
              {"title": "‖translation error‖ (mm)", "ylabel": "mm",
               "series": [{"t": r.time_s, "y": np.linalg.norm(r.pose_errors[:, :3], axis=1), "label": lab}
                          for lab, r in res.items()]},
              {"title": "‖rotation error θu‖ (deg)", "ylabel": "deg",
               "series": [{"t": r.time_s, "y": np.linalg.norm(r.pose_errors[:, 3:], axis=1), "label": lab}
                          for lab, r in res.items()]}]
    rm = res["matrix"]
    panels += _pose_panels([("matrix", rm.time_s, rm.pose_errors)],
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
