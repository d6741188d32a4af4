"""Benchmark stages of whole servo iterations (registered into :mod:`sonoservo.bench.stages`).

One iteration is :meth:`sonoservo.servo.IntensityServo.step` itself, the iteration every loop
calls: render the probe's frames at the current pose, features and 3-D gradient, the fused
normal equations of L̂, the 6×6 solve, saturation, the stop tests; then the pose update. The pose moves
back and forth by a small twist so that the on-line estimator sees real motion and
takes samples as in a run.
"""

from __future__ import annotations

import numpy as np

from sonoservo import se3
from sonoservo.bench.stages import BenchContext, StageRun, register_stage
from sonoservo.servo.servo import IntensityServo, ServoConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.features.sensor import FeatureConfig, make_sensor

__all__ = ["servo_iteration_setup"]


def servo_iteration_setup(kind: str, gradient: str, probe_factory=None):
    """A stage setup timing one :meth:`IntensityServo.step` (+ the pose update of a free
    probe) for ``kind`` / ``gradient``, past the on-line estimator's open-loop start."""

    def setup(ctx: BenchContext) -> StageRun:
        key = ("volumes", id(ctx.volume))
        volumes = ctx.extras.setdefault(key, {})
        probe = probe_factory() if probe_factory else None
        fc = FeatureConfig(gradient=gradient)
        if probe is None:
            probe = {"2d": Probe2D, "motorized": MotorizedProbe, "matrix": MatrixProbe}[kind]()
        sensor = make_sensor(ctx.volume, kind, fc, probe=probe)
        sensor._volumes.update(volumes)
        sensor.set_sigma(fc.smoothing[0])
        volumes.update(sensor._volumes)
        # a run that never stops: the stage times the iteration, not a task
        servo = IntensityServo(sensor, ServoConfig(stop=StopConfig(max_iter=10**9, stall_patience=10**9,
                                                                   diverge_patience=10**9)))
        servo.schedule = None   # stay at the first σ
        servo.set_desired(np.eye(4))
        T0 = se3.pose_from_mm_deg([1.0, -1.0, 0.5, 1.0, -1.0, 1.0])
        # ±0.3 mm elevation and 0.1° back and forth: the estimator takes samples
        steps = [se3.exp_twist(np.array([0.0, 0.0, d, 0.0, 0.0, np.deg2rad(0.1) * np.sign(d)]))
                 for d in (0.3e-3, -0.3e-3)]
        state = {"T": T0, "prev": None, "k": 0}

        def iteration():
            T = state["T"]
            odo = None if state["prev"] is None else se3.inv(state["prev"]) @ T
            cmd = servo.step(T, odometry=odo)
            T @ se3.exp_twist(cmd.twist * 0.04)  # the integration of a free-flying probe
            state["prev"] = T
            state["k"] += 1
            state["T"] = T0 @ steps[state["k"] % 2]
            return cmd

        for _ in range(servo.n_open + 2):   # past the open-loop start: the closed-loop iteration
            iteration()
        return StageRun(iteration, None, samples=sensor.n_features, reference_name="")

    return setup


register_stage("servo iteration 2-D, on-line gradient", servo_iteration_setup("2d", "online"),
               target_ms=1.0, description="render ROI (+8 px margin), 2-D Sobel + keyframe LS gz, "
                                          "normal equations, solve, update (the paper's Fig. 6 e–f loop)")
register_stage("servo iteration 2-D, 3-D filters", servo_iteration_setup("2d", "filters"),
               target_ms=1.0, description="render ROI + 2 parallel slices, 3×3×3 Sobel, normal equations, "
                                          "solve, update")
register_stage("servo iteration motorized, 5 frames", servo_iteration_setup("motorized", "weighted"),
               description="render 5 tilted frames, 5×5×5 weighted filters, normal equations, solve, update")
register_stage("servo iteration matrix 80×60×41", servo_iteration_setup("matrix", "filters"),
               target_ms=5.0, description="render the voxel block (+1 margin), 3-D Sobel, eq. 29 normal "
                                          "equations, solve, update")
