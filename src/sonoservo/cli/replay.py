"""``sonoservo replay``: the servo run offline on a recorded tracked sequence (PLUS file): the
twists it would have commanded beside the motion that was recorded."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from sonoservo.cli import _common as C

DESCRIPTION = """\
Runs the features, the on-line gradient estimator and the control law of `sonoservo run` over a
recorded tracked sequence (PLUS .igs.mha / .seq.mha / .seq.nrrd) without moving anything: frame
--desired-frame is the desired image, every frame goes through one servo step whose odometry is
the recorded motion of the image frame since the previous frame, and the trace sets the twist
the law would have commanded beside the recorded motion and the recorded pose error to the
desired frame. Units: mm, degrees, seconds.

Poses: the tracked transform (--transform; default the first of ProbeToReference — chained
through ReferenceToTracker if needed —, ProbeToTracker, ImageToReference, ImageToTracker that
the file can form) times the pixel → probe calibration (--image-to-probe, PLUS's ImageToProbe in
mm per pixel; else the file's ImageToProbe; else the probe frame is the centred image frame and
--pixel-size, or the file's spacing, gives the pixel size — PLUS files say 1 mm). There is no
open-loop start: until the estimator has learnt the elevation gradient from the recorded motion
the law gives no twist (column law = 0).

Writes DIR/result.json (the set-up and summary statistics: the correlation between the commanded
twist and the pose error, per axis and pooled — negative when the twist points back —, the
cosines below) and DIR/trace.csv, one row per frame: frame, time_s, used, law, visual_error,
correlation, vx_mm_s … wz_deg_s (commanded twist, probe frame), mx_mm_s … mwz_deg_s (recorded
motion from the previous frame as a twist), tx_mm … rz_deg (pose error to the desired frame's
recorded pose), cos_goal and cos_goal_translation (cosine between the commanded twist and the
displacement to the desired pose), cos_recorded (cosine with the recorded step toward the desired
frame), gz_samples.
Exit status: 0 the whole sequence was replayed; 2 bad input (a file that is not a PLUS sequence,
no tracked pose, no pixels, a frame index out of range, bad options); 3 a fault; 130 interrupted.
"""


#: the on-line estimator's options (those of `sonoservo run`, without an open-loop start)
_ESTIMATOR = (
    ("--n-ls", {"type": int, "default": 3, "help": "window N_LS of the on-line estimator (default: %(default)s)"}),
    ("--beta", {"type": float, "default": 0.9,
                "help": "forgetting factor β in (0, 1] of the on-line estimator (default: %(default)s)"}),
    ("--d0", {"type": float, "default": None, "metavar": "MM",
              "help": "elevation motion (mm) between two gz samples of the estimator (default: one pixel)"}),
    ("--online-reference", {"default": "keyframe", "choices": ["keyframe", "previous"],
                            "help": "the estimator compares with the image at its last gz update (keyframe) "
                                    "or with the previous image (default: %(default)s)"}),
)


def register(sub):
    p = sub.add_parser("replay", help="the servo run offline on a recorded tracked sequence (PLUS file)",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sequence", metavar="SEQUENCE", help="PLUS sequence file (.igs.mha, .seq.mha, .mhd, .seq.nrrd)")
    g = p.add_argument_group("recording")
    g.add_argument("--desired-frame", type=int, required=True, metavar="N",
                   help="index of the frame whose image is the desired one (0 … frames − 1)")
    g.add_argument("--transform", default=None, metavar="NAME",
                   help="tracked pose, PLUS name FromToTo (e.g. ProbeToReference, ImageToReference) "
                        "(default: the first the file can form of ProbeToReference, ProbeToTracker, "
                        "ImageToReference, ImageToTracker)")
    g.add_argument("--image-to-probe", default=None, metavar="M11,...,M44",
                   help="pixel → probe calibration: PLUS's ImageToProbe, 16 values row-major, mm per pixel "
                        "(default: the file's ImageToProbe, else the centred image frame)")
    g.add_argument("--pixel-size", default=None, metavar="MM[,MM]",
                   help="pixel size su[,sv] in mm when there is no calibration (default: the file's spacing)")
    g.add_argument("--period", type=float, default=0.04, metavar="S",
                   help="s between frames when the file has no increasing timestamps (default: %(default)s)")
    g = p.add_argument_group("features and gradient")
    g.add_argument("--roi-size", default="100x150", metavar="WxH",
                   help="ROI size in pixels, width x height, centred, clipped to fit (default: %(default)s)")
    g.add_argument("--roi-offset", default="0,0", metavar="DU,DV", help="ROI shift in pixels (default: %(default)s)")
    g.add_argument("--smoothing", default="4", metavar="MM[,MM...]",
                   help=C.SMOOTHING_HELP + "; each image is filtered in-plane with the finest σ of a list "
                        "(default: %(default)s)")
    for flag, kw in _ESTIMATOR:
        g.add_argument(flag, **kw)
    g.add_argument("--black-level", type=float, default=0.0, metavar="GREY",
                   help="grey level at or below which a pixel is 'no echo' (default: %(default)s)")
    g.add_argument("--intensity-range", default="auto", metavar="auto|none|MIN,MAX",
                   help="map the frames linearly to grey levels 0-255, fixed from the desired frame (docs/MODEL.md "
                        "§2.1): auto = frames off that scale (16-bit, float) from the desired frame's [min, max]; "
                        "MIN,MAX = those values to 0 and 255; none = as recorded (default: %(default)s)")
    g = p.add_argument_group("control law")
    g.add_argument("--law", default="gn", choices=["gn", "lm"],
                   help="Gauss-Newton (the paper's) or Levenberg-Marquardt (default: %(default)s)")
    g.add_argument("--mu", type=float, default=0.01, help="LM damping μ (default: %(default)s)")
    g.add_argument("--gain", type=float, default=1.0, help="gain λ in 1/s (default: %(default)s)")
    g.add_argument("--max-speed", default="50,30", metavar="MM_S,DEG_S",
                   help="velocity saturation: linear mm/s, angular deg/s (default: %(default)s)")
    g = p.add_argument_group("output")
    C.add_output_options(g, "out/replay")
    p.set_defaults(func=run, matrix="current")


def build_config(args):
    """The :class:`~sonoservo.tasks.replay.ReplayConfig` of the options (mm, deg → SI)."""
    from sonoservo.bridges.plus import matrix_from_plus
    from sonoservo.features.sensor import FeatureConfig
    from sonoservo.tasks.replay import ReplayConfig

    C.check_numbers(args, [
        ("--desired-frame", lambda v: v >= 0, "a frame index ≥ 0"),
        ("--period", lambda v: np.isfinite(v) and v > 0, "a period > 0 s"),
        ("--n-ls", lambda v: v >= 1, "an integer ≥ 1 (the estimator's window, images)"),
        ("--beta", lambda v: 0 < v <= 1, "a forgetting factor in (0, 1]"),
        ("--d0", lambda v: np.isfinite(v) and v > 0, "a distance > 0 mm"),
        C.black_level_rule(args)])
    sig = C.parse_smoothing(args.smoothing)
    fc = FeatureConfig(smoothing=tuple(s * 1e-3 for s in sig), prefilter="image", gradient="online",
                       n_ls=args.n_ls, beta=args.beta, d0=None if args.d0 is None else args.d0 * 1e-3,
                       n_init=0, online_reference=args.online_reference)
    off = C.parse_floats(args.roi_offset, "--roi-offset", 2)
    if any(int(x) != x for x in off):
        raise ValueError(f"--roi-offset {args.roi_offset!r}: expected two integers DU,DV (pixels)")
    cal = None
    if args.image_to_probe is not None:
        if args.pixel_size is not None:
            raise ValueError("--pixel-size and --image-to-probe: give one, the calibration sets the pixel size")
        vals = C.parse_floats(args.image_to_probe, "--image-to-probe", 16)
        cal = matrix_from_plus(np.reshape(vals, (4, 4)), "ImageToProbe")
        scale = np.linalg.norm(cal[:3, :2], axis=0)
        if np.any(scale <= 0) or np.any(scale > 0.05) or not np.allclose(cal[3], [0, 0, 0, 1]):
            raise ValueError(f"--image-to-probe {args.image_to_probe!r}: expected PLUS's ImageToProbe, mm per pixel "
                             f"(4×4, last row 0,0,0,1); its columns scale pixels by {np.round(scale * 1e6, 3)} mm")
    ps = C.parse_spacing(args.pixel_size, "--pixel-size", 2) if args.pixel_size else None
    return ReplayConfig(desired_frame=args.desired_frame, features=fc, control=C.control_config(args),
                        roi_size=C.parse_size(args.roi_size, "--roi-size", minimum=3),
                        roi_offset=(int(off[0]), int(off[1])), transform=args.transform, image_to_probe=cal,
                        pixel_spacing=ps, period=args.period, black_level=args.black_level,
                        intensity_range=args.intensity_range)


def run(args) -> int:
    from sonoservo.servo.stops import exit_code
    from sonoservo.tasks.replay import REPLAY_COLUMNS, run_replay

    cfg = build_config(args)
    out = C.run_dir(args.out, args.overwrite, names=("result.json", "trace.csv"))
    t0 = time.time()
    res = run_replay(args.sequence, cfg)
    with C.signals_deferred():
        C.write_trace(out / "trace.csv", REPLAY_COLUMNS, res.trace)
        s = C.write_result(out, res, t0, command="replay")
    print(f"{res.reason.value}: {res.message}")
    r = s.get("twist_pose_error_correlation")
    cg = s.get("cos_goal_translation_median")
    print(f"  {s['frames_with_twist']} frames with a commanded twist; correlation twist / pose error "
          f"{'n/a' if r is None else f'{r:.3f}'} (negative: back toward frame {cfg.desired_frame}), "
          f"median translation cosine to the goal {'n/a' if cg is None else f'{cg:.3f}'}")
    print(f"  wrote {out}/result.json, trace.csv", file=sys.stdout)
    return exit_code(res.reason, "live")
