"""``sonoservo demo``: the main job on the embedded default, in one command."""

from __future__ import annotations

import time

from sonoservo.cli import _common as C


def register(sub):
    p = sub.add_parser(
        "demo",
        help="positioning run on the embedded phantom (paper Fig. 6 e–f) with a short summary",
        description="Generates (once, then cached) the embedded kidney phantom and runs the paper's "
                    "Fig. 6 e–f positioning task: 2-D probe, on-line gradient, λ = 1, from "
                    "(10, −8, 10 mm, −10, −10, 6°), default pre-filter σ = 8 then 4 mm (coarse-to-fine). Writes DIR/result.json, "
                    "trace.csv, the plots and difference images, and a video.")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="output folder (default: %(default)s)")
    p.add_argument("--phantom-size", default="default", choices=["default", "small"],
                   help="phantom size (default: %(default)s, the paper's 250×250×335)")
    p.add_argument("--no-video", action="store_true", help="skip the animation")
    p.set_defaults(func=run)


def run(args) -> int:
    from sonoservo.tasks.positioning import PositioningConfig, run_positioning
    from sonoservo.cli.positioning import _sensor, print_summary, write_outputs

    t0 = time.time()
    out = C.out_dir(args.out)
    print("sonoservo demo: embedded kidney phantom (generated once, then cached) ...", flush=True)
    volume = C.load_volume_arg(args)
    print(f"  volume: {volume!r} ({time.time() - t0:.1f} s)")
    cfg = PositioningConfig()
    print("  positioning: 2-D probe, on-line gradient, λ = 1, from (10, -8, 10 mm, -10, -10, 6 deg)")
    sensor = _sensor(volume, cfg)
    prog = C.Progress(cfg.stop.max_iter, "positioning")
    res = run_positioning(volume, cfg, sensor=sensor, progress=prog)
    prog.close()
    video = None if args.no_video else out / "run.mp4"
    write_outputs(res, sensor, out, video=video, period=cfg.period)
    C.write_result(out, res, volume=volume.source)
    print_summary(res, out)
    if video:
        print(f"  video: {video}")
    print(f"  total {time.time() - t0:.1f} s")
    return 0
