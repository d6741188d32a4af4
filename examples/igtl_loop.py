"""The same servo loop fed by OpenIGTLink frames: a ``serve-sim`` child process plays the
scanner, the tracker and the robot on a loopback port; this client receives its B-mode frames
(:class:`~sonoservo.bridges.igtl_endpoints.IGTLImageSource`), servos on the images alone with
the on-line gradient (odometry from the frames' ``ProbeToReference`` poses) and sends the twists
back (:class:`~sonoservo.bridges.robots.IGTLRobot`).

serve-sim shows the desired view in its first frame (``desired_frames = 1`` with a non-zero
initial error), then jumps to the start pose: the oldest frame is taken as the desired image.
It publishes the true pose error as TRANSFORM ``ErrorToDesired`` with each frame (simulation
only), which is reported here.

Run: ``python examples/igtl_loop.py`` (needs pyigtl; the embedded phantom, 160×160 frames,
about 10–20 s). Exit status 0 when it converged below 0.1 mm and 0.1° on every axis, else 1.
"""

import sys
import time

import numpy as np

from sonoservo import se3
from sonoservo.bridges.igtl_endpoints import IGTLImageSource
from sonoservo.bridges.robots import IGTLRobot
from sonoservo.bridges.serve_sim import ERROR_NAME, SimServerConfig, SimServerProcess
from sonoservo.features.sensor import FeatureConfig, Sensor
from sonoservo.servo import IntensityServo, ServoConfig
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig


def main() -> int:
    # the server runs in a 'spawn' child that imports this file again: all in main()
    dt = 0.04                                          # control period = the server's frame period
    start_mm_deg = (3.0, -2.0, 2.0, -3.0, -2.0, 2.0)   # start error from the desired pose
    # the embedded phantom, 160×160 uint8 frames of 0.6 mm at 25 Hz; each twist moves the
    # probe at once by exp(dt·v) ("step": independent of the timing of this client)
    server_cfg = SimServerConfig(initial_error=tuple(se3.vector_from_mm_deg(start_mm_deg)),
                                 image_size=(160, 160), rate=1 / dt, integration="step",
                                 duration=90.0, once=True)

    t0 = time.monotonic()
    with SimServerProcess(server_cfg, phantom_size="default", start_timeout=120.0) as server:
        source = IGTLImageSource("127.0.0.1", server.port, connect_timeout=10.0, pose_wait=0.02)
        robot = IGTLRobot(source=source)             # one connection for images and commands
        try:
            first = source.wait_frame(30.0, newest=False)   # the desired view
            # in-plane pre-filter σ = 4 mm, on-line gz, a centred 100×100 ROI
            sensor = Sensor.for_images(first.image.shape, first.spacing, FeatureConfig(smoothing=(4e-3,)),
                                       roi_size=(100, 100))
            # tighter stop tests than the defaults: the in-plane filter leaves the elevation
            # gradient less accurate, the last 0.1° needs a smaller residual twist
            stop = StopConfig(visual_tol=0.1, linear_tol=5e-6, angular_tol=np.deg2rad(0.005))
            servo = IntensityServo(sensor, ServoConfig(control=ControlConfig(gain=2.0), stop=stop, period=dt))
            servo.set_desired(first.image)
            T_prev = first.pose
            cmd = None
            while cmd is None or not cmd.stop:
                frame = source.wait_frame(5.0)
                odometry = se3.inv(T_prev) @ frame.pose     # measured probe motion since the last frame
                T_prev = frame.pose
                cmd = servo.step(frame.image, odometry)
                robot.send_twist(cmd.twist, "probe", dt=dt)  # a zero twist on the stop
            got = source.link.transform_at(ERROR_NAME, frame.timestamp, timeout=0.5)
            stats = server.stop()                    # before the client leaves (no broken pipe)
        finally:
            robot.close()
            source.close()

    error = se3.mm_deg_from_pose(got[0]) if got is not None else np.full(6, np.nan)
    h = servo.history
    print(f"serve-sim on 127.0.0.1:{server.port}: {first.image.shape[1]}×{first.image.shape[0]} frames of "
          f"{first.spacing[0] * 1e3:g} mm; ROI {sensor.probe.roi.width}×{sensor.probe.roi.height}")
    print(f"start error (mm, deg): {' '.join(f'{x:+.1f}' for x in start_mm_deg)}")
    print(f"stop: {cmd.reason.value} ({cmd.message})")
    print(f"iterations: {len(h)} ({int(h['open_loop'].sum())} open-loop), visual error "
          f"{h['visual_error'][0]:.2f} -> {cmd.visual_error:.3f} grey levels, {time.monotonic() - t0:.1f} s")
    if stats:   # the server's own account: its frames, commands and final pose error
        print(f"server: {stats['frames_sent']} frames sent, {stats['commands']} commands received, final "
              f"error {' '.join(f'{x:+.4f}' for x in stats['final_error'])}")
    print(f"final error (mm, deg): {' '.join(f'{x:+.4f}' for x in error)}  ({ERROR_NAME})")
    print(f"final |t| max {np.abs(error[:3]).max():.4f} mm, |r| max {np.abs(error[3:]).max():.4f} deg")
    ok = cmd.reason.value == "converged" and np.abs(error[:3]).max() < 0.1 and np.abs(error[3:]).max() < 0.1
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
