"""Virtual-probe rendering (render.py): exactness, agreement with scipy and with an
independent reference, pose conventions, outside handling, buffers, errors; and the
``sonoservo bench`` smoke test."""

from __future__ import annotations

import itertools
import json

import numba
import numpy as np
import pytest
from scipy import ndimage

from sonoservo import se3
from sonoservo.imaging.probes import Frames, MatrixProbe, MotorizedProbe, Probe2D
from sonoservo.imaging.render import (
    EDGE_TOL,
    INTERPOLATIONS,
    Rendered,
    bspline_coefficients,
    frames_to_index,
    render_frames,
)
from sonoservo.imaging.volume import Volume

SPACING = (0.6e-3, 0.6e-3, 0.3e-3)


# --------------------------------------------------------------------------------------
# an independent reference: the kernels written from their definitions, in numpy
# --------------------------------------------------------------------------------------

def _keys(s, a=-0.5):
    s = np.abs(s)
    return np.where(s <= 1, (a + 2) * s**3 - (a + 3) * s**2 + 1,
                    np.where(s < 2, a * s**3 - 5 * a * s**2 + 8 * a * s - 4 * a, 0.0))


def _bspline3(s):
    s = np.abs(s)
    return np.where(s < 1, 2 / 3 - s**2 + s**3 / 2, np.where(s < 2, (2 - s) ** 3 / 6, 0.0))


def reference_sample(data, idx, interpolation="catmull-rom"):
    """Cubic sampling at continuous indices idx (N, 3) = (i, j, k): edge-clamped taps,
    points off the grid (by more than EDGE_TOL) read 0. Returns (values, inside)."""
    kern = _keys if interpolation == "catmull-rom" else _bspline3
    data = np.asarray(data, float)
    n = np.array(data.shape[::-1])                       # (nx, ny, nz)
    inside = np.all((idx >= -EDGE_TOL) & (idx <= n - 1 + EDGE_TOL), axis=1)
    c = np.clip(idx, 0, n - 1)
    base = np.minimum(np.floor(c).astype(int), n - 2)
    val = np.zeros(len(idx))
    for a, b, g in itertools.product(range(4), repeat=3):
        off = np.array([a, b, g]) - 1
        tap = base + off
        w = np.prod(kern(c - tap), axis=1)
        t = np.clip(tap, 0, n - 1)
        val += w * data[t[:, 2], t[:, 1], t[:, 0]]
    val[~inside] = 0.0
    return val, inside


def volume_points(T, frames):
    """Frames.points() (F, nv, nu, 3) mapped into the volume frame (m)."""
    p = frames.points()
    return p @ T[:3, :3].T + T[:3, 3]


def random_frames(rng, F, nv, nu, center_idx, spacing, spread):
    """Random affine frames around a volume point (spread in m), in the probe frame."""
    origin = rng.normal(0, spread, (F, 3))
    du = rng.normal(0, 1, (F, 3)) * np.asarray(spacing) * rng.uniform(0.3, 1.5)
    dv = rng.normal(0, 1, (F, 3)) * np.asarray(spacing) * rng.uniform(0.3, 1.5)
    return Frames(origin, du, dv, nu, nv)


# --------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_random():
    """A rough random volume of odd sizes (x, y, z) = (23, 19, 17)."""
    rng = np.random.default_rng(1)
    return Volume((rng.random((17, 19, 23)) * 255).astype(np.float32), SPACING)


@pytest.fixture(scope="module")
def smooth():
    """A smooth random volume 48 × 44 × 60 (x, y, z), 0–255."""
    rng = np.random.default_rng(7)
    d = ndimage.gaussian_filter(rng.standard_normal((60, 44, 48)), (5, 3, 3))
    d = (d - d.min()) / (d.max() - d.min()) * 255.0
    return Volume(d.astype(np.float32), SPACING)


# a quadratic of the volume-frame point p (m): f = c + g·p + pᵀ H p / 2
_QC = 80.0
_QG = np.array([900.0, -600.0, 1500.0])
_QH = np.array([[4.0e4, 1.0e4, -2.0e4], [1.0e4, -3.0e4, 0.5e4], [-2.0e4, 0.5e4, 6.0e4]])


def quad(p):
    return _QC + p @ _QG + 0.5 * np.einsum("...i,ij,...j->...", p, _QH, p)


def quad_grad(p):
    return _QG + p @ _QH.T


def quad_volume(shape_xyz=(56, 52, 80), spacing=SPACING, M=None):
    """The quadratic sampled on a grid; with M (4×4), the volume holds f(M⁻¹ p)."""
    probe_vol = Volume(np.zeros(shape_xyz[::-1], np.float32), spacing)
    nx, ny, nz = shape_xyz
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    p = probe_vol.point_from_index(np.stack([i, j, k], -1))
    if M is not None:
        Mi = se3.inv(M)
        p = p @ Mi[:3, :3].T + Mi[:3, 3]
    return Volume(quad(p).astype(np.float32), spacing)


@pytest.fixture(scope="module")
def qvol():
    return quad_volume()


POSE = se3.pose_from_mm_deg([1.0, -0.8, 0.5, 5, -4, 10])


def _probe_frames():
    """Frames of the three probe types, small enough to stay in the interior of qvol."""
    p2 = Probe2D(width=40, height=40, pixel_size=(0.5e-3, 0.5e-3), roi_size=(20, 30))
    mot = MotorizedProbe(width=40, height=40, pixel_size=(0.5e-3, 0.5e-3), roi_size=(20, 30),
                         alpha=np.deg2rad(2.0), n_frames=5, motor_offset=0.02)
    mat = MatrixProbe(width=20, height=16, depth=11, voxel_size=(0.5e-3, 0.5e-3, 0.4e-3))
    return {
        "2d parallel": p2.frames(margin=1, z_offsets=[-0.3e-3, 0.0, 0.3e-3]),
        "2d full": p2.frames(full=True),
        "motorized": mot.frames(margin=1),
        "matrix": mat.frames(margin=1),
    }


# --------------------------------------------------------------------------------------
# exactness and agreement
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", list(_probe_frames()))
def test_quadratic_reproduced_exactly_by_every_probe(qvol, name):
    fr = _probe_frames()[name]
    p = volume_points(POSE, fr)
    idx = qvol.index_from_point(p)
    n = np.array(qvol.shape_xyz)
    assert idx.min() > 1.5 and np.all(idx.max(axis=(0, 1, 2)) < n - 2.5)   # interior: no clamping
    r = render_frames(qvol, POSE, fr, gradient=True)
    assert r.images.shape == (fr.n_frames, fr.nv, fr.nu) and r.images.dtype == np.float32
    assert r.outside == 0.0
    np.testing.assert_allclose(r.images, quad(p), rtol=0, atol=2e-3)
    # ∇I in the probe frame = Rᵀ ∇I_volume
    g_probe = quad_grad(p) @ POSE[:3, :3]
    scale = np.abs(g_probe).max()
    np.testing.assert_allclose(r.gradient, g_probe, rtol=0, atol=2e-4 * scale)
    # the value-only kernel gives the same values
    np.testing.assert_allclose(render_frames(qvol, POSE, fr).images, r.images, rtol=0, atol=1e-3)


@pytest.mark.parametrize("interpolation", list(INTERPOLATIONS))
def test_matches_independent_reference_on_random_frames(small_random, interpolation):
    """Random affine frames crossing the border and leaving the grid, rough data."""
    rng = np.random.default_rng(3)
    vol = small_random
    ext = vol.extent
    for trial in range(8):
        F, nv, nu = rng.integers(1, 4), rng.integers(1, 30), rng.integers(1, 40)
        fr = random_frames(rng, F, nv, nu, vol.center_index, vol.spacing, spread=ext.min() / 2)
        T = se3.exp_twist(np.concatenate([rng.normal(0, 2e-3, 3), rng.normal(0, 0.4, 3)]))
        idx = vol.index_from_point(volume_points(T, fr)).reshape(-1, 3)
        want, inside = reference_sample(vol.data, idx, interpolation)
        for gradient in (False, True):
            r = render_frames(vol, T, fr, gradient=gradient, interpolation=interpolation)
            np.testing.assert_allclose(r.images.reshape(-1), want, rtol=0, atol=5e-3,
                                       err_msg=f"trial {trial}, gradient={gradient}")
            assert r.outside == pytest.approx(1.0 - inside.mean(), abs=1e-12)
    # degenerate frames: a single sample, and du = 0 (every column the same point)
    for fr in (Frames(np.array([[1e-3, 2e-3, -1e-3]]), np.zeros((1, 3)), np.zeros((1, 3)), 1, 1),
               Frames(np.array([[0.0, 0.0, 0.0]]), np.zeros((1, 3)), np.array([[0.0, 4e-4, 1e-4]]), 7, 5)):
        idx = vol.index_from_point(volume_points(np.eye(4), fr)).reshape(-1, 3)
        want, _ = reference_sample(vol.data, idx, interpolation)
        r = render_frames(vol, np.eye(4), fr, interpolation=interpolation)
        np.testing.assert_allclose(r.images.reshape(-1), want, rtol=0, atol=5e-3)


def test_bspline_matches_scipy_map_coordinates(smooth):
    coef = bspline_coefficients(smooth)
    fr = Probe2D(width=60, height=70, pixel_size=(0.55e-3, 0.55e-3), roi_size=(30, 30)).frames(
        full=True, z_offsets=[-1e-3, 0.0, 1.3e-3])
    for T in (POSE, se3.pose_from_mm_deg([6.0, -4.0, 3.0, 25, 10, -30])):
        p = volume_points(T, fr)
        idx = smooth.index_from_point(p).reshape(-1, 3)
        inside = smooth.contains(p).reshape(-1)
        ours = render_frames(coef, T, fr, interpolation="bspline").images.reshape(-1)
        # same coefficients, edge-clamped taps: equal everywhere on the grid (border included)
        ref = ndimage.map_coordinates(coef.data.astype(float), idx[:, ::-1].T, order=3, prefilter=False,
                                      mode="nearest")
        np.testing.assert_allclose(ours[inside], ref[inside], rtol=0, atol=1e-3)
        assert np.all(ours[~inside] == 0.0)
        # scipy's own prefilter + order 3 (mirror): equal in the interior (~1e-3 grey levels)
        ref2 = ndimage.map_coordinates(smooth.data.astype(float), idx[:, ::-1].T, order=3, mode="mirror")
        n = np.array(smooth.shape_xyz)
        interior = np.all((idx > 3) & (idx < n - 4), axis=1)
        assert interior.sum() > 1000
        np.testing.assert_allclose(ours[interior], ref2[interior], rtol=0, atol=2e-3)


def test_catmull_rom_close_to_scipy_cubic_on_smooth_volume(smooth):
    """Catmull-Rom and the cubic B-spline interpolant differ by O(h³ f''') on smooth data:
    within 0.5 % of the grey-level range here (measured: about 0.15 %)."""
    fr = Probe2D(width=60, height=70, pixel_size=(0.55e-3, 0.55e-3), roi_size=(30, 30)).frames(full=True)
    p = volume_points(POSE, fr)
    idx = smooth.index_from_point(p).reshape(-1, 3)
    n = np.array(smooth.shape_xyz)
    interior = np.all((idx > 3) & (idx < n - 4), axis=1)
    ours = render_frames(smooth, POSE, fr).images.reshape(-1)
    ref = ndimage.map_coordinates(smooth.data.astype(float), idx[:, ::-1].T, order=3, mode="mirror")
    err = np.abs(ours - ref)[interior]
    assert err.max() < 0.005 * 255
    assert err.mean() < 0.001 * 255


def test_gradient_matches_finite_differences_including_border(smooth):
    """The gradient is that of the rendered interpolant, in the probe frame, also where the
    neighbourhood is clamped at the border (the scalar path)."""
    fr = Probe2D(width=50, height=50, pixel_size=(0.6e-3, 0.6e-3), roi_size=(20, 20)).frames(full=True)
    # shifted so that the image crosses the -x and +z faces of the grid
    T = se3.pose_from_mm_deg([-8.0, 1.0, 7.0, 4, -6, 8])
    for interpolation in INTERPOLATIONS:
        vol = smooth if interpolation == "catmull-rom" else bspline_coefficients(smooth)
        r = render_frames(vol, T, fr, gradient=True, interpolation=interpolation)
        assert 0.0 < r.outside < 0.5
        h = 0.02e-3
        fd = np.empty_like(r.gradient)
        for k in range(3):
            d = np.zeros(6)
            d[k] = h
            ip = render_frames(vol, T @ se3.exp_twist(d), fr, interpolation=interpolation).images
            im = render_frames(vol, T @ se3.exp_twist(-d), fr, interpolation=interpolation).images
            fd[..., k] = (ip.astype(float) - im) / (2 * h)
        idx = vol.index_from_point(volume_points(T, fr))
        n = np.array(vol.shape_xyz)
        safe = np.all((idx > 0.1) & (idx < n - 1.1), axis=-1)           # FD steps stay on the grid
        border = safe & ~np.all((idx > 1.1) & (idx < n - 2.1), axis=-1)  # clamped neighbourhoods
        assert border.sum() > 50
        scale = np.abs(r.gradient[safe]).max()
        np.testing.assert_allclose(r.gradient[safe], fd[safe], rtol=0, atol=0.01 * scale)
        assert np.all(r.gradient[~smooth.contains(volume_points(T, fr))] == 0.0)


# --------------------------------------------------------------------------------------
# pose conventions
# --------------------------------------------------------------------------------------

def test_moving_probe_equals_moving_volume_inversely_integer_shift(smooth):
    """vol2 = vol shifted by s voxels (vol2[i] = vol[i + s]) renders at T what vol renders at
    Tr(s·spacing)·T."""
    s = np.array([3, -2, 5])                                      # (i, j, k) voxels
    data2 = np.roll(smooth.data, shift=tuple(-s[::-1]), axis=(0, 1, 2))
    vol2 = Volume(data2, smooth.spacing)
    fr = Probe2D(width=30, height=30, pixel_size=(0.5e-3, 0.5e-3), roi_size=(16, 20)).frames(
        margin=1, z_offsets=[-0.3e-3, 0.0, 0.3e-3])
    T = se3.pose_from_mm_deg([-1.0, 0.5, -0.8, 6, -3, 12])
    Tr = np.eye(4)
    Tr[:3, 3] = s * smooth.spacing
    a = render_frames(vol2, T, fr, gradient=True)
    b = render_frames(smooth, Tr @ T, fr, gradient=True)
    # the samples stay away from the wrapped faces of vol2
    idx = vol2.index_from_point(volume_points(T, fr))
    n = np.array(vol2.shape_xyz)
    assert np.all(idx + s > 2) and np.all(idx + s < n - 3) and np.all(idx > 2) and np.all(idx < n - 3)
    np.testing.assert_allclose(a.images, b.images, rtol=0, atol=2e-3)
    np.testing.assert_allclose(a.gradient, b.gradient, rtol=0, atol=1e-4 * np.abs(b.gradient).max())
    assert not np.allclose(a.images, render_frames(smooth, T, fr).images, atol=1.0)


def test_moving_probe_equals_moving_volume_inversely_rigid_motion(qvol):
    """vol2(p) = f(M⁻¹ p) rendered at M·T equals vol(p) = f(p) rendered at T (f quadratic,
    so both are exact), for a rotation and translation M; gradients too (probe frame)."""
    M = se3.pose_from_mm_deg([1.5, -1.0, 0.7, 8, 5, -6])
    vol2 = quad_volume(M=M)
    for fr in _probe_frames().values():
        a = render_frames(vol2, M @ POSE, fr, gradient=True)
        b = render_frames(qvol, POSE, fr, gradient=True)
        np.testing.assert_allclose(a.images, b.images, rtol=0, atol=3e-3)
        np.testing.assert_allclose(a.gradient, b.gradient, rtol=0, atol=3e-4 * np.abs(b.gradient).max())


def test_frames_to_index_maps_probe_points_into_voxel_indices(smooth):
    fr = MotorizedProbe(width=20, height=24, roi_size=(10, 10)).frames()
    T = se3.pose_from_mm_deg([3.0, -2.0, 1.0, 20, -10, 35])
    oi, ui, vi = frames_to_index(smooth, T, fr)
    assert oi.shape == ui.shape == vi.shape == (fr.n_frames, 3)
    u = np.arange(fr.nu)[None, None, :, None]
    v = np.arange(fr.nv)[None, :, None, None]
    idx = oi[:, None, None] + u * ui[:, None, None] + v * vi[:, None, None]
    np.testing.assert_allclose(idx, smooth.index_from_point(volume_points(T, fr)), rtol=0, atol=1e-9)


# --------------------------------------------------------------------------------------
# outside, buffers, threads, errors
# --------------------------------------------------------------------------------------

def test_outside_reads_zero_and_outside_fraction():
    """A probe half out of the volume: the outside half reads 0, `outside` is its fraction."""
    vol = Volume(np.full((30, 40, 50), 7.0, np.float32), (1e-3, 1e-3, 1e-3))   # x: ±24.5 mm
    probe = Probe2D(width=40, height=30, pixel_size=(1e-3, 1e-3), roi_size=(10, 10))
    fr = probe.frames(full=True)
    T = np.eye(4)
    T[:3, 3] = [-24.5e-3 - 0.25e-3, 0.0, 0.0]   # image centre 0.25 mm beyond the −x face: 20 columns out
    for gradient in (False, True):
        r = render_frames(vol, T, fr, gradient=gradient)
        inside = vol.contains(volume_points(T, fr))
        assert inside.mean() == pytest.approx(0.5)
        assert r.outside == pytest.approx(0.5)
        assert np.all(r.images[~inside] == 0.0)
        np.testing.assert_allclose(r.images[inside], 7.0, rtol=0, atol=1e-5)
        if gradient:
            assert np.all(r.gradient[~inside] == 0.0)
            np.testing.assert_allclose(r.gradient[inside], 0.0, atol=1e-2)
    # a probe entirely outside
    T[:3, 3] = [1.0, 0.0, 0.0]
    r = render_frames(vol, T, fr)
    assert r.outside == 1.0 and not r.images.any()
    # on the grid's faces exactly (up to rounding): inside (EDGE_TOL), clamped
    fr = Probe2D(width=50, height=40, pixel_size=(1e-3, 1e-3), roi_size=(10, 10)).frames(full=True)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 14.5e-3]     # columns span x = ±24.5 mm, rows y = ±19.5 mm, z the last slice
    r = render_frames(vol, T, fr)
    assert r.outside == 0.0
    np.testing.assert_allclose(r.images, 7.0, rtol=0, atol=1e-5)


def test_out_buffers_are_reused(smooth):
    fr = Probe2D(width=30, height=30, roi_size=(10, 12)).frames(margin=1, z_offsets=[-0.3e-3, 0, 0.3e-3])
    shape = (fr.n_frames, fr.nv, fr.nu)
    out = np.full(shape, np.nan, np.float32)
    gout = np.full(shape + (3,), np.nan, np.float32)
    T2 = se3.pose_from_mm_deg([2.0, 1.0, -1.0, 3, 2, 1])
    r1 = render_frames(smooth, POSE, fr, out=out)
    assert isinstance(r1, Rendered) and r1.images is out and r1.gradient is None
    first = out.copy()
    np.testing.assert_array_equal(first, render_frames(smooth, POSE, fr).images)
    r2 = render_frames(smooth, T2, fr, out=out, gradient=True, grad_out=gout)
    assert r2.images is out and r2.gradient is gout
    fresh = render_frames(smooth, T2, fr, gradient=True)
    np.testing.assert_array_equal(out, fresh.images)          # every sample overwritten
    np.testing.assert_array_equal(gout, fresh.gradient)
    assert np.abs(out - first).max() > 1.0                    # and it is the new pose's image


def test_same_result_with_one_or_more_threads(smooth):
    fr = Probe2D(width=64, height=64, roi_size=(10, 10)).frames(full=True, z_offsets=[0.0, 0.4e-3])
    T = se3.pose_from_mm_deg([-5.0, 3.0, 2.0, 10, 20, -15])
    n = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = render_frames(smooth, T, fr, gradient=True)
    finally:
        numba.set_num_threads(n)
    b = render_frames(smooth, T, fr, gradient=True)
    c = render_frames(smooth, T, fr)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.gradient, b.gradient)
    assert a.outside == b.outside == c.outside and 0 < c.outside < 1


def _bad_calls(vol, fr):
    shape = (fr.n_frames, fr.nv, fr.nu)
    ro = np.empty(shape, np.float32)
    ro.flags.writeable = False
    nan_T = np.eye(4)
    nan_T[0, 3] = np.nan
    bad_frames = Frames(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), 3, 3)
    return {
        "interpolation": ({"interpolation": "linear"}, "interpolation"),
        "pose shape": ({"T_vol_probe": np.eye(3)}, "4×4"),
        "pose NaN": ({"T_vol_probe": nan_T}, "non-finite"),
        "out shape": ({"out": np.empty(shape[::-1], np.float32)}, "out must be"),
        "out dtype": ({"out": np.empty(shape, np.float64)}, "float32"),
        "out strided": ({"out": np.empty(shape[:2] + (2 * shape[2],), np.float32)[..., ::2]}, "C-contiguous"),
        "out read-only": ({"out": ro}, "read-only"),
        "grad_out shape": ({"gradient": True, "grad_out": np.empty(shape, np.float32)}, "grad_out"),
        "volume type": ({"volume": vol.data}, "Volume"),
        "frames shape": ({"frames": bad_frames}, "(F, 3)"),
        "frames empty": ({"frames": Frames(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 0, 3)},
                         "at least one sample"),
    }


@pytest.mark.parametrize("case", list(_bad_calls(Volume(np.zeros((4, 4, 4), np.float32), SPACING),
                                                Probe2D(width=9, height=9, roi_size=(3, 3)).frames())))
def test_bad_inputs_raise_clear_errors(case):
    vol = Volume(np.zeros((6, 7, 8), np.float32), SPACING)
    fr = Probe2D(width=9, height=9, roi_size=(3, 3)).frames()
    kwargs, needle = _bad_calls(vol, fr)[case]
    args = {"volume": vol, "T_vol_probe": np.eye(4), "frames": fr}
    args.update(kwargs)
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        render_frames(**args)


def test_small_and_thin_volumes_match_the_reference():
    """Volumes of 2–7 voxels per axis (no or little interior) with random frames."""
    rng = np.random.default_rng(21)
    for trial in range(12):
        shape = tuple(int(n) for n in rng.integers(2, 8, 3))
        vol = Volume(rng.random(shape).astype(np.float32) * 10, (1e-3, 1e-3, 1e-3))
        fr = random_frames(rng, 2, int(rng.integers(1, 9)), int(rng.integers(1, 17)), vol.center_index,
                           vol.spacing, spread=2e-3)
        T = se3.exp_twist(np.concatenate([rng.normal(0, 1e-3, 3), rng.normal(0, 0.5, 3)]))
        idx = vol.index_from_point(volume_points(T, fr)).reshape(-1, 3)
        for interpolation in INTERPOLATIONS:
            want, inside = reference_sample(vol.data, idx, interpolation)
            for gradient in (False, True):
                r = render_frames(vol, T, fr, interpolation=interpolation, gradient=gradient)
                np.testing.assert_allclose(r.images.reshape(-1), want, rtol=0, atol=1e-4,
                                           err_msg=f"shape {shape}, {interpolation}")
                assert r.outside == pytest.approx(1 - inside.mean())


def test_tiny_volume_uses_the_border_path_only():
    """2 or 3 voxels along an axis: no interior, every sample clamped (still the reference)."""
    rng = np.random.default_rng(11)
    vol = Volume(rng.random((3, 2, 9)).astype(np.float32), (1e-3, 1e-3, 1e-3))
    fr = Frames(np.array([[-4e-3, -0.5e-3, -1e-3]]), np.array([[0.7e-3, 0.1e-3, 0.2e-3]]),
                np.array([[0.0, 0.3e-3, 0.25e-3]]), 12, 5)
    idx = vol.index_from_point(volume_points(np.eye(4), fr)).reshape(-1, 3)
    for interpolation in INTERPOLATIONS:
        want, inside = reference_sample(vol.data, idx, interpolation)
        r = render_frames(vol, np.eye(4), fr, interpolation=interpolation)
        np.testing.assert_allclose(r.images.reshape(-1), want, rtol=0, atol=1e-5)
        assert r.outside == pytest.approx(1 - inside.mean())


# --------------------------------------------------------------------------------------
# sonoservo bench
# --------------------------------------------------------------------------------------

def test_bench_registry_runs_a_custom_stage(smooth):
    from sonoservo.bench import stages as bench

    n0 = len(bench.STAGES)
    stage = bench.register_stage("test: tiny render", lambda ctx: bench.StageRun(
        ours=lambda: render_frames(ctx.volume, ctx.pose, Probe2D(width=9, height=9, roi_size=(3, 3)).frames()),
        samples=81), target_ms=1e3)
    try:
        with pytest.raises(ValueError, match="already registered"):
            bench.register_stage("test: tiny render", stage.setup)
        with pytest.raises(ValueError, match="target_ms"):
            bench.register_stage("test: bad", stage.setup, target_ms=-1.0)
        rep = bench.run_bench(repeat=3, stages=[stage], volume=smooth)
        (row,) = rep["stages"]
        assert row["name"] == "test: tiny render" and row["samples"] == 81
        assert row["ours_ms"] > 0 and row["scipy_ms"] is None and row["meets_target"] is True
    finally:
        bench.STAGES[:] = [s for s in bench.STAGES if s.name != "test: tiny render"]
    assert len(bench.STAGES) == n0


def test_bench_quick_cli_writes_json(tmp_path, capsys):
    from sonoservo.cli import main

    path = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--repeat", "2", "--json", str(path)]) == 0
    text = capsys.readouterr().out
    assert "render ROI 100×150+1, 3 slices" in text and "synthetic" in text
    rep = json.loads(path.read_text())
    m = rep["machine"]
    assert m["cpu_model"] and m["numba"] == numba.__version__ and m["numba_threads"] >= 1
    names = [s["name"] for s in rep["stages"]]
    assert names[:3] == ["render ROI 100×150+1, 3 slices", "render full 250×250 plane", "render block 80×60×41"]
    for s in rep["stages"]:
        assert s["ours_ms"] > 0 and s["ours_p10_ms"] <= s["ours_ms"] <= s["ours_p90_ms"]
        if s["scipy_ms"] is not None:
            assert s["speedup"] == pytest.approx(s["scipy_ms"] / s["ours_ms"])
    assert [s["target_ms"] for s in rep["stages"][:3]] == [0.6, 1.2, 2.5]
    assert main(["bench", "--quick", "--repeat", "0"]) == 2
