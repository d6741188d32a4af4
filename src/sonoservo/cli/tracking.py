"""``sonoservo tracking``: keep the desired image while the volume moves (docs/MODEL.md §7, Fig. 9–10)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from sonoservo.servo.laws import difference_image
from sonoservo.se3 import parse_pose
from sonoservo.cli import _common as C
from sonoservo.cli._timing import add_timing_options, timing_kwargs
from sonoservo.cli import add_record_option, check_record, output_name


def register(sub):
    p = sub.add_parser(
        "tracking",
        help="tracking task: the probe compensates the motion of the volume",
        description="Tracking task (paper Fig. 9 and 10). The initial image is the desired one (at "
                    "--desired-pose); the volume moves rigidly along --motion and the probe servoes "
                    "to keep the image, optionally with a Kalman predictor of the target velocity fed "
                    "forward (--kalman). Units: mm, degrees, s. Writes DIR/result.json, DIR/trace.csv "
                    "and plots. Exit status (docs/OUTCOMES.md): 0 "
                    "tracked the whole duration, 1 another stop, 2 bad input, 3 a fault, 130 interrupted.")
    C.add_volume_options(p)
    C.add_feature_options(p)
    C.add_probe_options(p)
    C.add_control_options(p, gain=1.5, max_iter=1_000_000)
    C.add_disturbance_options(p)
    C.add_imaging_options(p)
    add_timing_options(p, "tracking")
    g = p.add_argument_group("task")
    g.add_argument("--motion", default="sin:ty=7mm,tz=15mm,period=5s",
                   help="motion of the volume: 'none', 'sin:AXIS=VALUE,...,period=Ts[,phase=Ddeg]', "
                        "'breath:ty=10mm,period=4s', 'step:AXIS=VALUE,...,at=Ts' (a step of the pose at "
                        "time at, held after: e.g. '...,period=5s+step:tz=20mm,rx=10deg,at=5s'), "
                        "profiles joined by '+', or a trajectory CSV "
                        "(t,tx,ty,tz,rx,ry,rz in s, mm, deg) (default: the paper's Fig. 9 %(default)s)")
    g.add_argument("--duration", type=float, default=12.0, help="tracked time in s (default: %(default)s)")
    g.add_argument("--desired-pose", default="0,0,0,0,0,0", metavar="X,Y,Z,RX,RY,RZ",
                   help="desired probe pose in the volume frame at t = 0, mm and θu degrees "
                        "(default: the volume centre)")
    g.add_argument("--robot", default="free", choices=["free", "viper"],
                   help="probe carrier: a free-flying probe or a simulated Adept Viper s850 arm (default: %(default)s)")
    C.add_force_options(g)
    C.add_odometry_option(g, "tracking")
    g.add_argument("--settle", type=float, default=1.0, metavar="S",
                   help="the steady_* statistics leave out the first S seconds (default: %(default)s)")
    k = p.add_argument_group("Kalman predictor of the target velocity")
    k.add_argument("--kalman", action="store_true",
                   help="feed the Kalman prediction of the target twist forward: "
                        "v = −λ L̂⁺(s − s*) + v̂_target")
    k.add_argument("--kalman-q", default=_KALMAN_DEFAULTS["kalman_q"], metavar="MM,DEG",
                   help="process-noise densities of the white jerk (order 2) or acceleration (order 1): "
                        "translation (mm/s³)²·s, rotation (deg/s³)²·s (default: %(default)s)")
    k.add_argument("--kalman-r", default=_KALMAN_DEFAULTS["kalman_r"], metavar="MM,DEG",
                   help="variances of one velocity measurement: (mm/s)², (deg/s)² (default: %(default)s)")
    k.add_argument("--kalman-order", type=int, default=_KALMAN_DEFAULTS["kalman_order"], choices=[1, 2],
                   help="2: velocity + acceleration state; 1: velocity random walk (default: %(default)s)")
    k.add_argument("--kalman-ahead", type=float, default=_KALMAN_DEFAULTS["kalman_ahead"], metavar="PERIODS",
                   help="prediction horizon in control periods (default: %(default)s)")
    s = p.add_argument_group("losing the target")
    s.add_argument("--loss-correlation", type=float, default=0.5, metavar="RHO",
                   help="the target is lost when the normalised correlation between the ROI and the "
                        "desired ROI stays below RHO for --loss-patience iterations; 0 disables "
                        "(default: %(default)s)")
    s.add_argument("--loss-patience", type=int, default=10, metavar="N",
                   help="iterations below --loss-correlation before stopping (default: %(default)s)")
    s.add_argument("--no-loss-hold", action="store_true",
                   help="keep servoing while ρ is below --loss-correlation (default: after the first such "
                        "frame the probe holds, unless ρ rises by more than 0.01 per frame, until ρ recovers "
                        "or the loss fires, rather than servo on a wrong image)")
    s.add_argument("--lost-error", default="20,20", metavar="MM,DEG",
                   help="a run that lasts its duration tracked only if its pose error (norms of the "
                        "translation and of the rotation) stayed within these; else it is lost "
                        "(target_lost, exit status 1) (default: %(default)s)")
    s.add_argument("--max-outside", type=float, default=0.25, metavar="FRACTION",
                   help="stop when more than this fraction of the ROI samples is outside the volume "
                        "(default: %(default)s)")
    _add_reacquire_options(p)
    o = p.add_argument_group("output")
    C.add_output_options(o, "out/tracking")
    add_record_option(o)
    o.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=run)


def _add_reacquire_options(p):
    r = p.add_argument_group("re-acquiring a lost target (docs/GLOBAL.md §7; 2d probe, free carrier)")
    r.add_argument("--reacquire", action="store_true",
                   help="when the target is lost (the --loss-correlation test) do not stop: run the global stage "
                        "(--prior-volume FILE, or the bounded --search, the default), move there under pose "
                        "control while the tissue keeps moving, check the image (masked NCC) and resume tracking "
                        "with a fresh servo; result.json lists the lost_intervals [start_s, end_s]. A failed "
                        "re-acquisition stops the run (target_lost), a goal outside --reacquire-box too "
                        "(workspace_limit)")
    r.add_argument("--prior-volume", default=None, metavar="FILE",
                   help="with --reacquire: a prior volume of the region (e.g. from `sonoservo sweep`); the current "
                        "and the desired images are registered in it, the probe moves by their relative pose")
    r.add_argument("--search", action="store_true",
                   help="with --reacquire: the bounded search about the pose at the loss (elevation ± "
                        "--search-range MM, tilts ± DEG), executed at --reacquire-speed; the default stage")
    r.add_argument("--search-range", default=_REACQUIRE_DEFAULTS["search_range"], metavar="MM,DEG",
                   help="the search's elevation and tilt half-ranges (steps 1 mm, 2°) (default: %(default)s)")
    r.add_argument("--max-reacquisitions", type=int, default=_REACQUIRE_DEFAULTS["max_reacquisitions"], metavar="N",
                   help="re-acquisitions allowed in one run; the next loss stops it (default: %(default)s)")
    r.add_argument("--reacquire-attempts", type=int, default=_REACQUIRE_DEFAULTS["reacquire_attempts"], metavar="N",
                   help="registrations per re-acquisition with --prior-volume (default: %(default)s)")
    r.add_argument("--reacquire-latency", default=_REACQUIRE_DEFAULTS["reacquire_latency"], metavar="S",
                   help="seconds the probe holds still while a registration runs: a number, or 'measured' "
                        "(its compute time on this machine) (default: %(default)s)")
    r.add_argument("--reacquire-speed", default=_REACQUIRE_DEFAULTS["reacquire_speed"], metavar="MM_S,DEG_S",
                   help="speed bounds of the re-acquisition's moves and of the search (default: %(default)s)")
    r.add_argument("--reacquire-min-ncc", type=float, default=_REACQUIRE_DEFAULTS["reacquire_min_ncc"], metavar="NCC",
                   help="hand-over check: the image reached must match the desired one with a masked NCC above "
                        "this and above the image's at the loss (default: %(default)s)")
    r.add_argument("--reacquire-predict", default=_REACQUIRE_DEFAULTS["reacquire_predict"],
                   choices=["none", "velocity", "acceleration"],
                   help="the tissue motion assumed during the re-acquisition, from the twists applied before the "
                        "loss: none, their last value held, or extrapolated with their last rate of change (1 s); "
                        "from the second registration on, the twist between the last two registered target poses "
                        "(default: %(default)s)")
    r.add_argument("--reacquire-box", default=_REACQUIRE_DEFAULTS["reacquire_box"], metavar="MM,DEG",
                   help="safety box: the re-acquisition never sends the probe farther than this from its pose at "
                        "t = 0 (default: %(default)s)")


def _reacquire_config(args):
    """The ReacquireConfig of --reacquire (None without), the prior loaded (a bad file is refused here)."""
    if not args.reacquire:
        if args.prior_volume is not None or args.search:
            raise ValueError("--prior-volume / --search choose the global stage of --reacquire on tracking: "
                             "add --reacquire (the run starts at the desired image)")
        return None
    if args.prior_volume is not None and args.search:
        raise ValueError("--prior-volume and --search: choose one global stage")
    if args.probe != "2d" or args.robot != "free":
        raise ValueError(f"--reacquire needs --probe 2d and --robot free (the pose servo moves a free probe), got "
                         f"--probe {args.probe} --robot {args.robot}")
    from sonoservo.tasks.global_stage import SearchConfig
    from sonoservo.tasks.reacquire import ReacquireConfig

    zr, tr = C.mm_deg_pair(args.search_range, "--search-range", positive=True)
    speed = C.mm_deg_pair(args.reacquire_speed, "--reacquire-speed", positive=True)
    box = C.mm_deg_pair(args.reacquire_box, "--reacquire-box", positive=True)
    lat = args.reacquire_latency.strip().lower()
    try:
        latency = None if lat == "measured" else float(lat)
    except ValueError:
        raise ValueError(f"--reacquire-latency: expected a number of seconds ≥ 0 or 'measured', "
                         f"got {args.reacquire_latency!r}") from None
    prior = None
    if args.prior_volume is not None:
        prior = C.load_prior(args.prior_volume)
    for name in ("max_reacquisitions", "reacquire_attempts"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}: expected an integer ≥ 1, got {getattr(args, name)}")
    try:
        search = SearchConfig(z_range=zr, tilt_range=tr, speed=speed)
    except ValueError as exc:
        raise ValueError(f"--search-range {args.search_range}: {exc}") from None
    return ReacquireConfig(prior=prior, search=search,
                           max_reacquisitions=args.max_reacquisitions, attempts=args.reacquire_attempts,
                           latency=latency, min_ncc=args.reacquire_min_ncc, max_speed=speed, box=box,
                           predict=args.reacquire_predict, registration_velocity=args.reacquire_predict != "none")


def _si_pair_text(name):
    """The TrackingConfig default of a (translation, rotation) variance pair in mm and deg units."""
    import dataclasses

    from sonoservo.tasks.tracking import TrackingConfig

    a, b = next(f.default for f in dataclasses.fields(TrackingConfig) if f.name == name)
    return f"{a * 1e6:.6g},{b * np.rad2deg(1.0) ** 2:.4g}"


#: the options of --reacquire and of --kalman with their defaults: given without their switch they
#: would be ignored, so they are refused (:func:`~sonoservo.cli._common.refuse_without`)
_REACQUIRE_DEFAULTS = {"search_range": "20,20", "max_reacquisitions": 3, "reacquire_attempts": 4,
                       "reacquire_latency": "measured", "reacquire_speed": "100,60", "reacquire_min_ncc": 0.2,
                       "reacquire_predict": "acceleration", "reacquire_box": "80,45"}
_KALMAN_DEFAULTS = {"kalman_q": _si_pair_text("kalman_q"), "kalman_r": _si_pair_text("kalman_r"),
                    "kalman_order": 2, "kalman_ahead": 1.0}

#: the options of positioning's coarse levels: tracking has none (the finest σ only)
_COARSE_DEFAULTS = {"coarse_roi": None, "coarse_moments": 0, "escalate": "auto", "escalate_ratio": 0.25,
                    **C.COARSE_LAW_DEFAULTS}


def build_config(args):
    from sonoservo.tasks.tracking import TrackingConfig
    from sonoservo.sim.motion_spec import parse_motion

    C.refuse_without(args, "--reacquire", args.reacquire, _REACQUIRE_DEFAULTS)
    C.refuse_without(args, "--kalman", args.kalman, _KALMAN_DEFAULTS)
    C.refuse_coarse_options(args, _COARSE_DEFAULTS, "tracking starts at the desired image and servos at the "
                            "finest σ of --smoothing only", " (they act on positioning and domain)")
    if not (args.duration >= 0 and np.isfinite(args.duration)):
        raise ValueError(f"--duration must be ≥ 0 s, got {args.duration}")
    if args.settle != 1.0 and np.isfinite(args.settle) and args.settle >= args.duration:
        raise ValueError(f"--settle {args.settle:g} s: the steady-state statistics count the time after it, and "
                         f"--duration is {args.duration:g} s; choose --settle below --duration")
    if np.isfinite(args.period) and args.period > 0:   # (--period itself is checked with the law's options)
        n = float(np.floor(args.duration / args.period + 1e-9)) + 1   # TrackingConfig.n_iterations, as a float
        # (--duration 1e308 must not overflow int())
        if n > args.max_iter:
            raise ValueError(f"--duration {args.duration:g} s needs {n:.3g} iterations at --period {args.period:g} s, "
                             f"more than --max-iter {args.max_iter}: raise --max-iter or shorten --duration")
    fc = C.feature_config(args, args.probe)
    motion = parse_motion(args.motion, period=args.period, duration=args.duration)
    q = C.mm_deg_pair(args.kalman_q, "--kalman-q", 2)
    r = C.mm_deg_pair(args.kalman_r, "--kalman-r", 2)
    if min(r) <= 0:
        raise ValueError(f"--kalman-r: variances must be > 0, got {args.kalman_r!r}")
    lost = C.mm_deg_pair(args.lost_error, "--lost-error", 1)
    if min(lost) <= 0:
        raise ValueError(f"--lost-error: expected two limits > 0 (mm, deg), got {args.lost_error!r}")
    reacquire = _reacquire_config(args)
    cfg = TrackingConfig(
        probe=args.probe, features=fc, control=C.control_config(args), motion=motion,
        duration=args.duration, period=args.period,
        desired_pose=tuple(C.mm_deg_to_si(parse_pose(args.desired_pose, "--desired-pose"))),
        kalman=args.kalman, kalman_q=q, kalman_r=r, kalman_order=args.kalman_order,
        kalman_ahead=args.kalman_ahead, odometry=C.odometry_config(args, "tracking"),
        loss_correlation=args.loss_correlation, loss_patience=args.loss_patience, loss_hold=not args.no_loss_hold, lost_error=lost,
        max_outside=args.max_outside, settle_time=args.settle, n_frames=args.frames, seed=args.seed, robot=args.robot,
        probe_model=C.probe_from_args(args, args.probe, args.frames), reacquire=reacquire,
        **C.force_kwargs(args), **C.disturbance_kwargs(args),
        **C.imaging_kwargs(args), **timing_kwargs(args))
    return cfg


def run(args) -> int:
    from sonoservo.servo.stops import exit_code
    from sonoservo.tasks.tracking import TRACE_COLUMNS, run_tracking

    cfg = build_config(args)
    record = check_record(args.record, args.overwrite)
    C.check_run_dir(args.out, args.overwrite)   # refused before any work; made once the volume is read
    volume = C.load_volume_arg(args)             # (a bad volume leaves an earlier run as it was)
    out = C.run_dir(args.out, args.overwrite)
    t0 = time.time()
    try:
        sensor = cfg.make_sensor(volume)
        prog = C.Progress(cfg.n_iterations, "tracking", enabled=None if not args.quiet else False)
        res = run_tracking(volume, cfg, sensor=sensor, progress=prog)
        prog.close()
    except KeyboardInterrupt:
        C.write_interrupted(out, "tracking", t0, TRACE_COLUMNS, motion_spec=args.motion)
        raise
    write_outputs(res, out, t0=t0, volume=volume.source, volume_intensity_map=volume.intensity_map, motion_spec=args.motion, record=record)
    if record:
        from sonoservo.tasks.record import record_run

        record_run(record, res, sensor, volume=volume, period=cfg.period, desired_pose=cfg.desired_pose)
    print_summary(res, out)
    return exit_code(res.reason, "tracking")


def print_summary(res, out):
    e, r = res.max_pose_error, res.rms_pose_error
    status = "LOST" if res.lost else ("tracked" if res.reason.value == "iteration_limit" else "stopped")
    print(f"{status} ({res.reason.value}): {res.message}")
    lag = res.extra.get("proportional_lag_estimate")
    if res.lost and not res.extra.get("kalman") and lag:
        print(f"  hint: a proportional law lags this motion by about {np.linalg.norm(lag[:3]):.1f} mm at "
              f"λ = {res.extra.get('gain'):g}; feed the target velocity forward (--kalman) or raise --gain "
              f"(λ·period up to about 0.5)")
    print(f"  max pose error ({e[0]:.3f}, {e[1]:.3f}, {e[2]:.3f} mm, {e[3]:.3f}, {e[4]:.3f}, {e[5]:.3f} deg), "
          f"rms ({r[0]:.3f}, {r[1]:.3f}, {r[2]:.3f} mm, {r[3]:.3f}, {r[4]:.3f}, {r[5]:.3f} deg)")
    for ev in res.extra.get("reacquisitions") or ():
        print(f"  lost at {ev['start_s']:.2f} s (detected {ev['detected_s']:.2f} s), {ev['stage']}: {ev['outcome']}"
              + (f" at {ev['end_s']:.2f} s" if ev["end_s"] is not None else ""))
    print(f"  visual error max {res.max_visual_error:.2f}, rms {res.rms_visual_error:.2f} grey levels; "
          f"{res.mean_iteration_ms:.3f} ms/iteration over {res.tracked_time:.2f} s")
    print(f"  wrote {out}/result.json, trace.csv, target_motion.png, visual_error.png, pose_error.png, "
          f"gz_pixel.png, target_velocity.png, difference_final.png"
          + (", force.png" if res.extra.get("force_n", 0) > 0 else ""))


_PLOTS = ["target_motion.png", "visual_error.png", "pose_error.png", "gz_pixel.png", "target_velocity.png",
          "difference_final.png"]


def write_outputs(res, out: Path, t0=None, record=None, **fields):
    """Result files of a tracking run: trace.csv and result.json first (written whole, a signal
    waits for them; ``fields`` go into result.json; ``record``, the Rerun recording's path written
    after, is listed in its "outputs"), then the plots of the paper's Fig. 9 and 10."""
    from sonoservo.tasks import plots
    from sonoservo.tasks.tracking import TRACE_COLUMNS

    out = Path(out)
    force = res.extra.get("force_n", 0) > 0
    with C.signals_deferred():
        C.write_trace(out / "trace.csv", TRACE_COLUMNS, res.trace)
        names = ["result.json", "trace.csv", *_PLOTS] + (["force.png"] if force else [])
        C.write_result(out, res, t0, outputs=names + ([output_name(out, record)] if record else []), **fields)
    if not len(res.trace):
        return
    tr = res.trace
    t = tr[:, TRACE_COLUMNS.index("time_s")]
    col = {c: i for i, c in enumerate(TRACE_COLUMNS)}
    tag = "lost: " + res.reason.value if res.lost else res.reason.value
    tgt = {n: tr[:, col["target_" + n]] for n in ("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg")
           if np.any(tr[:, col["target_" + n]] != 0)} or {"tx_mm": tr[:, col["target_tx_mm"]]}
    plots.plot_series(t, tgt, out / "target_motion.png", "volume motion (mm, deg)",
                      title="Motion of the volume (object motion)")
    plots.plot_visual_error(t, tr[:, col["visual_error"]], out / "visual_error.png",
                            title=f"Visual error ({tag})")
    i0 = col["tx_mm"]
    plots.plot_pose_error(t, tr[:, i0:i0 + 6], out / "pose_error.png",
                          title="Probe pose relative to the moving target")
    gz = {"gz used by the controller": tr[:, col["gz_pixel"]],
          "gz* (5 parallel images at the desired pose)": np.full(len(t), res.gz_reference)}
    plots.plot_series(t, gz, out / "gz_pixel.png", "gz (grey level / mm)",
                      title=f"Out-of-plane gradient of ROI pixel {tuple(res.gz_pixel)}")
    vel = {}
    for a, lab in (("vy_mm_s", "vy"), ("vz_mm_s", "vz")):
        vel[f"{lab} true target"] = tr[:, col["vtrue_" + a]]
        if res.extra.get("kalman"):
            vel[f"{lab} Kalman v̂"] = tr[:, col["vhat_" + a]]
        vel[f"{lab} probe command"] = tr[:, col[a]]
    plots.plot_series(t, vel, out / "target_velocity.png", "velocity (mm/s, probe frame)",
                      title="Target velocity and probe command")
    plots.save_difference(difference_image(res.final_roi, res.desired_roi), out / "difference_final.png",
                          "final difference image")
    if res.extra.get("force_n", 0) > 0:
        plots.plot_series(t, {"measured contact force (N)": tr[:, col["force_n"]],
                              "set point (N)": np.full(len(t), res.extra["force_n"]),
                              "ROI shift (rows)": tr[:, col["roi_shift_px"]]},
                          out / "force.png", "N / rows", title="Hybrid force/vision: contact force along y_p")
