"""The simulated world's disturbances (SPEC §2 "Disturbances"): patient motion, noise, calibration.

Motion of the volume
--------------------
A motion profile gives the rigid pose ``M(t)`` (4×4, m) of the volume frame F_v relative
to its initial pose: the simulator renders with ``T_world_volume(t) = T_world_volume(0) @
motion.pose(t)``. Every profile exposes

- ``pose(t) -> (4, 4)``: ``M(t)``;
- ``twist(t) -> (6,)``: the body velocity ``xi = (v, ω)`` (m/s, rad/s) of the volume at
  ``t``, expressed in the moving volume frame, i.e. ``dM/dt = M · [xi]^`` so that
  ``M(t + dt) ≈ M(t) @ exp_twist(dt · xi)`` (the project's integration convention, SPEC §1).
  :func:`twist_in_frame` re-expresses it in a frame attached to the volume (the probe frame
  when the probe follows the tissue): the twist a probe must have to follow the tissue.

The vector profiles (:class:`SinusoidalMotion`, :class:`BreathingMotion`) move a pose vector
``p(t) = (tx, ty, tz, θux, θuy, θuz)`` (m, rad) and compose it as ``M = [R(θu) | t]``: the
volume origin (the grid centre) is translated by ``t`` in the initial volume frame and the
volume rotates about its origin by the θu vector. Their twist is analytic:
``v = Rᵀ ṫ`` and ``ω = J_r(θu) θu̇`` (``J_r`` the right Jacobian of SO(3)).

:class:`TrajectoryMotion` interpolates recorded samples: linearly in translation and by
slerp (constant body angular velocity) in rotation; its twist is piecewise constant.

Noise and calibration
---------------------
:class:`IntensityNoise` adds N(0, σ²) to rendered images. The paper gives "a variance of 3
grey levels": it is taken literally as σ² = 3 grey² (σ ≈ 1.73 grey). :class:`PoseNoise`
perturbs a measured pose as ``T · exp(n)``, ``n`` Gaussian per axis in the body frame; the
paper's "3 mm and 1°" are used as *standard deviations* (a variance in mm would not be a
length). :class:`CalibrationError` is the error ``ΔT = T_nominal_true`` between the
nominal end-effector-to-image calibration ``eMi`` the controller uses and the true one
``eMi · ΔT`` the simulator renders with (the paper: 5 mm on each translation axis and 5°
on each θu component).
"""

from __future__ import annotations

import csv
import math
import os
import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from sonoservo.se3 import adjoint, exp_twist, inv, log_pose, pose_from_mm_deg, pose_from_vector, rot_from_thetau, skew

__all__ = [
    "AXES",
    "Motion",
    "StaticMotion",
    "SinusoidalMotion",
    "BreathingMotion",
    "TrajectoryMotion",
    "ComposedMotion",
    "parse_motion",
    "finite_difference_twist",
    "twist_in_frame",
    "IntensityNoise",
    "PoseNoise",
    "CalibrationError",
    "random_calibration_error",
    "true_calibration",
    "true_image_pose",
    "Disturbances",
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

        - ``t,tx,ty,tz,rx,ry,rz``: time in s, translation in mm, θu rotation in degrees;
        - ``t,m00,m01,…,m33``: time in s and the 4×4 matrix row by row, translation in mm
          (the PLUS / 3D Slicer convention); the last row must be 0 0 0 1 and the rotation
          orthonormal to 1e-3.

        Errors name the file, the line number and the column.
        """
        path = Path(path)
        try:
            fh = open(path, newline="")
        except OSError as exc:
            raise ValueError(f"{path}: cannot read trajectory CSV ({exc.strerror})") from None
        with fh:
            rows = [
                (lineno, row)
                for lineno, row in enumerate(csv.reader(fh), start=1)
                if row and any(c.strip() for c in row) and not row[0].lstrip().startswith("#")
            ]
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


# ---------------------------------------------------------------------------------------
# parsing the CLI motion spec
# ---------------------------------------------------------------------------------------

_UNIT = re.compile(r"^([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Zµ]*)$")
_LENGTH = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}
_ANGLE = {"rad": 1.0, "deg": np.pi / 180.0}
_TIME = {"s": 1.0, "ms": 1e-3}

_MOTION_HELP = (
    "expected 'none', 'sin:AXIS=VALUE,...,period=Ts[,phase=Ddeg][,start=Ts]', "
    "'breath:AXIS=VALUE,...,period=Ts[,n=2][,inhale=0.4][,phase=Ddeg][,start=Ts]', "
    "several joined by '+', or a trajectory CSV path (optionally 'csv:PATH'); AXIS in "
    "tx,ty,tz (units mm|cm|m) or rx,ry,rz (units deg|rad), e.g. 'sin:ty=7mm,tz=15mm,period=5s'"
)


def _quantity(spec: str, key: str, text: str, units: dict, what: str) -> float:
    m = _UNIT.match(text.strip())
    if not m:
        raise ValueError(f"motion {spec!r}: {key}={text!r} is not a number with a unit ({what}: {'|'.join(units)})")
    value, unit = float(m.group(1)), m.group(2)
    if unit not in units:
        raise ValueError(
            f"motion {spec!r}: {key}={text!r} needs a unit for {what}: one of {'|'.join(units)}"
            + (" (a unit is required)" if unit == "" else f", got {unit!r}")
        )
    return value * units[unit]


def _parse_profile(spec: str, kind: str, body: str) -> Motion:
    amplitude = np.zeros(6)
    period = np.full(6, np.nan)
    phase = np.zeros(6)
    opts: dict[str, float] = {}
    seen: set[str] = set()
    axis_phase: set[int] = set()
    if not body.strip():
        raise ValueError(f"motion {spec!r}: no parameters after '{kind}:'; {_MOTION_HELP}")
    for item in body.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"motion {spec!r}: {item!r} is not KEY=VALUE; {_MOTION_HELP}")
        key, val = (x.strip() for x in item.split("=", 1))
        key = key.lower()
        if key in seen:
            raise ValueError(f"motion {spec!r}: {key!r} given twice")
        seen.add(key)
        if key in AXES:
            j = AXES.index(key)
            units, what = (_LENGTH, "a translation") if j < 3 else (_ANGLE, "a rotation")
            amplitude[j] = _quantity(spec, key, val, units, what)
        elif key == "period" or (kind == "sin" and key.startswith("period_") and key[7:] in AXES):
            p = _quantity(spec, key, val, _TIME, "a period")
            if not p > 0:
                raise ValueError(f"motion {spec!r}: {key}={val!r} must be > 0")
            if key == "period":
                period[np.isnan(period)] = p
                opts["period"] = p
            else:
                period[AXES.index(key[7:])] = p
        elif key == "phase" or (kind == "sin" and key.startswith("phase_") and key[6:] in AXES):
            ph = _quantity(spec, key, val, _ANGLE, "a phase")
            if key == "phase":
                opts["phase"] = ph
            else:
                phase[AXES.index(key[6:])] = ph
                axis_phase.add(AXES.index(key[6:]))
        elif key == "start":
            opts["start"] = _quantity(spec, key, val, _TIME, "a start time")
        elif kind == "breath" and key in ("n", "inhale"):
            try:
                opts[key] = float(val)
            except ValueError:
                raise ValueError(f"motion {spec!r}: {key}={val!r} is not a number") from None
        else:
            allowed = list(AXES) + ["period", "phase", "start"]
            allowed += ["period_AXIS", "phase_AXIS"] if kind == "sin" else ["n", "inhale"]
            raise ValueError(f"motion {spec!r}: unknown key {key!r} for '{kind}:' (allowed: {', '.join(allowed)})")
    if not np.any(amplitude != 0):
        raise ValueError(f"motion {spec!r}: no non-zero amplitude on any axis {AXES}")
    if "period" not in opts and (kind == "breath" or np.any(np.isnan(period[amplitude != 0]))):
        raise ValueError(f"motion {spec!r}: missing period=…s")
    start = opts.get("start", 0.0)
    if kind == "sin":
        if "phase" in opts:
            for j in range(6):
                if j not in axis_phase:
                    phase[j] = opts["phase"]
        period[np.isnan(period)] = 1.0  # axes with zero amplitude: irrelevant
        return SinusoidalMotion(amplitude, period, phase, start=start)
    n = opts.get("n", 2)
    if n != int(n) or n < 1:
        raise ValueError(f"motion {spec!r}: n={n} must be an integer ≥ 1")
    f = opts.get("inhale", 0.4)
    if not 0 < f < 1:
        raise ValueError(f"motion {spec!r}: inhale={f} must be a fraction of the period in (0, 1)")
    return BreathingMotion(amplitude, opts["period"], n=int(n), inhale_fraction=f,
                           phase=opts.get("phase", 0.0), start=start)


def parse_motion(spec: str) -> Motion:
    """Parse a CLI motion spec into a :class:`Motion`.

    Forms: ``"none"`` (static); ``"sin:ty=7mm,tz=15mm,period=5s"`` (amplitudes with units
    mm|cm|m for tx/ty/tz, deg|rad for rx/ry/rz; ``period`` in s|ms; optional ``phase=…deg``,
    per-axis ``period_tz=…``/``phase_tz=…``, ``start=…s``); ``"breath:ty=10mm,period=4s"``
    (optional ``n=2``, ``inhale=0.4`` the inhale fraction, ``phase``, ``start``); a path to a
    trajectory CSV (or ``"csv:PATH"``; see :meth:`TrajectoryMotion.from_csv`); several
    profiles joined by ``+`` compose (``M = M_1 @ M_2``). Raises ``ValueError`` with the
    offending part on bad input.
    """
    if not isinstance(spec, str):
        raise ValueError(f"motion: expected a string, got {type(spec).__name__}")
    text = spec.strip()
    if text.lower() in ("none", "static", "0", ""):
        return StaticMotion()
    if text.lower().startswith("csv:"):
        return TrajectoryMotion.from_csv(text[4:].strip())
    if os.path.isfile(text) or text.lower().endswith(".csv"):
        if not os.path.isfile(text):
            raise ValueError(f"motion {spec!r}: trajectory file not found")
        return TrajectoryMotion.from_csv(text)
    parts = [p.strip() for p in text.split("+")]
    motions = []
    for part in parts:
        kind, sep, body = part.partition(":")
        kind = kind.strip().lower()
        if not sep or kind not in ("sin", "breath"):
            raise ValueError(f"motion {spec!r}: cannot read {part!r}; {_MOTION_HELP}")
        motions.append(_parse_profile(spec, kind, body))
    return motions[0] if len(motions) == 1 else ComposedMotion(*motions)


# ---------------------------------------------------------------------------------------
# noise
# ---------------------------------------------------------------------------------------


class IntensityNoise:
    """Additive Gaussian noise N(0, σ²) on rendered grey levels.

    Parameters
    ----------
    variance : float
        σ² in grey² (≥ 0). The paper's "variance of 3 grey levels" is taken as σ² = 3
        (σ ≈ 1.73 grey levels). 0 disables the noise.
    seed : int, numpy Generator or None
        Seed of the generator (deterministic for a given seed and call sequence).
    clip : (lo, hi) or None
        Optionally clip the noisy grey levels, e.g. (0, 255); default none.
    """

    def __init__(self, variance: float = 3.0, seed=None, clip: tuple[float, float] | None = None):
        variance = float(variance)
        if not (math.isfinite(variance) and variance >= 0):
            raise ValueError(f"variance: must be ≥ 0 grey², got {variance}")
        if clip is not None:
            lo, hi = (float(c) for c in clip)
            if not lo < hi:
                raise ValueError(f"clip: expected (lo, hi) with lo < hi, got {clip}")
            clip = (lo, hi)
        self.variance = variance
        self.sigma = math.sqrt(variance)
        self.clip = clip
        self.rng = np.random.default_rng(seed)
        self._buf: np.ndarray | None = None

    def _noise(self, shape, dtype) -> np.ndarray:
        dt = np.float32 if dtype == np.float32 else np.float64
        if self._buf is None or self._buf.shape != tuple(shape) or self._buf.dtype != dt:
            self._buf = np.empty(shape, dtype=dt)
        self.rng.standard_normal(dtype=dt, out=self._buf)
        self._buf *= dt(self.sigma)
        return self._buf

    def apply(self, images: np.ndarray, inplace: bool = False, out: np.ndarray | None = None) -> np.ndarray:
        """Return ``images + noise`` (same shape; float32 stays float32).

        ``inplace=True`` adds the noise into ``images`` (a float array) and returns it;
        ``out`` writes the result into a given float array of the same shape. The noise is
        drawn into a buffer kept between calls (no allocation in a loop of equal shapes).
        """
        images = np.asarray(images)
        if inplace and out is not None:
            raise ValueError("IntensityNoise.apply: give either inplace=True or out, not both")
        if inplace:
            if not np.issubdtype(images.dtype, np.floating):
                raise ValueError(f"IntensityNoise.apply: inplace needs a float array, got {images.dtype}")
            out = images
        elif out is None:
            out = np.array(images, dtype=images.dtype if images.dtype == np.float64 else np.float32)
        else:
            if out.shape != images.shape or not np.issubdtype(out.dtype, np.floating):
                raise ValueError(
                    f"IntensityNoise.apply: out must be a float array of shape {images.shape}, "
                    f"got {out.dtype} {out.shape}"
                )
            if out is not images:
                out[...] = images
        if self.sigma > 0:
            out += self._noise(out.shape, out.dtype)
        if self.clip is not None:
            np.clip(out, self.clip[0], self.clip[1], out=out)
        return out

    __call__ = apply

    def __repr__(self) -> str:
        return f"IntensityNoise(variance={self.variance}, clip={self.clip})"


class PoseNoise:
    """Gaussian noise on a measured pose: ``T_measured = T · exp(n)``.

    ``n = (n_v, n_ω)`` with each translation component N(0, σ_t²) and each rotation
    component N(0, σ_r²), in the body frame of ``T``. The paper's "3 mm and 1°" are used as
    the standard deviations σ_t = 3e-3 m and σ_r = 1° (in rad).
    """

    def __init__(self, sigma_translation: float = 3e-3, sigma_rotation: float = float(np.deg2rad(1.0)), seed=None):
        for name, v in (("sigma_translation (m)", sigma_translation), ("sigma_rotation (rad)", sigma_rotation)):
            if not (math.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"{name}: must be ≥ 0, got {v}")
        self.sigma_translation = float(sigma_translation)
        self.sigma_rotation = float(sigma_rotation)
        self.rng = np.random.default_rng(seed)

    def sample(self) -> np.ndarray:
        """One noise twist (6,) (m, rad)."""
        z = self.rng.standard_normal(6)
        z[:3] *= self.sigma_translation
        z[3:] *= self.sigma_rotation
        return z

    def perturb(self, T: np.ndarray) -> np.ndarray:
        """The noisy measurement (4×4) of the pose ``T``."""
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"PoseNoise.perturb: expected a 4×4 pose, got shape {T.shape}")
        return T @ exp_twist(self.sample())

    __call__ = perturb

    def __repr__(self) -> str:
        return f"PoseNoise(sigma_translation={self.sigma_translation}, sigma_rotation={self.sigma_rotation})"


# ---------------------------------------------------------------------------------------
# calibration error
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationError:
    """Error between the nominal and the true end-effector-to-image calibration.

    ``translation`` (m, 3) and ``rotation`` (θu, rad, 3) define ``ΔT = T_nominal_true =
    pose_from_vector(translation, rotation)``: the true image frame expressed in the
    nominal one, so that ``eMi_true = eMi_nominal @ ΔT``. Defaults: the paper's 5 mm on
    each translation and 5° on each θu component.
    """

    translation: tuple[float, float, float] = (5e-3, 5e-3, 5e-3)
    rotation: tuple[float, float, float] = (float(np.deg2rad(5.0)),) * 3

    def __post_init__(self):
        for name in ("translation", "rotation"):
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != (3,) or not np.all(np.isfinite(a)):
                raise ValueError(f"CalibrationError.{name}: expected 3 finite values, got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(float(x) for x in a))
        if np.linalg.norm(self.rotation) >= np.pi:
            raise ValueError(f"CalibrationError.rotation: |θu| must be < π rad, got {self.rotation}")

    @classmethod
    def from_mm_deg(cls, vec) -> "CalibrationError":
        """From ``(tx, ty, tz, θux, θuy, θuz)`` in mm and degrees."""
        v = np.asarray(vec, dtype=float)
        if v.shape != (6,):
            raise ValueError(f"calibration error: expected 6 values (mm, deg), got shape {v.shape}")
        return cls(tuple(v[:3] * 1e-3), tuple(np.deg2rad(v[3:])))

    @classmethod
    def none(cls) -> "CalibrationError":
        """No calibration error (ΔT = I)."""
        return cls((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    @property
    def T(self) -> np.ndarray:
        """``ΔT`` (4×4) with ``eMi_true = eMi_nominal @ ΔT``: the true image frame in the nominal one."""
        return pose_from_vector(np.concatenate([self.translation, self.rotation]))

    @property
    def T_nominal_true(self) -> np.ndarray:
        """Pose (4×4) of the true image frame in the nominal one (= :attr:`T`, ΔT)."""
        return self.T

    @property
    def T_true_nominal(self) -> np.ndarray:
        """Pose (4×4) of the nominal image frame in the true one (= ΔT⁻¹)."""
        return inv(self.T)

    def as_mm_deg(self) -> np.ndarray:
        """``(tx, ty, tz, θux, θuy, θuz)`` in mm and degrees."""
        return np.concatenate([np.asarray(self.translation) * 1e3, np.rad2deg(self.rotation)])


def random_calibration_error(
    translation: float = 5e-3, rotation: float = float(np.deg2rad(5.0)), seed=None
) -> CalibrationError:
    """A calibration error of the given magnitudes on each axis with random signs.

    ``translation`` (m) on each of x, y, z and ``rotation`` (rad) on each θu component,
    each sign drawn ±1 with equal probability (the paper: 5 mm and 5°).
    """
    if not (translation >= 0 and rotation >= 0):
        raise ValueError(f"magnitudes must be ≥ 0, got translation={translation}, rotation={rotation}")
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=6)
    return CalibrationError(tuple(signs[:3] * translation), tuple(signs[3:] * rotation))


def true_calibration(eMi_nominal: np.ndarray, error: CalibrationError) -> np.ndarray:
    """The true end-effector-to-image transform ``eMi_nominal @ ΔT`` (4×4)."""
    return np.asarray(eMi_nominal, dtype=float) @ error.T


def true_image_pose(T_world_ee: np.ndarray, eMi_nominal: np.ndarray, error: CalibrationError) -> np.ndarray:
    """Pose (4×4) of the true image frame in the world: ``T_world_ee @ eMi_nominal @ ΔT``.

    The controller believes the image is at ``T_world_ee @ eMi_nominal``; the simulator
    renders from this true pose.
    """
    return np.asarray(T_world_ee, dtype=float) @ true_calibration(eMi_nominal, error)


@dataclass
class Disturbances:
    """All disturbances of one simulated run (defaults: none)."""

    motion: Motion = field(default_factory=StaticMotion)
    intensity_noise: IntensityNoise | None = None
    pose_noise: PoseNoise | None = None
    calibration: CalibrationError = field(default_factory=CalibrationError.none)

    @classmethod
    def paper_robustness(cls, seed=None) -> "Disturbances":
        """The paper's Fig. 7 setting: 5 mm / 5° calibration error (random signs), pixel
        noise of variance 3 grey², pose noise 3 mm / 1°; no motion."""
        ss = np.random.SeedSequence(seed)
        s_cal, s_img, s_pose = ss.spawn(3)
        return cls(
            motion=StaticMotion(),
            intensity_noise=IntensityNoise(3.0, seed=np.random.default_rng(s_img)),
            pose_noise=PoseNoise(3e-3, float(np.deg2rad(1.0)), seed=np.random.default_rng(s_pose)),
            calibration=random_calibration_error(seed=np.random.default_rng(s_cal)),
        )
