"""``sonoservo positioning``: servo the probe back to a desired image (docs/MODEL.md §7)."""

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
        "positioning",
        help="positioning task: servo a free-flying probe back to a desired image",
        description="Positioning task (paper Fig. 6 and 8). The desired image is recorded at "
                    "--desired-pose; the probe starts at that pose composed with --initial-error "
                    "(expressed in the desired probe frame) and is servoed back. Units: mm, degrees, s. "
                    "Writes DIR/result.json, DIR/trace.csv and plots. Exit status (docs/OUTCOMES.md): 0 "
                    "converged, 1 another stop, 2 bad input, 3 a fault, 130 interrupted.")
    C.add_volume_options(p)
    C.add_feature_options(p)
    C.add_probe_options(p)
    C.add_control_options(p)
    C.add_disturbance_options(p)
    C.add_imaging_options(p)
    add_timing_options(p, "positioning")
    C.add_odometry_option(p, "positioning")
    g = p.add_argument_group("task")
    g.add_argument("--initial-error", default="10,-8,10,-10,-10,6", metavar="TX,TY,TZ,RX,RY,RZ",
                   help="initial pose error in the desired probe frame, mm and θu degrees "
                        "(default: the paper's Fig. 6 start %(default)s)")
    g.add_argument("--desired-pose", default="0,0,0,0,0,0", metavar="X,Y,Z,RX,RY,RZ",
                   help="desired probe pose in the volume frame, mm and θu degrees (default: the volume centre)")
    g.add_argument("--robot", default="free", choices=["free", "viper"],
                   help="probe carrier: a free-flying probe, or a simulated Adept Viper s850 arm "
                        "(q̇ = J⁻¹ eW_p v, damped, joint limits) (default: %(default)s)")
    C.add_force_options(g)
    C.add_output_options(g, "out/positioning")
    g.add_argument("--video", default=None, metavar="FILE",
                   help="write an animation (.mp4 or .gif): probe image with its ROI beside the difference "
                        "image (checked before the run; an existing file needs --overwrite)")
    add_record_option(g)
    g.add_argument("--quiet", action="store_true", help="no progress line")
    g = p.add_argument_group("far starts: the global stage (docs/GLOBAL.md; 2d probe, free carrier)")
    g.add_argument("--prior-volume", default=None, metavar="FILE",
                   help="a prior volume of the region (e.g. from `sonoservo sweep` or `sonoservo reconstruct`): "
                        "register the start image in it, move there under pose control, then the intensity law")
    g.add_argument("--search", action="store_true",
                   help="without a prior volume: a bounded search (elevation sweep ±20 mm, tilts ±20°) for the "
                        "image that best matches the desired one, then the intensity law")
    C.add_global_box_option(g)
    p.set_defaults(func=run)


def build_config(args):
    from sonoservo.tasks.positioning import PositioningConfig

    fc = C.feature_config(args, args.probe)
    return PositioningConfig(
        probe=args.probe, features=fc, control=C.control_config(args), stop=C.stop_config(args),
        period=args.period, initial_error=tuple(C.mm_deg_to_si(parse_pose(args.initial_error, "--initial-error"))),
        desired_pose=tuple(C.mm_deg_to_si(parse_pose(args.desired_pose, "--desired-pose"))),
        n_frames=args.frames, seed=args.seed, robot=args.robot, odometry=C.odometry_config(args, "positioning"),
        probe_model=C.probe_from_args(args, args.probe, args.frames),
        **C.force_kwargs(args), **C.disturbance_kwargs(args),
        **C.imaging_kwargs(args), **timing_kwargs(args))


VIDEO_SUFFIXES = (".mp4", ".gif", ".m4v", ".mov")


def check_video(path, overwrite: bool = False):
    """--video checked before any work: a writable .mp4/.gif/.m4v/.mov path (mp4 needs imageio-ffmpeg);
    None stays None."""
    if path is None:
        return None
    p = C.check_output_file(path, "--video", VIDEO_SUFFIXES, overwrite=overwrite)
    if p.suffix.lower() != ".gif":
        import importlib.util

        if importlib.util.find_spec("imageio_ffmpeg") is None:
            raise ValueError(f"--video {path}: writing {p.suffix} needs the imageio-ffmpeg package; "
                             f"install it or write a .gif")
    return p


def run(args) -> int:
    from sonoservo.servo.stops import exit_code
    from sonoservo.tasks.positioning import TRACE_COLUMNS, run_positioning

    cfg = build_config(args)
    prior = C.global_stage_prior(args, cfg.probe, cfg.robot)
    box = C.global_box(args, prior)
    stage_cfg = None
    if box is not None:
        from sonoservo.tasks.global_stage import GlobalConfig

        stage_cfg = GlobalConfig(box=box)
    video = check_video(args.video, args.overwrite)
    record = check_record(args.record, args.overwrite)
    C.check_run_dir(args.out, args.overwrite)   # refused before any work; made once the volume is read
    volume = C.load_volume_arg(args)             # (a bad volume leaves an earlier run as it was)
    out = C.run_dir(args.out, args.overwrite)
    t0 = time.time()
    try:
        stage = None
        if prior is not None or args.search:
            from sonoservo.tasks.global_stage import global_start

            cfg, stage = global_start(volume, cfg, prior=prior, search=args.search, stage_config=stage_cfg)
            if not args.quiet:
                print(f"global stage ({stage['stage']}): start error {stage['start_error_mm_deg']} → hand-over "
                      f"{stage['handover_error_mm_deg']} (mm, deg)")
                for why in [stage.get("refused")] + [a.get("refused") for a in stage.get("alternatives", [])]:
                    if why:
                        print(f"  {why} (--global-box)")
                if not stage["kept"]:
                    tried = 1 + len(stage.get("alternatives", []))
                    print(f"  no pose found looks more like the desired image than the start (NCC {stage['ncc_start']:.2f}, "
                          f"min {stage['min_ncc']:g}; {tried} candidate(s) tried): the intensity law starts where the probe was")
        sensor = _sensor(volume, cfg)
        prog = C.Progress(cfg.stop.max_iter, "positioning", enabled=None if not args.quiet else False)
        res = run_positioning(volume, cfg, sensor=sensor, progress=prog)
        prog.close()
    except KeyboardInterrupt:
        C.write_interrupted(out, "positioning", t0, TRACE_COLUMNS)
        raise
    write_outputs(res, sensor, out, video=video, period=cfg.period, t0=t0, record=record, bounds=volume,
                  volume=volume.source, volume_intensity_map=volume.intensity_map, **({"global_stage": stage} if stage is not None else {}))
    print_summary(res, out)
    return exit_code(res.reason, "positioning")


def _sensor(volume, cfg):
    return cfg.make_sensor(volume)


def print_summary(res, out):
    e = res.final_pose_error
    print(f"{res.reason.value}: {res.message}")
    print(f"  iterations {res.iterations}, final pose error "
          f"({e[0]:.3f}, {e[1]:.3f}, {e[2]:.3f} mm, {e[3]:.3f}, {e[4]:.3f}, {e[5]:.3f} deg), "
          f"visual error {res.final_visual_error:.3f} grey levels, {res.mean_iteration_ms:.3f} ms/iteration")
    print(f"  wrote {out}/result.json, trace.csv, visual_error.png, pose_error.png, "
          f"difference_initial.png, difference_final.png")


def write_outputs(res, sensor, out: Path, video=None, period=0.04, t0=None, record=None, bounds=None, **fields):
    """The result files of a positioning run: trace.csv and result.json first (written whole, a
    signal waits for them), then the plots, the difference images, the video (``video``, a
    path) and the Rerun recording (``record``, a path; ``bounds`` the volume whose box it shows).
    ``fields`` go into result.json (:func:`~sonoservo.cli._common.write_result`)."""
    from sonoservo.tasks import plots
    from sonoservo.tasks.positioning import TRACE_COLUMNS

    out = Path(out)
    with C.signals_deferred():
        C.write_trace(out / "trace.csv", TRACE_COLUMNS, res.trace)
        C.write_result(out, res, t0, outputs=_outputs(out, video, record), **fields)
    if not len(res.trace):
        return
    t = res.time_s
    sig = res.column("sigma_mm")
    online = res.extra.get("probe") == "2d" and res.extra.get("gradient") == "online"
    gz = ", gz re-initialised" if res.extra.get("c2f_online") == "restart" else ", gz carried"
    marks = [(t[k], f"σ {sig[k - 1]:g} → {sig[k]:g} mm" + (gz if online else ""))
             for k in np.flatnonzero(np.diff(sig)) + 1]
    plots.plot_visual_error(t, res.visual_errors, out / "visual_error.png",
                            title=f"Visual error ({res.reason.value})", marks=marks)
    plots.plot_pose_error(t, res.pose_errors, out / "pose_error.png",
                          title="Pose error (current relative to desired)", marks=marks)
    plots.save_difference(difference_image(res.initial_roi, res.desired_roi), out / "difference_initial.png",
                          "initial difference image")
    plots.save_difference(difference_image(res.final_roi, res.desired_roi), out / "difference_final.png",
                          "final difference image")
    if video:
        write_run_video(res, sensor, video, period)
    if record:
        from sonoservo.tasks.record import record_run

        record_run(record, res, sensor, volume=bounds, period=period)


def _outputs(out: Path, video, record=None) -> list[str]:
    """The files of this run (result.json's "outputs"): names inside ``out``, else full paths."""
    names = ["result.json", "trace.csv", "visual_error.png", "pose_error.png", "difference_initial.png",
             "difference_final.png"]
    for v in (video, record):
        if v is not None:
            names.append(output_name(out, v))
    return names


def _roi_rgb(full, roi):
    a = np.clip(full, 0, 255).astype(np.uint8)
    rgb = np.repeat(a[:, :, None], 3, axis=2)
    if roi is not None:
        v0, u0, h, w = roi.v, roi.u, roi.height, roi.width
        red = np.array([255, 0, 0], np.uint8)
        rgb[v0, u0:u0 + w] = red
        rgb[v0 + h - 1, u0:u0 + w] = red
        rgb[v0:v0 + h, u0] = red
        rgb[v0:v0 + h, u0 + w - 1] = red
    return rgb


def write_run_video(res, sensor, path, period=0.04, max_frames=200):
    """Animation of a run from its pose trace: probe image + ROI | difference image."""
    from sonoservo.tasks import plots

    n = len(res.poses)
    step = max(1, n // max_frames)
    frames = []
    for k in list(range(0, n, step)) + [n - 1]:
        T = res.poses[k]
        sensor.set_acquisition(k * period)   # the time-dependent imaging effects of that frame
        full = sensor.full_image(T)
        ob = sensor.observe(T, gradient=False)
        diff = np.clip(difference_image(ob.image, res.desired_roi), 0, 255).astype(np.uint8)
        left = _roi_rgb(full, sensor.probe.roi if sensor.kind != "matrix" else None)
        H = max(left.shape[0], diff.shape[0])
        canvas = np.zeros((H, left.shape[1] + diff.shape[1] + 8, 3), np.uint8)
        canvas[:left.shape[0], :left.shape[1]] = left
        canvas[:diff.shape[0], left.shape[1] + 8:] = diff[:, :, None]
        frames.append(canvas)
    sensor.reset()
    return plots.write_video(frames, path, fps=max(1, int(round(1.0 / (period * step)))))
