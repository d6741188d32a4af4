"""The volume a command reads (``--volume`` or the embedded phantom, ``--phantom-size``) on the
grey-level scale of ``--intensity-range`` (docs/MODEL.md §2.1), a mapping announced on stderr.
Re-exported by :mod:`sonoservo.cli._common`.
"""

from __future__ import annotations

import math
import sys

__all__ = ["add_volume_options", "black_level_rule", "grey_volume", "load_volume_arg"]


def black_level_rule(args) -> tuple:
    """The :func:`~sonoservo.cli._parse.check_numbers` rule of ``--black-level`` (run, replay): a
    grey level in [0, 255) on the scale the frames are mapped to; any finite level with
    ``--intensity-range none`` (the frames keep their own scale)."""
    unmapped = str(args.intensity_range).strip().lower() == "none"
    return ("--black-level", lambda v: math.isfinite(v) and (0 <= v < 255 or unmapped),
            "a grey level in [0, 255), the scale the frames are mapped to (any finite level with --intensity-range "
            "none)")


def add_volume_options(p):
    g = p.add_argument_group("volume")
    g.add_argument("--volume", metavar="FILE",
                   help="3-D US volume (.nrrd, .mha/.mhd, .nii[.gz]); default: the embedded phantom")
    g.add_argument("--phantom-size", default="default", choices=["default", "small"],
                   help="size of the embedded phantom when --volume is not given (default: %(default)s)")
    g.add_argument("--intensity-range", default="auto", metavar="auto|none|MIN,MAX",
                   help="map the volume's intensities linearly to grey levels 0-255, the scale of every "
                        "threshold (docs/MODEL.md §2.1): auto = a volume outside [0, 255] or spanning less than "
                        "16 of it (floats in [0, 1], 16-bit, dB) from its [min, max], else kept; MIN,MAX = "
                        "those values to 0 and 255 (not clipped); none = as stored (default: %(default)s)")


def load_volume_arg(args):
    """The --volume (or the embedded phantom), on the grey-level scale of --intensity-range; a
    mapped volume is announced on stderr and carries ``intensity_map`` (result.json)."""
    from sonoservo.imaging.intensity import parse_intensity_range

    mode = parse_intensity_range(getattr(args, "intensity_range", "auto"))   # refused before any reading
    if getattr(args, "volume", None):
        from sonoservo.imaging.volume import load_volume

        vol = load_volume(args.volume)
    else:
        from sonoservo.imaging.phantom import default_phantom

        vol = default_phantom(size=getattr(args, "phantom_size", "default"), seed=0)
    return grey_volume(vol, mode)


def grey_volume(vol, mode="auto"):
    """``vol`` through :func:`~sonoservo.imaging.intensity.to_grey_levels`, with its note on stderr."""
    from sonoservo.imaging.intensity import describe, to_grey_levels

    out = to_grey_levels(vol, mode)
    note = describe(out)
    if note and out is not vol:
        print(f"note: {note}", file=sys.stderr)
    return out
