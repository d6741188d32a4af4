"""The value syntax of the command line, one parser per kind of value (docs/MODEL.md §9):
comma lists of numbers, sizes ``WxH`` / ``NXxNYxNZ``, pixel sizes, ``--smoothing`` lists and the
calibration error. Every parser raises ValueError naming the option, the value and the expected
form; none clips or wraps a value.

>>> parse_size("250x200", "--image-size")
(250, 200)
>>> parse_smoothing("8,4")
(8.0, 4.0)
"""

from __future__ import annotations

import math
import re

import numpy as np

from sonoservo.se3 import MAX_ROTATION_DEG, parse_pose, vector_from_mm_deg

__all__ = ["mm_deg_to_si", "mm_deg_pair", "parse_floats", "parse_size", "parse_spacing", "parse_smoothing",
           "parse_calibration", "check_numbers", "seed_rule", "SIZE_FORMS", "SMOOTHING_HELP", "MAX_IMAGE_SIDE",
           "MAX_BLOCK_SIDE", "MAX_BLOCK_VOXELS"]


mm_deg_to_si = vector_from_mm_deg

#: largest image / ROI side (pixels) and matrix block (voxels per side, voxels in all) of the probe
#: options: an image of 4096 × 4096 samples (and its gradients) is already about 1 GB of work memory
MAX_IMAGE_SIDE = 4096
MAX_BLOCK_SIDE = 512
MAX_BLOCK_VOXELS = 2 ** 24


def check_numbers(args, rules) -> None:
    """Each (option, test, expected) of ``rules`` whose value is set must pass ``test``; else a
    ValueError naming the option, the value and the expected range."""
    for option, ok, expected in rules:
        v = getattr(args, option.lstrip("-").replace("-", "_"), None)
        if v is not None and not ok(v):
            raise ValueError(f"{option} {v}: expected {expected}")


def seed_rule(option: str) -> tuple:
    """The :func:`check_numbers` rule of a seed option: an integer in [0, 2⁶³) (numpy's generators)."""
    return (option, lambda v: 0 <= v < 2**63, "a seed in [0, 2⁶³)")


def _finite_pos(v) -> bool:
    return math.isfinite(v) and v > 0


def parse_floats(text: str, name: str, n: int | None = None) -> list[float]:
    items = str(text).replace(" ", "").split(",")
    if items != [""] and "" in items:
        raise ValueError(f"{name}: an empty item in {text!r}; expected comma-separated numbers")
    try:
        vals = [float(x) for x in items if x != ""]
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise ValueError(f"{name}: expected {n} comma-separated numbers, got {text!r}")
    if not all(np.isfinite(vals)):
        raise ValueError(f"{name}: non-finite value in {text!r}")
    return vals


def mm_deg_pair(text: str, name: str, power: int = 1, positive: bool = False) -> tuple[float, float]:
    """'a,b' in mm-based and deg-based units → SI (power: 1 for m and rad, 2 for variances); each
    ≥ 0, or > 0 with ``positive``; else a ValueError naming the option and the value.

    >>> [round(x, 4) for x in mm_deg_pair("80,45", "--box")]
    [0.08, 0.7854]
    """
    a, b = parse_floats(text, name, 2)
    if (min(a, b) <= 0) if positive else (min(a, b) < 0):
        raise ValueError(f"{name}: expected two values {'>' if positive else '≥'} 0 (mm, deg), got {text!r}")
    return float(a * 1e-3 ** power), float(b * np.deg2rad(1.0) ** power)


SIZE_FORMS = {2: "WxH", 3: "NXxNYxNZ"}
_SIZE_EXAMPLES = {2: "250x250", 3: "80x60x41"}


def parse_size(text: str, option: str, dims: int = 2, minimum: int = 1, maximum: int | None = None,
               keywords: tuple[str, ...] = (), legacy_comma: bool = False,
               example: str | None = None) -> tuple[int, ...]:
    """The one size syntax of the command line: ``WxH`` (``dims=2``) or ``NXxNYxNZ`` (``dims=3``),
    whole numbers joined by ``x`` (``×`` accepted), each in [minimum, maximum]. ``keywords`` are only
    named in the error (the caller handles them); ``legacy_comma`` also accepts ``W,H`` (options
    that took it before). A bad value raises ValueError naming the option, the value and the form."""
    form = SIZE_FORMS[dims]
    t = str(text).strip().lower().replace("×", "x")
    parts = t.split("," if legacy_comma and "," in t and "x" not in t else "x")
    rng = f"each ≥ {minimum}" if maximum is None else f"each in [{minimum}, {maximum}]"
    alts = "".join(f"'{k}', " for k in keywords[:-1]) + (f"'{keywords[-1]}' or " if keywords else "")
    msg = (f"{option} {text!r}: expected {alts}{form}, {dims} whole numbers joined by 'x', {rng} "
           f"(e.g. {option} {example or _SIZE_EXAMPLES[dims]})")
    if len(parts) != dims or not all(re.fullmatch(r"\s*\d+\s*", x) for x in parts):
        raise ValueError(msg)
    vals = tuple(int(x) for x in parts)
    if min(vals) < minimum or (maximum is not None and max(vals) > maximum):
        raise ValueError(msg)
    return vals


def parse_spacing(text: str, option: str, n: int) -> tuple[float, ...]:
    """A pixel / voxel size in mm: one value (every axis) or ``n`` comma-separated ones, each > 0;
    returned in m."""
    vals = parse_floats(text, option)
    if len(vals) not in (1, n) or min(vals, default=0) <= 0:
        raise ValueError(f"{option} {text!r}: expected one size or {n} comma-separated sizes > 0 mm "
                         f"(e.g. {option} 0.6{',0.6' * (n - 1)})")
    return tuple(x * 1e-3 for x in (vals * n if len(vals) == 1 else vals))


SMOOTHING_HELP = ("Gaussian pre-filter σ in mm, a comma list coarse to fine (e.g. 8,4: the next σ when the "
                  "visual error stops decreasing); 0 = the paper's raw intensities")


def parse_smoothing(text, option: str = "--smoothing") -> tuple[float, ...]:
    """``--smoothing``: σ in mm, one value or a coarse-to-fine (non-increasing) comma list; in mm."""
    sig = parse_floats(text, option)
    if not sig:
        raise ValueError(f"{option}: expected σ in mm or a coarse-to-fine list such as 8,4, got {text!r}")
    from sonoservo.features.config import MAX_SIGMA

    if any(not 0 <= s <= MAX_SIGMA * 1e3 for s in sig):
        raise ValueError(f"{option}: σ must be in [0, {MAX_SIGMA * 1e3:g}] mm, got {text!r}")
    if any(np.diff(sig) > 0):
        raise ValueError(f"{option}: a coarse-to-fine list must be non-increasing (e.g. 8,4), got {text!r}")
    return tuple(sig)


def parse_calibration(text: str) -> np.ndarray:
    vals = parse_floats(text, "--calibration-error")
    if len(vals) == 1 and vals[0] == 0:
        return np.zeros(6)
    if len(vals) == 2:
        s = np.array([1, -1, 1, -1, 1, -1], float)
        vals = s * np.array([vals[0]] * 3 + [vals[1]] * 3)
        if np.linalg.norm(vals[3:]) > MAX_ROTATION_DEG:
            raise ValueError(f"--calibration-error {text!r}: {abs(vals[3]):g}° on each axis is a rotation of "
                             f"{np.linalg.norm(vals[3:]):.6g}° (‖θu‖); the allowed range is ≤ {MAX_ROTATION_DEG:g}° "
                             f"(≤ {MAX_ROTATION_DEG / np.sqrt(3):.4g}° per axis)")
        return mm_deg_to_si(vals)
    if len(vals) == 6:
        return mm_deg_to_si(parse_pose(text, "--calibration-error"))
    raise ValueError(f"--calibration-error: expected 'mm,deg' or 6 values, got {text!r}")
