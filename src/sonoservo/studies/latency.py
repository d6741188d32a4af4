"""Beyond the paper: the servo with a real set-up's timing (docs/MODEL.md §12), each case without
and with the prediction (:func:`timing`, the ``timing`` experiment of ``sonoservo reproduce``).

Cases (:func:`cases`):

- tracking the Fig. 9 motion from rest (``phase=-90deg``; λ = 10, L_s*, on-line gradient,
  25 Hz control, Kalman feed-forward) with 100 ms image latency: ``--predict none`` (the image
  taken as current, the filter fed timestamps) against ``--predict kalman``; goal RMS ≤ 0.3 mm
  and max ≤ 0.6 mm of ‖t‖;
- the same motion at a 10 Hz image rate with 20 % of the frames dropped: goal max ≤ 1 mm;
- positioning from the Fig. 6 e–f start (λ = 1, on-line gradient) with 100 ms latency:
  ``--predict none`` against ``smith``; goal converged below 0.1 mm / 0.1°, overshoot reported.

``sonoservo reproduce --latency … --image-rate … --drop … --command-latency …`` replaces the two
tracking conditions by the one given (``Setup.timing``, a :class:`~sonoservo.sim.timing.TimingConfig`),
and the positioning case's by the same.

>>> [name for name, *_ in cases(None)]
['tracking_latency', 'tracking_rate_drop', 'positioning_latency']
"""

from __future__ import annotations

import numpy as np

from sonoservo.features.sensor import FeatureConfig
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.sim.timing import TimingConfig
from sonoservo.studies import report as R
from sonoservo.studies.common import _TC, SensorPool, Setup, _positioning, _row, _run_dict, _track_dict, _v6
from sonoservo.tasks.positioning import FIG6_START, PositioningConfig
from sonoservo.tasks.tracking import FIG9_MOTION, TrackingConfig, run_tracking

__all__ = ["cases", "timing"]

_LATENCY = TimingConfig(latency=0.1)
_RATE_DROP = TimingConfig(image_rate=10.0, drop=0.2)


def cases(user: TimingConfig | None):
    """(name, label, task kind, TimingConfig, prediction modes compared, goal) of each case;
    ``user`` (the reproduce command's timing options) replaces the default conditions."""
    if user is not None:
        d = user.to_dict()
        txt = ", ".join(f"{k} {v:g}" for k, v in d.items() if isinstance(v, (int, float)) and v)
        return [("tracking_user", f"tracking Fig. 9 from rest, {txt}", "tracking", user, ("none", "kalman"),
                 "tracked (reported)"),
                ("positioning_user", f"positioning from the Fig. 6 e–f start, λ = 1, {txt}", "positioning", user,
                 ("none", "smith"), "< 0.1 mm / 0.1°")]
    return [("tracking_latency", "tracking Fig. 9 from rest, 100 ms image latency", "tracking", _LATENCY,
             ("none", "kalman"), "RMS ≤ 0.3 mm, max ≤ 0.6 mm"),
            ("tracking_rate_drop", "tracking Fig. 9 from rest, 10 Hz images, 20 % dropped", "tracking", _RATE_DROP,
             ("none", "kalman"), "max ≤ 1 mm"),
            ("positioning_latency", "positioning from the Fig. 6 e–f start, λ = 1, 100 ms image latency",
             "positioning", _LATENCY, ("none", "smith"), "< 0.1 mm / 0.1°")]


def _tracking(volume, pool, setup, timing_cfg, predict):
    fc = FeatureConfig(gradient="online")
    cfg = TrackingConfig(probe="2d", features=fc, control=ControlConfig(gain=10.0, matrix="desired"),
                         motion=FIG9_MOTION + ",phase=-90deg", duration=setup.seconds(12.0, 6.0), period=0.04,
                         kalman=True, probe_model=setup.probe("2d"), timing=timing_cfg, predict=predict, seed=0)
    sensor = pool.get(cfg.make_probe(), FeatureConfig(gradient="online", smoothing=(fc.smoothing[-1],)))
    r = run_tracking(volume, cfg, sensor=sensor)
    d = _track_dict(r)
    d["timing"] = r.summary().get("timing")
    tr = r.tracking
    e = tr[:, _TC["tx_mm"]:_TC["tx_mm"] + 6] if len(tr) else np.zeros((1, 6))
    t = tr[:, _TC["time_s"]] if len(tr) else np.zeros(1)
    ok_e = np.isfinite(e[:, 0])
    text = (f"{r.reason.value}, ‖t‖ RMS {d['rms_translation_error_mm']:.3f} mm, "
            f"max {d['max_translation_error_mm']:.3f} mm")
    return d, text, (t[ok_e], e[ok_e])


def _pos(volume, pool, setup, timing_cfg, predict):
    fc = FeatureConfig(gradient="online")
    cfg = PositioningConfig.from_mm_deg(FIG6_START, probe="2d", features=fc, control=ControlConfig(gain=1.0),
                                        stop=StopConfig(max_iter=setup.iters(2000, 1000)),
                                        probe_model=setup.probe("2d"), timing=timing_cfg, predict=predict)
    r = _positioning(volume, cfg, pool.get(cfg.make_probe(), fc))
    d = _run_dict(r, cfg.period)
    d["overshoot"] = (r.extra or {}).get("overshoot")
    d["ok"] = bool(r.converged and max(np.abs(r.final_pose_error)) < 0.1)
    over = d["overshoot"]["overshoot"] if d["overshoot"] else []
    text = (f"{r.reason.value}, {_v6(r.final_pose_error, 3)}"
            + (f", overshoot ≤ {max(over[:3]):.2f} mm / {max(over[3:]):.2f}°" if len(over) == 6 else ""))
    return d, text, (r.time_s, r.pose_errors)


def _ok(kind, goal_name, d) -> bool:
    if kind == "positioning":
        return d["ok"]
    if d["lost"]:
        return False
    if goal_name == "tracking_latency":
        return d["rms_translation_error_mm"] <= 0.3 and d["max_translation_error_mm"] <= 0.6
    if goal_name == "tracking_rate_drop":
        return d["max_translation_error_mm"] <= 1.0
    return True


def timing(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """Each timing case of :func:`cases` without and with the prediction; the report's rows and
    one plot of the translation error norms (no prediction dashed, prediction solid)."""
    pool = pool or SensorPool(volume)
    d = setup.folder("timing")
    rows, runs, panels = [], {}, []
    for name, label, kind, tcfg, modes, goal in cases(setup.timing):
        res = {}
        for mode in modes:
            fn = _tracking if kind == "tracking" else _pos
            try:
                res[mode] = fn(volume, pool, setup, tcfg, mode)
            except ValueError as exc:   # e.g. a volume too small for the case
                res[mode] = ({"error": f"{type(exc).__name__}: {exc}"}, f"failed: {exc}", None)
            log(f"  timing {name} --predict {mode}: {res[mode][1]}")
        runs[name] = {m: {"summary": s, "figures": fig} for m, (fig, s, _) in res.items()}
        best = res[modes[-1]]
        ok = "error" not in best[0] and _ok(kind, name, best[0])
        rows.append(_row("timing", label, goal, "; ".join(f"--predict {m}: {res[m][1]}" for m in modes),
                         "matches" if ok else "MISSES", "" if ok else "see docs/METHOD.md (timing)"))
        series = []
        for m, (_, _, te) in res.items():
            if te is not None:
                series.append({"t": te[0], "y": np.linalg.norm(np.asarray(te[1])[:, :3], axis=1),
                               "label": f"‖t‖ --predict {m}", "style": "-" if m == modes[-1] else "--"})
        panels.append({"title": f"{name}: {tcfg.to_dict()}", "ylabel": "mm", "series": series})
    p = R.plot_panels(d / "timing.png", panels, ncols=len(panels),
                      title="Beyond the paper: translation error with image latency, low rates and drops")
    return {"name": "timing", "title": "Beyond the paper — image latency, frame rate and drops, with prediction",
            "figures": {"runs": runs}, "rows": rows, "plots": {"error norms": setup.rel(p)},
            "settings": {name: {"task": kind, "timing": tcfg.to_dict(), "predict": list(modes)}
                         for name, label, kind, tcfg, modes, goal in cases(setup.timing)}}
