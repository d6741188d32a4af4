"""One OpenIGTLink connection (a ``pyigtl`` client or server) with an ordered, lossless inbox:
:class:`IGTLLink`, shared by the image source, the robot adapter and the simulated set-up's
endpoint (:mod:`sonoservo.bridges.igtl`).

pyigtl pitfalls handled here
----------------------------
- pyigtl keeps only the latest message per device name. Each :class:`IGTLLink` replaces
  pyigtl's inbox with a recorder so every message is kept in arrival order: images in a
  short ring (``max_images``), poses in a history for pairing, commands in a lossless queue.
- pyigtl's communication threads print tracebacks on ordinary disconnects, read any bytes as
  a header (garbage, an oversized body), lose a header that arrives in pieces, and its client
  reconnects by itself. Both ends here read with :func:`~sonoservo.bridges.igtl_wire.read_message`
  in their own thread loop: a fault (the peer closed, reset, stalled or sent bytes that are
  not OpenIGTLink) ends that connection with one log line and is kept, with the peer's
  address, in :attr:`IGTLLink.fault`; a client never reconnects (a connection is a session).
- A server serves one client at a time (a second one waits in the listen queue). Each
  accepted connection is a new :attr:`IGTLLink.session`: what the previous one left (received
  messages, frames not yet sent) is dropped, so nothing crosses from one client to the next.
- ``send_message(wait=True)`` blocks forever without a peer: we never wait, and drop what
  would be sent while no peer is connected.
- pyigtl's server installs SIGINT/SIGTERM handlers, so it must be created in the main thread
  (checked, with a clear error); they are replaced at once by the ones in place before (the
  commands handle their signals themselves).
- The host is resolved before connecting (an unknown host is reported at once) and
  ``--iface`` names are looked up here (pyigtl's lookup fails for every name).
- Nagle's algorithm delayed the IMAGE that follows a TRANSFORM until the peer's delayed ACK
  (53 ms per frame on 127.0.0.1): both ends set TCP_NODELAY. The threads poll their socket
  with a 10 ms timeout, so a frame or a command still takes about 10–15 ms per hop.
"""

from __future__ import annotations

import errno
import logging
import signal
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from sonoservo.bridges.igtl_wire import (
    _TIME_TOL,
    DEFAULT_PORT,
    DESIRED_NAME,
    HEADER_VERSIONS,
    IMAGE_NAME,
    TARGET_NAME,
    VELOCITY_NAME,
    IGTLError,
    _check_vec,
    check_device_name,
    _pose_from_mm,
    _pose_to_mm,
    _iface_address,
    _nodelay,
    _peer_classes,
    _pyigtl,
)

__all__ = ["IGTLLink"]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# the link: one pyigtl client or server plus a lossless inbox
# ---------------------------------------------------------------------------------------
class _Inbox(dict):
    """Replaces pyigtl's latest-message-per-name dict: every stored message goes to ``sink``."""

    def __init__(self, sink):
        super().__init__()
        self._sink = sink

    def __setitem__(self, key, message):  # called by pyigtl's communication thread
        try:
            self._sink(message)
        except Exception:  # never let an error kill pyigtl's thread
            log.exception("OpenIGTLink: dropped a message that could not be recorded")


@dataclass
class _Image:
    message: object
    index: int
    arrival: float  # time.monotonic()
    wall: float     # time.time(): the frame's time when the sender gives none
    seq: int        # count of the messages received before it (pairing by arrival order)


class IGTLLink:
    """One OpenIGTLink connection (client or server) with an ordered, lossless inbox.

    Create with :meth:`connect` (client) or :meth:`serve` (server). Messages received are
    recorded in arrival order: IMAGEs in a ring of ``max_images`` (older ones are counted in
    ``dropped_images``), TRANSFORMs in a per-name history of ``history`` entries, STRINGs
    (latest per name), and command messages (``ProbeVelocity``, ``TargetToReference``)
    in a queue of ``max_commands``.

    Each connection is a session (:attr:`session` counts them, :attr:`peer_address` is the
    peer's); when one ends on a fault, :attr:`fault` says what happened (``fault_kind``:
    ``closed``, ``reset``, ``garbage``, ``stalled``, ``error``). ``stall_timeout`` s: a message
    that stops half-way for that long ends the connection.

    ``header_version`` : the OpenIGTLink header version of the messages sent (1: readable by
    every OpenIGTLink release, the default; 2: with the extended header and message id, for
    OpenIGTLink 3 peers). Received messages whose body does not match the header's CRC are
    dropped and counted in :attr:`bad_crc` (with one log line for each of the first ones).
    """

    def __init__(self, peer, role: str, host: str, port: int, *, max_images: int = 8,
                 history: int = 256, max_commands: int = 4096, stall_timeout: float = 5.0,
                 header_version: int = 1):
        if header_version not in HEADER_VERSIONS:
            raise ValueError(f"OpenIGTLink header version must be 1 or 2, got {header_version!r}")
        self.header_version = int(header_version)
        self.bad_crc = 0
        self._peer = peer
        self.role = role
        self.host = host
        self.port = int(port)
        self._cond = threading.Condition()
        self._images: deque[_Image] = deque(maxlen=int(max_images))
        #: IMAGE names whose newest message of the session is kept beside the ring: a session's
        #: desired view must not be pushed out by the frames that follow it before it is read
        self.kept_image_names = {DESIRED_NAME}
        self._kept: dict[str, _Image] = {}
        self._n_images = 0
        self.dropped_images = 0
        self._history = int(history)
        self._transforms: dict[str, deque] = {}
        self._strings: dict[str, tuple[str, float, int]] = {}
        self._commands: deque = deque(maxlen=int(max_commands))
        self.dropped_commands = 0
        self._n_messages = 0
        self.command_names = {VELOCITY_NAME, TARGET_NAME}
        self._closed = False
        self.stall_timeout = float(stall_timeout)
        self.session = 0
        self.peer_address: tuple | None = None
        self.fault: str | None = None
        self.fault_kind: str | None = None
        self._partial: tuple | None = None  # (what, got, expected, monotonic time) of a message arriving

    # -- construction ----------------------------------------------------------------
    @staticmethod
    def _install_inbox(peer, sink) -> None:
        if not isinstance(getattr(peer, "incoming_messages", None), dict):
            raise IGTLError("this pyigtl version has no 'incoming_messages' dict to record messages "
                            "from; pyigtl 0.3.x is supported")
        peer.incoming_messages = _Inbox(sink)

    @classmethod
    def connect(cls, host: str = "127.0.0.1", port: int = DEFAULT_PORT, timeout: float = 5.0,
                **kw) -> "IGTLLink":
        """Connect as a client to an OpenIGTLink server (PLUS, Slicer, an endpoint) at
        ``host:port``, waiting up to ``timeout`` s (> 0); :class:`IGTLError` at once if the host
        cannot be resolved, or if nobody answers in time."""
        _pyigtl()
        port = _check_port(port)
        if not (isinstance(timeout, (int, float)) and timeout > 0 and timeout < float("inf")):
            raise ValueError(f"the connect timeout must be > 0 s, got {timeout!r}")
        try:
            addrs = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except (socket.gaierror, UnicodeError) as exc:
            raise IGTLError(f"cannot resolve host {host!r} ({getattr(exc, 'strerror', None) or exc})") from None
        Client, _ = _peer_classes()
        link = cls(None, "client", host, port, **kw)
        client = link._peer = Client(addrs, host, port, link)
        cls._install_inbox(client, link._record)
        client.start()
        try:
            up = link.wait_connected(timeout)
        except BaseException:  # an interrupt while waiting: leave no thread behind
            client.stop()
            link._closed = True
            raise
        if not up:
            client.stop()
            link._closed = True
            why = f" (last attempt: {client.last_error})" if client.last_error else ""
            raise IGTLError(f"no OpenIGTLink server answered at {host}:{port} within {timeout:g} s{why}")
        return link

    @classmethod
    def serve(cls, port: int = 0, local_only: bool = True, iface: str | None = None, **kw) -> "IGTLLink":
        """Start an OpenIGTLink server on ``port`` (0: a free port, read ``.port``), on
        127.0.0.1 when ``local_only`` else on network interface ``iface`` (its IPv4 address;
        default ``eth0``, pyigtl's). Must run in the main thread (pyigtl installs signal
        handlers; the ones before are put back at once). :class:`IGTLError` when the port is
        taken or the interface unknown."""
        _pyigtl()
        if threading.current_thread() is not threading.main_thread():
            raise IGTLError("create the OpenIGTLink server in the main thread: pyigtl installs "
                            "SIGINT/SIGTERM handlers, which Python allows only there")
        port = 0 if port in (0, None) else _check_port(port)
        host = "127.0.0.1" if local_only else _iface_address(iface or "eth0")
        _, Server = _peer_classes()
        before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        link = cls(None, "server", host, port, **kw)
        try:
            server = Server(port, host, link)
        except OSError as exc:
            why = "the port is in use (another serve-sim, PLUS or Slicer?)" if exc.errno == errno.EADDRINUSE \
                else (exc.strerror or str(exc))
            raise IGTLError(f"cannot listen on {host}:{port}: {why}") from None
        finally:
            for sig, h in before.items():
                signal.signal(sig, h)
        link._peer = server
        link.host, link.port = server.server_address[:2]
        _nodelay(server.socket)  # inherited by the accepted connection (Linux, macOS)
        cls._install_inbox(server, link._record)
        server.start()
        return link

    # -- sessions (the peer's thread) ------------------------------------------------------
    def _begin_session(self, address) -> int:
        """A connection starts: a new session; what the previous one left is dropped."""
        with self._cond:
            self.session += 1
            self.peer_address = tuple(address)
            self.fault = self.fault_kind = None
            self._partial = None
            self._images.clear()
            self._kept.clear()
            self._transforms.clear()
            self._strings.clear()
            self._commands.clear()
            self._cond.notify_all()
            n = self.session
        log.info("OpenIGTLink %s %s:%s: %s %s:%s connected (session %d)", self.role, self.host, self.port,
                 "client" if self.role == "server" else "server", *self.peer_address, n)
        return n

    def _end_session(self, kind: str, text: str) -> None:
        """A connection ended: kept in :attr:`fault`, and one log line: a warning for a client
        that misbehaved (a server's view), info for an ordinary end or on a client (its caller
        gets the fault as an :class:`IGTLError`), an error for a bug of ours."""
        peer = "?" if self.peer_address is None else f"{self.peer_address[0]}:{self.peer_address[1]}"
        who = "client" if self.role == "server" else "server"
        msg = f"OpenIGTLink {who} {peer}: {text}"
        with self._cond:
            self.fault, self.fault_kind = msg, kind
            self._partial = None
            self._cond.notify_all()
        level = logging.INFO if (self._closed or kind == "closed" or self.role == "client") else logging.WARNING
        log.log(logging.ERROR if text.startswith("internal error") else level, "%s", msg)

    def _bad_crc(self, what: str, got: int, expected: int) -> None:
        """A message whose body does not match its CRC was dropped (the peer's thread)."""
        with self._cond:
            self.bad_crc += 1
            n = self.bad_crc
        peer = "?" if self.peer_address is None else f"{self.peer_address[0]}:{self.peer_address[1]}"
        if n <= 10:
            log.warning("OpenIGTLink %s %s: dropped %s: its body's CRC-64 is %#018x, the header says %#018x "
                        "(%d bad so far%s)", "client" if self.role == "server" else "server", peer, what,
                        got, expected, n, "; further ones are only counted" if n == 10 else "")

    def _progress(self, what, got, n) -> None:
        self._partial = None if what is None else (what, got, n, time.monotonic())

    def pending(self) -> str:
        """What is known of the stream right now, for a diagnosis: a message arriving, the
        messages received (by type and name), or the fault that ended the connection."""
        with self._cond:
            names = {f"TRANSFORM {n!r}" for n in self._transforms} | {f"STRING {n!r}" for n in self._strings}
            names |= {f"IMAGE {r.message.device_name!r}" for r in self._images}
            n, part, fault = self._n_messages, self._partial, self.fault
        if fault is not None:
            return fault
        if part is not None:
            what, got, size, t = part
            return (f"{what} is arriving slowly: {got} of {size} bytes, the last "
                    f"{time.monotonic() - t:.1f} s ago")
        if not n:
            return "nothing was received"
        return f"{n} messages were received ({', '.join(sorted(names)) or 'none kept'})"

    # -- recording (pyigtl's thread) ---------------------------------------------------
    def _record(self, message) -> None:
        now = time.monotonic()
        mtype = message.message_type
        name = message.device_name
        with self._cond:
            self._n_messages += 1
            if mtype == "IMAGE":
                if len(self._images) == self._images.maxlen:
                    self.dropped_images += 1
                rec = _Image(message, self._n_images, now, time.time(), self._n_messages)
                self._images.append(rec)
                if name in self.kept_image_names:
                    self._kept[name] = rec
                self._n_images += 1
            elif mtype == "TRANSFORM":
                h = self._transforms.setdefault(name, deque(maxlen=self._history))
                h.append((float(message.timestamp), np.asarray(message.matrix, dtype=float), self._n_messages))
            elif mtype == "STRING":
                self._strings[name] = (message.string, float(message.timestamp), self._n_messages)
            if name in self.command_names and mtype in ("STRING", "TRANSFORM"):
                if len(self._commands) == self._commands.maxlen:
                    self.dropped_commands += 1
                self._commands.append(message)
            self._cond.notify_all()

    # -- state -----------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        """Whether a peer is connected (pyigtl's view: a client that left is noticed at the
        next failed send)."""
        return (not self._closed) and bool(self._peer.is_connected())

    def wait_connected(self, timeout: float = 5.0) -> bool:
        """Wait up to ``timeout`` s for a peer; True once connected (a client: once it was,
        even if that connection ended since: see :attr:`fault`)."""
        end = time.monotonic() + max(0.0, float(timeout))
        while True:
            if self.connected or (self.role == "client" and self.session > 0):
                return True
            if time.monotonic() >= end or self._closed:
                return False
            time.sleep(0.005)

    @property
    def messages_received(self) -> int:
        return self._n_messages

    @property
    def images_received(self) -> int:
        return self._n_images

    # -- sending ------------------------------------------------------------------------------
    def _send(self, message) -> bool:
        check_device_name(message.device_name)
        if self._closed:
            raise IGTLError(f"OpenIGTLink {self.role} {self.host}:{self.port} is closed")
        if not self._peer.is_connected():
            return False
        message._sonoservo_session = self.session  # a server drops it if another client came since
        message.header_version = self.header_version
        return bool(self._peer.send_message(message, wait=False))

    def send_transform(self, name: str, T, timestamp: float | None = None) -> bool:
        """Send TRANSFORM ``name`` (4×4, m → mm). False (nothing queued) without a peer."""
        pyigtl = _pyigtl()
        msg = pyigtl.TransformMessage(_pose_to_mm(T), timestamp=timestamp, device_name=str(name))
        return self._send(msg)

    def send_string(self, name: str, text: str, timestamp: float | None = None) -> bool:
        """Send STRING ``name``. False without a peer."""
        pyigtl = _pyigtl()
        return self._send(pyigtl.StringMessage(str(text), timestamp=timestamp, device_name=str(name)))

    def send_image(self, image, spacing, image_to_reference=None, name: str = IMAGE_NAME,
                   timestamp: float | None = None, message_id: int | None = None) -> bool:
        """Send IMAGE ``name``: ``image`` [v, u] (uint8/int/float), ``spacing`` (s_u, s_v) m.

        ``image_to_reference`` (4×4, m per pixel) maps pixel (u, v, 0, 1) into the reference
        frame; default: the centred probe frame (origin at the image centre). False without
        a peer.
        """
        pyigtl = _pyigtl()
        im = np.asarray(image)
        if im.ndim != 2 or min(im.shape) < 1:
            raise ValueError(f"image must be 2-D [v, u], got shape {im.shape}")
        supported = (np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.float32, np.float64)
        if not any(im.dtype == d for d in supported):
            im = im.astype(np.float32)
        im = np.ascontiguousarray(im)
        if im.dtype.byteorder == ">":
            im = im.astype(im.dtype.newbyteorder("<"))
        sx, sy = _check_vec("spacing", spacing, 2)
        if sx <= 0 or sy <= 0:
            raise ValueError(f"spacing must be > 0 m, got {(sx, sy)}")
        H, W = im.shape
        if image_to_reference is None:
            M = np.eye(4)
            M[0, 0], M[1, 1], M[0, 3], M[1, 3] = sx, sy, -sx * (W - 1) / 2, -sy * (H - 1) / 2
        else:
            M = np.array(image_to_reference, dtype=float)
            if M.shape != (4, 4) or not np.all(np.isfinite(M)):
                raise ValueError(f"image_to_reference must be a finite 4×4, got shape {M.shape}")
        M = M.copy()
        # third axis: unit normal scaled by the mean pixel size (a slice thickness for Slicer)
        n = np.cross(M[:3, 0], M[:3, 1])
        nn = np.linalg.norm(n)
        M[:3, 2] = n / nn * 0.5 * (sx + sy) if nn > 0 else [0, 0, 0.5 * (sx + sy)]
        M_mm = M.copy()
        M_mm[:3, :] *= 1e3  # pixel → mm
        msg = pyigtl.ImageMessage(im[None], ijk_to_world_matrix=M_mm, world_coordinate_system="ras",
                                  timestamp=timestamp, device_name=str(name))
        if message_id is not None:  # sent with header version 2 only (see header_version)
            msg.message_id = int(message_id) & 0xFFFFFFFF
        return self._send(msg)

    # -- receiving ----------------------------------------------------------------------------
    def latest_transform(self, name: str):
        """``(T (4×4, m), timestamp)`` of the newest TRANSFORM ``name``, or None."""
        with self._cond:
            h = self._transforms.get(name)
            if not h:
                return None
            ts, M, _ = h[-1]
        return _pose_from_mm(M), ts

    def wait_transform(self, name: str, timeout: float = 1.0, newer_than: float | None = None):
        """Wait up to ``timeout`` s for a TRANSFORM ``name`` (newer than timestamp
        ``newer_than`` if given); ``(T, timestamp)`` or None."""
        end = time.monotonic() + max(0.0, float(timeout))
        with self._cond:
            while True:
                h = self._transforms.get(name)
                if h and (newer_than is None or h[-1][0] > newer_than + _TIME_TOL):
                    ts, M, _ = h[-1]
                    return _pose_from_mm(M), ts
                left = end - time.monotonic()
                if left <= 0 or self._closed:
                    return None
                self._cond.wait(min(left, 0.05))

    def transform_at(self, name: str, timestamp: float, tol: float = _TIME_TOL, timeout: float = 0.0):
        """The TRANSFORM ``name`` whose timestamp equals ``timestamp`` (± ``tol`` s), as
        ``(T, ts)``, waiting up to ``timeout`` s for it to arrive; or None."""
        end = time.monotonic() + max(0.0, float(timeout))
        with self._cond:
            while True:
                for ts, M, _ in reversed(self._transforms.get(name, ())):
                    if abs(ts - timestamp) <= tol:
                        return _pose_from_mm(M), ts
                left = end - time.monotonic()
                if left <= 0 or self._closed:
                    return None
                self._cond.wait(min(left, 0.05))

    def transform_before(self, name: str, timestamp: float):
        """The newest TRANSFORM ``name`` with timestamp ≤ ``timestamp`` (or the oldest one
        kept if all are newer), as ``(T, ts)``, or None if none was received."""
        with self._cond:
            h = self._transforms.get(name)
            if not h:
                return None
            best = None
            for ts, M, _ in reversed(h):
                if ts <= timestamp + _TIME_TOL:
                    best = (ts, M)
                    break
            if best is None:
                best = (h[0][0], h[0][1])
        return _pose_from_mm(best[1]), best[0]

    def transform_arrived_before(self, name: str, seq: int):
        """The newest TRANSFORM ``name`` received before message number ``seq`` (arrival order:
        for senders whose timestamps are all 0), as ``(T, ts)``, or None."""
        with self._cond:
            for ts, M, n in reversed(self._transforms.get(name, ())):
                if n <= seq:
                    return _pose_from_mm(M), ts
        return None

    def has_transform(self, name: str) -> bool:
        with self._cond:
            return bool(self._transforms.get(name))

    def latest_string(self, name: str):
        """``(text, timestamp)`` of the newest STRING ``name``, or None."""
        with self._cond:
            s = self._strings.get(name)
        return None if s is None else (s[0], s[1])

    def next_image(self, after: int | None = None, timeout: float = 0.0, name: str | None = None,
                   newest: bool = True, exclude=()):
        """The newest (or, with ``newest=False``, the oldest still kept) IMAGE, optionally
        named ``name`` (else any name not in ``exclude``), with index > ``after``, waiting up to
        ``timeout`` s (less if the connection ends); ``(message, index)`` or None."""
        end = time.monotonic() + max(0.0, float(timeout))
        with self._cond:
            while True:
                found = None
                for rec in reversed(self._images):
                    if after is not None and rec.index <= after:
                        break
                    dn = rec.message.device_name
                    if dn == name or (name is None and dn not in exclude):
                        found = rec
                        if newest:
                            break
                kept = self._kept.get(name) if name is not None else None
                if found is None and kept is not None and (after is None or kept.index > after):
                    found = kept   # pushed out of the ring by the frames after it
                if found is not None:
                    found.message._sonoservo_arrival = (found.wall, found.seq)
                    return found.message, found.index
                left = end - time.monotonic()
                if left <= 0 or self._closed or (self.fault is not None and self.role == "client"):
                    return None
                self._cond.wait(min(left, 0.05))

    def pop_messages(self) -> list:
        """All command messages received since the last call, in arrival order."""
        with self._cond:
            out = list(self._commands)
            self._commands.clear()
        return out

    def wait_message(self, timeout: float = 1.0):
        """Pop the oldest pending command message, waiting up to ``timeout`` s; or None."""
        end = time.monotonic() + max(0.0, float(timeout))
        with self._cond:
            while not self._commands:
                left = end - time.monotonic()
                if left <= 0 or self._closed:
                    return None
                self._cond.wait(min(left, 0.05))
            return self._commands.popleft()

    # -- closing ------------------------------------------------------------------------------
    def flush(self, timeout: float = 1.0) -> bool:
        """Wait (at most ``timeout`` s, while connected) until pyigtl's sender thread has taken every
        queued message (``send_*`` only queue them); True when the queue is empty."""
        peer = self._peer
        q, lock = getattr(peer, "outgoing_messages", None), getattr(peer, "lock_outgoing_messages", None)
        if q is None or lock is None:
            return True
        end = time.monotonic() + max(0.0, float(timeout))
        while True:
            with lock:
                if not q:
                    break
            if time.monotonic() >= end or not peer.is_connected():
                return False
            time.sleep(0.001)
        time.sleep(0.005)   # the last one taken is being written (sendall)
        return True

    def close(self, flush_timeout: float = 0.5) -> None:
        """Stop the client or server (idempotent), after flushing what is queued (at most
        ``flush_timeout`` s: a stop command queued just before must reach the peer)."""
        if self._closed:
            return
        try:
            self.flush(flush_timeout)
        except Exception as exc:  # a peer already gone: nothing to flush
            log.debug("OpenIGTLink %s flush: %s", self.role, exc)
        self._closed = True
        with self._cond:
            self._cond.notify_all()
        try:
            if self._peer is not None:
                self._peer.stop()
        except Exception as exc:  # pyigtl may raise on a socket already gone
            log.debug("OpenIGTLink %s close: %s", self.role, exc)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            if not self._closed:
                self.close()
        except Exception:
            pass


def _check_port(port) -> int:
    try:
        p = int(port)
    except (TypeError, ValueError):
        raise ValueError(f"port must be an integer in 1..65535, got {port!r}") from None
    if p != port or not 1 <= p <= 65535:
        raise ValueError(f"port must be an integer in 1..65535, got {port!r}")
    return p
