"""The CLI's text form of a tissue motion, read into a :class:`~sonoservo.sim.motion.Motion`.

Units: every amplitude, period, phase and start time carries its unit in the text
(``mm|cm|m``, ``deg|rad``, ``s|ms``); the result is in SI (m, rad, s). Frames: the
amplitudes are those of the pose vector of :mod:`sonoservo.sim.motion` (translation of the
volume origin in its initial frame, θu rotation about it); ``+`` composes profiles as
``M = M_1 @ M_2`` (the second in the frame moved by the first). ``step:AXIS=VALUE,...,at=Ts`` is a
sudden step of the pose at ``at``, held after (:class:`~sonoservo.sim.motion_step.StepMotion`):
``sin:ty=7mm,tz=15mm,period=5s+step:tz=20mm,rx=10deg,at=5s`` is the Fig. 9 motion with a step.
"""

from __future__ import annotations

import os
import re

import numpy as np

from sonoservo.sim.motion import (AXES, BreathingMotion, ComposedMotion, Motion, SinusoidalMotion, StaticMotion,
                                  TrajectoryMotion)
from sonoservo.sim.motion_step import StepMotion

__all__ = ["check_motion", "parse_motion"]

_UNIT = re.compile(r"^([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Zµ]*)$")
_LENGTH = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}
_ANGLE = {"rad": 1.0, "deg": np.pi / 180.0}
_TIME = {"s": 1.0, "ms": 1e-3}

_MOTION_HELP = (
    "expected 'none', 'sin:AXIS=VALUE,...,period=Ts[,phase=Ddeg][,start=Ts]', "
    "'breath:AXIS=VALUE,...,period=Ts[,n=2][,inhale=0.4][,phase=Ddeg][,start=Ts]', "
    "'step:AXIS=VALUE,...,at=Ts' (a step of the pose at time at, held after), "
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
    if not np.isfinite(value * units[unit]):
        raise ValueError(f"motion {spec!r}: {key}={text!r} is not a finite {what}")
    return value * units[unit]


def _items(spec: str, body: str):
    """The ``KEY=VALUE`` items of a profile's body, keys lower-cased: (key, value text); an item
    without ``=`` or a key given twice is a ValueError naming it."""
    seen: set[str] = set()
    items = [x.strip() for x in body.split(",")]
    if items != [""] and "" in items:
        raise ValueError(f"motion {spec!r}: an empty item (two commas, or one at an end); {_MOTION_HELP}")
    for item in items:
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"motion {spec!r}: {item!r} is not KEY=VALUE; {_MOTION_HELP}")
        key, val = (x.strip() for x in item.split("=", 1))
        key = key.lower()
        if key in seen:
            raise ValueError(f"motion {spec!r}: {key!r} given twice")
        seen.add(key)
        yield key, val


def _axis_quantity(spec: str, key: str, val: str) -> float:
    """The value of an axis key (tx…tz: a length, rx…rz: an angle), in m or rad."""
    if AXES.index(key) < 3:
        return _quantity(spec, key, val, _LENGTH, "a translation")
    angle = _quantity(spec, key, val, _ANGLE, "a rotation")
    if abs(angle) > np.pi:   # a pose turned by 400° is the pose turned by 40°: refused, not wrapped
        raise ValueError(f"motion {spec!r}: {key}={val!r} is a rotation of more than 180° (the pose would wrap "
                         f"round); expected |{key}| ≤ 180 deg")
    return angle


def _parse_step(spec: str, body: str) -> StepMotion:
    """``step:`` keys: the axes (the step, with units) and ``at`` (its time, s|ms; required)."""
    offset = np.zeros(6)
    at = None
    for key, val in _items(spec, body):
        if key in AXES:
            offset[AXES.index(key)] = _axis_quantity(spec, key, val)
        elif key == "at":
            at = _quantity(spec, key, val, _TIME, "the time of the step")
        else:
            raise ValueError(f"motion {spec!r}: unknown key {key!r} for 'step:' (allowed: {', '.join(AXES)}, at)")
    if not np.any(offset != 0):
        raise ValueError(f"motion {spec!r}: the step has no non-zero amplitude on any axis {AXES}")
    if at is None:
        raise ValueError(f"motion {spec!r}: missing at=…s (the time of the step)")
    if at < 0:
        raise ValueError(f"motion {spec!r}: at={at:g} s must be ≥ 0 (the run starts at t = 0)")
    return StepMotion(offset, at)


def _parse_profile(spec: str, kind: str, body: str) -> Motion:
    amplitude = np.zeros(6)
    period = np.full(6, np.nan)
    phase = np.zeros(6)
    opts: dict[str, float] = {}
    axis_phase: set[int] = set()
    if not body.strip():
        raise ValueError(f"motion {spec!r}: no parameters after '{kind}:'; {_MOTION_HELP}")
    for key, val in _items(spec, body):
        if key in AXES:
            amplitude[AXES.index(key)] = _axis_quantity(spec, key, val)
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


def parse_motion(spec: str, period: float | None = None, duration: float | None = None,
                 option: str = "--motion") -> Motion:
    """Parse a CLI motion spec into a :class:`Motion`.

    Forms: ``"none"`` (static); ``"sin:ty=7mm,tz=15mm,period=5s"`` (amplitudes with units
    mm|cm|m for tx/ty/tz, deg|rad for rx/ry/rz; ``period`` in s|ms; optional ``phase=…deg``,
    per-axis ``period_tz=…``/``phase_tz=…``, ``start=…s``); ``"breath:ty=10mm,period=4s"``
    (optional ``n=2``, ``inhale=0.4`` the inhale fraction, ``phase``, ``start``); a path to a
    trajectory CSV (or ``"csv:PATH"``; see :meth:`TrajectoryMotion.from_csv`);
    ``"step:tz=20mm,rx=10deg,at=5s"`` (a step of the pose at ``at``, held after); several
    profiles joined by ``+`` compose (``M = M_1 @ M_2``). Raises ``ValueError`` with the
    offending part on bad input. With the control ``period`` (s) and the tracked
    ``duration`` (s) the motion is also checked against them (:func:`check_motion`).
    """
    motion = _parse(spec)
    if period is not None:
        check_motion(motion, period, duration, option, spec)
    return motion


def _parse(spec: str) -> Motion:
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
        if not sep or kind not in ("sin", "breath", "step"):
            raise ValueError(f"motion {spec!r}: cannot read {part!r}; {_MOTION_HELP}")
        try:
            motions.append(_parse_step(spec, body) if kind == "step" else _parse_profile(spec, kind, body))
        except ValueError as exc:
            msg = str(exc)
            raise ValueError(msg if msg.startswith("motion ") else f"motion {spec!r}: {msg}") from None
    return motions[0] if len(motions) == 1 else ComposedMotion(*motions)


def _too_fast(label: str, what: str, p: float, period: float) -> str | None:
    if p >= 2.0 * period:
        return None
    return (f"{label}: its {what} has a period of {p:g} s ({1.0 / p:.3g} Hz), shorter than two control periods "
            f"({2.0 * period:g} s at --period {period:g} s: above half the control rate, "
            f"{0.5 / period:.3g} Hz): sampled every {period:g} s it shows no motion or a slower false one; "
            f"use a period ≥ {2.0 * period:g} s or --period ≤ {p / 2.0:g} s")


def _motion_problem(m: Motion, label: str, period: float, duration: float | None) -> str | None:
    if isinstance(m, ComposedMotion):
        return next((x for x in (_motion_problem(c, label, period, duration) for c in m.motions) if x), None)
    if isinstance(m, SinusoidalMotion):
        for j in np.flatnonzero(m.amplitude != 0):
            msg = _too_fast(label, f"{AXES[j]} sinusoid", float(m.period[j]), period)
            if msg:
                return msg
    if isinstance(m, BreathingMotion):
        msg = _too_fast(label, "breathing cycle", m.period, period)
        if msg:
            return msg
    if isinstance(m, StepMotion) and duration is not None and m.at > duration:
        return (f"{label}: the step at={m.at:g}s is after the end of the tracked time ({duration:g} s, "
                f"--duration): the run would see no step; use at ≤ {duration:g} s")
    if isinstance(m, (SinusoidalMotion, BreathingMotion)) and duration and m.start >= duration:
        return (f"{label}: start={m.start:g}s is at or after the end of the tracked time ({duration:g} s, "
                f"--duration): the run would see no motion; use start < {duration:g} s")
    if isinstance(m, TrajectoryMotion) and m.times.size >= 2 and duration is not None:
        t0, t1 = float(m.times[0]), float(m.times[-1])
        if m.outside != "loop" and (t0 >= duration or t1 <= 0) and duration > 0:
            return (f"{label}: the trajectory {m.source} covers [{t0:g}, {t1:g}] s, outside the tracked time "
                    f"[0, {duration:g}] s (--duration): the run would hold one pose, no motion; its times "
                    f"t are in s from the start of the run")
        if m.outside == "error" and (t0 > 0 or t1 < duration):
            return (f"{label}: the trajectory {m.source} covers [{t0:g}, {t1:g}] s, not the whole tracked "
                    f"time [0, {duration:g}] s (--duration)")
    return None


def check_motion(motion: Motion, period: float, duration: float | None = None, option: str = "--motion",
                 spec: str | None = None) -> None:
    """Refuse a motion the run cannot see: a sinusoid or breathing cycle whose period is
    shorter than two control periods (frequency above half the control rate,
    1/(2·``period``)), a profile that starts at or after the tracked ``duration``, or a
    trajectory whose recorded times [t₀, t₁] lie wholly outside [0, ``duration``] (it would
    hold one pose). ``period`` and ``duration`` in s; ValueError naming ``option``, the
    profile or file and the limits.

    >>> check_motion(parse_motion("sin:ty=5mm,period=5s"), period=0.04, duration=12.0)
    """
    if not (np.isfinite(period) and period > 0):
        raise ValueError(f"--period: must be > 0 s, got {period}")
    label = f"{option} {spec!r}" if spec is not None else f"{option} {motion!r}"
    msg = _motion_problem(motion, label, float(period), None if duration is None else float(duration))
    if msg:
        raise ValueError(msg)
