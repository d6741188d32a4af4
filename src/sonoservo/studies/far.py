"""Beyond the paper: far starts (docs/GLOBAL.md), the ``far`` experiment of ``sonoservo reproduce``.

Random starts, every axis uniform in ±``Setup.far`` (default 30 mm / 30°, in the desired probe
frame), kept only when the start's ROI lies inside the volume (at most :data:`MAX_OUTSIDE`, 5 %, of
its samples outside; the law's own safety stop is at 25 %); from each,
the intensity law alone (the default positioning task: 2-D probe, on-line gradient, σ = 8 → 4 mm,
λ = 1) and the global-to-local pipeline: the start image registered in a prior volume of the
region, a pose move, the NCC check, then the same law
(:func:`~sonoservo.tasks.global_stage.global_start`). The prior is a simulated freehand sweep of
the region reconstructed (:func:`~sonoservo.sim.sweep.sweep_prior`): for the embedded phantom a
sweep of the phantom of another speckle seed, for a volume file a sweep of that volume (its pose
noise and sampling are the mismatch). Noise-free; a run is converged when the law says so and
every axis of its final error is below 0.1 mm / 0.1°. The time to converge includes the stage's
simulated motion; the registration's computing time is reported beside it.

>>> draw_starts(3, (30.0, 30.0), seed=12).shape
(3, 6)
"""

from __future__ import annotations

import time

import numpy as np

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.studies.common import SensorPool, Setup, _positioning, _row, _run_dict
from sonoservo.tasks.positioning import PositioningConfig

__all__ = ["MAX_OUTSIDE", "draw_starts", "far", "far_prior"]

#: a start is inside the volume when at most this fraction of its ROI samples lies outside
MAX_OUTSIDE = 0.05


def draw_starts(n: int, bound, seed: int = 12) -> np.ndarray:
    """(n, 6) candidate starts (mm, deg): every axis uniform in ±bound = (mm, deg)."""
    rng = np.random.default_rng(seed)
    b = np.array([bound[0]] * 3 + [bound[1]] * 3, float)
    return rng.uniform(-1.0, 1.0, size=(n, 6)) * b


def _inside_starts(sensor, n: int, bound, T_des, max_draws: int = 200) -> list[np.ndarray]:
    """The first ``n`` starts of :func:`draw_starts` whose ROI lies inside the volume (:data:`MAX_OUTSIDE`)."""
    out = []
    for e in draw_starts(max_draws, bound):
        T = T_des @ se3.pose_from_mm_deg(e)
        if sensor.observe(T, gradient=False).outside <= MAX_OUTSIDE:
            out.append(e)
            if len(out) == n:
                break
    return out


def far_prior(volume: Volume, probe, volume_id: str):
    """The prior volume of the far starts (a reconstructed simulated sweep along the desired
    frame's z_p = the volume's z, 80 mm or 80 % of the volume's z extent, imaged by ``probe``)
    and how it was made: for the embedded phantom (``volume_id`` "phantom:…") the phantom of
    speckle seed 1 is swept, else ``volume`` itself."""
    from sonoservo.sim.sweep import SweepConfig, sweep_prior

    # an elevation sweep about the desired pose (the volume's centre) that stays in the volume
    length = min(SweepConfig().length, 0.8 * float(volume.extent[2]))
    cfg = SweepConfig(probe=probe, length=length)
    if volume_id.startswith("phantom:"):
        from sonoservo.imaging.phantom import default_phantom

        for size in ("default", "small"):   # the embedded phantom's grid: its other speckle seed
            if default_phantom(size).data.shape == volume.data.shape:
                prior, _ = sweep_prior(volume, cfg, render_volume=default_phantom(size, seed=1))
                return prior, f"sweep of the {size} phantom of speckle seed 1"
    prior, _ = sweep_prior(volume, cfg)
    return prior, "sweep of the volume itself (pose noise, sampling)"


def _one(volume, pool, setup, e, reg, log):
    from sonoservo.tasks.global_stage import global_start

    fc = FeatureConfig()
    cfg = PositioningConfig.from_mm_deg(tuple(float(x) for x in e), probe="2d", features=fc,
                                        control=ControlConfig(gain=1.0), stop=StopConfig(max_iter=setup.iters(2000, 1500)),
                                        probe_model=setup.probe("2d"))
    sensor = pool.get(cfg.make_probe(), fc)
    out = {"start_mm_deg": [round(float(x), 3) for x in e]}
    r = _positioning(volume, cfg, sensor)
    out["local"] = _summ(r, cfg.period, 0.0)
    t0 = time.perf_counter()
    cfg2, info = global_start(volume, cfg, prior=reg)
    wall = time.perf_counter() - t0
    t_move = float(info.get("motion_time_s", 0.0))   # every move made, discarded ones there and back
    r2 = _positioning(volume, cfg2, sensor)
    out["global"] = {**_summ(r2, cfg.period, t_move), "stage_wall_s": round(wall, 3), "kept": info["kept"],
                     "alternatives_tried": len(info.get("alternatives", [])),
                     "handover_mm_deg": info["handover_error_mm_deg"]}
    log(f"  far start {out['start_mm_deg']}: law alone {out['local']['outcome']}, "
        f"global {out['global']['outcome']} (hand-over {info['handover_error_mm_deg']})")
    return out


def _summ(r, period, t_stage):
    d = _run_dict(r, period)
    ok = bool(r.converged and np.max(np.abs(r.final_pose_error)) < 0.1)
    t = None
    if ok:
        e = np.abs(np.asarray(r.pose_errors, float))
        bad = np.flatnonzero(np.any(e >= 0.1, axis=1)) if len(e) else np.zeros(0, int)
        k = 0 if bad.size == 0 else int(bad[-1]) + 1
        t = t_stage + k * period
    return {"outcome": "converged" if ok else r.reason.value, "converged": ok, "time_to_converge_s": t,
            "final_pose_error": d["final_pose_error"], "iterations": d["iterations"]}


def _stats(runs, which):
    ok = [x[which] for x in runs if x[which]["converged"]]
    tt = [x["time_to_converge_s"] for x in ok]
    worst = max((float(np.max(np.abs(x["final_pose_error"]))) for x in ok), default=None)
    return {"converged": len(ok), "n": len(runs),
            "time_median_s": float(np.median(tt)) if tt else None,
            "time_p90_s": float(np.percentile(tt, 90)) if tt else None, "worst_final_axis": worst}


def far(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """The far starts (module docstring): the law alone against the global-to-local pipeline."""
    from sonoservo.servo.registration import SliceRegistration
    from sonoservo.tasks.global_stage import GlobalConfig

    pool = pool or SensorPool(volume)
    setup.folder("far")
    n = 3 if setup.quick else 10
    fc = FeatureConfig()
    probe = setup.probe("2d")
    sensor = pool.get(probe, fc)
    T_des = np.eye(4)
    msg = sensor.desired_error(sensor.observe(T_des, gradient=False).outside, T_des)
    if msg:   # the probe does not fit at the desired pose: say so, not that no start fits
        raise ValueError(msg)
    starts = _inside_starts(sensor, n, setup.far, T_des)
    if not starts:
        raise ValueError(f"no start within ±{setup.far[0]:g} mm / ±{setup.far[1]:g}° keeps the ROI inside "
                         f"the volume (≤ {MAX_OUTSIDE:.0%} of its samples outside)")
    t0 = time.perf_counter()
    prior, how = far_prior(volume, setup.probe("2d"), setup.volume_id)
    reg = SliceRegistration(prior, GlobalConfig().registration)
    prior_s = time.perf_counter() - t0
    runs = [_one(volume, pool, setup, e, reg, log) for e in starts]
    loc, glo = _stats(runs, "local"), _stats(runs, "global")
    goal = "≥ 95 % < 0.1 mm / 0.1°"
    bound = f"±{setup.far[0]:g} mm / ±{setup.far[1]:g}° per axis"

    def text(s):
        t = (f", time to converge median {s['time_median_s']:.1f} s, p90 {s['time_p90_s']:.1f} s"
             if s["time_median_s"] is not None else "")
        return f"{s['converged']}/{s['n']} converged{t}"

    ok = glo["converged"] >= 0.95 * glo["n"]
    rows = [_row("far", f"far starts {bound}: intensity law alone", "(reported)", text(loc), "info"),
            _row("far", f"far starts {bound}: global stage (prior volume) + intensity law", goal, text(glo),
                 "matches" if ok else "MISSES", "" if ok else "see docs/GLOBAL.md §4")]
    return {"name": "far", "title": "Beyond the paper — far starts: the global-to-local pipeline",
            "figures": {"runs": runs, "local": loc, "global": glo, "prior": how,
                        "prior_shape_zyx": list(prior.data.shape), "prior_build_s": round(prior_s, 2)},
            "rows": rows, "plots": {},
            "settings": {"starts": len(starts), "bound_mm_deg": list(setup.far), "seed": 12,
                         "converged_below": [0.1, 0.1]}}
