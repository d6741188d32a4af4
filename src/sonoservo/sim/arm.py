"""A 6-dof serial arm from Denavit–Hartenberg parameters, and the probe-velocity → joint
velocity mapping of eq. 36 (docs/MODEL.md §8).

Frames and conventions
----------------------
- ``F_b`` robot base (ViSP's "fix" frame ``f``), ``F_e`` end effector (flange),
  ``F_p`` probe (docs/MODEL.md §1). ``eMp`` is the pose of the probe in the end-effector frame.
- Twists are ``(v, ω)`` in m/s and rad/s. ``jacobian(q)`` is ViSP's ``eJe``: the twist
  of the end effector *expressed in F_e* (v = velocity of the F_e origin), so that
  ``T_b_e(q + q̇ dt) ≈ T_b_e(q) · exp(dt · eJe q̇)``. ``jacobian_base(q)`` is ``fJe``: the
  same motion expressed in F_b (v = velocity of the F_e origin, in base axes).
- DH: each link is ``(theta_offset, d, a, alpha)``; joint i contributes
  ``θ_i = q_i + theta_offset_i``.
  *standard* DH (Denavit–Hartenberg 1955, as in Spong / Corke's ``DHRobot``):
  ``A_i = Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)``, joint i turns about z_{i−1};
  *modified* DH (Craig): ``A_i = Rx(α_{i−1}) · Tx(a_{i−1}) · Rz(θ_i) · Tz(d_i)``,
  joint i turns about z_i (the row of link i then holds α_{i−1}, a_{i−1}).

Adept Viper s850 (``viper850()``)
---------------------------------
Lengths from ViSP's ``vpViper`` / ``vpViper850`` (a1 = 0.075, d1 = 0.335, a2 = 0.365,
a3 = 0.090, d4 = 0.405, d6 = 0.080 m; vpViper850 adds 0.1016 m to d6 for its tool
changer). ViSP writes the forward model in closed form; the *standard* DH table below
reproduces that closed form exactly (checked in the tests at random q), so q here is
ViSP's joint vector:

====  ============  ======  ======  =======
 i    theta_offset   d (m)   a (m)   alpha
====  ============  ======  ======  =======
 1        0          0.335   0.075   −π/2
 2        0          0       0.365    0
 3        π          0       0.090   −π/2
 4        0          0.405   0        π/2
 5        0          0       0       −π/2
 6        π          d6      0        0
====  ============  ======  ======  =======

At q = 0 the upper arm is horizontal (along x_b), the forearm vertical and the flange
points up: T_b_e = [I, (0.350, 0, 0.820)]. Wrist singularity at q5 = 0 (axes 4 and 6
aligned). Software joint limits (ViSP vpViper850, degrees): q1 ±170, q2 [−190, 45],
q3 [−29, 256], q4 ±190, q5 ±120, q6 ±360. Joint speed limits (Adept Viper s850
datasheet, deg/s): 250, 250, 250, 375, 375, 600.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sonoservo import se3

__all__ = [
    "DHLink",
    "SerialArm",
    "viper850",
    "VIPER850_READY_Q",
    "probe_mount",
    "JointVelocityInfo",
    "joint_velocity",
    "inverse_kinematics",
    "ArmRobot",
]

# A "ready" configuration of the Viper s850: flange pointing straight down
# (q2 + q3 + q5 = π with q4 = 0), about 0.81 m in front of the base and 0.26 m above it,
# away from the wrist singularity (q5 = 60°) and the joint limits.
VIPER850_READY_Q = np.deg2rad([0.0, -20.0, 140.0, 0.0, 60.0, 0.0])


@dataclass(frozen=True)
class DHLink:
    """One revolute link: ``θ = q + theta_offset`` (rad), ``d``, ``a`` (m), ``alpha`` (rad)."""

    theta_offset: float
    d: float
    a: float
    alpha: float


def _dh_standard(theta, d, a, alpha) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def _dh_modified(theta, d, a, alpha) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st, 0.0, a],
                     [st * ca, ct * ca, -sa, -sa * d],
                     [st * sa, ct * sa, ca, ca * d],
                     [0.0, 0.0, 0.0, 1.0]])


@dataclass
class SerialArm:
    """A serial arm of revolute joints described by DH parameters.

    Parameters
    ----------
    links : sequence of DHLink (one per joint).
    qmin, qmax : (n,) joint limits, rad.
    qdot_max : (n,) joint speed limits, rad/s (default: 1 rad/s each).
    convention : "standard" or "modified" DH (see the module docstring).
    T_base : 4×4 pose of the first DH frame in the base frame (default identity).
    T_flange : 4×4 pose of the end effector in the last DH frame (default identity).
    name : label for messages.
    """

    links: tuple
    qmin: np.ndarray
    qmax: np.ndarray
    qdot_max: np.ndarray | None = None
    convention: str = "standard"
    T_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_flange: np.ndarray = field(default_factory=lambda: np.eye(4))
    name: str = "arm"

    def __post_init__(self):
        self.links = tuple(self.links)
        n = len(self.links)
        if n < 1:
            raise ValueError("links: a serial arm needs at least one link")
        if self.convention not in ("standard", "modified"):
            raise ValueError(f"convention must be 'standard' or 'modified', got {self.convention!r}")
        self.qmin = np.asarray(self.qmin, dtype=float).reshape(-1)
        self.qmax = np.asarray(self.qmax, dtype=float).reshape(-1)
        if self.qmin.shape != (n,) or self.qmax.shape != (n,):
            raise ValueError(f"qmin/qmax must have {n} values, got {self.qmin.shape}, {self.qmax.shape}")
        if np.any(self.qmin >= self.qmax):
            raise ValueError(f"qmin must be < qmax for every joint, got qmin={self.qmin}, qmax={self.qmax}")
        if self.qdot_max is None:
            self.qdot_max = np.ones(n)
        self.qdot_max = np.asarray(self.qdot_max, dtype=float).reshape(-1)
        if self.qdot_max.shape != (n,) or np.any(self.qdot_max <= 0):
            raise ValueError(f"qdot_max must be {n} positive values (rad/s), got {self.qdot_max}")
        self.T_base = np.asarray(self.T_base, dtype=float)
        self.T_flange = np.asarray(self.T_flange, dtype=float)
        self._p = np.array([[lk.theta_offset, lk.d, lk.a, lk.alpha] for lk in self.links], dtype=float)

    @property
    def n(self) -> int:
        """Number of joints."""
        return len(self.links)

    def _check_q(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (self.n,):
            raise ValueError(f"q must have {self.n} joint values (rad), got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"q has non-finite values: {q}")
        return q

    def _joint_frames(self, q):
        """Poses (in F_b) of each joint's rotation frame (its z is the joint axis), and T_b_e."""
        q = self._check_q(q)
        T = self.T_base.copy()
        axes = np.empty((self.n, 4, 4))
        A = _dh_standard if self.convention == "standard" else _dh_modified
        for i, (off, d, a, al) in enumerate(self._p):
            if self.convention == "standard":
                axes[i] = T          # joint i turns about z_{i-1}
                T = T @ A(q[i] + off, d, a, al)
            else:
                T = T @ A(q[i] + off, d, a, al)
                axes[i] = T          # joint i turns about z_i
        return axes, T @ self.T_flange

    def fkine(self, q) -> np.ndarray:
        """Forward kinematics: ``T_b_e`` (4×4), the end-effector pose in the base frame."""
        return self._joint_frames(q)[1]

    def jacobian_base(self, q) -> np.ndarray:
        """Geometric Jacobian ``fJe`` (6×n): ``(v_e, ω)`` in base axes, v_e = velocity of the F_e origin."""
        axes, T = self._joint_frames(q)
        z = axes[:, :3, 2]
        p = axes[:, :3, 3]
        J = np.empty((6, self.n))
        J[:3] = np.cross(z, T[:3, 3] - p).T
        J[3:] = z.T
        return J

    def jacobian(self, q) -> np.ndarray:
        """Jacobian ``eJe`` (6×n): end-effector twist expressed in the end-effector frame (ViSP's eJe)."""
        axes, T = self._joint_frames(q)
        z = axes[:, :3, 2]
        p = axes[:, :3, 3]
        R = T[:3, :3]
        J = np.empty((6, self.n))
        J[:3] = R.T @ np.cross(z, T[:3, 3] - p).T
        J[3:] = R.T @ z.T
        return J

    def manipulability(self, q) -> float:
        """Yoshikawa manipulability ``sqrt(det(J Jᵀ))`` (product of the singular values of eJe)."""
        return float(np.prod(np.linalg.svd(self.jacobian(q), compute_uv=False)))

    def within_limits(self, q, margin: float = 0.0) -> bool:
        """True if every joint lies in ``[qmin + margin, qmax − margin]`` (rad)."""
        q = self._check_q(q)
        return bool(np.all(q >= self.qmin + margin) and np.all(q <= self.qmax - margin))

    def limit_violations(self, q, margin: float = 0.0) -> list[str]:
        """Human-readable list of the joints outside their limits (degrees)."""
        q = self._check_q(q)
        out = []
        for i in range(self.n):
            if not (self.qmin[i] + margin <= q[i] <= self.qmax[i] - margin):
                out.append(f"q{i + 1} = {np.rad2deg(q[i]):.2f}° outside "
                           f"[{np.rad2deg(self.qmin[i]):.1f}°, {np.rad2deg(self.qmax[i]):.1f}°]")
        return out


def viper850(d6: float = 0.080) -> SerialArm:
    """The Adept Viper s850 (the paper's arm) as a standard-DH :class:`SerialArm`.

    ``d6`` (m) is the wrist-centre-to-flange distance: 0.080 for the bare flange
    (ViSP vpViper), 0.1816 with ViSP's vpViper850 tool changer. Table, limits and sources
    in the module docstring.
    """
    P = np.pi
    links = (
        DHLink(0.0, 0.335, 0.075, -P / 2),
        DHLink(0.0, 0.0, 0.365, 0.0),
        DHLink(P, 0.0, 0.090, -P / 2),
        DHLink(0.0, 0.405, 0.0, P / 2),
        DHLink(0.0, 0.0, 0.0, -P / 2),
        DHLink(P, float(d6), 0.0, 0.0),
    )
    qmin = np.deg2rad([-170.0, -190.0, -29.0, -190.0, -120.0, -360.0])
    qmax = np.deg2rad([170.0, 45.0, 256.0, 190.0, 120.0, 360.0])
    qdot_max = np.deg2rad([250.0, 250.0, 250.0, 375.0, 375.0, 600.0])
    return SerialArm(links, qmin, qmax, qdot_max, convention="standard", name="Adept Viper s850")


def probe_mount(distance: float = 0.20) -> np.ndarray:
    """``eMp`` of a probe held along the tool axis, its beam pointing away from the flange.

    y_p = z_e (depth along the tool axis), x_p = x_e, z_p = −y_e; the probe origin (image
    centre) lies ``distance`` m along z_e (force sensor + probe body + half the image depth).
    """
    T = np.eye(4)
    T[:3, 0] = (1.0, 0.0, 0.0)
    T[:3, 1] = (0.0, 0.0, 1.0)
    T[:3, 2] = (0.0, -1.0, 0.0)
    T[2, 3] = float(distance)
    return T


@dataclass
class JointVelocityInfo:
    """What :func:`joint_velocity` did: smallest singular value of eJe, damping λ used,
    the uniform speed-saturation factor (1 = none) and the joints held at a limit."""

    sigma_min: float
    damping: float
    speed_scale: float
    limited_joints: tuple[int, ...]
    qdot_unlimited: np.ndarray


def joint_velocity(arm: SerialArm, q, v_probe, eMp=None, damping: float = 0.04,
                   sigma_threshold: float = 0.04, dt: float | None = None,
                   joint_margin: float = 0.0, qdot_max=None, return_info: bool = False):
    """Joint velocity realising a probe twist (eq. 36): ``q̇ = eJe(q)⁻¹ · eW_p · v_p``.

    Parameters
    ----------
    arm : SerialArm
    q : (n,) joint positions, rad.
    v_probe : (6,) probe twist (v, ω) in F_p, m/s and rad/s.
    eMp : 4×4 pose of the probe in the end-effector frame (default identity);
        ``eW_p = se3.adjoint(eMp)``.
    damping : λ_max of the damped least squares inverse, in the units of eJe's
        singular values (m or 1). With σ_min the smallest singular value of eJe,
        λ² = λ_max² (1 − (σ_min/sigma_threshold)²) when σ_min < sigma_threshold and 0
        otherwise, and ``q̇ = V diag(σ/(σ² + λ²)) Uᵀ v_e``: the exact inverse away from
        singularities, bounded (|q̇| ≤ |v_e| / (2λ_max)) at them.
    sigma_threshold : σ_min below which damping is applied.
    dt : control period (s). When given, a joint that would pass ``qmin + joint_margin``
        or ``qmax − joint_margin`` within dt is slowed to reach it exactly (zero motion
        towards the limit once there); motion away from a limit is always allowed.
    joint_margin : rad kept between the joints and their limits.
    qdot_max : (n,) speed limits, rad/s (default ``arm.qdot_max``). If any joint exceeds
        its limit the whole q̇ is scaled down uniformly (the direction is kept).
    return_info : also return a :class:`JointVelocityInfo`.

    Returns
    -------
    qdot : (n,) rad/s, or ``(qdot, info)`` if ``return_info``.
    """
    q = arm._check_q(q)
    v = np.asarray(v_probe, dtype=float).reshape(-1)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError(f"v_probe must be 6 finite values (v, ω), got {v_probe!r}")
    if damping < 0 or sigma_threshold < 0:
        raise ValueError(f"damping and sigma_threshold must be ≥ 0, got {damping}, {sigma_threshold}")
    W = np.eye(6) if eMp is None else se3.adjoint(np.asarray(eMp, dtype=float))
    v_e = W @ v
    J = arm.jacobian(q)
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    s_min = float(s[-1])
    if sigma_threshold > 0 and s_min < sigma_threshold:
        lam2 = damping**2 * (1.0 - (s_min / sigma_threshold) ** 2)
    else:
        lam2 = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_s = np.where(s**2 + lam2 > 0, s / (s**2 + lam2), 0.0)
    qdot = Vt.T @ (inv_s * (U.T @ v_e))
    qdot_raw = qdot.copy()

    qd_max = arm.qdot_max if qdot_max is None else np.broadcast_to(np.asarray(qdot_max, float), (arm.n,))
    ratio = np.max(np.abs(qdot) / qd_max)
    scale = 1.0
    if ratio > 1.0:
        scale = 1.0 / ratio
        qdot = qdot * scale

    limited = []
    if dt is not None:
        if dt <= 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        hi = arm.qmax - joint_margin
        lo = arm.qmin + joint_margin
        up = np.maximum((hi - q) / dt, 0.0)    # largest admissible positive speed
        down = np.minimum((lo - q) / dt, 0.0)  # most negative admissible speed
        clipped = np.clip(qdot, down, up)
        limited = [int(i) for i in np.flatnonzero(clipped != qdot)]
        qdot = clipped
    if return_info:
        return qdot, JointVelocityInfo(s_min, float(np.sqrt(lam2)), scale, tuple(limited), qdot_raw)
    return qdot


def inverse_kinematics(arm: SerialArm, T_b_e, q0, tol: float = 1e-10, max_iter: int = 200,
                       damping: float = 1e-3):
    """Numerical inverse kinematics: q near ``q0`` with ``fkine(q) ≈ T_b_e``.

    Damped Newton iterations on the body-frame pose error ``log(fkine(q)⁻¹ T_b_e)``.
    Returns ``(q, converged)``; q is not wrapped nor checked against the limits.
    """
    T_goal = np.asarray(T_b_e, dtype=float)
    q = arm._check_q(q0).copy()
    for _ in range(max_iter):
        e = se3.log_pose(se3.inv(arm.fkine(q)) @ T_goal)
        if np.linalg.norm(e) < tol:
            return q, True
        J = arm.jacobian(q)
        dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
        q = q + dq
    e = se3.log_pose(se3.inv(arm.fkine(q)) @ T_goal)
    return q, bool(np.linalg.norm(e) < tol)


class ArmRobot:
    """A simulated arm driven by probe twists (velocity control, as a real robot's API).

    State: joint positions ``q``. ``step(v_probe, dt)`` maps the twist to q̇ with
    :func:`joint_velocity` (damped, speed-saturated, joint-limit clipped) and integrates
    ``q ← q + q̇ dt``; it returns the new probe pose ``T_world_p = T_world_b · fkine(q) · eMp``
    (``T_world_b`` defaults to identity, so by default the pose is ``T_b_p``).

    ``stop()`` commands zero velocity. ``limited_joints`` lists the joints held at a limit
    during the last step; ``events`` records (time, message) of each joint-limit hit.
    """

    def __init__(self, arm: SerialArm, q0, eMp=None, T_world_base=None, damping: float = 0.04,
                 sigma_threshold: float = 0.04, joint_margin: float = 0.0):
        self.arm = arm
        q0 = arm._check_q(q0)
        if not arm.within_limits(q0):
            raise ValueError(f"q0 outside the joint limits of {arm.name}: "
                             + "; ".join(arm.limit_violations(q0)))
        self._q = q0.copy()
        self.eMp = np.eye(4) if eMp is None else np.asarray(eMp, dtype=float)
        self.T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, float)
        self.damping = float(damping)
        self.sigma_threshold = float(sigma_threshold)
        self.joint_margin = float(joint_margin)
        self.qdot = np.zeros(arm.n)
        self.t = 0.0
        self.last_info: JointVelocityInfo | None = None
        self.limited_joints: tuple[int, ...] = ()
        self.stopped = False
        self.events: list[tuple[float, str]] = []

    @property
    def q(self) -> np.ndarray:
        """Joint positions (rad), a copy."""
        return self._q.copy()

    def pose(self) -> np.ndarray:
        """Probe pose ``T_world_p`` (4×4)."""
        return self.T_world_base @ self.arm.fkine(self._q) @ self.eMp

    def step(self, v_probe, dt: float) -> np.ndarray:
        """Apply the probe twist ``v_probe`` (F_p, m/s, rad/s) for ``dt`` s; return the new pose."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        qdot, info = joint_velocity(self.arm, self._q, v_probe, self.eMp, damping=self.damping,
                                    sigma_threshold=self.sigma_threshold, dt=dt,
                                    joint_margin=self.joint_margin, return_info=True)
        self._q = self._q + qdot * dt
        self.qdot = qdot
        self.t += dt
        self.last_info = info
        self.limited_joints = info.limited_joints
        self.stopped = False
        if info.limited_joints:
            names = ", ".join(f"q{i + 1}" for i in info.limited_joints)
            self.events.append((self.t, f"joint limit: {names} held at its limit"))
        return self.pose()

    def stop(self) -> None:
        """Command zero velocity (the arm holds its position)."""
        self.qdot = np.zeros(self.arm.n)
        self.stopped = True
