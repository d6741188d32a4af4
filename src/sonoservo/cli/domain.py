"""``sonoservo domain``: the convergence domain of the positioning task (paper Fig. 7)."""

from __future__ import annotations

from pathlib import Path

from sonoservo.se3 import parse_pose
from sonoservo.cli import _common as C
from sonoservo.cli._timing import add_timing_options, timing_kwargs

DEFAULT_SCHEDULER_TIMEOUT = 10.0  # s, the studies' own (sonoservo.studies.common) without importing Dask here


def register(sub):
    p = sub.add_parser(
        "domain",
        help="convergence domain of the positioning task (paper Fig. 7), on Dask",
        description="Sweep the initial error of the positioning task on a grid: translation magnitude "
                    "(mm) × rotation magnitude (deg), applied on every axis with random signs, --trials "
                    "runs per cell. Each run is classified converged / local minimum / diverged, with its "
                    "time to converge. Writes DIR/domain.csv (one row per run, appended as runs finish: "
                    "rerun the same command to resume), DIR/domain.json (the settings), DIR/summary.json "
                    "and the heat map DIR/domain.png. The paper's Fig. 7 conditions: --intensity-noise 3 "
                    "--pose-noise 3,1 --calibration-error 5,5. Far starts: --translations 5,10,20,30 "
                    "--rotations 5,10,20,30, and --prior-volume FILE or --search to run the global stage "
                    "first in every run (docs/GLOBAL.md). Runs on a local Dask cluster (one "
                    "single-threaded worker per core) or on --scheduler ADDRESS.")
    C.add_volume_options(p)
    C.add_feature_options(p)
    C.add_probe_options(p)
    C.add_control_options(p, max_iter=1000)
    C.add_disturbance_options(p)
    C.add_imaging_options(p)
    C.add_odometry_option(p, "domain")
    add_timing_options(p, "positioning")
    g = p.add_argument_group("far starts: the global-to-local pipeline (docs/GLOBAL.md; 2d probe, free carrier)")
    g.add_argument("--prior-volume", default=None, metavar="FILE",
                   help="every run first registers its start image in this prior volume of the region (e.g. "
                        "from `sonoservo sweep`), moves there under pose control, then runs the intensity law")
    g.add_argument("--search", action="store_true",
                   help="every run first makes the bounded search (elevation sweep ±20 mm, tilts ±20°) for the "
                        "image that best matches the desired one, then the intensity law")
    C.add_global_box_option(g)
    g = p.add_argument_group("study")
    g.add_argument("--translations", default="1,3,5,7,9,11", metavar="MM,…",
                   help="translation error magnitudes per axis, mm (default: %(default)s)")
    g.add_argument("--rotations", default="2,6,10,14,18,22", metavar="DEG,…",
                   help="rotation error magnitudes per axis (θu components), deg (default: %(default)s)")
    g.add_argument("--trials", type=int, default=5, help="runs per cell, each with its own random signs "
                                                         "and noise (default: %(default)s)")
    g.add_argument("--calibration-signs", default="random", choices=["random", "fixed"],
                   help="random: every run draws the signs of the per-axis calibration error (the "
                        "magnitudes of --calibration-error) from its key; fixed: --calibration-error as "
                        "given (default: %(default)s)")
    g.add_argument("--converged-within", default="1,1", metavar="MM,DEG",
                   help="a run is converged when its final ‖t‖ and ‖θu‖ are within these (default: %(default)s)")
    g.add_argument("--desired-pose", default="0,0,0,0,0,0", metavar="X,Y,Z,RX,RY,RZ",
                   help="desired probe pose in the volume frame, mm and θu degrees (default: the volume centre)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of an existing Dask scheduler (e.g. tcp://127.0.0.1:8786); default: a "
                        "local cluster")
    g.add_argument("--scheduler-timeout", type=float, default=DEFAULT_SCHEDULER_TIMEOUT, metavar="S",
                   help="how long to wait for --scheduler to answer, s (default: %(default)s)")
    g.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: one per core; 0 = run in this process, no Dask)")
    g.add_argument("--out", default="out/domain", metavar="DIR", help="output folder (default: %(default)s)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


#: the most runs per cell (a study's rows are one file and one table in memory)
MAX_TRIALS = 100_000


def build_settings(args, prior=None):
    """The DomainSettings of the parsed options (``prior``: the loaded --prior-volume)."""
    from sonoservo.studies.domain import DomainSettings
    from sonoservo.tasks.positioning import PositioningConfig

    fc = C.feature_config(args, args.probe)
    dist = C.disturbance_kwargs(args)
    if args.calibration_signs == "random":
        dist["calibration_error"] = tuple(float(abs(x)) for x in dist["calibration_error"])
    if not 1 <= args.trials <= MAX_TRIALS:
        raise ValueError(f"--trials must be in [1, {MAX_TRIALS}] runs per cell, got {args.trials}")
    C.check_workers(args)
    cw = C.parse_floats(args.converged_within, "--converged-within", 2)
    if min(cw) <= 0:
        raise ValueError(f"--converged-within: both thresholds must be > 0, got {args.converged_within!r}")
    base = PositioningConfig(
        probe=args.probe, features=fc, control=C.control_config(args), stop=C.stop_config(args),
        period=args.period, desired_pose=tuple(C.mm_deg_to_si(parse_pose(args.desired_pose, "--desired-pose"))),
        n_frames=args.frames, seed=0, odometry=C.odometry_config(args, "domain"),
        probe_model=C.probe_from_args(args, args.probe, args.frames), **dist, **C.imaging_kwargs(args),
        **timing_kwargs(args))
    stage = _global_stage(args, prior)
    try:
        return DomainSettings(base=base, translations_mm=C.parse_floats(args.translations, "--translations"),
                              rotations_deg=C.parse_floats(args.rotations, "--rotations"), trials=args.trials,
                              seed=args.seed, calibration_signs=args.calibration_signs,
                              converged_mm=cw[0], converged_deg=cw[1], **stage)
    except ValueError as exc:
        raise ValueError(str(exc).replace("translations_mm", "--translations")
                         .replace("rotations_deg", "--rotations")) from None


def _global_stage(args, prior) -> dict:
    """global_stage / prior_id of the options (checked by :func:`~sonoservo.cli._common.global_stage_prior`)."""
    box = C.global_box(args, prior) if hasattr(args, "global_box") else None
    boxed = {"global_box": box} if box is not None else {}
    if prior is not None:
        from sonoservo.studies.domain import volume_fingerprint

        return {"global_stage": "prior", "prior_id": volume_fingerprint(prior), **boxed}
    if getattr(args, "prior_volume", None) is not None:
        raise ValueError("--prior-volume: the volume was not loaded (give build_settings the prior)")
    return {"global_stage": "search", **boxed} if getattr(args, "search", False) else {}


def volume_id(args) -> str:
    if getattr(args, "volume", None):
        return str(Path(args.volume).resolve())
    return f"phantom:{args.phantom_size}"


def run(args) -> int:
    """Check the options, the scheduler (a bounded wait) and the desired ROI before any work;
    run or resume the study. A call that fails before its first run leaves no study behind."""
    from sonoservo.studies.common import check_scheduler_timeout, connect_scheduler
    from sonoservo.studies.domain import run_domain

    prior = C.global_stage_prior(args, args.probe)   # a bad file is refused before any work
    settings = build_settings(args, prior)
    timeout = check_scheduler_timeout(args.scheduler_timeout)
    C.refuse_without(args, "--scheduler ADDRESS", args.scheduler is not None,
                     {"scheduler_timeout": DEFAULT_SCHEDULER_TIMEOUT}, " (the local cluster needs no wait)")
    if args.scheduler is not None:
        connect_scheduler(args.scheduler, timeout).close()  # before the volume is made or read
    volume = C.load_volume_arg(args)
    existed = Path(args.out).exists()
    out = C.out_dir(args.out)
    try:
        s = run_domain(settings, volume, out, volume_id=volume_id(args), scheduler=args.scheduler,
                       workers=args.workers, progress=not args.quiet, scheduler_timeout=timeout, prior=prior)
    except BaseException:
        if not existed and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise
    tc = s["this_call"]
    wall = tc["wall_s"]
    print(f"  {tc['runs']} runs in {wall:.1f} s ({tc['resumed_from']} already done)"
          + (f", {wall / tc['runs']:.2f} s elapsed per run, "
             + (f"{tc['workers']} worker(s)" if tc["workers"] else "in this process") if tc["runs"] else ""))
    print(f"  wrote {out}/domain.csv, domain.json, summary.json, domain.png")
    return 0


__all__ = ["build_settings", "register", "run"]
