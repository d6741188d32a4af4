"""A simulated freehand sweep of a volume, and the prior volume reconstructed from it
(docs/GLOBAL.md §1).

A 2-D probe (:class:`~sonoservo.imaging.probes.Probe2D`) is moved along its elevation axis
z_p, ``length`` metres centred on the pose ``center`` (F_v of the swept volume), one image
every ``step`` metres. The hand is not a robot: the true path carries slow random tilts
(θu about the probe axes, standard deviation ``tilt_sigma``) and a slow in-plane drift
(``jitter_sigma``), both smooth (a Gaussian-filtered white noise whose correlation length is
``correlation`` frames). The tracker records each pose with white noise ``tracker_noise``
(σ_t m, σ_r rad, in the probe frame, ``T · exp(n)``). The images are rendered (Catmull–Rom,
:func:`~sonoservo.imaging.render.render_frames`) and rounded to 8-bit grey levels.

The sequence is a PLUS :class:`~sonoservo.bridges.plus_sequence.Sequence` whose
``ProbeToReference`` transforms are the *tracked* poses in the swept volume's world frame
(``volume.T_world_volume · T_vol_probe``) and whose ``ImageToProbe`` is this project's centred
pixel → probe map; :func:`reconstruct_prior` turns it into a volume with the PLUS-style
reconstruction (:func:`~sonoservo.bridges.reconstruct.reconstruct_volume`), so the prior holds
the sweep's mismatch: pose noise, elevation sampling, filled holes, and (for the embedded
phantom, rendered with another speckle seed) different speckle.
:func:`prior_to_volume` gives the pose of the prior's frame in the swept volume's frame.

>>> from sonoservo.imaging.phantom import default_phantom
>>> from sonoservo.imaging.probes import Probe2D
>>> vol = default_phantom("small")
>>> cfg = SweepConfig(probe=Probe2D(width=80, height=80, roi_size=(40, 40)), length=0.02, step=1e-3)
>>> prior, sweep = sweep_prior(vol, cfg)
>>> sweep.sequence.n_frames, prior.data.shape[0] > 20
(21, True)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sonoservo import se3
from sonoservo.bridges.plus_sequence import Sequence, SequenceError, image_to_probe_centered
from sonoservo.bridges.reconstruct import reconstruct_volume
from sonoservo.imaging.probes import Probe2D, scaled_probes
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume

__all__ = ["SweepConfig", "SweepResult", "SweepError", "simulate_sweep", "reconstruct_prior", "sweep_prior",
           "prior_to_volume", "volume_ncc"]


class SweepError(ValueError):
    """A sweep that cannot be simulated (outside the volume, bad settings); names the problem."""


@dataclass
class SweepConfig:
    """A freehand sweep (SI units).

    probe : the 2-D probe (default: the paper's 250 × 250 pixels of 0.6 mm).
    center : (6,) pose vector (t m, θu rad) of the middle of the sweep in F_v.
    length : m swept along z_p (centred on ``center``); step : m between two images.
    tilt_sigma : rad, standard deviation of the hand's slow tilts (each θu component).
    jitter_sigma : m, standard deviation of the hand's slow drift along x_p and y_p.
    correlation : frames, correlation length of the tilts and drift.
    tracker_noise : (σ_t m, σ_r rad) white noise on each tracked pose.
    spacing : m, voxel size of the reconstruction (None: the probe's pixel size).
    fill_holes : radius (voxels) of the gaps the reconstruction fills.
    max_outside : largest fraction of an image allowed outside the volume.
    seed : of the hand's path and of the tracker noise.
    """

    probe: Probe2D = field(default_factory=Probe2D)
    center: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    length: float = 0.08
    step: float = 0.5e-3
    tilt_sigma: float = float(np.deg2rad(2.0))
    jitter_sigma: float = 0.5e-3
    correlation: float = 10.0
    tracker_noise: tuple = (0.2e-3, float(np.deg2rad(0.2)))
    spacing: float | None = None
    fill_holes: int = 2
    max_outside: float = 0.5
    seed: int = 0

    def __post_init__(self):
        if getattr(self.probe, "kind", None) != "2d":
            raise SweepError(f"a sweep needs a 2-D probe (Probe2D), got {type(self.probe).__name__}")
        c = np.asarray(self.center, float)
        if c.shape != (6,) or not np.all(np.isfinite(c)):
            raise SweepError(f"center must be 6 finite numbers (t m, θu rad), got {self.center!r}")
        for name in ("length", "step", "correlation"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise SweepError(f"{name} must be > 0, got {v!r}")
        if self.length / self.step > 20000:
            raise SweepError(f"length/step = {self.length / self.step:.0f} images: at most 20000")
        if self.step > self.length:
            raise SweepError(f"step {self.step * 1e3:g} mm is longer than the sweep ({self.length * 1e3:g} mm): "
                             "one image is no sweep to reconstruct a volume from")
        tn = np.atleast_1d(np.asarray(self.tracker_noise, float))
        if tn.shape != (2,) or not np.all(np.isfinite(tn)) or np.any(tn < 0):
            raise SweepError(f"tracker_noise must be (σ_t m, σ_r rad) ≥ 0, got {self.tracker_noise!r}")
        for name in ("tilt_sigma", "jitter_sigma"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise SweepError(f"{name} must be ≥ 0, got {v!r}")
        if self.tilt_sigma > np.deg2rad(30.0):   # a hand's slow tilts; beyond it they wrap round
            raise SweepError(f"tilt_sigma must be at most 30° (a hand's slow tilts), got "
                             f"{np.rad2deg(self.tilt_sigma):.3g}°")
        if np.any(tn > (0.01, np.deg2rad(10.0))):
            raise SweepError(f"tracker_noise must be at most (10 mm, 10°), got ({tn[0] * 1e3:.3g} mm, "
                             f"{np.rad2deg(tn[1]):.3g}°)")
        if self.spacing is not None and not (np.isfinite(self.spacing) and self.spacing > 0):
            raise SweepError(f"spacing must be > 0 m, got {self.spacing!r}")
        if not 0 < self.max_outside <= 1:
            raise SweepError(f"max_outside must be in (0, 1], got {self.max_outside!r}")

    @property
    def n_frames(self) -> int:
        return int(np.floor(self.length / self.step + 1e-9)) + 1


@dataclass
class SweepResult:
    """A simulated sweep: the PLUS sequence, the true and tracked probe poses (n, 4, 4) in F_v
    of the swept volume, and the fraction of each image outside the volume (n,)."""

    sequence: Sequence
    true_poses: np.ndarray
    tracked_poses: np.ndarray
    outside: np.ndarray


def _smooth_noise(rng, n: int, dims: int, sigma: float, corr: float) -> np.ndarray:
    """(n, dims) smooth Gaussian noise of standard deviation ``sigma`` (correlation ``corr`` samples)."""
    from scipy.ndimage import gaussian_filter1d

    if sigma == 0 or n == 0:
        return np.zeros((n, dims))
    w = gaussian_filter1d(rng.standard_normal((n + int(8 * corr), dims)), corr, axis=0, mode="wrap")[:n]
    return w / max(float(np.std(w)), 1e-12) * sigma


def sweep_poses(config: SweepConfig) -> tuple[np.ndarray, np.ndarray]:
    """The hand's true poses and the tracker's readings, each (n, 4, 4) in F_v (m).

    >>> true, tracked = sweep_poses(SweepConfig(length=0.01, step=1e-3))
    >>> true.shape, bool(np.abs(true[-1, 2, 3] - true[0, 2, 3] - 0.01) < 2e-3)
    ((11, 4, 4), True)
    """
    cfg = config
    rng = np.random.default_rng(cfg.seed)
    n = cfg.n_frames
    z = np.linspace(-cfg.length / 2, cfg.length / 2, n)
    tilt = _smooth_noise(rng, n, 3, cfg.tilt_sigma, cfg.correlation)
    drift = _smooth_noise(rng, n, 2, cfg.jitter_sigma, cfg.correlation)
    T_c = se3.pose_from_vector(np.asarray(cfg.center, float))
    st, sr = (float(x) for x in cfg.tracker_noise)
    true = np.empty((n, 4, 4))
    tracked = np.empty((n, 4, 4))
    for i in range(n):
        T = T_c @ se3.pose_from_vector([drift[i, 0], drift[i, 1], z[i], 0, 0, 0]) \
            @ se3.pose_from_vector([0, 0, 0, *tilt[i]])
        true[i] = T
        noise = np.concatenate([rng.normal(0, st, 3), rng.normal(0, sr, 3)]) if st + sr > 0 else np.zeros(6)
        tracked[i] = T @ se3.exp_twist(noise)
    return true, tracked


def _smaller_image_hint(volume, poses, probe, max_outside) -> str:
    """', or --image-size WxH --roi-size WxH (a fitting probe)': the largest image of the same pixel
    size, every side scaled by one factor (0.95 … 0.05), that keeps every image of the sweep within
    ``max_outside``; '' when none does (the sweep itself is too long)."""
    for cand, text in scaled_probes(probe):
        fr = cand.frames(full=True)
        if all(render_frames(volume, T, fr).outside <= max_outside for T in poses):
            return f", or a smaller image: {text} keeps every image within that limit"
    return ""


def simulate_sweep(volume: Volume, config: SweepConfig | None = None) -> SweepResult:
    """Render a freehand sweep of ``volume`` (module docstring) into a PLUS sequence.

    Raises :class:`SweepError` when an image falls more than ``max_outside`` outside the volume.

    >>> from sonoservo.imaging.phantom import default_phantom
    >>> cfg = SweepConfig(probe=Probe2D(width=60, height=60, roi_size=(30, 30)), length=0.01, step=1e-3)
    >>> s = simulate_sweep(default_phantom("small"), cfg)
    >>> s.sequence.frames.shape, sorted(s.sequence.transforms)
    ((11, 60, 60), ['ImageToProbe', 'ProbeToReference'])
    """
    cfg = config or SweepConfig()
    if not isinstance(volume, Volume):
        raise SweepError(f"volume must be a sonoservo Volume, got {type(volume).__name__}")
    true, tracked = sweep_poses(cfg)
    probe = cfg.probe
    frames = probe.frames(full=True)
    imgs = np.empty((true.shape[0], probe.height, probe.width), np.uint8)
    outside = np.empty(true.shape[0])
    buf = np.empty((1, probe.height, probe.width), np.float32)
    for i, T in enumerate(true):
        r = render_frames(volume, T, frames, out=buf)
        outside[i] = r.outside
        imgs[i] = np.clip(np.rint(r.images[0]), 0, 255).astype(np.uint8)
    bad = np.flatnonzero(outside > cfg.max_outside)
    if bad.size:
        i = int(bad[0])
        p = se3.mm_deg_from_pose(true[i])
        ext = volume.extent * 1e3
        raise SweepError(f"the sweep leaves the volume: image {i} of {len(true)} (at {np.round(p[:3], 1).tolist()} mm) "
                         f"is {outside[i]:.0%} outside the {ext[0]:.0f} x {ext[1]:.0f} x {ext[2]:.0f} mm volume "
                         f"(max_outside {cfg.max_outside:.0%}); shorten the sweep or move its centre"
                         + _smaller_image_hint(volume, true, probe, cfg.max_outside))
    Tw = volume.T_world_volume
    seq = Sequence(imgs, {"ProbeToReference": Tw @ tracked,
                          "ImageToProbe": image_to_probe_centered(probe.width, probe.height, probe.pixel_size)},
                   timestamps=np.arange(len(true)) * 0.05, pixel_spacing=np.array(probe.pixel_size),
                   header={"UltrasoundImageOrientation": "MF", "UltrasoundImageType": "BRIGHTNESS"},
                   source=f"sweep of {volume.source}")
    return SweepResult(seq, true, tracked, outside)


def reconstruct_prior(sequence: Sequence, spacing: float = 0.6e-3, fill_holes: int = 2, **kw) -> Volume:
    """The prior volume of a tracked sequence (``ProbeToReference`` and ``ImageToProbe``, or
    ``image_to_probe=`` in ``kw``): :func:`~sonoservo.bridges.reconstruct.reconstruct_volume`
    at ``spacing`` (m), its origin placing it in the reference frame. Raises
    :class:`~sonoservo.bridges.plus_sequence.SequenceError` for a sequence without transforms."""
    if not sequence.transforms:
        raise SequenceError(f"{sequence.source}: the sequence holds no transform (a tracked sweep needs a "
                            "ProbeToReference or ProbeToTracker transform per frame)")
    try:
        return reconstruct_volume(sequence, spacing=spacing, fill_holes=fill_holes, **kw)
    except KeyError as exc:   # a transform that the sequence cannot form
        raise SequenceError(str(exc).strip("'\"")) from None


def sweep_prior(volume: Volume, config: SweepConfig | None = None,
                render_volume: Volume | None = None) -> tuple[Volume, SweepResult]:
    """Simulate a sweep of ``render_volume`` (default ``volume``: pass the phantom of another
    speckle seed, same grid) and reconstruct it: ``(prior, sweep)``. The prior's frame is placed
    in ``volume``'s by :func:`prior_to_volume`."""
    cfg = config or SweepConfig()
    src = volume if render_volume is None else render_volume
    if render_volume is not None and (render_volume.data.shape != volume.data.shape
                                      or not np.allclose(render_volume.spacing, volume.spacing)):
        raise SweepError("render_volume must have the grid of volume (same shape and spacing)")
    sweep = simulate_sweep(src, cfg)
    sp = cfg.spacing if cfg.spacing is not None else float(min(cfg.probe.pixel_size))
    prior = reconstruct_prior(sweep.sequence, spacing=sp, fill_holes=cfg.fill_holes)
    return prior, sweep


def prior_to_volume(volume: Volume, prior: Volume) -> np.ndarray:
    """``T_vol_prior`` (4×4, m): the prior's frame F_v in ``volume``'s F_v, both files' world
    frames being the same (true of a sweep simulated here: its reference is the volume's world).

    >>> v = Volume(np.zeros((5, 5, 5), np.float32), (1e-3, 1e-3, 1e-3))
    >>> p = Volume(np.zeros((3, 5, 5), np.float32), (1e-3, 1e-3, 1e-3))
    >>> prior_to_volume(v, p)[:3, 3].round(4).tolist()
    [0.0, 0.0, -0.001]
    """
    return se3.inv(volume.T_world_volume) @ prior.T_world_volume


def volume_ncc(volume: Volume, prior: Volume, mask_nonzero: bool = True) -> float:
    """Normalised cross-correlation of ``prior`` with ``volume`` resampled on the prior's grid
    (trilinear), over the prior's non-zero voxels (all voxels without ``mask_nonzero``).

    >>> v = Volume(np.random.default_rng(0).random((6, 7, 8)).astype(np.float32), (1e-3,) * 3)
    >>> round(volume_ncc(v, v), 6)
    1.0
    """
    from scipy.ndimage import map_coordinates

    T = se3.inv(volume.T_world_volume) @ prior.T_world_volume   # prior F_v → volume F_v
    nx, ny, nz = prior.shape_xyz
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    p = prior.point_from_index(np.stack([i, j, k], -1).reshape(-1, 3))
    q = p @ T[:3, :3].T + T[:3, 3]
    idx = volume.index_from_point(q)
    a = map_coordinates(volume.data, [idx[:, 2], idx[:, 1], idx[:, 0]], order=1, mode="constant", cval=0.0)
    b = prior.data.reshape(-1).astype(np.float64)
    m = (b != 0) if mask_nonzero else np.ones(b.shape, bool)
    a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0
