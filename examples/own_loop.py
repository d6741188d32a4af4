"""Your own control loop around :class:`~sonoservo.servo.IntensityServo` with a simulated probe.

The embedded default phantom, the paper's 2-D probe with the on-line gradient estimator (the
default coarse-to-fine pre-filter, 8 then 4 mm), a free-flying probe started at the Fig. 6
error (10, −8, 10 mm, −10, −10, 6°) from the desired pose; each period the servo measures the
probe's image, gets the probe's own motion since the last image as odometry (T_prev⁻¹·T) and
returns a twist, applied to the probe for one period until the servo says stop.

Run: ``python examples/own_loop.py`` (a few seconds once the phantom is cached). Exit status 0
when it converged below 0.1 mm and 0.1° on every axis, else 1.
"""

import sys

import numpy as np

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, make_sensor
from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.probes import Probe2D
from sonoservo.servo import IntensityServo, ServoConfig
from sonoservo.sim.carriers import FreeProbe

dt = 0.04                                                        # control period (s)
volume = default_phantom()                                       # 250×250×335 voxels, cached
start_mm_deg = (10, -8, 10, -10, -10, 6)                         # Fig. 6 start error
sensor = make_sensor(volume, "2d", FeatureConfig(gradient="online"), probe=Probe2D())
servo = IntensityServo(sensor, ServoConfig(period=dt))

T_desired = np.eye(4)                                            # the volume's centre
servo.set_desired(T_desired)                                     # s* at the desired pose
probe = FreeProbe(T_desired @ se3.pose_from_mm_deg(start_mm_deg))

T_prev = None
while True:
    T = probe.pose().copy()
    odometry = None if T_prev is None else se3.inv(T_prev) @ T  # the probe's own motion
    cmd = servo.step(T, odometry)
    if cmd.stop:
        break
    T_prev = T
    probe.step(cmd.twist, dt)

error = se3.mm_deg_from_pose(se3.inv(T_desired) @ probe.pose())
print(f"start error (mm, deg): {' '.join(f'{x:+.1f}' for x in start_mm_deg)}")
print(f"stop: {cmd.reason.value} ({cmd.message})")
print(f"iterations: {cmd.iteration + 1} ({(cmd.iteration + 1) * dt:.1f} s of servoing)")
print(f"final error (mm, deg): {' '.join(f'{x:+.4f}' for x in error)}")
print(f"final |t| max {np.abs(error[:3]).max():.4f} mm, |r| max {np.abs(error[3:]).max():.4f} deg")
ok = cmd.reason.value == "converged" and np.abs(error[:3]).max() < 0.1 and np.abs(error[3:]).max() < 0.1
sys.exit(0 if ok else 1)
