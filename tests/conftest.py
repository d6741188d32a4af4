"""Shared fixtures: small smooth and speckle volumes, the location of ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from sonoservo.imaging.volume import Volume

ROOT = Path(__file__).resolve().parents[1]
#: the CLI options of the small phantom and a probe that fits it (``from conftest import SMALL_PROBE``)
SMALL_PROBE = ["--phantom-size", "small", "--image-size", "90x90", "--roi-size", "60x80"]


def shared_data_dir() -> Path | None:
    """../shared/data beside the clone (CI layout), or $SONOSERVO_SHARED/data."""
    cands = []
    if os.environ.get("SONOSERVO_SHARED"):
        cands.append(Path(os.environ["SONOSERVO_SHARED"]) / "data")
    cands += [ROOT.parent / "shared" / "data", Path("/work/shared/data")]
    for c in cands:
        if c.is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def smooth_volume() -> Volume:
    """A smooth random volume (0–255), 0.6 × 0.6 × 0.3 mm voxels, 60 × 60 × 90 (x, y, z)."""
    rng = np.random.default_rng(42)
    d = ndimage.gaussian_filter(rng.standard_normal((90, 60, 60)), (6, 3, 3))
    d = (d - d.min()) / (d.max() - d.min()) * 255.0
    return Volume(d.astype(np.float32), (0.6e-3, 0.6e-3, 0.3e-3))


def _fd_columns(volume, probe_frames, T, crop, h_t=1e-5, h_r=np.deg2rad(0.01)):
    """(N, 6) central differences of the images rendered at T·exp(±δ), one dof at a time (grey
    levels per m or rad), ``crop`` choosing the features of the rendered stack."""
    from sonoservo import se3
    from sonoservo.imaging.render import render_frames

    cols = []
    for i in range(6):
        d = np.zeros(6)
        d[i] = h_t if i < 3 else h_r
        sp = render_frames(volume, T @ se3.exp_twist(d), probe_frames).images
        sm = render_frames(volume, T @ se3.exp_twist(-d), probe_frames).images
        cols.append((crop(sp) - crop(sm)).reshape(-1) / (2 * d[i]))
    return np.stack(cols, 1)


@pytest.fixture(scope="session")
def fd_columns():
    """The finite-difference interaction matrix of rendered images (:func:`_fd_columns`), for
    the tests that check an analytic one against it."""
    return _fd_columns


def _run_free_probe(servo, start_mm_deg, n: int = 900, period: float = 0.04):
    """Step ``servo`` on a free-flying probe from ``start_mm_deg`` (relative to the desired
    identity pose) until it stops or ``n`` iterations: (last Command, the σ of each iteration
    (m), the pose error at the end (mm, deg))."""
    from sonoservo import se3
    from sonoservo.sim.carriers import FreeProbe

    probe = FreeProbe(se3.pose_from_mm_deg(list(start_mm_deg)))
    sigmas = []
    for _ in range(n):
        cmd = servo.step(probe.pose().copy())
        sigmas.append(cmd.sigma)
        if cmd.stop:
            break
        probe.step(cmd.twist, period)
    return cmd, sigmas, se3.mm_deg_from_pose(probe.pose())


@pytest.fixture(scope="session")
def run_free_probe():
    """A servo run on a free-flying probe (:func:`_run_free_probe`), for the tests of the laws'
    coarse-to-fine runs."""
    return _run_free_probe


@pytest.fixture(scope="session")
def pixel_L_case(smooth_volume):
    """A small 2-D probe (41 × 41 pixels of 0.6 mm, ROI 30 × 36) on ``smooth_volume`` at
    (1, −2, 1.5 mm, 4, −6, 8°): the rendering (with its gradient ``g``), the ROI's x, y (float32,
    flat), the analytic pixel interaction matrix ``L`` and its finite differences ``L_fd``."""
    from types import SimpleNamespace

    from sonoservo import se3
    from sonoservo.imaging.probes import Probe2D
    from sonoservo.imaging.render import render_frames
    from sonoservo.servo.interaction import interaction_matrix_pixels

    pose = se3.pose_from_mm_deg([1.0, -2.0, 1.5, 4.0, -6.0, 8.0])
    probe = Probe2D(width=41, height=41, pixel_size=(0.6e-3, 0.6e-3), roi_size=(30, 36))
    fr = probe.frames()
    r = render_frames(smooth_volume, pose, fr, gradient=True)
    g = r.gradient[0]
    x, y = probe.roi_xy()
    x, y = np.ravel(x).astype(np.float32), np.ravel(y).astype(np.float32)
    L = interaction_matrix_pixels(g[..., 0], g[..., 1], g[..., 2], x, y)
    L_fd = _fd_columns(smooth_volume, fr, pose, lambda im: im[0])
    return SimpleNamespace(rendered=r, g=g, x=x, y=y, L=L, L_fd=L_fd)
