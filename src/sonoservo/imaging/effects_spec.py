"""Occluders, scan lines and the text form of the acquisition effects (docs/MODEL.md §10).

- :class:`Occluder`: a rib-like elliptic cylinder or a needle-like thin cylinder in the
  volume frame, painted into an attenuation field (dB/m) by :func:`attenuation_volume`;
  :func:`rib_occluder` is the embedded phantom's rib (``PhantomConfig(occluder="rib")``).
- :func:`scan_lines`: where the attenuation field is sampled at each pose: every scan line
  of a window, from the transducer face (the rows above the window included).
- :func:`parse_imaging`: the ``--imaging SPEC`` text, profiles joined by ``+`` as for
  ``--motion``; every effect's ``spec()`` reads back to the same model.

Grammar (units written in the text; the models hold SI)::

    none | PROFILE[+PROFILE…]
    gain:drift=DdB,period=Ts[,phase=Pdeg]        GainDrift
    gain:step=DdB[,at=Ts]                         GainStep
    tgc:slope=DdB/cm[,offset=DdB][,at=Ts]         TGC
    shadow:rib[,attenuation=AdB/cm][,bright=G|none]               Shadow(preset="rib")
    shadow:[rib|needle,]depth=Dmm,width=Wmm[,height=Hmm][,x=Xmm][,z=Zmm][,angle=Adeg]
           [,attenuation=AdB/cm][,bright=G|none]                  Shadow(occluders=(…,))
    shadow:file=PATH[,bright=G|none]                              Shadow(path=PATH)
    contact:loss=FRACTION[,side=left|right][,fade=Fmm][,noise=N][,level=L]
           [,force_min=FN][,stiffness=KN/m][,slack=Smm]           ContactLoss
    compression:stiffness=KN/m|EkPa[,area=Scm2][,decay=Lmm][,max_force=FN]   Compression

>>> fx = parse_imaging("gain:drift=6dB,period=10s+tgc:slope=0.5dB/cm")
>>> [type(e).__name__ for e in fx.effects], fx.spec()
(['GainDrift', 'TGC'], 'gain:drift=6dB,period=10s+tgc:slope=0.5dB/cm')
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from sonoservo.imaging.probes import Frames
from sonoservo.imaging.volume import Volume

__all__ = ["Occluder", "rib_occluder", "attenuation_volume", "scan_lines", "parse_imaging", "IMAGING_HELP"]

#: the phantom's rib in the default frame (mm, deg): a rib-like section near the skin, left of
#: the centre, its shadow over about 30 % of the centred ROI's columns at the identity pose
_RIB_MM = {"x": -15.0, "depth": 12.0, "z": 0.0, "width": 18.0, "height": 8.0, "angle": 12.0}
_DEFAULT_EXTENT_MM = np.array([149.4, 149.4, 100.2])   # anatomy.DEFAULT_SHAPE × DEFAULT_SPACING


@dataclass(frozen=True)
class Occluder:
    """A strong reflector: an infinite elliptic cylinder in the volume frame F_v (m, rad).

    ``kind="rib"``: axis in the x–z plane, ``angle`` from z_v towards x_v, section ``width``
    (lateral) × ``height`` (depth, default width/2); ``kind="needle"``: axis in the x–y plane,
    ``angle`` from x_v towards +y_v (down), round section of diameter ``width``. The section's
    centre is at lateral ``x``, elevation ``z`` and ``depth`` below the volume's first row of
    voxels. ``attenuation_db_m``: its attenuation (dB/m, one way).

    >>> o = Occluder(depth=6e-3, width=8e-3)
    >>> float(o.occupancy(np.array(0.0), np.array(6e-3), np.array(0.0), y0=0.0, edge=1e-4))
    1.0
    """

    depth: float
    width: float
    height: float | None = None
    x: float = 0.0
    z: float = 0.0
    angle: float = 0.0
    kind: str = "rib"
    attenuation_db_m: float = 4000.0

    def __post_init__(self):
        if self.kind not in ("rib", "needle"):
            raise ValueError(f"Occluder.kind={self.kind!r}: expected 'rib' or 'needle'")
        if self.height is None:
            object.__setattr__(self, "height", self.width / 2 if self.kind == "rib" else self.width)
        for name in ("depth", "width", "height", "x", "z", "angle", "attenuation_db_m"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name, lo, hi in (("depth", 0.0, 1.0), ("width", 1e-5, 0.2), ("height", 1e-5, 0.2),
                             ("x", -1.0, 1.0), ("z", -1.0, 1.0), ("angle", -math.pi / 2, math.pi / 2),
                             ("attenuation_db_m", 1e-3, 1e5)):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"Occluder.{name}={v!r}: expected [{lo:g}, {hi:g}]"
                                 + (" rad" if name == "angle" else " dB/m" if name.startswith("att") else " m"))

    def _axes(self):
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        if self.kind == "rib":
            return (ca, 0.0, -sa), (0.0, 1.0, 0.0), 0.5 * self.width, 0.5 * self.height
        return (0.0, 0.0, 1.0), (-sa, ca, 0.0), 0.5 * self.width, 0.5 * self.width

    def occupancy(self, X, Y, Z, y0: float, edge: float):
        """Fraction (0–1) of the occluder at points (X, Y, Z) m (broadcast), with a linear edge
        of width ``edge`` m; ``y0`` the y of the volume's first row of voxels."""
        e1, e2, h1, h2 = self._axes()
        qx, qy, qz = X - self.x, Y - (y0 + self.depth), Z - self.z
        s1 = (qx * e1[0] + qy * e1[1] + qz * e1[2]) / h1
        s2 = (qx * e2[0] + qy * e2[1] + qz * e2[2]) / h2
        sd = (np.sqrt(s1 * s1 + s2 * s2) - 1.0) * min(h1, h2)
        return np.clip(0.5 - sd / edge, 0.0, 1.0)

    def y_span(self, y0: float) -> tuple[float, float]:
        """The y range (m) the occluder can occupy."""
        if self.kind == "needle" and abs(math.sin(self.angle)) > 1e-12:
            return -math.inf, math.inf
        c = y0 + self.depth
        h = 0.5 * (self.height if self.kind == "rib" else self.width)
        return c - h, c + h


def rib_occluder(shape_xyz, spacing, attenuation_db_m: float = 4000.0) -> Occluder:
    """The embedded phantom's rib for a volume of ``shape_xyz`` voxels of ``spacing`` m: a
    section 18 × 8 mm, 12 mm deep, 15 mm left of the centre, its axis 12° from z_v, in the
    default 150 × 150 × 100 mm volume, scaled with the extent for another one.

    >>> o = rib_occluder((250, 250, 335), (0.6e-3, 0.6e-3, 0.3e-3)); round(o.depth * 1e3, 3)
    12.0
    """
    ext = (np.asarray(shape_xyz, float) - 1) * np.asarray(spacing, float) * 1e3
    s = ext / _DEFAULT_EXTENT_MM
    r = _RIB_MM
    ang = math.atan(math.tan(math.radians(r["angle"])) * s[0] / s[2])
    return Occluder(depth=r["depth"] * s[1] * 1e-3, width=r["width"] * s[0] * 1e-3, height=r["height"] * s[1] * 1e-3,
                    x=r["x"] * s[0] * 1e-3, z=r["z"] * s[2] * 1e-3, angle=ang, attenuation_db_m=attenuation_db_m)


def attenuation_volume(occluders, like: Volume) -> Volume:
    """The attenuation field (dB/m) of ``occluders`` on the grid of ``like`` (max where they overlap)."""
    nx, ny, nz = like.shape_xyz
    sx, sy, sz = like.spacing
    xs = (np.arange(nx) - (nx - 1) / 2) * sx
    ys = (np.arange(ny) - (ny - 1) / 2) * sy
    zs = (np.arange(nz) - (nz - 1) / 2) * sz
    y0, edge = float(ys[0]), float(min(sx, sy, sz))
    data = np.zeros((nz, ny, nx), np.float32)
    for o in occluders:
        lo, hi = o.y_span(y0)
        rows = np.flatnonzero((ys >= lo - 2 * edge) & (ys <= hi + 2 * edge))
        if rows.size == 0:
            continue
        Y = ys[rows][:, None]
        for k in range(nz):
            occ = o.occupancy(xs[None, :], Y, zs[k], y0, edge).astype(np.float32) * np.float32(o.attenuation_db_m)
            np.maximum(data[k, rows[0]:rows[-1] + 1], occ, out=data[k, rows[0]:rows[-1] + 1])
    return Volume(data, like.spacing, source="attenuation dB/m")


class ScanLines:
    """Where the attenuation field is sampled: ``frames`` (render them), a ``valid`` mask
    (samples above the face are 0), the sample ``step`` (m) along each line on ``axis``, and
    :meth:`at_pixels` that reads a per-sample array at the window's pixels (F, nv, nu)."""

    def __init__(self, frames, valid, step, take):
        self.frames, self.valid, self.step, self.axis, self._take = frames, valid, step, 1, take

    def at_pixels(self, arr: np.ndarray) -> np.ndarray:
        return self._take(arr)


def scan_lines(probe, frames: Frames, depth: np.ndarray, R: float) -> ScanLines:
    """The scan lines of the window ``frames`` from the transducer face: the image columns from
    row 0 (linear; the rows above a window that starts deeper are rendered too) or rays from the
    apex of a convex probe of radius ``R`` m (``depth`` (nv, nu) m, the window's depth map)."""
    sx, sy = probe.pixel_size[:2]
    F = frames.n_frames
    if R <= 0:
        v0 = min(frames.v_lo, 0)
        n = frames.v_lo + frames.nv - v0
        fr = Frames(frames.origin + (v0 - frames.v_lo) * frames.dv, frames.du, frames.dv, frames.nu, n,
                    frames.u_lo, v0)
        valid = (np.arange(v0, v0 + n) >= 0).astype(np.float32)[None, :, None]
        k = frames.v_lo - v0
        return ScanLines(fr, valid, sy, lambda a: a[:, k:k + frames.nv, :])
    u = frames.u_lo + np.arange(frames.nu)
    X = sx * (u - probe.u0)
    Y = sy * (frames.v_lo + np.arange(frames.nv))
    phi = np.arctan2(X[None, :], Y[:, None] + R)
    dmax = max(float(depth.max()), sy)
    dphi = min(sx, sy) / (R + dmax)
    p_lo = float(phi.min())
    K = int(math.ceil((float(phi.max()) - p_lo) / dphi)) + 2
    n = int(math.ceil(dmax / sy)) + 2
    ph = p_lo + dphi * np.arange(K)
    # in-plane point at radius r on ray φ: u = u0 + r sinφ/s_x, v = (r cosφ − R)/s_y
    cu = (probe.u0 + R * np.sin(ph) / sx - frames.u_lo)[None, :, None]
    cv = ((R * np.cos(ph) - R) / sy - frames.v_lo)[None, :, None]
    o = frames.origin[:, None, :] + cu * frames.du[:, None, :] + cv * frames.dv[:, None, :]
    st = sy * (np.sin(ph)[None, :, None] * frames.du[:, None, :] / sx + np.cos(ph)[None, :, None] * frames.dv[:, None, :] / sy)
    fr = Frames(o.reshape(-1, 3), np.repeat(frames.du, K, axis=0), st.reshape(-1, 3), 1, n, 0, 0)
    fk = np.clip((phi - p_lo) / dphi, 0, K - 1.001)
    fd = np.clip(depth / sy, 0, n - 1.001)
    k0, r0 = fk.astype(np.intp), fd.astype(np.intp)
    wk, wr = (fk - k0).astype(np.float32), (fd - r0).astype(np.float32)

    def take(a):
        a = a.reshape(F, K, n)
        p, q = a[:, k0, r0], a[:, k0 + 1, r0]
        s, t = a[:, k0, r0 + 1], a[:, k0 + 1, r0 + 1]
        return (p + (q - p) * wk) * (1 - wr) + (s + (t - s) * wk) * wr

    return ScanLines(fr, np.float32(1.0), sy, take)


# ----------------------------------------------------------------------------------------
# text form
# ----------------------------------------------------------------------------------------
IMAGING_HELP = (
    "expected 'none' or profiles joined by '+': 'gain:drift=DdB,period=Ts[,phase=Pdeg]', 'gain:step=DdB[,at=Ts]', "
    "'tgc:slope=DdB/cm[,offset=DdB][,at=Ts]', 'shadow:rib', 'shadow:depth=Dmm,width=Wmm[,height=Hmm][,x=Xmm]"
    "[,z=Zmm][,angle=Adeg][,attenuation=AdB/cm]', 'shadow:file=PATH', 'contact:loss=FRACTION[,side=left|right]', "
    "'compression:stiffness=KN/m|EkPa[,decay=Lmm]', e.g. 'gain:drift=6dB,period=10s+shadow:rib'")

_NUM = re.compile(r"^([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Zµ/²0-9]*)$")
_DB, _TIME, _FORCE = {"dB": 1.0}, {"s": 1.0, "ms": 1e-3}, {"N": 1.0}
_LEN = {"mm": 1e-3, "cm": 1e-2, "m": 1.0, "um": 1e-6}
_ANG = {"deg": math.pi / 180.0, "rad": 1.0}
_SLOPE = {"dB/cm": 100.0, "dB/mm": 1000.0, "dB/m": 1.0}
_STIFF = {"N/m": 1.0, "N/mm": 1000.0}
_AREA = {"cm2": 1e-4, "mm2": 1e-6, "m2": 1.0}
_PLAIN = {"": 1.0}
#: model fields → spec keys (for the errors of the models' own checks)
_KEYS = {"drift_db": "drift", "period_s": "period", "step_db": "step", "at_s": "at", "slope_db_per_m": "slope",
         "offset_db": "offset", "attenuation_db_m": "attenuation", "fraction": "loss", "max_force": "max_force"}


def _fmt(v: float) -> str:
    return f"{v:.12g}"


class _Items:
    """The KEY=VALUE items of one profile, with typed reads that name the profile and the key."""

    def __init__(self, spec: str, profile: str, body: str):
        self.spec, self.profile, self.kv, self.bare = spec, profile, {}, []
        items = [x.strip() for x in body.split(",")]
        if items != [""] and "" in items:
            raise ValueError(f"imaging {spec!r}: profile '{profile}': an empty item (two commas, or one at an end)")
        for item in items:
            if not item:
                continue
            if "=" not in item:
                self.bare.append(item.lower())
                continue
            k, v = (x.strip() for x in item.split("=", 1))
            k = k.lower()
            if k in self.kv:
                raise self.error(f"{k!r} given twice")
            self.kv[k] = v

    def error(self, msg: str) -> ValueError:
        return ValueError(f"imaging {self.spec!r}: profile '{self.profile}': {msg}")

    def has(self, key: str) -> bool:
        return key in self.kv

    def get(self, key: str, units: dict, default=None, what: str = "a value"):
        if key not in self.kv:
            if default is _REQUIRED:
                raise self.error(f"missing {key}=… ({what}: {'|'.join(u or 'a number' for u in units)})")
            return default
        text = self.kv[key]
        m = _NUM.match(text)
        if not m:
            raise self.error(f"{key}={text!r} is not a number" + (f" with a unit ({'|'.join(units)})" if "" not in units else ""))
        unit = m.group(2)
        if unit not in units:
            need = "|".join(u or "no unit" for u in units)
            raise self.error(f"{key}={text!r} needs {what} in {need}" + ("" if unit else " (a unit is required)"))
        return float(m.group(1)) * units[unit]

    def check_keys(self, allowed, bare=()):
        for k in self.kv:
            if k not in allowed:
                raise self.error(f"unknown key {k!r} (allowed: {', '.join(allowed)})")
        for b in self.bare:
            if b not in bare:
                raise self.error(f"{b!r} is not KEY=VALUE" + (f" nor one of {', '.join(bare)}" if bare else ""))


_REQUIRED = object()


def _gain(it: _Items):
    from sonoservo.imaging.effects import GainDrift, GainStep

    it.check_keys(("drift", "period", "phase", "step", "at"))
    if it.has("drift") == it.has("step"):
        raise it.error("give drift=…dB (with period=…s) or step=…dB (with at=…s), one of them")
    if it.has("drift"):
        if it.has("at"):
            raise it.error("at=… belongs to step=…; a drift takes period=… and phase=…")
        return GainDrift(it.get("drift", _DB, _REQUIRED, "a gain"), it.get("period", _TIME, _REQUIRED, "a period"),
                         it.get("phase", _ANG, 0.0, "a phase"))
    if it.has("period") or it.has("phase"):
        raise it.error("period=… and phase=… belong to drift=…; a step takes at=…")
    return GainStep(it.get("step", _DB, _REQUIRED, "a gain"), it.get("at", _TIME, 0.0, "a time"))


def _tgc(it: _Items):
    from sonoservo.imaging.effects import TGC

    it.check_keys(("slope", "offset", "at"))
    return TGC(it.get("slope", _SLOPE, _REQUIRED, "a slope"), it.get("offset", _DB, 0.0, "a gain"),
               it.get("at", _TIME, 0.0, "a time"))


def _bright(it: _Items):
    if it.kv.get("bright", "").lower() == "none":
        return None
    return it.get("bright", _PLAIN, 230.0, "a grey level")


def _shadow(it: _Items):
    from sonoservo.imaging.effects import Shadow

    geo = ("depth", "width", "height", "x", "z", "angle")
    it.check_keys(geo + ("attenuation", "bright", "file"), bare=("rib", "needle"))
    if len(it.bare) > 1:
        raise it.error(f"one kind (rib or needle), got {it.bare}")
    kind = it.bare[0] if it.bare else "rib"
    att = it.get("attenuation", _SLOPE, 4000.0, "an attenuation")
    if it.has("file"):
        if it.bare or any(it.has(k) for k in geo + ("attenuation",)):
            raise it.error("file=… gives the attenuation volume: no kind, geometry or attenuation with it")
        return Shadow(path=it.kv["file"], bright=_bright(it))
    if not any(it.has(k) for k in geo):
        if kind != "rib":
            raise it.error("a needle needs depth=…mm and width=…mm")
        return Shadow(preset="rib", attenuation_db_m=att, bright=_bright(it))
    occ = Occluder(depth=it.get("depth", _LEN, _REQUIRED, "a depth"), width=it.get("width", _LEN, _REQUIRED, "a width"),
                   height=it.get("height", _LEN, None, "a height"), x=it.get("x", _LEN, 0.0, "a position"),
                   z=it.get("z", _LEN, 0.0, "a position"), angle=it.get("angle", _ANG, 0.0, "an angle"),
                   kind=kind, attenuation_db_m=att)
    return Shadow(occluders=(occ,), bright=_bright(it))


def _contact(it: _Items):
    from sonoservo.imaging.effects import ContactLoss

    it.check_keys(("loss", "side", "fade", "noise", "level", "force_min", "stiffness", "slack"))
    side = it.kv.get("side", "left").lower()
    if side not in ("left", "right"):
        raise it.error(f"side={it.kv['side']!r}: expected left or right")
    return ContactLoss(fraction=it.get("loss", _PLAIN, 0.0, "a fraction"), side=side,
                       fade=it.get("fade", _LEN, 1e-3, "a width"), noise=it.get("noise", _PLAIN, 8.0, "a grey level"),
                       level=it.get("level", _PLAIN, 0.0, "a grey level"),
                       force_min=it.get("force_min", _FORCE, None, "a force"),
                       stiffness=it.get("stiffness", _STIFF, None, "a stiffness"),
                       slack=it.get("slack", _LEN, 0.0, "a length"))


def _compression(it: _Items):
    from sonoservo.imaging.effects import Compression

    it.check_keys(("stiffness", "area", "decay", "max_force"))
    decay = it.get("decay", _LEN, 0.02, "a length")
    text = it.kv.get("stiffness", "")
    if text.endswith("kPa") and _NUM.match(text):
        E = float(_NUM.match(text).group(1)) * 1e3
        k = E * it.get("area", _AREA, 5e-4, "an area") / decay     # a column of area S and height L
    else:
        if it.has("area"):
            raise it.error("area=… converts a modulus in kPa; with stiffness in N/m it is not used")
        k = it.get("stiffness", _STIFF, 1000.0, "a stiffness (N/m, or a modulus in kPa)")
    return Compression(stiffness=k, decay=decay, max_force=it.get("max_force", _FORCE, None, "a force"))


_PROFILES = {"gain": _gain, "tgc": _tgc, "shadow": _shadow, "contact": _contact, "compression": _compression}


def parse_imaging(spec: str | None, dynamic_range_db: float = 60.0, seed: int = 0):
    """Read an ``--imaging`` spec (module docstring) into an
    :class:`~sonoservo.imaging.effects.ImagingEffects`; ``none`` or empty: no effect.

    ``dynamic_range_db`` (dB) is that of the images' log compression; ``seed`` seeds the noise.
    Raises ValueError naming the profile, the key and the expected unit or range.

    >>> parse_imaging("shadow:rib+contact:loss=0.2").spec()
    'shadow:rib+contact:loss=0.2'
    """
    from sonoservo.imaging.effects import ImagingEffects

    text = "" if spec is None else str(spec).strip()
    if text.lower() in ("", "none"):
        return ImagingEffects([], dynamic_range_db, seed)
    out = []
    for part in (p.strip() for p in text.split("+")):
        name, sep, body = part.partition(":")
        name = name.strip().lower()
        if name not in _PROFILES or not sep:
            raise ValueError(f"imaging {spec!r}: cannot read {part!r}; {IMAGING_HELP}")
        it = _Items(text, name, body)
        try:
            out.append(_PROFILES[name](it))
        except ValueError as exc:
            msg = str(exc)
            if msg.startswith("imaging "):
                raise
            m = re.match(r"^\w+\.(\w+)=", msg)
            key = _KEYS.get(m.group(1), m.group(1)) if m else None
            raise it.error((f"{key}: " if key else "") + msg) from None
    return ImagingEffects(out, dynamic_range_db, seed)


def _mm(v):
    return _fmt(v * 1e3) + "mm"


def effect_spec(e) -> str:
    """The text form of one effect model (its ``spec()``)."""
    name = type(e).__name__
    if name == "GainDrift":
        return f"gain:drift={_fmt(e.drift_db)}dB,period={_fmt(e.period_s)}s" + \
            (f",phase={_fmt(math.degrees(e.phase))}deg" if e.phase else "")
    if name == "GainStep":
        return f"gain:step={_fmt(e.step_db)}dB" + (f",at={_fmt(e.at_s)}s" if e.at_s else "")
    if name == "TGC":
        return f"tgc:slope={_fmt(e.slope_db_per_m / 100)}dB/cm" + (f",offset={_fmt(e.offset_db)}dB" if e.offset_db else "") \
            + (f",at={_fmt(e.at_s)}s" if e.at_s else "")
    if name == "Shadow":
        br = "" if e.bright == 230.0 else ",bright=none" if e.bright is None else f",bright={_fmt(e.bright)}"
        if e.path is not None:
            return f"shadow:file={e.path}{br}"
        if e.volume is not None:
            raise ValueError("Shadow(volume=…) has no text form: save the volume and use shadow:file=PATH")
        if e.preset is not None:
            return "shadow:rib" + ("" if e.attenuation_db_m == 4000.0 else f",attenuation={_fmt(e.attenuation_db_m / 100)}dB/cm") + br
        parts = []
        for o in e.occluders:
            parts.append(f"shadow:{o.kind},depth={_mm(o.depth)},width={_mm(o.width)},height={_mm(o.height)},x={_mm(o.x)},"
                         f"z={_mm(o.z)},angle={_fmt(math.degrees(o.angle))}deg,"
                         f"attenuation={_fmt(o.attenuation_db_m / 100)}dB/cm{br}")
        return "+".join(parts)
    if name == "ContactLoss":
        s = f"contact:loss={_fmt(e.fraction)}" + ("" if e.side == "left" else f",side={e.side}")
        s += "" if e.fade == 1e-3 else f",fade={_mm(e.fade)}"
        s += "" if e.noise == 8.0 else f",noise={_fmt(e.noise)}"
        s += "" if e.level == 0.0 else f",level={_fmt(e.level)}"
        s += "" if e.force_min is None else f",force_min={_fmt(e.force_min)}N"
        s += "" if e.stiffness is None else f",stiffness={_fmt(e.stiffness)}N/m"
        return s + ("" if e.slack == 0.0 else f",slack={_mm(e.slack)}")
    if name == "Compression":
        return f"compression:stiffness={_fmt(e.stiffness)}N/m" + ("" if e.decay == 0.02 else f",decay={_mm(e.decay)}") \
            + ("" if e.max_force is None else f",max_force={_fmt(e.max_force)}N")
    raise ValueError(f"no text form for {e!r}")
