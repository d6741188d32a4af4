"""Physics-based B-mode phantom: the project's embedded default volume (docs/MODEL.md §2).

A kidney in an abdominal phantom, as in the paper's simulator (335 parallel B-mode
images of 250×250 pixels, 0.6×0.6 mm pixels, 0.3 mm between images), generated with
no download, deterministic for a seed, and cached on disk.

This module holds what determines a phantom (:class:`PhantomConfig`, with its
:class:`Tissue` table), the generator (:func:`generate_phantom`, which returns a
:class:`PhantomResult`: grey levels 0–255 in a :class:`~sonoservo.imaging.volume.Volume`
of (nz, ny, nx) voxels, spacing in m, and the uint8 label map) and the disk cache
(:func:`cached_phantom`, :func:`default_phantom`). The pieces it drives:

- :mod:`sonoservo.imaging.anatomy`: the tissue table and the label geometry (skin,
  fat, muscle, a bean-shaped tilted kidney with capsule, cortex, pyramids and sinus,
  two vessels), and :func:`label_points`;
- :mod:`sonoservo.imaging.bmode`: the image formation (complex baseband simulation
  on an oversampled grid: scatterers, specular reflection, separable Gaussian PSF,
  heterogeneity, attenuation, noise, TGC, envelope and :func:`log_compress`).

Cost of the default 250×250×335 volume (a 518×764×361 simulation grid): about
27 s of CPU and 1.1 GB peak memory, run on two threads (numba kernels with the
GIL released; the result does not depend on the thread count).
:func:`default_phantom` caches the result (``$SONOSERVO_CACHE`` or
``~/.cache/sonoservo``), so later uses load in about 0.1 s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonoservo.imaging.anatomy import (
    DEFAULT_SHAPE,
    DEFAULT_SPACING,
    KIDNEY_TISSUES,
    KidneyAnatomy,
    Tissue,
    default_tissues,
    label_points,
)
from sonoservo.imaging.bmode import (
    SimAxis,
    add_noise,
    apply_attenuation,
    apply_heterogeneity,
    apply_tgc,
    filter_axis,
    log_compress,
    scatterer_model,
    simulation_axes,
    slab_field,
    specular_model,
)
from sonoservo.imaging.effects_spec import rib_occluder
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

#: the rib's tissue (``occluder="rib"``): bright, its attenuation that of soft tissue (the
#: view-dependent shadow is the ``Shadow`` effect's, not baked into the volume)
BONE = Tissue("bone", density=40.0, amplitude=2.0, attenuation=0.55, impedance=7.8)

#: Bump when the generator changes what it produces for a given config (cache key).
FORMAT_VERSION = 1


# ----------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------
# numeric fields of PhantomConfig and their ranges (lo, hi, unit); the PSF sizes are FWHM
_RANGES = {
    "psf_axial": (1e-6, 0.05, " m"), "psf_lateral": (1e-6, 0.05, " m"), "psf_elevation": (1e-6, 0.05, " m"),
    "center_frequency": (1e5, 1e8, " Hz"), "dynamic_range_db": (1.0, 200.0, " dB"),
    "gain_db": (-200.0, 200.0, " dB"), "specular_gain": (0.0, 1e4, ""), "specular_exponent": (0.0, 100.0, ""),
    "noise_db": (-300.0, 100.0, " dB"), "heterogeneity_db": (0.0, 20.0, " dB"),
    "samples_per_sigma": (0.5, 8.0, ""),
}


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
    occluder : "none" or "rib"
        A strong reflector near the skin: ``"rib"`` paints the rib of
        :func:`~sonoservo.imaging.effects_spec.rib_occluder` as a ``"bone"`` tissue (bright:
        dense strong scatterers and a large impedance jump; appended to the table when
        missing). Its shadow is view-dependent, so it is not baked into the volume (the bone's
        attenuation in the table is that of soft tissue): the ``Shadow`` effect casts it along
        the probe's beams (:meth:`occluders`). ``"none"`` (default) leaves the phantom and its
        cache key as they were.
    """

    shape: tuple[int, int, int] = DEFAULT_SHAPE
    spacing: tuple[float, float, float] = DEFAULT_SPACING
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
    occluder: str = "none"

    def __post_init__(self):
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "spacing", tuple(float(s) for s in self.spacing))
        object.__setattr__(self, "tissues", tuple(self.tissues))
        if self.occluder == "rib" and all(t.name != "bone" for t in self.tissues):
            object.__setattr__(self, "tissues", self.tissues + (BONE,))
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
        for name, (lo, hi, unit) in _RANGES.items():
            v = getattr(self, name)
            if not (lo <= v <= hi):
                raise ValueError(f"PhantomConfig.{name}={v}{unit}: expected [{lo:g}, {hi:g}]{unit}")
        if self.occluder not in ("none", "rib"):
            raise ValueError(f"PhantomConfig.occluder={self.occluder!r}: expected 'none' or 'rib'")
        if self.anatomy not in ("kidney", "uniform"):
            raise ValueError(f"PhantomConfig.anatomy={self.anatomy!r}: expected 'kidney' or 'uniform'")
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

    def occluders(self, attenuation_db_m: float = 4000.0) -> tuple:
        """The occluders painted in the phantom (volume frame, m), for the ``Shadow`` effect
        (``Shadow(occluders=config.occluders())``); () without one."""
        if self.occluder == "none":
            return ()
        return (rib_occluder(self.shape, self.spacing, attenuation_db_m),)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if d["occluder"] == "none":   # the configs made before the option keep their key
            del d["occluder"]
        return d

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
# generation
# ----------------------------------------------------------------------------------------
def _tick(timings: dict, name: str, since: float) -> float:
    now = time.perf_counter()
    timings[name] = timings.get(name, 0.0) + now - since
    return now


def _threads(threads: int | None) -> int:
    if threads is None:
        threads = min(2, os.cpu_count() or 1)
    return max(1, int(threads))


def _label_maps(config: PhantomConfig, axes: list[SimAxis], threads: int, progress=None):
    """The fine label map of the whole simulation grid, uint8 (az.nf, ay.nf, ax.nf), and
    its point samples on the output grid, uint8 (nz, ny, nx)."""
    ax, ay, az = axes
    nx, ny, nz = config.shape
    lab_f = np.empty((az.nf, ay.nf, ax.nf), dtype=np.uint8)
    if config.anatomy == "kidney":
        anatomy = KidneyAnatomy(config)
        xs_f, ys_f, zs_f = (a.coords(np.arange(a.nf)) for a in (ax, ay, az))
        step = max(1, int(8_000_000 // (ax.nf * ay.nf)))
        for z0 in range(0, az.nf, step):
            z1 = min(az.nf, z0 + step)
            lab_f[z0:z1] = anatomy.label_grid(xs_f, ys_f, zs_f[z0:z1], threads=threads)
            if progress is not None:
                progress(0.3 * z1 / az.nf)
    else:
        lab_f.fill(config.tissue_index(config.uniform_tissue))
    if config.occluder != "none":
        _paint_occluders(config, axes, lab_f)
    ox = ax.h + ax.u * np.arange(nx)
    oy = ay.h + ay.u * np.arange(ny)
    oz = az.h + az.u * np.arange(nz)
    labels = np.ascontiguousarray(lab_f[oz][:, oy][:, :, ox])
    return lab_f, labels


def _paint_occluders(config: PhantomConfig, axes: list[SimAxis], lab_f: np.ndarray) -> None:
    """Paint the occluders as ``bone`` into the fine label map, in place."""
    ax, ay, az = axes
    xs, ys, zs = (a.coords(np.arange(a.nf)) for a in (ax, ay, az))
    y0 = -(config.shape[1] - 1) / 2.0 * config.spacing[1]
    bone = config.tissue_index("bone")
    for o in config.occluders():
        lo, hi = o.y_span(y0)
        rows = np.flatnonzero((ys >= lo) & (ys <= hi))
        if rows.size == 0:
            continue
        for k in range(az.nf):
            inside = o.occupancy(xs[None, :], ys[rows][:, None], zs[k], y0, 1e-9) >= 0.5
            sl = lab_f[k, rows[0]:rows[-1] + 1]
            sl[inside] = bone


def _slab_starts(axes: list[SimAxis]) -> tuple[list[int], int]:
    """First simulation slice of each elevation slab, and the slab thickness."""
    ax, ay, az = axes
    slab = max(1, int(6_000_000 // (ax.nf * ay.nf)))
    return list(range(0, az.nf, slab)), slab


def _field_by_slabs(lab_f, axes, scat, spec, starts, slab, seeds, threads, progress=None) -> np.ndarray:
    """Scatterers + specular echoes through the depth and lateral PSF, slab by slab.

    Each slab draws from its own stream ``seeds[i]``, so the result does not depend on
    the thread count. Returns complex64 (az.nf, ny, nx).
    """
    from concurrent.futures import ThreadPoolExecutor

    ax, ay, az = axes
    zfield = np.empty((az.nf, ay.n, ax.n), dtype=np.complex64)
    done = [0]

    def run_slab(si: int):
        z0 = starts[si]
        z1 = min(az.nf, z0 + slab)
        zfield[z0:z1] = slab_field(lab_f, z0, z1, np.random.default_rng(seeds[si]), axes, scat, spec)
        done[0] += 1
        if progress is not None:
            progress(0.3 + 0.6 * done[0] / len(starts))

    if threads > 1 and len(starts) > 1:
        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(run_slab, range(len(starts))))
    else:
        for si in range(len(starts)):
            run_slab(si)
    return zfield


def generate_phantom(config: PhantomConfig | None = None, keep_envelope: bool = False,
                     progress=None, threads: int | None = None) -> PhantomResult:
    """Simulate a B-mode volume (the physics: :mod:`sonoservo.imaging.bmode`; the anatomy:
    :mod:`sonoservo.imaging.anatomy`).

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
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    cfg = config or PhantomConfig.default()
    cfg.validate()
    nthr = _threads(threads)
    axes = simulation_axes(cfg)
    az = axes[2]
    nx, ny, nz = cfg.shape
    scat = scatterer_model(cfg, axes)

    tic = time.perf_counter()
    lab_f, labels = _label_maps(cfg, axes, nthr, progress)
    tic = _tick(timings, "labels", tic)

    spec = specular_model(cfg, axes, scat.e_ref)
    # slabs along elevation, each with its own random stream (thread-count independent)
    starts, slab = _slab_starts(axes)
    seeds = np.random.SeedSequence([int(cfg.seed), 0x5C47]).spawn(len(starts) + 2)
    zfield = _field_by_slabs(lab_f, axes, scat, spec, starts, slab, seeds, nthr, progress)
    del lab_f
    tic = _tick(timings, "scatter_specular_psf_xy", tic)
    field = filter_axis(zfield, 0, az.kernel, 0, az.u, nz)
    del zfield
    tic = _tick(timings, "psf_elevation", tic)

    # slow heterogeneity, attenuation, noise, TGC, envelope, log compression
    apply_heterogeneity(field, np.random.default_rng(seeds[-1]), cfg)
    att_db = apply_attenuation(field, labels, cfg)
    if cfg.noise_db > -300:
        add_noise(field, np.random.default_rng(seeds[-2]), scat.e_ref, cfg.noise_db)
    env = np.abs(field)
    del field
    apply_tgc(env, att_db, cfg)
    del att_db
    env *= np.float32(1.0 / scat.e_ref)
    grey = log_compress(env, cfg.dynamic_range_db, cfg.gain_db)
    tic = _tick(timings, "post", tic)
    vol = _volume_from_grey(grey, cfg, phantom_source(cfg))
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


def phantom_source(config: PhantomConfig) -> str:
    """The ``Volume.source`` of the phantom of ``config``, generated or read from the cache alike
    (``phantom:ANATOMY:NXxNYxNZ:seed=N``): what result.json and messages name."""
    nx, ny, nz = (int(n) for n in config.shape)
    return f"phantom:{config.anatomy}:{nx}x{ny}x{nz}:seed={config.seed}"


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
                vol = _volume_from_grey(grey, config, phantom_source(config))   # the same as generated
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
