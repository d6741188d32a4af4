"""The feature and gradient options of the commands (``--probe``, ``--gradient``, ``--smoothing``,
the coarse levels' ``--coarse-roi`` / ``--coarse-moments`` / ``--escalate``, the on-line
estimator's options) and the :class:`~sonoservo.features.config.FeatureConfig` they make
(:func:`feature_config`), refusing values out of range and options the chosen probe and
gradient do not use. Re-exported by :mod:`sonoservo.cli._common`.
"""

from __future__ import annotations

import math

from sonoservo.cli._parse import (MAX_IMAGE_SIDE, SMOOTHING_HELP, _finite_pos, check_numbers, parse_size,
                                  parse_smoothing)
from sonoservo.features.config import GRADIENTS, FeatureConfig

__all__ = ["DEFAULT_GRADIENT", "ONLINE_RULES", "add_feature_options", "feature_config", "inapplicable_options"]

DEFAULT_GRADIENT = {"2d": "online", "motorized": "weighted", "matrix": "filters"}


def add_feature_options(p, probe_default="2d", with_probe=True):
    """--probe, --gradient and the options of each gradient method (see :func:`inapplicable_options`)."""
    g = p.add_argument_group("features and gradient")
    if with_probe:
        g.add_argument("--probe", default=probe_default, choices=["2d", "motorized", "matrix"],
                       help="probe model (default: %(default)s)")
    g.add_argument("--gradient", default=None,
                   choices=["online", "filters", "weighted", "unweighted", "exact"],
                   help="3-D gradient method: 2d → online|filters, motorized → weighted|unweighted, "
                        "matrix → filters; exact = analytic gradient of the interpolant (reference). "
                        "Default: online / weighted / filters")
    g.add_argument("--frames", type=int, default=5, choices=[3, 5],
                   help="tilted frames of the motorized probe (default: %(default)s)")
    g.add_argument("--smoothing", default="8,4", metavar="MM[,MM...]",
                   help=SMOOTHING_HELP + " (tracking, which starts at the goal, uses the finest) "
                        "(default: %(default)s)")
    g.add_argument("--coarse-roi", default=None, metavar="WxH",
                   help="ROI size (pixels) at the levels of --smoothing coarser than the finest, never below "
                        "--roi-size, clipped to the image; the finest level keeps --roi-size (docs/METHOD.md "
                        "§1d) (default: --roi-size at every level)")
    g.add_argument("--coarse-moments", type=int, default=0, metavar="K",
                   help="at the levels of --smoothing coarser than the finest, servo the photometric moments "
                        "of degree ≤ K of the ROI ((K+1)(K+2)/2 of them; K in 2..12, e.g. 6) instead of its grey "
                        "levels; the finest level servos the grey levels (docs/MODEL.md §6.6, docs/METHOD.md "
                        "§1d); 0 = off (default: %(default)s)")
    g.add_argument("--escalate", default="auto", metavar="MM|auto|none",
                   help="a σ coarser than the first of --smoothing: a coarse level that stalls above "
                        "--escalate-ratio × its first visual error goes up to it once, then down again "
                        "(docs/METHOD.md §1d); auto = twice the first σ of a schedule of two levels or more; "
                        "none = the schedule only goes down (default: %(default)s)")
    g.add_argument("--escalate-ratio", type=float, default=0.25,
                   help="--escalate: the fraction of the level's first visual error, in (0, 1] (default: %(default)s)")
    g.add_argument("--prefilter", default="volume", choices=["volume", "image"],
                   help="smooth the volume once (fast) or each rendered image in-plane (default: %(default)s)")
    g.add_argument("--elevation-step", type=float, default=None, metavar="MM",
                   help="elevation step between the parallel images of the 2d 'filters' method (mm; "
                        "default: the pixel size)")
    g.add_argument("--unweighted-step", type=float, default=None, metavar="MM",
                   help="constant elevation step of the motorized probe's non-weighted filters (mm; "
                        "default: the tilt distance at the ROI's centre row, ρ_c·tan α)")
    g.add_argument("--n-ls", type=int, default=3, help="on-line estimator window N_LS (default: %(default)s)")
    g.add_argument("--beta", type=float, default=0.9,
                   help="on-line estimator forgetting factor β in (0, 1] (default: %(default)s)")
    g.add_argument("--online-reference", default="keyframe", choices=["keyframe", "previous"],
                   help="on-line gz estimator: compare with the image at the last update (keyframe, "
                        "ours) or with the previous image (the paper read literally) (default: %(default)s)")
    g.add_argument("--no-init-return", action="store_true",
                   help="do not move back after the open-loop elevation start (the paper moves one way only)")
    g.add_argument("--n-init", type=int, default=5,
                   help="open-loop elevation iterations that initialise the on-line estimator (default: %(default)s)")


# an option of a gradient method given with another one: (option, dest, default, applies(kind, gradient))
_ONLINE_ONLY = lambda k, g: k == "2d" and g == "online"  # noqa: E731
_METHOD_OPTIONS = (
    ("--frames", "frames", 5, lambda k, g: k == "motorized", "--probe motorized"),
    ("--elevation-step", "elevation_step", None, lambda k, g: k == "2d" and g == "filters",
     "--probe 2d --gradient filters"),
    ("--unweighted-step", "unweighted_step", None, lambda k, g: k == "motorized" and g == "unweighted",
     "--probe motorized --gradient unweighted"),
    ("--n-ls", "n_ls", 3, _ONLINE_ONLY, "--gradient online (2d)"),
    ("--beta", "beta", 0.9, _ONLINE_ONLY, "--gradient online (2d)"),
    ("--online-reference", "online_reference", "keyframe", _ONLINE_ONLY, "--gradient online (2d)"),
    ("--no-init-return", "no_init_return", False, _ONLINE_ONLY, "--gradient online (2d)"),
    ("--n-init", "n_init", 5, _ONLINE_ONLY, "--gradient online (2d)"),
)


def inapplicable_options(args, kind: str, gradient: str) -> list[str]:
    """The gradient-method options given (other than their default) that the --probe ``kind`` with
    ``gradient`` does not use, each as 'OPTION (only with …)'."""
    return [f"{opt} (only with {where})" for opt, dest, default, applies, where in _METHOD_OPTIONS
            if getattr(args, dest, default) != default and not applies(kind, gradient)]


#: the on-line estimator's options, checked by every command that has them (check_numbers rules)
ONLINE_RULES = [
    ("--n-init", lambda v: v >= 0, "an integer ≥ 0 iterations"),
    ("--n-ls", lambda v: v >= 1, "an integer ≥ 1 (the estimator's window, images)"),
    ("--beta", lambda v: 0 < v <= 1, "a forgetting factor in (0, 1]"),
    ("--d0", _finite_pos, "a regularisation length d0 > 0 mm"),
    ("--init-speed", lambda v: math.isfinite(v) and v != 0, "a non-zero finite speed (mm/s)")]


def feature_config(args, kind: str) -> FeatureConfig:
    """FeatureConfig of the options; ``kind`` is the --probe kind ('2d', 'motorized', 'matrix').
    Refuses values out of range and options that the chosen probe and gradient do not use."""
    grad = args.gradient or DEFAULT_GRADIENT[kind]
    if grad not in GRADIENTS[kind]:
        raise ValueError(f"--gradient {grad} is not available for --probe {kind}; choose one of "
                         f"{', '.join(GRADIENTS[kind])}")
    check_numbers(args, ONLINE_RULES + [
        ("--elevation-step", _finite_pos, "a step > 0 mm"),
        ("--unweighted-step", _finite_pos, "a constant elevation step > 0 mm"),
        ("--escalate-ratio", lambda v: 0 < v <= 1, "a fraction in (0, 1]")])
    bad = inapplicable_options(args, kind, grad)
    if bad:
        raise ValueError(f"{'; '.join(bad)}: not used by --probe {kind} with --gradient {grad}; remove "
                         f"{'it' if len(bad) == 1 else 'them'}")
    sig = parse_smoothing(args.smoothing)
    es = None if args.elevation_step is None else args.elevation_step * 1e-3
    us = getattr(args, "unweighted_step", None)
    cr = getattr(args, "coarse_roi", None)
    cr = None if cr is None else parse_size(cr, "--coarse-roi", maximum=MAX_IMAGE_SIDE)
    if cr is not None and kind == "matrix":
        raise ValueError("--coarse-roi: the matrix probe has no ROI (--probe 2d or motorized)")
    esc = _escalate(getattr(args, "escalate", "auto"), sig)
    cm = _moments_option(getattr(args, "coarse_moments", 0), kind)
    one = f"--smoothing {args.smoothing} has one level, which is the finest"
    if len(sig) < 2 and (cr is not None or isinstance(esc, float)):
        raise ValueError(f"{'--coarse-roi' if cr is not None else '--escalate ' + str(args.escalate)}: {one}, so there is "
                         "no coarse level for it; give a coarse-to-fine list (e.g. --smoothing 8,4) or remove it")
    if getattr(args, "escalate_ratio", 0.25) != 0.25 and (esc is None or (esc == "auto" and len(sig) < 2)):
        raise ValueError(f"--escalate-ratio {args.escalate_ratio:g}: only with an escalation (--escalate MM, or "
                         f"auto with two levels or more); here {'--escalate none' if esc is None else one}")
    if cm and len(sig) < 2:
        raise ValueError(f"--coarse-moments {cm}: {one} "
                         "(it servos the grey levels), so the moments would never be used; give a coarse-to-fine "
                         "list (e.g. --smoothing 8,4) or remove --coarse-moments")
    return FeatureConfig(smoothing=tuple(s * 1e-3 for s in sig), prefilter=args.prefilter, gradient=grad,
                         elevation_step=es, unweighted_step=None if us is None else us * 1e-3, n_ls=args.n_ls, beta=args.beta, n_init=args.n_init,
                         init_return=not getattr(args, "no_init_return", False),
                         online_reference=args.online_reference, coarse_roi=cr,
                         c2f_escalate=esc, c2f_escalate_ratio=getattr(args, "escalate_ratio", 0.25),
                         coarse_moments=cm)


def _moments_option(text, kind: str) -> int:
    """--coarse-moments K → FeatureConfig.coarse_moments (0 off, 2..12)."""
    from sonoservo.features.moments import MAX_MOMENT_ORDER, check_moment_order

    try:
        k = check_moment_order(text)
    except ValueError:
        raise ValueError(f"--coarse-moments: expected 0 (off) or an integer degree K in 2..{MAX_MOMENT_ORDER}, "
                         f"got {text!r}") from None
    if k and kind == "matrix":
        raise ValueError("--coarse-moments: the moments are taken over an image's ROI (--probe 2d or motorized)")
    return k


def _escalate(text, sig_mm) -> float | str | None:
    """--escalate MM|auto|none → FeatureConfig.c2f_escalate (m, "auto" or None)."""
    t = str(text).strip().lower()
    if t in ("auto", "none"):
        return None if t == "none" else "auto"
    try:
        v = float(t)
    except ValueError:
        v = float("nan")
    from sonoservo.features.config import MAX_SIGMA

    if not (math.isfinite(v) and max(sig_mm) < v <= MAX_SIGMA * 1e3):
        raise ValueError(f"--escalate {text!r}: expected a σ in mm above the first of --smoothing "
                         f"({max(sig_mm):g} mm) and at most {MAX_SIGMA * 1e3:g} mm, auto or none")
    return v * 1e-3
