"""The probe calibration error of the simulated world (docs/MODEL.md §2 "Disturbances"; paper §VI).

What: the error ``ΔT`` between the end-effector-to-image calibration the controller
assumes and the true one. The controller believes the image frame *is* the end-effector
frame (``ΔT = I``); the simulator renders from the true image frame
``T_image = T_ee · ΔT``.

Units: the error is a 6-vector ``(tx, ty, tz, θux, θuy, θuz)``: translation in m, θu
rotation in rad (``ΔT = se3.pose_from_vector(vector)``, rotation ``R(θu)`` and
translation ``t``).

Frames: ``ΔT`` is the pose of the true image frame expressed in the nominal one (the
end-effector frame the controller works in): ``t`` is the true image origin in the
nominal frame and ``R(θu)`` the true image axes there. Poses given to and returned by
:meth:`CalibrationError.true_image_pose` / :meth:`CalibrationError.ee_pose` are 4×4 in
any frame the end-effector pose is expressed in (world, volume).

The paper's robustness study (Fig. 7) uses 5 mm on each translation axis and 5° on each θu
component, with signs that vary from run to run: :meth:`CalibrationError.random`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sonoservo.se3 import inv, pose_from_vector

__all__ = ["CalibrationError"]


@dataclass(frozen=True)
class CalibrationError:
    """Calibration error ``ΔT``: true image frame = end effector · ΔT.

    ``vector``: 6 finite values ``(t m, θu rad)``; default zero (``ΔT = I``). Stored as a
    tuple of floats, so that two errors compare (and hash) by value.
    """

    vector: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    _T: np.ndarray = field(init=False, repr=False, compare=False)
    _T_inv: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        v = np.asarray(self.vector, dtype=float)
        if v.shape != (6,) or not np.all(np.isfinite(v)):
            raise ValueError(f"calibration error: expected 6 finite numbers (t m, θu rad), got {self.vector!r}")
        object.__setattr__(self, "vector", tuple(float(x) for x in v))
        T = pose_from_vector(v)
        object.__setattr__(self, "_T", T)
        object.__setattr__(self, "_T_inv", inv(T))

    @property
    def transform(self) -> np.ndarray:
        """``ΔT`` (4×4, m): the true image frame in the nominal (end-effector) frame. A copy."""
        return self._T.copy()

    def true_image_pose(self, T_ee: np.ndarray) -> np.ndarray:
        """Pose (4×4) of the true image frame: ``T_ee · ΔT`` (what the simulator renders from)."""
        return np.asarray(T_ee, dtype=float) @ self._T

    def ee_pose(self, T_image: np.ndarray) -> np.ndarray:
        """The end-effector pose (4×4) that puts the true image frame at ``T_image``: ``T_image · ΔT⁻¹``."""
        return np.asarray(T_image, dtype=float) @ self._T_inv

    @staticmethod
    def random_signs(rng) -> tuple:
        """Six signs ±1 (ints), one per axis ``tx…rz``, each + or − with probability ½.

        ``rng``: a ``numpy.random.Generator`` (or a seed for ``numpy.random.default_rng``);
        draws ``rng.choice([-1, 1], size=6)``.
        """
        return tuple(int(s) for s in np.random.default_rng(rng).choice([-1, 1], size=6))

    @classmethod
    def random(cls, rng, t, r) -> "CalibrationError":
        """Magnitude ``t`` (m) on each translation axis and ``r`` (rad) on each θu component,
        with the signs of :meth:`random_signs` (``t``, ``r``: a number or 3 values ≥ 0).

        The paper's Fig. 7: ``CalibrationError.random(rng, 5e-3, np.deg2rad(5.0))``.
        """
        mag = np.concatenate([np.broadcast_to(np.asarray(t, dtype=float), (3,)),
                              np.broadcast_to(np.asarray(r, dtype=float), (3,))])
        if not np.all(mag >= 0):
            raise ValueError(f"calibration error magnitudes must be ≥ 0, got t={t}, r={r}")
        return cls(np.asarray(cls.random_signs(rng), dtype=float) * mag)
