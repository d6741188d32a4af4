"""Tests of the physics-based B-mode phantom (sonoservo.imaging.phantom) and its CLI."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sonoservo.imaging import phantom as ph
from sonoservo.cli import main
from sonoservo.imaging.phantom import (
    PhantomConfig,
    Tissue,
    cached_phantom,
    default_phantom,
    generate_phantom,
    label_points,
    log_compress,
)
from sonoservo.imaging.volume import load_volume

# speckle-only settings: one tissue, no attenuation/TGC/noise/heterogeneity
CLEAN = {"attenuation": False, "tgc": False, "heterogeneity_db": 0.0, "noise_db": -300.0}


def uniform(**kw) -> PhantomConfig:
    return PhantomConfig.small(anatomy="uniform", **{**CLEAN, **kw})


def corr_fwhm(intensity: np.ndarray, axis: int, spacing: float) -> float:
    """FWHM (m) of the intensity autocovariance along ``axis``: Gaussian fit to lags with ρ > 0.15.

    For a Gaussian PSF this equals the FWHM of the envelope PSF on that axis.
    """
    a = intensity - intensity.mean()
    var = float(np.mean(a * a))
    n = a.shape[axis]
    lags, rhos = [], []
    for m in range(1, 40):
        r = float(np.mean(np.take(a, range(n - m), axis=axis) * np.take(a, range(m, n), axis=axis))) / var
        if r < 0.15:
            break
        lags.append(m * spacing)
        rhos.append(r)
    assert lags, "no correlated lag: the correlation is below one voxel"
    d2 = np.array(lags) ** 2
    s2 = -np.sum(d2 * d2) / (2 * np.sum(d2 * np.log(rhos)))
    return 2 * math.sqrt(2 * math.log(2)) * math.sqrt(s2)


@pytest.fixture(scope="module")
def small_kidney():
    return generate_phantom(PhantomConfig.small(), keep_envelope=True)


# ---------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------
def test_presets_and_shapes():
    d = PhantomConfig.default()
    assert d.shape == (250, 250, 335)
    assert np.allclose(d.spacing, (0.6e-3, 0.6e-3, 0.3e-3))
    s = PhantomConfig.small()
    assert s.shape == (96, 96, 64)
    r = generate_phantom(uniform(shape=(20, 24, 12)))
    assert r.volume.data.shape == (12, 24, 20)            # (nz, ny, nx)
    assert r.labels.shape == (12, 24, 20) and r.labels.dtype == np.uint8
    assert np.allclose(r.volume.spacing, (0.6e-3, 0.6e-3, 0.6e-3))
    # world frame = volume frame: the grid centre sits at the origin
    assert np.allclose(r.volume.T_world_volume[:3, 3], 0.0)


@pytest.mark.parametrize("field, value, word", [
    ("shape", (2, 10, 10), "shape"),
    ("spacing", (0.6e-3, -1.0, 0.3e-3), "spacing"),
    ("psf_lateral", 0.0, "psf_lateral"),
    ("anatomy", "liver", "anatomy"),
    ("dynamic_range_db", 0.0, "dynamic_range_db"),
    ("uniform_tissue", "bone", "bone"),
])
def test_config_rejects_bad_values(field, value, word):
    kw = {field: value}
    if field == "uniform_tissue":
        kw["anatomy"] = "uniform"
    with pytest.raises(ValueError, match=word):
        PhantomConfig.small(**kw)


def test_config_rejects_bad_tissue():
    with pytest.raises(ValueError, match="density"):
        PhantomConfig.small(anatomy="uniform", tissues=(Tissue("soft_tissue", density=0.0, amplitude=1.0),))
    with pytest.raises(ValueError, match="lacks"):
        PhantomConfig.small(tissues=(Tissue("soft_tissue", density=10.0, amplitude=1.0),))


def test_cache_key_covers_config():
    a = PhantomConfig.small()
    assert a.key() == PhantomConfig.small().key()
    assert a.key() != PhantomConfig.small(seed=1).key()
    assert a.key() != PhantomConfig.small(psf_lateral=2e-3).key()
    t = list(a.tissues)
    t[0] = Tissue("soft_tissue", density=20.0, amplitude=1.1)
    assert a.key() != a.replace(tissues=tuple(t)).key()


# ---------------------------------------------------------------------------------------
# speckle statistics and the PSF
# ---------------------------------------------------------------------------------------
def test_fully_developed_speckle_is_rayleigh():
    r = generate_phantom(uniform(), keep_envelope=True)
    e = r.envelope[6:-6, 6:-6, 6:-6].astype(np.float64)
    snr = e.mean() / e.std()
    assert abs(snr - 1.91) < 0.07, snr
    # envelope in reference-rms units: mean intensity of the reference tissue ≈ 1
    assert abs(np.mean(e ** 2) - 1.0) < 0.08
    # Rayleigh: P(e > t) = exp(−t²/<e²>)
    p = np.mean(e > 1.5 * np.sqrt(np.mean(e ** 2)))
    assert abs(p - math.exp(-1.5 ** 2)) < 0.015
    # sparse scatterers (0.5 per resolution cell) give a non-Rayleigh, spikier envelope
    sparse = (Tissue("soft_tissue", density=0.5, amplitude=1.0),)
    e2 = generate_phantom(uniform(tissues=sparse), keep_envelope=True).envelope.astype(np.float64)
    assert e2.mean() / e2.std() < 1.6


def test_correlation_widths_follow_psf():
    base = uniform()
    wide = uniform(psf_lateral=2 * base.psf_lateral)
    widths = {}
    for name, cfg in (("base", base), ("wide", wide)):
        intensity = generate_phantom(cfg, keep_envelope=True).envelope[6:-6, 6:-6, 6:-6].astype(np.float64) ** 2
        sx, sy, sz = cfg.spacing
        widths[name] = np.array([corr_fwhm(intensity, 2, sx), corr_fwhm(intensity, 1, sy),
                                 corr_fwhm(intensity, 0, sz)])
    # the measured widths are the configured FWHMs (x lateral, y axial, z elevation)
    assert np.allclose(widths["base"], base.psf_fwhm_xyz, rtol=0.12), widths["base"]
    ratio = widths["wide"] / widths["base"]
    assert 1.8 < ratio[0] < 2.2, ratio
    assert np.all(np.abs(ratio[1:] - 1) < 0.08), ratio


@pytest.mark.parametrize("name", ["fat", "cortex", "medulla", "sinus"])
def test_tissue_echogenicity_as_configured(name):
    cfg = uniform(uniform_tissue=name)
    intensity = generate_phantom(cfg, keep_envelope=True).envelope.astype(np.float64) ** 2
    t = cfg.tissues[cfg.tissue_index(name)]
    ref = cfg.tissues[cfg.tissue_index(cfg.reference_tissue)]
    expected = t.echogenicity / ref.echogenicity
    assert abs(intensity.mean() / expected - 1) < 0.08, (intensity.mean(), expected)


def test_kidney_tissues_ordered_by_echogenicity(small_kidney):
    g = small_kidney.volume.data
    cfg = small_kidney.config
    mean = {t.name: float(g[small_kidney.labels == i].mean()) for i, t in enumerate(cfg.tissues)
            if np.any(small_kidney.labels == i)}
    assert mean["sinus"] > mean["soft_tissue"] > mean["cortex"] > mean["medulla"]
    assert mean["sinus"] - mean["medulla"] > 30
    assert mean["blood"] < mean["soft_tissue"] - 20        # anechoic lumen (blurred by its wall)


def test_attenuation_and_tgc():
    alpha = 0.55                                          # soft tissue, dB/cm/MHz
    f = 3.5
    slopes = {}
    for name, kw in (("att", {"attenuation": True}), ("auto", {"attenuation": True, "tgc": True}),
                     ("linear", {"attenuation": True, "tgc": True, "tgc_db_cm_mhz": alpha})):
        cfg = uniform(**kw)
        env = generate_phantom(cfg, keep_envelope=True).envelope.astype(np.float64)
        row_db = 10 * np.log10(np.mean(env ** 2, axis=(0, 2)))[8:-8]
        depth_cm = (np.arange(cfg.shape[1]) + 0.5)[8:-8] * cfg.spacing[1] * 100
        slopes[name] = np.polyfit(depth_cm, row_db, 1)[0]
    assert abs(slopes["att"] / (-2 * alpha * f) - 1) < 0.06, slopes
    assert abs(slopes["auto"]) < 0.2 and abs(slopes["linear"]) < 0.2, slopes


def test_specular_reflection_brightens_interfaces(small_kidney):
    cfg = small_kidney.config
    off = generate_phantom(cfg.replace(specular_gain=0.0), keep_envelope=True)
    lab = small_kidney.labels
    # interfaces crossed along the beam (label changes between rows j and j + 1)
    edge = np.zeros(lab.shape, bool)
    edge[:, :-1] |= lab[:, :-1] != lab[:, 1:]
    on_i = np.mean(small_kidney.envelope[edge].astype(float) ** 2)
    off_i = np.mean(off.envelope[edge].astype(float) ** 2)
    assert on_i > 1.3 * off_i, (on_i, off_i)
    # the same scatterers: far from interfaces the two volumes agree
    from scipy.ndimage import binary_dilation
    far = ~binary_dilation(edge, np.ones((9, 7, 7), bool))
    assert far.sum() > 10000
    a = small_kidney.envelope[far].astype(float)
    b = off.envelope[far].astype(float)
    assert abs(np.mean(a ** 2) / np.mean(b ** 2) - 1) < 0.02


def test_log_compression_formula():
    env = np.array([1e-9, 10 ** (-30 / 20), 1.0, 10 ** (30 / 20), 1e9], dtype=np.float32)
    g = log_compress(env, dynamic_range_db=60.0, gain_db=30.0)
    assert np.array_equal(g, np.array([0, 0, 128, 255, 255], dtype=np.float32))  # 127.5 rounds to even
    g2 = log_compress(np.float32([1.0]), 60.0, 45.0)
    assert g2[0] == round(255 * 45 / 60)


def test_volume_grey_levels(small_kidney):
    d = small_kidney.volume.data
    assert d.dtype == np.float32 and d.min() >= 0 and d.max() <= 255
    assert np.array_equal(d, np.rint(d))
    assert 80 < d.mean() < 160


# ---------------------------------------------------------------------------------------
# determinism and anatomy
# ---------------------------------------------------------------------------------------
def test_deterministic_for_a_seed():
    cfg = PhantomConfig.small(shape=(40, 48, 24))
    a = generate_phantom(cfg, threads=1)
    b = generate_phantom(cfg, threads=2)
    assert np.array_equal(a.volume.data, b.volume.data)
    assert np.array_equal(a.labels, b.labels)
    c = generate_phantom(cfg.replace(seed=1, anatomy_seed=0))
    assert np.array_equal(c.labels, a.labels)              # same anatomy, new speckle
    assert np.mean(c.volume.data != a.volume.data) > 0.5
    d = generate_phantom(cfg.replace(seed=1))
    assert not np.array_equal(d.labels, a.labels)         # the anatomy seed follows the seed


def test_labels_match_label_points(small_kidney):
    cfg = small_kidney.config
    vol = small_kidney.volume
    k = cfg.shape[2] // 2
    nx, ny = cfg.shape[0], cfg.shape[1]
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny))
    pts = vol.point_from_index(np.stack([ii, jj, np.full_like(ii, k)], -1))
    assert np.mean(label_points(cfg, pts) == small_kidney.labels[k]) > 0.999


def _central_slice_labels(cfg):
    nx, ny, _ = cfg.shape
    sx, sy, _ = cfg.spacing
    x = (np.arange(nx) - (nx - 1) / 2) * sx
    y = (np.arange(ny) - (ny - 1) / 2) * sy
    X, Y = np.meshgrid(x, y)

    def at(z):
        return label_points(cfg, np.stack([X, Y, np.full_like(X, z)], -1))
    return at


def test_default_anatomy_central_roi():
    cfg = PhantomConfig.default()
    at = _central_slice_labels(cfg)
    mid = at(0.0)                                          # (ny, nx), the central image
    idx = {t.name: i for i, t in enumerate(cfg.tissues)}
    roi = mid[50:200, 75:175]                              # centred 100 × 150 ROI
    for name in ("cortex", "medulla", "sinus", "capsule"):
        assert np.mean(roi == idx[name]) > 0.005, name
    top = mid[:50]
    for name in ("skin", "fat", "muscle", "perimysium"):
        assert np.any(top == idx[name]), name
    assert np.mean(mid[:2] == idx["skin"]) > 0.9            # the skin faces the transducer
    assert np.any(mid == idx["blood"]) and np.any(mid == idx["vessel_wall"])
    # no symmetry: mirrored or shifted slices differ
    assert np.mean(mid != mid[:, ::-1]) > 0.05
    assert np.mean(at(-0.015) != at(0.015)) > 0.05


def test_cli_writes_volume(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SONOSERVO_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "p.nrrd"
    rc = main(["phantom", "--out", str(out), "--size", "40x48x24", "--spacing", "0.6,0.6,0.3",
               "--seed", "3", "--labels", str(tmp_path / "l.mha")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "40 x 48 x 24" in text and "0.600 x 0.600 x 0.300 mm" in text
    v = load_volume(out)
    assert v.data.shape == (24, 48, 40)
    assert np.allclose(v.spacing, (0.6e-3, 0.6e-3, 0.3e-3))
    assert v.data.min() >= 0 and v.data.max() <= 255
    ref = generate_phantom(PhantomConfig.default(shape=(40, 48, 24), seed=3))
    assert np.array_equal(v.data, ref.volume.data)
    assert np.array_equal(load_volume(tmp_path / "l.mha").data, ref.labels)
    # second run: from the cache
    rc = main(["phantom", "--out", str(tmp_path / "q.nii.gz"), "--size", "40x48x24", "--seed", "3"])
    assert rc == 0 and "from cache" in capsys.readouterr().out


@pytest.mark.parametrize("argv, word", [
    (["--size", "3x4"], "--size"),
    (["--spacing", "0.6,0.6"], "--spacing"),
    (["--psf", "1,-2,3"], "--psf"),
])
def test_cli_rejects_bad_options(tmp_path, capsys, argv, word):
    rc = main(["phantom", "--out", str(tmp_path / "p.nrrd"), "--no-cache", *argv])
    assert rc == 2
    assert word in capsys.readouterr().err


def test_cli_rejects_bad_suffix(tmp_path, capsys):
    assert main(["phantom", "--out", str(tmp_path / "p.txt"), "--size", "small"]) == 2
    assert "unsupported file type" in capsys.readouterr().err


def test_cli_help_documents_units(capsys):
    with pytest.raises(SystemExit):
        main(["phantom", "--help"])
    text = capsys.readouterr().out
    assert "mm" in text and "MHz" in text and "dB" in text


# ---------------------------------------------------------------------------------------
# cache
# ---------------------------------------------------------------------------------------
def test_default_phantom_is_cached(tmp_path, monkeypatch, small_kidney):
    monkeypatch.setenv("SONOSERVO_CACHE", str(tmp_path))
    v1 = default_phantom("small", seed=0)
    assert np.array_equal(v1.data, small_kidney.volume.data)    # deterministic across calls
    files = list(tmp_path.iterdir())
    assert [f.suffix for f in files] == [".npz"]                # no temporary left behind

    def boom(*a, **k):
        raise AssertionError("generated again instead of loading the cache")

    monkeypatch.setattr(ph, "generate_phantom", boom)
    v2 = default_phantom("small", seed=0)
    assert np.array_equal(v2.data, v1.data)
    assert np.allclose(v2.spacing, v1.spacing) and np.allclose(v2.origin, v1.origin)
    # the same name whether generated or read back (result.json and messages name it, not the cache file)
    assert v2.source == v1.source == "phantom:kidney:96x96x64:seed=0"
    with pytest.raises(ValueError, match="size"):
        default_phantom("huge")


def test_corrupt_cache_is_regenerated(tmp_path, monkeypatch):
    monkeypatch.setenv("SONOSERVO_CACHE", str(tmp_path))
    cfg = uniform(shape=(16, 16, 8))
    ph.cache_path(cfg).parent.mkdir(parents=True, exist_ok=True)
    ph.cache_path(cfg).write_bytes(b"not a zip file")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        v = cached_phantom(cfg)
    assert v.data.shape == (8, 16, 16)
    assert np.array_equal(cached_phantom(cfg).data, v.data)
