"""What a probe measures at a pose: the intensity features and their 3-D gradient.

A *sensor* ties a probe model, the volume and a gradient method together:
render (``render``) → optional intensity noise → Gaussian pre-filter → features s
(the ROI pixels, or the block voxels) → ∇I by the chosen estimator (``features``),
with every buffer allocated once. The control law then builds L̂ from (∇I, x, y, z)
(``interaction``).

Gradient methods (``FeatureConfig.gradient``):

=============  ======================  ==============================================
name           probes                  ∇I from
=============  ======================  ==============================================
``filters``    2d, matrix              3×3×3 Sobel on the current image and parallel
                                       images at ±dz (2d: rendered each iteration),
                                       3-D Sobel on the block (matrix)
``online``     2d                      2-D Sobel + sliding least squares on gz
``weighted``   motorized               tilted-frame filters divided by d(v) = ρ tan α
``unweighted`` motorized               the same with one constant step
``exact``      any                     the analytic gradient of the interpolant
                                       (reference; not available on a real scanner)
=============  ======================  ==============================================

Frame sources: a sensor made from a volume renders its frames at the probe pose it is given
(the simulator); one made by :meth:`Sensor.for_images` takes the B-mode images of a real
scanner (OpenIGTLink, PLUS files) instead: the same crop (ROI + the margins of the filters),
pre-filter, on-line estimator and :class:`Observation`. Its ``outside`` is the fraction of
"no echo" ROI pixels (at or below ``black_level``: out of the volume, lost contact).

Pre-filter (``FeatureConfig.prefilter``): ``"volume"`` smooths the volume once per σ
(3-D Gaussian, the fastest in simulation), ``"image"`` smooths each rendered frame
in-plane (what a real scanner pipeline does). σ = 0 gives the paper's raw intensities.

Acquisition effects (``effects``, an :class:`~sonoservo.imaging.effects.ImagingEffects`;
docs/MODEL.md §10): applied to every simulated frame the sensor renders (the central image,
the parallel or tilted stacks, the matrix block, :meth:`Sensor.full_image`), after the
render and before the noise and the pre-filter; :meth:`Sensor.set_acquisition` gives them the
time, the contact force and the tilt. External images get none. With ``effects=None`` the
sensor is what it was (one test per render).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sonoservo import features as ft  # the package re-exports prefilter, sobel, online
from sonoservo.features.multires import check_coarse_roi, level_probe
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D, check_scale, scaled_probes
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume

__all__ = ["FrameError", "DEFAULT_SMOOTHING", "desired_outside_message", "fitting_probe", "FeatureConfig", "Observation", "Sensor", "make_sensor", "GRADIENTS"]

GRADIENTS = {
    "2d": ("online", "filters", "exact"),
    "motorized": ("weighted", "unweighted", "exact"),
    "matrix": ("filters", "exact"),
}


#: default pre-filter schedule (m): σ = 8 mm until the visual error stops decreasing (or
#: the coarse task converges), then 4 mm (docs/METHOD.md §1 for the measurements)
DEFAULT_SMOOTHING = (8e-3, 4e-3)


@dataclass
class FeatureConfig:
    """How features and gradients are computed (SI units).

    smoothing : σ of the Gaussian pre-filter in m; a tuple is a coarse-to-fine
        schedule (non-increasing); (0,) = the paper's raw intensities. Default
        :data:`DEFAULT_SMOOTHING`, 8 then 4 mm: positioning starts coarse (wide basin)
        and finishes at 4 mm; tasks that start at the desired image (tracking, the live
        loop) use the finest σ of the schedule.
    prefilter : ``"volume"`` or ``"image"``.
    gradient : see the module table.
    elevation_step : dz (m) between the parallel images of the 2-D ``filters`` method
        (None → the in-plane pixel size s_y).
    n_parallel : 3 or 5 parallel images for the 2-D ``filters`` method.
    n_ls, beta, d0 : on-line estimator (window, forgetting factor, threshold distance m;
        ε = d0², None → one pixel).
    n_init, init_speed, init_return : open-loop elevation translation of the first n_init
        iterations (then, with init_return, as many back to the start)
        (m/s) that initialises the on-line estimator.
    online_reference : ``"keyframe"`` (ours: compare with the image at the last gz update)
        or ``"previous"`` (the paper read literally: consecutive images); see
        :class:`~sonoservo.features.online.OnlineGradientEstimator`.
    c2f_patience : iterations without progress before the schedule moves to the next σ.
    c2f_online : what the on-line estimator does at a level switch of the schedule:
        ``"carry"`` (default) keeps its gz map, rescaled by the ratio of the in-plane gradient
        RMS at the new and the old σ, drops the samples of the old σ and keeps the law
        closed-loop (no elevation motion: the switch does not leave the basin);
        ``"restart"`` starts it again from gz0 with the open-loop elevation motion (n_init
        periods out and back, 4 mm by default: the pose error grows by that much).
    c2f_excursion : with ``c2f_online="carry"``, the amplitude a (m) of the elevation
        excursion added to the law's twist over the three periods after a switch that comes
        before the coarse level converged (−a, +2a, −a:
        :func:`~sonoservo.servo.schedule.switch_excursion`), which gives the estimator one
        sample of 2a at the new σ; None → 0.6·d0 (2a = 1.2 d0, just above the sample
        threshold; 0.36 mm with 0.6 mm pixels), 0 → none (the carried map alone). A switch
        after a converged coarse level makes none (the pose is already within the stop
        tolerances: the excursion would only add a to the error to take back).
    coarse_roi : (width, height) pixels of the ROI at every level of the schedule coarser than
        its finest σ (2d and motorized probes; docs/METHOD.md §1d); never smaller than the
        probe's ROI, clipped to the image. The finest level keeps the probe's ROI (the final
        accuracy). None (default): the probe's ROI at every level.
    c2f_escalate, c2f_escalate_ratio : a σ (m) coarser than the schedule's first: a coarse level
        that stalls (no progress for c2f_patience iterations, or a local minimum) above
        c2f_escalate_ratio × its first visual error goes up to it once, then down again through
        the level it left (docs/METHOD.md §1d). ``"auto"`` (default): twice the schedule's first
        σ when it has two levels or more (16 mm for 8 → 4), made only when a level escalates;
        None: the schedule only goes down (:func:`~sonoservo.servo.schedule.escalate_sigma`).
    unweighted_step : the constant elevation step (m) of the motorized probe's non-weighted
        filters; None → the distance at the ROI's centre row, ρ_c·tan α (the most favourable
        constant: unbiased at the centre, ±(ρ − ρ_c)/ρ_c off elsewhere).
    """

    smoothing: tuple[float, ...] = DEFAULT_SMOOTHING
    prefilter: str = "volume"
    gradient: str = "online"
    elevation_step: float | None = None
    n_parallel: int = 3
    n_ls: int = 3
    beta: float = 0.9
    d0: float | None = None
    n_init: int = 5
    init_return: bool = True
    init_speed: float = 0.02
    c2f_patience: int = 20
    c2f_online: str = "carry"
    c2f_excursion: float | None = None
    online_reference: str = "keyframe"
    unweighted_step: float | None = None
    coarse_roi: tuple[int, int] | None = None
    c2f_escalate: float | str | None = "auto"
    c2f_escalate_ratio: float = 0.25

    def __post_init__(self):
        self.coarse_roi = check_coarse_roi(self.coarse_roi)
        if not (np.isfinite(self.c2f_escalate_ratio) and 0 < self.c2f_escalate_ratio <= 1):
            raise ValueError(f"c2f_escalate_ratio must be in (0, 1], got {self.c2f_escalate_ratio!r}")
        s = np.atleast_1d(np.asarray(self.smoothing, dtype=float))
        if s.size == 0 or np.any(~np.isfinite(s)) or np.any(s < 0) or np.any(s > MAX_SIGMA):
            raise ValueError(f"smoothing: σ values must be in [0, {MAX_SIGMA:g}] m, got {self.smoothing}")
        if np.any(np.diff(s) > 0):
            raise ValueError(f"smoothing: a coarse-to-fine list must be non-increasing, got {self.smoothing}")
        self.smoothing = tuple(float(x) for x in s)
        if self.c2f_escalate != "auto" and self.c2f_escalate is not None and not (
                isinstance(self.c2f_escalate, (int, float)) and np.isfinite(self.c2f_escalate)
                and max(self.smoothing) < self.c2f_escalate <= MAX_SIGMA):
            raise ValueError(f"c2f_escalate must be a σ (m) above the schedule's first {max(self.smoothing):g} m "
                             f"(at most {MAX_SIGMA:g} m), "
                             f"'auto' or None, got {self.c2f_escalate!r}")
        if self.prefilter not in ("volume", "image"):
            raise ValueError(f"prefilter must be 'volume' or 'image', got {self.prefilter!r}")
        if self.n_parallel not in (3, 5):
            raise ValueError(f"n_parallel must be 3 or 5, got {self.n_parallel}")
        if self.c2f_online not in ("carry", "restart"):
            raise ValueError(f"c2f_online must be 'carry' or 'restart', got {self.c2f_online!r}")
        if self.c2f_excursion is not None and not (np.isfinite(self.c2f_excursion) and self.c2f_excursion >= 0):
            raise ValueError(f"c2f_excursion must be ≥ 0 m (or None: 0.6·d0), got {self.c2f_excursion!r}")
        if self.online_reference not in ("keyframe", "previous"):
            raise ValueError(f"online_reference must be 'keyframe' or 'previous', got {self.online_reference!r}")
        if self.unweighted_step is not None and not (np.isfinite(self.unweighted_step) and self.unweighted_step > 0):
            raise ValueError(f"unweighted_step must be > 0 m, got {self.unweighted_step}")
        if int(self.n_ls) != self.n_ls or self.n_ls < 1:
            raise ValueError(f"n_ls must be an integer ≥ 1 (images in the estimator's window), got {self.n_ls!r}")
        if not (np.isfinite(self.beta) and 0 < self.beta <= 1):
            raise ValueError(f"beta must be a forgetting factor in (0, 1], got {self.beta!r}")
        if self.d0 is not None and not (np.isfinite(self.d0) and self.d0 > 0):
            raise ValueError(f"d0 must be > 0 m (or None: the default), got {self.d0!r}")
        if int(self.n_init) != self.n_init or self.n_init < 0:
            raise ValueError(f"n_init must be an integer ≥ 0 (open-loop frames), got {self.n_init!r}")
        if not (np.isfinite(self.init_speed) and self.init_speed != 0):
            raise ValueError(f"init_speed must be a non-zero finite speed (m/s), got {self.init_speed!r}")
        if int(self.c2f_patience) != self.c2f_patience or self.c2f_patience < 1:
            raise ValueError(f"c2f_patience must be an integer ≥ 1 iterations, got {self.c2f_patience!r}")
        if self.elevation_step is not None and not self.elevation_step > 0:
            raise ValueError(f"elevation_step must be > 0 m, got {self.elevation_step}")


#: the largest pre-filter σ (m) a FeatureConfig accepts; a volume bounds it further (check_sigma)
MAX_SIGMA = 0.5


def check_sigma(volume: Volume, config: "FeatureConfig") -> None:
    """Refuse a schedule whose largest σ (its escalation's included) is above the volume's
    largest side: the pre-filter would blur the whole volume into one grey level (and its kernel
    of 8σ would outgrow the volume). The ValueError names σ, the side and the options."""
    from sonoservo.servo.schedule import escalate_sigma

    side = float(np.max(volume.extent))
    esc = escalate_sigma(config.c2f_escalate, config.smoothing) if len(config.smoothing) > 1 else None
    for sig, what in ((max(config.smoothing), "smoothing (--smoothing)"), (esc, "the escalation (--escalate)")):
        if sig is not None and sig > side:
            raise ValueError(f"{what}: σ = {sig * 1e3:g} mm is more than the volume's largest side "
                             f"({side * 1e3:.3g} mm): the pre-filter would blur the volume into one grey "
                             f"level; choose σ ≤ {side * 1e3:.3g} mm" + (" (or --escalate none)" if sig is esc else ""))


@dataclass
class Observation:
    """One measurement. Arrays are views into the sensor's buffers (copy to keep).

    s : float32 (N,) features; gx, gy, gz : float32 (N,) grey/m in the probe frame
    (None when not computed); outside : fraction of rendered samples outside the volume;
    image : float32 (h, w) the ROI of the central image (or central block layer).
    """

    s: np.ndarray
    gx: np.ndarray | None
    gy: np.ndarray | None
    gz: np.ndarray | None
    outside: float
    image: np.ndarray


class Sensor:
    """Renders features and gradients of one probe in one volume (state: buffers, σ, estimator)."""

    def __init__(self, volume: Volume | None, probe, config: FeatureConfig, noise=None,
                 volumes: dict | None = None, black_level: float = 0.0, effects=None):
        kind = probe.kind
        # acquisition effects on simulated images only (none on external ones); empty = None
        self.effects = effects if (volume is not None and effects) else None
        self._eff = None
        self.external = volume is None   # frames come from outside (Sensor.for_images)
        self.black_level = float(black_level)
        self.revision = 0   # +1 whenever the feature geometry changes (σ, ROI shift)
        if self.external and (kind != "2d" or config.gradient != "online" or config.prefilter != "image"):
            raise ValueError("external images need a 2d probe, gradient='online' and prefilter='image' "
                             "(there is no volume to filter or to take parallel images from)")
        if config.gradient not in GRADIENTS[kind]:
            raise ValueError(
                f"gradient {config.gradient!r} is not available for the {kind} probe; "
                f"choose one of {GRADIENTS[kind]}")
        if volume is not None:
            check_scale(volume, probe)
            check_sigma(volume, config)
        self.volume_raw = volume
        if config.coarse_roi is not None and kind == "matrix":
            raise ValueError("coarse_roi: the matrix probe has no ROI to grow (2d and motorized probes only)")
        self.user_probe = self.probe = probe   # the user's ROI; probe: the ROI of the current σ
        self.cfg = config
        self.noise = noise
        self.kind = kind
        if config.gradient == "exact" and config.prefilter == "image" and max(config.smoothing) > 0:
            raise ValueError("the exact gradient needs prefilter='volume' (the gradient of the "
                             "smoothed interpolant); use prefilter='volume' or smoothing 0")
        # prefiltered volumes by σ; may be shared between sensors of the same volume
        self._volumes: dict[float, Volume] = {} if volumes is None else volumes
        self._nbuf = None
        self.sigma = None
        self._estimator = None
        if config.prefilter == "volume" and not self.external:  # every σ of a schedule now, not inside the loop
            for sig in config.smoothing:   # (an escalation's σ only if a level escalates: 3.7 s at 16 mm)
                self._smoothed_volume(sig)
        self.set_sigma(config.smoothing[0])

    @classmethod
    def for_images(cls, shape, spacing, config: FeatureConfig | None = None, roi_size=(100, 150),
                   roi_offset=(0, 0), black_level: float = 0.0) -> "Sensor":
        """A sensor for external B-mode images of ``shape`` (H, W) pixels of ``spacing``
        (s_u, s_v) m: features of the ROI (``roi_size`` (w, h) pixels, centred, shifted by
        ``roi_offset`` (du, dv); clipped so that the ROI and the margin of the pre-filter and
        the on-line estimator fit), in-plane pre-filter at ``config.smoothing[0]``, gz by the
        on-line estimator. :meth:`observe` then takes an image (H, W) instead of a pose.

        >>> import numpy as np
        >>> s = Sensor.for_images((120, 100), (0.5e-3, 0.5e-3), FeatureConfig(smoothing=(1e-3,)),
        ...                       roi_size=(40, 60))
        >>> img = np.random.default_rng(0).uniform(0, 255, (120, 100)).astype(np.float32)
        >>> ob = s.observe(img)
        >>> ob.s.shape, ob.outside
        ((2400,), 0.0)
        """
        from sonoservo.imaging.probes import ProbeError

        import dataclasses

        fc = dataclasses.replace(config or FeatureConfig(), gradient="online", prefilter="image")
        if len(fc.smoothing) != 1:   # no coarse-to-fine without a volume to re-render: the finest σ
            fc = dataclasses.replace(fc, smoothing=(fc.smoothing[-1],))
        H, W = (int(n) for n in shape)
        sp = np.asarray(spacing, float).reshape(-1)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
            raise ValueError(f"pixel spacing must be (s_u, s_v) > 0 m, got {spacing!r}")
        sp = (float(sp[0]), float(sp[1]))
        m = ft.margin_for(fc.smoothing[0], sp, ft.online_margin(fc.online_reference))
        rw, rh = min(int(roi_size[0]), W - 2 * m), min(int(roi_size[1]), H - 2 * m)
        if rw < 3 or rh < 3:
            raise ValueError(f"the {W}×{H} image is too small: the ROI needs a {m}-pixel margin on each "
                             f"side (on-line estimator and pre-filter at σ = {fc.smoothing[0] * 1e3:g} mm)")
        try:
            probe = Probe2D(width=W, height=H, pixel_size=sp, roi_size=(rw, rh), roi_offset=tuple(roi_offset))
        except ProbeError as exc:
            raise ValueError(f"roi_offset {tuple(roi_offset)}: {exc}") from None
        return cls(None, probe, fc, black_level=black_level)

    @property
    def noisy(self) -> bool:
        """Whether the simulated images carry intensity noise (two looks differ)."""
        return self.noise is not None

    def desired_error(self, outside: float, T: np.ndarray | None = None) -> str | None:
        """Why a desired observation with this ``outside`` fraction is unusable (None: fine); the
        message proposes a smaller probe that fits at the desired pose ``T`` (4×4; default: the
        pose of the last :meth:`observe`)."""
        if self.external or outside <= 0:
            return None
        return desired_outside_message(outside, self, T if T is not None else getattr(self, "_last_pose", None))

    # -- configuration ---------------------------------------------------------------
    @property
    def volume(self) -> Volume:
        """The volume rendered from (smoothed once when prefilter='volume')."""
        if self.cfg.prefilter == "volume" and not self.external:
            return self._volumes[self.sigma]
        return self.volume_raw

    def set_sigma(self, sigma: float) -> None:
        """Switch the pre-filter σ (m); rebuilds the buffers of the window it needs."""
        self.sigma = float(sigma)
        coarse = self.cfg.coarse_roi if self.sigma > self.cfg.smoothing[-1] else None
        self.probe = level_probe(self.user_probe, coarse)   # the coarse levels' ROI (§1d)
        if self.cfg.prefilter == "volume" and not self.external:
            self._smoothed_volume(self.sigma)
        self._setup()

    def _smoothed_volume(self, sigma: float) -> Volume:
        """The volume smoothed by σ (m), made once and kept (shared between sensors)."""
        sigma = float(sigma)
        if sigma not in self._volumes:
            self._volumes[sigma] = ft.gaussian_prefilter_volume(self.volume_raw, sigma)
        return self._volumes[sigma]

    def set_roi_offset(self, du: int, dv: int) -> None:
        """Shift the ROI inside the image (pixels), e.g. to follow the force-controlled y."""
        if self.kind == "matrix":
            raise ValueError("the matrix probe has no ROI to shift")
        if tuple(self.user_probe.roi_offset) == (int(du), int(dv)):
            return
        import copy

        p = copy.copy(self.user_probe)
        p.roi_offset = (int(du), int(dv))
        p.__post_init__()
        self.user_probe = p
        self.set_sigma(self.sigma)

    def _filter_margin(self) -> int:
        if self.cfg.gradient == "exact":
            return 0
        if self.kind == "2d" and self.cfg.gradient == "filters":
            return ft.sobel_margin(self.cfg.n_parallel)
        if self.kind == "motorized":
            return ft.sobel_margin(self.probe.n_frames)
        if self.kind == "2d" and self.cfg.gradient == "online":
            return ft.online_margin(self.cfg.online_reference)
        return 1

    def _setup(self) -> None:
        cfg, probe = self.cfg, self.probe
        fm = self._filter_margin()
        self.fm = fm
        if cfg.prefilter == "image" and self.sigma > 0:
            ps = probe.voxel_size if self.kind == "matrix" else probe.pixel_size
            m = ft.margin_for(self.sigma, ps, fm)
        else:
            m = fm
        self.margin = m
        dz = cfg.elevation_step or probe.pixel_size[1]
        self.dz = dz
        if self.kind == "matrix":
            frames = probe.frames(margin=m)
            x, y, z = probe.voxel_xyz()
        elif self.kind == "motorized":
            frames = probe.frames(margin=m)
            x, y = probe.roi_xy()
            z = None
        else:
            if cfg.gradient == "filters":
                h = cfg.n_parallel // 2
                zs = dz * np.arange(-h, h + 1)
            else:
                zs = (0.0,)
            frames = probe.frames(margin=m, z_offsets=zs)
            x, y = probe.roi_xy()
            z = None
        self.frames = frames
        self.x = np.ascontiguousarray(x, np.float32).reshape(-1)
        self.y = np.ascontiguousarray(y, np.float32).reshape(-1)
        self.z = None if z is None else np.ascontiguousarray(z, np.float32).reshape(-1)
        shape = (frames.n_frames, frames.nv, frames.nu)
        self._buf = np.empty(shape, np.float32)
        self._fbuf = np.empty(shape, np.float32) if (cfg.prefilter == "image" and self.sigma > 0) else None
        self._gbuf = np.empty(shape + (3,), np.float32) if cfg.gradient == "exact" else None
        # centre frame index and the crop from the rendered window to window - (m - fm)
        self.c = frames.n_frames // 2
        k = m - fm
        self._crop = (slice(k, frames.nv - k), slice(k, frames.nu - k))
        n = self.x.size
        self._s = np.empty(n, np.float32)
        self._g = np.empty((3, n), np.float32)
        # the filters write straight into the gradient buffer (views of the feature shape)
        fshape = (probe.depth, probe.height, probe.width) if self.kind == "matrix" else \
            (probe.roi.height, probe.roi.width)
        self._gout = tuple(self._g[a].reshape(fshape) for a in range(3))
        if cfg.gradient == "online" and self.kind == "2d":
            xr, yr = probe.roi_xy()
            old = self._estimator
            self._estimator = ft.OnlineGradientEstimator(xr, yr, probe.pixel_size, n_ls=cfg.n_ls,
                                                         beta=cfg.beta, d0=cfg.d0,
                                                         reference=cfg.online_reference)
            if old is not None and old.shape == self._estimator.shape:
                self._estimator._gz[...] = old.gz  # keep what was learnt
        if self.external:   # where the window lies in the external image, and the raw ROI
            u_lo, v_lo, nu, nv = probe.window(m)
            W, H = probe.width, probe.height
            if u_lo < 0 or v_lo < 0 or u_lo + nu > W or v_lo + nv > H:
                r = probe.roi
                raise ValueError(f"roi_offset {tuple(probe.roi_offset)} moves the ROI {r.width}×{r.height} and its "
                                 f"{m}-pixel margin out of the {W}×{H} image")
            self._win = (slice(v_lo, v_lo + nv), slice(u_lo, u_lo + nu))
            self._roi_slices = probe.roi.slices
        if self.effects is not None:   # the window grown by what the effects need, and its buffer
            self._eff = self.effects.bind(self.volume_raw, probe, frames)
            f = self._eff.frames
            self._ebuf = self._buf if f is frames else np.empty((f.n_frames, f.nv, f.nu), np.float32)
        self.revision += 1

    # -- measurement -----------------------------------------------------------------
    @property
    def n_features(self) -> int:
        return self.x.size

    @property
    def estimator(self):
        return self._estimator

    def reset(self) -> None:
        """Reset the on-line estimator (new task) and the acquisition effects (t = 0, seed)."""
        if self._estimator is not None:
            self._estimator.reset()
        if self.effects is not None:
            self.effects.reset()

    def set_acquisition(self, t: float = 0.0, force: float | None = None, tilt: float | None = None) -> None:
        """The acquisition state of the next images, for the effects: time ``t`` (s), contact
        ``force`` (N) and in-plane ``tilt`` to the skin normal (rad; see
        :func:`~sonoservo.imaging.effects.contact_state`). Does nothing without effects; the
        feature geometry (``revision``) does not change."""
        if self.effects is not None:
            self.effects.set_state(t, force, tilt)

    def _render_effects(self, T, want_grad):
        """Render the window (grown by the effects' rows) and apply the effects into ``_buf``."""
        G = None
        if want_grad:    # the exact gradient is the volume's: the effects do not change it
            G = render_frames(self.volume, T, self.frames, out=self._buf, gradient=True,
                              grad_out=self._gbuf).gradient
        r = render_frames(self.volume, T, self._eff.frames, out=self._ebuf)
        outside = r.outside
        e = self._eff.extra
        if e and outside > 0:   # the rows above the window (for compression) are not the window's
            win = r.images[:, e:, :]
            outside = float(np.count_nonzero(win == 0.0)) / win.size   # outside samples read 0 (no echo)
        return self._eff.apply(r.images, T, self._buf), outside, G

    def _image_frames(self, image):
        """The external image's window as a (1, nv, nu) stack, and the "no echo" fraction."""
        img = np.asarray(image)
        if img.shape != (self.probe.height, self.probe.width):
            raise FrameError(f"image of shape {img.shape}, expected {(self.probe.height, self.probe.width)} "
                             f"(the geometry this sensor was made for): the image size changed")
        self._buf[0] = img[self._win]
        roi = img[self._roi_slices]
        return self._buf, float(np.count_nonzero(roi <= self.black_level)) / roi.size

    def _render(self, T, want_grad=False):
        """The frames' window (n, nv, nu) after noise and pre-filter, the fraction outside the
        volume (or "no echo"), and the exact gradient (or None)."""
        if self.external:
            imgs, outside = self._image_frames(T)
            G = None
        elif self._eff is not None:
            imgs, outside, G = self._render_effects(T, want_grad)
        else:
            r = render_frames(self.volume, T, self.frames, out=self._buf, gradient=want_grad,
                              grad_out=self._gbuf)
            imgs, outside, G = r.images, r.outside, r.gradient
        if self.noise is not None:
            if self.cfg.prefilter == "volume" and self.sigma > 0:
                # the image noise of a real scanner goes through the pre-filter too
                if self._nbuf is None or self._nbuf.shape != imgs.shape:
                    self._nbuf = np.zeros(imgs.shape, np.float32)
                    self._nfbuf = np.empty(imgs.shape, np.float32)
                self._nbuf.fill(0.0)
                self.noise(self._nbuf)
                ps = self.probe.voxel_size[:2] if self.kind == "matrix" else self.probe.pixel_size
                imgs += ft.gaussian_prefilter_images(self._nbuf, ps, self.sigma, out=self._nfbuf)
            else:
                self.noise(imgs)
        if self._fbuf is not None:
            ps = self.probe.voxel_size[:2] if self.kind == "matrix" else self.probe.pixel_size
            imgs = ft.gaussian_prefilter_images(imgs, ps, self.sigma, out=self._fbuf)
        return imgs, outside, G

    def observe(self, T: np.ndarray, odometry: np.ndarray | None = None, gradient: bool = True) -> Observation:
        """Measure at the true image pose ``T`` (4×4, volume frame) — or, for a sensor of
        external images (:meth:`for_images`), on the image ``T`` (H, W).

        ``odometry`` is the measured motion of the image frame since the previous call
        (T_k_k1, 4×4), used by the on-line estimator. ``gradient=False`` skips ∇I (and
        does not feed the on-line estimator).
        """
        cfg = self.cfg
        exact = cfg.gradient == "exact" and gradient
        self._last_pose = T   # desired_error's pose (no copy: read only right after set_desired's look)
        imgs, outside, G = self._render(T, want_grad=exact)
        cr = self._crop
        fm = self.fm
        if self.kind == "matrix":
            k = self.margin
            inner = imgs[k:imgs.shape[0] - k, k:imgs.shape[1] - k, k:imgs.shape[2] - k]
            self._s.reshape(inner.shape)[...] = inner
            image = inner[inner.shape[0] // 2]
        else:
            win = imgs[self.c][cr]
            roi = win[fm:win.shape[0] - fm, fm:win.shape[1] - fm]
            self._s.reshape(roi.shape)[...] = roi
            image = self._s.reshape(roi.shape)
        if not gradient:
            return Observation(self._s, None, None, None, outside, image)
        g = self._g
        if exact:
            Gi = G if self.kind == "matrix" else G[self.c]  # margin 0 with the exact gradient
            for a in range(3):
                g[a].reshape(Gi.shape[:-1])[...] = Gi[..., a]
        elif self.kind == "matrix":
            k = self.margin - fm
            blk = imgs[k:imgs.shape[0] - k, k:imgs.shape[1] - k, k:imgs.shape[2] - k]
            ft.sobel_3d(np.ascontiguousarray(blk), self.probe.voxel_size, out=self._gout)
        elif self.kind == "motorized":
            stack = np.ascontiguousarray(imgs[:, cr[0], cr[1]])
            v_lo = self.frames.v_lo + cr[0].start
            rho = self.probe.rho(v_lo + np.arange(stack.shape[1]))
            w = cfg.gradient == "weighted"
            ft.sobel_tilted(stack, self.probe.pixel_size, rho, self.probe.alpha, weighted=w,
                            step=None if w else cfg.unweighted_step, out=self._gout)
        elif cfg.gradient == "filters":
            stack = np.ascontiguousarray(imgs[:, cr[0], cr[1]])
            ft.sobel_parallel(stack, self.probe.pixel_size, self.dz, out=self._gout)
        else:  # online
            win = np.ascontiguousarray(imgs[self.c][cr])
            gx, gy, gz = self._estimator.update(win, odometry)
            g[0], g[1], g[2] = gx.reshape(-1), gy.reshape(-1), gz.reshape(-1)
        return Observation(self._s, g[0], g[1], g[2], outside, image)

    def reference_gradient(self, T: np.ndarray):
        """∇I at pose T by 3-D filters (for L_s*): 2-D probes use 5 parallel images.

        Returns (gx, gy, gz) float32 (N,) copies. This is the paper's L_s* "computed once
        at the desired pose" (a small back-and-forth elevation motion of a 2-D probe).
        """
        if self.external:
            raise ValueError("no reference gradient from external images: L_s* needs parallel images of a "
                             "volume; use the current interaction matrix")
        if self.kind == "2d" and self.cfg.gradient in ("online", "filters"):
            import copy

            cfg = copy.copy(self.cfg)
            cfg.gradient, cfg.n_parallel = "filters", 5
            ref = Sensor(self.volume_raw, self.user_probe, cfg, noise=self.noise, volumes=self._volumes,
                         effects=self.effects)
            ref.set_sigma(self.sigma)
            ob = ref.observe(T)
        else:
            ob = self.observe(T) if self.cfg.gradient != "online" else None
        return ob.gx.copy(), ob.gy.copy(), ob.gz.copy()

    def _display(self, T, fr):
        """The frames ``fr`` rendered at T, with the acquisition effects (display)."""
        if self.effects is None:
            return render_frames(self.volume, T, fr).images
        b = self.effects.bind(self.volume_raw, self.probe, fr)
        out = np.empty((fr.n_frames, fr.nv, fr.nu), np.float32)
        return b.apply(render_frames(self.volume, T, b.frames).images, T, out)

    def full_image(self, T: np.ndarray) -> np.ndarray:
        """The whole central image (H, W) at pose T, for display (not in the hot loop), with
        the acquisition effects."""
        if self.kind == "matrix":
            p = self.probe
            return self._display(T, p.frames(margin=0))[p.depth // 2]
        p = self.probe
        if isinstance(p, MotorizedProbe):
            fr = MotorizedProbe.frames(p, full=True, angles=[0.0])
        else:
            fr = p.frames(full=True)
        img = self._display(T, fr)[0]
        mask = p.fan_mask()
        if mask is not None:
            img = img * mask
        return img


class FrameError(ValueError):
    """An external image does not fit the geometry of the sensor (size changed)."""


def desired_outside_message(outside: float, sensor: Sensor, T: np.ndarray | None = None) -> str:
    """The error for a desired pose whose features are partly outside the volume; with the
    desired pose ``T`` it names the largest probe of the same kind and pixel size, scaled down,
    that fits there (:func:`fitting_probe`)."""
    ext = " × ".join(f"{e * 1e3:.0f}" for e in sensor.volume_raw.extent)
    fit = None if T is None else fitting_probe(sensor.volume_raw, sensor.user_probe, T, sensor.margin)
    hint = "" if fit is None else f"; at this pose {fit[1]} fits"
    return (f"the desired ROI is {outside:.0%} outside the volume ({ext} mm): choose a desired pose "
            f"inside it, or a smaller probe (--image-size, --roi-size, --pixel-size; matrix: "
            f"--block-size, --voxel-size){hint}")


def fitting_probe(volume: Volume, probe, T: np.ndarray, margin: int = 0):
    """The largest probe like ``probe`` (same kind and pixel / voxel size, every side scaled by the
    same factor, from 0.95 down to 0.05, the ROI centred) whose ROI (block) plus ``margin`` pixels
    lies wholly inside ``volume`` at pose ``T`` (4×4): ``(probe, its options as CLI text)``, or None.

    >>> import numpy as np
    >>> from sonoservo.imaging.probes import Probe2D
    >>> vol = Volume(np.ones((30, 30, 30), np.float32), (1e-3, 1e-3, 1e-3))   # 30 mm; the ROI: 60 × 90 mm
    >>> fitting_probe(vol, Probe2D(), np.eye(4))[1]
    '--image-size 75x75 --roi-size 30x45'
    """
    for cand, text in scaled_probes(probe):
        if render_frames(volume, T, cand.frames(margin=margin)).outside == 0:
            return cand, text
    return None


def make_sensor(volume: Volume, probe_kind: str, config: FeatureConfig, probe=None, noise=None,
                effects=None) -> Sensor:
    """A sensor for ``probe_kind`` in {'2d', 'motorized', 'matrix'} (default probe geometry),
    with optional acquisition ``effects`` (:func:`~sonoservo.imaging.effects_spec.parse_imaging`)."""
    if probe is None:
        probe = {"2d": Probe2D, "motorized": MotorizedProbe, "matrix": MatrixProbe}[probe_kind]()
    elif probe.kind != probe_kind:
        raise ValueError(f"probe kind {probe.kind!r} does not match {probe_kind!r}")
    return Sensor(volume, probe, config, noise=noise, effects=effects)
