"""Does a probe, and the pre-filter schedule of its features, fit a volume? The checks a
:class:`~sonoservo.features.sensor.Sensor` makes of its volume before any work, and the probe it
proposes when the desired ROI does not fit (docs/OUTCOMES.md, "Absurd sizes").

- :func:`check_sigma`: no σ of the schedule (its escalation's included) above the volume's
  largest side;
- :func:`desired_outside_message`: the error of a desired ROI partly outside the volume, with
- :func:`fitting_probe`: the largest probe of the same kind and pixel size that fits at a pose.
"""

from __future__ import annotations

import numpy as np

from sonoservo.imaging.probes import scaled_probes
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume

__all__ = ["check_sigma", "desired_outside_message", "fitting_coarse_roi", "fitting_probe"]


def check_sigma(volume: Volume, config) -> None:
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


def desired_outside_message(outside: float, sensor, T: np.ndarray | None = None) -> str:
    """The error for a desired pose whose features are partly outside the volume; with the
    desired pose ``T`` it names the largest probe of the same kind and pixel size, scaled down,
    that fits there (:func:`fitting_probe`)."""
    ext = " × ".join(f"{e * 1e3:.0f}" for e in sensor.volume_raw.extent)
    if T is not None and sensor.probe is not sensor.user_probe and _inside(sensor.volume_raw, sensor.user_probe, T,
                                                                          sensor.margin):
        w, h = sensor.probe.roi_size   # the user's ROI fits: the coarse levels' larger one does not
        fit = fitting_coarse_roi(sensor.volume_raw, sensor.user_probe, (w, h), T, sensor.margin)
        return (f"--coarse-roi: the ROI of the coarse levels ({w}x{h} pixels) is {outside:.0%} outside the volume "
                f"({ext} mm) at the desired pose; " + (f"at this pose --coarse-roi {fit[0]}x{fit[1]} fits" if fit
                                                       else "remove --coarse-roi (the ROI of --roi-size fits)"))
    fit = None if T is None else fitting_probe(sensor.volume_raw, sensor.user_probe, T, sensor.margin)
    hint = "" if fit is None else f"; at this pose {fit[1]} fits"
    return (f"the desired ROI is {outside:.0%} outside the volume ({ext} mm): choose a desired pose "
            f"inside it, or a smaller probe (--image-size, --roi-size, --pixel-size; matrix: "
            f"--block-size, --voxel-size){hint}")


def _inside(volume: Volume, probe, T: np.ndarray, margin: int = 0) -> bool:
    return render_frames(volume, T, probe.frames(margin=margin)).outside == 0


def fitting_coarse_roi(volume: Volume, probe, coarse_roi, T: np.ndarray, margin: int = 0):
    """The largest coarse ROI (width, height) pixels, ``coarse_roi`` scaled down by one factor (0.95,
    0.9, …), that lies wholly inside ``volume`` at pose ``T`` while still larger than ``probe``'s ROI
    (:func:`~sonoservo.features.multires.level_probe`); None when none is.

    >>> from sonoservo.imaging.probes import Probe2D
    >>> vol = Volume(np.ones((20, 120, 120), np.float32), (1e-3, 1e-3, 1e-3))   # 120 × 120 × 20 mm
    >>> fitting_coarse_roi(vol, Probe2D(), (250, 250), np.eye(4))             # pixels of 0.6 mm, at the centre
    (187, 187)
    """
    from sonoservo.features.multires import level_probe

    rw, rh = probe.roi_size
    for f in np.arange(0.95, 0.0, -0.05):
        w, h = int(coarse_roi[0] * f), int(coarse_roi[1] * f)
        if w <= rw and h <= rh:
            return None
        cand = level_probe(probe, (w, h))
        if _inside(volume, cand, T, margin):
            return tuple(int(x) for x in cand.roi_size)
    return None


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
