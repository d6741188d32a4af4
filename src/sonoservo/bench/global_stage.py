"""The time per call of the global stage (docs/GLOBAL.md §2–§3), ``sonoservo bench --global-stage N``.

A prior of the embedded phantom (a simulated sweep of the phantom of speckle seed 1,
reconstructed) is made once and its pyramid built (:class:`~sonoservo.servo.registration.SliceRegistration`,
timed: ``pyramid_s``); then ``n`` starts drawn as the ``far`` experiment does (every axis in
±30 mm / ±30°, seed 12) are each registered (``register_s``: coarse grid + refinement, one
image) and run through the whole far-start front end
(:func:`~sonoservo.tasks.global_stage.global_start`: the desired image's registration too, the
pose move simulated, the NCC check and the cascade over the other candidates: ``global_start_s``,
wall clock). Nothing is asserted; the figures are medians, p90 and max in seconds.

Example (``run_global_bench(1, quick=True)`` makes a real one in a few seconds)::

    >>> _q([0.5, 1.0, 2.0])
    {'median': 1.0, 'p90': 1.8, 'max': 2.0}
"""

from __future__ import annotations

import time

import numpy as np

__all__ = ["format_global_bench", "run_global_bench"]


def _q(v) -> dict:
    v = np.asarray(v, float)
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max())}


def run_global_bench(n: int = 5, quick: bool = False) -> dict:
    """Time ``n`` (≥ 1) calls of the registration and of ``global_start`` (module docstring);
    ``quick``: the small phantom, a 90×90 probe and ±3 mm / ±3° starts (a smoke test)."""
    from sonoservo import se3
    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.imaging.probes import Probe2D
    from sonoservo.servo.registration import SliceRegistration
    from sonoservo.studies.far import draw_starts, far_prior
    from sonoservo.tasks.global_stage import GlobalConfig, _image, global_start
    from sonoservo.tasks.positioning import PositioningConfig

    if int(n) != n or n < 1:
        raise ValueError(f"--global-stage: the number of calls must be an integer ≥ 1, got {n!r}")
    size = "small" if quick else "default"
    probe = Probe2D(width=90, height=90, roi_size=(60, 80)) if quick else Probe2D()
    vol = default_phantom(size)
    t0 = time.perf_counter()
    prior, _ = far_prior(vol, probe, f"phantom:{size}")
    t_sweep = time.perf_counter() - t0
    t0 = time.perf_counter()
    reg = SliceRegistration(prior, GlobalConfig().registration)
    t_pyr = time.perf_counter() - t0
    bound = (3.0, 3.0) if quick else (30.0, 30.0)
    t_reg, t_all, kept = [], [], 0
    for e in draw_starts(int(n), bound):
        img = _image(vol, se3.pose_from_mm_deg(e), probe)
        t0 = time.perf_counter()
        reg.register(img, probe.pixel_size)
        t_reg.append(time.perf_counter() - t0)
        cfg = PositioningConfig.from_mm_deg(tuple(float(x) for x in e), probe_model=probe)
        t0 = time.perf_counter()
        _, info = global_start(vol, cfg, prior=reg)
        t_all.append(time.perf_counter() - t0)
        kept += bool(info["kept"])
    return {"volume": f"phantom:{size}", "probe_px": [probe.width, probe.height], "calls": int(n),
            "prior_shape_zyx": list(prior.data.shape), "sweep_and_reconstruct_s": t_sweep, "pyramid_s": t_pyr,
            "register_s": _q(t_reg), "global_start_s": _q(t_all), "moves_kept": kept}


def format_global_bench(rep: dict) -> str:
    """The report as a few text lines (s)."""
    r, g = rep["register_s"], rep["global_start_s"]
    return "\n".join([
        f"global stage on {rep['volume']} ({rep['probe_px'][0]}×{rep['probe_px'][1]} probe, prior "
        f"{'×'.join(str(x) for x in rep['prior_shape_zyx'][::-1])}), {rep['calls']} calls",
        f"  prior: sweep + reconstruction {rep['sweep_and_reconstruct_s']:.1f} s, registration set-up {rep['pyramid_s']:.2f} s (once)",
        f"  registration of one image: median {r['median']:.2f} s, p90 {r['p90']:.2f} s, max {r['max']:.2f} s",
        f"  global_start (both registrations, move, check, cascade): median {g['median']:.2f} s, "
        f"p90 {g['p90']:.2f} s, max {g['max']:.2f} s; moves kept {rep['moves_kept']}/{rep['calls']}"])
