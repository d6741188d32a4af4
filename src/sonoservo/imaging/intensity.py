"""Grey levels: a volume's intensities mapped to the 0–255 scale the servo's settings are in
(``--intensity-range``; docs/MODEL.md §2.1).

Every threshold of the servo is in grey levels of a B-mode image (0–255): the convergence
tolerance (1 grey level), the smallest contrast of the desired ROI, the intensity-noise variance,
the acquisition effects' dB. A volume stored with another range (floats in [0, 1], 16-bit
values, log-envelope dB) would meet them at the wrong scale: a [0, 1] volume has no ROI with
0.05 grey levels of contrast, and 1 grey level is all of it. :func:`to_grey_levels` maps such a
volume linearly onto [0, 255] and says so (``Volume.intensity_map``); nothing is clipped.

>>> import numpy as np
>>> from sonoservo.imaging.volume import Volume
>>> v = Volume(np.linspace(0, 1, 8 * 8 * 8, dtype=np.float32).reshape(8, 8, 8), (1e-3, 1e-3, 1e-3))
>>> g = to_grey_levels(v)
>>> float(g.data.min()), float(g.data.max()), g.intensity_map["from"]
(0.0, 255.0, [0.0, 1.0])
>>> to_grey_levels(g) is g          # already grey levels: unchanged
True
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["AUTO_MIN_SPAN", "AUTO_TOLERANCE", "GREY_MAX", "GreyMap", "describe", "parse_intensity_range", "to_grey_levels"]

#: the top of the grey-level scale
GREY_MAX = 255.0
#: ``auto`` keeps a volume whose values lie in [0, 255] and span at least this many grey levels
AUTO_MIN_SPAN = 16.0
#: ``auto`` counts values within this many grey levels beyond [0, 255] as on the scale: a
#: reconstruction's interpolation leaves −5e-15 or 255.3 behind, no other scale
AUTO_TOLERANCE = 1.0


def parse_intensity_range(text) -> str | tuple[float, float]:
    """``--intensity-range`` text (or a config's (lo, hi) pair) → ``"auto"``, ``"none"`` or
    (lo, hi) with lo < hi finite.

    >>> parse_intensity_range("auto"), parse_intensity_range(" -60,0 "), parse_intensity_range((0, 1))
    ('auto', (-60.0, 0.0), (0.0, 1.0))
    >>> parse_intensity_range("5,5")
    Traceback (most recent call last):
    ...
    ValueError: --intensity-range: expected auto, none or MIN,MAX with MIN < MAX (the values mapped to grey levels 0 and 255), got '5,5'
    """
    if not isinstance(text, str):   # a (lo, hi) pair
        text = ",".join(map(str, np.ravel(text)))
    t = text.strip().lower()
    if t in ("auto", "none"):
        return t
    try:
        lo, hi = (float(x) for x in t.split(","))
        ok = math.isfinite(lo) and math.isfinite(hi) and lo < hi
    except ValueError:
        ok = False
    if not ok:
        raise ValueError("--intensity-range: expected auto, none or MIN,MAX with MIN < MAX (the values mapped to "
                         f"grey levels 0 and {GREY_MAX:g}), got {text!r}")
    return lo, hi


def to_grey_levels(volume, mode="auto"):
    """The volume with its intensities on the 0–255 grey-level scale.

    mode : ``"auto"`` (keep a volume whose values lie in [0, 255] (± AUTO_TOLERANCE) and span ≥ AUTO_MIN_SPAN grey
        levels; map any other linearly from [min, max] onto [0, 255]; a constant volume is
        kept, for the texture check to refuse), ``"none"`` (keep), or (lo, hi): map lo → 0 and
        hi → 255 linearly (values outside stay outside [0, 255]: not clipped, counted in
        ``intensity_map["outside"]``).

    A mapped volume is a new :class:`~sonoservo.imaging.volume.Volume` whose ``intensity_map``
    records {"from": [lo, hi], "to": [0, 255], "mode", "outside"}; an unchanged one is
    ``volume`` itself.

    >>> import numpy as np
    >>> from sonoservo.imaging.volume import Volume
    >>> v = Volume(np.arange(-100, 412, dtype=np.float32).reshape(8, 8, 8), (1e-3,) * 3)
    >>> m = to_grey_levels(v, (0.0, 255.0)).intensity_map
    >>> m["outside"], m["mode"]
    (256, 'range')
    """
    mode = parse_intensity_range(mode)
    data = volume.data
    lohi = _range_of(data, mode)
    if lohi is None:
        return volume
    lo, hi = lohi
    outside = 0 if mode == "auto" else int(np.count_nonzero((data < lo) | (data > hi)))
    scale = np.float32(GREY_MAX / (hi - lo))
    mapped = (data - np.float32(lo)) * scale
    return dataclasses.replace(volume, data=mapped, intensity_map={
        "from": [lo, hi], "to": [0.0, GREY_MAX], "mode": "auto" if mode == "auto" else "range", "outside": outside})


def describe(volume) -> str | None:
    """One line on the mapping of ``volume`` (None when it was not mapped)."""
    m = getattr(volume, "intensity_map", None)
    if not m:
        return None
    lo, hi = m["from"]
    extra = f"; {m['outside']} voxels lie outside that range (kept, not clipped)" if m["outside"] else ""
    how = ("its values span" if m["mode"] == "auto" else "--intensity-range")
    return (f"{volume.source}: intensities mapped linearly to grey levels 0–{GREY_MAX:g} ({how} [{lo:.6g}, {hi:.6g}]"
            f"{extra}); --intensity-range none keeps them as they are")


def _range_of(values, mode) -> tuple[float, float] | None:
    """(lo, hi) that ``mode`` (checked by :func:`parse_intensity_range`) maps onto [0, 255] for
    ``values``; None: keep them."""
    mode = parse_intensity_range(mode)
    if mode == "none":
        return None
    if mode == "auto":
        lo, hi = float(np.min(values)), float(np.max(values))
        if hi <= lo or (lo >= -AUTO_TOLERANCE and hi <= GREY_MAX + AUTO_TOLERANCE and hi - lo >= AUTO_MIN_SPAN):
            return None
        return lo, hi
    return mode


class GreyMap:
    """The grey-level map of a stream of external images (the live loop): fixed for the run
    from the desired image (``auto``: its [min, max] when it is off the 0–255 scale, as
    :func:`to_grey_levels` does for a volume), or given (lo, hi), or none. Calling it maps a
    frame into one buffer allocated per frame shape (the returned array is reused by the next
    call); an unmapped stream is passed through.

    >>> m = GreyMap.for_image(np.array([[0, 4095], [100, 2000]], np.uint16))
    >>> m.record()["from"], m(np.array([[4095, 0], [0, 0]], np.uint16))[0, 0]
    ([0.0, 4095.0], np.float32(255.0))
    >>> GreyMap.for_image(np.array([[0, 200]], np.uint8)).active
    False
    """

    def __init__(self, lohi: tuple[float, float] | None, mode: str = "auto"):
        self.lohi = lohi
        self.mode = mode
        self._buf = None
        if lohi is not None:
            self._lo = np.float32(lohi[0])
            self._scale = np.float32(GREY_MAX / (lohi[1] - lohi[0]))

    @classmethod
    def for_image(cls, image, mode="auto") -> "GreyMap":
        """The map of a stream whose desired image is ``image`` (2-D array)."""
        mode = parse_intensity_range(mode)
        return cls(_range_of(np.asarray(image), mode), "auto" if mode == "auto" else "range")

    @property
    def active(self) -> bool:
        """Whether frames are mapped."""
        return self.lohi is not None

    def __call__(self, image):
        if self.lohi is None:
            return image
        img = np.asarray(image)
        if self._buf is None or self._buf.shape != img.shape:
            self._buf = np.empty(img.shape, np.float32)
        np.subtract(img, self._lo, out=self._buf, casting="unsafe")
        self._buf *= self._scale
        return self._buf

    def record(self) -> dict | None:
        """result.json's ``intensity_map`` (None when frames are not mapped)."""
        if self.lohi is None:
            return None
        return {"from": [float(self.lohi[0]), float(self.lohi[1])], "to": [0.0, GREY_MAX], "mode": self.mode}
