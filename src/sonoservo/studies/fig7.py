"""Fig. 7 of the paper: the convergence domain of the 2-D filters and the 2-D on-line
gradient under calibration error and noise (:func:`fig7`, on :mod:`.domain`)."""

from __future__ import annotations

import numpy as np

from sonoservo.features.sensor import FeatureConfig
from sonoservo.imaging.volume import Volume
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.studies.common import SensorPool, Setup, _row
from sonoservo.tasks.positioning import PositioningConfig


def _fig7_grid(setup: Setup):
    if setup.grid is not None:
        t, r, n = setup.grid
        return tuple(t), tuple(r), int(n)
    if setup.quick:
        return (1.0, 5.0, 10.0), (2.0, 8.0, 14.0), 2
    return (1.0, 3.0, 5.0, 7.0, 9.0, 11.0), (2.0, 6.0, 10.0, 14.0, 18.0, 22.0), 3


def fig7(volume: Volume, setup: Setup, pool: SensorPool | None = None, log=print) -> dict:
    """The convergence-domain sweep (:mod:`.domain`) for the 2-D filters and the 2-D on-line
    gradient, with calibration error 5 mm / 5° (random signs), intensity noise variance 3 and
    pose noise 3 mm / 1°, λ = 1. Runs on ``setup.scheduler`` / ``setup.workers``."""
    from sonoservo.studies import domain as D

    ts, rs, trials = _fig7_grid(setup)
    period = 0.04
    max_iter = setup.iters(1000)
    cal = tuple([5e-3] * 3 + [float(np.deg2rad(5.0))] * 3)
    sums = {}
    plots_ = {}
    texts = []
    for g in ("filters", "online"):
        base = PositioningConfig(probe="2d", features=FeatureConfig(gradient=g), control=ControlConfig(gain=1.0),
                                 stop=StopConfig(max_iter=max_iter), period=period, intensity_noise=3.0,
                                 pose_noise=(3e-3, float(np.deg2rad(1.0))), calibration_error=cal,
                                 probe_model=setup.probes.get("2d"))   # None: the paper's probe
        st = D.DomainSettings(base=base, translations_mm=ts, rotations_deg=rs, trials=trials, seed=0)
        out = setup.folder(f"fig7/{g}")
        s = D.run_domain(st, volume, out, volume_id=setup.volume_id, scheduler=setup.scheduler,
                         workers=setup.workers, progress=setup.progress, plot=True, echo=None)
        sums[g] = s
        plots_[f"domain, {g} gradient"] = setup.rel(out / "domain.png")
        texts.append(D.format_table(s))
        log(f"  fig7 {g}: {s['converged']}/{s['runs']} converged ({s['this_call']['runs']} run now, "
            f"{s['this_call']['wall_s']:.0f} s)")

    def frac(s, region):
        a = s["acceptance"].get(region)
        return None if a is None else a["fraction"]

    def beyond(s, tm, rm):
        cs = [c for c in s["cells"] if (c["t_mm"] > tm + 1e-9 or c["r_deg"] > rm + 1e-9) and c["n"]]
        n = sum(c["n"] for c in cs)
        return (sum(c["converged"] for c in cs) / n if n else None), n

    def max_time(s):
        v = [c["max_time_s"] for c in s["cells"] if c["max_time_s"] is not None]
        return max(v) if v else None

    fF = frac(sums["filters"], "up_to_10mm_14deg")
    fO = frac(sums["online"], "up_to_5mm_8deg")
    bF, nbF = beyond(sums["filters"], 10, 14)
    bO, nbO = beyond(sums["online"], 5, 8)
    pct = lambda x: "n/a" if x is None else f"{100 * x:.0f} %"
    nF = sums["filters"]["acceptance"]["up_to_10mm_14deg"]["n"]
    nO = sums["online"]["acceptance"]["up_to_5mm_8deg"]["n"]
    rows = [
        _row("Fig. 7", "derivative filters: converged within 10 mm / 14° per axis",
             "no divergence up to about 10 mm and 14°",
             f"{pct(fF)} of {nF} runs; " + (f"beyond: {pct(bF)} of {nbF}" if nbF else "no cell beyond in this grid"),
             "matches" if (fF is not None and fF >= 0.9) else ("partly" if fF and fF >= 0.5 else "MISSES"),
             "noise + calibration error as the paper; converged = final ‖t‖ ≤ 1 mm and ‖θu‖ ≤ 1°"),
        _row("Fig. 7", "derivative filters: longest time to converge", "up to about 25 s",
             "n/a" if max_time(sums["filters"]) is None else f"{max_time(sums['filters']):.1f} s",
             "info", f"runs limited to {max_iter * period:.0f} s"),
        _row("Fig. 7", "on-line estimation: converged within 5 mm / 8° per axis",
             "local minima regularly once past 5 mm and 8°",
             f"{pct(fO)} of {nO} runs; " + (f"beyond: {pct(bO)} of {nbO}" if nbO else "no cell beyond in this grid"),
             ("matches" if (fO is not None and fO >= 0.9 and (bO is None or bO < fO)) else
              "partly" if (fO is not None and fO >= 0.5) else "MISSES"),
             "the paper's claim: converges within, local minima beyond"),
    ]
    return {"name": "fig7", "title": "Fig. 7 — convergence domain under calibration error and noise",
            "figures": {g: {k: v for k, v in s.items()} for g, s in sums.items()},
            "rows": rows, "plots": plots_, "text": texts,
            "workers_cpu_s": sum((s.get("mean_cpu_s_per_run") or 0.0) * s["runs"] for s in sums.values()),
            "settings": {"translations_mm": ts, "rotations_deg": rs, "trials": trials, "gain": 1.0,
                         "calibration_error_mm_deg": "5, 5 (random signs per run)",
                         "intensity_noise_variance": 3.0, "pose_noise_mm_deg": (3.0, 1.0),
                         "max_iter": max_iter, "workers": setup.workers if setup.scheduler is None else "cluster",
                         "probe": "2d default (250×250, ROI 100×150)"}}
