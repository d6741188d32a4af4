"""``sonoservo serve-sim``: a simulated probe, scanner and robot behind an OpenIGTLink server."""

from __future__ import annotations

import argparse
import signal
import sys
import time

import numpy as np

from sonoservo.se3 import parse_pose
from sonoservo.cli import _common as C

DESCRIPTION = """\
Plays a whole simulated set-up at the other end of an OpenIGTLink connection: a virtual
linear 2-D probe in the volume streams its B-mode frames and its pose, and moves by the
velocity commands it receives back over the same connection (what `sonoservo run --robot
igtl` sends). Units: mm, degrees, seconds, Hz (lengths are mm on the wire, as in
OpenIGTLink, PLUS and 3D Slicer).

Messages sent, once per frame, with the frame's timestamp:
  TRANSFORM "ErrorToDesired"    true pose error T_desired^-1 T_probe (mm; simulation only)
  TRANSFORM "ProbeToReference"  probe pose in the volume frame (the reference), mm
  IMAGE     "Image"             the frame [rows = depth v, columns = lateral u], uint8 by
                                default; its matrix carries the pixel size and places it
                                in the volume; header version 1 (--igtl-version 2: version
                                2, message id = frame counter)
Messages received:
  STRING    "ProbeVelocity"     JSON {"linear_mm_s": [vx, vy, vz], "angular_rad_s": [wx, wy,
                                wz], "frame": "probe"|"base", "seq": n, "duration_s": s|null}
                                a probe twist (frame "base" = the volume axes); a zero twist
                                stops the probe
  TRANSFORM "TargetToReference" a target probe pose (mm), reached along the geodesic at the
                                clamped speeds

Header version: 1 by default, which every OpenIGTLink release (1.x included), PLUS and 3D
Slicer read; --igtl-version 2 sends OpenIGTLink 3's extended header (with the message id).
Received messages whose CRC-64 does not match their body are dropped with one line.

3D Slicer (--slicer HOST:PORT, docs/SLICER.md): the scene is also published to an
OpenIGTLinkIF connector in server mode: per frame TRANSFORM "ProbeToReference", IMAGE "Image"
placed in the volume frame (Slicer's RAS) and TRANSFORM "DesiredProbe" (the desired pose).

Acquisition effects (--imaging SPEC, e.g. gain:step=6dB,at=1s): applied to the frames served,
at the session's stream time (frames sent / --rate; the desired view is at t = 0).

Motion: each twist is held from its arrival until the next command, or for its duration_s
(then the probe stops by itself); the pose is integrated over the elapsed time before each
frame (--integration realtime), or each command moves the probe at once by duration_s (or one
frame period) (--integration step). Speeds are clamped to --max-speed.

Sessions: each client connection is a session of its own. The probe starts again at
--desired-pose composed with --initial-error, and the session's first message is its desired
view, IMAGE "DesiredImage" (the frame at --desired-pose) with TRANSFORM "DesiredToReference"
(--desired-pose, mm), which `sonoservo run` takes as its target: whatever came before (a port
probe, a client that sent garbage, an earlier run), a run servos to the true target. With
--desired-frames N (default 1 with a non-zero --initial-error) the first N frames of each
session's stream also show the desired view (for clients that take their first image as the
target: `run --desired first`, a viewer). A client that
sends bytes that are not OpenIGTLink, resets or stalls is dropped with one line saying so,
and the next one is served.

The port 0 picks a free port; the line "serve-sim: listening on HOST:PORT" is printed (and
flushed) once the server listens. The run ends after --duration / --max-frames, when the
client leaves with --once, or on Ctrl-C / SIGTERM (the summary is printed, exit status 130).
Exit status: 0 at a bound or when the client left (--once); 1 no client within
--client-timeout; 2 bad options; 3 the port cannot be listened on (in use) or --iface has no
address; 130 interrupted.
"""


def register(sub):
    p = sub.add_parser("serve-sim", help="simulated probe + scanner + robot behind an OpenIGTLink server",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("connection")
    g.add_argument("--igtl", type=int, default=18944, metavar="PORT",
                   help="TCP port to listen on; 0 = pick a free one and print it (default: %(default)s)")
    g.add_argument("--iface", default=None, metavar="NAME",
                   help="listen on this network interface (e.g. eth0) instead of 127.0.0.1 only")
    g.add_argument("--client-timeout", type=float, default=None, metavar="S",
                   help="give up if no client connects within S seconds (default: wait forever)")
    g.add_argument("--once", action="store_true", help="end when the client disconnects")
    from sonoservo.cli.run import add_wire_options

    add_wire_options(g, "the messages sent (the IMAGE's message id = the frame counter with 2)",
                     "each frame sent at the probe's true pose")
    C.add_volume_options(p)
    g = p.add_argument_group("probe and images")
    g.add_argument("--desired-pose", "--pose", dest="pose", default="0,0,0,0,0,0", metavar="X,Y,Z,RX,RY,RZ",
                   help="desired probe pose in the volume frame, mm and θu degrees, as in positioning "
                        "and tracking (--pose: its older name) (default: the volume centre)")
    g.add_argument("--initial-error", default="0,0,0,0,0,0", metavar="TX,TY,TZ,RX,RY,RZ",
                   help="start offset from --desired-pose, in the desired probe frame, mm and θu degrees "
                        "(default: none)")
    g.add_argument("--desired-frames", type=int, default=None, metavar="N",
                   help="frames of each session's stream showing the desired view before the probe is "
                        "at the start pose (default: 1 with a non-zero --initial-error, else 0; the "
                        "desired view is also always sent first, apart, as IMAGE DesiredImage)")
    g.add_argument("--rate", type=float, default=25.0, metavar="HZ", help="frame rate in Hz (default: %(default)s)")
    g.add_argument("--image-size", default="250x250", metavar="WxH",
                   help="frame size in pixels, width (columns, lateral) x height (rows, depth) "
                        "(default: %(default)s)")
    g.add_argument("--pixel-size", default="0.6", metavar="MM[,MM]",
                   help="pixel size su[,sv] in mm, lateral, depth (default: %(default)s)")
    g.add_argument("--intensity-noise", type=float, default=0.0, metavar="VAR",
                   help="variance of the Gaussian pixel noise, grey levels² (default: 0)")
    g.add_argument("--dtype", default="uint8", choices=["uint8", "float32"],
                   help="pixel type sent (default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="noise seed (default: %(default)s)")
    g.add_argument("--imaging", default="none", metavar="SPEC",
                   help="acquisition effects on the frames served, profiles joined by '+' (e.g. "
                        "gain:step=6dB,at=1s, gain:drift=6dB,period=10s); the time is the session's "
                        "stream time (default: none)")
    g.add_argument("--save-desired", default=None, metavar="FILE.npy",
                   help="write the noise-free frame at --pose (float32 [v, u]) for `run --desired`")
    g = p.add_argument_group("motion")
    g.add_argument("--max-speed", default="50,30", metavar="MM_S,DEG_S",
                   help="clamp on the received twists: linear mm/s, angular deg/s (default: %(default)s)")
    g.add_argument("--integration", default="realtime", choices=["realtime", "step"],
                   help="how commands move the probe (see above; default: %(default)s)")
    g = p.add_argument_group("bounds and logs")
    g.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stream for S seconds from the first client (default: unbounded)")
    g.add_argument("--max-frames", type=int, default=None, metavar="N", help="stream N frames (default: unbounded)")
    g.add_argument("--linger", type=float, default=0.0, metavar="S",
                   help="keep receiving commands S seconds after the stream ended (default: 0)")
    g.add_argument("--log-commands", default=None, metavar="FILE.jsonl",
                   help="append every received command (SI units) to this JSON-lines file")
    g.add_argument("--quiet", action="store_true", help="print only the listening line and the summary")
    p.set_defaults(func=run)


def build_config(args):
    from sonoservo.bridges.serve_sim import SimServerConfig
    from sonoservo.cli.run import parse_address

    ims = C.parse_size(args.image_size, "--image-size", legacy_comma=True)
    ps = C.parse_spacing(args.pixel_size, "--pixel-size", 2)
    ms = C.parse_floats(args.max_speed, "--max-speed", 2)
    for name, v in (("--client-timeout", args.client_timeout), ("--duration", args.duration),
                    ("--rate", args.rate)):
        if v is not None and not 0 < v < float("inf"):
            raise ValueError(f"{name} must be > 0, got {v:g}")
    if not 0 <= args.linger < float("inf"):
        raise ValueError(f"--linger must be ≥ 0 s, got {args.linger:g}")
    if args.iface is not None and not args.iface.strip():
        raise ValueError("--iface: an interface name is expected (e.g. eth0, lo)")
    if args.igtl != 0 and not 1 <= args.igtl <= 65535:
        raise ValueError(f"--igtl: port must be 0 (any free port) or in 1..65535, got {args.igtl}")
    return SimServerConfig(
        pose=tuple(C.mm_deg_to_si(parse_pose(args.pose, "--desired-pose"))),
        initial_error=tuple(C.mm_deg_to_si(parse_pose(args.initial_error, "--initial-error"))),
        desired_frames=args.desired_frames, rate=args.rate, intensity_noise=args.intensity_noise,
        image_size=ims, pixel_size=ps,
        max_linear_speed=ms[0] * 1e-3, max_angular_speed=float(np.deg2rad(ms[1])),
        duration=args.duration, max_frames=args.max_frames, linger=args.linger,
        integration=args.integration, dtype=args.dtype, seed=args.seed,
        client_timeout=args.client_timeout, once=args.once, command_log=args.log_commands,
        igtl_version=args.igtl_version, imaging=_imaging(args.imaging),
        slicer=None if args.slicer is None else parse_address(args.slicer, "--slicer"))


def _imaging(spec):
    """--imaging: the text, checked (ValueError naming the option and what cannot be read)."""
    from sonoservo.imaging.effects_spec import parse_imaging

    if spec in (None, "", "none"):
        return None
    try:
        parse_imaging(spec)
    except ValueError as exc:
        raise ValueError(f"--imaging: {exc}") from None
    return spec


class _Stop:
    """SIGINT / SIGTERM: raise KeyboardInterrupt until the server streams (loading the volume),
    then only set the flag the serve loop polls."""

    def __init__(self):
        self.got = None
        self.polled = False
        self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handler(self, signum, _frame):
        self.got = signal.Signals(signum).name
        if not self.polled:
            raise KeyboardInterrupt(self.got)

    def __call__(self) -> bool:
        self.polled = True
        return self.got is not None

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def run(args) -> int:
    import logging

    from sonoservo.bridges.igtl import IGTLError
    from sonoservo.bridges.serve_sim import SimServer
    from sonoservo.servo.stops import EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_OK, EXIT_STOPPED

    cfg = build_config(args)
    if args.save_desired:
        C.check_output_file(args.save_desired, "--save-desired", (".npy",))
    if args.log_commands:
        C.check_output_file(args.log_commands, "--log-commands", (".jsonl", ".json", ".log", ".txt"))
    if not args.quiet:
        logging.basicConfig(level=logging.INFO, format="serve-sim: %(message)s")
    stop = _Stop()
    try:
        volume = C.load_volume_arg(args)
        try:
            server = SimServer(volume, cfg, port=args.igtl, local_only=args.iface is None, iface=args.iface)
        except IGTLError as exc:
            print(f"sonoservo serve-sim: error: {exc}", file=sys.stderr)
            return EXIT_FAILURE
        try:
            stats, t0 = _serve(args, cfg, server, volume, stop)
        finally:
            server.close()
    except KeyboardInterrupt as exc:  # before streaming: nothing to summarise
        print(f"sonoservo serve-sim: interrupted ({exc or 'SIGINT'})", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        stop.restore()
    if stop.got is not None:
        stats.reason = "interrupted"
    e = stats.final_error
    print(f"serve-sim: {stats.reason}: {stats.frames_sent} frames to {stats.clients} client session(s), "
          f"{stats.commands} commands ({stats.invalid_commands} invalid) in {time.time() - t0:.1f} s; final "
          "error to the desired pose "
          + (f"({e[0]:.3f}, {e[1]:.3f}, {e[2]:.3f} mm, {e[3]:.3f}, {e[4]:.3f}, {e[5]:.3f} deg)" if e else "n/a"),
          flush=True)
    sys.stdout.flush()
    if stats.reason == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_STOPPED if stats.reason == "no_client" else EXIT_OK


def _serve(args, cfg, server, volume, stop):
    """Print the listening line, save the desired frame if asked, serve: (stats, start time)."""
    if args.save_desired:
        np.save(args.save_desired, server.desired_image().astype(np.float32))
    W, H = cfg.image_size
    print(f"serve-sim: listening on {server.host}:{server.port}", flush=True)
    if not args.quiet:
        print(f"serve-sim: {W}×{H} frames of {cfg.pixel_size[0] * 1e3:g}×{cfg.pixel_size[1] * 1e3:g} mm "
              f"at {cfg.rate:g} Hz from {volume.source or 'the volume'}; waiting for a client", flush=True)

    def started(_):
        if not args.quiet:
            print("serve-sim: client connected, streaming", flush=True)

    t0 = time.time()
    stop()  # from here a signal only sets the flag
    return server.serve(stop=stop, on_start=started), t0
