"""Beyond the paper: the servo under a real scanner's acquisition effects (docs/MODEL.md
§10–§11), each effect with the robust options off (the paper's law) and on (:func:`effects`).

Cases (``CASES``): an effect (an ``--imaging`` spec), a task, and the robust options that
answer it —

- gain drift ±6 dB (10 s) during positioning from the Fig. 6 e–f start, 2-D on-line:
  ``--intensity-model gain``;
- a gain step and a TGC change (+4 dB, +0.5 dB/cm at 1 s), 2-D filters from a moderate start:
  ``--intensity-model affine+depth``;
- the rib's shadow (about 30 % of the ROI's scan lines at the desired pose), 2-D filters
  from a moderate start: ``--weights tukey+confidence``;
- contact lost on 20 % of the ROI's scan lines while tracking the Fig. 9 motion from rest
  (λ = 10, L_s*, Kalman): ``--weights confidence``;
- tissue compression (500 N/m, 40 mm decay) with force control at 5 N, the desired image
  acquired at 1 N: the plain law (the force loop holds the depth).

The report gets one row per case (plain vs robust) and one plot of the error norms.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sonoservo.features.sensor import FeatureConfig
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.studies import report as R
from sonoservo.studies.common import _TC, SensorPool, Setup, _positioning, _row, _run_dict, _track_dict, _v6
from sonoservo.tasks.positioning import FIG6_START, PositioningConfig
from sonoservo.tasks.tracking import FIG9_MOTION, TrackingConfig, run_tracking

__all__ = ["CASES", "effects"]

_MODERATE = (4.0, -4.0, 4.0, 6.0, -6.0, 6.0)   # mm, deg: inside the filters' basin

#: name → (label, imaging spec, task, task settings, robust settings)
CASES = {
    "gain_drift": ("gain drift ±6 dB, 10 s (positioning, 2-D on-line, Fig. 6 start)",
                   "gain:drift=6dB,period=10s", "positioning",
                   {"start": FIG6_START, "gradient": "online"}, {"intensity_model": "gain"}),
    "gain_tgc": ("gain +4 dB and TGC +0.5 dB/cm at 1 s (positioning, 2-D filters)",
                 "gain:step=4dB,at=1s+tgc:slope=0.5dB/cm,at=1s", "positioning",
                 {"start": _MODERATE, "gradient": "filters"}, {"intensity_model": "affine+depth"}),
    "shadow": ("rib shadow over ~30 % of the ROI (positioning, 2-D filters)", "shadow:rib", "positioning",
               {"start": _MODERATE, "gradient": "filters"}, {"weights": "tukey+confidence"}),
    "contact_loss": ("contact lost on 20 % of the ROI's scan lines (tracking Fig. 9 from rest, λ = 10, "
                     "L_s*, Kalman)", "contact:loss=0.38", "tracking", {}, {"weights": "confidence"}),
    "compression": ("compression 500 N/m, 40 mm, force control 5 N, desired image at 1 N (positioning)",
                    "compression:stiffness=500N/m,decay=40mm", "positioning",
                    {"start": _MODERATE, "gradient": "filters", "force": 5.0, "desired_force": 1.0,
                     "contact_stiffness": 500.0}, {}),
}


def _positioning_case(volume, pool, setup, spec, task, robust):
    fc = FeatureConfig(gradient=task["gradient"])
    extra = {k: task[k] for k in ("force", "desired_force", "contact_stiffness") if k in task}
    cfg = PositioningConfig.from_mm_deg(task["start"], probe="2d", features=fc, control=ControlConfig(gain=1.0),
                                        stop=StopConfig(max_iter=setup.iters(2000, 1000)), imaging=spec,
                                        probe_model=setup.probe("2d"), **extra, **robust)
    sensor = pool.get(cfg.make_probe(), fc, effects=cfg.make_effects())
    r = _positioning(volume, cfg, sensor)
    d = _run_dict(r, cfg.period)
    ok = r.converged and max(d["final_translation_mm"], d["final_rotation_deg"]) < 0.1
    e = r.pose_errors
    return ok, f"{r.reason.value}, {_v6(r.final_pose_error, 3)}", d, (r.time_s, e)


def _tracking_case(volume, pool, setup, spec, robust):
    fc = FeatureConfig(gradient="online")
    cfg = TrackingConfig(probe="2d", features=fc, control=ControlConfig(gain=10.0, matrix="desired"),
                         motion=FIG9_MOTION + ",phase=-90deg", duration=setup.seconds(12.0, 4.0), period=0.04,
                         kalman=True, imaging=spec, probe_model=setup.probe("2d"), **robust)
    sensor = pool.get(cfg.make_probe(), dataclasses.replace(fc, smoothing=(fc.smoothing[-1],)),
                      effects=cfg.make_effects())
    r = run_tracking(volume, cfg, sensor=sensor)
    d = _track_dict(r)
    ok = (not d["lost"]) and d["max_translation_error_mm"] <= 0.5
    tr = r.tracking
    e = tr[:, _TC["tx_mm"]:_TC["tx_mm"] + 6] if len(tr) else np.zeros((1, 6))
    return ok, (f"{r.reason.value}, max ‖t‖ {d['max_translation_error_mm']:.2f} mm, "
                f"max ‖θu‖ {d['max_rotation_error_deg']:.2f}°"), d, (tr[:, _TC["time_s"]] if len(tr) else np.zeros(1), e)


def _run_case(volume, pool, setup, name, log):
    label, spec, kind, task, robust = CASES[name]
    out = {}
    variants = [("plain", {})] + ([("robust", robust)] if robust else [])
    for vname, opts in variants:
        if kind == "positioning":
            out[vname] = _positioning_case(volume, pool, setup, spec, task, opts)
        else:
            out[vname] = _tracking_case(volume, pool, setup, spec, opts)
        log(f"  beyond {name} {vname}: {out[vname][1]}")
    return out


def effects(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """Each acquisition effect of :data:`CASES` with the robust options off and on; the report's
    "beyond the paper" rows and one plot of the error norms (plain dashed, robust solid)."""
    pool = pool or SensorPool(volume)
    d = setup.folder("beyond")
    rows, runs, panels = [], {}, []
    for name in CASES:
        label, spec, kind, task, robust = CASES[name]
        try:
            res = _run_case(volume, pool, setup, name, log)
        except ValueError as exc:   # e.g. a probe too small for the case (force control shifts its ROI)
            runs[name] = {"error": f"{type(exc).__name__}: {exc}"}
            rows.append(_row("beyond", label, "–", "–", "failed", f"{type(exc).__name__}: {exc}"))
            log(f"  beyond {name}: failed: {exc}")
            continue
        runs[name] = {v: {"ok": ok, "summary": s, "figures": fig} for v, (ok, s, fig, _) in res.items()}
        best = res.get("robust", res["plain"])
        goal = "tracked, max ‖t‖ ≤ 0.5 mm" if kind == "tracking" else "< 0.1 mm / 0.1°"
        opts = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in robust.items()) or "the paper's law"
        rows.append(_row("beyond", label, goal,
                         f"plain: {res['plain'][1]}" + (f"; {opts}: {best[1]}" if robust else ""),
                         "matches" if best[0] else "MISSES",
                         "" if best[0] else "see docs/METHOD.md (acquisition effects)"))
        series = []
        for v, (_, _, _, (t, e)) in res.items():
            series.append({"t": t, "y": np.linalg.norm(e[:, :3], axis=1), "label": f"‖t‖ {v}",
                           "style": "-" if v == "robust" else "--"})
        panels.append({"title": f"{name}: {spec}", "ylabel": "mm", "series": series})
    p = R.plot_panels(d / "effects.png", panels, ncols=3,
                      title="Beyond the paper: translation error under acquisition effects, plain vs robust law")
    return {"name": "effects", "title": "Beyond the paper — acquisition effects and the robust law",
            "figures": {"runs": runs}, "rows": rows, "plots": {"error norms": setup.rel(p)},
            "settings": {name: {"imaging": c[1], "task": c[2], "robust": c[4]} for name, c in CASES.items()}}
