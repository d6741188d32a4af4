"""The OpenIGTLink wire format of the bridge: device names, metres ↔ millimetres at the wire,
the JSON of ``ProbeVelocity`` commands and ``ProbeWrench`` messages, and the decoding of a
received command into a :class:`Command` (the protocol is described in
:mod:`sonoservo.bridges.igtl`); the header check and the reading of one message from a
socket (:func:`parse_header`, :func:`read_message`, whose :class:`WireFault` says what the peer
did wrong), and pyigtl's client and server reading with it (``_peer_classes``, used by
:class:`~sonoservo.bridges.igtl_link.IGTLLink`). ``pyigtl`` is imported only by :func:`_pyigtl`,
when a connection needs it.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

__all__ = [
    "IGTLError",
    "Command",
    "encode_twist",
    "decode_command",
    "encode_wrench",
    "decode_wrench",
    "DEFAULT_PORT",
    "IMAGE_NAME",
    "POSE_NAME",
    "VELOCITY_NAME",
    "TARGET_NAME",
    "WRENCH_NAME",
    "DESIRED_NAME",
    "DESIRED_POSE_NAME",
    "HEADER_SIZE",
    "MAX_BODY_BYTES",
    "parse_header",
    "pack_header",
    "WireFault",
    "read_message",
    "crc64",
    "HEADER_VERSIONS",
]

DEFAULT_PORT = 18944
IMAGE_NAME = "Image"
POSE_NAME = "ProbeToReference"
VELOCITY_NAME = "ProbeVelocity"
TARGET_NAME = "TargetToReference"
WRENCH_NAME = "ProbeWrench"
#: IMAGE holding the desired view of a session (sent once per client connection, first)
DESIRED_NAME = "DesiredImage"
#: TRANSFORM with the probe pose of that desired view (same timestamp), mm
DESIRED_POSE_NAME = "DesiredToReference"
HEADER_SIZE = 58  # bytes: version, type[12], device name[20], timestamp, body size, CRC
#: bytes of the header's device-name field
DEVICE_NAME_BYTES = 20
#: the largest body accepted (bytes): a 4096×4096 float32 frame is 64 MiB
MAX_BODY_BYTES = 256 * 2 ** 20
_HEADER = struct.Struct("> H 12s 20s I I Q Q")
#: header versions this bridge sends: 1 (OpenIGTLink 1.x/2.x, PLUS-era peers, the default) or 2
#: (OpenIGTLink 3: an extended header with the message id; 1.x peers cannot parse it)
HEADER_VERSIONS = (1, 2)
log = logging.getLogger("sonoservo.bridges.igtl_link")
_TIME_TOL = 1e-6  # s: two messages sent with the same timestamp decode equal to ~1 ns
_RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


class IGTLError(RuntimeError):
    """An OpenIGTLink connection problem; the message names the peer and what failed."""


def check_device_name(name, what: str = "device name", hint: str = "") -> None:
    """Refuse a device name that no OpenIGTLink header can carry: 1 to :data:`DEVICE_NAME_BYTES`
    bytes (UTF-8). The ValueError names ``what`` (e.g. the option) and the length, then ``hint``.

    >>> check_device_name("CommandedProbeToReference", "--pose-name")
    Traceback (most recent call last):
    ...
    ValueError: --pose-name 'CommandedProbeToReference': an OpenIGTLink device name holds 1 to 20 bytes, this one 25
    """
    n = len(str(name).encode("utf8"))
    if not 1 <= n <= DEVICE_NAME_BYTES:
        raise ValueError(f"{what} {name!r}: an OpenIGTLink device name holds 1 to {DEVICE_NAME_BYTES} bytes, "
                         f"this one {n}{hint}")


def _fixed_text(raw: bytes, what: str) -> str:
    text = raw.rstrip(b"\0")
    if b"\0" in text or any(c < 0x20 or c > 0x7E for c in text):
        raise ValueError(f"its {what} field is not ASCII text")
    return text.decode("ascii").rstrip(" ")


def parse_header(raw: bytes, max_body: int = MAX_BODY_BYTES) -> dict:
    """The fields of a 58-byte OpenIGTLink header (``header_version``, ``message_type``,
    ``device_name``, ``timestamp`` s, ``body_size`` bytes, ``crc``); ValueError saying what
    is wrong (the bytes shown) when they are not a header or announce a body above
    ``max_body`` bytes."""
    if len(raw) != HEADER_SIZE:
        raise ValueError(f"an OpenIGTLink header has {HEADER_SIZE} bytes, got {len(raw)}")
    ver, mtype, name, sec, frac, size, crc = _HEADER.unpack(raw)
    try:
        if ver not in (1, 2, 3):
            raise ValueError(f"its version is {ver} (1, 2 or 3 expected)")
        mt = _fixed_text(mtype, "message type")
        if not mt:
            raise ValueError("its message type is empty")
        dn = _fixed_text(name, "device name")
    except ValueError as exc:
        raise ValueError(f"not an OpenIGTLink header ({exc}): {raw[:32]!r}...") from None
    if size > max_body:
        raise ValueError(f"the header of {mt} {dn!r} announces a body of {size} bytes, more than "
                         f"the {max_body} accepted")
    return {"header_version": ver, "message_type": mt, "device_name": dn,
            "timestamp": sec + frac / 2.0 ** 32, "body_size": size, "crc": crc}


_CRC64 = None


def crc64(data: bytes) -> int:
    """The CRC of an OpenIGTLink body: CRC-64 ECMA-182 (polynomial 0x42F0E1EBA9EA3693, initial
    value 0, not reflected, no final XOR), as ``igtl_util.c`` computes it; the header's CRC field
    holds it for the whole body (extended header, content and metadata)."""
    global _CRC64
    if _CRC64 is None:
        import crcmod  # a dependency of pyigtl (C extension)

        _CRC64 = crcmod.mkCrcFun(0x142F0E1EBA9EA3693, rev=False, initCrc=0, xorOut=0)
    return int(_CRC64(bytes(data)))


def pack_header(message_type: str, device_name: str, body_size: int, timestamp: float = 0.0,
                version: int = 1, crc: int = 0) -> bytes:
    """A 58-byte OpenIGTLink header (``timestamp`` s); for test peers that craft messages."""
    sec = int(timestamp)
    frac = int((timestamp - sec) * 2 ** 32) & 0xFFFFFFFF
    return _HEADER.pack(version, message_type.encode("ascii"), device_name.encode("utf8"), sec, frac,
                        int(body_size), int(crc))


class WireFault(Exception):
    """The connection cannot go on: ``kind`` is ``"closed"`` (the peer left, an ordinary end),
    ``"reset"``, ``"garbage"`` (bytes that are not OpenIGTLink, a body too large or that cannot
    be decoded), ``"stalled"`` (a message stopped half-way) or ``"error"``; the text says what
    was received."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def _recv_exact(sock, n: int, stall: float, what: str | None, progress=None, idle=None) -> bytes | None:
    """``n`` bytes from ``sock`` (a socket with a short timeout). None when ``what`` is None (a
    header) and nothing at all came before the timeout; WireFault when the peer closes, resets
    or sends nothing for ``stall`` s in the middle. ``progress(got, n)`` is told of each chunk;
    ``idle()`` is called at each timeout in the middle (it may send, or raise to give up)."""
    buf = bytearray()
    last = time.monotonic()
    while len(buf) < n:
        try:
            chunk = sock.recv(min(n - len(buf), 1 << 20))
        except (socket.timeout, BlockingIOError):
            if not buf and what is None:
                return None
            if idle is not None:
                idle()
            if time.monotonic() - last > stall:
                raise WireFault("stalled", f"the peer stopped sending in the middle of "
                                f"{what or 'a header'} ({len(buf)} of {n} bytes, nothing for {stall:g} s)") from None
            continue
        except ConnectionResetError:
            raise WireFault("reset", "the connection was reset by the peer"
                            + (f" in the middle of {what or 'a header'} ({len(buf)} of {n} bytes)" if buf else "")) from None
        except OSError as exc:
            raise WireFault("error", f"receiving failed: {type(exc).__name__}: {exc}") from None
        if not chunk:
            if buf or what is not None:
                raise WireFault("closed", f"the peer closed the connection in the middle of "
                                f"{what or 'a header'} ({len(buf)} of {n} bytes)")
            raise WireFault("closed", "the peer closed the connection")
        buf += chunk
        last = time.monotonic()
        if progress is not None:
            progress(len(buf), n)
    return bytes(buf)


def read_message(sock, stall: float = 5.0, max_body: int = MAX_BODY_BYTES, progress=None, idle=None,
                 bad_crc=None):
    """Read one OpenIGTLink message from ``sock`` (a connected socket with a short timeout):
    the decoded pyigtl message; None when nothing is pending, for a well-formed message of a
    type pyigtl does not decode (skipped: OpenIGTLink peers send STATUS and others), or for one
    whose body does not match the header's CRC (:func:`crc64`; dropped, the framing being
    intact, and told to ``bad_crc(what, got, expected)``); :class:`WireFault` when the
    connection cannot go on. ``progress(what, got, n)`` follows a body as it arrives (what:
    ``"IMAGE 'Image'"``); ``idle()`` is called while a message is slow to arrive."""
    raw = _recv_exact(sock, HEADER_SIZE, stall, None, idle=idle)
    if raw is None:
        return None
    try:
        h = parse_header(raw, max_body)
    except ValueError as exc:
        raise WireFault("garbage", str(exc)) from None
    what = f"{h['message_type']} {h['device_name']!r}"
    cb = None if progress is None else (lambda got, n: progress(what, got, n))
    body = _recv_exact(sock, h["body_size"], stall, what, cb, idle) if h["body_size"] else b""
    if progress is not None:
        progress(None, 0, 0)
    got = crc64(body)
    if got != h["crc"]:
        if bad_crc is not None:
            bad_crc(what, got, h["crc"])
        return None
    MessageBase = _pyigtl().MessageBase
    msg = MessageBase.create_message(h["message_type"])
    if msg is None:
        return None
    try:
        msg.unpack(MessageBase.parse_header(raw), body)
    except Exception as exc:  # pyigtl raises struct, value and index errors on a bad body
        raise WireFault("garbage", f"could not decode {what} ({len(body)} bytes): "
                        f"{type(exc).__name__}: {exc}") from None
    return msg


def _pyigtl():
    try:
        import pyigtl
    except ImportError:
        raise IGTLError("the OpenIGTLink bridge needs the 'pyigtl' package "
                        "(pip install pyigtl, or the project's 'igtl' extra)") from None
    return pyigtl


# ---------------------------------------------------------------------------------------
# unit conversion at the wire
# ---------------------------------------------------------------------------------------
def _pose_to_mm(T) -> np.ndarray:
    T = np.array(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"a pose must be a finite 4×4 matrix (m), got shape {T.shape}")
    T[:3, 3] *= 1e3
    return T


def _pose_from_mm(M) -> np.ndarray:
    T = np.array(M, dtype=float)
    T[:3, 3] *= 1e-3
    return T


def _check_vec(name, v, n=3):
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {n} finite numbers, got {v!r}")
    return a


def encode_twist(v, frame: str = "probe", seq: int | None = None, duration: float | None = None) -> str:
    """JSON text of a ``ProbeVelocity`` command: twist ``v = (υ, ω)`` in m/s and rad/s
    (sent as mm/s and rad/s), ``frame`` ``"probe"`` or ``"base"``."""
    v = _check_vec("twist", v, 6)
    if frame not in ("probe", "base"):
        raise ValueError(f"frame must be 'probe' or 'base', got {frame!r}")
    if duration is not None and (not math.isfinite(duration) or duration < 0):
        raise ValueError(f"duration must be ≥ 0 s or None, got {duration!r}")
    return json.dumps({"linear_mm_s": [float(x) for x in v[:3] * 1e3],
                       "angular_rad_s": [float(x) for x in v[3:]],
                       "frame": frame, "seq": None if seq is None else int(seq),
                       "duration_s": None if duration is None else float(duration)})


def encode_wrench(w, frame: str = "probe") -> str:
    """JSON text of a ``ProbeWrench`` message: ``w = (f, τ)`` in N and N·m."""
    w = _check_vec("wrench", w, 6)
    return json.dumps({"force_N": [float(x) for x in w[:3]],
                       "torque_Nm": [float(x) for x in w[3:]], "frame": str(frame)})


def decode_wrench(text: str) -> np.ndarray:
    """(6,) wrench (N, N·m) from :func:`encode_wrench` text; ValueError on bad text."""
    try:
        d = json.loads(text)
        return np.concatenate([_check_vec("force_N", d["force_N"]), _check_vec("torque_Nm", d["torque_Nm"])])
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not a {WRENCH_NAME} message: {text[:80]!r} ({exc})") from None


@dataclass
class Command:
    """A command received by :class:`~sonoservo.bridges.igtl_endpoints.IGTLSimServerEndpoint`
    (SI units).

    ``kind`` is ``"twist"`` (``twist`` (6,) m/s, rad/s in ``frame``), ``"pose"``
    (``pose`` 4×4 m, a target T_reference_probe) or ``"invalid"`` (``error`` says why).
    """

    kind: str
    timestamp: float
    twist: np.ndarray | None = None
    frame: str = "probe"
    pose: np.ndarray | None = None
    seq: int | None = None
    duration: float | None = None
    error: str | None = None
    device_name: str = ""


def decode_command(message) -> Command:
    """Parse a pyigtl STRING ``ProbeVelocity`` or TRANSFORM ``TargetToReference``
    message into a :class:`Command` (``kind="invalid"`` with the reason if it cannot)."""
    ts = float(getattr(message, "timestamp", 0.0))
    name = getattr(message, "device_name", "")
    mtype = getattr(message, "message_type", "")
    try:
        if mtype == "TRANSFORM":
            T = _pose_from_mm(message.matrix)
            if not np.all(np.isfinite(T)):
                raise ValueError("non-finite matrix")
            return Command("pose", ts, pose=T, device_name=name)
        if mtype == "STRING":
            d = json.loads(message.string)
            lin = _check_vec("linear_mm_s", d["linear_mm_s"]) * 1e-3
            ang = _check_vec("angular_rad_s", d["angular_rad_s"])
            frame = d.get("frame", "probe")
            if frame not in ("probe", "base"):
                raise ValueError(f"frame must be 'probe' or 'base', got {frame!r}")
            seq = d.get("seq")
            dur = d.get("duration_s")
            if dur is not None:
                dur = float(dur)
                if not math.isfinite(dur) or dur < 0:
                    raise ValueError(f"duration_s must be ≥ 0, got {dur}")
            return Command("twist", ts, twist=np.concatenate([lin, ang]), frame=frame,
                           seq=None if seq is None else int(seq), duration=dur, device_name=name)
        raise ValueError(f"unexpected {mtype} message")
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
        return Command("invalid", ts, error=f"{mtype} {name!r}: {exc}", device_name=name)


# ---------------------------------------------------------------------------------------
# pyigtl's client and server reading with read_message (see sonoservo.bridges.igtl_link)
# ---------------------------------------------------------------------------------------
def _send_pending(peer, sock, session: int | None = None) -> None:
    """Send what is queued on ``peer``; messages queued for another session are dropped."""
    while True:
        with peer.lock_outgoing_messages:
            if not peer.outgoing_messages:
                return
            m = peer.outgoing_messages.popleft()
        if session is not None and getattr(m, "_sonoservo_session", session) != session:
            continue
        try:
            sock.sendall(m.pack())
        except (BrokenPipeError, ConnectionResetError) as exc:
            raise WireFault("closed" if isinstance(exc, BrokenPipeError) else "reset",
                            f"the peer left while a {m.message_type} {m.device_name!r} was sent") from None
        except OSError as exc:
            raise WireFault("error", f"sending failed: {type(exc).__name__}: {exc}") from None


def _exchange(peer, sock, link, session: int | None = None) -> None:
    """Receive (up to 16 messages at a time) and send on ``sock`` until ``peer`` is stopped,
    then send what is still queued (a last zero twist); WireFault ends it. While a message is
    slow to arrive, what is queued is still sent (a stop command is not held up by a stall)."""

    def idle():
        _send_pending(peer, sock, session)
        if peer.communication_thread_stop_requested:
            raise WireFault("closed", "the link was closed while a message was arriving")

    while not peer.communication_thread_stop_requested:
        for _ in range(16):
            msg = read_message(sock, link.stall_timeout, progress=link._progress, idle=idle,
                               bad_crc=link._bad_crc)
            if msg is None:
                break
            peer.incoming_messages[msg.device_name] = msg
        _send_pending(peer, sock, session)
    _send_pending(peer, sock, session)


def _guarded(link, where: str, work) -> None:
    """Run ``work()``; a WireFault or a bug of ours ends the link's session with one line."""
    try:
        work()
    except WireFault as f:
        link._end_session(f.kind, str(f))
    except Exception as exc:  # a bug of ours: one line, the connection ends
        link._end_session("error", f"internal error in the {where} thread: {type(exc).__name__}: {exc}")


_CLASSES: dict = {}


def _peer_classes():
    """(client class, server class): pyigtl's, reading with :func:`_exchange`."""
    if _CLASSES:
        return _CLASSES["client"], _CLASSES["server"]
    import socketserver

    pyigtl = _pyigtl()

    class Client(pyigtl.OpenIGTLinkClient):
        """Connects once to one of ``addrs`` (getaddrinfo's), never reconnects."""

        def __init__(self, addrs, host, port, link):
            super().__init__(host=host, port=port, start_now=False)
            self._addrs, self._link, self.last_error = addrs, link, None

        def _connect(self):
            for family, kind, proto, _, addr in self._addrs:
                sock = socket.socket(family, kind, proto)
                sock.settimeout(1.0)
                try:
                    sock.connect(addr)
                    sock.settimeout(0.01)
                    return sock
                except OSError as exc:
                    self.last_error = exc.strerror or str(exc)
                    sock.close()
            return None

        def _session(self):
            while not self.communication_thread_stop_requested:
                self.socket = self._connect()
                if self.socket is not None:
                    break
                time.sleep(0.05)
            if self.socket is not None:
                _nodelay(self.socket)
                self._link._begin_session(self.socket.getpeername()[:2])
                self._connected = True
                _exchange(self, self.socket, self._link)

        def _client_thread_function(self):
            try:
                _guarded(self._link, "client", self._session)
            finally:
                self._connected = False
                if self.socket is not None:
                    self.socket.close()
                self.communication_thread_stopped = True

    class Handler(socketserver.BaseRequestHandler):
        def handle(self):
            srv, sock = self.server, self.request
            link = srv._link
            sock.settimeout(0.01)
            session = link._begin_session(self.client_address[:2])
            srv._connected = True

            def work():
                _exchange(srv, sock, link, session)
                link._end_session("closed", "the server stopped")

            try:
                _guarded(link, "server", work)
            finally:
                srv._connected = False

    class Server(pyigtl.OpenIGTLinkServer):
        """Binds ``bind_host``:``port``; one connection at a time, each a session of ``link``."""

        def __init__(self, port, bind_host, link):
            self._bind_host, self._link = bind_host, link
            super().__init__(port=port, local_server=True, start_now=False)
            self.RequestHandlerClass = Handler
            self.host = bind_host

        def server_bind(self):
            self.server_address = (self._bind_host, self.server_address[1])
            super().server_bind()

        def start(self):  # no "client not connected" printing thread
            threading.Thread(target=self.serve_forever, daemon=True, name="igtl-server").start()

        def handle_error(self, request, client_address):  # socketserver would print a traceback
            log.error("OpenIGTLink server: error with client %s", client_address)

    _CLASSES.update(client=Client, server=Server)
    return Client, Server


def _iface_address(name: str) -> str:
    """The IPv4 address of network interface ``name`` (Linux), or ``name`` itself elsewhere
    (an address, pyigtl's rule); IGTLError naming the interfaces when there is none."""
    import sys

    if not sys.platform.startswith("linux"):
        return name
    import fcntl
    import struct

    names = [n for _, n in socket.if_nameindex()]
    if name not in names:
        raise IGTLError(f"--iface {name!r}: no such network interface (this machine has {', '.join(names)})")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as soc:
        try:
            got = fcntl.ioctl(soc.fileno(), 0x8915, struct.pack("256s", name.encode()[:15]))  # SIOCGIFADDR
        except OSError as exc:
            raise IGTLError(f"--iface {name!r}: the interface has no IPv4 address ({exc.strerror})") from None
    return socket.inet_ntoa(got[20:24])


def _nodelay(sock) -> None:
    """Disable Nagle's algorithm: a TRANSFORM followed by an IMAGE otherwise waits for the
    peer's delayed ACK (measured: 53 ms instead of 6 ms per frame on 127.0.0.1)."""
    try:
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    except OSError as exc:
        log.debug("OpenIGTLink: cannot set TCP_NODELAY (%s)", exc)


