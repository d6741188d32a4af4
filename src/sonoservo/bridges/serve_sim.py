"""A whole simulated set-up at the other end of an OpenIGTLink wire (``sonoservo serve-sim``).

:class:`SimServer` plays the scanner, the tracker and the robot at once: a virtual 2-D probe
in a volume renders full B-mode frames, streams each one with the probe pose, and moves the
probe by the commands it receives back over the same connection (what
:class:`~sonoservo.bridges.robots.IGTLRobot` sends). A servo client such as ``sonoservo run``
(:func:`sonoservo.tasks.live.run_live`) closes the loop over it.

Messages (names and units of :mod:`sonoservo.bridges.igtl`; mm on the wire):

sent, once per frame, all with the frame's timestamp (in this order):
    ``TRANSFORM "ErrorToDesired"`` — the true pose error T_desired⁻¹·T_probe (simulation only:
    the desired pose is ``pose``); ``TRANSFORM "ProbeToReference"`` — T_volume_probe, the
    reference frame being the volume frame (docs/MODEL.md §1); ``IMAGE "Image"`` — the full frame [v, u]
    (uint8 by default) whose matrix carries the pixel spacing and places it in the volume;
    header version 1 (``igtl_version=2``: version 2, the frame counter as message id).
received:
    ``STRING "ProbeVelocity"`` — a probe twist (JSON, mm/s and rad/s, frame "probe" or
    "base" = the volume axes, ``duration_s``); ``TRANSFORM "TargetToReference"`` — a target
    probe pose, reached along the geodesic at the clamped speeds.

Motion model (``integration``):

- ``"realtime"`` (default): each twist is held from its arrival until the next command, or for
  its ``duration_s`` if given (then the probe stops by itself — a watchdog); the pose is
  integrated over the elapsed wall time, ``T ← T·exp(h·v)``, before each frame;
- ``"step"``: each twist moves the probe at once by ``exp(d·v)``, d = ``duration_s`` or one
  frame period (deterministic, independent of the timing).

Speeds are clamped to ``max_linear_speed`` / ``max_angular_speed`` keeping the twist's direction.
Each client connection is a session of its own: the probe starts again at
``pose·exp(initial_error)`` and the session's first message is its desired view, IMAGE
``"DesiredImage"`` (the frame at ``pose``) with TRANSFORM ``"DesiredToReference"`` (``pose``, mm),
so that a client (``sonoservo run``) always servos to the true target, whatever clients came
before (a port probe, an earlier run). With ``desired_frames`` N > 0 (default: 1 with a
non-zero ``initial_error``) the first N frames of the stream also show the desired view
before the probe is at the start pose (the ground-truth ``ErrorToDesired`` is zero on
those), for clients that take their first image as the target.

With ``imaging`` the frames carry acquisition effects (a gain step, a TGC, shadows:
:func:`~sonoservo.imaging.effects_spec.parse_imaging`) at the session's stream time (frames
sent / rate; the desired view is at t = 0). With ``slicer`` the scene is also published to a 3D
Slicer connector (:class:`~sonoservo.bridges.igtl_endpoints.ScenePublisher`: the frame in
place, ``ProbeToReference``, ``DesiredProbe``).

pyigtl installs signal handlers in its server: create :class:`SimServer` in the main thread of
its process. :class:`SimServerProcess` runs one in a ``spawn`` child process (never ``fork``
after numba ran), for tests and scripts.

The configuration, the scene, the probe's motion (integrated by a
:class:`~sonoservo.sim.carriers.FreeProbe`) and the in-process :class:`LocalSimSource` live in
:mod:`sonoservo.bridges.serve_sim_model`; this module holds the server and re-exports them.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from sonoservo import se3
from sonoservo.realtime import steady_heap
from sonoservo.bridges.igtl_endpoints import IGTLSimServerEndpoint, LinkPeer, ScenePublisher
from sonoservo.bridges.igtl_wire import DEFAULT_PORT
from sonoservo.bridges.serve_sim_model import LocalSimSource, SimScene, SimServerConfig, _Motion

__all__ = [
    "DEFAULT_PORT",
    "ERROR_NAME",
    "LocalSimSource",
    "SimScene",
    "SimServer",
    "SimServerConfig",
    "SimServerProcess",
    "SimServerStats",
]

log = logging.getLogger(__name__)

#: TRANSFORM with the true pose error T_desired⁻¹·T (simulation ground truth)
ERROR_NAME = "ErrorToDesired"


@dataclass
class SimServerStats:
    """What a :meth:`SimServer.serve` run did (poses in mm and degrees)."""

    reason: str = ""
    frames_sent: int = 0
    commands: int = 0
    invalid_commands: int = 0
    clients: int = 0      # client sessions served (each got its own desired view and start)
    scene_published: int = 0  # frames published to 3D Slicer (config.slicer)
    jumped: bool = False  # this session's desired frames were shown and the probe moved to the start pose
    stream_s: float = 0.0
    final_pose: list = field(default_factory=list)
    final_error: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


class SimServer(LinkPeer):
    """OpenIGTLink server of a simulated probe (see the module docstring). Main thread only.

    Parameters
    ----------
    volume : the :class:`~sonoservo.imaging.volume.Volume` the probe images.
    config : :class:`SimServerConfig`.
    port : TCP port, 0 for a free one (read :attr:`port`).
    local_only : listen on 127.0.0.1 only; else on network interface ``iface`` (pyigtl's rule).
    """

    def __init__(self, volume, config: SimServerConfig | None = None, port: int = 0,
                 local_only: bool = True, iface: str | None = None):
        self.config = cfg = config or SimServerConfig()
        self.scene = SimScene(volume, cfg.image_size, cfg.pixel_size, cfg.intensity_noise, cfg.seed, cfg.dtype,
                              imaging=cfg.imaging)
        self.T_desired = cfg.desired_pose
        self.T_start = cfg.start_pose
        self.motion = _Motion(self.T_desired if cfg.desired_frames > 0 else self.T_start, cfg)
        self.stats = SimServerStats()
        self.scene.render(self.T_desired)  # loads the render kernel before any client waits on it
        self.endpoint = IGTLSimServerEndpoint(port, local_only=local_only, iface=iface,
                                              header_version=cfg.igtl_version)
        self.scene_pub = None
        if cfg.slicer is not None:
            try:
                self.scene_pub = ScenePublisher(*cfg.slicer, header_version=cfg.igtl_version)
            except BaseException:
                self.endpoint.close()
                raise
        self._log = None
        self.session = 0          # the client session being streamed (IGTLLink.session)
        self._session_frames = 0  # frames sent in it

    @property
    def link(self):
        """The server's :class:`~sonoservo.bridges.igtl_link.IGTLLink`."""
        return self.endpoint.link

    @property
    def pose(self) -> np.ndarray:
        """Current probe pose T_volume_probe (4×4, m)."""
        return self.motion.T.copy()

    def desired_image(self) -> np.ndarray:
        """The frame at the desired pose, without noise (what the client should servo to)."""
        noise, self.scene.noise = self.scene.noise, None
        self.scene.set_time(0.0)
        try:
            return self.scene.render(self.T_desired)
        finally:
            self.scene.noise = noise

    # -- commands ---------------------------------------------------------------------
    def _on_command(self, cmd, t: float) -> None:
        self.stats.commands += 1
        if cmd.kind == "invalid":
            self.stats.invalid_commands += 1
            log.warning("serve-sim: ignoring an invalid command (%s)", cmd.error)
        else:
            self.motion.command(cmd, t)
        if self._log is not None:
            rec = {"t": t, "kind": cmd.kind, "seq": cmd.seq, "frame": cmd.frame, "duration_s": cmd.duration,
                   "twist": None if cmd.twist is None else [float(x) for x in cmd.twist],
                   "pose": None if cmd.pose is None else np.asarray(cmd.pose).tolist(), "error": cmd.error}
            self._log.write(json.dumps(rec) + "\n")
            self._log.flush()

    def _pump(self, until: float, stop=None) -> None:
        """Receive and apply commands until monotonic time ``until`` (or ``stop()``)."""
        while True:
            if stop is not None and stop():
                return
            left = until - time.monotonic()
            cmd = self.endpoint.wait_command(max(0.0, min(left, 0.05)))
            if cmd is not None:
                self._on_command(cmd, time.monotonic())
            elif left <= 0:
                return

    # -- frames -----------------------------------------------------------------------
    def send_frame(self) -> bool:
        """Render and send one frame at the current pose (integrated to now); False if no
        client took it."""
        if self.config.integration == "realtime":
            self.motion.advance(time.monotonic())
        T = self.motion.T.copy()
        self.scene.set_time(self._session_frames / self.config.rate)
        img = self.scene.render(T)
        ts = time.time()
        ep = self.endpoint
        if not ep.link.send_transform(ERROR_NAME, se3.inv(self.T_desired) @ T, ts):
            return False
        if not ep.send_frame(img, self.scene.pixel_size, T, timestamp=ts, frame_id=self.stats.frames_sent):
            return False
        self.stats.frames_sent += 1
        self._session_frames += 1
        if self.scene_pub is not None and self.scene_pub.publish(img, self.scene.pixel_size, T, self.T_desired, ts):
            self.stats.scene_published += 1
        if self._session_frames == self.config.desired_frames:
            # the desired view has been shown: the probe is now at the start pose
            self.motion.T = self.T_start.copy()
            self.stats.jumped = True
        return True

    def _wait_client(self, stop, deadline) -> bool:
        while not self.endpoint.wait_client(0.1):
            if (stop is not None and stop()) or (deadline is not None and time.monotonic() > deadline):
                return False
        return True

    def begin_session(self) -> None:
        """A new client: the probe back at its initial state (the desired pose for
        ``desired_frames`` frames, else the start pose), its held command dropped, and the
        desired view sent first (IMAGE ``DesiredImage``, TRANSFORM ``DesiredToReference``,
        the session's first timestamp), so that every client knows its target."""
        cfg = self.config
        self.session = self.endpoint.session
        self.stats.clients += 1
        self.stats.jumped = False
        self._session_frames = 0
        self.motion = _Motion(self.T_desired if cfg.desired_frames > 0 else self.T_start, cfg)
        self.motion.t_last = time.monotonic()
        self.scene.set_time(0.0)
        img = self.scene.render(self.T_desired)
        ok = self.endpoint.send_frame(img, self.scene.pixel_size, self.T_desired, timestamp=time.time(),
                                      frame_id=self.stats.frames_sent, desired=True)
        log.info("serve-sim: client session %d: %s", self.session,
                 "desired view sent" if ok else "the client left before its desired view was sent")

    def _bound(self, stop, t0) -> str | None:
        cfg = self.config
        if stop is not None and stop():
            return "stopped"
        if cfg.max_frames is not None and self.stats.frames_sent >= cfg.max_frames:
            return "max_frames"
        if cfg.duration is not None and time.monotonic() - t0 >= cfg.duration:
            return "duration"
        return None

    def serve(self, stop=None, on_start=None) -> SimServerStats:
        """Stream frames and apply commands until the configured bound (``max_frames``,
        ``duration``, from the first client; the client leaving with ``once``) or ``stop()``
        returns True; then linger ``linger`` s for late commands. Each client connection is a
        session (:meth:`begin_session`). Returns the :class:`SimServerStats` (its final pose
        and error: the last session's).

        ``stop`` : optional callable polled between frames. ``on_start(server)`` is called once
        the first client is connected.
        """
        cfg = self.config
        if cfg.command_log:
            self._log = open(cfg.command_log, "a", encoding="utf8")
        try:
            with steady_heap():   # frozen before the first client: no collection walks the heap between two frames
                return self._serve(stop, on_start)
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None

    def _serve(self, stop, on_start) -> SimServerStats:
        """:meth:`serve` once the command log is open."""
        cfg = self.config
        st = self.stats
        deadline = None if cfg.client_timeout is None else time.monotonic() + cfg.client_timeout
        if not self._wait_client(stop, deadline):
            st.reason = "stopped" if (stop is not None and stop()) else "no_client"
            return self._finish()
        if on_start is not None:
            on_start(self)
        return self._stream(stop)

    def _stream(self, stop) -> SimServerStats:
        """The frame loop of :meth:`serve` (a client is connected)."""
        cfg = self.config
        st = self.stats
        period = 1.0 / cfg.rate
        t0 = t_next = time.monotonic()
        while True:
            st.reason = self._bound(stop, t0)
            if st.reason:
                break
            if self.endpoint.session != self.session:
                self.begin_session()
                t_next = time.monotonic()
            self._pump(t_next, stop)
            if not self.send_frame():
                # the client left
                self.motion.stop()
                if cfg.once:
                    st.reason = "client_left"
                    break
                log.info("serve-sim: client gone; waiting for another one")
                if not self._wait_client(stop, None):
                    st.reason = "stopped"
                    break
                continue
            t_next += period
            now = time.monotonic()
            if now > t_next + period:  # fell behind: do not burst
                t_next = now
        st.stream_s = time.monotonic() - t0
        if cfg.linger > 0 and st.reason != "client_left":
            self._pump(time.monotonic() + cfg.linger, stop)
        return self._finish()

    def close(self) -> None:
        """Close the server and the 3D Slicer connection."""
        if self.scene_pub is not None:
            self.scene_pub.close()
        self.endpoint.close()

    def _finish(self) -> SimServerStats:
        if self.config.integration == "realtime" and self.motion.t_last is not None:
            self.motion.advance(time.monotonic())
        self.motion.stop()
        st = self.stats
        st.final_pose = [float(x) for x in se3.mm_deg_from_pose(self.motion.T)]
        st.final_error = [float(x) for x in se3.mm_deg_from_pose(se3.inv(self.T_desired) @ self.motion.T)]
        return st


# ---------------------------------------------------------------------------------------
# a server in a 'spawn' child process
# ---------------------------------------------------------------------------------------
def _child_main(conn, config: SimServerConfig, volume, phantom_size: str, port: int):
    """Entry point of the child process: make the server (main thread), report its port,
    serve until told to stop (a message on ``conn``) or the configured bound."""
    try:
        import numba

        numba.set_num_threads(1)
    except Exception:  # pragma: no cover - numba is a dependency
        pass
    try:
        if volume is None:
            from sonoservo.imaging.phantom import default_phantom

            volume = default_phantom(size=phantom_size, seed=0)
        server = SimServer(volume, config, port=port)
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    try:
        conn.send(("port", server.port))
        def stop():
            try:
                return conn.poll()
            except (OSError, EOFError):
                return True

        stats = server.serve(stop=stop)
        conn.send(("stats", stats.as_dict()))
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        server.close()


class SimServerProcess:
    """A :class:`SimServer` in a ``spawn`` child process (the safe way to run one beside a
    servo client: pyigtl's server wants its process's main thread, and a process that ran
    numba must not ``fork``).

    Use as a context manager: ``with SimServerProcess(cfg, phantom_size="small") as srv:``
    then connect to ``127.0.0.1:srv.port``; leaving it stops and joins the child.

    Parameters
    ----------
    config : :class:`SimServerConfig`.
    volume : a Volume to send to the child (pickled), or None to load the embedded phantom
        of ``phantom_size`` there (``"small"`` or ``"default"``).
    start_timeout : s to wait for the child's port.
    """

    def __init__(self, config: SimServerConfig | None = None, volume=None, phantom_size: str = "small",
                 port: int = 0, start_timeout: float = 60.0):
        self.config = config or SimServerConfig()
        self.volume = volume
        self.phantom_size = phantom_size
        self.req_port = port
        self.start_timeout = float(start_timeout)
        self.port: int | None = None
        self.stats: dict | None = None
        self._proc = None
        self._conn = None

    def start(self) -> int:
        """Start the child; return the port it listens on (RuntimeError if it fails)."""
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self._conn = parent
        self._proc = ctx.Process(target=_child_main, name="sonoservo-serve-sim", daemon=True,
                                 args=(child, self.config, self.volume, self.phantom_size, self.req_port))
        self._proc.start()
        child.close()
        if not parent.poll(self.start_timeout):
            self.kill()
            raise RuntimeError(f"serve-sim child did not report its port within {self.start_timeout:g} s")
        kind, val = parent.recv()
        if kind != "port":
            self.kill()
            raise RuntimeError(f"serve-sim child failed: {val}")
        self.port = int(val)
        return self.port

    def stop(self, timeout: float = 10.0) -> dict | None:
        """Ask the child to stop (if still serving), wait for its stats, join it."""
        if self._proc is None:
            return self.stats
        try:
            try:
                self._conn.send("stop")
            except (BrokenPipeError, OSError):
                pass
            end = time.monotonic() + timeout
            while self.stats is None and time.monotonic() < end:
                try:
                    if self._conn.poll(0.1):
                        kind, val = self._conn.recv()
                        if kind == "stats":
                            self.stats = val
                        elif kind == "error":
                            raise RuntimeError(f"serve-sim child failed: {val}")
                    elif not self._proc.is_alive():
                        break
                except EOFError:
                    break
            self._proc.join(max(0.1, end - time.monotonic()))
        finally:
            self.kill()
        return self.stats

    def kill(self) -> None:
        """Terminate the child if it still runs (SIGTERM, then SIGKILL) and release it."""
        p = self._proc
        if p is None:
            return
        if p.is_alive():
            p.terminate()
            p.join(3.0)
        if p.is_alive():
            p.kill()
            p.join(3.0)
        self._conn.close()
        self._proc = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
