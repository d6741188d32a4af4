"""Rigid motions of the tissue volume (docs/MODEL.md §2 "Disturbances": patient motion).

Units: m and rad for poses, m/s and rad/s for twists, s for times.

Frames: a motion profile gives the rigid pose ``M(t)`` (4×4) of the volume frame F_v
relative to its initial pose: the simulator renders with ``T_world_volume(t) =
T_world_volume(0) @ motion.pose(t)``. Every profile exposes

- ``pose(t) -> (4, 4)``: ``M(t)``;
- ``twist(t) -> (6,)``: the body velocity ``xi = (v, ω)`` (m/s, rad/s) of the volume at
  ``t``, expressed in the moving volume frame, i.e. ``dM/dt = M · [xi]^`` so that
  ``M(t + dt) ≈ M(t) @ exp_twist(dt · xi)`` (the project's integration convention, docs/MODEL.md §1).
  :func:`twist_in_frame` re-expresses it in a frame attached to the volume (the probe frame
  when the probe follows the tissue): the twist a probe must have to follow the tissue.

The vector profiles (:class:`SinusoidalMotion`, :class:`BreathingMotion`) move a pose vector
``p(t) = (tx, ty, tz, θux, θuy, θuz)`` (m, rad) and compose it as ``M = [R(θu) | t]``: the
volume origin (the grid centre) is translated by ``t`` in the initial volume frame and the
volume rotates about its origin by the θu vector. Their twist is analytic:
``v = Rᵀ ṫ`` and ``ω = J_r(θu) θu̇`` (``J_r`` the right Jacobian of SO(3)).

:class:`TrajectoryMotion` interpolates recorded samples (a CSV in s, mm and degrees):
linearly in translation and by slerp (constant body angular velocity) in rotation; its
twist is piecewise constant. :class:`ComposedMotion` multiplies profiles.

The CLI's text form of a motion (``"sin:ty=7mm,period=5s"``, ``"breath:…"``, a CSV path)
is read by :func:`sonoservo.sim.motion_spec.parse_motion`.
"""

from __future__ import annotations

import csv
import math
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from sonoservo.se3 import adjoint, inv, log_pose, pose_from_mm_deg, pose_from_vector, rot_from_thetau, skew

__all__ = [
    "AXES",
    "Motion",
    "StaticMotion",
    "SinusoidalMotion",
    "BreathingMotion",
    "TrajectoryMotion",
    "ComposedMotion",
    "finite_difference_twist",
    "twist_in_frame",
]

#: Names of the six pose axes, in order: translations (m), then θu rotations (rad).
AXES = ("tx", "ty", "tz", "rx", "ry", "rz")


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------


def _right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3) at θu ``phi``: ``Rᵀ dR/dt = [J_r(phi) dphi/dt]x``."""
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-8:
        return np.eye(3) - 0.5 * K + (K @ K) / 6.0
    return (
        np.eye(3)
        - (1.0 - math.cos(theta)) / theta**2 * K
        + (theta - math.sin(theta)) / theta**3 * (K @ K)
    )


def _vec6(value, name: str, *, positive: bool = False, allow_scalar: bool = True) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim == 0 and allow_scalar:
        a = np.full(6, float(a))
    if a.shape != (6,):
        raise ValueError(f"{name}: expected a scalar or 6 values {AXES}, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite value in {a.tolist()}")
    if positive and np.any(a <= 0):
        raise ValueError(f"{name}: must be > 0 on every axis, got {a.tolist()}")
    return a


def _text_lines(path: Path) -> list[str]:
    """The lines of a UTF-8 text file (a leading byte-order mark dropped); ValueError naming
    the file (and the line) when it cannot be read or is not UTF-8 text."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read trajectory CSV ({exc.strerror or exc})") from None
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    lines = raw.splitlines(keepends=True)
    for lineno, line in enumerate(lines, start=1):
        try:
            line.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}, line {lineno}: not UTF-8 text (byte {exc.start + 1} of the line is "
                             f"{line[exc.start:exc.start + 1]!r}); save the trajectory as CSV in UTF-8") from None
    return [line.decode("utf-8") for line in lines]


def _check_time(t) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"time t: must be finite, got {t}")
    return t


def finite_difference_twist(motion: "Motion", t: float, h: float = 1e-5) -> np.ndarray:
    """Body twist (6,) of ``motion`` at ``t`` by a central difference ``log(M(t−h)⁻¹ M(t+h)) / 2h``."""
    if not h > 0:
        raise ValueError(f"finite-difference step h: must be > 0, got {h}")
    return log_pose(inv(motion.pose(t - h)) @ motion.pose(t + h)) / (2.0 * h)


def twist_in_frame(xi_volume: np.ndarray, T_volume_frame: np.ndarray) -> np.ndarray:
    """Re-express the volume's body twist (6,) in a frame rigidly attached to the volume.

    ``T_volume_frame`` (4×4) is the pose of that frame (e.g. the probe) in the volume frame.
    The result ``adjoint(T_volume_frame⁻¹) @ xi`` is the body twist the frame must have to
    stay fixed relative to the moving volume: the true ``v_target`` of the tracking task.
    """
    xi = np.asarray(xi_volume, dtype=float)
    if xi.shape != (6,):
        raise ValueError(f"xi_volume: expected shape (6,), got {xi.shape}")
    return adjoint(inv(T_volume_frame)) @ xi


# ---------------------------------------------------------------------------------------
# motion profiles
# ---------------------------------------------------------------------------------------


class Motion(ABC):
    """A rigid motion profile of the volume relative to its initial pose."""

    @abstractmethod
    def pose(self, t: float) -> np.ndarray:
        """Pose ``M(t)`` (4×4, m) of the volume relative to its initial pose at time ``t`` (s)."""

    def twist(self, t: float) -> np.ndarray:
        """Body velocity (6,) (m/s, rad/s) of the volume at ``t``, in the volume frame.

        The default is a central finite difference of :meth:`pose`; profiles override it
        with the analytic value.
        """
        return finite_difference_twist(self, t)

    def poses(self, times: Sequence[float]) -> np.ndarray:
        """Poses (n, 4, 4) at the given times (s)."""
        return np.stack([self.pose(t) for t in np.asarray(times, dtype=float).ravel()])

    def twists(self, times: Sequence[float]) -> np.ndarray:
        """Body twists (n, 6) at the given times (s)."""
        return np.stack([self.twist(t) for t in np.asarray(times, dtype=float).ravel()])


class StaticMotion(Motion):
    """The volume does not move: ``pose(t) = I``, ``twist(t) = 0``."""

    def pose(self, t: float) -> np.ndarray:
        _check_time(t)
        return np.eye(4)

    def twist(self, t: float) -> np.ndarray:
        _check_time(t)
        return np.zeros(6)

    def __repr__(self) -> str:
        return "StaticMotion()"


class _VectorMotion(Motion):
    """A motion given by a pose vector p(t) = (t, θu) and its derivative; starts at ``start``.

    Before ``start`` (s) the pose is held at p(start) with zero velocity.
    """

    def __init__(self, start: float = 0.0):
        start = float(start)
        if not math.isfinite(start):
            raise ValueError(f"start: must be a finite time in s, got {start}")
        self.start = start

    @abstractmethod
    def _vector(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """(p, dp/dt) at local time tau = t − start ≥ 0."""

    def vector(self, t: float) -> np.ndarray:
        """Pose vector ``(tx, ty, tz, θux, θuy, θuz)`` (m, rad) at time ``t``."""
        tau = max(_check_time(t) - self.start, 0.0)
        return self._vector(tau)[0]

    def pose(self, t: float) -> np.ndarray:
        return pose_from_vector(self.vector(t))

    def twist(self, t: float) -> np.ndarray:
        tau = _check_time(t) - self.start
        p, dp = self._vector(max(tau, 0.0))
        if tau < 0:
            return np.zeros(6)
        R = rot_from_thetau(p[3:])
        return np.concatenate([R.T @ dp[:3], _right_jacobian(p[3:]) @ dp[3:]])


class SinusoidalMotion(_VectorMotion):
    """Sinusoids on each axis: ``p_j(t) = a_j sin(2π (t − start)/P_j + φ_j)``.

    Parameters
    ----------
    amplitude : (6,) array
        Amplitude per axis ``(tx, ty, tz, rx, ry, rz)`` in m and rad (θu components).
    period : float or (6,) array
        Period(s) in s (> 0).
    phase : float or (6,) array
        Phase(s) φ in rad (default 0: the motion starts at the initial pose).
    start : float
        Time (s) at which the motion starts; held at p(start) before.

    The pose is ``[R(θu(t)) | t(t)]`` (see the module docstring); the twist is analytic.
    """

    def __init__(self, amplitude, period=5.0, phase=0.0, start: float = 0.0):
        super().__init__(start)
        self.amplitude = _vec6(amplitude, "amplitude", allow_scalar=False)
        self.period = _vec6(period, "period (s)", positive=True)
        self.phase = _vec6(phase, "phase (rad)")

    def _vector(self, tau: float):
        w = 2.0 * np.pi / self.period
        arg = w * tau + self.phase
        return self.amplitude * np.sin(arg), self.amplitude * w * np.cos(arg)

    def __repr__(self) -> str:
        return (
            f"SinusoidalMotion(amplitude={self.amplitude.tolist()}, period={self.period.tolist()}, "
            f"phase={self.phase.tolist()}, start={self.start})"
        )


class BreathingMotion(_VectorMotion):
    """Breathing-like profile (after Lujan et al. 1999), asymmetric inhale/exhale.

    ``p(t) = a · sin^(2n)(π w(u))`` with ``u = frac((t − start)/P + φ/2π)`` the phase of the
    cycle and ``w`` a piecewise-linear time warp mapping the inhale ``u ∈ [0, f]`` onto the
    rising half ``[0, ½]`` and the exhale ``u ∈ [f, 1]`` onto ``[½, 1]``. With f = ½ this is
    Lujan's ``a·cos^(2n)(π t/P − φ)`` shifted to start at end-exhale. The displacement is 0 at
    end-exhale (the rest pose, where the profile dwells longer for larger n) and ``a`` at
    end-inhale; position and velocity are continuous.

    Parameters
    ----------
    amplitude : (6,) array
        Peak displacement per axis (m, rad), reached at end-inhale.
    period : float
        Breathing period P (s), > 0.
    n : int
        Shape exponent (≥ 1; Lujan used 1–3): larger n, flatter and longer end-exhale rest.
    inhale_fraction : float
        Fraction f of the period taken by the inhale, in (0, 1) (default 0.4: I:E = 1:1.5).
    phase : float
        Phase φ (rad) of the cycle at ``start``.
    start : float
        Time (s) at which the motion starts.
    """

    def __init__(
        self,
        amplitude,
        period: float = 4.0,
        n: int = 2,
        inhale_fraction: float = 0.4,
        phase: float = 0.0,
        start: float = 0.0,
    ):
        super().__init__(start)
        self.amplitude = _vec6(amplitude, "amplitude", allow_scalar=False)
        self.period = float(period)
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period: must be > 0 s, got {period}")
        if int(n) != n or n < 1:
            raise ValueError(f"n: shape exponent must be an integer ≥ 1, got {n}")
        self.n = int(n)
        self.inhale_fraction = float(inhale_fraction)
        if not 0.0 < self.inhale_fraction < 1.0:
            raise ValueError(f"inhale_fraction: must be in (0, 1), got {inhale_fraction}")
        self.phase = float(phase)
        if not math.isfinite(self.phase):
            raise ValueError(f"phase: must be finite (rad), got {phase}")

    def shape(self, t: float) -> tuple[float, float]:
        """Normalised displacement d(t) ∈ [0, 1] and its time derivative (1/s)."""
        tau = _check_time(t) - self.start
        d, dd = self._shape(max(tau, 0.0))
        return d, (dd if tau >= 0 else 0.0)

    def _shape(self, tau: float) -> tuple[float, float]:
        f = self.inhale_fraction
        u = (tau / self.period + self.phase / (2.0 * np.pi)) % 1.0
        if u < f:
            w, dw_du = u / (2.0 * f), 1.0 / (2.0 * f)
        else:
            w, dw_du = 0.5 + (u - f) / (2.0 * (1.0 - f)), 1.0 / (2.0 * (1.0 - f))
        s, c = math.sin(math.pi * w), math.cos(math.pi * w)
        n2 = 2 * self.n
        d = s**n2
        dd_dw = n2 * s ** (n2 - 1) * c * math.pi
        return d, dd_dw * dw_du / self.period

    def _vector(self, tau: float):
        d, dd = self._shape(tau)
        return self.amplitude * d, self.amplitude * dd

    def __repr__(self) -> str:
        return (
            f"BreathingMotion(amplitude={self.amplitude.tolist()}, period={self.period}, n={self.n}, "
            f"inhale_fraction={self.inhale_fraction}, phase={self.phase}, start={self.start})"
        )


class ComposedMotion(Motion):
    """Product of motions: ``M(t) = M_1(t) @ M_2(t) @ …`` (e.g. breathing plus a slow drift)."""

    def __init__(self, *motions: Motion):
        if not motions:
            raise ValueError("ComposedMotion: needs at least one motion")
        for m in motions:
            if not isinstance(m, Motion):
                raise ValueError(f"ComposedMotion: {m!r} is not a Motion")
        self.motions = tuple(motions)

    def pose(self, t: float) -> np.ndarray:
        T = np.eye(4)
        for m in self.motions:
            T = T @ m.pose(t)
        return T

    def twist(self, t: float) -> np.ndarray:
        # body twist of A·B is Ad(B⁻¹) ξ_A + ξ_B, applied from the left factor onwards
        xi = np.zeros(6)
        for m in self.motions:
            xi = adjoint(inv(m.pose(t))) @ xi + m.twist(t)
        return xi

    def __repr__(self) -> str:
        return "ComposedMotion(" + ", ".join(repr(m) for m in self.motions) + ")"


_POSE_COLUMNS = ("t",) + AXES
_MATRIX_COLUMNS = ("t",) + tuple(f"m{r}{c}" for r in range(4) for c in range(4))


class TrajectoryMotion(Motion):
    """A recorded trajectory: poses at increasing times, interpolated.

    Translation is interpolated linearly and rotation by slerp between consecutive samples
    (the shortest rotation between them: sample densely enough that consecutive samples
    differ by less than 180°). The twist is constant on each segment
    ``[t_i, t_{i+1})`` (right-continuous at the samples).

    Parameters
    ----------
    times : (n,) array
        Strictly increasing sample times (s), n ≥ 1.
    poses : (n, 4, 4) array
        Poses (m) of the volume relative to its initial pose at those times.
    outside : {"hold", "loop", "error"}
        Outside ``[t_0, t_{n−1}]``: hold the end pose (zero twist), repeat the trajectory
        periodically (period t_{n−1} − t_0; make the last pose equal the first), or raise.
    source : str
        Where the samples came from (for messages).
    """

    def __init__(self, times, poses, outside: str = "hold", source: str = "<samples>"):
        times = np.asarray(times, dtype=float).ravel()
        poses = np.asarray(poses, dtype=float)
        if times.size < 1:
            raise ValueError(f"{source}: a trajectory needs at least one sample")
        if poses.shape != (times.size, 4, 4):
            raise ValueError(
                f"{source}: poses must have shape ({times.size}, 4, 4) to match times, got {poses.shape}"
            )
        if not np.all(np.isfinite(times)) or not np.all(np.isfinite(poses)):
            raise ValueError(f"{source}: non-finite time or pose")
        bad = np.nonzero(np.diff(times) <= 0)[0]
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"{source}: times must be strictly increasing, sample {i + 1} (t={times[i + 1]}) "
                f"follows t={times[i]}"
            )
        if outside not in ("hold", "loop", "error"):
            raise ValueError(f"outside: expected 'hold', 'loop' or 'error', got {outside!r}")
        if outside == "loop" and times.size < 2:
            raise ValueError(f"{source}: outside='loop' needs at least two samples")
        self.times = times
        self.translations = poses[:, :3, 3].copy()
        self.rotations = Rotation.from_matrix(poses[:, :3, :3])
        self.outside = outside
        self.source = source
        self._R = self.rotations.as_matrix()  # (n, 3, 3)
        if times.size >= 2:
            dt = np.diff(times)
            self._v_world = np.diff(self.translations, axis=0) / dt[:, None]
            rel = self.rotations[:-1].inv() * self.rotations[1:]
            self._rel_rotvec = rel.as_rotvec()  # (n−1, 3): R_i⁻¹ R_{i+1} as θu
            self._omega = self._rel_rotvec / dt[:, None]

    # -- construction / export --------------------------------------------------------
    @classmethod
    def from_motion(cls, motion: Motion, times, outside: str = "hold") -> "TrajectoryMotion":
        """Sample another motion at ``times`` (s) into a trajectory."""
        times = np.asarray(times, dtype=float).ravel()
        return cls(times, motion.poses(times), outside=outside, source=repr(motion))

    @classmethod
    def from_csv(cls, path, outside: str = "hold") -> "TrajectoryMotion":
        """Load a trajectory CSV.

        Formats (a header line names the columns, in any order; blank lines and lines
        starting with ``#`` are skipped):

        - ``t,tx,ty,tz,rx,ry,rz``: time in s, translation in mm, θu rotation in degrees
          (angle ‖(rx, ry, rz)‖ ≤ 180°: larger ones are refused, not wrapped);
        - ``t,m00,m01,…,m33``: time in s and the 4×4 matrix row by row, translation in mm
          (the PLUS / 3D Slicer convention); the last row must be 0 0 0 1 and the rotation
          orthonormal to 1e-3.

        The file is UTF-8 text; a byte-order mark (Excel's "CSV UTF-8") is skipped. Errors
        name the file, the line number and the column.
        """
        path = Path(path)
        rows = []
        reader = csv.reader(_text_lines(path))
        try:
            for row in reader:
                if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#"):
                    rows.append((reader.line_num, row))
        except csv.Error as exc:
            raise ValueError(f"{path}, line {reader.line_num}: not CSV ({exc})") from None
        if not rows:
            raise ValueError(f"{path}: empty trajectory CSV (expected a header {','.join(_POSE_COLUMNS)})")
        hline, header = rows[0]
        names = [c.strip().lower() for c in header]
        if set(names) == set(_POSE_COLUMNS) and len(names) == len(_POSE_COLUMNS):
            kind = "pose"
        elif set(names) == set(_MATRIX_COLUMNS) and len(names) == len(_MATRIX_COLUMNS):
            kind = "matrix"
        else:
            unknown = [n for n in names if n not in _POSE_COLUMNS + _MATRIX_COLUMNS]
            raise ValueError(
                f"{path}, line {hline}: bad header {','.join(names)!r}"
                + (f" (unknown column(s) {unknown})" if unknown else "")
                + f"; expected {','.join(_POSE_COLUMNS)} (s, mm, deg) or t,m00..m33 (s, matrix in mm)"
            )
        col = {n: i for i, n in enumerate(names)}
        if len(rows) < 2:
            raise ValueError(f"{path}: no data line after the header")
        times, poses = [], []
        for lineno, row in rows[1:]:
            if len(row) != len(names):
                raise ValueError(
                    f"{path}, line {lineno}: expected {len(names)} fields, got {len(row)}"
                )
            vals = {}
            for n, i in col.items():
                cell = row[i].strip()
                try:
                    x = float(cell)
                except ValueError:
                    raise ValueError(
                        f"{path}, line {lineno}, column {n!r}: not a number: {cell!r}"
                    ) from None
                if not math.isfinite(x):
                    raise ValueError(f"{path}, line {lineno}, column {n!r}: non-finite value {cell!r}")
                vals[n] = x
            if times and vals["t"] <= times[-1][1]:
                raise ValueError(
                    f"{path}, line {lineno}, column 't': times must be strictly increasing, "
                    f"t={vals['t']} follows t={times[-1][1]} (line {times[-1][0]})"
                )
            times.append((lineno, vals["t"]))
            if kind == "pose":
                p = np.array([vals[a] for a in AXES])
                theta = float(np.linalg.norm(p[3:]))
                if theta > 180.0:
                    raise ValueError(
                        f"{path}, line {lineno}, columns rx,ry,rz: rotation angle ‖(rx, ry, rz)‖ = {theta:.6g}°; "
                        f"the allowed range is |θ| ≤ 180° (a θu vector: axis × angle)"
                    )
                poses.append(pose_from_mm_deg(p))
            else:
                M = np.array([[vals[f"m{r}{c}"] for c in range(4)] for r in range(4)])
                if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
                    raise ValueError(
                        f"{path}, line {lineno}, columns m30..m33: last matrix row must be 0,0,0,1, "
                        f"got {M[3].tolist()}"
                    )
                R = M[:3, :3]
                dev = float(np.abs(R.T @ R - np.eye(3)).max())
                if dev > 1e-3 or np.linalg.det(R) <= 0:
                    raise ValueError(
                        f"{path}, line {lineno}, columns m00..m22: not a rotation "
                        f"(|RᵀR − I| = {dev:.2g}, det = {np.linalg.det(R):.4g})"
                    )
                T = np.eye(4)
                T[:3, :3] = Rotation.from_matrix(R).as_matrix()  # re-orthonormalised
                T[:3, 3] = M[:3, 3] * 1e-3
                poses.append(T)
        return cls([t for _, t in times], np.stack(poses), outside=outside, source=str(path))

    def to_csv(self, path, fmt: str = "pose") -> None:
        """Write the samples as CSV (``fmt`` "pose": t,tx..rz in s/mm/deg; "matrix": t,m00..m33)."""
        if fmt not in ("pose", "matrix"):
            raise ValueError(f"fmt: expected 'pose' or 'matrix', got {fmt!r}")
        rv = self.rotations.as_rotvec()
        mats = self.rotations.as_matrix()
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            if fmt == "pose":
                w.writerow(_POSE_COLUMNS)
                for t, tr, r in zip(self.times, self.translations, rv):
                    vals = [t, *(tr * 1e3), *np.rad2deg(r)]
                    w.writerow([repr(float(x)) for x in vals])
            else:
                w.writerow(_MATRIX_COLUMNS)
                for t, tr, R in zip(self.times, self.translations, mats):
                    M = np.eye(4)
                    M[:3, :3] = R
                    M[:3, 3] = tr * 1e3
                    w.writerow([repr(float(t))] + [repr(float(x)) for x in M.ravel()])

    # -- evaluation -----------------------------------------------------------------------
    def _local_time(self, t: float) -> float:
        t = _check_time(t)
        t0, t1 = self.times[0], self.times[-1]
        if t0 <= t <= t1:
            return t
        if self.outside == "error":
            raise ValueError(
                f"{self.source}: time t={t} s outside the recorded range [{t0}, {t1}] s"
            )
        if self.outside == "loop":
            return t0 + (t - t0) % (t1 - t0)
        return min(max(t, t0), t1)

    def _segment(self, t: float) -> int:
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        return min(max(i, 0), self.times.size - 2)

    def _rotation(self, tl: float, i: int) -> np.ndarray:
        # slerp: R_i exp(s log(R_i⁻¹ R_{i+1}))
        s = (tl - self.times[i]) / (self.times[i + 1] - self.times[i])
        return self._R[i] @ rot_from_thetau(s * self._rel_rotvec[i])

    def pose(self, t: float) -> np.ndarray:
        T = np.eye(4)
        if self.times.size == 1:
            T[:3, :3] = self._R[0]
            T[:3, 3] = self.translations[0]
            return T
        tl = self._local_time(t)
        i = self._segment(tl)
        s = (tl - self.times[i]) / (self.times[i + 1] - self.times[i])
        T[:3, 3] = self.translations[i] + s * (self.translations[i + 1] - self.translations[i])
        T[:3, :3] = self._rotation(tl, i)
        return T

    def twist(self, t: float) -> np.ndarray:
        if self.times.size == 1:
            return np.zeros(6)
        t = _check_time(t)
        tl = self._local_time(t)
        if self.outside == "hold" and (t < self.times[0] or t >= self.times[-1]):
            return np.zeros(6)
        i = self._segment(tl)
        R = self._rotation(tl, i)
        return np.concatenate([R.T @ self._v_world[i], self._omega[i]])

    def __repr__(self) -> str:
        return (
            f"TrajectoryMotion({self.times.size} samples over [{self.times[0]}, {self.times[-1]}] s "
            f"from {self.source}, outside={self.outside!r})"
        )
