"""Robot adapters' common ground: the :class:`RobotInterface` every adapter implements, its
errors, and the pure frame conversions and speed clamp they share (SI units throughout; the
command contract is in :mod:`sonoservo.bridges.robots`).

Frame conversions (the probe mounted at ``T_tool_probe`` on the robot's tool/flange frame):
``ξ_tool = Ad(T_tool_probe) ξ_probe`` (body twists) and ``(υ_b, ω_b) = (R υ, R ω)`` with R the
orientation of the moving frame in the base. A wrench measured at the tool point in base
axes becomes, at the probe origin in probe axes, ``f_p = Rᵀ f``, ``τ_p = Rᵀ (τ + (p_tool − p_probe) × f)``.

A :class:`RobotInterface` is also a :class:`~sonoservo.sim.carriers.ProbeCarrier`
(``pose()``, ``step(v, dt)``), the protocol of the simulated carriers.
"""

from __future__ import annotations

import abc

import numpy as np

from sonoservo import se3
from sonoservo.servo.laws import saturate

__all__ = [
    "RobotInterface",
    "RobotError",
    "twist_probe_to_base",
    "twist_base_to_probe",
    "twist_probe_to_tool",
    "twist_tool_to_probe",
    "wrench_to_probe",
    "clamp_twist",
]


class RobotError(RuntimeError):
    """A robot that cannot be reached or used; the message says which and why."""


# ---------------------------------------------------------------------------------------
# frame conversions (pure, tested on their own)
# ---------------------------------------------------------------------------------------
def _twist(v, name="twist") -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (6,):
        raise ValueError(f"{name} must have 6 components (υx, υy, υz, ωx, ωy, ωz), got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite components: {a}")
    return a


def _pose(T, name="pose") -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{name} must be a finite 4×4 homogeneous matrix, got shape {T.shape}")
    return T


def twist_probe_to_base(T_base_probe, v_probe) -> np.ndarray:
    """Body twist in F_p → the same motion in base axes: (R υ, R ω)."""
    R = _pose(T_base_probe, "T_base_probe")[:3, :3]
    v = _twist(v_probe)
    return np.concatenate([R @ v[:3], R @ v[3:]])


def twist_base_to_probe(T_base_probe, v_base) -> np.ndarray:
    """Inverse of :func:`twist_probe_to_base`: (Rᵀ υ_b, Rᵀ ω_b)."""
    R = _pose(T_base_probe, "T_base_probe")[:3, :3]
    v = _twist(v_base)
    return np.concatenate([R.T @ v[:3], R.T @ v[3:]])


def twist_probe_to_tool(T_tool_probe, v_probe) -> np.ndarray:
    """Body twist of the probe → body twist of the tool carrying it: Ad(T_tool_probe) ξ_p."""
    return se3.adjoint(_pose(T_tool_probe, "T_tool_probe")) @ _twist(v_probe)


def twist_tool_to_probe(T_tool_probe, v_tool) -> np.ndarray:
    """Inverse of :func:`twist_probe_to_tool`."""
    return se3.adjoint(se3.inv(_pose(T_tool_probe, "T_tool_probe"))) @ _twist(v_tool)


def wrench_to_probe(T_base_probe, p_base_point, w_base) -> np.ndarray:
    """A wrench (f, τ) in base axes, τ taken about ``p_base_point`` → (f, τ) in probe axes
    about the probe origin."""
    T = _pose(T_base_probe, "T_base_probe")
    w = _twist(w_base, "wrench")
    f, tau = w[:3], w[3:]
    tau_p = tau + np.cross(np.asarray(p_base_point, float) - T[:3, 3], f)
    R = T[:3, :3]
    return np.concatenate([R.T @ f, R.T @ tau_p])


def clamp_twist(v, max_linear: float | None = None, max_angular: float | None = None) -> np.ndarray:
    """Scale the whole twist down (keeping its direction) so |υ| ≤ max_linear (m/s) and
    |ω| ≤ max_angular (rad/s); None disables a limit. A new array: the twist of
    :func:`sonoservo.servo.laws.saturate` (one common factor) with the limits checked here."""
    v = _twist(v)
    inf = float("inf")
    out, _ = saturate(v, inf if max_linear is None else max_linear, inf if max_angular is None else max_angular)
    return out * 1.0


# ---------------------------------------------------------------------------------------
# the interface
# ---------------------------------------------------------------------------------------
class RobotInterface(abc.ABC):
    """What the servo loop needs from a robot (SI units; see the module docstring)."""

    name = "robot"

    @abc.abstractmethod
    def send_twist(self, v, frame: str = "probe", dt: float | None = None) -> None:
        """Command the probe twist ``v`` (6,) m/s, rad/s in ``frame`` ("probe" or "base")."""

    @abc.abstractmethod
    def pose(self) -> np.ndarray:
        """T_base_probe (4×4, m)."""

    def wrench(self) -> np.ndarray | None:
        """(f, τ) (6,) N, N·m on the probe in F_p at its origin, or None (no sensor)."""
        return None

    @abc.abstractmethod
    def stop(self) -> None:
        """Command zero velocity."""

    def close(self) -> None:
        """Stop and release the connection (idempotent)."""
        if getattr(self, "_closed", False):
            return
        try:
            self.stop()
        finally:
            self._closed = True
            self._release()

    def _release(self) -> None:
        """Free what the adapter holds (connections, threads) after the final stop."""

    def step(self, v_probe, dt: float) -> np.ndarray:
        """Apply the probe-frame twist ``v_probe`` (6,) m/s, rad/s for ``dt`` s and return the
        new pose T_base_probe (4×4, m): ``send_twist(v_probe, "probe", dt=dt)`` then
        :meth:`pose`. The :class:`~sonoservo.sim.carriers.ProbeCarrier` protocol, and the call
        the safety supervisor makes. A real robot keeps moving after the command, so the pose
        returned is the one measured right after sending it."""
        self.send_twist(v_probe, "probe", dt=dt)
        return self.pose()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @staticmethod
    def _frame(frame: str) -> str:
        if frame not in ("probe", "base"):
            raise ValueError(f"frame must be 'probe' or 'base', got {frame!r}")
        return frame


def _limits(max_linear, max_angular):
    for nm, x in (("max_linear", max_linear), ("max_angular", max_angular)):
        if x is not None and (not np.isfinite(x) or x <= 0):
            raise ValueError(f"{nm} must be > 0 or None, got {x!r}")
    return max_linear, max_angular

