"""The paper's robotic experiments (§VI) in simulation: the hybrid force/vision positioning
with the motorized probe on the Viper arm (§VI-B, :func:`robot3d`) and the ex-vivo-like
tracking with the Kalman feed-forward (§VI-D, :func:`exvivo`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from sonoservo.features.sensor import DEFAULT_SMOOTHING, FeatureConfig
from sonoservo.imaging.probes import MotorizedProbe
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.studies import report as R
from sonoservo.studies.common import (
    SensorPool,
    Setup,
    _f2,
    _pose_panels,
    _positioning,
    _row,
    _run_dict,
    _track_dict,
    _v6,
    error_at_time,
    settle_iteration,
)
from sonoservo.tasks.positioning import PositioningConfig
from sonoservo.tasks.tracking import TrackingConfig, run_tracking


#: §VI-B initial error (mm, deg) of the force/vision positioning with the motorized probe
ROBOT3D_START = (9.9, -1.1, -13.9, -2.4, 5.8, -2.1)

#: §VI-B final error the paper reports after 15 s (mm, deg)
ROBOT3D_PAPER = (0.1, 0.2, 0.7, -0.1, -0.7, -0.1)

#: §VI-D disturbance: 8 s period, 12 and 15 mm on the horizontal axes (tx, tz), 10 mm vertical
#: (ty), 4° about the probe axis (y_p, the beam)
EXVIVO_MOTION = "sin:tx=12mm,ty=10mm,tz=15mm,ry=4deg,period=8s"


# ----------------------------------------------------------------------------------------
# §VI-B force/vision positioning with the motorized probe
# ----------------------------------------------------------------------------------------
def robot3d(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """§VI-B: motorized probe (α = 1.4°, 3 frames, 12 cm depth), 12 Hz, λ = 0.4, on the
    simulated Viper arm, hybrid force/vision with 1 N along y_p, from ROBOT3D_START;
    the pose error at t = 15 s."""
    pool = pool or SensorPool(volume)
    d = setup.folder("robot3d")
    period = 1.0 / 12.0
    if "motorized" in setup.probes:
        probe = setup.probe("motorized", n_frames=3, alpha=np.deg2rad(1.4))
    else:  # 12 cm depth at 0.6 mm
        probe = MotorizedProbe(height=200, n_frames=3, alpha=np.deg2rad(1.4))
    fc = FeatureConfig(gradient="weighted")
    max_iter = setup.iters(math.ceil(25.0 / period))
    cfg = PositioningConfig.from_mm_deg(ROBOT3D_START, probe="motorized", features=fc, n_frames=3,
                                        control=ControlConfig(gain=0.4), stop=StopConfig(max_iter=max_iter),
                                        period=period, robot="viper", force=1.0)
    r = _positioning(volume, cfg, sensor=pool.get(probe, fc, fresh=True))
    e15, how = error_at_time(r, 15.0, period)
    paper = np.array(ROBOT3D_PAPER)
    ok = bool(np.all(np.abs(e15) <= np.abs(paper) + 0.05))
    log(f"  robot3d: {r.reason.value} after {r.iterations} iterations; error at 15 s {_v6(e15, 2)} ({how})")
    # diagnostic: the same task by vision alone on all 6 dof, free-flying probe (no arm, no contact)
    cfg_v = dataclasses.replace(cfg, robot="free", force=0.0)
    rv = _positioning(volume, cfg_v, sensor=pool.get(probe, fc))
    e15v, howv = error_at_time(rv, 15.0, period)
    okv = bool(np.all(np.abs(e15v) <= np.abs(paper) + 0.05))
    log(f"  robot3d (vision only, free probe): {rv.reason.value}; error at 15 s {_v6(e15v, 2)} ({howv})")
    t = r.time_s
    panels = [{"title": "visual error C", "ylabel": "grey levels", "logy": True,
               "series": [{"t": t, "y": np.maximum(r.visual_errors, 1e-3), "label": "force/vision, arm"},
                          {"t": rv.time_s, "y": np.maximum(rv.visual_errors, 1e-3), "label": "vision only, free",
                           "style": "--"}], "vlines": [15.0]}]
    panels += _pose_panels([("force/vision", t, r.pose_errors), ("vision only", rv.time_s, rv.pose_errors)],
                           vlines=[15.0])
    p1 = R.plot_panels(d / "robot3d_errors.png", panels,
                       title="§VI-B: force/vision positioning, motorized probe on the Viper arm (1 N, λ = 0.4, 12 Hz); "
                             "dashed: vision only")
    fin = r.extra.get("final_force_n")

    def ended(rr, hw):
        k = settle_iteration(rr.pose_errors, rr.final_pose_error)
        s1 = f"; within 1 mm/1° from t = {k * period:.1f} s" if k is not None else "; never within 1 mm/1°"
        return ("" if hw == "trace" else f" ({hw} pose, the run ended at {rr.iterations * period:.1f} s)") + s1

    rows = [_row("§VI-B", "pose error at t = 15 s, from (9.9, −1.1, −13.9 mm, −2.4, 5.8, −2.1°)",
                 _v6(paper, 1), _v6(e15, 2) + ended(r, how), "matches" if ok else "MISSES",
                 f"simulated arm and contact (force noise 0.03 N), no image noise; final contact force "
                 f"{'–' if fin is None else f'{fin:.2f}'} N (set-point 1 N)"),
            _row("§VI-B", "same task, vision alone on 6 dof, free-flying probe (diagnostic)", _v6(paper, 1),
                 _v6(e15v, 2) + ended(rv, howv), "matches" if okv else "MISSES",
                 "separates the visual servo from the arm and the force loop")]
    return {"name": "robot3d", "title": "§VI-B — hybrid force/vision positioning with the motorized probe",
            "figures": {**_run_dict(r, period), "error_at_15s": [float(x) for x in e15], "error_at_15s_from": how,
                        "paper_error_at_15s": list(ROBOT3D_PAPER), "final_force_n": fin,
                        "vision_only": {**_run_dict(rv, period), "error_at_15s": [float(x) for x in e15v],
                                        "error_at_15s_from": howv}},
            "rows": rows, "plots": {"visual and pose error": setup.rel(p1)},
            "settings": {"probe": f"motorized {probe.width}×{probe.height} (depth "
                                  f"{probe.height * probe.pixel_size[1] * 100:.0f} cm), ROI "
                                  f"{probe.roi_size[0]}×{probe.roi_size[1]}, α = 1.4°, 3 frames",
                         "gain": 0.4, "period_s": round(period, 5), "force_n": 1.0, "robot": "viper",
                         "initial_error_mm_deg": ROBOT3D_START, "max_iter": max_iter}}


# ----------------------------------------------------------------------------------------
# §VI-D ex-vivo-like tracking
# ----------------------------------------------------------------------------------------
def exvivo(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """§VI-D: tracking a periodic motion (8 s; tx 12 mm, ty 10 mm, tz 15 mm, 4° about y_p) with
    a 2-D probe at 25 Hz, λ = 0.4, L_s* from 5 parallel images, with and without the Kalman
    feed-forward."""
    pool = pool or SensorPool(volume)
    d = setup.folder("exvivo")
    dur = setup.seconds(16.0, 8.0)
    probe = setup.probe("2d")
    fc = FeatureConfig(gradient="online", smoothing=DEFAULT_SMOOTHING[-1:])  # tracking: the finest σ
    sensor = pool.get(probe, fc)
    res, runs = {}, {}
    for k, force in ((False, 0.0), (True, 0.0), (True, 3.0)):
        extra = {"robot": "viper", "force": force} if force > 0 else {}
        cfg = TrackingConfig(probe="2d", features=fc, control=ControlConfig(gain=0.4, matrix="desired"),
                             motion=EXVIVO_MOTION, duration=dur, period=0.04, kalman=k, **extra)
        r = run_tracking(volume, cfg, sensor=sensor)
        lab = ("with Kalman" if k else "without Kalman") + (f", Viper arm, {force:g} N" if force > 0 else "")
        res[lab] = r
        runs[lab] = {"kalman": k, "force_n": force, **_track_dict(r),
                     "final_force_n": r.extra.get("final_force_n"),
                     "steady_max_force_error_n": r.extra.get("steady_max_force_error_n")}
        log(f"  exvivo {lab}: {'LOST at {:.1f} s'.format(r.extra['lost_time_s']) if r.lost else 'tracked'}, "
            f"max ‖t‖ error {runs[lab]['max_translation_error_mm']:.2f} mm")
    panels = []
    for title, cols, unit in (("‖translation error‖ (mm)", ("tx_mm", "ty_mm", "tz_mm"), "mm"),
                              ("‖rotation error θu‖ (deg)", ("rx_deg", "ry_deg", "rz_deg"), "deg")):
        panels.append({"title": title, "ylabel": unit,
                       "series": [{"t": r.column("time_s"),
                                   "y": np.linalg.norm(np.stack([r.column(c) for c in cols], 1), axis=1),
                                   "label": lab} for lab, r in res.items()]})
    panels.append({"title": "visual error C", "ylabel": "grey levels",
                   "series": [{"t": r.column("time_s"), "y": r.column("visual_error"), "label": lab}
                              for lab, r in res.items()]})
    p1 = R.plot_panels(d / "exvivo_tracking.png", panels,
                       title="§VI-D: tracking an 8 s periodic motion (12, 10, 15 mm, 4°), λ = 0.4, L_s*")
    a, b = runs["without Kalman"], runs["with Kalman"]

    def desc(x):
        s = f"max ‖t‖ {x['max_translation_error_mm']:.1f} mm, rms {x['rms_translation_error_mm']:.1f} mm"
        return s + (f", LOST at {x['lost_time_s']:.1f} s" if x["lost"] else "")

    better = ((a["lost"] and not b["lost"]) or (a["lost"] == b["lost"] and
                                                 b["rms_translation_error_mm"] < a["rms_translation_error_mm"]))
    rows = [_row("§VI-D", "ex-vivo-like tracking: the Kalman feed-forward improves the accuracy",
                 "improved with the Kalman filter (no figure given)",
                 f"without: {desc(a)}; with: {desc(b)}", "matches" if better else "MISSES",
                 "rigid sinusoidal motion of our phantom, free-flying probe; tracked-time statistics")]
    c = runs.get("with Kalman, Viper arm, 3 N")
    if c is not None:
        fe = c["steady_max_force_error_n"]
        rows.append(_row("§VI-D", "the same with the Viper arm and hybrid force/vision control (3 N along y_p)",
                         "tracked with 3 N of contact force", f"{desc(c)}; force {_f2(c['final_force_n'])} N at the "
                         f"end, within {_f2(fe)} N of 3 N after 1 s", "matches" if not c["lost"] else "MISSES",
                         "the skin moves with the volume; y_p by the force law, the ROI follows the depth "
                         "change (F − F*)/k̂; the Kalman y from the force"))
    return {"name": "exvivo", "title": "§VI-D — ex-vivo-like tracking with the Kalman feed-forward",
            "figures": {"runs": runs}, "rows": rows, "plots": {"tracking": setup.rel(p1)},
            "settings": {"motion": EXVIVO_MOTION, "duration_s": dur, "period_s": 0.04, "gain": 0.4,
                         "matrix": "L_s* (5 parallel images at the desired pose)",
                         "smoothing_mm": fc.smoothing[-1] * 1e3}}
