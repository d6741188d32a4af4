"""Rigid-body transforms: SE(3) poses as 4×4 homogeneous matrices, twists as (v, ω).

Conventions (docs/MODEL.md §1):

- a pose ``T_a_b`` maps points of frame *b* into frame *a*: ``p_a = T_a_b @ p_b``;
- a twist ``xi = (vx, vy, vz, wx, wy, wz)`` is in m/s and rad/s (or m and rad for a
  displacement), expressed in the moving (body) frame;
- integration over a period ``dt``: ``T <- T @ exp(dt * xi)``;
- orientations on the command line and in reports are θu vectors (axis × angle).

Everything here is small, pure and NumPy-only.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "skew",
    "rot_from_thetau",
    "thetau_from_rot",
    "exp_twist",
    "log_pose",
    "pose_from_vector",
    "vector_from_pose",
    "pose_from_mm_deg",
    "mm_deg_from_pose",
    "vector_from_mm_deg",
    "mm_deg_from_vector",
    "inv",
    "adjoint",
    "twist_transform",
    "parse_pose",
]


def skew(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[w]x`` (3×3) of a 3-vector, so that ``[w]x @ p = w × p``."""
    wx, wy, wz = np.asarray(w, dtype=float)
    return np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])


def _coefficients(th2: float) -> tuple[float, float, float]:
    """A = sin θ/θ, B = (1 − cos θ)/θ², C = (θ − sin θ)/θ³ from θ²; series below θ = 1e-4
    (exact to double precision there, where the closed forms lose digits)."""
    if th2 < 1e-8:
        return (1.0 - th2 / 6.0 * (1.0 - th2 / 20.0), 0.5 - th2 / 24.0 * (1.0 - th2 / 30.0),
                1.0 / 6.0 - th2 / 120.0 * (1.0 - th2 / 42.0))
    th = math.sqrt(th2)
    sn = math.sin(th)
    return sn / th, (1.0 - math.cos(th)) / th2, (th - sn) / (th2 * th)


def _rotation_rows(w0: float, w1: float, w2: float, A: float, B: float):
    """Rows of R = I + A[w]x + B[w]x² ([w]x² = w wᵀ − θ² I), as three 3-tuples of floats."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    bw0, bw1 = B * w0, B * w1
    return ((1.0 + bw0 * w0 - B * th2, bw0 * w1 - A * w2, bw0 * w2 + A * w1),
            (bw0 * w1 + A * w2, 1.0 + bw1 * w1 - B * th2, bw1 * w2 - A * w0),
            (bw0 * w2 - A * w1, bw1 * w2 + A * w0, 1.0 + B * w2 * w2 - B * th2))


def rot_from_thetau(tu: np.ndarray) -> np.ndarray:
    """Rotation matrix (3×3) of a θu vector (rad), by Rodrigues' formula.

    >>> np.allclose(rot_from_thetau([0, 0, np.pi / 2]) @ [1, 0, 0], [0, 1, 0])
    True
    """
    w0, w1, w2 = np.asarray(tu, dtype=float).reshape(3).tolist()
    A, B, _ = _coefficients(w0 * w0 + w1 * w1 + w2 * w2)
    return np.array(_rotation_rows(w0, w1, w2, A, B))


def thetau_from_rot(R: np.ndarray) -> np.ndarray:
    """θu vector (rad, shape (3,)) of a rotation matrix; θ in [0, π].

    >>> np.allclose(thetau_from_rot(rot_from_thetau([0.1, -0.2, 0.3])), [0.1, -0.2, 0.3])
    True
    """
    R = np.asarray(R, dtype=float)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R[:3, :3].tolist()
    c = min(max((r00 + r11 + r22 - 1.0) / 2.0, -1.0), 1.0)
    theta = math.acos(c)
    v0, v1, v2 = r21 - r12, r02 - r20, r10 - r01
    if theta < 1e-7:
        return np.array([0.5 * v0, 0.5 * v1, 0.5 * v2])
    if math.pi - theta < 1e-4:
        # near π: axis from the symmetric part
        B = (R[:3, :3] + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(B)))
        axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
        if np.dot(axis, [v0, v1, v2]) < 0:
            axis = -axis
        return theta * axis / np.linalg.norm(axis)
    f = theta / (2.0 * math.sin(theta))
    return np.array([f * v0, f * v1, f * v2])


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K + (K @ K) / 6.0
    return (
        np.eye(3)
        + (1.0 - np.cos(theta)) / theta**2 * K
        + (theta - np.sin(theta)) / theta**3 * (K @ K)
    )


def _six(x, what: str) -> np.ndarray:
    """``x`` as a float 6-vector, or ValueError naming ``what`` (a twist, a pose vector)."""
    x = np.asarray(x, dtype=float)
    if x.shape != (6,):
        raise ValueError(f"{what} has 6 components, got shape {x.shape}")
    return x


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def exp_twist(xi: np.ndarray) -> np.ndarray:
    """Exponential map of a twist displacement ``xi = (v, ω)`` (m, rad) → 4×4 pose:
    R = exp([ω]x) and t = V v with the left Jacobian V = I + B[ω]x + C[ω]x² (scalar code:
    2 µs a call, it is in every simulated period).

    >>> np.allclose(exp_twist([0.01, 0, 0, 0, 0, 0])[:3, 3], [0.01, 0, 0])
    True
    """
    v0, v1, v2, w0, w1, w2 = _six(xi, "a twist (v, w)").tolist()
    A, B, C = _coefficients(w0 * w0 + w1 * w1 + w2 * w2)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = _rotation_rows(w0, w1, w2, A, B)
    c0, c1, c2 = w1 * v2 - w2 * v1, w2 * v0 - w0 * v2, w0 * v1 - w1 * v0      # ω × v
    d0, d1, d2 = w1 * c2 - w2 * c1, w2 * c0 - w0 * c2, w0 * c1 - w1 * c0      # ω × (ω × v)
    return np.array([[r00, r01, r02, v0 + B * c0 + C * d0],
                     [r10, r11, r12, v1 + B * c1 + C * d1],
                     [r20, r21, r22, v2 + B * c2 + C * d2],
                     [0.0, 0.0, 0.0, 1.0]])


def log_pose(T: np.ndarray) -> np.ndarray:
    """Logarithm of a pose: the twist displacement (v, ω) with ``exp_twist(xi) == T``."""
    T = np.asarray(T, dtype=float)
    w = thetau_from_rot(T[:3, :3])
    v = np.linalg.solve(_left_jacobian(w), T[:3, 3])
    return np.concatenate([v, w])


def pose_from_vector(p: np.ndarray) -> np.ndarray:
    """Pose from ``(tx, ty, tz, θux, θuy, θuz)`` in m and rad (translation, then θu)."""
    p = _six(p, "a pose vector (t, θu)")
    return _pose(rot_from_thetau(p[3:]), p[:3])


def vector_from_pose(T: np.ndarray) -> np.ndarray:
    """``(tx, ty, tz, θux, θuy, θuz)`` in m and rad of a pose (inverse of pose_from_vector)."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[:3, 3], thetau_from_rot(T[:3, :3])])


def vector_from_mm_deg(p) -> np.ndarray:
    """A 6-vector in mm and degrees (pose vector or twist) → m and rad."""
    p = np.asarray(p, dtype=float)
    return np.concatenate([p[:3] * 1e-3, np.deg2rad(p[3:])])


def mm_deg_from_vector(v) -> np.ndarray:
    """A 6-vector in m and rad (pose vector or twist) → mm and degrees."""
    v = np.asarray(v, dtype=float)
    return np.concatenate([v[:3] * 1e3, np.rad2deg(v[3:])])


def pose_from_mm_deg(p) -> np.ndarray:
    """Pose from ``(tx, ty, tz)`` in mm and θu in degrees (the CLI and report units)."""
    return pose_from_vector(vector_from_mm_deg(p))


def mm_deg_from_pose(T: np.ndarray) -> np.ndarray:
    """``(tx, ty, tz)`` in mm and θu in degrees of a pose."""
    return mm_deg_from_vector(vector_from_pose(T))


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a homogeneous transform (4×4): (Rᵀ, −Rᵀt).

    >>> T = pose_from_mm_deg([10, 0, 0, 0, 0, 90])
    >>> np.allclose(inv(T) @ T, np.eye(4))
    True
    """
    (r00, r01, r02, t0), (r10, r11, r12, t1), (r20, r21, r22, t2) = np.asarray(T, dtype=float)[:3].tolist()
    return np.array([[r00, r10, r20, -(r00 * t0 + r10 * t1 + r20 * t2)],
                     [r01, r11, r21, -(r01 * t0 + r11 * t1 + r21 * t2)],
                     [r02, r12, r22, -(r02 * t0 + r12 * t1 + r22 * t2)],
                     [0.0, 0.0, 0.0, 1.0]])


def adjoint(T_a_b: np.ndarray) -> np.ndarray:
    """Twist transform (6×6) mapping a twist (v, ω) expressed in frame b to frame a.

    ``xi_a = adjoint(T_a_b) @ xi_b`` with ``[[R, [t]x R], [0, R]]`` — the ``aW_b`` of ViSP
    and of eq. 36 of the paper.
    """
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    W = np.zeros((6, 6))
    W[:3, :3] = R
    W[:3, 3:] = skew(t) @ R
    W[3:, 3:] = R
    return W


twist_transform = adjoint


#: the largest rotation angle ‖θu‖ (degrees) a pose option takes
MAX_ROTATION_DEG = 180.0


def parse_pose(text: str, name: str = "pose") -> np.ndarray:
    """Parse ``"x,y,z,rx,ry,rz"`` (translation in mm, θu rotation in degrees) into 6 floats.

    Raises ValueError naming ``name`` (the option) for anything but 6 finite numbers, and for
    a rotation angle ``θ = ‖(rx, ry, rz)‖`` over 180° (a θu vector of 360° is the identity:
    it is refused rather than wrapped).

    >>> parse_pose("1,0,0,0,0,90", "--initial-error").tolist()
    [1.0, 0.0, 0.0, 0.0, 0.0, 90.0]
    """
    form = "6 comma-separated numbers 'tx,ty,tz,rx,ry,rz' (mm, deg)"
    parts = str(text).replace(" ", "").split(",")
    if len(parts) != 6 or "" in parts:
        raise ValueError(f"{name}: expected {form}, got {text!r}")
    try:
        vals = np.array([float(p) for p in parts])
    except ValueError as exc:
        raise ValueError(f"{name}: not a number in {text!r} ({exc}); expected {form}") from None
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"{name}: non-finite value in {text!r}; expected {form}")
    theta = float(np.linalg.norm(vals[3:]))
    if theta > MAX_ROTATION_DEG:
        raise ValueError(
            f"{name}: rotation {text!r} has angle ‖(rx, ry, rz)‖ = {theta:.6g}°; the allowed range is "
            f"|θ| ≤ {MAX_ROTATION_DEG:g}° (a θu vector: axis × angle; a rotation of θ > 180° is the rotation "
            f"of 360° − θ about the opposite axis)"
        )
    return vals
