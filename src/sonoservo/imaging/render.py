"""Virtual-probe rendering: what a probe at a pose sees in a volume, by cubic interpolation.

One kernel serves every probe: the probe's sampling is a set of affine frames
(:class:`sonoservo.imaging.probes.Frames`), each mapped through the probe pose into
continuous voxel indices and sampled with a separable cubic kernel over the 4×4×4
neighbourhood:

- ``"catmull-rom"`` (default): cubic convolution (Keys, a = −0.5) on the raw voxels —
  interpolating, reproduces polynomials up to degree 2 exactly;
- ``"bspline"``: cubic B-spline on coefficients prefiltered once per volume
  (:func:`bspline_coefficients`, scipy's ``spline_filter``): the same values as
  ``scipy.ndimage.map_coordinates(coefficients, order=3, prefilter=False, mode="nearest")``
  (and as ``map_coordinates(order=3)`` on the raw volume away from the borders).

Points outside the grid (beyond the first/last voxel centre on any axis, by more than
``EDGE_TOL`` = 1e-4 voxel) read 0 (no echo); :attr:`Rendered.outside` is the fraction
of samples outside. Neighbours of a point inside but near the border are clamped to
the edge voxel.

The same kernel can return the exact gradient of the interpolant, expressed in the
probe frame (grey levels per metre): that is the reference ∇I for the interaction
matrix (docs/MODEL.md §4) and for testing the filter-based estimators.

The numba kernels (and how they are made fast) are in
:mod:`sonoservo.imaging.render_kernels`, the LLVM-IR intrinsics they use in
:mod:`sonoservo.imaging.render_ir`. Outputs go into preallocated buffers (pass
``out=``); ``sonoservo bench`` prints the timings. The threads of each call are chosen by
:func:`sonoservo.threads.threads_for` (size and free cores; ``SONOSERVO_THREADS``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from sonoservo.imaging.probes import Frames
from sonoservo.imaging.render_kernels import EDGE_TOL, index_frames, render_grad_kernel, render_kernel
from sonoservo.imaging.volume import Volume
from sonoservo.threads import threads_for

__all__ = ["Rendered", "render_frames", "bspline_coefficients", "frames_to_index", "INTERPOLATIONS",
           "EDGE_TOL"]

INTERPOLATIONS = {"catmull-rom": 0, "bspline": 1}

# EDGE_TOL (imported above) is a constant of the kernels, defined with them.

# Weight polynomials of the four taps (at offsets −1, 0, 1, 2 from floor(x)) of each
# kernel: _WPOLY[kind, tap, p] is the coefficient of t**p, t = x − floor(x).
_WPOLY = np.array([
    # Catmull-Rom (Keys a = -0.5): 0.5(-t³+2t²-t), 0.5(3t³-5t²+2), 0.5(-3t³+4t²+t), 0.5(t³-t²)
    [[0.0, -0.5, 1.0, -0.5], [1.0, 0.0, -2.5, 1.5], [0.0, 0.5, 2.0, -1.5], [0.0, 0.0, -0.5, 0.5]],
    # cubic B-spline: (1-t)³/6, (3t³-6t²+4)/6, (-3t³+3t²+3t+1)/6, t³/6
    [[1 / 6, -0.5, 0.5, -1 / 6], [2 / 3, 0.0, -1.0, 0.5], [1 / 6, 0.5, 0.5, -0.5], [0.0, 0.0, 0.0, 1 / 6]],
], dtype=np.float64)
_WPOLY32 = _WPOLY.astype(np.float32)
# derivative polynomials d/dt (degree 2), padded to 4 coefficients
_DPOLY = np.zeros_like(_WPOLY)
_DPOLY[:, :, :3] = _WPOLY[:, :, 1:] * np.array([1.0, 2.0, 3.0])
_DPOLY32 = _DPOLY.astype(np.float32)


@dataclass
class Rendered:
    """Result of a render.

    images : float32 (F, nv, nu) — grey levels, frame f, row v, column u of the window.
    outside : fraction (0..1) of the samples that fell outside the volume.
    gradient : float32 (F, nv, nu, 3) or None — ∇I in the probe frame (grey/m).
    """

    images: np.ndarray
    outside: float
    gradient: np.ndarray | None = None


# --------------------------------------------------------------------------------------
# Python API
# --------------------------------------------------------------------------------------

def frames_to_index(volume: Volume, T_vol_probe: np.ndarray, frames: Frames):
    """Map probe-frame frames into continuous voxel indices (i, j, k).

    Returns ``(oi, ui, vi)``, each (F, 3) float64: index of window pixel (0, 0) and
    index steps per column and per row.
    """
    T = np.asarray(T_vol_probe, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_vol_probe must be a 4×4 pose, got shape {T.shape}")
    origin, du, dv = _frame_arrays(frames)
    nx, ny, nz = volume.shape_xyz
    G, ok = index_frames(T, volume.spacing, nx, ny, nz, origin, du, dv)
    if not ok:
        raise ValueError("T_vol_probe or frames (origin, du, dv) have non-finite entries (NaN or inf)")
    return G[0], G[1], G[2]


def bspline_coefficients(volume: Volume) -> Volume:
    """Cubic B-spline coefficients of a volume (scipy ``spline_filter``, once per volume).

    Render the result with ``interpolation="bspline"``.
    """
    from scipy.ndimage import spline_filter

    coef = spline_filter(volume.data, order=3, output=np.float32, mode="mirror")
    v = Volume(coef, volume.spacing, volume.origin, volume.direction, volume.source + " [bspline]")
    return v


_KERNEL_CONSTS = {k: (_WPOLY[k], _DPOLY[k], _WPOLY32[k].reshape(-1).copy(), _DPOLY32[k].reshape(-1).copy())
                  for k in INTERPOLATIONS.values()}


def _frame_arrays(frames: Frames):
    """frames.origin, du, dv as C-contiguous float64 (F, 3) arrays (no copy when they are)."""
    arrs = []
    for name in ("origin", "du", "dv"):
        a = getattr(frames, name)
        if not (type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous):
            a = np.ascontiguousarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"frames.{name} must have shape (F, 3), got {a.shape}")
        arrs.append(a)
    if not (arrs[0].shape == arrs[1].shape == arrs[2].shape):
        raise ValueError(f"frames.origin, du, dv must have the same shape (F, 3), got "
                         f"{arrs[0].shape}, {arrs[1].shape}, {arrs[2].shape}")
    return arrs


def _check_buffer(name, buf, shape):
    if not isinstance(buf, np.ndarray):
        raise ValueError(f"{name} must be a float32 numpy array of shape {shape}, got {type(buf).__name__}")
    if buf.shape != shape or buf.dtype != np.float32 or not buf.flags.c_contiguous or not buf.flags.writeable:
        raise ValueError(f"{name} must be a writeable C-contiguous float32 array of shape {shape}, got "
                         f"{buf.dtype} {buf.shape}"
                         + ("" if buf.flags.c_contiguous else " (not C-contiguous)")
                         + ("" if buf.flags.writeable else " (read-only)"))


def render_frames(volume: Volume, T_vol_probe: np.ndarray, frames: Frames, out: np.ndarray | None = None,
                  gradient: bool = False, grad_out: np.ndarray | None = None,
                  interpolation: str = "catmull-rom") -> Rendered:
    """Render the frames of a probe at pose ``T_vol_probe`` (probe frame in the volume frame).

    Parameters
    ----------
    volume : Volume
    T_vol_probe : (4, 4) pose, m.
    frames : Frames from a probe (``probe.frames(margin=…)``).
    out : optional float32 (F, nv, nu) C-contiguous buffer to write into (allocate once per task).
    gradient : also return the exact gradient of the interpolant in the probe frame (grey/m).
    grad_out : optional float32 (F, nv, nu, 3) C-contiguous buffer for the gradient.
    interpolation : ``"catmull-rom"`` (default) or ``"bspline"`` (volume must hold the
        coefficients from :func:`bspline_coefficients`).

    Returns
    -------
    Rendered

    Examples
    --------
    >>> from sonoservo.imaging.probes import Probe2D
    >>> import numpy as np
    >>> vol = Volume(np.ones((20, 30, 30), np.float32), spacing=(1e-3, 1e-3, 1e-3))
    >>> probe = Probe2D(width=11, height=11, pixel_size=(1e-3, 1e-3), roi_size=(5, 5))
    >>> r = render_frames(vol, np.eye(4), probe.frames())
    >>> float(r.images.mean()), r.outside
    (1.0, 0.0)
    """
    kind = INTERPOLATIONS.get(interpolation) if isinstance(interpolation, str) else None
    if kind is None:
        raise ValueError(f"interpolation must be one of {list(INTERPOLATIONS)}, got {interpolation!r}")
    if not isinstance(volume, Volume):
        raise ValueError(f"volume must be a sonoservo Volume, got {type(volume).__name__}")
    data = volume.data
    if data.dtype != np.float32 or data.ndim != 3 or not data.flags.c_contiguous:
        raise ValueError(f"volume.data must be a C-contiguous 3-D float32 array, got {data.dtype} "
                         f"{data.shape}{'' if data.flags.c_contiguous else ' (not C-contiguous)'}")
    T = np.asarray(T_vol_probe, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_vol_probe must be a 4×4 pose, got shape {T.shape}")
    origin, du, dv = _frame_arrays(frames)
    nu, nv = frames.nu, frames.nv
    if int(nu) != nu or int(nv) != nv or nu < 1 or nv < 1 or origin.shape[0] < 1:
        raise ValueError(f"frames must hold at least one sample (integers nu, nv ≥ 1, F ≥ 1), got "
                         f"F={origin.shape[0]}, nv={nv!r}, nu={nu!r}")
    nu, nv = int(nu), int(nv)
    shape = (origin.shape[0], nv, nu)
    if out is None:
        out = np.empty(shape, np.float32)
    else:
        _check_buffer("out", out, shape)
    W, D, q, qd = _KERNEL_CONSTS[kind]
    if gradient:
        gshape = shape + (3,)
        if grad_out is None:
            grad_out = np.empty(gshape, np.float32)
        else:
            _check_buffer("grad_out", grad_out, gshape)
    # threads of this call: the policy's choice (size, free cores), at most the caller's
    # numba threads; numba's setting is restored after the call
    cur = nb.get_num_threads()
    n = min(threads_for(out.size, "render_grad" if gradient else "render"), cur)
    if n < cur:
        nb.set_num_threads(n)
    try:
        if not gradient:
            n_out = render_kernel(data, T, volume.spacing, origin, du, dv, nu, nv, W, D, q, n, out)
            grad_out = None
        else:
            n_out = render_grad_kernel(data, T, volume.spacing, origin, du, dv, nu, nv, W, D, q, qd, out,
                                        grad_out)
    finally:
        if n < cur:
            nb.set_num_threads(cur)
    if n_out < 0:
        raise ValueError("T_vol_probe or frames (origin, du, dv) have non-finite entries (NaN or inf)")
    return Rendered(out, n_out / out.size, grad_out)
