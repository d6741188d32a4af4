"""The timing options of the simulated tasks (docs/MODEL.md §12): ``--latency MS[,JITTER_MS]``,
``--image-rate HZ``, ``--drop FRACTION``, ``--command-latency MS``, ``--predict`` and (tracking)
``--odometry-tolerance FRACTION``.

Without any of them the loop is the ideal one (an immediate image every control period) and the
results are those of the untimed loop, bit for bit.

>>> import argparse
>>> p = argparse.ArgumentParser()
>>> add_timing_options(p, "tracking")
>>> timing_kwargs(p.parse_args(["--latency", "100,20", "--image-rate", "12", "--drop", "0.2"]))["timing"]
TimingConfig(latency=0.1, jitter=0.02, image_rate=12.0, drop=0.2, command_latency=0.0, odometry_tolerance=0.25)
>>> timing_kwargs(p.parse_args([]))
{'timing': None, 'predict': 'none'}
"""

from __future__ import annotations

import math

__all__ = ["add_timing_options", "timing_kwargs"]

_PREDICT = {"positioning": ("none", "smith"), "tracking": ("none", "smith", "kalman")}


def add_timing_options(p, command: str = "tracking", predict: bool = True, description: str | None = None):
    """The timing option group of ``command`` ('positioning' or 'tracking'); without ``predict``
    the conditions only (no --predict: a command that compares the prediction modes itself)."""
    g = p.add_argument_group("timing of the set-up (docs/MODEL.md §12)", description)
    g.add_argument("--latency", default=None, metavar="MS[,JITTER_MS]",
                   help="image latency from acquisition to the controller, ms, with an optional random "
                        "extra uniform in [0, JITTER_MS) (e.g. 100 or 100,20; default: none)")
    g.add_argument("--image-rate", type=float, default=None, metavar="HZ",
                   help="frames per second of the scanner, separate from the control rate "
                        "(default: one frame per control period)")
    g.add_argument("--drop", type=float, default=None, metavar="FRACTION",
                   help="fraction of the frames that never arrive, in [0, 1) (seeded by --seed; default: 0)")
    g.add_argument("--command-latency", type=float, default=None, metavar="MS",
                   help="delay from a command sent to the robot to the time it acts, ms (default: 0)")
    if not predict:
        return
    modes = _PREDICT[command]
    what = ("none (the image is taken as current; the last command is held without a new frame), "
            "smith (the error propagated by the probe's own motion since the image)")
    if "kalman" in modes:
        what += (", kalman (smith + the Kalman prediction of the target twist to the time the command "
                 "acts; implies --kalman; --kalman with smith is kalman)")
    g.add_argument("--predict", default="none", choices=list(modes),
                   help=f"prediction of the delayed loop: {what} (default: %(default)s)")
    if command == "tracking":
        g.add_argument("--odometry-tolerance", type=float, default=None, metavar="FRACTION",
                       help="delayed loop with the on-line gz estimator and the compensated odometry: the "
                            "largest uncertainty of the predicted target motion in elevation (from the Kalman "
                            "covariance, added up since the estimator's last sample), as a fraction of the "
                            "estimator's threshold distance d0, beyond which its keyframe restarts at the "
                            "frame (the gz map kept: no sample from motion it was not told correctly; "
                            "docs/MODEL.md §12.3); 'inf' never restarts (default: 0.25)")


def _ms(text, name, lo=0.0, hi=10_000.0) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number of ms, got {text!r}") from None
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name}: expected {lo:g} to {hi:g} ms, got {text!r}")
    return v * 1e-3


def timing_kwargs(args) -> dict:
    """``timing`` (a TimingConfig or None) and ``predict`` of the options, in SI."""
    from sonoservo.sim.timing import TimingConfig

    kw = {}
    if args.latency is not None:
        parts = str(args.latency).split(",")
        if len(parts) > 2:
            raise ValueError(f"--latency: expected MS or MS,JITTER_MS, got {args.latency!r}")
        kw["latency"] = _ms(parts[0], "--latency")
        if len(parts) == 2:
            kw["jitter"] = _ms(parts[1], "--latency (jitter)")
    if args.image_rate is not None:
        r = args.image_rate
        if not (math.isfinite(r) and 0.01 <= r <= 10_000):
            raise ValueError(f"--image-rate: expected 0.01 to 10000 Hz, got {r!r}")
        kw["image_rate"] = float(r)
    if args.drop is not None:
        if not (math.isfinite(args.drop) and 0 <= args.drop < 1):
            raise ValueError(f"--drop: expected a fraction in [0, 1), got {args.drop!r}")
        kw["drop"] = float(args.drop)
    if args.command_latency is not None:
        kw["command_latency"] = _ms(args.command_latency, "--command-latency")
    tol = getattr(args, "odometry_tolerance", None)
    if tol is not None:
        if math.isnan(tol) or tol < 0:
            raise ValueError(f"--odometry-tolerance: expected a fraction of d0 ≥ 0 (inf: never restart), got {tol!r}")
        kw["odometry_tolerance"] = float(tol)
    timing = TimingConfig(**kw) if kw else None
    timing = timing if timing is not None and timing.active else None
    predict = getattr(args, "predict", "none")
    if predict != "none" and timing is None:
        raise ValueError(f"--predict {predict}: the prediction of a delayed loop, and this loop has no delay; give "
                         f"its timing (--latency, --image-rate, --drop, --command-latency) or remove --predict")
    return {"timing": timing, "predict": predict}
