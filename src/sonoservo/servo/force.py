"""Contact, force sensing and the hybrid force/vision law (docs/MODEL.md §8; paper eq. 32–35).

Wrenches
--------
A wrench ``H = (f, τ)`` is a 6-vector in N and N·m, expressed in a frame and taken about
that frame's origin. Sign convention throughout this module: **H is the wrench the probe
exerts on its environment** — on the tissue at the contact point, or on the force
sensor. Pressing the probe into the tissue along +y_p therefore gives ``H_y > 0``, and the
desired contact wrench of the paper is ``H* = (0, 1 N, 0, 0, 0, 0)`` (3 N ex vivo).

Frames: ``F_s`` the force/torque sensor (between end effector and probe), ``F_p`` the
probe (docs/MODEL.md §1), ``F_pc`` the contact frame — origin at the contact point, axes of F_p
(paper Fig. 11b). The world has z up; gravity is ``g = (0, 0, −9.81) m/s²`` by default.

Force–twist transform (eq. 33): for a pose ``T_a_b = (R, t)``,
``aF_b = [[R, 0], [[t]× R, R]]`` maps a wrench about b's origin in b's axes to one about
a's origin in a's axes (it is ``adjoint(T_b_a)ᵀ``, so power ``H·ξ`` is frame independent).

In static equilibrium the sensor carries the probe's weight plus the contact wrench:
``sH_s = sF_g gH_g + sF_pc pcH_pc`` (the probe's inertia is neglected), and eq. 32 inverts
this: ``pcH_pc = pcF_s (sH_s − sF_g gH_g)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sonoservo import se3

__all__ = [
    "GRAVITY",
    "force_transform",
    "contact_frame",
    "transducer_face",
    "ContactModel",
    "gravity_wrench",
    "ForceTorqueSensor",
    "gravity_compensate",
    "contact_wrench",
    "force_control_velocity",
    "SELECT_Y",
    "fuse",
    "roi_shift_pixels",
]

GRAVITY = np.array([0.0, 0.0, -9.81])  # m/s², world frame (z up)

SELECT_Y = np.diag([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # M_s of eq. 35: y translation to force


def _vec(x, n, name) -> np.ndarray:
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be {n} finite values, got {x!r}")
    return a


def _rot(R, name="R") -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.shape == (4, 4):
        R = R[:3, :3]
    if R.shape != (3, 3):
        raise ValueError(f"{name} must be a 3×3 rotation or a 4×4 pose, got shape {R.shape}")
    return R


def force_transform(T_a_b) -> np.ndarray:
    """Force–twist transform ``aF_b`` (6×6) of eq. 33 for the pose ``T_a_b``: ``H_a = aF_b H_b``."""
    T = np.asarray(T_a_b, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T_a_b must be a 4×4 pose, got shape {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    F = np.zeros((6, 6))
    F[:3, :3] = R
    F[3:, :3] = se3.skew(t) @ R
    F[3:, 3:] = R
    return F


def contact_frame(tip_p) -> np.ndarray:
    """``T_p_pc``: the contact frame, at the probe-frame point ``tip_p`` (m), axes of F_p."""
    T = np.eye(4)
    T[:3, 3] = _vec(tip_p, 3, "tip_p")
    return T


def transducer_face(probe) -> np.ndarray:
    """Probe-frame point (m) at the centre of the transducer face: the first image row,
    ``(0, −v0·s_y, 0)``, for a probe with ``v0`` and ``pixel_size`` (probes.Probe2D)."""
    return np.array([0.0, -probe.v0 * probe.pixel_size[1], 0.0])


@dataclass
class ContactModel:
    """A friction-free tissue surface: a plane with a spring–damper normal contact.

    Parameters
    ----------
    point : (3,) a point of the surface, world frame, m.
    normal : (3,) outward surface normal (out of the tissue, towards the probe), world.
    stiffness : k, N/m (abdominal phantom about 200–2000 N/m).
    damping : c, N·s/m.
    tip_p : (3,) the probe's contact point in F_p, m (the transducer face: see
        :func:`transducer_face`; the probe frame's origin is the image centre).

    The penetration is ``δ = n·(point − p_tip)`` (m, > 0 inside the tissue); the normal
    force magnitude is ``max(0, k δ + c δ̇)`` while δ > 0, zero otherwise (no adhesion).
    The probe pushes the tissue along −n.
    """

    point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    stiffness: float = 1000.0
    damping: float = 2.0
    tip_p: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.point = _vec(self.point, 3, "point")
        n = _vec(self.normal, 3, "normal")
        nn = np.linalg.norm(n)
        if nn < 1e-12:
            raise ValueError(f"normal must be a non-zero vector, got {self.normal!r}")
        self.normal = n / nn
        if not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise ValueError(f"stiffness must be > 0 N/m, got {self.stiffness}")
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"damping must be ≥ 0 N·s/m, got {self.damping}")
        self.tip_p = _vec(self.tip_p, 3, "tip_p")

    def tip_world(self, T_world_p) -> np.ndarray:
        """World position (m) of the probe's contact point."""
        T = np.asarray(T_world_p, dtype=float)
        return T[:3, :3] @ self.tip_p + T[:3, 3]

    def penetration(self, T_world_p) -> float:
        """Signed penetration δ (m): > 0 when the tip is inside the tissue."""
        return float(self.normal @ (self.point - self.tip_world(T_world_p)))

    def force_magnitude(self, T_world_p, v_probe=None) -> float:
        """Normal contact force (N, ≥ 0) for the pose and probe twist (F_p, m/s, rad/s)."""
        delta = self.penetration(T_world_p)
        if delta <= 0:
            return 0.0
        ddelta = 0.0
        if v_probe is not None:
            v = _vec(v_probe, 6, "v_probe")
            R = np.asarray(T_world_p, dtype=float)[:3, :3]
            tip_vel = R @ (v[:3] + np.cross(v[3:], self.tip_p))
            ddelta = -float(self.normal @ tip_vel)
        return max(0.0, self.stiffness * delta + self.damping * ddelta)

    def wrench(self, T_world_p, v_probe=None) -> np.ndarray:
        """Contact wrench ``pcH_pc`` (6,): the probe's push on the tissue, in F_pc (N, N·m).

        Friction-free point contact: a pure force ``−f n`` (world), no torque about the
        contact point. For a probe normal to the surface (y_p = −n) this is (0, f, 0, 0, 0, 0).
        """
        f = self.force_magnitude(T_world_p, v_probe)
        R = np.asarray(T_world_p, dtype=float)[:3, :3]
        H = np.zeros(6)
        H[:3] = R.T @ (-f * self.normal)
        return H


def gravity_wrench(R_world_s, mass: float, com_s, g_world=GRAVITY) -> np.ndarray:
    """The probe's weight as seen by the sensor, ``sF_g gH_g`` (6,), N and N·m in F_s.

    ``R_world_s``: sensor orientation in the world (3×3, or a 4×4 pose); ``mass`` kg;
    ``com_s``: probe centre of mass in F_s, m; ``g_world``: gravity, m/s².
    """
    R = _rot(R_world_s, "R_world_s")
    if not (np.isfinite(mass) and mass >= 0):
        raise ValueError(f"mass must be ≥ 0 kg, got {mass}")
    c = _vec(com_s, 3, "com_s")
    f = R.T @ (mass * _vec(g_world, 3, "g_world"))
    return np.concatenate([f, np.cross(c, f)])


class ForceTorqueSensor:
    """A 6-axis force/torque sensor between end effector and probe.

    ``measure`` returns ``sH_s``: the probe's gravity wrench for the current orientation,
    plus the contact wrench carried through the probe (if any), plus a constant bias and
    Gaussian noise (independent per axis).

    Parameters
    ----------
    mass : probe mass m_p, kg.
    com_s : (3,) probe centre of mass in F_s, m.
    force_noise, torque_noise : noise standard deviations, N and N·m.
    bias : (6,) constant offset (N, N·m), default zero.
    g_world : gravity vector in the world, m/s².
    seed : seed of the noise generator (or a numpy Generator).
    """

    def __init__(self, mass: float = 0.3, com_s=(0.0, 0.0, 0.05), force_noise: float = 0.03,
                 torque_noise: float = 0.002, bias=None, g_world=GRAVITY, seed=None):
        if not (np.isfinite(mass) and mass >= 0):
            raise ValueError(f"mass must be ≥ 0 kg, got {mass}")
        if force_noise < 0 or torque_noise < 0:
            raise ValueError(f"noise levels must be ≥ 0, got {force_noise} N, {torque_noise} N·m")
        self.mass = float(mass)
        self.com_s = _vec(com_s, 3, "com_s")
        self.force_noise = float(force_noise)
        self.torque_noise = float(torque_noise)
        self.bias = np.zeros(6) if bias is None else _vec(bias, 6, "bias")
        self.g_world = _vec(g_world, 3, "g_world")
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    def gravity_wrench(self, R_world_s) -> np.ndarray:
        """Noise-free gravity wrench of the probe in F_s (6,)."""
        return gravity_wrench(R_world_s, self.mass, self.com_s, self.g_world)

    def measure(self, R_world_s, H_pc=None, T_s_pc=None) -> np.ndarray:
        """Measured wrench ``sH_s`` (6,), N and N·m in F_s.

        ``H_pc``: contact wrench in F_pc (from :meth:`ContactModel.wrench`); ``T_s_pc``: pose
        of F_pc in F_s (required with ``H_pc``).
        """
        H = self.gravity_wrench(R_world_s) + self.bias
        if H_pc is not None:
            if T_s_pc is None:
                raise ValueError("T_s_pc (pose of the contact frame in the sensor frame) is "
                                 "required with H_pc")
            H = H + force_transform(T_s_pc) @ _vec(H_pc, 6, "H_pc")
        noise = np.concatenate([self.rng.normal(0.0, self.force_noise, 3),
                                self.rng.normal(0.0, self.torque_noise, 3)])
        return H + noise


def gravity_compensate(H_s, R_world_s, mass: float, com_s, g_world=GRAVITY) -> np.ndarray:
    """``sH_s − sF_g gH_g``: the sensor wrench without the probe's weight (6,), F_s."""
    return _vec(H_s, 6, "H_s") - gravity_wrench(R_world_s, mass, com_s, g_world)


def contact_wrench(H_s, T_s_pc, R_world_s, mass: float, com_s, g_world=GRAVITY) -> np.ndarray:
    """Eq. 32: ``pcH_pc = pcF_s (sH_s − sF_g gH_g)``, the contact wrench in F_pc (6,).

    ``T_s_pc``: pose of the contact frame in the sensor frame (``sMp · contact_frame(tip_p)``);
    the other arguments as in :func:`gravity_compensate`.
    """
    T = np.asarray(T_s_pc, dtype=float)
    return force_transform(se3.inv(T)) @ gravity_compensate(H_s, R_world_s, mass, com_s, g_world)


def force_control_velocity(H, H_star, gain: float, k_hat: float) -> np.ndarray:
    """Eq. 34, proportional force control along y_p: ``v_f,y = −(λ_f / k̂)(H_y − H*_y)``.

    Parameters
    ----------
    H : (6,) measured contact wrench in F_pc (N, N·m), or the scalar force along y_p.
    H_star : (6,) desired wrench, or the scalar desired force along y_p (N): 1 N on the
        phantom, 3 N ex vivo.
    gain : λ_f, 1/s.
    k_hat : estimated contact stiffness, N/m.

    Returns a twist (6,) in F_p (m/s) with only the y translation non-zero: a contact force
    below the set point moves the probe forward along +y_p (into the tissue). In discrete
    time with period dt against a stiffness k the force error shrinks by
    ``1 − λ_f·dt·k/k̂`` per period: monotone for λ_f·dt·k/k̂ < 1.
    """
    if not (np.isfinite(k_hat) and k_hat > 0):
        raise ValueError(f"k_hat must be > 0 N/m, got {k_hat}")
    if not (np.isfinite(gain) and gain >= 0):
        raise ValueError(f"gain must be ≥ 0 1/s, got {gain}")
    hy = float(H) if np.ndim(H) == 0 else float(_vec(H, 6, "H")[1])
    hy_star = float(H_star) if np.ndim(H_star) == 0 else float(_vec(H_star, 6, "H_star")[1])
    v = np.zeros(6)
    v[1] = -gain / k_hat * (hy - hy_star)
    return v


def fuse(v_f, v_p, Ms=SELECT_Y) -> np.ndarray:
    """Eq. 35: ``v = M_s v_f + (I6 − M_s) v_p`` (6,), both twists in F_p."""
    M = np.asarray(Ms, dtype=float)
    if M.shape != (6, 6):
        raise ValueError(f"Ms must be a 6×6 selection matrix, got shape {M.shape}")
    return M @ _vec(v_f, 6, "v_f") + (np.eye(6) - M) @ _vec(v_p, 6, "v_p")


def roi_shift_pixels(y_displacement_m: float, pixel_size_y: float) -> int:
    """Rows to add to the ROI's row index ``v`` after the probe moved ``Δy`` along y_p.

    When the probe advances by +Δy along y_p (deeper), a fixed anatomical point's probe
    coordinate y decreases by Δy, so it moves *up* the image by Δy/s_y rows: the ROI must
    follow it, ``ROI.v ← ROI.v + roi_shift_pixels(Δy, s_y)`` with the result
    ``−round(Δy / s_y)`` (negative = up). Use the probe's y displacement since the ROI
    was set (e.g. accumulated ``v_y·dt`` of the force-controlled motion).
    """
    if not (np.isfinite(pixel_size_y) and pixel_size_y > 0):
        raise ValueError(f"pixel_size_y must be > 0 m, got {pixel_size_y}")
    if not np.isfinite(y_displacement_m):
        raise ValueError(f"y_displacement_m must be finite, got {y_displacement_m}")
    return -int(np.round(y_displacement_m / pixel_size_y))
