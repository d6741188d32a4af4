"""The CLI's text form of a tissue motion, read into a :class:`~sonoservo.sim.motion.Motion`.

Units: every amplitude, period, phase and start time carries its unit in the text
(``mm|cm|m``, ``deg|rad``, ``s|ms``); the result is in SI (m, rad, s). Frames: the
amplitudes are those of the pose vector of :mod:`sonoservo.sim.motion` (translation of the
volume origin in its initial frame, θu rotation about it); ``+`` composes profiles as
``M = M_1 @ M_2`` (the second in the frame moved by the first).
"""

from __future__ import annotations

import os
import re

import numpy as np

from sonoservo.sim.motion import (AXES, BreathingMotion, ComposedMotion, Motion, SinusoidalMotion, StaticMotion,
                                  TrajectoryMotion)

__all__ = ["parse_motion"]

_UNIT = re.compile(r"^([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Zµ]*)$")
_LENGTH = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}
_ANGLE = {"rad": 1.0, "deg": np.pi / 180.0}
_TIME = {"s": 1.0, "ms": 1e-3}

_MOTION_HELP = (
    "expected 'none', 'sin:AXIS=VALUE,...,period=Ts[,phase=Ddeg][,start=Ts]', "
    "'breath:AXIS=VALUE,...,period=Ts[,n=2][,inhale=0.4][,phase=Ddeg][,start=Ts]', "
    "several joined by '+', or a trajectory CSV path (optionally 'csv:PATH'); AXIS in "
    "tx,ty,tz (units mm|cm|m) or rx,ry,rz (units deg|rad), e.g. 'sin:ty=7mm,tz=15mm,period=5s'"
)


def _quantity(spec: str, key: str, text: str, units: dict, what: str) -> float:
    m = _UNIT.match(text.strip())
    if not m:
        raise ValueError(f"motion {spec!r}: {key}={text!r} is not a number with a unit ({what}: {'|'.join(units)})")
    value, unit = float(m.group(1)), m.group(2)
    if unit not in units:
        raise ValueError(
            f"motion {spec!r}: {key}={text!r} needs a unit for {what}: one of {'|'.join(units)}"
            + (" (a unit is required)" if unit == "" else f", got {unit!r}")
        )
    return value * units[unit]


def _parse_profile(spec: str, kind: str, body: str) -> Motion:
    amplitude = np.zeros(6)
    period = np.full(6, np.nan)
    phase = np.zeros(6)
    opts: dict[str, float] = {}
    seen: set[str] = set()
    axis_phase: set[int] = set()
    if not body.strip():
        raise ValueError(f"motion {spec!r}: no parameters after '{kind}:'; {_MOTION_HELP}")
    for item in body.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"motion {spec!r}: {item!r} is not KEY=VALUE; {_MOTION_HELP}")
        key, val = (x.strip() for x in item.split("=", 1))
        key = key.lower()
        if key in seen:
            raise ValueError(f"motion {spec!r}: {key!r} given twice")
        seen.add(key)
        if key in AXES:
            j = AXES.index(key)
            units, what = (_LENGTH, "a translation") if j < 3 else (_ANGLE, "a rotation")
            amplitude[j] = _quantity(spec, key, val, units, what)
        elif key == "period" or (kind == "sin" and key.startswith("period_") and key[7:] in AXES):
            p = _quantity(spec, key, val, _TIME, "a period")
            if not p > 0:
                raise ValueError(f"motion {spec!r}: {key}={val!r} must be > 0")
            if key == "period":
                period[np.isnan(period)] = p
                opts["period"] = p
            else:
                period[AXES.index(key[7:])] = p
        elif key == "phase" or (kind == "sin" and key.startswith("phase_") and key[6:] in AXES):
            ph = _quantity(spec, key, val, _ANGLE, "a phase")
            if key == "phase":
                opts["phase"] = ph
            else:
                phase[AXES.index(key[6:])] = ph
                axis_phase.add(AXES.index(key[6:]))
        elif key == "start":
            opts["start"] = _quantity(spec, key, val, _TIME, "a start time")
        elif kind == "breath" and key in ("n", "inhale"):
            try:
                opts[key] = float(val)
            except ValueError:
                raise ValueError(f"motion {spec!r}: {key}={val!r} is not a number") from None
        else:
            allowed = list(AXES) + ["period", "phase", "start"]
            allowed += ["period_AXIS", "phase_AXIS"] if kind == "sin" else ["n", "inhale"]
            raise ValueError(f"motion {spec!r}: unknown key {key!r} for '{kind}:' (allowed: {', '.join(allowed)})")
    if not np.any(amplitude != 0):
        raise ValueError(f"motion {spec!r}: no non-zero amplitude on any axis {AXES}")
    if "period" not in opts and (kind == "breath" or np.any(np.isnan(period[amplitude != 0]))):
        raise ValueError(f"motion {spec!r}: missing period=…s")
    start = opts.get("start", 0.0)
    if kind == "sin":
        if "phase" in opts:
            for j in range(6):
                if j not in axis_phase:
                    phase[j] = opts["phase"]
        period[np.isnan(period)] = 1.0  # axes with zero amplitude: irrelevant
        return SinusoidalMotion(amplitude, period, phase, start=start)
    n = opts.get("n", 2)
    if n != int(n) or n < 1:
        raise ValueError(f"motion {spec!r}: n={n} must be an integer ≥ 1")
    f = opts.get("inhale", 0.4)
    if not 0 < f < 1:
        raise ValueError(f"motion {spec!r}: inhale={f} must be a fraction of the period in (0, 1)")
    return BreathingMotion(amplitude, opts["period"], n=int(n), inhale_fraction=f,
                           phase=opts.get("phase", 0.0), start=start)


def parse_motion(spec: str) -> Motion:
    """Parse a CLI motion spec into a :class:`Motion`.

    Forms: ``"none"`` (static); ``"sin:ty=7mm,tz=15mm,period=5s"`` (amplitudes with units
    mm|cm|m for tx/ty/tz, deg|rad for rx/ry/rz; ``period`` in s|ms; optional ``phase=…deg``,
    per-axis ``period_tz=…``/``phase_tz=…``, ``start=…s``); ``"breath:ty=10mm,period=4s"``
    (optional ``n=2``, ``inhale=0.4`` the inhale fraction, ``phase``, ``start``); a path to a
    trajectory CSV (or ``"csv:PATH"``; see :meth:`TrajectoryMotion.from_csv`); several
    profiles joined by ``+`` compose (``M = M_1 @ M_2``). Raises ``ValueError`` with the
    offending part on bad input.
    """
    if not isinstance(spec, str):
        raise ValueError(f"motion: expected a string, got {type(spec).__name__}")
    text = spec.strip()
    if text.lower() in ("none", "static", "0", ""):
        return StaticMotion()
    if text.lower().startswith("csv:"):
        return TrajectoryMotion.from_csv(text[4:].strip())
    if os.path.isfile(text) or text.lower().endswith(".csv"):
        if not os.path.isfile(text):
            raise ValueError(f"motion {spec!r}: trajectory file not found")
        return TrajectoryMotion.from_csv(text)
    parts = [p.strip() for p in text.split("+")]
    motions = []
    for part in parts:
        kind, sep, body = part.partition(":")
        kind = kind.strip().lower()
        if not sep or kind not in ("sin", "breath"):
            raise ValueError(f"motion {spec!r}: cannot read {part!r}; {_MOTION_HELP}")
        motions.append(_parse_profile(spec, kind, body))
    return motions[0] if len(motions) == 1 else ComposedMotion(*motions)
