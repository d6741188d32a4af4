"""``sonoservo sweep``: a simulated freehand sweep of a volume, reconstructed into a prior volume
(docs/GLOBAL.md §1). CLI units: mm and degrees; SI from here on."""

from __future__ import annotations

import argparse
import time

import numpy as np

from sonoservo.cli import _common as C
from sonoservo.se3 import parse_pose

DESCRIPTION = """\
Simulates a freehand sweep of a volume with a 2-D probe: --length mm along the probe's
elevation axis about --center, one image every --step mm, the hand's slow random tilts (--tilt,
degrees, standard deviation) and drift (--jitter, mm), each tracked pose recorded with white
noise (--tracker-noise MM,DEG). The images are reconstructed into a regular volume (PLUS-style
trilinear splatting, holes filled; --spacing mm) written to --out: the prior volume of
`sonoservo positioning --prior-volume`. --sequence also writes the tracked sweep as a PLUS
sequence (.igs.mha / .seq.nrrd), which `sonoservo reconstruct` turns into the same volume.

For the embedded phantom (no --volume) the images are rendered from the phantom of speckle seed
--phantom-seed (default 1), so that the prior is not the rendering volume (seed 0). The prior is
placed in the swept volume's world frame (its origin), so its frame relates to the volume's.
Exit status: 0 written; 2 bad input (a path, a sweep that leaves the volume, bad options); 3 a fault.
"""


def register(sub):
    p = sub.add_parser("sweep", help="simulate a freehand sweep of a volume and reconstruct a prior volume",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    C.add_volume_options(p)
    g = p.add_argument_group("sweep")
    g.add_argument("--phantom-seed", type=int, default=None, metavar="N",
                   help="speckle seed of the phantom the sweep images (embedded phantom only; default: 1)")
    g.add_argument("--center", default="0,0,0,0,0,0", metavar="X,Y,Z,RX,RY,RZ",
                   help="pose of the middle of the sweep in the volume frame, mm and θu degrees (default: %(default)s)")
    g.add_argument("--length", type=float, default=None, metavar="MM",
                   help="length swept along the elevation axis, mm (default: 80, or the volume's elevation "
                        "extent less 20 mm if shorter)")
    g.add_argument("--step", type=float, default=0.5, metavar="MM", help="mm between two images (default: %(default)s)")
    g.add_argument("--tilt", type=float, default=2.0, metavar="DEG",
                   help="standard deviation of the hand's slow tilts, degrees (default: %(default)s)")
    g.add_argument("--jitter", type=float, default=0.5, metavar="MM",
                   help="standard deviation of the hand's slow in-plane drift, mm (default: %(default)s)")
    g.add_argument("--tracker-noise", default="0.2,0.2", metavar="MM,DEG",
                   help="white noise on each tracked pose, σ in mm and degrees (default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="seed of the hand's path and the tracker noise (default: 0)")
    g.add_argument("--spacing", type=float, default=None, metavar="MM",
                   help="voxel size of the reconstruction, mm (default: the pixel size)")
    g.add_argument("--fill-holes", type=int, default=2, metavar="VOXELS",
                   help="radius of the gaps between images to fill, voxels (default: %(default)s)")
    C.add_probe_options(p)
    g = p.add_argument_group("output")
    g.add_argument("--out", required=True, metavar="FILE", help="the prior volume (.mha, .nrrd, .nii[.gz])")
    g.add_argument("--sequence", default=None, metavar="FILE", help="also write the tracked sweep (.igs.mha, .seq.nrrd)")
    p.set_defaults(func=run)


def build_config(args, volume=None):
    """The :class:`~sonoservo.sim.sweep.SweepConfig` of the options (mm, deg → SI)."""
    from sonoservo.imaging.probes import Probe2D
    from sonoservo.sim.sweep import SweepConfig

    C.check_numbers(args, [
        ("--step", lambda v: np.isfinite(v) and v > 0, "a distance > 0 mm"),
        ("--length", lambda v: np.isfinite(v) and v > 0, "a length > 0 mm"),
        ("--tilt", lambda v: np.isfinite(v) and v >= 0, "a standard deviation ≥ 0 degrees"),
        ("--jitter", lambda v: np.isfinite(v) and v >= 0, "a standard deviation ≥ 0 mm"),
        ("--spacing", lambda v: np.isfinite(v) and v > 0, "a voxel size > 0 mm"),
        ("--fill-holes", lambda v: 0 <= v <= 10, "a radius in [0, 10] voxels")])
    center = C.mm_deg_to_si(parse_pose(args.center, "--center"))
    tn = C.parse_floats(args.tracker_noise, "--tracker-noise", 2)
    if min(tn) < 0:
        raise ValueError(f"--tracker-noise {args.tracker_noise!r}: expected MM,DEG ≥ 0")
    probe = C.probe_from_args(args, "2d") or Probe2D()
    length = args.length
    if length is None:
        length = 80.0 if volume is None else max(min(80.0, volume.extent[2] * 1e3 - 20.0), 5.0)
    return SweepConfig(probe=probe, center=tuple(center), length=length * 1e-3, step=args.step * 1e-3,
                       tilt_sigma=float(np.deg2rad(args.tilt)), jitter_sigma=args.jitter * 1e-3,
                       tracker_noise=(tn[0] * 1e-3, float(np.deg2rad(tn[1]))),
                       spacing=None if args.spacing is None else args.spacing * 1e-3,
                       fill_holes=int(args.fill_holes), seed=int(args.seed))


def _volume_suffix(path, option):
    from sonoservo.imaging.volume import SUPPORTED_SUFFIXES

    return C.check_output_file(path, option, SUPPORTED_SUFFIXES)


def run(args) -> int:
    from sonoservo.bridges.plus import write_sequence
    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.imaging.volume import save_volume
    from sonoservo.sim.sweep import sweep_prior

    if args.volume and args.phantom_seed is not None:
        raise ValueError("--phantom-seed: only for the embedded phantom (no --volume); a volume file is "
                         "imaged as it is")
    C.check_distinct_files(("--volume", args.volume), ("--out", args.out), ("--sequence", args.sequence))
    C.check_numbers(args, [C.seed_rule("--seed"), C.seed_rule("--phantom-seed")])
    out = _volume_suffix(args.out, "--out")
    seq_path = None
    if args.sequence is not None:
        seq_path = C.check_output_file(args.sequence, "--sequence", (".mha", ".nrrd"))
    t0 = time.perf_counter()
    vol = C.load_volume_arg(args)
    cfg = build_config(args, vol)
    render = None
    if not args.volume:
        seed = 1 if args.phantom_seed is None else int(args.phantom_seed)
        render = default_phantom(size=args.phantom_size, seed=seed) if seed != 0 else None
    prior, sweep = sweep_prior(vol, cfg, render_volume=render)
    save_volume(prior, out, dtype=np.float32)   # as reconstructed (interpolation may overshoot 0–255 by rounding)
    if seq_path is not None:
        write_sequence(seq_path, sweep.sequence)
    nx, ny, nz = prior.shape_xyz
    sp = prior.spacing * 1e3
    print(f"wrote {out}: {nx} x {ny} x {nz} voxels of {sp[0]:.3g} mm reconstructed from {sweep.sequence.n_frames} "
          f"images ({cfg.length * 1e3:.1f} mm every {cfg.step * 1e3:.3g} mm, tilt σ {np.rad2deg(cfg.tilt_sigma):.3g}°, "
          f"tracker σ {cfg.tracker_noise[0] * 1e3:.3g} mm / {np.rad2deg(cfg.tracker_noise[1]):.3g}°"
          + (f", phantom speckle seed {1 if args.phantom_seed is None else args.phantom_seed}" if not args.volume else "")
          + f"); {time.perf_counter() - t0:.1f} s")
    if seq_path is not None:
        print(f"wrote {seq_path}: the tracked sweep (ProbeToReference, ImageToProbe)")
    return 0
