"""What ``sonoservo serve-sim`` simulates, without the network: its configuration
(:class:`SimServerConfig`), the rendered scene of a virtual 2-D probe (:class:`SimScene`), the
motion of the simulated probe under the received commands (``_Motion``, a
:class:`~sonoservo.sim.carriers.ProbeCarrier` integrating with a
:class:`~sonoservo.sim.carriers.FreeProbe`), and an in-process frame source
(:class:`LocalSimSource`). The server that streams them is :mod:`sonoservo.bridges.serve_sim`,
whose docstring describes the messages and the motion model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sonoservo import se3
from sonoservo.bridges.igtl_endpoints import IGTLFrame, centred_image_to_probe
from sonoservo.bridges.igtl_wire import IMAGE_NAME, _check_vec
from sonoservo.bridges.robot_base import clamp_twist, twist_base_to_probe
from sonoservo.sim.carriers import FreeProbe

__all__ = ["SimServerConfig", "SimScene", "LocalSimSource"]


def _vec6(name, v):
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 6 finite numbers (tx, ty, tz m, θu rad), got {v!r}")
    return a


@dataclass
class SimServerConfig:
    """What :class:`SimServer` simulates (SI units).

    pose : (6,) desired probe pose in the volume frame (t m, θu rad).
    initial_error : (6,) start offset in the desired probe frame (t m, θu rad):
        the probe starts at ``pose·exp(initial_error)``.
    desired_frames : frames of the stream, in each client session, that show the desired view
        before the probe is at the start pose (None: 1 with a non-zero initial error, else 0),
        for clients that take their first image as the target (``sonoservo run --desired
        first``, a viewer); the desired view is also always sent first, apart, as IMAGE
        ``DesiredImage``.
    rate : frames per second (Hz).
    intensity_noise : variance (grey²) of Gaussian pixel noise added to each frame.
    image_size : (W, H) pixels. pixel_size : (s_u, s_v) m.
    max_linear_speed, max_angular_speed : clamps on received twists (m/s, rad/s).
    duration : s of streaming from the first client (None: unbounded).
    max_frames : frames to stream (None: unbounded).
    linger : s to keep receiving (and applying) commands after the stream ends.
    integration : ``"realtime"`` or ``"step"``.
    dtype : ``"uint8"`` (grey levels rounded and clipped to 0..255, as a scanner) or ``"float32"``.
    seed : noise seed.
    client_timeout : s to wait for the first client (None: forever).
    once : end when the client disconnects (else wait for another one).
    command_log : path of a JSON-lines file recording every received command (None: off).
    igtl_version : OpenIGTLink header version of the messages sent: 1 (every OpenIGTLink
        release, PLUS-era peers) or 2 (OpenIGTLink 3; the IMAGE's message id is the frame counter).
    imaging : acquisition effects of the simulated scanner (``--imaging`` text of
        :func:`~sonoservo.imaging.effects_spec.parse_imaging`, e.g. ``"gain:step=6dB,at=1s"``;
        the time is that of the client session's stream), None for none.
    slicer : ``(host, port)`` of a 3D Slicer OpenIGTLinkIF server connector to publish the
        scene to (:class:`~sonoservo.bridges.igtl_endpoints.ScenePublisher`), None for none.
    """

    pose: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    initial_error: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    desired_frames: int | None = None
    rate: float = 25.0
    intensity_noise: float = 0.0
    image_size: tuple = (250, 250)
    pixel_size: tuple = (0.6e-3, 0.6e-3)
    max_linear_speed: float = 0.05
    max_angular_speed: float = float(np.deg2rad(30.0))
    duration: float | None = None
    max_frames: int | None = None
    linger: float = 0.0
    integration: str = "realtime"
    dtype: str = "uint8"
    seed: int = 0
    client_timeout: float | None = None
    once: bool = False
    command_log: str | None = None
    igtl_version: int = 1
    imaging: str | None = None
    slicer: tuple | None = None

    def __post_init__(self):
        self.pose = tuple(_vec6("pose", self.pose))
        self.initial_error = tuple(_vec6("initial_error", self.initial_error))
        if not (math.isfinite(self.rate) and 0 < self.rate <= 1000):
            raise ValueError(f"rate must be in (0, 1000] Hz, got {self.rate!r}")
        from sonoservo.sim.noise import MAX_VARIANCE

        if not (math.isfinite(self.intensity_noise) and 0 <= self.intensity_noise <= MAX_VARIANCE):
            raise ValueError(f"intensity_noise is a variance in grey², must be in [0, {MAX_VARIANCE:g}], "
                             f"got {self.intensity_noise!r}")
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be an integer ≥ 0, got {self.seed!r}")
        sz = tuple(self.image_size)
        if len(sz) != 2 or any(int(n) != n or not 3 <= n <= 4096 for n in sz):
            raise ValueError(f"image_size must be (W, H) integers in [3, 4096] pixels, got {self.image_size!r}")
        self.image_size = (int(sz[0]), int(sz[1]))
        ps = _check_vec("pixel_size", self.pixel_size, 2)
        if np.any(ps <= 0) or np.any(ps > 0.01):
            raise ValueError(f"pixel_size must be (s_u, s_v) in (0, 10 mm], got {self.pixel_size!r} m")
        self.pixel_size = (float(ps[0]), float(ps[1]))
        for nm in ("max_linear_speed", "max_angular_speed"):
            x = getattr(self, nm)
            if not (math.isfinite(x) and x > 0):
                raise ValueError(f"{nm} must be > 0, got {x!r}")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration must be > 0 s or None, got {self.duration!r}")
        if self.max_frames is not None and (int(self.max_frames) != self.max_frames or self.max_frames < 1):
            raise ValueError(f"max_frames must be an integer ≥ 1 or None, got {self.max_frames!r}")
        if not (math.isfinite(self.linger) and self.linger >= 0):
            raise ValueError(f"linger must be ≥ 0 s, got {self.linger!r}")
        if self.desired_frames is None:
            self.desired_frames = 1 if any(x != 0 for x in self.initial_error) else 0
        if int(self.desired_frames) != self.desired_frames or not 0 <= self.desired_frames <= 10_000:
            raise ValueError(f"desired_frames must be an integer in [0, 10000] or None, got {self.desired_frames!r}")
        self.desired_frames = int(self.desired_frames)
        if self.integration not in ("realtime", "step"):
            raise ValueError(f"integration must be 'realtime' or 'step', got {self.integration!r}")
        if self.dtype not in ("uint8", "float32"):
            raise ValueError(f"dtype must be 'uint8' or 'float32', got {self.dtype!r}")
        if self.client_timeout is not None and not (self.client_timeout > 0):
            raise ValueError(f"client_timeout must be > 0 s or None, got {self.client_timeout!r}")
        if self.igtl_version not in (1, 2):
            raise ValueError(f"igtl_version must be 1 or 2, got {self.igtl_version!r}")
        if self.imaging in ("", "none"):
            self.imaging = None
        if self.imaging is not None:
            from sonoservo.imaging.effects_spec import parse_imaging

            parse_imaging(self.imaging)  # ValueError naming what cannot be read

    @property
    def desired_pose(self) -> np.ndarray:
        """T_volume_probe* (4×4, m)."""
        return se3.pose_from_vector(np.asarray(self.pose))

    @property
    def start_pose(self) -> np.ndarray:
        """T_volume_probe at the start of the servo (4×4, m)."""
        return self.desired_pose @ se3.pose_from_vector(np.asarray(self.initial_error))



class SimScene:
    """Renders the full frames of a virtual linear 2-D probe in a volume.

    Parameters
    ----------
    volume : :class:`~sonoservo.imaging.volume.Volume`.
    image_size : (W, H) pixels. pixel_size : (s_u, s_v) m.
    intensity_noise : variance (grey²) of additive Gaussian noise; seed : its seed.
    dtype : ``"uint8"`` or ``"float32"`` frames.
    """

    def __init__(self, volume, image_size=(250, 250), pixel_size=(0.6e-3, 0.6e-3),
                 intensity_noise: float = 0.0, seed: int = 0, dtype: str = "uint8", imaging: str | None = None):
        from sonoservo.imaging.probes import Probe2D
        from sonoservo.sim.noise import IntensityNoise

        W, H = (int(x) for x in image_size)
        self.volume = volume
        self.probe = Probe2D(width=W, height=H, pixel_size=tuple(pixel_size),
                             roi_size=(min(100, W), min(150, H)))
        self.frames = self.probe.frames(full=True)
        self.pixel_size = tuple(float(s) for s in pixel_size)
        self.noise = IntensityNoise(intensity_noise, seed=seed) if intensity_noise > 0 else None
        self.dtype = dtype
        self._buf = np.empty((1, H, W), np.float32)
        self.outside = 0.0
        self.effects = self._bound = None
        if imaging not in (None, "", "none"):
            from sonoservo.imaging.effects_spec import parse_imaging

            self.effects = parse_imaging(imaging, seed=seed)
            self._bound = self.effects.bind(volume, self.probe, self.frames)
            f = self._bound.frames
            self._ebuf = np.empty((f.n_frames, f.nv, f.nu), np.float32)

    def set_time(self, t: float) -> None:
        """The acquisition time (s) of the next frames, for the effects (a gain step at t)."""
        if self.effects is not None:
            self.effects.set_state(t)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self._buf.shape[1:]

    def render(self, T) -> np.ndarray:
        """The frame [v, u] at probe pose ``T`` (4×4, volume frame, m); sets ``outside``."""
        from sonoservo.imaging.render import render_frames

        T = np.asarray(T, float)
        if self._bound is not None:
            r = render_frames(self.volume, T, self._bound.frames, out=self._ebuf)
            img = self._bound.apply(r.images, T, self._buf)[0]
        else:
            r = render_frames(self.volume, T, self.frames, out=self._buf)
            img = r.images[0]
        self.outside = float(r.outside)
        if self.noise is not None:
            img = self.noise.apply(img, inplace=True)
        if self.dtype == "uint8":
            return np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return img.copy()


class _Motion:
    """The simulated probe: pose, held twist or target, speed clamps (see the module doc of
    :mod:`sonoservo.bridges.serve_sim`).

    The pose is integrated by a :class:`~sonoservo.sim.carriers.FreeProbe` (:attr:`probe`);
    :meth:`pose` and :meth:`step` make this a :class:`~sonoservo.sim.carriers.ProbeCarrier`
    (``step(v, dt)`` moves the probe at once by ``T·exp(dt·v)``, unclamped, leaving the held
    twist or target as it is).
    """

    def __init__(self, T, cfg: SimServerConfig):
        self.probe = FreeProbe(T)
        self.cfg = cfg
        self.v = np.zeros(6)
        self.v_until: float | None = None   # time the held twist expires (None: never)
        self.target: np.ndarray | None = None
        self.t_last: float | None = None

    @property
    def T(self) -> np.ndarray:
        """The probe pose T_volume_probe (4×4, m), the :class:`FreeProbe`'s own array."""
        return self.probe.T

    @T.setter
    def T(self, T) -> None:
        self.probe.T = np.array(T, dtype=float)

    def pose(self) -> np.ndarray:
        """A copy of the probe pose (4×4, m)."""
        return self.probe.T.copy()

    def step(self, v, dt: float) -> np.ndarray:
        """Move the probe by the probe-frame twist ``v`` (m/s, rad/s) for ``dt`` s:
        ``T ← T·exp(dt·v)``; returns the new pose."""
        return self.probe.step(v, dt)

    def advance(self, t: float) -> None:
        """Integrate the held twist (or move towards the target) up to time ``t`` (s)."""
        if self.t_last is None:
            self.t_last = t
            return
        h = t - self.t_last
        self.t_last = t
        if h <= 0:
            return
        c = self.cfg
        if self.target is not None:
            xi = se3.log_pose(se3.inv(self.T) @ self.target)
            xi = clamp_twist(xi, c.max_linear_speed * h, c.max_angular_speed * h)
            self.step(xi, 1.0)  # the clamped displacement along the geodesic
            return
        if self.v_until is not None:
            h = min(h, max(0.0, self.v_until - (t - h)))
        if h > 0 and np.any(self.v):
            self.step(self.v, h)

    def command(self, cmd, t: float) -> None:
        """Apply a decoded :class:`~sonoservo.bridges.igtl.Command` received at time ``t``."""
        c = self.cfg
        if c.integration == "realtime":
            self.advance(t)
        if cmd.kind == "pose":
            self.target = np.array(cmd.pose, float)
            self.v = np.zeros(6)
            if c.integration == "step":
                self.T = self.target.copy()
            return
        v = np.asarray(cmd.twist, float)
        if cmd.frame == "base":
            v = twist_base_to_probe(self.T, v)
        v = clamp_twist(v, c.max_linear_speed, c.max_angular_speed)
        self.target = None
        if c.integration == "step":
            d = cmd.duration if cmd.duration is not None else 1.0 / c.rate
            self.step(v, d)
            self.v = np.zeros(6)
            return
        self.v = v
        self.v_until = None if cmd.duration is None else t + float(cmd.duration)

    def stop(self) -> None:
        self.v = np.zeros(6)
        self.target = None


# ---------------------------------------------------------------------------------------
# an in-process source (no network): frames rendered at a robot's pose
# ---------------------------------------------------------------------------------------
class LocalSimSource:
    """A frame source for :func:`sonoservo.tasks.live.run_live` without a network: each
    :meth:`wait_frame` renders the scene at ``robot.pose()`` (a
    :class:`~sonoservo.bridges.robots.SimRobot`, whose base frame is the volume frame).

    ``max_frames`` : after that many frames :meth:`wait_frame` raises TimeoutError (the stream
    stopped). ``desired`` : 4×4 desired pose for :meth:`true_error` (None: unknown).
    ``frame_period`` : s between frames, the acquisition time of the scene's effects (frame n
    at n·frame_period; the desired frame at 0).
    """

    def __init__(self, scene: SimScene, robot, max_frames: int | None = None, desired=None,
                 frame_period: float = 0.04):
        self.scene = scene
        self.frame_period = float(frame_period)
        self.robot = robot
        self.max_frames = max_frames
        self.desired = None if desired is None else np.asarray(desired, float)
        self.n = 0
        self._errors: dict[int, np.ndarray] = {}

    def wait_frame(self, timeout: float = 1.0, newest: bool = True) -> IGTLFrame:
        if self.max_frames is not None and self.n >= self.max_frames:
            raise TimeoutError(f"no new frame (the local stream stopped after {self.max_frames})")
        T = self.robot.pose()
        self.scene.set_time(self.n * self.frame_period)
        f = self._frame_at(T, self.n)
        if self.desired is not None:
            self._errors = {self.n: se3.inv(self.desired) @ T}
        self.n += 1
        return f

    def desired_frame(self, timeout: float = 1.0) -> IGTLFrame:
        """The frame at the ``desired`` pose (TimeoutError when none was given)."""
        if self.desired is None:
            raise TimeoutError("this local source has no desired pose")
        self.scene.set_time(0.0)
        return self._frame_at(self.desired, -1)

    def _frame_at(self, T, n: int) -> IGTLFrame:
        img = self.scene.render(T).astype(np.float32)
        H, W = img.shape
        sx, sy = self.scene.pixel_size
        P = centred_image_to_probe(W, H, sx, sy)
        return IGTLFrame(img, np.array([sx, sy]), float(n), n, n, T, float(n), T @ P, IMAGE_NAME)

    def true_error(self, frame) -> np.ndarray | None:
        """T_desired⁻¹·T at ``frame`` (4×4, m), or None."""
        return self._errors.get(frame.index)

    def close(self) -> None:
        pass
