"""Tests of the image pre-filter and the 3-D gradient estimators (docs/MODEL.md §4, §6).

Synthetic fields with analytic gradients are sampled exactly at the probe-frame
positions of the frames (``Frames.points()``), so the only errors are the estimators'.
"""

import numpy as np
import pytest
from scipy import ndimage

from sonoservo import features as ft
from sonoservo.features.prefilter import _gauss_weights
from sonoservo.servo.schedule import CoarseToFine
from sonoservo.imaging.probes import MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.se3 import exp_twist
from sonoservo.imaging.volume import Volume

TWO_PI = 2.0 * np.pi


# ---------------------------------------------------------------------------------
# analytic fields
# ---------------------------------------------------------------------------------
class Linear:
    """f = 100 + g·P (grey levels, P in m)."""

    g = np.array([3.0e4, -2.0e4, 1.5e4])

    def __call__(self, P):
        return (100.0 + P @ self.g).astype(np.float32)

    def grad(self, P):
        return np.broadcast_to(self.g, P.shape)


class Sines:
    """Sum of three oblique sinusoids with wavelengths about L = (Lx, Ly, Lz) (m)."""

    def __init__(self, L):
        k = TWO_PI / np.asarray(L, float)
        self.k = np.array([[k[0], 0.3 * k[1], 0.2 * k[2]],
                           [-0.4 * k[0], k[1], 0.5 * k[2]],
                           [0.3 * k[0], -0.2 * k[1], k[2]]])
        self.a = np.array([40.0, 35.0, 45.0])
        self.ph = np.array([0.3, 1.1, -0.7])

    def __call__(self, P):
        return (120.0 + np.sin(P @ self.k.T + self.ph) @ self.a).astype(np.float32)

    def grad(self, P):
        return (np.cos(P @ self.k.T + self.ph) * self.a) @ self.k


class LinearInZ:
    """f = A(x, y) + z·B(x, y): curved in-plane, linear along z; gz = B (no rotation)."""

    def __init__(self, b_amp=0.0, b_len=80e-3):
        self.b_amp, self.b_len = b_amp, b_len

    def _AB(self, P):
        x, y = P[..., 0], P[..., 1]
        A = (120 + 40 * np.sin(TWO_PI * x / 25e-3 + 0.3) * np.cos(TWO_PI * y / 30e-3 - 0.2)
             + 30 * np.sin(TWO_PI * (x + y) / 40e-3))
        B = 1.5e4 * (1 + self.b_amp * np.sin(TWO_PI * (x / self.b_len + y / (1.4 * self.b_len)) - 0.5))
        return A, B

    def __call__(self, P):
        A, B = self._AB(P)
        return (A + P[..., 2] * B).astype(np.float32)

    def grad(self, P, h=1e-6):
        g = np.empty(P.shape)
        for i in range(3):
            e = np.zeros(3)
            e[i] = h
            A1, B1 = self._AB(P + e)
            A0, B0 = self._AB(P - e)
            g[..., i] = (A1 + (P[..., 2] + e[2]) * B1 - A0 - (P[..., 2] - e[2]) * B0) / (2 * h)
        return g


def relrms(est, true):
    return float(np.sqrt(np.mean((est - true) ** 2) / np.mean(true ** 2)))


def errors(g, gt):
    return [relrms(g[i], gt[..., i]) for i in range(3)]


def parallel_stack(field, probe, dz, n):
    m = n // 2
    fr = probe.frames(margin=m, z_offsets=dz * np.arange(-m, m + 1))
    P = fr.points()
    return field(P), field.grad(P[m, m:-m, m:-m])


def tilted_stack(field, n, inplane=None, **kw):
    mp = MotorizedProbe(n_frames=n, **kw)
    m = (n if inplane is None else inplane) // 2
    fr = mp.frames(margin=m)
    P = fr.points()
    rho = mp.rho(fr.v_lo + np.arange(fr.nv))
    return mp, field(P), rho, field.grad(P[n // 2, m:-m, m:-m])


# ---------------------------------------------------------------------------------
# derivative filters
# ---------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [3, 5])
def test_parallel_exact_on_linear_field(n):
    p = Probe2D()
    im, gt = parallel_stack(Linear(), p, 0.3e-3, n)
    g = ft.sobel_parallel(im, p.pixel_size, 0.3e-3)
    assert g[0].shape == (150, 100)
    for i in range(3):
        np.testing.assert_allclose(g[i], gt[..., i], rtol=1e-4)


@pytest.mark.parametrize("n,tol", [(3, 0.015), (5, 0.03)])
def test_parallel_smooth_field(n, tol):
    p = Probe2D(pixel_size=(0.6e-3, 0.5e-3))
    im, gt = parallel_stack(Sines([20e-3] * 3), p, 0.3e-3, n)
    err = errors(ft.sobel_parallel(im, p.pixel_size, 0.3e-3), gt)
    assert max(err) < tol, err


def test_parallel_identical_images_is_2d_sobel_and_out():
    rng = np.random.default_rng(1)
    img = rng.normal(100, 20, (40, 30)).astype(np.float32)
    ps = (0.6e-3, 0.4e-3)
    out = tuple(np.full((38, 28), np.nan, np.float32) for _ in range(3))
    g = ft.sobel_parallel(np.stack([img] * 3), ps, 0.3e-3, out=out)
    assert all(a is b for a, b in zip(g, out))
    gx, gy = ft.sobel_2d(img, ps)
    np.testing.assert_allclose(g[0], gx, rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(g[1], gy, rtol=1e-5, atol=1e-2)
    np.testing.assert_allclose(g[2], 0.0, atol=1e-2)
    # independent reference: scipy's Sobel kernel ([1 2 1] ⊗ [-1 0 1]) / (8 s)
    ref_x = ndimage.sobel(img.astype(float), axis=1)[1:-1, 1:-1] / (8 * ps[0])
    ref_y = ndimage.sobel(img.astype(float), axis=0)[1:-1, 1:-1] / (8 * ps[1])
    np.testing.assert_allclose(gx, ref_x, rtol=1e-4, atol=1.0)
    np.testing.assert_allclose(gy, ref_y, rtol=1e-4, atol=1.0)


@pytest.mark.parametrize("n", [3, 5])
def test_tilted_linear_field(n):
    mp, im, rho, gt = tilted_stack(Linear(), n)
    g = ft.sobel_tilted(im, mp.pixel_size, rho, mp.alpha, weighted=True)
    for i in range(3):
        np.testing.assert_allclose(g[i], gt[..., i], rtol=1e-4)
    # the non-weighted filters divide by k·h, h = d(centre row), instead of ρ(v)·tan(kα)
    gn = ft.sobel_tilted(im, mp.pixel_size, rho, mp.alpha, weighted=False)
    m = n // 2
    r = rho[m:-m]
    rc = 0.5 * (rho[(rho.size - 1) // 2] + rho[rho.size // 2])
    scale = r / rc
    if n == 5:  # mean of the ±α and ±2α differences
        scale = 0.5 * scale * (1 + np.tan(2 * mp.alpha) / (2 * np.tan(mp.alpha)))
    np.testing.assert_allclose(gn[2], gt[..., 2] * scale[:, None], rtol=1e-4)
    np.testing.assert_allclose(gn[0], g[0])
    step = rc * np.tan(mp.alpha)
    gs = ft.sobel_tilted(im, mp.pixel_size, rho, mp.alpha, weighted=False, step=step)
    np.testing.assert_allclose(gs[2], gn[2], rtol=1e-6)


@pytest.mark.parametrize("n,tol_w,tol_xy", [(3, 0.025, 0.02), (5, 0.05, 0.035)])
def test_tilted_weighted_beats_non_weighted(n, tol_w, tol_xy):
    # elevation steps are large (ρ·tan α ≈ 2.8 mm at the centre row), so a field slow
    # along z; measured: gz 1.7 % (3 frames) / 4.1 % (5) weighted vs 21 % / 20 % not
    mp, im, rho, gt = tilted_stack(Sines([20e-3, 20e-3, 60e-3]), n)
    ew = errors(ft.sobel_tilted(im, mp.pixel_size, rho, mp.alpha, weighted=True), gt)
    en = errors(ft.sobel_tilted(im, mp.pixel_size, rho, mp.alpha, weighted=False), gt)
    assert ew[2] < tol_w, ew
    assert max(ew[:2]) < tol_xy, ew
    assert en[2] > 0.15, en
    assert en[2] > 4 * ew[2]


def test_tilted_5_frames_3_inplane_taps_and_offset_roi():
    mp, im, rho, gt = tilted_stack(Sines([20e-3, 20e-3, 60e-3]), 5, inplane=3, roi_offset=(0, 20))
    g = ft.sobel_tilted(im, mp.pixel_size, rho, mp.alpha, inplane=3)
    assert g[0].shape == (150, 100)
    assert max(errors(g, gt)) < 0.05


def test_tilted_rejects_bad_rho():
    mp, im, rho, _ = tilted_stack(Linear(), 3)
    with pytest.raises(ValueError, match="rho"):
        ft.sobel_tilted(im, mp.pixel_size, rho[:-1], mp.alpha)
    with pytest.raises(ValueError, match="rho"):
        ft.sobel_tilted(im, mp.pixel_size, rho * 2, mp.alpha)
    with pytest.raises(ValueError, match="rho"):
        ft.sobel_tilted(im, mp.pixel_size, rho - 1.0, mp.alpha)
    with pytest.raises(ValueError, match="alpha"):
        ft.sobel_tilted(im, mp.pixel_size, rho, -0.1)
    with pytest.raises(ValueError, match="step"):
        ft.sobel_tilted(im, mp.pixel_size, rho, mp.alpha, weighted=True, step=1e-3)


def test_filters_reject_bad_input():
    im = np.zeros((4, 10, 10), np.float32)
    with pytest.raises(ValueError, match="images"):
        ft.sobel_parallel(im, (1e-3, 1e-3), 1e-3)
    with pytest.raises(ValueError, match="pixel_size"):
        ft.sobel_parallel(im[:3], (1e-3, -1e-3), 1e-3)
    with pytest.raises(ValueError, match="dz"):
        ft.sobel_parallel(im[:3], (1e-3, 1e-3), 0.0)
    with pytest.raises(ValueError, match="inplane"):
        ft.sobel_parallel(im[:3], (1e-3, 1e-3), 1e-3, inplane=4)
    with pytest.raises(ValueError, match="out"):
        ft.sobel_parallel(im[:3], (1e-3, 1e-3), 1e-3, out=(np.zeros((9, 9), np.float32),) * 3)
    with pytest.raises(ValueError, match="voxel_size"):
        ft.sobel_3d(im, (1e-3, 1e-3))
    assert ft.sobel_margin(3) == 1 and ft.sobel_margin(5) == 2


def test_sobel_3d():
    mx = MatrixProbe(voxel_size=(0.6e-3, 0.5e-3, 0.4e-3))
    fr = mx.frames(margin=1)
    P = fr.points()
    g = ft.sobel_3d(Linear()(P), mx.voxel_size)
    assert g[0].shape == (41, 60, 80)
    for i in range(3):
        np.testing.assert_allclose(g[i], Linear.g[i], rtol=1e-4)
    f = Sines([20e-3] * 3)
    err = errors(ft.sobel_3d(f(P), mx.voxel_size), f.grad(P[1:-1, 1:-1, 1:-1]))
    assert max(err) < 0.015, err


# ---------------------------------------------------------------------------------
# on-line estimation
# ---------------------------------------------------------------------------------
class Scene:
    """A 2-D probe moving in an analytic field: ROI+1 images and the true gz."""

    def __init__(self, field, probe=None, margin=1):
        self.f = field
        self.p = probe or Probe2D()
        self.m = margin
        self.P = self.p.frames(margin=margin).points()[0]
        self.T = np.eye(4)

    def image(self):
        return self.f(self.P @ self.T[:3, :3].T + self.T[:3, 3])

    def gz(self):
        m = self.m
        Pin = self.P[m:-m, m:-m]
        return self.f.grad(Pin @ self.T[:3, :3].T + self.T[:3, 3]) @ self.T[:3, 2]

    def move(self, twist_dt):
        Tk = exp_twist(twist_dt)
        self.T = self.T @ Tk
        return Tk


def mixed_motion(k, step, rot=1.0):
    """A varied displacement (m, rad) with in- and out-of-plane parts, ~step per axis."""
    ph = TWO_PI * k / 17
    d = np.array([np.sin(ph), -0.8 * np.cos(ph), 0.9 * np.cos(1.3 * ph),
                  0.4 * rot * np.sin(ph), -0.3 * rot * np.cos(ph), 0.5 * rot])
    d[:3] *= step
    d[3:] *= np.pi / 180
    return d


def run_online(scene, est, n_iter, step=0.8e-3, rot=1.0, dt=0.04):
    est.update(scene.image())
    errs = []
    for k in range(n_iter):
        tw = ft.init_motion_twist(k, speed=step / dt)
        d = tw * dt if tw is not None else mixed_motion(k, step, rot)
        Tk = scene.move(d)
        gz = est.update(scene.image(), Tk)[2]
        errs.append(relrms(gz, scene.gz()))
    return np.array(errs)


def test_online_exact_during_elevation_init():
    scene = Scene(LinearInZ(b_amp=0.6, b_len=35e-3))
    est = ft.OnlineGradientEstimator.from_probe(scene.p, reference="previous")
    errs = run_online(scene, est, 5)
    assert np.all(errs < 2e-3), errs
    assert est.updated.all()
    # the in-plane components are the Sobel of the last image
    gx, gy = ft.sobel_2d(scene.image(), scene.p.pixel_size)
    np.testing.assert_allclose(est.gx, gx, rtol=1e-6, atol=1e-2)
    np.testing.assert_allclose(est.gy, gy, rtol=1e-6, atol=1e-2)


def test_online_mean_in_plane_gradient_beats_papers_choice():
    # uniform gz, curved in-plane field, translations only: the error comes from the
    # in-plane prediction; trapezoidal (mean) 0.45 % vs gradient at k+1 4.1 % (measured)
    errs = {}
    for mode in ("mean", "current"):
        scene = Scene(LinearInZ(b_amp=0.0))
        est = ft.OnlineGradientEstimator.from_probe(scene.p, reference="previous", in_plane=mode)
        errs[mode] = run_online(scene, est, 30, rot=0.0)[5:]
    assert errs["mean"].max() < 0.015, errs["mean"]
    assert errs["current"].mean() > 3 * errs["mean"].mean()
    assert errs["current"].max() < 0.1


@pytest.mark.parametrize("field,tol_mean,tol_max", [
    (LinearInZ(b_amp=0.4, b_len=80e-3), 0.05, 0.08),   # measured 3.2 %, 5.2 %
    (Sines([60e-3] * 3), 0.10, 0.15),                   # measured 7.4 %, 11 %
])
def test_online_converges_with_mixed_motion(field, tol_mean, tol_max):
    scene = Scene(field)
    est = ft.OnlineGradientEstimator.from_probe(scene.p, reference="previous", n_ls=3, beta=0.9)
    errs = run_online(scene, est, 40)
    assert errs[5:].mean() < tol_mean, errs
    assert errs[-10:].max() < tol_max, errs
    # without estimation (gz = 0) the error would be 100 %
    assert relrms(np.zeros_like(est.gz), scene.gz()) == pytest.approx(1.0)


def test_online_keeps_gz_without_out_of_plane_motion():
    scene = Scene(LinearInZ(b_amp=0.4))
    est = ft.OnlineGradientEstimator.from_probe(scene.p, reference="previous", n_ls=3)
    run_online(scene, est, 8)
    # pure in-plane motions: F = z' = 0; R drops below ε once the ring holds no
    # out-of-plane sample (after n_ls updates), then gz is frozen exactly
    for k in range(6):
        before = est.gz.copy()
        Tk = scene.move(np.array([0.7e-3, -0.4e-3, 0.0, 0.0, 0.0, np.deg2rad(0.6)]))
        est.update(scene.image(), Tk)
        if k >= 3:
            np.testing.assert_array_equal(est.gz, before)
            assert not est.updated.any()
    # an elevation step below d0 (0.6 mm): R = (1 + β + β²)·(0.1 mm)² < d0², kept too
    frozen = est.gz.copy()
    for _ in range(5):
        Tk = scene.move(np.array([0, 0, 0.1e-3, 0, 0, 0]))
        est.update(scene.image(), Tk)
    np.testing.assert_array_equal(est.gz, frozen)
    # a step above d0 updates every pixel
    Tk = scene.move(np.array([0, 0, 0.8e-3, 0, 0, 0]))
    est.update(scene.image(), Tk)
    assert est.updated.all()
    assert relrms(est.gz, scene.gz()) < 0.05


def test_online_reset_and_validation():
    scene = Scene(LinearInZ())
    est = ft.OnlineGradientEstimator.from_probe(scene.p, reference="previous", gz0=5.0)
    assert np.all(est.gz == 5.0)
    run_online(scene, est, 3)
    assert not np.allclose(est.gz, 5.0)
    est.reset()
    assert np.all(est.gz == 5.0) and est.n_images == 0
    est.update(scene.image())  # first image: nothing to estimate from
    assert np.all(est.gz == 5.0)
    with pytest.raises(ValueError, match="T_k_k1"):
        est.update(scene.image())
    with pytest.raises(ValueError, match="image"):
        est.update(scene.image()[1:], np.eye(4))
    x, y = scene.p.roi_xy()
    with pytest.raises(ValueError, match="beta"):
        ft.OnlineGradientEstimator(x, y, scene.p.pixel_size, beta=1.5)
    with pytest.raises(ValueError, match="n_ls"):
        ft.OnlineGradientEstimator(x, y, scene.p.pixel_size, n_ls=0)
    with pytest.raises(ValueError, match="eps or d0"):
        ft.OnlineGradientEstimator(x, y, scene.p.pixel_size, eps=1e-7, d0=1e-3)
    assert ft.OnlineGradientEstimator(x, y, (0.5e-3, 0.7e-3)).eps == pytest.approx(0.6e-3 ** 2)


def test_init_motion_twist():
    for k in range(5):
        np.testing.assert_array_equal(ft.init_motion_twist(k, speed=0.02), [0, 0, 0.02, 0, 0, 0])
    assert ft.init_motion_twist(5) is None
    assert ft.init_motion_twist(0, n_init=0) is None
    with pytest.raises(ValueError, match="k"):
        ft.init_motion_twist(-1)


# ---------------------------------------------------------------------------------
# pre-filter
# ---------------------------------------------------------------------------------
def test_prefilter_sigma_zero_is_identity():
    im = np.random.default_rng(0).random((3, 20, 30), dtype=np.float32)
    assert ft.gaussian_prefilter_images(im, (0.6e-3, 0.6e-3), 0.0) is im
    vol = Volume(np.random.default_rng(0).random((6, 7, 8), dtype=np.float32), (1e-3, 1e-3, 1e-3))
    assert ft.gaussian_prefilter_volume(vol, 0.0) is vol
    assert ft.margin_for(0.0, (0.6e-3, 0.6e-3), 1) == 1


def test_prefilter_matches_scipy_and_reduces_variance():
    rng = np.random.default_rng(2)
    im = rng.normal(100, 30, (3, 120, 90)).astype(np.float32)
    ps, sigma = (0.6e-3, 0.4e-3), 1e-3
    out = np.empty_like(im)
    f = ft.gaussian_prefilter_images(im, ps, sigma, out=out)
    assert f is out
    ref = ndimage.gaussian_filter(im.astype(float), (0, sigma / ps[1], sigma / ps[0]),
                                  mode="nearest", truncate=ft.TRUNCATE)
    np.testing.assert_allclose(f, ref, atol=1e-3)
    f2 = ft.gaussian_prefilter_images(im[1], ps, sigma)  # a single 2-D frame
    np.testing.assert_allclose(f2, f[1], atol=1e-4)
    # white noise: variance × Σw_v² Σw_u² (about 1/(4π σu σv) in pixels²)
    wv = _gauss_weights(sigma / ps[1], ft.TRUNCATE).astype(float)
    wu = _gauss_weights(sigma / ps[0], ft.TRUNCATE).astype(float)
    inner = (slice(None), slice(10, -10), slice(10, -10))
    ratio = f[inner].var() / im[inner].var()
    assert ratio == pytest.approx((wv ** 2).sum() * (wu ** 2).sum(), rel=0.15)
    assert ratio < 0.05


def test_prefilter_margin_suffices():
    rng = np.random.default_rng(3)
    ps, sigma = (0.6e-3, 0.5e-3), 1.2e-3
    big = ndimage.gaussian_filter(rng.normal(100, 30, (3, 200, 160)), 1.0).astype(np.float32)
    m = ft.margin_for(sigma, ps, filter_margin=1)
    assert m == int(3 * sigma / 0.5e-3 + 0.5) + 1
    v0, u0, nv, nu = 60, 40, 50, 40  # ROI rows/cols
    fb = ft.gaussian_prefilter_images(big, ps, sigma)
    gb = ft.sobel_parallel(fb[:, v0 - 1:v0 + nv + 1, u0 - 1:u0 + nu + 1], ps, 0.3e-3)
    win = big[:, v0 - m:v0 + nv + m, u0 - m:u0 + nu + m]
    fw = ft.gaussian_prefilter_images(win, ps, sigma)
    k = m - 1
    gw = ft.sobel_parallel(fw[:, k:fw.shape[1] - k, k:fw.shape[2] - k], ps, 0.3e-3)
    for a, b in zip(gb, gw):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-2)
    # one pixel less of margin is visibly wrong on the border
    win = big[:, v0 - m + 1:v0 + nv + m - 1, u0 - m + 1:u0 + nu + m - 1]
    fw = ft.gaussian_prefilter_images(win, ps, sigma)
    k = m - 2
    gw = ft.sobel_parallel(fw[:, k:fw.shape[1] - k, k:fw.shape[2] - k], ps, 0.3e-3)
    assert np.abs(gw[0] - gb[0]).max() > 1.0


def test_prefilter_volume_is_metric_and_anisotropic():
    sp = np.array([0.6e-3, 0.5e-3, 0.3e-3])  # x, y, z
    data = np.zeros((61, 41, 31), np.float32)  # [k, j, i]
    data[30, 20, 15] = 1000.0
    vol = Volume(data, sp, origin=(1e-3, 2e-3, 3e-3), source="impulse")
    sigma = 1.0e-3
    out = ft.gaussian_prefilter_volume(vol, sigma)
    assert out is not vol and out.data.dtype == np.float32
    np.testing.assert_array_equal(out.spacing, vol.spacing)
    np.testing.assert_array_equal(out.origin, vol.origin)
    assert out.source == "impulse"
    w = out.data.astype(float)
    assert w.sum() == pytest.approx(1000.0, rel=1e-4)
    k, j, i = np.meshgrid(np.arange(61) - 30, np.arange(41) - 20, np.arange(31) - 15, indexing="ij")
    # second moment in metres along each axis ≈ σ² (× 0.973 for the 3σ truncation)
    for idx, s in ((i, sp[0]), (j, sp[1]), (k, sp[2])):
        var = (w * (idx * s) ** 2).sum() / w.sum()
        assert var == pytest.approx(0.973 * sigma ** 2, rel=0.05)
    with pytest.raises(ValueError, match="sigma"):
        ft.gaussian_prefilter_volume(vol, -1e-3)


def test_a_large_volume_sigma_is_filtered_recursively_within_a_tenth_of_a_grey_level():
    """σ ≥ RECURSIVE_MIN_VOXELS voxels on every axis: SimpleITK's recursive Gaussian, whose
    cost does not grow with σ, against scipy's 3σ-truncated kernel (and an impulse's spread)."""
    rng = np.random.default_rng(3)
    data = ndimage.gaussian_filter(rng.normal(100, 40, (70, 60, 50)), 1.0).astype(np.float32)
    vol = Volume(data, (0.5e-3, 0.5e-3, 0.5e-3), source="rec")
    sigma = 11e-3                                     # 22 voxels on every axis
    assert sigma / 0.5e-3 >= ft.RECURSIVE_MIN_VOXELS
    out = ft.gaussian_prefilter_volume(vol, sigma)
    sd = sigma / 0.5e-3
    ref = ndimage.gaussian_filter(data, sd, mode="nearest", truncate=ft.TRUNCATE)
    assert out.data.dtype == np.float32 and out.data.shape == data.shape and out.source == "rec"
    np.testing.assert_allclose(out.data, ref, atol=0.3)
    assert np.abs(out.data - ref).mean() < 0.1
    imp = np.zeros((121, 121, 121), np.float32)
    imp[60, 60, 60] = 1e6
    w = ft.gaussian_prefilter_volume(Volume(imp, (1e-3,) * 3), 20e-3).data.astype(float)
    assert w.sum() == pytest.approx(1e6, rel=1e-3)    # borders 3σ away: nothing lost
    x = np.arange(121) - 60
    var = (w.sum(axis=(0, 1)) * x ** 2).sum() / w.sum()
    assert var == pytest.approx(20.0 ** 2, rel=0.03)  # the untruncated Gaussian's σ² (voxels²)


def test_coarse_to_fine():
    c2f = CoarseToFine((2e-3, 1e-3, 0.0), patience=3, min_rel_decrease=0.05)
    assert c2f.sigma == 2e-3 and not c2f.at_finest
    changed = [c2f.update(e) for e in (10.0, 9.0, 8.0, 7.9, 7.8, 7.7)]
    assert changed == [False, False, False, False, False, True]
    assert c2f.sigma == 1e-3
    # after a switch the best error is forgotten: a larger error still counts as progress
    assert [c2f.update(e) for e in (12.0, 11.0, 11.0, 11.0, 11.0)] == [False] * 4 + [True]
    assert c2f.sigma == 0.0 and c2f.at_finest
    assert not any(c2f.update(5.0) for _ in range(10))  # stays at the finest σ
    c2f.reset()
    assert c2f.sigma == 2e-3
    with pytest.raises(ValueError, match="non-increasing"):
        CoarseToFine((1e-3, 2e-3))
    with pytest.raises(ValueError, match="patience"):
        CoarseToFine((1e-3,), patience=0)
    with pytest.raises(ValueError, match="visual_error"):
        c2f.update(float("nan"))


def test_online_keyframe_learns_from_small_steps():
    # 0.1 mm elevation steps (servo-like): the paper-literal estimator never updates
    # (R < ε = d0²), the keyframe one accumulates motion and recovers gz
    scene = Scene(LinearInZ(b_amp=0.4, b_len=80e-3), margin=ft.online_margin("keyframe"))
    lit = ft.OnlineGradientEstimator.from_probe(scene.p, reference="previous")
    key = ft.OnlineGradientEstimator.from_probe(scene.p, reference="keyframe")
    m = key.margin
    img = scene.image()
    lit.update(img[m - 1:-(m - 1), m - 1:-(m - 1)])
    key.update(img)
    for _ in range(30):
        Tk = scene.move(np.array([0.02e-3, -0.01e-3, 0.1e-3, 0, 0, np.deg2rad(0.02)]))
        img = scene.image()
        lit.update(img[m - 1:-(m - 1), m - 1:-(m - 1)], Tk)
        key.update(img, Tk)
    assert np.all(lit.gz == 0.0)
    assert key.n_samples >= 3
    assert relrms(key.gz, scene.gz()) < 0.05
    # its in-plane gradient is the Sobel of the current image
    gx, gy = ft.sobel_2d(img[m - 1:-(m - 1), m - 1:-(m - 1)], scene.p.pixel_size)
    np.testing.assert_allclose(key.gx, gx, rtol=1e-6, atol=1e-2)


def test_online_keyframe_curved_field_with_in_plane_motion():
    # curved field, mixed motion with in-plane steps comparable to the elevation ones:
    # the warped keyframe difference keeps the estimate accurate
    scene = Scene(Sines([25e-3] * 3), margin=ft.online_margin("keyframe"))
    est = ft.OnlineGradientEstimator.from_probe(scene.p, reference="keyframe")
    est.update(scene.image())
    errs = []
    for k in range(60):
        Tk = scene.move(mixed_motion(k, 0.3e-3, 0.5))
        est.update(scene.image(), Tk)
        errs.append(relrms(est.gz, scene.gz()))
    assert est.n_samples >= 5
    assert np.mean(errs[-20:]) < 0.3, errs  # measured 0.21 (lag of the samples, 25 mm field)


def test_online_keyframe_refreshes_on_in_plane_motion():
    scene = Scene(LinearInZ(b_amp=0.4), margin=ft.online_margin("keyframe"))
    est = ft.OnlineGradientEstimator.from_probe(scene.p, reference="keyframe", gz0=7.0)
    est.update(scene.image())
    for _ in range(10):
        Tk = scene.move(np.array([0.5e-3, 0.0, 0.0, 0, 0, 0]))
        est.update(scene.image(), Tk)
    assert np.all(est.gz == 7.0) and est.n_samples == 0  # no out-of-plane motion, gz kept
    # the keyframe was refreshed: the accumulated in-plane motion stays below the limit
    assert est._max_inplane(est._M_acc) <= est.max_inplane_px * min(scene.p.pixel_size)


def test_sensor_unweighted_step_is_the_constant_of_the_non_weighted_filters():
    from sonoservo.imaging.phantom import default_phantom
    from sonoservo.imaging.probes import MotorizedProbe
    from sonoservo.features.sensor import FeatureConfig, Sensor

    mp = MotorizedProbe(width=60, height=60, roi_size=(30, 40), n_frames=3)
    T = np.eye(4)
    small_phantom = default_phantom(size="small", seed=0)
    g0 = Sensor(small_phantom, mp, FeatureConfig(gradient="unweighted", smoothing=(2e-3,))).observe(T)
    h = 2.5e-3
    g1 = Sensor(small_phantom, mp, FeatureConfig(gradient="unweighted", smoothing=(2e-3,),
                                                 unweighted_step=h)).observe(T)
    rc = mp.rho(mp.roi.v + (mp.roi.height - 1) / 2.0)   # the default: the ROI's centre row
    np.testing.assert_allclose(g1.gz, g0.gz * (rc * np.tan(mp.alpha) / h), rtol=2e-3, atol=1e-2)
    np.testing.assert_array_equal(g1.gx, g0.gx)
    with pytest.raises(ValueError, match="unweighted_step"):
        FeatureConfig(unweighted_step=0.0)


def test_coarse_to_fine_advance_stops_at_the_finest():
    c2f = CoarseToFine((8e-3, 4e-3), patience=2)
    assert c2f.advance() and c2f.sigma == 4e-3 and c2f.at_finest
    assert not c2f.advance() and c2f.sigma == 4e-3
    for _ in range(5):      # a stalled error at the finest σ never moves past the end
        assert not c2f.update(1.0)
    assert c2f.index == 1
