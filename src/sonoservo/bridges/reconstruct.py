"""Freehand 3-D reconstruction from a tracked sweep, a PLUS sequence
(:class:`~sonoservo.bridges.plus_sequence.Sequence`, read by :mod:`sonoservo.bridges.plus`).

:func:`reconstruct_volume` splats every pixel of every valid frame into a regular grid in
the chosen reference frame (nearest voxel or trilinear weights, accumulated and averaged,
numba), the grid's bounding box being that of the frames' clip-rectangle corners (PLUS's
rule: ``floor(extent / spacing) + 1`` voxels from the minimum corner), then fills the holes
between slices (voxels inside a morphological closing of the sampled set, given the mean
of their sampled neighbours). The result is a :class:`~sonoservo.imaging.volume.Volume` whose
``origin`` / ``direction`` place it in the reference frame.

Checked on PLUS's own test data (``SpinePhantomFreehand.igs.mha`` with the ImageToProbe of
PLUS's ``PlusDeviceSet_VolumeReconstructionOnly_SpinePhantom_NN_MAXI.xml``, about
0.08 mm/pixel): the grid equals PLUS's reconstruction (origin within 0.01 mm, same size)
and the intensities correlate at 0.99 where both are non-zero; see ``tests/test_plus.py``.

The steps of :func:`reconstruct_volume`: the pixel → probe calibration
(:func:`_image_to_probe`), the voxel size, the clip rectangle and the frames used
(:func:`_voxel_spacing`, :func:`_clip_rectangle`, :func:`_frames_to_use`), the grid bounding
the frames (:func:`_grid`), the splatting (:func:`_splat_frames`, numba kernels
:func:`_splat_nearest` / :func:`_splat_linear`), the average, and the hole filling
(:func:`_fill_holes`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sonoservo.bridges.plus_sequence import Sequence, SequenceError, _split_name
from sonoservo.imaging.volume import Volume

__all__ = ["reconstruct_volume", "frames_used"]


# ---------------------------------------------------------------------------------------
# splatting kernels and hole filling
# ---------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _voxel_index(A, u, v):
    """Continuous voxel index (i, j, k) of pixel (u, v): ``A @ (u, v, 0, 1)``."""
    return (A[0, 0] * u + A[0, 1] * v + A[0, 3], A[1, 0] * u + A[1, 1] * v + A[1, 3],
            A[2, 0] * u + A[2, 1] * v + A[2, 3])


@njit(cache=True)
def _splat_nearest(img, A, u_lo, v_lo, u_hi, v_hi, acc, wsum):
    """Add pixel values of ``img`` [v, u] to the nearest voxel; ``A`` (3, 4) maps
    (u, v, 0, 1) to continuous voxel index (i, j, k)."""
    nz, ny, nx = acc.shape
    for v in range(v_lo, v_hi):
        for u in range(u_lo, u_hi):
            x, y, z = _voxel_index(A, u, v)
            i = int(np.floor(x + 0.5))
            j = int(np.floor(y + 0.5))
            k = int(np.floor(z + 0.5))
            if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                acc[k, j, i] += img[v, u]
                wsum[k, j, i] += 1.0


@njit(cache=True)
def _splat_linear(img, A, u_lo, v_lo, u_hi, v_hi, acc, wsum):
    """Trilinear splatting: each pixel spreads over its 8 neighbouring voxels."""
    nz, ny, nx = acc.shape
    for v in range(v_lo, v_hi):
        for u in range(u_lo, u_hi):
            x, y, z = _voxel_index(A, u, v)
            i0 = int(np.floor(x))
            j0 = int(np.floor(y))
            k0 = int(np.floor(z))
            fx = x - i0
            fy = y - j0
            fz = z - k0
            val = img[v, u]
            for dk in range(2):
                k = k0 + dk
                if k < 0 or k >= nz:
                    continue
                wz = fz if dk == 1 else 1.0 - fz
                for dj in range(2):
                    j = j0 + dj
                    if j < 0 or j >= ny:
                        continue
                    wy = fy if dj == 1 else 1.0 - fy
                    for di in range(2):
                        i = i0 + di
                        if i < 0 or i >= nx:
                            continue
                        w = wz * wy * (fx if di == 1 else 1.0 - fx)
                        acc[k, j, i] += w * val
                        wsum[k, j, i] += w


def _fill_holes(values: np.ndarray, known: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Fill unknown voxels inside a closing (ball of ``radius`` voxels) of the known set
    with the mean of their known neighbours, growing 3×3×3 neighbourhoods inwards."""
    from scipy import ndimage

    r = int(radius)
    zz, yy, xx = np.mgrid[-r:r + 1, -r:r + 1, -r:r + 1]
    ball = (zz**2 + yy**2 + xx**2) <= r * r
    padded = np.pad(known, r + 1)
    closed = ndimage.binary_closing(padded, structure=ball)[r + 1:-(r + 1), r + 1:-(r + 1), r + 1:-(r + 1)]
    holes = closed & ~known
    vals = np.where(known, values, 0.0).astype(np.float64)
    have = known.astype(np.float64)
    for _ in range(2 * r + 2):
        if not holes.any():
            break
        s = ndimage.uniform_filter(vals, size=3, mode="constant")
        c = ndimage.uniform_filter(have, size=3, mode="constant")
        new = holes & (c > 1e-9)
        if not new.any():
            break
        vals[new] = s[new] / c[new]
        have[new] = 1.0
        holes &= ~new
    filled = have > 0
    return np.where(filled, vals, 0.0), filled

# ---------------------------------------------------------------------------------------
# the steps of the reconstruction
# ---------------------------------------------------------------------------------------
def _image_to_probe(image_to_probe, sequence: Sequence, probe: str) -> np.ndarray:
    """The pixel → probe calibration (4×4, m per pixel), checked. None: the sequence's own
    ``ImageTo<probe>`` transform when it holds one (valid and the same on every frame), else an
    error — a file's pixel spacing (PLUS writes 1 mm) is no calibration."""
    if image_to_probe is None:
        name = f"ImageTo{probe}"
        if name not in sequence.transforms:
            W, H = sequence.image_size
            raise SequenceError(
                f"{sequence.source}: image_to_probe is None and the sequence holds no {name} transform: give the "
                f"pixel → probe calibration (4×4, m per pixel), e.g. matrix_from_plus(ImageToProbe_mm, "
                f"'ImageToProbe') from the PLUS configuration file, or image_to_probe_centered({W}, {H}, "
                f"pixel_spacing) for this project's centred probe frame at a known pixel size")
        T, ok = sequence.transform(name)
        if not ok.any() or not np.allclose(T[ok], T[ok][0], rtol=0, atol=1e-12):
            raise SequenceError(f"{sequence.source}: the {name} transform of the sequence is "
                                f"{'never valid' if not ok.any() else 'not the same on every frame'}; "
                                "give image_to_probe (4×4, m per pixel)")
        image_to_probe = T[ok][0]
    M = np.asarray(image_to_probe, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise SequenceError(f"image_to_probe must be a finite 4×4 matrix (m per pixel), got shape {M.shape}")
    scale = np.linalg.norm(M[:3, :2], axis=0)
    if np.any(scale <= 0) or np.any(scale > 0.05):
        raise SequenceError(f"image_to_probe scales pixels by {scale * 1e3} mm; expected metres per "
                            "pixel (a PLUS ImageToProbe in mm must be divided by 1000: see matrix_from_plus)")
    return M


def _voxel_spacing(spacing) -> np.ndarray:
    """The voxel size (3,) m from a scalar or 3 values, all > 0."""
    sp = np.broadcast_to(np.asarray(spacing, dtype=float).reshape(-1), (3,)).astype(float)
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise SequenceError(f"spacing must be > 0 (m), got {spacing!r}")
    return sp


def _clip_rectangle(clip, W: int, H: int) -> tuple[int, int, int, int]:
    """The pixels used, ``(u_lo, v_lo, u_hi, v_hi)`` (upper bounds excluded), from the clip
    rectangle ``(u, v, width, height)`` cut to the W×H image (None: the whole image)."""
    if clip is None:
        return 0, 0, W, H
    if len(tuple(clip)) != 4 or any(int(x) != x for x in clip) or int(clip[2]) < 1 or int(clip[3]) < 1:
        raise SequenceError(f"clip must be (u, v, width, height) whole pixels, width and height ≥ 1, got {clip!r}")
    cu, cv, cw, ch = (int(x) for x in clip)
    u_lo, v_lo = max(cu, 0), max(cv, 0)
    u_hi, v_hi = min(cu + cw, W), min(cv + ch, H)
    if u_hi <= u_lo or v_hi <= v_lo:
        raise SequenceError(f"clip {tuple(clip)} leaves no pixel of the {W}×{H} image")
    return u_lo, v_lo, u_hi, v_hi


def _frames_to_use(sequence: Sequence, T_ref_probe: np.ndarray, ok: np.ndarray, frames) -> np.ndarray:
    """Indices of the frames with a valid, finite transform, image status OK, and selected by
    ``frames`` (indices or a bool mask; None: all)."""
    n = sequence.n_frames
    use = ok & np.array([str(s).upper() == "OK" for s in sequence.image_status])
    use &= np.all(np.isfinite(T_ref_probe.reshape(n, -1)), axis=1)
    if frames is not None:
        sel = np.zeros(n, bool)
        f = np.asarray(frames)
        if f.dtype == bool:
            if f.shape != (n,):
                raise SequenceError(f"frames mask must have {n} entries, got {f.shape}")
            sel = f
        else:
            if f.size and (f.min() < -n or f.max() >= n):
                raise SequenceError(f"frames indices must be in [0, {n}), got {f.min()}..{f.max()}")
            sel[f] = True
        use &= sel
    return np.flatnonzero(use)


def _extent_corners(clip, W: int, H: int) -> tuple[int, int, int, int]:
    """The image corners that bound the grid, PLUS's ``AddImageToExtent``: (0, 0)–(W−1, H−1), or
    with a clip rectangle (u, v, w, h) its origin and origin + size (not −1), cut to the image."""
    if clip is None:
        return 0, 0, W - 1, H - 1
    cu, cv, cw, ch = (int(x) for x in clip)
    return max(cu, 0), max(cv, 0), min(cu + cw, W - 1), min(cv + ch, H - 1)


def _grid(T_ref_img: np.ndarray, corners_px, sp: np.ndarray, max_voxels: float, src: str):
    """The grid bounding the frames' corner pixels ``corners_px`` = (u0, v0, u1, v1) (PLUS's rule):
    its minimum corner ``lo`` (3,) m and its size (nx, ny, nz); refuses more than ``max_voxels``."""
    u0, v0, u1, v1 = corners_px
    corners = np.array([[u0, v0, 0, 1], [u1, v0, 0, 1], [u0, v1, 0, 1], [u1, v1, 0, 1]], dtype=float).T
    pts = np.einsum("fij,jc->fci", T_ref_img[:, :3, :], corners).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    shape_xyz = np.floor((hi - lo) / sp + 1e-9).astype(np.int64) + 1
    nvox = float(np.prod(shape_xyz))
    ext = " × ".join(f"{x:.1f}" for x in (hi - lo) * 1e3)
    at = f"{' × '.join(str(int(n)) for n in shape_xyz)} voxels at {' × '.join(f'{x:g}' for x in sp * 1e3)} mm"
    if nvox > max_voxels:
        raise SequenceError(f"{src}: the sweep spans {ext} mm, {at} ({nvox:.3g} > max_voxels={max_voxels:.3g}); "
                            f"use a larger spacing")
    if np.any(shape_xyz < 2):
        thin = (hi - lo)[shape_xyz < 2] * 1e3
        hint = (f"use a spacing ≤ {float(thin.min()):.3g} mm" if thin.min() > 0 else
                "the frames do not span that axis (every image in one plane?)")
        raise SequenceError(f"{src}: the sweep spans {ext} mm, {at}: a volume needs at least 2 voxels on every "
                            f"axis; {hint}")
    nx, ny, nz = (int(s) for s in shape_xyz)
    return lo, (nx, ny, nz)


def _splat_frames(frames: np.ndarray, idx: np.ndarray, T_ref_img: np.ndarray, rect, lo: np.ndarray,
                  sp: np.ndarray, shape_xyz, interpolation: str) -> tuple[np.ndarray, np.ndarray]:
    """Splat the pixels of the frames ``idx`` (poses ``T_ref_img``, pixel → reference) into the
    grid; returns the accumulated values and weights, (nz, ny, nx) each."""
    nx, ny, nz = shape_xyz
    acc = np.zeros((nz, ny, nx), dtype=np.float64)
    wsum = np.zeros((nz, ny, nx), dtype=np.float64)
    to_index = np.eye(4)
    to_index[:3, :3] = np.diag(1.0 / sp)
    to_index[:3, 3] = -lo / sp
    kernel = _splat_nearest if interpolation == "nearest" else _splat_linear
    u_lo, v_lo, u_hi, v_hi = rect
    for n_i, f in enumerate(idx):
        A = np.ascontiguousarray((to_index @ T_ref_img[n_i])[:3, :])
        img = np.ascontiguousarray(frames[f], dtype=np.float32)
        kernel(img, A, u_lo, v_lo, u_hi, v_hi, acc, wsum)
    return acc, wsum


# ---------------------------------------------------------------------------------------
# the reconstruction
# ---------------------------------------------------------------------------------------
def frames_used(sequence: Sequence, transform_name: str = "ProbeToReference", reference: str | None = None,
                frames=None) -> np.ndarray:
    """Indices of the frames :func:`reconstruct_volume` splats with these arguments: a valid, finite
    ``transform_name`` (chained to ``reference``), image status OK, and selected by ``frames``."""
    probe, to = _split_name(transform_name, sequence.source)
    T_ref_probe, ok = sequence.transform(f"{probe}To{to if reference is None else str(reference)}")
    return _frames_to_use(sequence, T_ref_probe, ok, frames)


def reconstruct_volume(sequence: Sequence, image_to_probe=None, spacing=0.5e-3,
                       transform_name: str = "ProbeToReference", reference: str | None = None, *,
                       interpolation: str = "linear", clip=None, fill_holes: int = 2,
                       frames=None, max_voxels: float = 1.5e8, return_mask: bool = False):
    """Reconstruct a regular 3-D volume from a tracked freehand sweep.

    Parameters
    ----------
    sequence : :class:`Sequence`.
    image_to_probe : (4, 4), m per pixel
        Calibration mapping pixel (u, v, 0, 1) into the probe frame in metres (PLUS's
        ``ImageToProbe`` with its top three rows ÷ 1000; this project's centred frame:
        :func:`image_to_probe_centered`). ``None``: the sequence's own ``ImageTo<probe>``
        transform; a :class:`SequenceError` when it has none.
    spacing : float or (3,) m
        Voxel size (> 0).
    transform_name : ``"ProbeToX"``
        The tracked probe transform; its "from" part names the probe frame.
    reference : frame name, optional
        Frame to reconstruct in (default: the "to" part of ``transform_name``); chained
        through the sequence's other transforms if needed (``ProbeToTracker`` +
        ``ReferenceToTracker`` → ``Reference``).
    interpolation : ``"linear"`` (trilinear splat, default) or ``"nearest"`` (PLUS's
        NEAREST_NEIGHBOR).
    clip : (u, v, width, height) pixels, optional
        Clip rectangle of the image used (default: whole image); the grid bounds its corners
        (u, v) and (u + width, v + height) as PLUS's does.
    fill_holes : int
        Radius (voxels) of the gaps between slices to fill; 0 leaves holes empty.
    frames : indices or bool mask, optional
        Frames to use (default: all with valid transforms and image status OK).
    max_voxels : refuse grids larger than this (memory: 16 bytes per voxel while splatting).
    return_mask : also return the (nz, ny, nx) bool mask of voxels that hold data.

    Returns
    -------
    :class:`~sonoservo.imaging.volume.Volume` (float32, [k, j, i]) whose origin (m) and identity
    direction place it in the reference frame; with ``return_mask``, ``(volume, mask)``.
    """
    if not isinstance(sequence, Sequence):
        raise SequenceError(f"expected a Sequence, got {type(sequence).__name__}")
    src = sequence.source
    probe, to = _split_name(transform_name, src)
    ref = to if reference is None else str(reference)
    T_ref_probe, ok = sequence.transform(f"{probe}To{ref}")
    if interpolation not in ("nearest", "linear"):
        raise SequenceError(f"interpolation must be 'nearest' or 'linear', got {interpolation!r}")
    W, H = sequence.image_size
    if W * H == 0:
        raise SequenceError(f"{src}: the frames hold no pixels ({W}×{H}: a tracker buffer); nothing to reconstruct")
    M = _image_to_probe(image_to_probe, sequence, probe)
    sp = _voxel_spacing(spacing)
    rect = _clip_rectangle(clip, W, H)
    idx = _frames_to_use(sequence, T_ref_probe, ok, frames)
    if idx.size == 0:
        raise SequenceError(f"{src}: no frame with a valid {probe}To{ref} transform and image to reconstruct")
    T_ref_img = T_ref_probe[idx] @ M
    lo, shape_xyz = _grid(T_ref_img, _extent_corners(clip, W, H), sp, max_voxels, src)
    acc, wsum = _splat_frames(sequence.frames, idx, T_ref_img, rect, lo, sp, shape_xyz, interpolation)
    known = wsum > 1e-12
    values = np.zeros_like(acc)
    np.divide(acc, wsum, out=values, where=known)
    if fill_holes and int(fill_holes) > 0:
        values, known = _fill_holes(values, known, int(fill_holes))
    vol = Volume(values.astype(np.float32), sp, origin=lo, direction=np.eye(3),
                 source=f"{src} (reconstructed in {ref} from {idx.size} of {len(sequence.frames)} frames)")
    return (vol, known) if return_mask else vol
