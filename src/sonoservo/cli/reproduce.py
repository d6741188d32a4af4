"""``sonoservo reproduce``: the paper's simulations (Fig. 6–10) and robotic experiments (§VI)
in simulation, in one command, with a report."""

from __future__ import annotations

import sys
from pathlib import Path

from sonoservo.cli import _common as C
from sonoservo.cli._timing import add_timing_options, timing_kwargs


def register(sub):
    from sonoservo.studies.reproduce import ALIASES, EXPERIMENTS

    names = "; ".join(f"{n} — {d}" for n, (_, d) in EXPERIMENTS.items())
    p = sub.add_parser(
        "reproduce",
        help="the paper's simulation section and robotic experiments (in simulation), with a report",
        description="Run the analogues of the paper's Fig. 6, 7, 8, 9 and 10 and of its robotic "
                    "experiments (§VI: force/vision positioning with the motorized probe, ex-vivo-like "
                    "tracking with the Kalman feed-forward) on the default phantom (or --volume), and "
                    "write DIR/report.md (a table: the paper's figure, its reported value, ours, a note; "
                    "the plots; settings; wall times; the machine) and DIR/results.json (every figure). "
                    f"Experiments: {names}.")
    p.add_argument("--quick", action="store_true",
                   help="small Fig. 7 grid (1,5,10 mm × 2,8,14°, 2 trials), fewer tracking variants, "
                        "shorter runs: a few minutes on 2 cores")
    C.add_output_options(p, "out/reproduce")
    p.add_argument("--only", default=None, metavar="NAMES",
                   help=f"comma list of experiments to run ({', '.join(EXPERIMENTS)}; groups: "
                        f"{', '.join(ALIASES)}); default: all")
    p.add_argument("--volume", metavar="FILE",
                   help="3-D US volume (.nrrd, .mha/.mhd, .nii[.gz]); default: the embedded phantom")
    p.add_argument("--workers", type=int, default=None,
                   help="local Dask worker processes, single-threaded (default: one per core; 0 = all in "
                        "this process, one experiment after the other)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler to run on instead of a local cluster")
    p.add_argument("--quiet", action="store_true", help="no Fig. 7 progress bar")
    p.add_argument("--far", default="30,30", metavar="MM,DEG",
                   help="far experiment: per-axis bound of the random starts, mm and degrees "
                        "(default: %(default)s)")
    C.add_probe_options(p)
    add_timing_options(p, "tracking", predict=False,
                       description="timing experiment: given, these replace its default conditions (100 ms "
                                   "latency; 10 Hz images with 20 % dropped) by one; each case runs without "
                                   "and with the prediction")
    p.set_defaults(func=run)


def run(args) -> int:
    from sonoservo.studies.report import text_table
    from sonoservo.studies.reproduce import Setup, run_reproduce, select_experiments

    from sonoservo.servo.stops import EXIT_OK, EXIT_STOPPED
    from sonoservo.studies.reproduce import EXPERIMENTS

    names = select_experiments(args.only)  # bad names fail before any work
    C.check_workers(args)
    C.check_run_dir(args.out, args.overwrite, names=("report.md", "results.json", *EXPERIMENTS))   # before any work
    if args.volume:
        from sonoservo.imaging.volume import load_volume

        volume = C.grey_volume(load_volume(args.volume))   # on the grey-level scale (auto)
        vid = str(Path(args.volume).resolve())
    else:
        from sonoservo.imaging.phantom import default_phantom

        volume = default_phantom(size="default", seed=0)
        vid = "phantom:default"
    far = C.parse_floats(args.far, "--far", 2)
    if not (far[0] > 0 and 0 < far[1] < 90):
        raise ValueError(f"--far: expected MM > 0 and DEG in (0, 90), got {args.far!r}")
    timing = timing_kwargs(args)["timing"]
    probes = probe_overrides(args)
    # one run per folder: report.md, results.json and the experiments' sub-folders are ours; made
    # once the options and the volume are read (a refused call leaves an earlier run as it was)
    out = C.run_dir(args.out, args.overwrite, names=("report.md", "results.json", *EXPERIMENTS))
    setup = Setup(out=out, quick=args.quick, workers=args.workers, scheduler=args.scheduler, volume_id=vid,
                  progress=(not args.quiet) and sys.stderr.isatty(), timing=timing, far=tuple(far), probes=probes)
    res = run_reproduce(volume, setup, only=names)
    rows = [r for n in res["order"] for r in res["experiments"][n].get("rows", [])]
    print()
    print(text_table(rows))
    print()
    print(f"total wall time {res['wall_s']:.1f} s (machine shared with other work: elapsed time, not a "
          f"benchmark); wrote {out}/report.md, results.json")
    if res["failed"]:   # an experiment that failed (its error is in report.md): exit status 1
        print(f"failed: {', '.join(res['failed'])} (see report.md)", file=sys.stderr)
        return EXIT_STOPPED
    return EXIT_OK


#: the probe options each probe kind of the experiments takes (the 2-D image options set the
#: motorized probe's frames too)
_KIND_OPTIONS = {"2d": ("image_size", "pixel_size", "roi_size"),
                 "motorized": ("image_size", "pixel_size", "roi_size", "alpha", "motor_offset"),
                 "matrix": ("block_size", "voxel_size")}


def probe_overrides(args) -> dict:
    """{kind: probe geometry} of the probe options (``Setup.probes``): each kind whose options are
    given gets them, the others keep the paper's probes (e.g. ``--image-size 112x112 --roi-size
    45x67`` for the 2d and motorized probes of a small real volume)."""
    from argparse import Namespace

    out = {}
    for kind, keys in _KIND_OPTIONS.items():
        if any(getattr(args, k, None) is not None for k in keys):
            out[kind] = C.probe_from_args(Namespace(**{k: getattr(args, k, None) for k in keys}), kind)
    return out


__all__ = ["probe_overrides", "register", "run"]
