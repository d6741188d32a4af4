"""The OpenIGTLink wire format of the bridge: device names, metres ↔ millimetres at the wire,
the JSON of ``ProbeVelocity`` commands and ``ProbeWrench`` messages, and the decoding of a
received command into a :class:`Command` (the protocol is described in
:mod:`sonoservo.bridges.igtl`). Pure functions: ``pyigtl`` is imported only by
:func:`_pyigtl`, when a connection needs it.
"""

from __future__ import annotations

import json
import math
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
]

DEFAULT_PORT = 18944
IMAGE_NAME = "Image"
POSE_NAME = "ProbeToReference"
VELOCITY_NAME = "ProbeVelocity"
TARGET_NAME = "TargetToReference"
WRENCH_NAME = "ProbeWrench"
_TIME_TOL = 1e-6  # s: two messages sent with the same timestamp decode equal to ~1 ns
_RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


class IGTLError(RuntimeError):
    """An OpenIGTLink connection problem; the message names the peer and what failed."""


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
