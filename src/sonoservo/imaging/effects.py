"""Acquisition effects of a real scanner on the simulated B-mode images (docs/MODEL.md §10).

The simulator slices a fixed volume, so a tissue point keeps its grey level from every view.
A scanner does not: gain and TGC change, strong reflectors cast shadows along the beams, part
of the transducer loses contact, the probe's force compresses the tissue. Each effect here is
a small, validated model with SI/dB parameters; :class:`ImagingEffects` applies several, in
physical order, to the log-compressed grey levels (float32 stacks ``(F, nv, nu)``) of the
window a sensor renders:

    compression → shadow → gain and TGC → contact loss → display range [0, 255]

Gains are applied as a scanner applies them to a log-compressed image: G dB shift the grey
level by ``G·255/DR`` (DR the dynamic range, dB). The display saturates at [0, 255]: the
result is clipped there, as on a scanner's display (the physics of an 8-bit display, not a
silent clip of the parameters).

Geometry: the window's pixels in the probe frame come from the sensor's
:class:`~sonoservo.imaging.probes.Frames`; in each frame the image pixel (u, v) lies at the
in-plane coordinates ``X = s_x (u − u0)`` (lateral) and ``Y = s_y v`` (along the beam from the
transducer face, the first row). A scan line is an image column (linear probe; the tilted
frames of a motorized probe and the layers of a matrix block alike) or, for a convex probe,
the ray from the apex ``(0, −R)``; the depth of a pixel is its distance to the face along its
scan line (``Y``, or ``hypot(X, Y + R) − R``).

The time, the contact force and the tilt reach the effects through :meth:`ImagingEffects.set_state`
(``Sensor.set_acquisition``). The occluders of :class:`Shadow`, the text form and the parser
are in :mod:`sonoservo.imaging.effects_spec`.

>>> fx = ImagingEffects([GainStep(step_db=6.0, at_s=1.0)], dynamic_range_db=60.0)
>>> fx.set_state(t=2.0)
>>> round(fx.gain_db(), 3), fx.spec()
(6.0, 'gain:step=6dB,at=1s')
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from sonoservo.imaging.effects_spec import Occluder, attenuation_volume, effect_spec, rib_occluder
from sonoservo.imaging.probes import Frames
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume

__all__ = ["AcquisitionState", "GainDrift", "GainStep", "TGC", "Shadow", "ContactLoss", "Compression",
           "ImagingEffects", "EffectBinding", "contact_state"]


def _check(cls, name, value, lo, hi, unit, open_lo=False):
    v = float(value)
    if not math.isfinite(v) or v < lo or v > hi or (open_lo and v == lo):
        lb = "(" if open_lo else "["
        raise ValueError(f"{cls}.{name}={value!r}{unit}: expected {lb}{lo:g}, {hi:g}]{unit}")
    return v


@dataclass
class AcquisitionState:
    """What the effects read at each period: time ``t`` (s), contact force ``force`` (N,
    None = unknown: no compression, no force-driven contact loss) and the in-plane ``tilt``
    of the probe relative to the skin normal (rad, positive lifts the +x_p side; None = unknown)."""

    t: float = 0.0
    force: float | None = None
    tilt: float | None = None


class _Effect:
    """Base: a frozen dataclass with a profile name, an order, a text form and a check."""

    profile = ""
    order = 2

    def spec(self) -> str:
        """The text form; :func:`~sonoservo.imaging.effects_spec.parse_imaging` reads it back."""
        return effect_spec(self)

    def params(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class GainDrift(_Effect):
    """A sinusoidal gain drift ``g(t) = drift_db · sin(2π t / period_s + phase)`` (dB; phase rad)."""

    drift_db: float
    period_s: float
    phase: float = 0.0
    profile = "gain"

    def __post_init__(self):
        _check("GainDrift", "drift_db", self.drift_db, -40.0, 40.0, " dB")
        _check("GainDrift", "period_s", self.period_s, 0.0, 1e6, " s", open_lo=True)
        _check("GainDrift", "phase", self.phase, -100.0, 100.0, " rad")

    def gain_db(self, t: float) -> float:
        return self.drift_db * math.sin(2.0 * math.pi * t / self.period_s + self.phase)


@dataclass(frozen=True)
class GainStep(_Effect):
    """A gain step: ``g(t) = step_db`` for ``t ≥ at_s`` (s), 0 before (dB)."""

    step_db: float
    at_s: float = 0.0
    profile = "gain"

    def __post_init__(self):
        _check("GainStep", "step_db", self.step_db, -40.0, 40.0, " dB")
        _check("GainStep", "at_s", self.at_s, 0.0, 1e6, " s")

    def gain_db(self, t: float) -> float:
        return self.step_db if t >= self.at_s else 0.0


@dataclass(frozen=True)
class TGC(_Effect):
    """A change of time-gain compensation: ``g(d) = offset_db + slope_db_per_m · d`` (dB) at
    depth d (m) along the scan line, from ``at_s`` (s) on (the spec writes the slope in dB/cm)."""

    slope_db_per_m: float
    offset_db: float = 0.0
    at_s: float = 0.0
    profile = "tgc"

    def __post_init__(self):
        _check("TGC", "slope_db_per_m", self.slope_db_per_m, -2000.0, 2000.0, " dB/m")
        _check("TGC", "offset_db", self.offset_db, -40.0, 40.0, " dB")
        _check("TGC", "at_s", self.at_s, 0.0, 1e6, " s")


@dataclass(frozen=True)
class Shadow(_Effect):
    """View-dependent shadowing by strong reflectors (bone, gas, a needle).

    The occluders are an attenuation field a(p) (dB/m, one way) on the grid of the rendering
    volume: ``volume`` (a :class:`Volume` of that grid), or built from ``occluders``
    (:class:`~sonoservo.imaging.effects_spec.Occluder` primitives), or ``preset="rib"`` (the
    embedded phantom's rib, :func:`~sonoservo.imaging.effects_spec.rib_occluder`, with
    ``attenuation_db_m``), or ``path`` (a volume file). At each pose the field is sampled along
    every scan line from the transducer face, and a pixel at depth d on its line loses
    ``A = 2 ∫₀^d a ds`` dB (two ways): its grey level drops by ``A·255/DR``. The occluder itself
    shows bright: ``grey ← grey + (bright − grey)·a(p)/a_max`` (``bright`` grey level, None = off).
    """

    occluders: tuple = ()
    preset: str | None = None
    attenuation_db_m: float = 4000.0
    volume: Volume | None = None
    path: str | None = None
    bright: float | None = 230.0
    profile = "shadow"
    order = 1

    def __post_init__(self):
        object.__setattr__(self, "occluders", tuple(self.occluders))
        n = sum((bool(self.occluders), self.preset is not None, self.volume is not None, self.path is not None))
        if n != 1:
            raise ValueError("Shadow: give exactly one of occluders, preset='rib', volume or path")
        if self.preset is not None and self.preset != "rib":
            raise ValueError(f"Shadow.preset={self.preset!r}: expected 'rib'")
        if any(not isinstance(o, Occluder) for o in self.occluders):
            raise ValueError("Shadow.occluders: expected Occluder primitives")
        _check("Shadow", "attenuation_db_m", self.attenuation_db_m, 0.0, 1e5, " dB/m", open_lo=True)
        if self.bright is not None:
            _check("Shadow", "bright", self.bright, 0.0, 255.0, " grey")

    def field(self, like: Volume) -> Volume:
        """The attenuation field (dB/m) on the grid of ``like``."""
        if self.path is not None or self.volume is not None:
            from sonoservo.imaging.volume import load_volume

            v = self.volume if self.volume is not None else load_volume(self.path)
            if v.data.shape != like.data.shape:
                raise ValueError(f"Shadow: the attenuation volume has {v.shape_xyz} voxels, the rendered volume "
                                 f"{like.shape_xyz}: they must share one grid")
            return v
        occ = self.occluders or (rib_occluder(like.shape_xyz, like.spacing, self.attenuation_db_m),)
        return attenuation_volume(occ, like)


@dataclass(frozen=True)
class ContactLoss(_Effect):
    """Columns that lose contact fade to noise ``level + noise·|n|``, n ~ N(0, 1) per pixel.

    Lost scan lines (by their lateral position ξ on the face, m): the ``fraction`` of the
    face from ``side`` (``"left"`` = −x_p); with ``stiffness`` (N/m) and a known force F and
    tilt θ, the lines whose penetration ``F/k + slack − ξ sin θ`` is below 0; with
    ``force_min`` (N), every line while F < force_min. The edge fades over ``fade`` (m).
    """

    fraction: float = 0.0
    side: str = "left"
    fade: float = 1e-3
    noise: float = 8.0
    level: float = 0.0
    force_min: float | None = None
    stiffness: float | None = None
    slack: float = 0.0
    profile = "contact"
    order = 3

    def __post_init__(self):
        _check("ContactLoss", "fraction", self.fraction, 0.0, 1.0, "")
        if self.side not in ("left", "right"):
            raise ValueError(f"ContactLoss.side={self.side!r}: expected 'left' or 'right'")
        _check("ContactLoss", "fade", self.fade, 0.0, 0.05, " m")
        _check("ContactLoss", "noise", self.noise, 0.0, 100.0, " grey")
        _check("ContactLoss", "level", self.level, 0.0, 255.0, " grey")
        _check("ContactLoss", "slack", self.slack, 0.0, 0.05, " m")
        if self.force_min is not None:
            _check("ContactLoss", "force_min", self.force_min, 0.0, 100.0, " N")
        if self.stiffness is not None:
            _check("ContactLoss", "stiffness", self.stiffness, 0.0, 1e6, " N/m", open_lo=True)

    def weight(self, xi: np.ndarray, face: tuple[float, float], st: AcquisitionState) -> np.ndarray | float:
        """The loss weight (0 kept … 1 noise) of scan lines at face positions ``xi`` (m)."""
        w = 0.0
        lo, hi = face
        edge = max(self.fade, 1e-9)
        if self.fraction > 0:
            b = lo + self.fraction * (hi - lo) if self.side == "left" else hi - self.fraction * (hi - lo)
            s = (b - xi) if self.side == "left" else (xi - b)
            w = np.clip(s / edge + 0.5, 0.0, 1.0) if self.fade > 0 else (s > 0).astype(np.float32)
        if st.force is not None and self.force_min is not None and st.force < self.force_min:
            return np.ones_like(xi)
        if self.stiffness is not None and st.force is not None and st.tilt is not None:
            pen = max(st.force, 0.0) / self.stiffness + self.slack - xi * math.sin(st.tilt)
            sl = max(abs(math.sin(st.tilt)), 1e-9) * edge
            w = np.maximum(w, np.clip(-pen / sl + 0.5, 0.0, 1.0))
        return w


@dataclass(frozen=True)
class Compression(_Effect):
    """Axial compression of the tissue under the probe.

    A tissue point at depth D below the undeformed skin moves deeper by ``w(D) = δ e^(−D/L)``,
    ``δ = F/k`` (the surface follows the face, the deep tissue stays): seen from the probe, a
    point the rigid simulator renders at depth d₀ appears at ``d = d₀ + δ e^(−(d₀ + δ)/L)``.
    ``stiffness`` k in N/m (the spec also takes E in kPa, k = E·S/L with S = ``area`` m²),
    ``decay`` L in m; ``max_force`` (N) bounds F (extra rows are rendered above the window for
    it); it must keep the map monotone, ``max_force/k < L`` (None: min(10 N, k·L/2)).
    """

    stiffness: float = 1000.0
    decay: float = 0.02
    max_force: float | None = None
    profile = "compression"
    order = 0

    def __post_init__(self):
        _check("Compression", "stiffness", self.stiffness, 0.0, 1e7, " N/m", open_lo=True)
        _check("Compression", "decay", self.decay, 0.0, 0.5, " m", open_lo=True)
        if self.max_force is not None:
            _check("Compression", "max_force", self.max_force, 0.0, 1e3, " N", open_lo=True)
            if self.max_force / self.stiffness >= self.decay:
                raise ValueError(f"Compression.max_force={self.max_force:g} N: max_force/stiffness = "
                                 f"{self.max_force / self.stiffness * 1e3:g} mm must be below decay = "
                                 f"{self.decay * 1e3:g} mm (else the displaced tissue folds over)")

    @property
    def force_bound(self) -> float:
        """The largest force (N) the model follows (larger forces are clipped to it)."""
        return self.max_force if self.max_force is not None else min(10.0, 0.5 * self.stiffness * self.decay)

    def source_depth(self, d: np.ndarray, force: float) -> np.ndarray:
        """The rigid-render depth d₀ (m) seen at depth d (m) under force F (N): d₀ + u(d₀) = d."""
        delta = min(max(force, 0.0), self.force_bound) / self.stiffness
        d0 = np.array(d, dtype=np.float64)
        if delta == 0.0:
            return d0
        for _ in range(12):   # a contraction of factor ≤ δ/L < 1
            d0 = d - delta * np.exp(-(d0 + delta) / self.decay)
        return d0


_ORDER = (Compression, Shadow, GainDrift, GainStep, TGC, ContactLoss)


class ImagingEffects:
    """Several acquisition effects, applied in physical order (module docstring), seeded.

    effects : a sequence of the models above (at most one Compression and one ContactLoss);
    dynamic_range_db : DR of the log compression (dB; the embedded phantom's is 60);
    seed : the seed of the random parts (contact-loss noise); :meth:`reset` restarts it.
    """

    def __init__(self, effects=(), dynamic_range_db: float = 60.0, seed: int = 0):
        self.effects = tuple(sorted(effects, key=lambda e: e.order))
        for e in self.effects:
            if not isinstance(e, _ORDER):
                raise ValueError(f"ImagingEffects: {e!r} is not an acquisition effect")
        for kind in (Compression, ContactLoss):
            if sum(isinstance(e, kind) for e in self.effects) > 1:
                raise ValueError(f"ImagingEffects: at most one {kind.__name__}")
        self.dynamic_range_db = _check("ImagingEffects", "dynamic_range_db", dynamic_range_db, 1.0, 200.0, " dB")
        self.seed = int(seed)
        self._fields: dict = {}
        self.reset()

    def reset(self) -> None:
        """Back to t = 0, no force or tilt, and the noise at its seed."""
        self.state = AcquisitionState()
        self.rng = np.random.default_rng(self.seed)

    def set_state(self, t: float = 0.0, force: float | None = None, tilt: float | None = None) -> None:
        """The time (s), contact force (N) and tilt (rad) of the next images."""
        self.state = AcquisitionState(float(t), None if force is None else float(force),
                                      None if tilt is None else float(tilt))

    def of(self, kind):
        return tuple(e for e in self.effects if isinstance(e, kind))

    def gain_db(self) -> float:
        """The global gain change (dB) now: the sum of the gain profiles."""
        return float(sum(e.gain_db(self.state.t) for e in self.of((GainDrift, GainStep))))

    def spec(self) -> str:
        return "+".join(e.spec() for e in self.effects) or "none"

    def __repr__(self) -> str:
        return f"ImagingEffects({self.spec()!r}, dynamic_range_db={self.dynamic_range_db:g}, seed={self.seed})"

    def __bool__(self) -> bool:
        return bool(self.effects)

    def shadow_field(self, volume: Volume) -> Volume | None:
        """The summed attenuation field (dB/m) of the Shadow effects on ``volume``'s grid (cached)."""
        sh = self.of(Shadow)
        if not sh:
            return None
        hit = self._fields.get(id(volume))
        if hit is None or hit[0] is not volume:     # the volume is kept: its id is not reused
            data = sum(s.field(volume).data.astype(np.float32) for s in sh)
            hit = self._fields[id(volume)] = (volume, Volume(np.ascontiguousarray(data, np.float32), volume.spacing))
        return hit[1]

    def bind(self, volume: Volume, probe, frames: Frames) -> "EffectBinding":
        """Precompute what the effects need for the window ``frames`` of ``probe`` in ``volume``."""
        return EffectBinding(self, volume, probe, frames)


def _geometry(probe, frames: Frames):
    """In-plane image indices of the window, depth m and face position ξ m of its pixels
    ((nv, 1) and (1, nu) for a linear probe, (nv, nu) for a convex one), the face's extent
    (lo, hi) m and the convex radius R (0 linear)."""
    sx, sy = probe.pixel_size[:2]
    R = float(getattr(probe, "convex_radius", 0.0) or 0.0)
    u = frames.u_lo + np.arange(frames.nu, dtype=np.float64)
    v = frames.v_lo + np.arange(frames.nv, dtype=np.float64)
    X = sx * (u - probe.u0)[None, :]
    Y = sy * v[:, None]
    if R <= 0:
        half = 0.5 * probe.width * sx
        return u, v, Y, X, (-half, half), R
    r = np.hypot(X, Y + R)
    phi = np.arctan2(X, Y + R)
    half = 0.5 * R * probe.convex_fov
    return u, v, r - R, R * phi, (-half, half), R


class EffectBinding:
    """The effects bound to one window: the frames to render (the window grown by the rows
    compression needs above it), the precomputed geometry, buffers and the shadow's scan lines."""

    def __init__(self, fx: ImagingEffects, volume: Volume, probe, frames: Frames):
        self.fx = fx
        self.window = frames
        self.probe = probe
        sx, sy = probe.pixel_size[:2]
        self.sy = sy
        self.u, self.v, self.depth, self.xi, self.face, self.R = _geometry(probe, frames)
        comp = fx.of(Compression)
        self.comp = comp[0] if comp else None
        self.extra = 0 if self.comp is None else int(math.ceil(self.comp.force_bound / self.comp.stiffness / sy)) + 2
        e = self.extra
        self.frames = frames if e == 0 else Frames(frames.origin - e * frames.dv, frames.du, frames.dv, frames.nu,
                                                   frames.nv + e, frames.u_lo, frames.v_lo - e)
        self.k = 255.0 / fx.dynamic_range_db
        self._tgc_field = [(t.at_s, ((t.offset_db + t.slope_db_per_m * np.maximum(self.depth, 0.0)) * self.k)
                            .astype(np.float32)) for t in fx.of(TGC)]
        cl = fx.of(ContactLoss)
        self.contact = cl[0] if cl else None
        self._nbuf = np.empty((frames.n_frames, frames.nv, frames.nu), np.float32) if self.contact else None
        self.att = fx.shadow_field(volume)
        if self.att is not None:
            from sonoservo.imaging.effects_spec import scan_lines

            self.lines = scan_lines(probe, frames, self.depth, self.R)
            lf = self.lines.frames
            self._abuf = np.empty((lf.n_frames, lf.nv, lf.nu), np.float32)
            self._cbuf = np.empty_like(self._abuf)
            self.amax = float(self.att.data.max()) or 1.0
            self.bright = max((s.bright for s in fx.of(Shadow) if s.bright is not None), default=None)

    def apply(self, rendered: np.ndarray, T: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The effects on ``rendered`` (F, nv + extra, nu), written into ``out`` (F, nv, nu); T the pose."""
        st = self.fx.state
        if self.comp is not None:
            self._compress(rendered, out, st)
        elif rendered is not out:
            out[...] = rendered
        if self.att is not None:
            self._shadow(out, T)
        g = self.fx.gain_db() * self.k
        if g != 0.0:
            out += np.float32(g)
        for at, f in self._tgc_field:
            if st.t >= at:
                out += f
        if self.contact is not None:
            w = self.contact.weight(self.xi, self.face, st)
            if np.any(w):
                n = self._nbuf
                self.fx.rng.standard_normal(dtype=np.float32, out=n)
                np.abs(n, out=n)
                n *= np.float32(self.contact.noise)
                n += np.float32(self.contact.level)
                w = np.asarray(w, np.float32)
                out *= 1.0 - w
                out += w * n
        np.clip(out, 0.0, 255.0, out=out)
        return out

    def _compress(self, ext: np.ndarray, out: np.ndarray, st: AcquisitionState) -> None:
        """Resample each scan line along depth: out(d) = rendered(d₀(d)) (bilinear)."""
        F = st.force or 0.0
        d0 = self.comp.source_depth(self.depth, F)
        sx, sy = self.probe.pixel_size[:2]
        if self.R <= 0:     # along the columns: one source row per row
            rows = np.clip(d0[:, 0] / sy - self.frames.v_lo, 0.0, ext.shape[1] - 1.001)
            r0 = rows.astype(np.intp)
            w = (rows - r0).astype(np.float32)[None, :, None]
            a = ext[:, r0, :]
            out[...] = a + (ext[:, r0 + 1, :] - a) * w
            return
        r0 = self.R + d0    # along the ray from the apex
        phi = self.xi / self.R
        rows = np.clip((r0 * np.cos(phi) - self.R) / sy - self.frames.v_lo, 0.0, ext.shape[1] - 1.0)
        cols = np.clip(self.probe.u0 + r0 * np.sin(phi) / sx - self.window.u_lo, 0.0, ext.shape[2] - 1.0)
        _bilinear(ext, rows, cols, out)

    def _shadow(self, out: np.ndarray, T: np.ndarray) -> None:
        ln = self.lines
        dens = render_frames(self.att, T, ln.frames, out=self._abuf).images
        np.maximum(dens, 0.0, out=dens)
        dens *= ln.valid
        cum = np.cumsum(dens, axis=ln.axis, out=self._cbuf)
        cum -= 0.5 * dens
        cum *= np.float32(2.0 * ln.step * self.k)   # two-way dB → grey
        A, a = ln.at_pixels(cum), ln.at_pixels(dens)
        if self.bright is not None:
            occ = np.clip(a / np.float32(self.amax), 0.0, 1.0)
            out += occ * (np.float32(self.bright) - out)
        out -= A


def _bilinear(src: np.ndarray, rows: np.ndarray, cols: np.ndarray, out: np.ndarray) -> None:
    """out[f] = src[f] bilinearly sampled at fractional (rows, cols) (nv, nu) per frame."""
    r0 = np.minimum(np.floor(rows).astype(np.intp), src.shape[1] - 2) if src.shape[1] > 1 else np.zeros_like(rows, np.intp)
    c0 = np.minimum(np.floor(cols).astype(np.intp), src.shape[2] - 2) if src.shape[2] > 1 else np.zeros_like(cols, np.intp)
    wr = (rows - r0).astype(np.float32)
    wc = (cols - c0).astype(np.float32)
    r1 = np.minimum(r0 + 1, src.shape[1] - 1)
    c1 = np.minimum(c0 + 1, src.shape[2] - 1)
    a, b, c, d = src[:, r0, c0], src[:, r0, c1], src[:, r1, c0], src[:, r1, c1]
    out[...] = (a + (b - a) * wc) * (1 - wr) + (c + (d - c) * wc) * wr


def contact_state(model, T_world_p: np.ndarray) -> tuple[float, float]:
    """The contact force (N) and in-plane tilt (rad) of a probe at ``T_world_p`` on the skin
    plane of a :class:`~sonoservo.servo.force.ContactModel` (static: ``k δ``, no damping).

    The face point at lateral ξ penetrates by ``δ(ξ) = δ₀ − ξ nₚ·x``, nₚ the skin normal in the
    probe frame, so the tilt is ``θ = asin(nₚ·x)`` (positive lifts +x_p) — what
    :class:`ContactLoss` reads.

    >>> from sonoservo.servo.force import ContactModel
    >>> m = ContactModel(point=[0, 0, 0], normal=[0, -1, 0], stiffness=1000.0, tip_p=[0, 0, 0])
    >>> T = np.eye(4); T[1, 3] = 1e-3                       # 1 mm into the tissue, beam along +y
    >>> f, th = contact_state(m, T); round(f, 6), round(th, 6)
    (1.0, 0.0)
    """
    T = np.asarray(T_world_p, float)
    n = np.asarray(model.normal, float)
    delta = float(n @ (np.asarray(model.point, float) - model.tip_world(T)))
    n_p = T[:3, :3].T @ n
    return max(0.0, model.stiffness * delta), math.asin(max(-1.0, min(1.0, float(n_p[0]))))
