"""Anatomy of the B-mode phantom: the tissue table and the label geometry (docs/MODEL.md §2).

What this module gives: :class:`Tissue` (acoustic properties of one tissue class),
:func:`default_tissues` (the table; a tissue's index is its label value),
:class:`KidneyAnatomy` (the kidney phantom's geometry) and :func:`label_points`
(the tissue label at volume-frame points, m, without generating the volume). The
image formation that turns a label map into a B-mode volume is in
:mod:`sonoservo.imaging.bmode`; :mod:`sonoservo.imaging.phantom` drives both.

Geometry (volume frame of docs/MODEL.md §1; x lateral, y depth, z elevation; the transducer
face is the top edge of row j = 0, so depth d = (j + ½)·s_y):

- skin (bright, ~2 mm), subcutaneous fat (hypoechoic, with thin bright septa),
  muscle (hypoechoic fascicles with bright perimysium striations running
  obliquely along the fibres: an anisotropic scatterer pattern), all with
  undulating interfaces, near the transducer;
- soft tissue (liver-like, homogeneous) everywhere else;
- a bean-shaped, tilted and bent kidney slightly off the volume centre (the
  centred 100×150 ROI of the central image cuts it lengthwise): echogenic
  perirenal fat, a thin bright capsule, cortex, 18 hypoechoic medullary pyramids
  (a ring in the long/width plane plus anterior and posterior rows, tapered
  towards the sinus), a bright renal sinus that opens at the hilum;
- two anechoic vessels with echogenic walls: a large one crossing the volume
  obliquely below the kidney and a renal vein leaving the sinus through the hilum
  to join it.

Nothing is symmetric (the kidney is rotated about three axes, interfaces undulate
with random phases), so the image changes with every one of the six dof. The
anatomy is designed in the *default frame* (mm, the paper's extent:
:data:`DEFAULT_SHAPE` voxels of :data:`DEFAULT_SPACING` m); with another shape or
spacing it is scaled with the volume extent, and thin structures (skin, capsule,
walls, septa, striations) keep their size in mm.

Label arrays are uint8 tissue indices; label grids are (nz, ny, nx) like
``Volume.data``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

if TYPE_CHECKING:
    from sonoservo.imaging.phantom import PhantomConfig

__all__ = [
    "DEFAULT_SHAPE",
    "DEFAULT_SPACING",
    "KIDNEY_TISSUES",
    "KidneyAnatomy",
    "Tissue",
    "default_tissues",
    "label_points",
]

#: The paper's volume (nx, ny, nz) voxels of (sx, sy, sz) m: the anatomy below is
#: designed in this frame (its extent between first and last voxel centres) and
#: scaled to other extents.
DEFAULT_SHAPE = (250, 250, 335)
DEFAULT_SPACING = (0.6e-3, 0.6e-3, 0.3e-3)
_DEFAULT_EXTENT_MM = np.array([(n - 1) * s * 1e3 for n, s in zip(DEFAULT_SHAPE, DEFAULT_SPACING)])

# Tissue names the kidney anatomy paints (must all be in the tissue table).
KIDNEY_TISSUES = (
    "soft_tissue", "skin", "fat", "fat_septum", "muscle", "perimysium", "perirenal_fat",
    "capsule", "cortex", "medulla", "sinus", "blood", "vessel_wall",
)


# ----------------------------------------------------------------------------------------
# tissues
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tissue:
    """Acoustic properties of one tissue class.

    Attributes
    ----------
    name : str
        Identifier (the label map uses the tissue's index in the table).
    density : float
        Mean number of scatterers per resolution cell (> 0); ≳ 10 gives fully
        developed (Rayleigh) speckle, fewer gives sparser, brighter-spotted texture.
    amplitude : float
        RMS scatterer amplitude (≥ 0, relative). Mean backscattered intensity is
        proportional to density·amplitude².
    attenuation : float
        Attenuation coefficient, dB/cm/MHz (one way, ≥ 0).
    impedance : float
        Acoustic impedance, MRayl (> 0); its jumps give specular reflections.
    """

    name: str
    density: float
    amplitude: float
    attenuation: float = 0.5
    impedance: float = 1.63

    @property
    def echogenicity(self) -> float:
        """Mean backscattered intensity, density·amplitude² (relative units)."""
        return self.density * self.amplitude ** 2


def default_tissues() -> tuple[Tissue, ...]:
    """The default tissue table (index = label value; soft tissue first, the reference), read
    from the package's ``imaging/tissues.csv`` (name, density, amplitude, attenuation dB/cm/MHz,
    impedance MRayl).

    >>> t = default_tissues()
    >>> t[0].name, len(t) > 5
    ('soft_tissue', True)
    """
    return _TISSUES


def _read_tissues() -> tuple[Tissue, ...]:
    from importlib.resources import files

    text = files("sonoservo.imaging").joinpath("tissues.csv").read_text(encoding="utf-8")
    rows = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    head = rows[0].split(",")
    out = []
    for ln in rows[1:]:
        vals = dict(zip(head, ln.split(","), strict=True))
        out.append(Tissue(vals.pop("name"), **{k: float(v) for k, v in vals.items()}))
    return tuple(out)


_TISSUES = _read_tissues()


# ----------------------------------------------------------------------------------------
# geometry
# ----------------------------------------------------------------------------------------
def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _catmull_rom(ctrl: np.ndarray, per_seg: int = 6) -> np.ndarray:
    """Dense points (M, 3) of a Catmull-Rom spline through control points (K, 3)."""
    p = np.vstack([2 * ctrl[0] - ctrl[1], ctrl, 2 * ctrl[-1] - ctrl[-2]])
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        for t in np.linspace(0.0, 1.0, per_seg, endpoint=False):
            t2, t3 = t * t, t * t * t
            out.append(0.5 * ((2 * p1) + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t2
                              + (-p0 + 3 * p1 - 3 * p2 + p3) * t3))
    out.append(ctrl[-1])
    return np.array(out)


# indices into the tissue-index array ``tix`` (order of KIDNEY_TISSUES)
_T_SOFT, _T_SKIN, _T_FAT, _T_SEPT, _T_MUS, _T_PERI, _T_PRF, _T_CAPS, _T_CORT, _T_MED, _T_SIN, \
    _T_BLOOD, _T_WALL = range(13)


@numba.njit(cache=True, nogil=True)
def _label_columns(X, Z, Y2, top, c0, c1, skin_c, fat_c, mus_c, shift_c, septk_c, septg_c, stripg_c, thin,
                   period, sjit, kc, kA, kR, kdef, soff, sA, slob, hc, hA, klo, khi, kbox, pyr, vpts,
                   vsb, vint, vflt, tix, out):
    """Tissue indices of beam lines c0 ≤ c < c1 into out[c, j] (default frame, mm).

    Line c is at lateral X[c], elevation Z[c]; its samples are at Y2[c, j] (or Y2[0, j]
    when Y2 has one row); the other ``*_c`` arrays are the per-line tables of
    :meth:`KidneyAnatomy.columns` (interface depths, septa and stripe gating).
    """
    shared = Y2.shape[0] == 1
    iA0, iA1, iA2 = 1.0 / kA[0], 1.0 / kA[1], 1.0 / kA[2]
    ihA0, ihA1, ihA2 = 1.0 / hA[0], 1.0 / hA[1], 1.0 / hA[2]
    isA0, isA1, isA2 = 1.0 / sA[0], 1.0 / sA[1], 1.0 / sA[2]
    rmax2 = kdef[7] * kdef[7]
    ql = qw = qt = 0.0
    nv = vint.shape[0]
    colseg = np.empty(vpts.shape[0], np.int64)
    vs0 = np.empty(nv, np.int64)
    vs1 = np.empty(nv, np.int64)
    vy0 = np.empty(nv)
    vy1 = np.empty(nv)
    for c in range(c0, c1):
        x = X[c]
        z = Z[c]
        skin, fat, mus, sshift = skin_c[c], fat_c[c], mus_c[c], shift_c[c]
        septk, septg, stripg = septk_c[c], septg_c[c], stripg_c[c]
        row = 0 if shared else c
        # depth interval of this line inside the kidney's oriented bounding box
        ylo, yhi = 1e30, -1e30
        if klo[0] <= x <= khi[0] and klo[2] <= z <= khi[2]:
            ylo, yhi = -1e30, 1e30
            for ii in range(3):
                alpha = (x - kc[0]) * kR[0, ii] - kc[1] * kR[1, ii] + (z - kc[2]) * kR[2, ii]
                beta = kR[1, ii]
                if abs(beta) < 1e-12:
                    if alpha < kbox[ii, 0] or alpha > kbox[ii, 1]:
                        ylo, yhi = 1e30, -1e30
                else:
                    ya, yb = (kbox[ii, 0] - alpha) / beta, (kbox[ii, 1] - alpha) / beta
                    if ya > yb:
                        ya, yb = yb, ya
                    ylo, yhi = max(ylo, ya), min(yhi, yb)
        # vessel segments whose reach covers this line, and their depth span
        m = 0
        for v in range(nv):
            vs0[v] = m
            vy0[v], vy1[v] = 1e30, -1e30
            for sg in range(vint[v, 0], vint[v, 1] - 1):
                if vsb[sg, 0] <= x <= vsb[sg, 3] and vsb[sg, 2] <= z <= vsb[sg, 5]:
                    colseg[m] = sg
                    m += 1
                    vy0[v] = min(vy0[v], vsb[sg, 1])
                    vy1[v] = max(vy1[v], vsb[sg, 4])
            vs1[v] = m
        for j in range(Y2.shape[1]):
            y = Y2[row, j]
            d = y - top
            # --- layers
            if d < skin:
                lab = tix[_T_SKIN]
            elif d < fat:
                lab = tix[_T_FAT]
                rel = (d - skin) / max(fat - skin, 1e-6)
                for s in range(septk.shape[0]):
                    if septg[s] != 0 and abs(rel - septk[s]) * (fat - skin) < 0.2 * thin:
                        lab = tix[_T_SEPT]
                        break
            elif d < mus:
                lab = tix[_T_MUS]
                P = period * thin
                sv = d - sshift
                k = math.floor(sv / P + 0.5)
                kk = k % sjit.shape[0]
                if stripg[kk] != 0 and abs(sv - (k * P + sjit[kk] * thin)) < 0.3 * thin:
                    lab = tix[_T_PERI]
            else:
                lab = tix[_T_SOFT]
            # --- kidney
            if ylo <= y <= yhi:
                px, py, pz = x - kc[0], y - kc[1], z - kc[2]
                ql = (px * kR[0, 0] + py * kR[1, 0] + pz * kR[2, 0]) * iA0
                qw = (px * kR[0, 1] + py * kR[1, 1] + pz * kR[2, 1]) * iA1
                qt = (px * kR[0, 2] + py * kR[1, 2] + pz * kR[2, 2]) * iA2
                qw += kdef[4] * ql * ql                       # bean: poles bend towards −w
                rr = ql * ql + qw * qw + qt * qt
            else:
                rr = 1e30
            if rr < rmax2:
                r = math.sqrt(rr)
                ir = 1.0 / max(r, 1e-9)
                nl, nw, nt = ql * ir, qw * ir, qt * ir
                r2 = nl * nl + nt * nt
                if r2 > 1e-18:
                    ir2 = 1.0 / math.sqrt(r2)
                    ct, st = nl * ir2, nt * ir2
                else:
                    ct, st = 1.0, 0.0
                s3 = 3 * st - 4 * st * st * st
                c3 = 4 * ct * ct * ct - 3 * ct
                deform = (1.0 + 0.05 * kdef[0] * nl * nt + 0.04 * kdef[1] * (nw * nw - 0.3)
                          + 0.03 * (s3 * kdef[5] + c3 * kdef[6]) + 0.03 * kdef[3] * nl * nl * nl)
                rad = math.sqrt((nl * kA[0]) ** 2 + (nw * kA[1]) ** 2 + (nt * kA[2]) ** 2)
                dist = rad * deform - r * rad                 # (1 − r/deform)·rad·deform
                if dist > -5.5 * thin:
                    hl, hw, ht = (ql - hc[0]) * ihA0, (qw - hc[1]) * ihA1, (qt - hc[2]) * ihA2
                    notch = hl * hl + hw * hw + ht * ht < 1.0
                    if dist <= 0.0:
                        lab = tix[_T_SIN] if notch else tix[_T_PRF]
                    elif dist < 0.8 * thin and not notch:
                        lab = tix[_T_CAPS]
                    else:
                        vl, vw, vt = (ql - soff[0]) * isA0, (qw - soff[1]) * isA1, (qt - soff[2]) * isA2
                        rsn = math.sqrt(vl * vl + vw * vw + vt * vt)
                        lob = 1.0
                        r3 = math.sqrt(vl * vl + vt * vt)
                        if r3 > 1e-9:
                            zc = complex(vl / r3, vt / r3)
                            z2 = zc * zc
                            z4 = z2 * z2
                            z7 = z4 * z2 * zc
                            lob += 0.08 * (z4 * complex(slob[0], slob[1])).real + \
                                0.05 * (z7 * complex(slob[2], slob[3])).real
                        if notch or rsn < lob:
                            lab = tix[_T_SIN]
                        else:
                            lab = tix[_T_CORT]
                            r2 = r * r
                            for p in range(pyr.shape[0]):
                                sd = ql * pyr[p, 0] + qw * pyr[p, 1] + qt * pyr[p, 2]
                                a = sd - pyr[p, 3]
                                ra = pyr[p, 4]
                                if abs(a) >= ra:
                                    continue
                                tang2 = max(r2 - sd * sd, 0.0)
                                taper = 0.5 + 0.5 * min(max((a / ra + 1.0) * 0.5, 0.0), 1.0)
                                rt = pyr[p, 5] * taper
                                if (a / ra) ** 2 + tang2 / (rt * rt) < 1.0:
                                    lab = tix[_T_MED]
                                    break
            # --- vessels (tubes along polylines; later vessels drawn over earlier ones)
            for v in range(nv):
                if not (vy0[v] <= y <= vy1[v]):
                    continue
                rad, wall = vflt[v, 0], vflt[v, 1]
                lim2 = (rad + wall) ** 2
                best = 1e30
                for q in range(vs0[v], vs1[v]):
                    s = colseg[q]
                    if not (vsb[s, 1] <= y <= vsb[s, 4]):
                        continue
                    ax_, ay_, az_ = vpts[s, 0], vpts[s, 1], vpts[s, 2]
                    bx, by, bz = vpts[s + 1, 0] - ax_, vpts[s + 1, 1] - ay_, vpts[s + 1, 2] - az_
                    L2 = bx * bx + by * by + bz * bz
                    wx, wy, wz = x - ax_, y - ay_, z - az_
                    t = (wx * bx + wy * by + wz * bz) / L2
                    t = min(max(t, 0.0), 1.0)
                    ex, ey, ez = wx - t * bx, wy - t * by, wz - t * bz
                    dd = ex * ex + ey * ey + ez * ez
                    best = min(best, dd)
                if best < lim2:
                    lab = tix[_T_BLOOD] if best < rad * rad else tix[_T_WALL]
            out[c, j] = lab


class KidneyAnatomy:
    """The kidney phantom's geometry, in the *default frame* (mm, the paper's extent).

    Points of another volume are mapped to this frame by scaling each axis with
    extent_default/extent; thin structures are given in absolute mm and divided by
    the mean scale so that they keep their physical size. The per-point test is a
    numba kernel (:func:`_label_columns`); what depends only on (x, z) — interface depths,
    septa and striation gating — is tabulated per beam line first.
    """

    def __init__(self, config: PhantomConfig):
        self.cfg = config
        ext_mm = (np.array(config.shape) - 1) * np.array(config.spacing) * 1e3
        self.scale = ext_mm / _DEFAULT_EXTENT_MM               # real mm per default mm
        self.thin = 1.0 / float(np.exp(np.mean(np.log(self.scale))))  # abs mm → default mm
        self.top = -_DEFAULT_EXTENT_MM[1] / 2 - 0.5 * config.spacing[1] * 1e3 / self.scale[1]
        seed = config.seed if config.anatomy_seed is None else config.anatomy_seed
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA7A7]))
        self.tix = np.array([config.tissue_index(n) for n in KIDNEY_TISSUES], dtype=np.uint8)
        self._layers(rng)
        self._kidney(rng)
        self._vessels(rng)

    # ---- layers -------------------------------------------------------------------------
    def _layers(self, rng):
        self.ph = rng.uniform(0, 2 * np.pi, 16)
        self.j = rng.uniform(0.85, 1.15, 8)
        ns = 2
        self.sept_t = np.sort(rng.uniform(0.25, 0.8, ns))
        self.sept_par = rng.uniform(0, 2 * np.pi, (ns, 4))
        self.sept_wl = rng.uniform(12.0, 30.0, (ns, 2))
        self.fibre_tilt = math.tan(math.radians(rng.uniform(8.0, 14.0)))
        self.stripe_period = 2.8
        nj = 64
        self.stripe_jit = rng.uniform(-0.25, 0.25, nj) * self.stripe_period
        self.stripe_gate = np.column_stack([rng.uniform(15.0, 45.0, nj), rng.uniform(0, 2 * np.pi, nj),
                                            rng.uniform(20.0, 60.0, nj), rng.uniform(0, 2 * np.pi, nj)])

    def columns(self, X, Z):
        """Per-beam-line tables at default-frame (X, Z) arrays of equal shape S.

        Returns skin, fat, muscle bottom depths (S), the muscle stripe shift (S), the
        septa relative depths (S, ns) and gates (S, ns), and the stripe gates (S, nj).
        """
        ph, j, t = self.ph, self.j, self.thin
        skin = t * (2.0 + 0.3 * np.sin(2 * np.pi * X / 37.0 + ph[0]) * np.cos(2 * np.pi * Z / 29.0 + ph[1]))
        fat = (skin + 10.0 + 2.5 * j[0] * np.sin(2 * np.pi * X / 61.0 + ph[2])
               + 1.8 * j[1] * np.cos(2 * np.pi * Z / 47.0 + ph[3])
               + 1.2 * j[2] * np.sin(2 * np.pi * (X + 0.7 * Z) / 33.0 + ph[4]) + 0.02 * X)
        mus = (fat + 13.0 + 3.0 * j[3] * np.sin(2 * np.pi * X / 83.0 + ph[5])
               + 2.0 * j[4] * np.sin(2 * np.pi * Z / 55.0 + ph[6]) - 0.04 * X + 0.03 * Z)
        sshift = self.fibre_tilt * X + 0.8 * np.sin(2 * np.pi * Z / 41.0 + ph[7])
        Xe, Ze = X[..., None], Z[..., None]
        a, b, c, d = (self.sept_par[:, i] for i in range(4))
        wx, wz = self.sept_wl[:, 0], self.sept_wl[:, 1]
        septk = self.sept_t + 0.07 * np.sin(2 * np.pi * Xe / wx + a) + 0.05 * np.cos(2 * np.pi * Ze / wz + b)
        septg = (np.sin(2 * np.pi * Xe / (1.7 * wx) + c) * np.cos(2 * np.pi * Ze / (1.3 * wz) + d)) > -0.25
        g = self.stripe_gate
        stripg = (np.sin(2 * np.pi * Xe / g[:, 0] + g[:, 1]) * np.cos(2 * np.pi * Ze / g[:, 2] + g[:, 3])) > -0.35
        return (skin, fat, mus, sshift, np.ascontiguousarray(septk), septg.astype(np.uint8),
                stripg.astype(np.uint8))

    # ---- kidney -------------------------------------------------------------------------
    def _kidney(self, rng):
        jit = rng.uniform(-1.0, 1.0, 12)
        self.kc = np.array([6.0 + 2 * jit[0], 10.0 + 2 * jit[1], 0.5 * jit[2]])   # mm from the centre
        self.kA = np.array([50.0, 27.0, 22.0]) * (1 + 0.04 * jit[3:6])              # long, width, thickness
        l_ax = _unit([1.0, 0.20 + 0.04 * jit[6], 0.22 + 0.04 * jit[7]])
        w0 = np.array([0.05, -0.8, -0.45 + 0.05 * jit[8]])
        w_ax = _unit(w0 - (w0 @ l_ax) * l_ax)
        t_ax = np.cross(l_ax, w_ax)
        self.kR = np.ascontiguousarray(np.column_stack([l_ax, w_ax, t_ax]))   # local → default frame
        e = rng.uniform(-1, 1, 4)
        bend = 0.22
        self.kdef = np.array([e[0], e[1], e[2], e[3], bend, math.cos(3 * e[2]), math.sin(3 * e[2])])
        self.soff = np.array([0.0, -0.10, 0.0])
        self.sA = np.array([0.70, 0.46, 0.52])
        lob = rng.uniform(0, 2 * np.pi, 2)
        self.slob = np.array([math.cos(lob[0]), math.sin(lob[0]), math.cos(lob[1]), math.sin(lob[1])])
        # pyramids: a ring in the long/width plane plus anterior and posterior rows, all
        # away from the hilum (−w); each from the sinus border to below the cortex
        dirs, widths = [], []
        for tau, n, w in ((0.0, 8, 0.30), (0.62, 5, 0.24), (-0.62, 5, 0.24)):
            th = np.radians(-45.0 + 270.0 * (np.arange(n) + 0.5) / n + rng.uniform(-6, 6, n)
                            + (0.0 if tau == 0 else 15.0 * np.sign(tau)))
            tt = tau + (0.04 * (-1.0) ** np.arange(n) if tau == 0 else rng.uniform(-0.08, 0.08, n))
            dd = np.column_stack([np.cos(th), np.sin(th), tt])
            dirs.append(dd / np.linalg.norm(dd, axis=1, keepdims=True))
            widths.append(w * rng.uniform(0.9, 1.1, n))
        dirs, widths = np.vstack(dirs), np.concatenate(widths)
        cortex_mm = 7.0
        pyr = []
        for d, w in zip(dirs, widths):
            rs = self._ray_exit(d, self.soff, self.sA)
            rc = 1.0 - cortex_mm / np.linalg.norm(d * self.kA)
            if rc - rs < 0.08:
                continue
            pyr.append([d[0], d[1], d[2], 0.5 * (rs + rc) - 0.02, 0.62 * (rc - rs), w])
        self.pyr = np.array(pyr, dtype=float).reshape(-1, 6)
        self.hc = np.array([0.0, -1.0, 0.0])
        self.hA = np.array([0.26, 0.55, 0.42])
        # oriented box (local mm) holding every point the kidney test can label: bent
        # normalised radius ≤ r_max covers the perirenal fat for any deformation
        rmax = 1.16 * (1.0 + 5.5 * self.thin / (0.84 * self.kA.min())) + 0.02
        self.kdef = np.append(self.kdef, rmax)
        self.kbox = np.array([[-rmax, rmax], [-(rmax + bend * rmax ** 2), rmax], [-rmax, rmax]]) * self.kA[:, None]
        corners = np.array([[self.kbox[0, a], self.kbox[1, b], self.kbox[2, c]]
                            for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        pts = corners @ self.kR.T + self.kc
        self.klo, self.khi = pts.min(0), pts.max(0)

    @staticmethod
    def _ray_exit(d, off, A) -> float:
        """Distance t along the unit ray t·d from 0 where it leaves the ellipsoid |(p−off)/A| = 1."""
        a = np.sum((d / A) ** 2)
        b = 2 * np.sum(d * (-off) / A ** 2)
        c = np.sum((off / A) ** 2) - 1
        return float((-b + math.sqrt(b * b - 4 * a * c)) / (2 * a))

    # ---- vessels ------------------------------------------------------------------------
    def _vessels(self, rng):
        jit = rng.uniform(-1, 1, 8)
        # a large vessel crossing obliquely below the kidney (default frame, mm)
        big = np.array([[-80.0, 50.0 + 3 * jit[0], -38.0], [-25.0, 46.0 + 3 * jit[1], -12.0 + 4 * jit[2]],
                        [30.0, 44.0 + 3 * jit[3], 14.0], [80.0, 40.0 + 3 * jit[4], 40.0]])
        big_pts = _catmull_rom(big, 5)
        # the renal vein: from inside the sinus, out through the hilum, down to the big vessel
        h_in = self.kc + self.kR @ (np.array([0.0, -0.25, 0.0]) * self.kA)
        h_out = self.kc + self.kR @ (np.array([0.0, -1.25, 0.0]) * self.kA)
        j = int(np.argmin(np.linalg.norm(big_pts[:, [0, 2]] - h_out[[0, 2]] - np.array([-6.0, 4.0]), axis=1)))
        mid = 0.5 * (h_out + big_pts[j]) + np.array([-4.0 + 2 * jit[5], 0.0, 3.0 * jit[6]])
        vein = _catmull_rom(np.vstack([h_in, h_out, mid, big_pts[j]]), 4)
        self.vessel_def = [(big_pts, 7.0, 0.9), (vein, 3.6, 0.6)]
        pts_all, vint, vflt = [], [], []
        n0 = 0
        for pts, rad, wall in self.vessel_def:
            w = wall * self.thin
            m = rad + w + 1e-6
            lo, hi = pts.min(0) - m, pts.max(0) + m
            pts_all.append(pts)
            vint.append([n0, n0 + len(pts)])
            vflt.append([rad, w, *lo, *hi])
            n0 += len(pts)
        self.vpts = np.ascontiguousarray(np.vstack(pts_all))
        # per-segment bounding boxes (a point beyond the tube's reach skips the segment)
        marg = np.concatenate([np.full(len(p), f[0] + f[1] + 1e-6) for p, f in zip(pts_all, vflt)])
        a, b = self.vpts, np.vstack([self.vpts[1:], self.vpts[-1:]])
        self.vsb = np.ascontiguousarray(np.hstack([np.minimum(a, b) - marg[:, None],
                                                   np.maximum(a, b) + marg[:, None]]))
        self.vint = np.array(vint, dtype=np.int64)
        self.vflt = np.array(vflt, dtype=float)

    # ---- drivers ------------------------------------------------------------------------
    def to_default(self, x_m, y_m, z_m):
        """Map volume-frame coordinates (m) to the default frame (mm)."""
        return (np.asarray(x_m, float) * 1e3 / self.scale[0], np.asarray(y_m, float) * 1e3 / self.scale[1],
                np.asarray(z_m, float) * 1e3 / self.scale[2])

    def _static(self):
        return (self.thin, self.stripe_period, self.stripe_jit, self.kc, self.kA, self.kR, self.kdef, self.soff,
                self.sA, self.slob, self.hc, self.hA, self.klo, self.khi, self.kbox, self.pyr, self.vpts, self.vsb, self.vint,
                self.vflt, self.tix)

    def label_grid(self, xs, ys, zs, threads: int = 2) -> np.ndarray:
        """Labels (len(zs), len(ys), len(xs)) uint8 of the grid of volume-frame axes (m)."""
        X, Y, Z = self.to_default(xs, ys, zs)
        XX, ZZ = np.meshgrid(X, Z)                                  # (nz, nx)
        out = self._run(XX.ravel(), ZZ.ravel(), Y[None, :], threads)   # (nz·nx, ny)
        return np.ascontiguousarray(out.reshape(len(Z), len(X), len(Y)).transpose(0, 2, 1))

    def label_points(self, P: np.ndarray, threads: int = 2) -> np.ndarray:
        """Labels (…) of volume-frame points (…, 3), m."""
        P = np.asarray(P, dtype=float)
        X, Y, Z = self.to_default(P[..., 0].reshape(-1), P[..., 1].reshape(-1), P[..., 2].reshape(-1))
        return self._run(X, Z, Y[:, None], threads).reshape(P.shape[:-1])

    def _run(self, X, Z, Y2, threads):
        X = np.ascontiguousarray(X)
        Z = np.ascontiguousarray(Z)
        Y2 = np.ascontiguousarray(Y2)
        cols = self.columns(X, Z)
        C = X.shape[0]
        out = np.empty((C, Y2.shape[1]), dtype=np.uint8)
        st = self._static()
        n = max(1, min(threads, C // 64))
        cuts = np.linspace(0, C, n + 1).astype(np.int64)
        if n == 1:
            _label_columns(X, Z, Y2, self.top, 0, C, *cols, *st, out)
        else:
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(n) as ex:
                futs = [ex.submit(_label_columns, X, Z, Y2, self.top, int(a), int(b), *cols, *st, out)
                        for a, b in itertools.pairwise(cuts)]
                for f in futs:
                    f.result()
        return out


def label_points(config: PhantomConfig, points: np.ndarray) -> np.ndarray:
    """Tissue label (index into ``config.tissues``) at volume-frame points (…, 3), m.

    Returns uint8 of shape points.shape[:-1]. Cheap enough to inspect single slices
    of the default volume without generating it.
    """
    points = np.asarray(points, dtype=float)
    if points.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {points.shape}")
    if config.anatomy == "uniform":
        return np.full(points.shape[:-1], config.tissue_index(config.uniform_tissue), np.uint8)
    return KidneyAnatomy(config).label_points(points)

