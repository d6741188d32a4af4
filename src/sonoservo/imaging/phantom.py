"""Physics-based B-mode phantom: the project's embedded default volume (SPEC §2).

A kidney in an abdominal phantom, as in the paper's simulator (335 parallel B-mode
images of 250×250 pixels, 0.6×0.6 mm pixels, 0.3 mm between images), generated with
no download, deterministic for a seed, and cached on disk.

Geometry (volume frame of SPEC §1; x lateral, y depth, z elevation; the transducer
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
with random phases), so the image changes with every one of the six dof. With
another shape or spacing the anatomy is scaled with the volume extent; thin
structures (skin, capsule, walls, septa, striations) keep their size in mm.

Image formation (complex baseband / IQ simulation, the standard approach for
envelope simulation):

1. A *simulation grid* finer than the output grid: each axis is oversampled by
   an integer factor so that the PSF's Gaussian σ spans at least
   ``samples_per_sigma`` simulation samples (default grid: ×3 in depth, ×2
   laterally, ×1 in elevation, i.e. 0.2×0.3×0.3 mm). The output voxels are a
   subset of the simulation samples (point sampling, no averaging, so speckle
   statistics are preserved).
2. Scatterers: in each simulation voxel of tissue t, the number of scatterers is
   Poisson with mean ``density_t · V_voxel / V_cell`` (``density`` is scatterers
   per resolution cell, V_cell = FWHM_axial · FWHM_lateral · FWHM_elevation); the
   sum of n scatterers of circular complex Gaussian amplitude (rms
   ``amplitude_t``) is drawn as sqrt(n)·amplitude·CN(0, 1). A tissue's mean
   backscattered intensity is therefore proportional to density·amplitude².
3. Specular reflection: the log-impedance map ln Z of the tissues is smoothed
   (σ = 0.25 mm) and its depth derivative gives a coherent (real) reflectivity
   ½·∂ln Z/∂y·Δy ≈ Γ per interface (Γ the amplitude reflection coefficient),
   weighted by |cos θ|^p (θ angle between the interface normal and the beam) so
   that interfaces facing the transducer reflect most. ``specular_gain`` sets the
   peak envelope of a perpendicular interface to specular_gain·Γ times the rms
   speckle of the reference tissue.
4. PSF: the demodulated (baseband) pulse-echo PSF, a separable Gaussian
   exp(−x²/2σ_x² − y²/2σ_y² − z²/2σ_z²) with σ = FWHM/(2√(2 ln 2)); FWHM is that
   of the envelope (−6 dB width). The carrier at the centre frequency disappears
   in baseband: it only appears as the phase e^{−2jk₀y} of each scatterer, which
   is uniformly random because scatterer positions are random on the λ/2 scale
   (λ/2 = 0.22 mm at 3.5 MHz, finer than the 0.6 mm pixels, so an RF carrier could
   not be sampled on this grid anyway); it is therefore folded into the random
   phase of the complex amplitudes, and the specular echoes are coherent (real)
   at the interface. The centre frequency enters through attenuation. The convolution
   is applied separably and decimated to the output grid on the fly (a numba FIR).
   Because the field is a sum of many random phasors, its magnitude (the
   envelope) is Rayleigh distributed in fully developed speckle (mean/std =
   1.91), and the intensity autocovariance has the PSF's FWHM on each axis.
5. Slow tissue heterogeneity (a smooth random gain, ``heterogeneity_db`` rms),
   depth attenuation exp(−α·f·2d) with per-tissue α (dB/cm/MHz) accumulated along
   each beam line (so vessels show posterior enhancement), additive electronic
   noise, time-gain compensation (by default the lateral/elevation mean of the
   attenuation at each depth, i.e. TGC compensates the mean attenuation; or a
   linear ``tgc_db_cm_mhz`` slope), envelope detection |·|.
6. Log compression: grey = 255·(20·log10(env/ref) + DR)/DR clipped to [0, 255],
   with ref such that the reference tissue's rms envelope shows at
   255·gain_db/DR, then rounded to integers (stored as 0–255 float32 in memory,
   uint8 on disk).

Cost of the default 250×250×335 volume (a 518×764×361 simulation grid): about
27 s of CPU and 1.1 GB peak memory, run on two threads (numba kernels with the
GIL released; the result does not depend on the thread count).
:func:`default_phantom` caches the result (``$SONOSERVO_CACHE`` or
``~/.cache/sonoservo``), so later uses load in about 0.1 s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import os
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from sonoservo.imaging.volume import Volume

__all__ = [
    "FORMAT_VERSION",
    "PhantomConfig",
    "PhantomResult",
    "Tissue",
    "cache_dir",
    "cache_path",
    "cached_phantom",
    "default_phantom",
    "default_tissues",
    "generate_phantom",
    "label_points",
    "log_compress",
]

#: Bump when the generator changes what it produces for a given config (cache key).
FORMAT_VERSION = 1

_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))

# Extent (m) of the paper's volume between first and last voxel centres: the anatomy
# below is designed in this frame and scaled to other extents.
_DEFAULT_SHAPE = (250, 250, 335)
_DEFAULT_SPACING = (0.6e-3, 0.6e-3, 0.3e-3)
_DEFAULT_EXTENT_MM = np.array([(n - 1) * s * 1e3 for n, s in zip(_DEFAULT_SHAPE, _DEFAULT_SPACING)])

# Tissue names the kidney anatomy paints (must all be in the tissue table).
KIDNEY_TISSUES = (
    "soft_tissue", "skin", "fat", "fat_septum", "muscle", "perimysium", "perirenal_fat",
    "capsule", "cortex", "medulla", "sinus", "blood", "vessel_wall",
)


# ----------------------------------------------------------------------------------------
# configuration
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
    """The default tissue table (index = label value); soft tissue first (reference)."""
    return (
        Tissue("soft_tissue", density=20.0, amplitude=1.00, attenuation=0.55, impedance=1.63),
        Tissue("skin", density=30.0, amplitude=1.60, attenuation=1.00, impedance=1.70),
        Tissue("fat", density=8.0, amplitude=0.50, attenuation=0.60, impedance=1.38),
        Tissue("fat_septum", density=30.0, amplitude=1.30, attenuation=0.80, impedance=1.50),
        Tissue("muscle", density=15.0, amplitude=0.55, attenuation=0.90, impedance=1.70),
        Tissue("perimysium", density=30.0, amplitude=1.60, attenuation=0.90, impedance=1.72),
        Tissue("perirenal_fat", density=25.0, amplitude=1.15, attenuation=0.60, impedance=1.45),
        Tissue("capsule", density=30.0, amplitude=1.70, attenuation=1.00, impedance=1.68),
        Tissue("cortex", density=20.0, amplitude=0.80, attenuation=0.80, impedance=1.62),
        Tissue("medulla", density=12.0, amplitude=0.36, attenuation=0.80, impedance=1.61),
        Tissue("sinus", density=40.0, amplitude=1.80, attenuation=0.70, impedance=1.50),
        Tissue("blood", density=20.0, amplitude=0.015, attenuation=0.18, impedance=1.61),
        Tissue("vessel_wall", density=30.0, amplitude=1.60, attenuation=1.00, impedance=1.70),
    )


@dataclass(frozen=True)
class PhantomConfig:
    """Everything that determines a phantom (the cache key hashes all of it).

    Attributes
    ----------
    shape : (nx, ny, nz)
        Output voxels: lateral, depth, elevation (Volume.data is (nz, ny, nx)).
    spacing : (sx, sy, sz)
        Output voxel size, m.
    seed : int
        Seed of the speckle (scatterers, noise, heterogeneity).
    anatomy_seed : int or None
        Seed of the anatomical jitter (interface undulation phases, pyramid
        placement, septa); None uses ``seed``.
    anatomy : "kidney" or "uniform"
        The kidney phantom, or a single tissue everywhere (for checks).
    uniform_tissue : str
        Tissue of the "uniform" anatomy.
    reference_tissue : str
        Tissue whose rms envelope sets the grey-level scale (``gain_db``).
    center_frequency : float
        Hz (attenuation is α·f).
    psf_axial, psf_lateral, psf_elevation : float
        PSF resolution, FWHM of the envelope PSF along depth y, lateral x and
        elevation z, m.
    attenuation : bool
        Apply depth attenuation.
    tgc : bool
        Apply time-gain compensation.
    tgc_db_cm_mhz : float or None
        None: TGC compensates the mean attenuation at each depth (auto); a number:
        linear TGC of that slope, dB/cm/MHz (one way, like α).
    dynamic_range_db, gain_db : float
        Log compression: DR in dB shown over 0–255; the reference tissue's rms
        envelope shows at grey 255·gain_db/DR.
    specular_gain : float
        Peak envelope of a perpendicular interface of reflection coefficient Γ is
        specular_gain·Γ times the reference rms (0 disables specular reflection).
    specular_exponent : float
        p in the |cos θ|^p angular weighting of specular reflection.
    noise_db : float
        RMS electronic noise relative to the reference rms before TGC, dB.
    heterogeneity_db : float
        RMS of the slow random tissue gain (correlation ~5 mm), dB (0 disables).
    samples_per_sigma : float
        Minimum simulation samples per PSF σ on each axis (sets oversampling).
    tissues : tuple of Tissue
        The tissue table; label value = index.
    """

    shape: tuple[int, int, int] = _DEFAULT_SHAPE
    spacing: tuple[float, float, float] = _DEFAULT_SPACING
    seed: int = 0
    anatomy_seed: int | None = None
    anatomy: str = "kidney"
    uniform_tissue: str = "soft_tissue"
    reference_tissue: str = "soft_tissue"
    center_frequency: float = 3.5e6
    psf_axial: float = 0.9e-3
    psf_lateral: float = 1.8e-3
    psf_elevation: float = 2.5e-3
    attenuation: bool = True
    tgc: bool = True
    tgc_db_cm_mhz: float | None = None
    dynamic_range_db: float = 60.0
    gain_db: float = 30.0
    specular_gain: float = 30.0
    specular_exponent: float = 2.0
    noise_db: float = -75.0
    heterogeneity_db: float = 1.5
    samples_per_sigma: float = 1.5
    tissues: tuple[Tissue, ...] = field(default_factory=default_tissues)

    def __post_init__(self):
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "spacing", tuple(float(s) for s in self.spacing))
        object.__setattr__(self, "tissues", tuple(self.tissues))
        self.validate()

    # -- presets --------------------------------------------------------------------------
    @classmethod
    def default(cls, seed: int = 0, **overrides) -> PhantomConfig:
        """The paper's volume: 250×250×335 voxels of 0.6×0.6×0.3 mm (150×150×100 mm)."""
        return cls(seed=seed, **overrides)

    @classmethod
    def small(cls, seed: int = 0, **overrides) -> PhantomConfig:
        """A fast test volume: 96×96×64 voxels of 0.6 mm (58×58×38 mm), same PSF."""
        kw = {"shape": (96, 96, 64), "spacing": (0.6e-3, 0.6e-3, 0.6e-3)}
        kw.update(overrides)
        return cls(seed=seed, **kw)

    def replace(self, **changes) -> PhantomConfig:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    # -- checks ---------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ValueError naming the field, its value and the expected range."""
        if len(self.shape) != 3 or any(n < 4 or n > 4096 for n in self.shape):
            raise ValueError(f"PhantomConfig.shape={self.shape}: expected 3 integers (nx, ny, nz) in [4, 4096]")
        if len(self.spacing) != 3 or any(not (1e-6 <= s <= 0.1) or not math.isfinite(s) for s in self.spacing):
            raise ValueError(f"PhantomConfig.spacing={self.spacing} m: expected 3 values in [1e-6, 0.1] m")
        for name in ("psf_axial", "psf_lateral", "psf_elevation"):
            v = getattr(self, name)
            if not (1e-6 <= v <= 0.05):
                raise ValueError(f"PhantomConfig.{name}={v} m: expected a FWHM in [1e-6, 0.05] m")
        if not (1e5 <= self.center_frequency <= 1e8):
            raise ValueError(f"PhantomConfig.center_frequency={self.center_frequency} Hz: expected [1e5, 1e8] Hz")
        if self.anatomy not in ("kidney", "uniform"):
            raise ValueError(f"PhantomConfig.anatomy={self.anatomy!r}: expected 'kidney' or 'uniform'")
        if not (1.0 <= self.dynamic_range_db <= 200.0):
            raise ValueError(f"PhantomConfig.dynamic_range_db={self.dynamic_range_db}: expected [1, 200] dB")
        if not (-200.0 <= self.gain_db <= 200.0):
            raise ValueError(f"PhantomConfig.gain_db={self.gain_db}: expected [-200, 200] dB")
        if not (0.0 <= self.specular_gain <= 1e4):
            raise ValueError(f"PhantomConfig.specular_gain={self.specular_gain}: expected [0, 1e4]")
        if not (0.0 <= self.specular_exponent <= 100.0):
            raise ValueError(f"PhantomConfig.specular_exponent={self.specular_exponent}: expected [0, 100]")
        if not (-300.0 <= self.noise_db <= 100.0):
            raise ValueError(f"PhantomConfig.noise_db={self.noise_db}: expected [-300, 100] dB")
        if not (0.0 <= self.heterogeneity_db <= 20.0):
            raise ValueError(f"PhantomConfig.heterogeneity_db={self.heterogeneity_db}: expected [0, 20] dB")
        if not (0.5 <= self.samples_per_sigma <= 8.0):
            raise ValueError(f"PhantomConfig.samples_per_sigma={self.samples_per_sigma}: expected [0.5, 8]")
        if self.tgc_db_cm_mhz is not None and not (0.0 <= self.tgc_db_cm_mhz <= 10.0):
            raise ValueError(f"PhantomConfig.tgc_db_cm_mhz={self.tgc_db_cm_mhz}: expected None or [0, 10] dB/cm/MHz")
        if not self.tissues:
            raise ValueError("PhantomConfig.tissues is empty: expected at least one Tissue")
        if len(self.tissues) > 255:
            raise ValueError(f"PhantomConfig.tissues has {len(self.tissues)} entries: at most 255")
        names = [t.name for t in self.tissues]
        if len(set(names)) != len(names):
            raise ValueError(f"PhantomConfig.tissues: duplicate names in {names}")
        for t in self.tissues:
            if not isinstance(t, Tissue):
                raise ValueError(f"PhantomConfig.tissues: {t!r} is not a Tissue")
            if not (0.0 < t.density <= 1e6):
                raise ValueError(f"Tissue {t.name!r}: density={t.density} per resolution cell, expected (0, 1e6]")
            if not (0.0 <= t.amplitude <= 1e6):
                raise ValueError(f"Tissue {t.name!r}: amplitude={t.amplitude}, expected [0, 1e6]")
            if not (0.0 <= t.attenuation <= 20.0):
                raise ValueError(f"Tissue {t.name!r}: attenuation={t.attenuation} dB/cm/MHz, expected [0, 20]")
            if not (0.0 < t.impedance <= 100.0):
                raise ValueError(f"Tissue {t.name!r}: impedance={t.impedance} MRayl, expected (0, 100]")
        need = [self.reference_tissue]
        need += list(KIDNEY_TISSUES) if self.anatomy == "kidney" else [self.uniform_tissue]
        missing = [n for n in need if n not in names]
        if missing:
            raise ValueError(f"PhantomConfig.tissues lacks {missing} (needed by anatomy={self.anatomy!r} "
                             f"and reference_tissue={self.reference_tissue!r}); has {names}")

    # -- helpers --------------------------------------------------------------------------
    def tissue_index(self, name: str) -> int:
        """Label value of a tissue."""
        for i, t in enumerate(self.tissues):
            if t.name == name:
                return i
        raise ValueError(f"unknown tissue {name!r}; known: {[t.name for t in self.tissues]}")

    @property
    def psf_fwhm_xyz(self) -> np.ndarray:
        """PSF FWHM along (x, y, z) = (lateral, axial, elevation), m."""
        return np.array([self.psf_lateral, self.psf_axial, self.psf_elevation])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def key(self) -> str:
        """Cache key: hash of the full config and FORMAT_VERSION."""
        blob = json.dumps({"format": FORMAT_VERSION, "config": self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:20]


@dataclass
class PhantomResult:
    """Output of :func:`generate_phantom`.

    Attributes
    ----------
    volume : Volume
        Grey levels 0–255 (integers, float32), (nz, ny, nx), spacing in m; the
        world frame is the volume frame (origin at the grid centre).
    labels : ndarray uint8 (nz, ny, nx)
        Tissue index (into ``config.tissues``) at each output voxel.
    envelope : ndarray float32 (nz, ny, nx) or None
        Envelope after TGC, before log compression, in units of the reference
        tissue's rms (only with ``keep_envelope=True``).
    config : PhantomConfig
    seconds : float
        Generation wall time.
    timings : dict
        Wall time (s) of each stage.
    """

    volume: Volume
    labels: np.ndarray
    envelope: np.ndarray | None
    config: PhantomConfig
    seconds: float
    timings: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------
# anatomy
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
    :meth:`_Anatomy.columns` (interface depths, septa and stripe gating).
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


class _Anatomy:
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
    return _Anatomy(config).label_points(points)


# ----------------------------------------------------------------------------------------
# numba kernels
# ----------------------------------------------------------------------------------------
@numba.njit(cache=True, nogil=True)
def _fir_decimate(x, k, start, step, out):
    """out[a, j, b] = Σ_m k[m]·x[a, start + j·step + m, b]  (float32, 3-D, middle axis)."""
    A, _, B = x.shape
    nout = out.shape[1]
    K = k.shape[0]
    for a in range(A):
        for j in range(nout):
            for b in range(B):
                out[a, j, b] = 0.0
            c = start + j * step
            for m in range(K):
                w = k[m]
                for b in range(B):
                    out[a, j, b] += w * x[a, c + m, b]


@numba.njit(cache=True, nogil=True)
def _scatter_scale(u, lab, cdf, amp, lam, dense, out):
    """sqrt(n)·amplitude per voxel with n ~ Poisson(λ_label) by inverse CDF of u ∈ [0, 1).

    Tissues flagged dense (λ large) use the Gaussian limit sqrt(λ)·amplitude.
    """
    K = cdf.shape[1]
    for i in range(u.shape[0]):
        t = lab[i]
        if dense[t]:
            out[i] = math.sqrt(lam[t]) * amp[t]
        else:
            n = 0
            ui = u[i]
            while n < K and ui > cdf[t, n]:
                n += 1
            out[i] = math.sqrt(n) * amp[t]


def _filter_axis(x: np.ndarray, axis: int, k: np.ndarray, start: int, step: int, nout: int) -> np.ndarray:
    """Complex64 FIR + decimation along ``axis`` of a C-contiguous array."""
    x = np.ascontiguousarray(x)
    sh = x.shape
    A = int(np.prod(sh[:axis], dtype=np.int64))
    B = int(np.prod(sh[axis + 1:], dtype=np.int64)) * 2
    xv = x.view(np.float32).reshape(A, sh[axis], B)
    out = np.empty(sh[:axis] + (nout,) + sh[axis + 1:], dtype=np.complex64)
    ov = out.view(np.float32).reshape(A, nout, B)
    need = start + (nout - 1) * step + len(k)
    if need > sh[axis] or start < 0:
        raise AssertionError("filter support outside the array")
    _fir_decimate(xv, k.astype(np.float32), int(start), int(step), ov)
    return out


# ----------------------------------------------------------------------------------------
# image formation
# ----------------------------------------------------------------------------------------
@dataclass
class _Axis:
    n: int          # output samples
    s: float        # output spacing, m
    u: int          # oversampling factor
    h: int          # halo (simulation samples) = kernel half-width
    kernel: np.ndarray  # unit-sum Gaussian, length 2h+1, on the simulation grid
    sigma: float    # PSF σ, m

    @property
    def nf(self) -> int:
        return self.n * self.u + 2 * self.h

    def coords(self, f: np.ndarray) -> np.ndarray:
        """Volume-frame coordinate (m) of simulation samples f."""
        return ((np.asarray(f, float) - self.h) / self.u - (self.n - 1) / 2.0) * self.s


def _axes(config: PhantomConfig) -> list[_Axis]:
    out = []
    for n, s, fwhm in zip(config.shape, config.spacing, config.psf_fwhm_xyz):
        sigma = fwhm * _FWHM_TO_SIGMA
        u = max(1, math.ceil(config.samples_per_sigma * s / sigma - 1e-9))
        ds = s / u
        h = max(1, math.ceil(3.5 * sigma / ds))
        m = np.arange(-h, h + 1) * ds
        k = np.exp(-0.5 * (m / sigma) ** 2)
        out.append(_Axis(n, s, u, h, k / k.sum(), sigma))
    return out


def log_compress(envelope: np.ndarray, dynamic_range_db: float, gain_db: float) -> np.ndarray:
    """Grey levels 255·(20·log10(env) + gain_db)/DR clipped to [0, 255], rounded (float32).

    ``envelope`` is in units of the reference rms, so the reference tissue's rms
    shows at 255·gain_db/DR; equivalently 255·(20·log10(env/ref) + DR)/DR with
    ref = 10^((DR − gain_db)/20).
    """
    env = np.asarray(envelope, dtype=np.float32)
    db = 20.0 * np.log10(np.maximum(env, np.float32(1e-12)))
    g = (db + np.float32(gain_db)) * np.float32(255.0 / dynamic_range_db)
    return np.rint(np.clip(g, 0.0, 255.0)).astype(np.float32)


def _smooth_random_field(rng, shape_zyx, spacing_zyx, corr_m: float) -> np.ndarray:
    """A smooth random field of unit std on the output grid (separable linear upsampling)."""
    from scipy.ndimage import gaussian_filter

    step = corr_m / 2.0
    ext = [(n - 1) * s for n, s in zip(shape_zyx, spacing_zyx)]
    coarse = [max(2, math.ceil(e / step) + 1) for e in ext]
    w = rng.standard_normal([c + 6 for c in coarse])
    w = gaussian_filter(w, 1.5, mode="wrap")[3:-3, 3:-3, 3:-3]
    w = (w - w.mean()) / max(w.std(), 1e-12)
    for ax, (n, c) in enumerate(zip(shape_zyx, coarse)):
        pos = np.linspace(0, c - 1, n)
        i0 = np.clip(np.floor(pos).astype(int), 0, c - 2)
        f = pos - i0
        W = np.zeros((n, c))
        W[np.arange(n), i0] = 1 - f
        W[np.arange(n), i0 + 1] += f
        w = np.moveaxis(np.tensordot(W, np.moveaxis(w, ax, 0), axes=(1, 0)), 0, ax)
    return w.astype(np.float32)


def _tick(timings: dict, name: str, since: float) -> float:
    now = time.perf_counter()
    timings[name] = timings.get(name, 0.0) + now - since
    return now


@numba.njit(cache=True, nogil=True)
def _specular_add(zs, k_off, out_f, scale, dx, dy, dz, p):
    """Add the specular reflectivity of the smoothed log-impedance ``zs`` to a field.

    zs : (nz + 2·k_off, ny, nx) float32, smoothed ln Z of the slab with k_off halo slices.
    out_f : (nz, ny, 2·nx) float32 view of the complex slab field; the real parts get
    ``scale · ½·Δ_y ln Z · |cos θ|^p`` with Δ_y the central difference along depth (per
    sample) and θ the angle between the ln Z gradient and the beam.
    """
    nz = out_f.shape[0]
    ny, nx = zs.shape[1], zs.shape[2]
    for k in range(nz):
        kz = k + k_off
        for j in range(1, ny - 1):
            for i in range(1, nx - 1):
                gy = 0.5 * (zs[kz, j + 1, i] - zs[kz, j - 1, i])
                if abs(gy) < 1e-6:
                    continue
                gx = 0.5 * (zs[kz, j, i + 1] - zs[kz, j, i - 1]) * (dy / dx)
                gz = 0.5 * (zs[kz + 1, j, i] - zs[kz - 1, j, i]) * (dy / dz)
                c = abs(gy) / math.sqrt(gx * gx + gy * gy + gz * gz)
                out_f[k, j, 2 * i] += scale * 0.5 * gy * c ** p


def _threads(threads: int | None) -> int:
    if threads is None:
        threads = min(2, os.cpu_count() or 1)
    return max(1, int(threads))


def generate_phantom(config: PhantomConfig | None = None, keep_envelope: bool = False,
                     progress=None, threads: int | None = None) -> PhantomResult:
    """Simulate a B-mode volume (see the module docstring for the physics).

    Parameters
    ----------
    config : PhantomConfig, default ``PhantomConfig.default()``
    keep_envelope : bool
        Also return the envelope before log compression (float32, reference rms units).
    progress : callable(fraction: float) or None
        Called as the simulation advances.
    threads : int or None
        Worker threads (default min(2, CPUs)); the result does not depend on it.

    Returns
    -------
    PhantomResult
        ``volume.data`` (nz, ny, nx) grey levels 0–255, ``labels`` (nz, ny, nx) uint8.
    """
    from concurrent.futures import ThreadPoolExecutor

    from scipy.ndimage import gaussian_filter
    from scipy.stats import poisson

    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    cfg = config or PhantomConfig.default()
    cfg.validate()
    nthr = _threads(threads)
    ax, ay, az = _axes(cfg)
    nx, ny, nz = cfg.shape
    ref = cfg.tissue_index(cfg.reference_tissue)
    L = len(cfg.tissues)

    # scatterer statistics per tissue and simulation voxel
    v_cell = float(np.prod(cfg.psf_fwhm_xyz))
    dsx, dsy, dsz = ax.s / ax.u, ay.s / ay.u, az.s / az.u
    lam = np.array([t.density * dsx * dsy * dsz / v_cell for t in cfg.tissues])
    amp = np.array([t.amplitude for t in cfg.tissues], dtype=np.float32)
    dense = lam > 30.0
    lmax = float(min(lam.max(), 30.0))
    K = math.ceil(lmax + 10 * math.sqrt(lmax) + 10)
    cdf = np.ones((L, K))
    for t in range(L):
        if not dense[t]:
            cdf[t] = poisson.cdf(np.arange(K), lam[t])
    lam32 = lam.astype(np.float32)
    e_ref = math.sqrt(lam[ref] * float(amp[ref]) ** 2
                      * float(np.sum(ax.kernel ** 2) * np.sum(ay.kernel ** 2) * np.sum(az.kernel ** 2)))
    e_ref = max(e_ref, 1e-30)

    # fine label map of the whole simulation grid
    tic = time.perf_counter()
    lab_f = np.empty((az.nf, ay.nf, ax.nf), dtype=np.uint8)
    if cfg.anatomy == "kidney":
        anatomy = _Anatomy(cfg)
        xs_f, ys_f, zs_f = (a.coords(np.arange(a.nf)) for a in (ax, ay, az))
        step = max(1, int(8_000_000 // (ax.nf * ay.nf)))
        for z0 in range(0, az.nf, step):
            z1 = min(az.nf, z0 + step)
            lab_f[z0:z1] = anatomy.label_grid(xs_f, ys_f, zs_f[z0:z1], threads=nthr)
            if progress is not None:
                progress(0.3 * z1 / az.nf)
    else:
        lab_f.fill(cfg.tissue_index(cfg.uniform_tissue))
    ox = ax.h + ax.u * np.arange(nx)
    oy = ay.h + ay.u * np.arange(ny)
    oz = az.h + az.u * np.arange(nz)
    labels = np.ascontiguousarray(lab_f[oz][:, oy][:, :, ox])
    tic = _tick(timings, "labels", tic)

    # specular reflection: ln Z smoothed by σ_s; peak envelope specular_gain·Γ·e_ref
    lnZ = np.log(np.array([t.impedance for t in cfg.tissues], dtype=np.float32))
    sig_s = 0.25e-3
    do_spec = cfg.specular_gain > 0 and cfg.anatomy == "kidney"   # a uniform volume has no interface
    sig_s_px = (sig_s / dsz, sig_s / dsy, sig_s / dsx)
    halo_s = math.ceil(3 * sig_s_px[0]) + 1 if do_spec else 0
    sig_tot = math.sqrt(ay.sigma ** 2 + sig_s ** 2)
    spec_scale = cfg.specular_gain * e_ref * math.sqrt(2 * math.pi) * sig_tot / dsy

    # slabs along elevation, each with its own random stream (thread-count independent)
    slab = max(1, int(6_000_000 // (ax.nf * ay.nf)))
    starts = list(range(0, az.nf, slab))
    seeds = np.random.SeedSequence([int(cfg.seed), 0x5C47]).spawn(len(starts) + 2)
    zfield = np.empty((az.nf, ny, nx), dtype=np.complex64)
    done = [0]

    def run_slab(si: int):
        rng = np.random.default_rng(seeds[si])
        z0 = starts[si]
        z1 = min(az.nf, z0 + slab)
        lab = lab_f[z0:z1]
        u = rng.random(lab.size, dtype=np.float32)
        scale = np.empty(lab.size, dtype=np.float32)
        _scatter_scale(u, lab.reshape(-1), cdf, amp, lam32, dense, scale)
        del u
        nzi = np.flatnonzero(scale)
        g = rng.standard_normal((nzi.size, 2), dtype=np.float32)
        g *= (scale[nzi] * np.float32(math.sqrt(0.5)))[:, None]
        fld = np.zeros(lab.shape, dtype=np.complex64)
        fld.view(np.float32).reshape(-1, 2)[nzi] = g
        del scale, g, nzi
        if do_spec:
            za, zb = max(0, z0 - halo_s), min(az.nf, z1 + halo_s)
            zs = gaussian_filter(lnZ[lab_f[za:zb]], sig_s_px, mode="nearest", truncate=3.0)
            # pad one slice at the volume ends so the z difference is defined
            if z0 - za == 0 or zb - z1 == 0:
                zs = np.pad(zs, ((1 if z0 - za == 0 else 0, 1 if zb - z1 == 0 else 0), (0, 0), (0, 0)),
                            mode="edge")
                koff = z0 - za + (1 if z0 - za == 0 else 0)
            else:
                koff = z0 - za
            _specular_add(zs, koff, fld.view(np.float32), np.float32(spec_scale), dsx, dsy, dsz,
                          float(cfg.specular_exponent))
            del zs
        f1 = _filter_axis(fld, 1, ay.kernel, 0, ay.u, ny)
        del fld
        zfield[z0:z1] = _filter_axis(f1, 2, ax.kernel, 0, ax.u, nx)
        done[0] += 1
        if progress is not None:
            progress(0.3 + 0.6 * done[0] / len(starts))

    if nthr > 1 and len(starts) > 1:
        with ThreadPoolExecutor(nthr) as ex:
            list(ex.map(run_slab, range(len(starts))))
    else:
        for si in range(len(starts)):
            run_slab(si)
    tic = _tick(timings, "scatter_specular_psf_xy", tic)
    field = _filter_axis(zfield, 0, az.kernel, 0, az.u, nz)
    zfield = None  # free it (a cell variable of run_slab)
    tic = _tick(timings, "psf_elevation", tic)

    # slow heterogeneity, attenuation, noise, TGC, envelope, log compression
    rng = np.random.default_rng(seeds[-1])
    if cfg.heterogeneity_db > 0:
        het = _smooth_random_field(rng, (nz, ny, nx), cfg.spacing[::-1], 5e-3)
        field *= np.power(np.float32(10.0), het * np.float32(cfg.heterogeneity_db / 20.0))
        del het
    f_mhz = cfg.center_frequency * 1e-6
    dy_cm = cfg.spacing[1] * 1e2
    depth_cm = (np.arange(ny) + 0.5) * dy_cm
    att_db = None
    if cfg.attenuation:
        alpha = np.array([t.attenuation for t in cfg.tissues], dtype=np.float32)[labels]  # (nz, ny, nx)
        att_db = (np.cumsum(alpha, axis=1) - 0.5 * alpha) * np.float32(2 * f_mhz * dy_cm)
        del alpha
        field *= np.power(np.float32(10.0), att_db * np.float32(-1 / 20.0))
    if cfg.noise_db > -300:
        nstd = np.float32(e_ref * 10 ** (cfg.noise_db / 20.0) * math.sqrt(0.5))
        rng_n = np.random.default_rng(seeds[-2])
        fv = field.view(np.float32)
        for k in range(nz):
            fv[k] += rng_n.standard_normal(fv[k].shape, dtype=np.float32) * nstd
    env = np.abs(field)
    del field
    if cfg.tgc:
        if cfg.tgc_db_cm_mhz is not None:
            tgc_db = 2.0 * cfg.tgc_db_cm_mhz * f_mhz * depth_cm
        elif att_db is not None:
            tgc_db = att_db.mean(axis=(0, 2))
        else:
            tgc_db = np.zeros(ny)
        env *= np.power(10.0, tgc_db / 20.0).astype(np.float32)[None, :, None]
    del att_db
    env *= np.float32(1.0 / e_ref)
    grey = log_compress(env, cfg.dynamic_range_db, cfg.gain_db)
    tic = _tick(timings, "post", tic)
    vol = _volume_from_grey(grey, cfg, f"phantom:{cfg.anatomy}:{nx}x{ny}x{nz}:seed={cfg.seed}")
    if progress is not None:
        progress(1.0)
    return PhantomResult(vol, labels, env if keep_envelope else None, cfg, time.perf_counter() - t0, timings)


# ----------------------------------------------------------------------------------------
# cache
# ----------------------------------------------------------------------------------------
def cache_dir() -> Path:
    """``$SONOSERVO_CACHE`` or ``~/.cache/sonoservo``."""
    env = os.environ.get("SONOSERVO_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "sonoservo"


def cache_path(config: PhantomConfig) -> Path:
    """Cache file of a config: ``cache_dir()/phantom-<key>.npz``."""
    return cache_dir() / f"phantom-{config.key()}.npz"


def _volume_from_grey(grey: np.ndarray, config: PhantomConfig, source: str) -> Volume:
    sp = np.array(config.spacing)
    return Volume(grey, sp, origin=-(np.array(config.shape) - 1) / 2.0 * sp, source=source)


def _write_cache(path: Path, res: PhantomResult, config: PhantomConfig) -> None:
    """Write atomically: a temporary file in the same directory, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".phantom-", suffix=".npz.tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, grey=res.volume.data.astype(np.uint8), labels=res.labels,
                     config=np.array(json.dumps(config.to_dict())))
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def cached_phantom(config: PhantomConfig, cache: bool = True, with_labels: bool = False):
    """The phantom of ``config``, from the disk cache if there, else generated and stored.

    The cache file (``phantom-<key>.npz``: uint8 grey levels and labels) is written
    to a temporary file in the cache directory and renamed, so concurrent workers
    never see a partial file. Returns a Volume, or (Volume, labels) with
    ``with_labels``.
    """
    path = cache_path(config)
    if cache and path.is_file():
        try:
            with np.load(path) as z:
                grey = z["grey"]
                labels = z["labels"] if with_labels else None
            if grey.shape == tuple(config.shape[::-1]):
                vol = _volume_from_grey(grey, config, f"{path}")
                return (vol, labels) if with_labels else vol
        except Exception as exc:  # noqa: BLE001 - a corrupt or foreign file is regenerated
            warnings.warn(f"phantom cache {path} unreadable ({exc}); regenerating", RuntimeWarning,
                          stacklevel=2)
    res = generate_phantom(config)
    if cache:
        try:
            _write_cache(path, res, config)
        except OSError as exc:  # an unwritable cache must not lose the volume
            warnings.warn(f"phantom cache not written ({path}: {exc})", RuntimeWarning, stacklevel=2)
    return (res.volume, res.labels) if with_labels else res.volume


def default_phantom(size: str = "default", seed: int = 0, cache: bool = True) -> Volume:
    """The embedded default volume (``size="default"``: 250×250×335 of 0.6×0.6×0.3 mm)
    or the small test one (``size="small"``: 96×96×64 of 0.6 mm), cached on disk.
    """
    if size == "default":
        cfg = PhantomConfig.default(seed=seed)
    elif size == "small":
        cfg = PhantomConfig.small(seed=seed)
    else:
        raise ValueError(f"size={size!r}: expected 'default' or 'small'")
    return cached_phantom(cfg, cache=cache)
