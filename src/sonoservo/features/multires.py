"""A multi-resolution ROI: a larger ROI at the coarse levels of the pre-filter schedule
(``FeatureConfig.coarse_roi``, docs/METHOD.md §1d).

At σ = 8 mm the 100 × 150 ROI of the paper holds few independent structures; far from the
goal its image shares little with the desired one. The coarse levels (every σ of the
schedule above the finest) can observe a larger ROI, the finest level keeps the user's
ROI (the paper's, and the final accuracy). The sensor swaps its probe geometry at
:meth:`~sonoservo.features.sensor.Sensor.set_sigma`; the servo re-measures s* (and L_s*) at
every level switch already, and :func:`carry_map` brings the on-line estimator's gz map
from the coarse ROI to the fine one.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["check_coarse_roi", "level_probe", "carry_map"]


def check_coarse_roi(value):
    """The validated ``coarse_roi``: None, or (width, height) integers ≥ 1 pixels.

    >>> check_coarse_roi([200, 200])
    (200, 200)
    >>> check_coarse_roi((0, 10))
    Traceback (most recent call last):
    ...
    ValueError: coarse_roi must be None or (width, height) ≥ 1 pixels each, got (0, 10)
    """
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value)
        ok = w == float(value[0]) and h == float(value[1]) and w >= 1 and h >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"coarse_roi must be None or (width, height) ≥ 1 pixels each, got {value!r}")
    return (w, h)


def level_probe(probe, coarse_roi):
    """The probe geometry of a coarse level: ``probe`` with its ROI grown to ``coarse_roi``
    (width, height) pixels — never smaller than the probe's own ROI on either side, clipped
    to the image, centred where the probe's ROI is (its offset kept as far as the image
    allows). None → ``probe`` itself.

    >>> from sonoservo.imaging.probes import Probe2D
    >>> p = Probe2D()                       # 250 × 250 pixels, ROI 100 × 150
    >>> level_probe(p, (200, 120)).roi_size  # the height is never below the fine ROI's
    (200, 150)
    >>> level_probe(p, (400, 400)).roi      # clipped to the image
    ROI(u=0, v=0, width=250, height=250)
    """
    if coarse_roi is None or getattr(probe, "roi_size", None) is None:
        return probe
    rw, rh = (int(x) for x in probe.roi_size)
    w = min(max(int(coarse_roi[0]), rw), probe.width)
    h = min(max(int(coarse_roi[1]), rh), probe.height)
    if (w, h) == (rw, rh):
        return probe
    du, dv = (int(x) for x in probe.roi_offset)
    du = int(np.clip(du, -((probe.width - w) // 2), probe.width - w - (probe.width - w) // 2))
    dv = int(np.clip(dv, -((probe.height - h) // 2), probe.height - h - (probe.height - h) // 2))
    return dataclasses.replace(probe, roi_size=(w, h), roi_offset=(du, dv))


def carry_map(values, roi_from, roi_to, fill=None) -> np.ndarray:
    """A per-pixel map (rows, cols) of the ROI ``roi_from`` brought to ``roi_to`` (both
    :class:`~sonoservo.imaging.probes.ROI` of the same image): the common pixels keep their
    value, pixels of ``roi_to`` outside ``roi_from`` get ``fill`` (None: the map's mean).

    >>> from sonoservo.imaging.probes import ROI
    >>> m = np.arange(12, dtype=np.float32).reshape(3, 4)
    >>> carry_map(m, ROI(0, 0, 4, 3), ROI(1, 1, 2, 2)).tolist()
    [[5.0, 6.0], [9.0, 10.0]]
    """
    values = np.asarray(values)
    if values.shape != (roi_from.height, roi_from.width):
        raise ValueError(f"the map has shape {values.shape}, its ROI is {roi_from.height}×{roi_from.width}")
    out = np.full((roi_to.height, roi_to.width), values.mean() if fill is None else fill, values.dtype)
    u0, u1 = max(roi_from.u, roi_to.u), min(roi_from.u + roi_from.width, roi_to.u + roi_to.width)
    v0, v1 = max(roi_from.v, roi_to.v), min(roi_from.v + roi_from.height, roi_to.v + roi_to.height)
    if u1 > u0 and v1 > v0:
        out[v0 - roi_to.v:v1 - roi_to.v, u0 - roi_to.u:u1 - roi_to.u] = \
            values[v0 - roi_from.v:v1 - roi_from.v, u0 - roi_from.u:u1 - roi_from.u]
    return out
