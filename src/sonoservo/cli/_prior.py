"""The ``--prior-volume FILE`` / ``--search`` options of the global stage (docs/GLOBAL.md): which
commands and probes take them, and the prior loaded and checked before any other work.
Re-exported by :mod:`sonoservo.cli._common`.
"""

from __future__ import annotations

from sonoservo.cli._parse import mm_deg_pair
from sonoservo.cli._volume import grey_volume


def global_stage_prior(args, probe: str, robot: str = "free"):
    """The ``--prior-volume FILE`` / ``--search`` of a command (positioning, domain): refused both
    at once, or with another probe than 2d or carrier than the free one (the global stage's pose
    servo moves a free probe); returns the prior Volume, loaded (a bad file refused before any
    work), or None (``--search``, or neither)."""
    search, given = bool(args.search), args.prior_volume is not None
    if search and given:
        raise ValueError("--prior-volume and --search: choose one global stage")
    if (search or given) and (probe != "2d" or robot != "free"):
        raise ValueError("--prior-volume / --search need --probe 2d" + (" and --robot free" if hasattr(args, "robot")
                                                                         else "")
                         + " (the global stage's pose servo moves a free probe)")
    if not given:
        return None
    return load_prior(args.prior_volume)


def load_prior(path):
    """The ``--prior-volume FILE``: loaded, and refused when it has nothing to register on
    (:func:`~sonoservo.servo.registration.check_prior_texture`), before any other work."""
    from sonoservo.imaging.volume import load_volume
    from sonoservo.servo.registration import check_prior_texture

    prior = grey_volume(load_volume(path))   # its own range: a sweep's reconstruction need not share the volume's
    check_prior_texture(prior)
    return prior


def add_global_box_option(g):
    """``--global-box MM,DEG`` on the global stage's argument group."""
    g.add_argument("--global-box", default=None, metavar="MM,DEG",
                   help="the safety box of the global stage's move: no pose farther than this translation "
                        "and rotation from the start is moved to (such a registration is discarded, and said) "
                        "(default: 80,60, which holds every start up to 30 mm / 30° per axis)")


def global_box(args, prior) -> tuple[float, float] | None:
    """(m, rad) of ``--global-box``, or None (the default box); refused without --prior-volume
    or --search (there is no move to bound)."""
    if args.global_box is None:
        return None
    if prior is None and not args.search:
        raise ValueError("--global-box bounds the global stage's move: give --prior-volume FILE or --search with it")
    return mm_deg_pair(args.global_box, "--global-box", positive=True)
