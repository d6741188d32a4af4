"""Interaction matrices against finite differences of rendered images (docs/MODEL.md §4)."""

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.servo.interaction import interaction_matrix, interaction_matrix_voxels, normal_equations
from sonoservo.imaging.probes import MatrixProbe
from sonoservo.imaging.render import render_frames

POSE = se3.pose_from_mm_deg([1.0, -2.0, 1.5, 4.0, -6.0, 8.0])


def _rel_err(L, L_fd):
    return np.linalg.norm(L - L_fd, axis=0) / np.linalg.norm(L_fd, axis=0)


def test_pixel_L_matches_finite_differences(pixel_L_case):
    L, L_fd = pixel_L_case.L, pixel_L_case.L_fd
    err = _rel_err(L, L_fd)
    assert np.all(err < 1e-2), err
    # a wrong sign or a swapped axis must fail
    L_bad = L.copy()
    L_bad[:, 3] *= -1
    assert _rel_err(L_bad, L_fd)[3] > 1.0
    L_swap = L[:, [1, 0, 2, 3, 4, 5]]
    assert np.all(_rel_err(L_swap, L_fd)[:2] > 0.5)


def test_voxel_L_matches_finite_differences(smooth_volume, fd_columns):
    probe = MatrixProbe(width=20, height=16, depth=9, voxel_size=(0.6e-3, 0.6e-3, 0.6e-3))
    fr = probe.frames()
    r = render_frames(smooth_volume, POSE, fr, gradient=True)
    g = r.gradient
    x, y, z = probe.voxel_xyz()
    L = interaction_matrix_voxels(g[..., 0], g[..., 1], g[..., 2], x, y, z)
    L_fd = fd_columns(smooth_volume, fr, POSE, lambda im: im)
    err = _rel_err(L, L_fd)
    assert np.all(err < 1e-2), err
    # eq. 13 (z ignored) is wrong for off-plane voxels: the rotation columns must differ
    L13 = interaction_matrix(g[..., 0], g[..., 1], g[..., 2], x, y)
    assert np.all(_rel_err(L13, L_fd)[3:5] > 0.05)


def test_normal_equations_equal_dense_products():
    rng = np.random.default_rng(0)
    n = 500
    g = rng.normal(size=(3, n)).astype(np.float32) * 1e4
    x, y, z = (rng.normal(size=n).astype(np.float32) * 0.02 for _ in range(3))
    e = rng.normal(size=n).astype(np.float32) * 10
    L = interaction_matrix(*g, x, y, z)
    H, b = normal_equations(*g, x, y, z, e)
    assert np.allclose(H, L.T @ L, rtol=1e-5)
    assert np.allclose(b, L.T @ e, rtol=1e-5)
    H0, b0 = normal_equations(*g, x, y, None, e)
    L0 = interaction_matrix(*g, x, y)
    assert np.allclose(H0, L0.T @ L0, rtol=1e-5)


def test_shape_errors():
    with pytest.raises(ValueError, match="same number"):
        interaction_matrix([1, 2], [1], [1], [1], [1])
