"""Probe carriers: what moves the probe when the servo commands a twist.

Every carrier follows one protocol (:class:`ProbeCarrier`): ``pose()`` returns the probe
pose T (4×4, world or volume frame) and ``step(v, dt)`` applies the probe-frame twist
v = (v, ω) (m/s, rad/s) for dt seconds and returns the new pose. The free-flying probe
integrates the twist exactly (docs/MODEL.md, pose update ``T ← T·exp(dt·v)``); the Viper
arm maps it to joint velocities (eq. 36). The hardware adapters of
:mod:`sonoservo.bridges.robots` follow the same protocol.

Example
-------
>>> import numpy as np
>>> from sonoservo.sim.carriers import FreeProbe
>>> probe = FreeProbe(np.eye(4))
>>> T = probe.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.5)   # 10 mm/s along x for 0.5 s
>>> round(float(T[0, 3]), 6)
0.005
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from sonoservo import se3

__all__ = ["ProbeCarrier", "FreeProbe", "ArmProbe", "make_probe_robot", "CARRIERS"]

#: the simulated carriers by name
CARRIERS = ("free", "viper")


@runtime_checkable
class ProbeCarrier(Protocol):
    """What moves the probe: ``pose() -> (4, 4)``, ``step(v (6,), dt s) -> (4, 4)``."""

    def pose(self) -> np.ndarray: ...

    def step(self, v: np.ndarray, dt: float) -> np.ndarray: ...


class FreeProbe:
    """A free-flying probe: its twist is integrated exactly, ``T ← T·exp(dt·v)``."""

    def __init__(self, T):
        self.T = np.array(T, dtype=float)

    def step(self, v, dt):
        self.T = self.T @ se3.exp_twist(np.asarray(v) * dt)
        return self.T

    def pose(self):
        return self.T


class ArmProbe:
    """The probe held by a simulated Viper s850 arm, placed so that its ready configuration
    puts the probe at the initial pose; twists go through q̇ = J⁻¹ eW_p v (damped)."""

    def __init__(self, T):
        from sonoservo.sim.arm import VIPER850_READY_Q, ArmRobot, probe_mount, viper850

        arm = viper850()
        eMp = probe_mount()
        T_b_p = arm.fkine(VIPER850_READY_Q) @ eMp
        self.robot = ArmRobot(arm, VIPER850_READY_Q, eMp=eMp, T_world_base=np.asarray(T) @ se3.inv(T_b_p))

    def step(self, v, dt):
        return self.robot.step(v, dt)

    def pose(self):
        return self.robot.pose()


def make_probe_robot(name, T):
    """'free' or 'viper' probe carrier starting at pose T (volume frame)."""
    if name == "free":
        return FreeProbe(T)
    if name == "viper":
        return ArmProbe(T)
    raise ValueError(f"robot must be 'free' or 'viper', got {name!r}")
