"""``sonoservo demo``: the main job on the embedded default, in one command."""

from __future__ import annotations

import time

from sonoservo.cli import _common as C
from sonoservo.cli import add_record_option, check_record

#: the demo on each --phantom-size: (probe image WxH, ROI WxH in pixels of 0.6 mm, pre-filter σ mm,
#: start error mm/deg). The small phantom (57.6 × 57.6 × 38.4 mm) holds neither the paper's
#: 150 × 150 mm probe nor its 10 mm start: a 54 × 54 mm probe and the Fig. 6 start × 0.3.
DEMOS = {
    "default": ((250, 250), (100, 150), (8.0, 4.0), (10.0, -8.0, 10.0, -10.0, -10.0, 6.0)),
    "small": ((90, 90), (60, 80), (4.0, 2.0), (3.0, -2.4, 3.0, -3.0, -3.0, 1.8)),
}


def register(sub):
    p = sub.add_parser(
        "demo",
        help="positioning run on the embedded phantom (paper Fig. 6 e–f) with a short summary",
        description="Generates (once, then cached) the embedded kidney phantom and runs the paper's "
                    "Fig. 6 e–f positioning task: 2-D probe, on-line gradient, λ = 1, from "
                    "(10, −8, 10 mm, −10, −10, 6°), default pre-filter σ = 8 then 4 mm (coarse-to-fine). "
                    "--phantom-size small: a 90×90-pixel probe (ROI 60×80), σ = 4 then 2 mm, from "
                    "(3, −2.4, 3 mm, −3, −3, 1.8°), which fit its 58 × 58 × 38 mm. Writes DIR/result.json, "
                    "trace.csv, the plots and difference images, and a video. Exit status: "
                    "docs/OUTCOMES.md.")
    C.add_output_options(p, "out/demo")
    p.add_argument("--phantom-size", default="default", choices=sorted(DEMOS),
                   help="phantom size (default: %(default)s, the paper's 250×250×335)")
    p.add_argument("--no-video", action="store_true", help="skip the animation")
    add_record_option(p)
    p.set_defaults(func=run)


def demo_config(size: str):
    """The PositioningConfig of the demo on the ``size`` phantom (:data:`DEMOS`)."""
    from sonoservo.features.sensor import FeatureConfig
    from sonoservo.imaging.probes import Probe2D
    from sonoservo.tasks.positioning import PositioningConfig

    (w, h), roi, sig, start = DEMOS[size]
    probe = None if size == "default" else Probe2D(width=w, height=h, roi_size=roi)
    return PositioningConfig.from_mm_deg(start, features=FeatureConfig(smoothing=tuple(s * 1e-3 for s in sig)),
                                         probe_model=probe)


def run(args) -> int:
    from sonoservo.cli.positioning import _sensor, check_video, print_summary, write_outputs
    from sonoservo.servo.stops import exit_code
    from sonoservo.tasks.positioning import TRACE_COLUMNS, run_positioning

    t0 = time.time()
    record = check_record(args.record, args.overwrite)
    out = C.run_dir(args.out, args.overwrite)
    video = None if args.no_video else check_video(out / "run.mp4", overwrite=True)
    cfg = demo_config(args.phantom_size)
    (w, h), _, sig, e = DEMOS[args.phantom_size]
    try:
        print("sonoservo demo: embedded kidney phantom (generated once, then cached) ...", flush=True)
        volume = C.load_volume_arg(args)
        print(f"  volume: {volume!r} ({time.time() - t0:.1f} s)")
        print(f"  positioning: 2-D probe {w}x{h}, on-line gradient, σ = {sig[0]:g} then {sig[1]:g} mm, λ = 1, "
              f"from ({e[0]:g}, {e[1]:g}, {e[2]:g} mm, {e[3]:g}, {e[4]:g}, {e[5]:g} deg)", flush=True)
        sensor = _sensor(volume, cfg)
        prog = C.Progress(cfg.stop.max_iter, "positioning")
        res = run_positioning(volume, cfg, sensor=sensor, progress=prog)
        prog.close()
    except KeyboardInterrupt:
        C.write_interrupted(out, "demo", t0, TRACE_COLUMNS)
        raise
    write_outputs(res, sensor, out, video=video, period=cfg.period, record=record, bounds=volume,
                  volume=volume.source)
    print_summary(res, out)
    if video:
        print(f"  video: {video}")
    print(f"  total {time.time() - t0:.1f} s")
    return exit_code(res.reason, "positioning")
