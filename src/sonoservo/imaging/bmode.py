"""B-mode image formation of the phantom: scatterers, specular echoes, PSF, attenuation,
noise, TGC and log compression (docs/MODEL.md §2).

:mod:`sonoservo.imaging.phantom` drives these steps over a label map from
:mod:`sonoservo.imaging.anatomy`. Units: lengths in m, attenuation in dB/cm/MHz,
fields and envelopes in units of the reference tissue's rms (after the final
normalisation by ``e_ref``). Arrays are (nz, ny, nx) like ``Volume.data``: complex64
fields, float32 envelopes and grey levels, uint8 labels.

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

"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

if TYPE_CHECKING:
    from sonoservo.imaging.phantom import PhantomConfig

__all__ = [
    "ScattererModel",
    "SimAxis",
    "SpecularModel",
    "add_noise",
    "apply_attenuation",
    "apply_heterogeneity",
    "apply_tgc",
    "filter_axis",
    "log_compress",
    "scatterer_model",
    "simulation_axes",
    "slab_field",
    "smooth_random_field",
    "specular_model",
]

_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))


# ----------------------------------------------------------------------------------------
# simulation grid
# ----------------------------------------------------------------------------------------
@dataclass
class SimAxis:
    """One axis of the simulation grid (step 1) and its PSF kernel (step 4)."""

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


def simulation_axes(config: PhantomConfig) -> list[SimAxis]:
    """The simulation grid's (x, y, z) axes: oversampling so that the PSF σ spans at least
    ``samples_per_sigma`` samples, a halo of 3.5 σ and the unit-sum Gaussian kernel."""
    out = []
    for n, s, fwhm in zip(config.shape, config.spacing, config.psf_fwhm_xyz):
        sigma = fwhm * _FWHM_TO_SIGMA
        u = max(1, math.ceil(config.samples_per_sigma * s / sigma - 1e-9))
        ds = s / u
        h = max(1, math.ceil(3.5 * sigma / ds))
        m = np.arange(-h, h + 1) * ds
        k = np.exp(-0.5 * (m / sigma) ** 2)
        out.append(SimAxis(n, s, u, h, k / k.sum(), sigma))
    return out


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


# ----------------------------------------------------------------------------------------
# scatterers, specular reflection, PSF (steps 2–4)
# ----------------------------------------------------------------------------------------
def filter_axis(x: np.ndarray, axis: int, k: np.ndarray, start: int, step: int, nout: int) -> np.ndarray:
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


@dataclass
class ScattererModel:
    """Per-tissue scatterer statistics on the simulation grid (step 2), index = label.

    lam : float64 (L,) mean scatterers per simulation voxel (lam32: the same, float32);
    amp : float32 (L,) rms amplitude; dense : bool (L,) tissues drawn in the Gaussian
    limit (λ > 30); cdf : (L, K) Poisson CDFs of the others; e_ref : rms envelope of
    the reference tissue after the PSF (the unit of the output envelope).
    """

    lam: np.ndarray
    lam32: np.ndarray
    amp: np.ndarray
    dense: np.ndarray
    cdf: np.ndarray
    e_ref: float


def scatterer_model(config: PhantomConfig, axes: list[SimAxis]) -> ScattererModel:
    """The scatterer statistics of the config's tissues on the simulation grid ``axes``."""
    from scipy.stats import poisson

    ax, ay, az = axes
    ref = config.tissue_index(config.reference_tissue)
    L = len(config.tissues)
    v_cell = float(np.prod(config.psf_fwhm_xyz))
    dsx, dsy, dsz = ax.s / ax.u, ay.s / ay.u, az.s / az.u
    lam = np.array([t.density * dsx * dsy * dsz / v_cell for t in config.tissues])
    amp = np.array([t.amplitude for t in config.tissues], dtype=np.float32)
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
    return ScattererModel(lam, lam32, amp, dense, cdf, e_ref)


@dataclass
class SpecularModel:
    """Specular reflection (step 3): ln Z smoothed by σ_s = 0.25 mm, peak envelope
    specular_gain·Γ·e_ref.

    enabled : False with ``specular_gain`` 0 or a uniform volume (no interface);
    ln_z : float32 (L,) log-impedance per label; sigma_px : σ_s in simulation samples
    (z, y, x); halo : elevation slices a slab needs on each side; scale : factor on
    ½·Δ_y ln Z; exponent : p of |cos θ|^p; steps : simulation steps (dx, dy, dz), m.
    """

    enabled: bool
    ln_z: np.ndarray
    sigma_px: tuple[float, float, float]
    halo: int
    scale: float
    exponent: float
    steps: tuple[float, float, float]


def specular_model(config: PhantomConfig, axes: list[SimAxis], e_ref: float) -> SpecularModel:
    """The specular reflection parameters of a config on the simulation grid ``axes``."""
    ax, ay, az = axes
    dsx, dsy, dsz = ax.s / ax.u, ay.s / ay.u, az.s / az.u
    lnZ = np.log(np.array([t.impedance for t in config.tissues], dtype=np.float32))
    sig_s = 0.25e-3
    do_spec = config.specular_gain > 0 and config.anatomy == "kidney"   # a uniform volume has no interface
    sig_s_px = (sig_s / dsz, sig_s / dsy, sig_s / dsx)
    halo_s = math.ceil(3 * sig_s_px[0]) + 1 if do_spec else 0
    sig_tot = math.sqrt(ay.sigma ** 2 + sig_s ** 2)
    spec_scale = config.specular_gain * e_ref * math.sqrt(2 * math.pi) * sig_tot / dsy
    return SpecularModel(do_spec, lnZ, sig_s_px, halo_s, spec_scale, float(config.specular_exponent),
                         (dsx, dsy, dsz))


def _scatterer_field(lab: np.ndarray, rng, scat: ScattererModel) -> np.ndarray:
    """Complex64 field of the scatterers of label block ``lab``: sqrt(n)·amplitude·CN(0, 1)."""
    u = rng.random(lab.size, dtype=np.float32)
    scale = np.empty(lab.size, dtype=np.float32)
    _scatter_scale(u, lab.reshape(-1), scat.cdf, scat.amp, scat.lam32, scat.dense, scale)
    del u
    nzi = np.flatnonzero(scale)
    g = rng.standard_normal((nzi.size, 2), dtype=np.float32)
    g *= (scale[nzi] * np.float32(math.sqrt(0.5)))[:, None]
    fld = np.zeros(lab.shape, dtype=np.complex64)
    fld.view(np.float32).reshape(-1, 2)[nzi] = g
    return fld


def _add_specular(fld: np.ndarray, lab_f: np.ndarray, z0: int, z1: int, spec: SpecularModel) -> None:
    """Add the specular reflectivity of slices [z0, z1) of the fine label map to their field."""
    from scipy.ndimage import gaussian_filter

    nf = lab_f.shape[0]
    za, zb = max(0, z0 - spec.halo), min(nf, z1 + spec.halo)
    zs = gaussian_filter(spec.ln_z[lab_f[za:zb]], spec.sigma_px, mode="nearest", truncate=3.0)
    # pad one slice at the volume ends so the z difference is defined
    if z0 - za == 0 or zb - z1 == 0:
        zs = np.pad(zs, ((1 if z0 - za == 0 else 0, 1 if zb - z1 == 0 else 0), (0, 0), (0, 0)),
                    mode="edge")
        koff = z0 - za + (1 if z0 - za == 0 else 0)
    else:
        koff = z0 - za
    dsx, dsy, dsz = spec.steps
    _specular_add(zs, koff, fld.view(np.float32), np.float32(spec.scale), dsx, dsy, dsz, spec.exponent)


def slab_field(lab_f: np.ndarray, z0: int, z1: int, rng, axes: list[SimAxis], scat: ScattererModel,
               spec: SpecularModel) -> np.ndarray:
    """Field of simulation slices [z0, z1) after the depth and lateral PSF.

    lab_f : uint8 fine label map (az.nf, ay.nf, ax.nf); rng : the slab's own generator
    (so that the result does not depend on how slabs are dealt to threads). Returns
    complex64 (z1 − z0, ny, nx): output grid in depth and laterally, simulation grid
    in elevation.
    """
    ax, ay, _ = axes
    fld = _scatterer_field(lab_f[z0:z1], rng, scat)
    if spec.enabled:
        _add_specular(fld, lab_f, z0, z1, spec)
    f1 = filter_axis(fld, 1, ay.kernel, 0, ay.u, ay.n)
    del fld
    return filter_axis(f1, 2, ax.kernel, 0, ax.u, ax.n)


# ----------------------------------------------------------------------------------------
# heterogeneity, attenuation, noise, TGC, log compression (steps 5–6)
# ----------------------------------------------------------------------------------------
def smooth_random_field(rng, shape_zyx, spacing_zyx, corr_m: float) -> np.ndarray:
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


def apply_heterogeneity(field: np.ndarray, rng, config: PhantomConfig) -> None:
    """Multiply the output-grid field by the slow random tissue gain (``heterogeneity_db`` rms)."""
    if config.heterogeneity_db > 0:
        nx, ny, nz = config.shape
        het = smooth_random_field(rng, (nz, ny, nx), config.spacing[::-1], 5e-3)
        field *= np.power(np.float32(10.0), het * np.float32(config.heterogeneity_db / 20.0))


def apply_attenuation(field: np.ndarray, labels: np.ndarray, config: PhantomConfig) -> np.ndarray | None:
    """Attenuate the field by exp(−α·f·2d), α accumulated along each beam line.

    Returns the two-way attenuation, float32 (nz, ny, nx) dB (for the TGC), or None
    when ``config.attenuation`` is off (field unchanged).
    """
    if not config.attenuation:
        return None
    f_mhz = config.center_frequency * 1e-6
    dy_cm = config.spacing[1] * 1e2
    alpha = np.array([t.attenuation for t in config.tissues], dtype=np.float32)[labels]  # (nz, ny, nx)
    att_db = (np.cumsum(alpha, axis=1) - 0.5 * alpha) * np.float32(2 * f_mhz * dy_cm)
    del alpha
    field *= np.power(np.float32(10.0), att_db * np.float32(-1 / 20.0))
    return att_db


def add_noise(field: np.ndarray, rng, e_ref: float, noise_db: float) -> None:
    """Add circular complex Gaussian electronic noise of rms e_ref·10^(noise_db/20), slice by slice."""
    nstd = np.float32(e_ref * 10 ** (noise_db / 20.0) * math.sqrt(0.5))
    fv = field.view(np.float32)
    for k in range(field.shape[0]):
        fv[k] += rng.standard_normal(fv[k].shape, dtype=np.float32) * nstd


def apply_tgc(env: np.ndarray, att_db: np.ndarray | None, config: PhantomConfig) -> None:
    """Time-gain compensation of the envelope (nz, ny, nx), in place, when ``config.tgc``.

    A linear ``tgc_db_cm_mhz`` slope, else the lateral/elevation mean of ``att_db`` at
    each depth (none without attenuation).
    """
    if not config.tgc:
        return
    ny = config.shape[1]
    if config.tgc_db_cm_mhz is not None:
        f_mhz = config.center_frequency * 1e-6
        dy_cm = config.spacing[1] * 1e2
        depth_cm = (np.arange(ny) + 0.5) * dy_cm
        tgc_db = 2.0 * config.tgc_db_cm_mhz * f_mhz * depth_cm
    elif att_db is not None:
        tgc_db = att_db.mean(axis=(0, 2))
    else:
        tgc_db = np.zeros(ny)
    env *= np.power(10.0, tgc_db / 20.0).astype(np.float32)[None, :, None]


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
