"""Simulated contact between the probe and the tissue, with the hybrid force/vision law
(eq. 32–35) of the controller that holds it (docs/MODEL.md §8).

Example
-------
>>> import numpy as np
>>> from sonoservo.imaging.probes import Probe2D
>>> from sonoservo.sim.contact import Contact
>>> c = Contact(Probe2D(), np.eye(4), force=1.0, stiffness=1000.0, noise=0.0, gain=3.0)
>>> H = c.measure(np.eye(4))       # at the desired pose the set-point force holds
>>> round(float(H[1]), 3)
1.0
"""

from __future__ import annotations

import numpy as np

from sonoservo import se3

__all__ = ["Contact", "roi_shift"]


def roi_shift(dy, probe) -> int:
    """Rows (int) that move the ROI by the probe's y displacement ``dy`` (m)."""
    from sonoservo.servo.force import roi_shift_pixels

    return roi_shift_pixels(dy, probe.pixel_size[1])


class Contact:
    """Simulated contact with the tissue and the hybrid force/vision law (eq. 32–35).

    The skin is the plane through the transducer face at the desired pose, pushed in by
    F*/k so that the desired pose is the force equilibrium; a force/torque sensor above
    the probe measures gravity (probe mass 0.3 kg, gravity along +y of the volume, the
    depth axis) + the contact wrench + noise; the controller compensates gravity, expresses
    the wrench at the contact point (eq. 32–33) and commands y_p by eq. 34, the other five
    dof by vision (eq. 35, M_s = diag(0, 1, 0, 0, 0, 0)).
    """

    def __init__(self, probe, T_des, force, stiffness, noise, gain, seed=0):
        from sonoservo.servo import force as fm

        self.fm = fm
        self.tip = fm.transducer_face(probe)
        n = -np.asarray(T_des)[:3, 1]  # out of the tissue, towards the probe
        tip_w = T_des[:3, :3] @ self.tip + T_des[:3, 3]
        self.model = fm.ContactModel(point=tip_w + n * (force / stiffness), normal=n,
                                     stiffness=stiffness, damping=2.0, tip_p=self.tip)
        self.g = np.array([0.0, 9.81, 0.0])
        self.T_p_s = np.eye(4)
        self.T_p_s[1, 3] = self.tip[1] - 0.05  # the sensor 5 cm above the transducer face
        self.T_s_pc = se3.inv(self.T_p_s) @ fm.contact_frame(self.tip)
        self.com_s = np.array([0.0, 0.03, 0.0])
        self.mass = 0.3
        self.sensor = fm.ForceTorqueSensor(mass=self.mass, com_s=self.com_s, force_noise=noise,
                                           g_world=self.g, seed=seed)
        self.H_star = np.array([0.0, force, 0.0, 0.0, 0.0, 0.0])
        self.gain = gain
        self.k_hat = stiffness
        self.last_force = 0.0
        self.v_prev = np.zeros(6)

    def fuse(self, T_p, v_vision, T_world=None, v_rel=None):
        """The fused twist (6,) for the probe at ``T_p`` (in the frame of the skin plane).

        T_world : the probe pose in the world (gravity; default ``T_p``, a static tissue);
        v_rel : the probe twist relative to the tissue over the last period (damping;
        default the last fused twist).
        """
        return self.law(self.measure(T_p, T_world, v_rel), v_vision)

    def measure(self, T_p, T_world=None, v_rel=None) -> np.ndarray:
        """The contact wrench (6,) at the contact point as the controller measures it: F/T
        sensor reading, gravity compensated, moved to the contact point (eq. 32–33)."""
        fm = self.fm
        H_pc = self.model.wrench(T_p, self.v_prev if v_rel is None else v_rel)
        R_s = ((T_p if T_world is None else T_world) @ self.T_p_s)[:3, :3]
        H_s = self.sensor.measure(R_s, H_pc, self.T_s_pc)
        H = fm.contact_wrench(H_s, self.T_s_pc, R_s, self.mass, self.com_s, self.g)
        self.last_force = float(H[1])
        return H

    def law(self, H, v_vision) -> np.ndarray:
        """Eq. 34–35: y_p from the force law on the measured wrench H, the rest from vision."""
        fm = self.fm
        v = fm.fuse(fm.force_control_velocity(H, self.H_star, self.gain, self.k_hat), v_vision)
        self.v_prev = v
        return v

    def acquisition_state(self, T_p) -> tuple[float, float]:
        """(force N, in-plane tilt rad) of the probe at ``T_p`` on the skin, for the imaging
        effects (:meth:`~sonoservo.features.sensor.Sensor.set_acquisition`; static, no noise)."""
        from sonoservo.imaging.effects import contact_state

        return contact_state(self.model, T_p)

    def depth_change(self) -> float:
        """The probe's y displacement relative to the skin (m, + = deeper) since it was at the
        set-point force, from the last measured force: (F − F*)/k̂."""
        return (self.last_force - float(self.H_star[1])) / self.k_hat
