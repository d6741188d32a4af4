"""Options shared by the servo subcommands (positioning, tracking, domain, reproduce), and the
output rules of every command (docs/OUTCOMES.md): output paths checked before any work
(:func:`out_dir`, :func:`check_output_file`), one run per output folder (:func:`run_dir`), result
files written whole (:func:`write_result`, :func:`write_trace`).

CLI units are mm and degrees; everything is converted to SI here, once.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from sonoservo.servo.laws import TRUST_MODES, ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.tasks.results import atomic_open, write_json  # noqa: F401 (C.write_json)
from sonoservo.cli._output import (  # noqa: F401  (the output paths, re-exported)
    RUN_FILES, OutputPathError, add_output_options, check_distinct_files, check_output_file, check_output_path,
    check_run_dir, out_dir, run_dir)
from sonoservo.cli._parse import (  # noqa: F401  (the value syntax, re-exported)
    MAX_BLOCK_SIDE, MAX_BLOCK_VOXELS, MAX_IMAGE_SIDE, SIZE_FORMS, SMOOTHING_HELP, _finite_pos, check_numbers,
    mm_deg_pair, mm_deg_to_si, parse_calibration, parse_floats, parse_size, parse_smoothing, parse_spacing,
    seed_rule)
from sonoservo.cli._features import (  # noqa: F401  (the feature options, re-exported)
    DEFAULT_GRADIENT, ONLINE_RULES, add_feature_options, feature_config, inapplicable_options)
from sonoservo.cli._volume import (  # noqa: F401 (re-exported)
    add_volume_options, black_level_rule, grey_volume, load_volume_arg)
from sonoservo.cli._prior import (  # noqa: F401  (the global stage's prior and box, re-exported)
    add_global_box_option, global_box, global_stage_prior, load_prior)


#: the options of --coarse-law descent and their defaults (refused without it)
DESCENT_DEFAULTS = {"descent_gain": 4.0, "descent_sigma": 16.0, "descent_until": 0.25}
#: the coarse levels' law options and their defaults (a command that servos at the finest σ only refuses them)
COARSE_LAW_DEFAULTS = {"coarse_law": "gn", **DESCENT_DEFAULTS}


def refuse_coarse_options(args, defaults: dict, why: str, after: str = "") -> None:
    """Refuse the coarse levels' options of ``defaults`` (dest → default) given to a command
    that servos at the finest σ only (``why``): they would be ignored (ValueError naming them)."""
    given = given_options(args, defaults)
    if given:
        raise ValueError(f"{', '.join(given)}: {why}, so the coarse levels' options would be ignored; remove "
                         f"{'it' if len(given) == 1 else 'them'}{after}")


def add_control_options(p, gain=1.0, max_iter=2000, period=0.04, matrix_choices=("current", "desired", "mean")):
    g = p.add_argument_group("control law")
    g.add_argument("--matrix", default="current", choices=list(matrix_choices),
                   help="interaction matrix estimate: current, desired (L_s* once) or mean (default: %(default)s)")
    g.add_argument("--law", default="gn", choices=["gn", "lm"],
                   help="Gauss-Newton (the paper's) or Levenberg-Marquardt (default: %(default)s)")
    g.add_argument("--mu", type=float, default=0.01, help="LM damping μ (default: %(default)s)")
    g.add_argument("--trust", default="none", choices=list(TRUST_MODES),
                   help="trust region: adapt the LM damping (damping) or scale the step (step) by the ratio of "
                        "the actual to the predicted decrease of the visual error (docs/METHOD.md §1d) "
                        "(default: %(default)s)")
    g.add_argument("--trust-limit", type=float, default=100.0,
                   help="--trust: largest damping μ, or 1/smallest step scale, ≥ 1 (default: %(default)s)")
    g.add_argument("--coarse-law", default="gn", choices=["gn", "descent"],
                   help="the law of the --smoothing levels coarser than the finest: gn (--law at every level) "
                        "or descent, the steepest descent in a block-scaled metric at the levels of σ ≥ "
                        "--descent-sigma, which far starts need (docs/MODEL.md §5.7, docs/METHOD.md §1d) "
                        "(default: %(default)s)")
    g.add_argument("--descent-gain", type=float, default=DESCENT_DEFAULTS["descent_gain"], metavar="K",
                   help="--coarse-law descent: its gain, K × λ, in (0, 20] (default: %(default)s)")
    g.add_argument("--descent-sigma", type=float, default=DESCENT_DEFAULTS["descent_sigma"], metavar="MM",
                   help="--coarse-law descent: the levels of σ ≥ MM use it, the finer ones --law; 0 = every "
                        "coarse level (default: %(default)s)")
    g.add_argument("--descent-until", type=float, default=DESCENT_DEFAULTS["descent_until"], metavar="FRACTION",
                   help="--coarse-law descent: a level turns to --law once its visual error is below FRACTION × "
                        "its first; 0 = descent throughout the level (default: %(default)s)")
    g.add_argument("--gain", type=float, default=gain, help="gain λ in 1/s (default: %(default)s)")
    g.add_argument("--period", type=float, default=period,
                   help="control period in s (default: %(default)s, the paper's 25 Hz)")
    g.add_argument("--max-speed", default="50,30", metavar="MM_S,DEG_S",
                   help="velocity saturation: linear mm/s, angular deg/s (default: %(default)s)")
    g.add_argument("--max-iter", type=int, default=max_iter, help="iteration limit (default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="seed of the noises (default: %(default)s)")


def add_disturbance_options(p):
    g = p.add_argument_group("noise and calibration (docs/MODEL.md §2)")
    g.add_argument("--intensity-noise", type=float, default=0.0, metavar="VAR",
                   help="variance of the Gaussian pixel noise, grey levels² (paper: 3; default 0)")
    g.add_argument("--pose-noise", default="0,0", metavar="MM,DEG",
                   help="std of the noise on measured probe poses, mm and deg (paper: 3,1; default 0,0)")
    g.add_argument("--calibration-error", default="0", metavar="MM,DEG|6 VALUES",
                   help="end-effector-to-image calibration error: 'mm,deg' on every axis (signs "
                        "alternate +,−,+), or 6 values tx,ty,tz,rx,ry,rz (mm, deg) (paper: 5,5; default 0)")


def add_imaging_options(p):
    """--imaging (the simulated scanner's acquisition effects) and the robust law's --weights and
    --intensity-model (docs/MODEL.md §10–§11)."""
    from sonoservo.imaging.effects_spec import IMAGING_HELP
    from sonoservo.servo.robust import INTENSITY_MODELS, WEIGHTS

    g = p.add_argument_group("imaging effects and robust law (docs/MODEL.md §10–§11)")
    g.add_argument("--imaging", default="none", metavar="SPEC",
                   help="acquisition effects of the simulated scanner, profiles joined by '+' "
                        "(e.g. gain:drift=6dB,period=10s+shadow:rib); " + IMAGING_HELP + " (default: none)")
    g.add_argument("--weights", default="none", metavar="{" + ",".join(WEIGHTS) + "}[+confidence]",
                   help="per-pixel weights in the law: an M-estimator on a MAD scale (huber, tukey), the "
                        "ultrasound confidence map (confidence), or both (tukey+confidence) (default: none)")
    g.add_argument("--intensity-model", default="constant", choices=list(INTENSITY_MODELS),
                   help="intensity change estimated with the motion: gain (an offset: a gain change in dB), "
                        "affine (offset and contrast), affine+depth (and TGC) (default: constant, the paper)")


def imaging_kwargs(args) -> dict:
    """The task config's imaging and robust-law fields of --imaging, --weights, --intensity-model."""
    return {"imaging": args.imaging, "weights": args.weights, "intensity_model": args.intensity_model}


def given_options(args, defaults: dict) -> list[str]:
    """The options of ``defaults`` (dest → its default) set to another value, as '--name'."""
    return ["--" + d.replace("_", "-") for d, v in defaults.items() if getattr(args, d, v) != v]


def refuse_without(args, switch: str, on: bool, defaults: dict, why: str = "") -> None:
    """Refuse the options of ``defaults`` (dest → its default) set to another value while the
    ``switch`` they belong to is off (``on`` False): they would be ignored. The ValueError names
    each and the switch (``why``: a parenthesis on it)."""
    if on:
        return
    bad = given_options(args, defaults)
    if bad:
        raise ValueError(f"{', '.join(bad)}: only with {switch}{why}; add {switch.split()[0]} or remove "
                         f"{'it' if len(bad) == 1 else 'them'}")


#: the longest control period (s) the commands accept: 0.1 Hz
MAX_PERIOD = 10.0


#: the defaults of --force-gain (1/s) and --stiffness (N/m): options of the force control only
FORCE_DEFAULTS = {"force_gain": 3.0, "stiffness": 1000.0}

#: the largest contact-force setpoint (N) the commands accept (probes are held at 1–30 N)
MAX_FORCE = 100.0


#: the largest --max-iter (each iteration keeps a row of the trace in memory)
MAX_ITER = 1_000_000


def control_config(args) -> ControlConfig:
    """ControlConfig of --gain, --law, --mu, --matrix, --max-speed (mm/s, deg/s → SI); checks
    --period, --max-iter and --seed too."""
    check_numbers(args, [
        ("--gain", _finite_pos, "a gain λ > 0 (1/s)"),
        ("--mu", lambda v: math.isfinite(v) and v >= 0, "a damping μ ≥ 0"),
        ("--period", lambda v: math.isfinite(v) and 0 < v <= MAX_PERIOD, f"a control period in (0, {MAX_PERIOD:g}] s"),
        ("--max-iter", lambda v: 1 <= v <= MAX_ITER, f"an iteration limit in [1, {MAX_ITER}] (its trace is "
                                                     "kept in memory: 11 h of servoing at 25 Hz)"),
        ("--trust-limit", lambda v: math.isfinite(v) and v >= 1, "a limit ≥ 1 (largest μ, 1/smallest scale)"),
        ("--seed", lambda v: v >= 0, "a seed ≥ 0")])
    if args.gain * args.period > 2:
        raise ValueError(f"--gain {args.gain:g} with --period {args.period:g} s: λ·period = {args.gain * args.period:.3g} > 2, "
                         f"where each step of the discrete loop (e ← (1 − λ·period)·e) overshoots the goal by more "
                         f"than the error it started from; choose --gain ≤ {2 / args.period:.3g}")
    if args.law != "lm" and getattr(args, "mu", 0.01) != 0.01:
        raise ValueError(f"--mu {args.mu}: the damping of --law lm only; --law is {args.law}")
    ms = parse_floats(args.max_speed, "--max-speed", 2)
    if min(ms) <= 0:
        raise ValueError(f"--max-speed {args.max_speed}: expected two speeds > 0 (mm/s, deg/s)")
    law = getattr(args, "coarse_law", "gn")
    refuse_without(args, "--coarse-law descent", law == "descent", DESCENT_DEFAULTS)
    refuse_without(args, "--trust damping|step", getattr(args, "trust", "none") != "none", {"trust_limit": 100.0})
    check_numbers(args, [("--descent-gain", lambda v: math.isfinite(v) and 0 < v <= 20, "a gain in (0, 20] (× λ)"),
                         ("--descent-sigma", lambda v: math.isfinite(v) and 0 <= v <= 1000, "a σ in [0, 1000] mm"),
                         ("--descent-until", lambda v: math.isfinite(v) and 0 <= v < 1, "a fraction in [0, 1)")])
    if law == "descent" and getattr(args, "trust", "none") != "none":
        raise ValueError(f"--coarse-law descent with --trust {args.trust}: the trust region adapts the law's "
                         f"Gauss-Newton / LM model; use one or the other")
    return ControlConfig(gain=args.gain, law=args.law, mu=args.mu, matrix=args.matrix,
                         max_linear_speed=ms[0] * 1e-3, max_angular_speed=np.deg2rad(ms[1]),
                         trust=getattr(args, "trust", "none"), trust_limit=getattr(args, "trust_limit", 100.0),
                         coarse_law=law, descent_gain=getattr(args, "descent_gain", DESCENT_DEFAULTS["descent_gain"]),
                         descent_sigma=getattr(args, "descent_sigma", DESCENT_DEFAULTS["descent_sigma"]) * 1e-3,
                         descent_until=getattr(args, "descent_until", DESCENT_DEFAULTS["descent_until"]))


def stop_config(args) -> StopConfig:
    return StopConfig(max_iter=args.max_iter)


def disturbance_kwargs(args) -> dict:
    pn = parse_floats(args.pose_noise, "--pose-noise", 2)
    if min(pn) < 0:
        raise ValueError(f"--pose-noise {args.pose_noise}: expected two standard deviations ≥ 0 (mm, deg)")
    from sonoservo.sim.noise import MAX_VARIANCE

    if not 0 <= args.intensity_noise <= MAX_VARIANCE:
        raise ValueError(f"--intensity-noise is a variance in grey², must be in [0, {MAX_VARIANCE:g}] (σ ≤ 255 grey "
                         f"levels), got {args.intensity_noise}")
    return {"intensity_noise": args.intensity_noise,
            "pose_noise": (pn[0] * 1e-3, float(np.deg2rad(pn[1]))),
            "calibration_error": tuple(parse_calibration(args.calibration_error))}


def add_probe_options(p):
    """Probe geometry options (mm, degrees, pixels); unset = the paper's probe of the kind."""
    g = p.add_argument_group("probe geometry (default: the paper's probes)")
    g.add_argument("--image-size", default=None, metavar="WxH",
                   help="2d/motorized: image size in pixels, width (u, lateral) x height (v, depth) "
                        "(default: 250x250; at most 4096 a side)")
    g.add_argument("--pixel-size", default=None, metavar="MM[,MM]",
                   help="2d/motorized: pixel size sx[,sy] in mm (default: 0.6)")
    g.add_argument("--roi-size", default=None, metavar="WxH",
                   help="2d/motorized: centred ROI in pixels, width x height (default: 100x150; at most 4096 a side)")
    g.add_argument("--alpha", type=float, default=None, metavar="DEG",
                   help="motorized: motor step between the tilted frames, degrees (default: 1.4)")
    g.add_argument("--motor-offset", type=float, default=None, metavar="MM",
                   help="motorized: distance from the motor axis to the first image row, mm (default: 40)")
    g.add_argument("--block-size", default=None, metavar="NXxNYxNZ",
                   help="matrix: voxel block, width (x, lateral) x height (y, depth) x depth (z, "
                        "elevation) (default: 80x60x41; at most 512 a side, 2^24 voxels in all)")
    g.add_argument("--voxel-size", default=None, metavar="MM[,MM,MM]",
                   help="matrix: voxel size in mm (default: 0.6)")


def probe_from_args(args, kind: str, n_frames: int = 5):
    """The probe model of the --image-size … --voxel-size options, or None when none is set."""
    from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D

    names = {"image_size": "--image-size", "pixel_size": "--pixel-size", "roi_size": "--roi-size",
             "alpha": "--alpha", "motor_offset": "--motor-offset", "block_size": "--block-size",
             "voxel_size": "--voxel-size"}
    given = {k for k in names if getattr(args, k, None) is not None}
    if not given:
        return None
    allowed = {"2d": {"image_size", "pixel_size", "roi_size"},
               "motorized": {"image_size", "pixel_size", "roi_size", "alpha", "motor_offset"},
               "matrix": {"block_size", "voxel_size"}}[kind]
    bad = sorted(names[k] for k in given - allowed)
    if bad:
        raise ValueError(f"{', '.join(bad)}: not an option of the {kind} probe")
    kw = {}
    if kind == "matrix":
        if args.block_size is not None:
            kw["width"], kw["height"], kw["depth"] = parse_size(args.block_size, "--block-size", 3,
                                                                maximum=MAX_BLOCK_SIDE)
            if math.prod(kw[k] for k in ("width", "height", "depth")) > MAX_BLOCK_VOXELS:
                raise ValueError(f"--block-size {args.block_size}: at most {MAX_BLOCK_VOXELS} voxels in all "
                                 f"(e.g. 256x256x256)")
        if args.voxel_size is not None:
            kw["voxel_size"] = parse_spacing(args.voxel_size, "--voxel-size", 3)
        return MatrixProbe(**kw)
    if args.image_size is not None:
        kw["width"], kw["height"] = parse_size(args.image_size, "--image-size", maximum=MAX_IMAGE_SIDE)
    if args.pixel_size is not None:
        kw["pixel_size"] = parse_spacing(args.pixel_size, "--pixel-size", 2)
    if args.roi_size is not None:
        kw["roi_size"] = parse_size(args.roi_size, "--roi-size", maximum=MAX_IMAGE_SIDE)
    if kind == "2d":
        return Probe2D(**kw)
    if args.alpha is not None:
        if not 0 < args.alpha < 20:
            raise ValueError(f"--alpha: the motor step must be in (0, 20) degrees, got {args.alpha}")
        kw["alpha"] = float(np.deg2rad(args.alpha))
    if args.motor_offset is not None:
        if args.motor_offset < 0:
            raise ValueError(f"--motor-offset must be ≥ 0 mm, got {args.motor_offset}")
        kw["motor_offset"] = args.motor_offset * 1e-3
    return MotorizedProbe(n_frames=n_frames, **kw)


def add_force_options(g):
    """--force/--force-gain/--stiffness on an argument group (hybrid force/vision, docs/MODEL.md §8)."""
    g.add_argument("--force", type=float, default=0.0, metavar="NEWTONS",
                   help="hybrid force/vision control with this contact force along y_p (N; paper: 1 on "
                        "the phantom, 3 ex vivo); 0 = vision on all 6 dof (default)")
    g.add_argument("--force-gain", type=float, default=FORCE_DEFAULTS["force_gain"], help="force-control gain λ_f in 1/s (default: %(default)s)")
    g.add_argument("--stiffness", type=float, default=FORCE_DEFAULTS["stiffness"],
                   help="simulated tissue contact stiffness, N/m (default: %(default)s)")
    g.add_argument("--desired-force", type=float, default=None, metavar="NEWTONS",
                   help="the contact force under which the desired image was acquired, for the force-"
                        "dependent imaging effects (--imaging compression:…) (default: the --force set point)")


def force_kwargs(args) -> dict:
    """The SetupConfig force fields of --force, --force-gain, --stiffness (checked)."""
    check_numbers(args, [
        ("--force", lambda v: math.isfinite(v) and 0 <= v <= MAX_FORCE,
         f"a contact force in [0, {MAX_FORCE:g}] N (0 = no force control)"),
        ("--force-gain", _finite_pos, "a force gain λ_f > 0 (1/s)"),
        ("--stiffness", _finite_pos, "a contact stiffness > 0 N/m"),
        ("--desired-force", lambda v: math.isfinite(v) and 0 <= v <= MAX_FORCE, f"a contact force in [0, {MAX_FORCE:g}] N")])
    refuse_without(args, "--force NEWTONS", args.force > 0, FORCE_DEFAULTS, " (the force control, off at 0)")
    if args.desired_force is not None and args.force == 0 and "compression" not in str(getattr(args, "imaging", "")):
        raise ValueError(f"--desired-force {args.desired_force:g}: the force of the desired image, used by the force "
                         f"control (--force) and the compression imaging (--imaging compression:…); neither is on")
    if args.force > 0 and args.force_gain * args.period > 2:
        raise ValueError(f"--force-gain {args.force_gain:g} with --period {args.period:g} s: λ_f·period = "
                         f"{args.force_gain * args.period:.3g} > 2, the force loop diverges; choose --force-gain ≤ "
                         f"{2 / args.period:.3g}")
    return {"force": args.force, "force_gain": args.force_gain, "contact_stiffness": args.stiffness,
            "desired_force": args.desired_force}


# One odometry vocabulary for every command: what the on-line gz estimator is told about the
# probe motion between two images. Name → meaning (the help of each command lists its own).
ODOMETRY = {
    "encoders": "the robot's own odometry: the probe motion it measures itself (joint encoders, "
                "forward kinematics); precise, blind to the tissue",
    "pose": "differences of the measured absolute probe poses (a tracker's)",
    "tissue": "the probe motion relative to the moving volume (what hypothesis H1 assumes; a "
              "diagnostic, not measurable on a real set-up)",
    "compensated": "encoders less the Kalman prediction of the target motion (needs --kalman)",
}
# Per command: the names it accepts, its default, its older names (accepted, mapped to the new
# ones) and what its "auto" picks.
ODOMETRY_COMMANDS = {
    "positioning": (("encoders", "pose"), "encoders", {}, None),
    "domain": (("encoders", "pose"), "encoders", {}, None),
    "tracking": (("auto", "encoders", "pose", "tissue", "compensated"), "auto", {"probe": "encoders"},
                 "compensated with --kalman, encoders without"),
    "run": (("auto", "encoders", "pose"), "auto", {"robot": "encoders", "image": "pose"},
            "pose when the frame carries one, else encoders"),
}
_ODOMETRY_IN = {  # the meaning of a name where a command makes it precise
    ("positioning", "pose"): "differences of the noisy measured poses (--pose-noise)",
    ("domain", "pose"): "differences of the noisy measured poses (--pose-noise)",
    ("tracking", "pose"): "differences of the noisy measured poses (--pose-noise)",
    ("run", "encoders"): "the robot's own pose (the --robot adapter's: encoders / forward kinematics)",
    ("run", "pose"): "the TRANSFORM paired with each image (--pose-name, from a tracker or the scanner)",
}
# The names the task configs take today, where they differ (tasks/tracking.py TrackingConfig and
# tasks/live.py LiveConfig still say probe / robot / image): remove an entry once its config takes
# the new name.
def add_odometry_option(p, command: str = "positioning"):
    """--odometry with the one vocabulary (ODOMETRY); older names of the command map to the new."""
    names, default, aliases, auto = ODOMETRY_COMMANDS[command]

    def odometry_name(text):
        t = str(text).strip().lower()
        return aliases.get(t, t)

    what = [f"{n} = {auto}" if n == "auto" else f"{n} = {_ODOMETRY_IN.get((command, n), ODOMETRY[n])}"
            for n in names]
    old = "; older names: " + ", ".join(f"{a} (= {n})" for a, n in aliases.items()) if aliases else ""
    p.add_argument("--odometry", default=default, choices=list(names), type=odometry_name,
                   metavar="{" + ",".join(names) + "}",
                   help="probe motion fed to the on-line gz estimator: " + "; ".join(what)
                        + old + " (default: %(default)s)")


def odometry_config(args, command: str) -> str:
    """The --odometry name as the task config of ``command`` takes it."""
    return args.odometry   # the task configs take the --odometry names themselves


@contextlib.contextmanager
def signals_deferred():
    """SIGINT / SIGTERM received inside the block wait until it is done (the result files are
    written whole), then interrupt (KeyboardInterrupt). Outside the main thread: no change."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    old = {s: signal.signal(s, lambda signum, frame: got.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if got:
        raise KeyboardInterrupt


_RUN_CONFIG: dict | None = None   # the resolved options of the command being run (cli.main sets it)


def set_run_config(config: dict | None) -> None:
    """The resolved configuration ``{"command", "options"}`` that result.json stores as "config"."""
    global _RUN_CONFIG
    _RUN_CONFIG = config


def write_result(out, res, t0=None, **fields) -> dict:
    """DIR/result.json of a run: its summary, then ``fields`` (the volume, the link, …), then the
    wall time since ``t0`` (time.time()) when given, then "config" (every option's final value:
    ``--config result.json`` repeats the run), written atomically. Returns what was written."""
    s = res.summary()
    s.update(fields)
    if _RUN_CONFIG is not None:
        s["config"] = _RUN_CONFIG
    if t0 is not None:
        s["wall_time_s"] = round(time.time() - t0, 2)
    write_json(Path(out) / "result.json", s)
    return s


def write_interrupted(out, command: str, t0=None, columns=None, **fields) -> dict:
    """result.json (reason ``interrupted``, 0 iterations) and a trace.csv of ``columns`` with no
    rows, for a run interrupted before its first iteration (while loading or setting up)."""
    s = {"reason": "interrupted", "iterations": 0, "command": command,
         "message": "interrupted (SIGINT/SIGTERM) before the first iteration", **fields}
    if t0 is not None:
        s["wall_time_s"] = round(time.time() - t0, 2)
    if _RUN_CONFIG is not None:
        s["config"] = _RUN_CONFIG
    with signals_deferred():
        if columns is not None:
            write_trace(Path(out) / "trace.csv", columns, [])
        write_json(Path(out) / "result.json", s)
    return s


def check_workers(args) -> None:
    """``--workers N`` of a study: ≥ 0 and, for the local Dask cluster, at most 4 × the CPU cores
    (at least 8): each worker is a process with its own copy of the volume."""
    n = getattr(args, "workers", None)
    if n is None:
        return
    if n < 0:
        raise ValueError(f"--workers must be ≥ 0, got {n}")
    cores = os.cpu_count() or 1
    most = max(8, 4 * cores)
    if n > most and getattr(args, "scheduler", None) is None:
        raise ValueError(f"--workers {n}: at most {most} local workers (4 × the {cores} CPU cores here, at least 8; "
                         "each is a process with its own copy of the volume); for more, start a Dask cluster "
                         "and pass --scheduler ADDRESS")


def wait_desired(source, timeout: float):
    """The desired view a live source sends (its ``desired_frame``), waiting ``timeout`` s; when
    none comes, a ValueError that says how to choose the target on the command line."""
    try:
        return source.desired_frame(timeout)
    except TimeoutError as exc:
        raise ValueError(f"{exc}: choose the target with --desired FILE.npy, or --desired first "
                         f"(the first image received)") from None


def write_trace(path, columns, rows):
    """trace.csv: a header line of ``columns``, then one line per row (``%.15g``: an epoch timestamp
    of a live run, ~1.7e9 s, keeps its microseconds), written atomically (a temporary file in
    the same folder, then ``os.replace``)."""
    header = ",".join(columns)
    a = np.asarray(rows, dtype=float).reshape(-1, len(columns))
    with atomic_open(path) as f:
        np.savetxt(f, a, delimiter=",", header=header, comments="", fmt="%.15g")


class Progress:
    """A light progress line on stderr (only when attached to a terminal or asked)."""

    def __init__(self, total: int, label: str, enabled: bool | None = None):
        self.total = total
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.t0 = time.time()

    def __call__(self, k, C):
        if self.enabled:
            print(f"\r{self.label}: iteration {k}/{self.total}  C = {C:7.3f} grey  "
                  f"({time.time() - self.t0:5.1f} s)", end="", file=sys.stderr, flush=True)

    def close(self):
        if self.enabled:
            print(file=sys.stderr)
