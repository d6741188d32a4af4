"""``sonoservo reconstruct``: a recorded PLUS sequence reconstructed into a volume (the prior of the
global stage, docs/GLOBAL.md §1). CLI units: mm."""

from __future__ import annotations

import argparse
import time

import numpy as np

from sonoservo.cli import _common as C

DESCRIPTION = """\
Reconstructs a tracked freehand sweep (a PLUS sequence: .igs.mha, .seq.mha, .mhd, .seq.nrrd) into
a regular volume (PLUS-style splatting, linear or nearest, holes between images filled) and writes
it to --out: the prior volume of `sonoservo positioning --prior-volume`. The pixel → probe
calibration is --image-to-probe (PLUS's ImageToProbe, mm per pixel), else the file's ImageToProbe
transform, else the centred image frame at --pixel-size (required then: a file's own spacing is
no calibration). The volume is placed in the reference frame of --transform (its origin).
Exit status: 0 written; 2 bad input (no such file, not a sequence, no tracked transform, bad
options); 3 a fault.
"""


def register(sub):
    p = sub.add_parser("reconstruct", help="reconstruct a recorded PLUS sequence into a volume",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", metavar="SEQUENCE", help="PLUS sequence file (.igs.mha, .seq.mha, .mhd, .seq.nrrd)")
    g = p.add_argument_group("reconstruction")
    g.add_argument("--transform", default="ProbeToReference", metavar="NAME",
                   help="tracked pose, PLUS name ProbeToX (chained through the file's transforms if needed) "
                        "(default: %(default)s)")
    g.add_argument("--image-to-probe", default=None, metavar="M11,...,M44",
                   help="pixel → probe calibration: PLUS's ImageToProbe, 16 values row-major, mm per pixel")
    g.add_argument("--pixel-size", default=None, metavar="MM[,MM]",
                   help="pixel size su[,sv] in mm of the centred image frame, when there is no calibration")
    g.add_argument("--spacing", type=float, default=0.6, metavar="MM", help="voxel size, mm (default: %(default)s)")
    g.add_argument("--interpolation", default="linear", choices=["linear", "nearest"],
                   help="splatting (default: %(default)s)")
    g.add_argument("--fill-holes", type=int, default=2, metavar="VOXELS",
                   help="radius of the gaps between images to fill, voxels (default: %(default)s)")
    g = p.add_argument_group("output")
    g.add_argument("--out", required=True, metavar="FILE", help="the volume (.mha, .nrrd, .nii[.gz])")
    p.set_defaults(func=run)


def _calibration(args, seq):
    """The pixel → probe map (4×4, m per pixel) of the options, or None (the file's ImageToProbe)."""
    from sonoservo.bridges.plus import image_to_probe_centered, matrix_from_plus

    if args.image_to_probe is not None and args.pixel_size is not None:
        raise ValueError("--pixel-size and --image-to-probe: give one, the calibration sets the pixel size")
    if args.image_to_probe is not None:
        vals = C.parse_floats(args.image_to_probe, "--image-to-probe", 16)
        return matrix_from_plus(np.reshape(vals, (4, 4)), "ImageToProbe")
    if args.pixel_size is not None:
        if "ImageToProbe" in seq.transforms:
            raise ValueError(f"--pixel-size {args.pixel_size}: {seq.source} holds its own ImageToProbe calibration, "
                             f"which sets the pixel size; remove --pixel-size, or replace the calibration with "
                             f"--image-to-probe")
        W, H = seq.image_size
        return image_to_probe_centered(W, H, C.parse_spacing(args.pixel_size, "--pixel-size", 2))
    return None


def run(args) -> int:
    from sonoservo.bridges.plus import read_sequence
    from sonoservo.bridges.reconstruct import frames_used
    from sonoservo.imaging.volume import SUPPORTED_SUFFIXES, save_volume
    from sonoservo.sim.sweep import reconstruct_prior

    C.check_numbers(args, [("--spacing", lambda v: np.isfinite(v) and v > 0, "a voxel size > 0 mm"),
                           ("--fill-holes", lambda v: 0 <= v <= 10, "a radius in [0, 10] voxels")])
    C.check_distinct_files(("SEQUENCE", args.sequence), ("--out", args.out))
    out = C.check_output_file(args.out, "--out", SUPPORTED_SUFFIXES)
    t0 = time.perf_counter()
    seq = read_sequence(args.sequence)
    W, H = seq.image_size
    if min(W, H) < 2:   # before the calibration: no calibration makes a volume of it
        raise ValueError(f"{args.sequence}: its frames hold {W} × {H} pixels (a tracker buffer, not an image sweep): "
                         f"nothing to reconstruct; record the sweep with the scanner's images")
    cal = _calibration(args, seq)
    if cal is None and seq.transforms and "ImageToProbe" not in seq.transforms:   # (none at all: the next error)
        raise ValueError(f"{args.sequence}: the sequence holds no ImageToProbe transform (the pixel → probe "
                         f"calibration): give --image-to-probe M11,...,M44 (PLUS's ImageToProbe, mm per pixel, from "
                         f"the PLUS configuration file) or --pixel-size MM for the centred image frame of its "
                         f"{W} × {H} pixels")
    vol = reconstruct_prior(seq, spacing=args.spacing * 1e-3, fill_holes=int(args.fill_holes),
                            image_to_probe=cal, transform_name=args.transform, interpolation=args.interpolation)
    save_volume(vol, out, dtype=np.float32)   # as reconstructed (interpolation may overshoot 0–255 by rounding)
    nx, ny, nz = vol.shape_xyz
    used, n = frames_used(seq, args.transform).size, seq.n_frames
    skipped = "" if used == n else " (the others have no valid, finite tracked transform, or an image status not OK)"
    print(f"wrote {out}: {nx} x {ny} x {nz} voxels of {args.spacing:.3g} mm from {used} of {n} frames of "
          f"{args.sequence}{skipped}; {time.perf_counter() - t0:.1f} s")
    return 0
