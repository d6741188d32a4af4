"""The statistics of a tracking run's trace that result.json reports beside the outcome: the
steady-state errors after the settle time, the force loop's, the Kalman predictor's, and the
lag a proportional law would have on the sinusoidal motion (docs/MODEL.md §7 note).

Used by :func:`sonoservo.tasks.tracking.run_tracking` once the run has ended.
"""

from __future__ import annotations

import math

import numpy as np

from sonoservo.sim.motion import SinusoidalMotion

__all__ = ["proportional_lag", "trace_statistics"]


def proportional_lag(amplitude: float, period: float, gain: float) -> float:
    """Steady lag amplitude A·ω/√(λ² + ω²) of a proportional law on a sinusoid (same unit as A).

    ``period`` in s, ``gain`` λ in 1/s (continuous-time first-order loop, docs/MODEL.md §7 note).

    >>> round(proportional_lag(15.0, 5.0, 1.5), 2)   # the Fig. 9 out-of-plane motion at λ = 1.5
    9.63
    """
    w = 2.0 * math.pi / float(period)
    return float(amplitude) * w / math.sqrt(float(gain) ** 2 + w * w)


def trace_statistics(tr: np.ndarray, cfg, col: dict, contact: bool) -> dict:
    """result.json's statistics of the tracking rows ``tr`` (n, len(TRACE_COLUMNS)) of a run of
    ``cfg`` (a :class:`~sonoservo.tasks.tracking.TrackingConfig`); ``col`` maps the trace's column
    names to indices; ``contact``: the run had force control. Pose errors in mm and degrees,
    forces in N; the fields of an empty trace are None (or left out)."""
    c_err, c_vh, c_vt = col["tx_mm"], col["vhat_vx_mm_s"], col["vtrue_vx_mm_s"]
    out = {"settle_time_s": cfg.settle_time}
    st = tr[tr[:, col["time_s"]] >= cfg.settle_time - 1e-9] if len(tr) else tr
    if len(st):
        es = st[:, c_err:c_err + 6]
        out["steady_max_pose_error"] = [round(float(x), 6) for x in np.abs(es).max(axis=0)]
        out["steady_rms_pose_error"] = [round(float(x), 6) for x in np.sqrt(np.mean(es * es, axis=0))]
        out["steady_max_translation_error_mm"] = float(np.linalg.norm(es[:, :3], axis=1).max())
        out["steady_max_visual_error"] = float(np.nanmax(st[:, col["visual_error"]]))
    else:
        out["steady_max_pose_error"] = out["steady_rms_pose_error"] = None
        out["steady_max_translation_error_mm"] = out["steady_max_visual_error"] = None
    if contact and len(tr):
        f = tr[:, col["force_n"]]
        fs = st[:, col["force_n"]] if len(st) else f
        out["final_force_n"] = float(f[-1])
        out["max_force_error_n"] = float(np.abs(f - cfg.force).max())
        out["steady_max_force_error_n"] = float(np.abs(fs - cfg.force).max())
        out["max_roi_shift_px"] = int(np.abs(tr[:, col["roi_shift_px"]]).max())
    if cfg.kalman and len(tr) > 1:
        dv = tr[1:, c_vh:c_vh + 6] - tr[1:, c_vt:c_vt + 6]
        out["kalman_rms_velocity_error"] = [round(float(x), 6) for x in np.sqrt(np.mean(dv * dv, axis=0))]
        out["kalman_q"] = list(cfg.kalman_q)
        out["kalman_r"] = list(cfg.kalman_r)
        out["kalman_order"] = cfg.kalman_order
    motion = cfg.motion
    if isinstance(motion, SinusoidalMotion):   # A·ω/√(λ² + ω²) per axis (mm, deg)
        out["proportional_lag_estimate"] = [
            round(proportional_lag(a, p, cfg.control.gain) * (1e3 if j < 3 else float(np.rad2deg(1.0))), 4)
            for j, (a, p) in enumerate(zip(np.abs(motion.amplitude), motion.period, strict=True))]
    return out
