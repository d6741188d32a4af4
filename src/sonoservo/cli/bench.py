"""``sonoservo bench``: time the hot paths (rendering, …) against scipy; table and JSON; ``--soak``:
a long simulated tracking run, its memory and iteration time."""

from __future__ import annotations


def register(sub):
    p = sub.add_parser(
        "bench",
        help="time the rendering kernels (ours vs scipy map_coordinates) and print a table",
        description="Times each registered stage (sonoservo.bench.stages.STAGES: virtual-probe rendering of "
                    "a 2-D ROI with two side slices, a full 250×250 plane and an 80×60×41 block at an "
                    "oblique pose, whole servo iterations, …) on a 250×250×335 float32 volume (the embedded "
                    "phantom, or a synthetic speckle volume), ours and scipy's map_coordinates(order=3) for "
                    "the same work, and prints the median and p99 of each (ms; JSON: ours_ms, ours_p99_ms, "
                    "ours_1thread_ms, ours_1thread_p99_ms, also p10/p90). BLAS is limited to one thread. "
                    "Threads: each parallel numba kernel call picks its threads by the thread policy "
                    "(SONOSERVO_THREADS=auto|1|2…, default auto: one thread below a measured size break-even "
                    "or when another process uses the second core, measured from /proc/stat every 0.5 s; "
                    "docs/METHOD.md §6 'Threads on a loaded machine'); the '1 thread' columns force one. "
                    "--load runs every stage again with a CPU-bound child process pinned to another core "
                    "(started and stopped by the bench, also on errors and Ctrl-C) and adds loaded_ms, "
                    "loaded_p99_ms, loaded_1thread_ms and loaded_1thread_p99_ms beside the quiet figures "
                    "of the same run; the report says how the load was made and the load average. "
                    "--soak SECONDS runs instead a long simulated tracking run (the Fig. 9 motion from rest, "
                    "25 Hz, Kalman feed-forward, on-line gz; e.g. 3600 = 90 000 iterations) and samples the "
                    "resident memory (VmRSS of /proc/self/status) and the wall clock every --soak-every "
                    "iterations; it prints the RSS first/last/max and growth, the median step time of the "
                    "first and the last 10 %% of the run and its slope (ms per 10 000 iterations), and what "
                    "the task keeps per iteration; --json writes the samples; the timing options run the "
                    "delayed loop instead (e.g. --image-rate 10 --drop 0.2 --predict kalman; docs/METHOD.md §8.2).")
    p.add_argument("--json", metavar="FILE", default=None,
                   help="also write the results (stages, machine info) to FILE as JSON")
    p.add_argument("--repeat", type=int, default=None, metavar="N",
                   help="timed runs per stage (default: 200, or 5 with --quick); scipy runs N/10 times")
    p.add_argument("--load", action="store_true",
                   help="run every stage again beside a CPU-bound process on another core (started and "
                        "stopped by the bench) and report loaded_ms / loaded_p99_ms beside the quiet figures")
    p.add_argument("--threads", default=None, metavar="auto|N",
                   help="thread policy for this run (as SONOSERVO_THREADS): auto (default) or a fixed "
                        "thread count (2 on two cores: always both, the behaviour before the policy)")
    p.add_argument("--quick", action="store_true",
                   help="small synthetic volume and few runs: a smoke test, the timings mean little "
                        "(with --soak: the small phantom and a 90×90 probe)")
    p.add_argument("--soak", type=float, default=None, metavar="SECONDS",
                   help="instead of the stages, a tracking run of SECONDS of simulated time (1 to 86400; "
                        "3600: one hour, 90 000 iterations at 25 Hz, several minutes of wall time) that "
                        "samples RSS and the iteration time (a benchmark: nothing is asserted)")
    p.add_argument("--global-stage", type=int, default=None, metavar="N",
                   help="instead of the stages, time N calls of the global stage on the default phantom: the "
                        "slice-to-volume registration of one image and the whole far-start front end "
                        "(docs/GLOBAL.md §3), with a prior from a simulated sweep; median, p90, max in s")
    p.add_argument("--soak-every", type=int, default=1000, metavar="N",
                   help="with --soak: iterations between two samples, a multiple of 25 (default: %(default)s)")
    from sonoservo.cli._timing import add_timing_options

    add_timing_options(p, "tracking")   # with --soak: the delayed loop (e.g. --image-rate 10 --drop 0.2)
    p.set_defaults(func=run)


def run(args) -> int:
    from sonoservo.bench import servo as _servo_stages  # noqa: F401  (registers the servo-iteration stages)
    from sonoservo.bench.stages import format_report, run_bench

    if args.repeat is not None and args.repeat < 1:
        raise ValueError(f"--repeat must be ≥ 1, got {args.repeat}")
    from sonoservo.cli._common import check_output_file, refuse_without
    from sonoservo.tasks.results import write_json

    out = check_output_file(args.json, "--json", (".json",)) if args.json else None   # before the timings
    from sonoservo.threads import ThreadPolicy, get_thread_policy

    get_thread_policy()              # a bad SONOSERVO_THREADS is refused before the timings
    if args.threads is not None:
        ThreadPolicy(args.threads)   # and so is a bad --threads
    from sonoservo.cli._timing import timing_kwargs

    tkw = timing_kwargs(args)
    refuse_without(args, "--soak SECONDS", args.soak is not None, {"soak_every": 1000, "odometry_tolerance": None})
    if args.global_stage is not None:
        return _global(args, out, tkw)
    if args.soak is not None:
        return _soak(args, out, tkw)
    if tkw["timing"] is not None or tkw["predict"] != "none":
        raise ValueError("the timing options (--latency, --image-rate, --drop, --command-latency, --predict) "
                         "apply to --soak only")
    print("sonoservo bench: timing stages …", flush=True)
    report = run_bench(repeat=args.repeat, quick=args.quick, load=args.load, threads=args.threads)
    print(format_report(report))
    if out is not None:
        write_json(out, report)
        print(f"wrote {out}")
    return 0


def _global(args, out, timing: dict) -> int:
    """``--global-stage N``: the time per call of the global stage (sonoservo.bench.global_stage)."""
    from sonoservo.bench.global_stage import format_global_bench, run_global_bench
    from sonoservo.tasks.results import write_json

    if args.load or args.repeat is not None or args.soak is not None or timing["timing"] is not None:
        raise ValueError("--global-stage is a run of its own: without --load, --repeat, --soak or timing options")
    if args.global_stage < 1:
        raise ValueError(f"--global-stage: the number of calls must be ≥ 1, got {args.global_stage}")
    print(f"sonoservo bench --global-stage: {args.global_stage} call(s) …", flush=True)
    rep = run_global_bench(args.global_stage, quick=args.quick)
    print(format_global_bench(rep))
    if out is not None:
        write_json(out, rep)
        print(f"wrote {out}")
    return 0


def _soak(args, out, timing: dict) -> int:
    """``--soak SECONDS``: the long tracking run (sonoservo.bench.soak), its summary and JSON;
    ``timing``: the delayed loop's TimingConfig and predict mode (cli._timing.timing_kwargs)."""
    from sonoservo.bench.soak import _check, format_soak, run_soak
    from sonoservo.tasks.results import write_json

    if args.load or args.repeat is not None:
        raise ValueError("--soak is a run of its own: without --load or --repeat")
    try:
        _check(args.soak, args.soak_every)
    except ValueError as exc:
        raise ValueError(f"--soak {args.soak:g} --soak-every {args.soak_every}: {exc}") from None
    print(f"sonoservo bench --soak: {args.soak:g} s of simulated tracking …", flush=True)
    rep = run_soak(args.soak, every=args.soak_every, quick=args.quick, echo=lambda s: print(s, flush=True),
                   **timing)
    print(format_soak(rep))
    if out is not None:
        write_json(out, rep)
        print(f"wrote {out}")
    return 0
