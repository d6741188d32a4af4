"""The settings of a sensor's features (:class:`FeatureConfig`): the gradient method of each
probe kind (:data:`GRADIENTS`), the pre-filter schedule (:data:`DEFAULT_SMOOTHING`, bounded by
:data:`MAX_SIGMA`), the on-line estimator and the coarse-to-fine schedule. Used by
:class:`~sonoservo.features.sensor.Sensor` (which re-exports these names) and by the commands'
options.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sonoservo.features.multires import check_coarse_roi

__all__ = ["FeatureConfig", "GRADIENTS", "DEFAULT_SMOOTHING", "MAX_SIGMA"]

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
    coarse_moments : K, the polynomial degree of the photometric moments the law servos at the
        levels coarser than the finest σ instead of the ROI's grey levels (2d and motorized
        probes; :mod:`sonoservo.features.moments`, docs/MODEL.md §6.6, docs/METHOD.md §1d):
        0 (default) = off, 2..12 = the (K + 1)(K + 2)/2 moments of degree ≤ K. The finest level
        servos the grey levels (the final accuracy).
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
    coarse_moments: int = 0

    def __post_init__(self):
        from sonoservo.features.moments import check_moment_order   # (it imports the servo package)

        self.coarse_roi = check_coarse_roi(self.coarse_roi)
        self.coarse_moments = check_moment_order(self.coarse_moments)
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


#: the largest pre-filter σ (m) a FeatureConfig accepts; a volume bounds it further
#: (:func:`~sonoservo.features.fit.check_sigma`)
MAX_SIGMA = 0.5
