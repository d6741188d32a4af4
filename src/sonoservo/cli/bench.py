"""``sonoservo bench``: time the hot paths (rendering, …) against scipy; table and JSON."""

from __future__ import annotations


def register(sub):
    p = sub.add_parser(
        "bench",
        help="time the rendering kernels (ours vs scipy map_coordinates) and print a table",
        description="Times each registered stage (sonoservo.bench.stages.STAGES: virtual-probe rendering of "
                    "a 2-D ROI with two side slices, a full 250×250 plane and an 80×60×41 block at an "
                    "oblique pose, …) on a 250×250×335 float32 volume (the embedded phantom, or a "
                    "synthetic speckle volume), ours and scipy's map_coordinates(order=3) for the same "
                    "work, and prints the median and p10/p90 of each (ms). BLAS is limited to one "
                    "thread; numba uses its configured threads (NUMBA_NUM_THREADS).")
    p.add_argument("--json", metavar="FILE", default=None,
                   help="also write the results (stages, machine info) to FILE as JSON")
    p.add_argument("--repeat", type=int, default=None, metavar="N",
                   help="timed runs per stage (default: 200, or 5 with --quick); scipy runs N/10 times")
    p.add_argument("--quick", action="store_true",
                   help="small synthetic volume and few runs: a smoke test, the timings mean little")
    p.set_defaults(func=run)


def run(args) -> int:
    from sonoservo.bench import servo as _servo_stages  # noqa: F401  (registers the servo-iteration stages)
    from sonoservo.bench.stages import format_report, run_bench

    if args.repeat is not None and args.repeat < 1:
        raise ValueError(f"--repeat must be ≥ 1, got {args.repeat}")
    from sonoservo.cli._common import check_output_file
    from sonoservo.tasks.results import write_json

    out = check_output_file(args.json, "--json") if args.json else None   # before the timings
    print("sonoservo bench: timing stages …", flush=True)
    report = run_bench(repeat=args.repeat, quick=args.quick)
    print(format_report(report))
    if out is not None:
        write_json(out, report)
        print(f"wrote {out}")
    return 0
