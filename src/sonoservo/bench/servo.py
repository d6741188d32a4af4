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
from sonoservo.servo.robust import RobustConfig
from sonoservo.servo.servo import IntensityServo, ServoConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.features.sensor import DEFAULT_SMOOTHING, FeatureConfig, Sensor

__all__ = ["servo_iteration_setup"]


def _servo_loop(ctx: BenchContext, kind: str, gradient: str, probe, robust: RobustConfig | None, moments: int = 0):
    """One closed-loop iteration callable (and the sensor) of a servo that never stops; with
    ``moments`` the coarse level (8 mm of an 8 → 4 schedule that never moves on) servos them."""
    key = ("volumes", id(ctx.volume))
    volumes = ctx.extras.setdefault(key, {})
    if probe is None:
        probe = {"2d": Probe2D, "motorized": MotorizedProbe, "matrix": MatrixProbe}[kind]()
    fc = (FeatureConfig(gradient=gradient, smoothing=DEFAULT_SMOOTHING[:1]) if not moments   # one σ: no schedule
          else FeatureConfig(gradient=gradient, smoothing=DEFAULT_SMOOTHING, coarse_moments=moments,
                             c2f_patience=10**9))   # the coarse level, kept
    sensor = Sensor(ctx.volume, probe, fc, volumes=volumes)   # the smoothed volume made once per run
    # a run that never stops: the stage times the iteration, not a task
    servo = IntensityServo(sensor, ServoConfig(stop=StopConfig(max_iter=10**9, stall_patience=10**9,
                                                               diverge_patience=10**9),
                                               robust=robust or RobustConfig()))
    servo.set_desired(np.eye(4))
    T = se3.pose_from_mm_deg([1.0, -1.0, 0.5, 1.0, -1.0, 1.0])
    prev = None
    # the open-loop start moves the probe as commanded: the on-line estimator learns gz
    for _ in range(servo.n_open):
        cmd = servo.step(T, odometry=None if prev is None else se3.inv(prev) @ T)
        prev, T = T, T @ se3.exp_twist(cmd.twist * 0.04)
    # then ±0.25 mm elevation and 0.1° back and forth around that pose: the closed-loop
    # iteration of a run between two gz samples (the motion stays below the sample threshold)
    T0 = T
    steps = [se3.exp_twist(np.array([0.0, 0.0, d, 0.0, 0.0, np.deg2rad(0.1) * np.sign(d)]))
             for d in (0.25e-3, -0.25e-3)]
    state = {"T": T0 @ steps[0], "prev": prev, "k": 0}

    def iteration():
        T = state["T"]
        prev = state["prev"]
        cmd = servo.step(T, odometry=None if prev is None else se3.inv(prev) @ T)
        T @ se3.exp_twist(cmd.twist * 0.04)  # the integration of a free-flying probe
        state["prev"] = T
        state["k"] += 1
        state["T"] = T0 @ steps[state["k"] % 2]
        return cmd

    for _ in range(2):
        if iteration().stop:   # a stopped servo computes no law: that would time nothing real
            raise RuntimeError(f"bench stage {kind}/{gradient}: the servo stopped: "
                               "the stage must time a closed-loop iteration")
    return iteration, sensor


def servo_iteration_setup(kind: str, gradient: str, probe_factory=None, robust: RobustConfig | None = None,
                          moments: int = 0):
    """A stage setup timing one closed-loop :meth:`IntensityServo.step` (+ the pose update of a
    free probe) for ``kind`` / ``gradient``, after the on-line estimator's open-loop start.
    With ``robust`` (weights, intensity model) or ``moments`` (the coarse levels' photometric
    moments) the reference is the paper's iteration of the same case in the same run (its
    ``speedup`` is then plain / that one)."""

    def setup(ctx: BenchContext) -> StageRun:
        make = probe_factory or (lambda: None)
        ours, sensor = _servo_loop(ctx, kind, gradient, make(), robust, moments)
        if robust is None and not moments:
            return StageRun(ours, None, samples=sensor.n_features, reference_name="")
        plain, _ = _servo_loop(ctx, kind, gradient, make(), None)
        return StageRun(ours, plain, samples=sensor.n_features, reference_name="plain iteration")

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
register_stage("2-D on-line + tukey+confidence weights",
               servo_iteration_setup("2d", "online", robust=RobustConfig(weights="tukey+confidence")),
               description="the 2-D on-line iteration with Tukey (MAD) × confidence-map weights; "
                           "reference: the plain iteration in the same run")
register_stage("2-D on-line + affine intensity model",
               servo_iteration_setup("2d", "online", robust=RobustConfig(intensity="affine")),
               description="the 2-D on-line iteration with the gain/offset eliminated from the law; "
                           "reference: the plain iteration in the same run")
register_stage("2-D 3-D filters + coarse moments K=6",
               servo_iteration_setup("2d", "filters", moments=6),
               description="the 2-D filters iteration at the coarse level servoing the 28 photometric moments "
                           "(docs/MODEL.md §6.6); reference: the plain iteration in the same run")
