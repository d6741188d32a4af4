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
from sonoservo.features.fit import check_sigma, desired_outside_message, fitting_probe  # (the last two re-exported)
from sonoservo.features.config import DEFAULT_SMOOTHING, GRADIENTS, FeatureConfig  # (re-exported)
from sonoservo.features.multires import level_probe
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D, check_scale
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume

__all__ = ["FrameError", "DEFAULT_SMOOTHING", "desired_outside_message", "fitting_probe", "FeatureConfig", "Observation", "Sensor", "make_sensor", "GRADIENTS"]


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
        if (config.coarse_roi is not None and getattr(probe, "roi_size", None) is not None
                and all(c <= r for c, r in zip(config.coarse_roi, probe.roi_size))):
            raise ValueError(f"coarse_roi {config.coarse_roi[0]}x{config.coarse_roi[1]} is not larger than the ROI "
                             f"{probe.roi_size[0]}x{probe.roi_size[1]} on either side: the coarse levels would "
                             f"observe the same ROI; give a larger one or leave it out")
        if config.coarse_moments and kind == "matrix":
            raise ValueError("coarse_moments: the moments are polynomials over an image's ROI (2d and motorized "
                             "probes only), not over the matrix probe's voxel block")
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


def make_sensor(volume: Volume, probe_kind: str, config: FeatureConfig, probe=None, noise=None,
                effects=None) -> Sensor:
    """A sensor for ``probe_kind`` in {'2d', 'motorized', 'matrix'} (default probe geometry),
    with optional acquisition ``effects`` (:func:`~sonoservo.imaging.effects_spec.parse_imaging`)."""
    if probe is None:
        probe = {"2d": Probe2D, "motorized": MotorizedProbe, "matrix": MatrixProbe}[probe_kind]()
    elif probe.kind != probe_kind:
        raise ValueError(f"probe kind {probe.kind!r} does not match {probe_kind!r}")
    return Sensor(volume, probe, config, noise=noise, effects=effects)
