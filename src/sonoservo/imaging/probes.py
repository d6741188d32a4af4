"""Probe models (docs/MODEL.md §3): where each pixel or voxel lies in the probe frame F_p.

Probe frame: origin at the image centre (u0, v0) = ((W−1)/2, (H−1)/2), x_p along the
transducer (column u), y_p along the beam (row v, depth), z_p the elevation normal.
Pixel (u, v) ↦ (s_x (u − u0), s_y (v − v0), 0) (eq. 4).

Every probe's sampling is a set of *frames*: affine maps from pixel indices to
probe-frame points, ``p(u, v) = o + u·du + v·dv`` (m). A 2-D image is one frame; the
parallel side images are frames shifted along z_p; the tilted images of a motorized
probe are frames rotated about the motor axis (parallel to x_p, at y_p = −r_m); the
voxel block of a matrix probe is a stack of parallel frames. Rendering (``render``)
only needs these frames, so all probes share one interpolation kernel.

A frame set covers a pixel window ``[u_lo, u_hi) × [v_lo, v_hi)`` of the image: the
ROI plus a margin for derivative filters, or the full image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ROI", "Probe2D", "MotorizedProbe", "MatrixProbe", "Frames", "ProbeError", "geometry_mm", "check_scale",
           "MAX_VOXEL_TO_PIXEL", "scaled_probes"]


class ProbeError(ValueError):
    """Inconsistent probe geometry; the message names the field and the value."""


@dataclass(frozen=True)
class ROI:
    """A rectangular region of interest in pixel indices: columns [u, u+width), rows [v, v+height)."""

    u: int
    v: int
    width: int
    height: int

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(rows, cols)`` slices to index an image array ``[v, u]``."""
        return slice(self.v, self.v + self.height), slice(self.u, self.u + self.width)

    def shifted(self, du: int = 0, dv: int = 0) -> "ROI":
        return ROI(self.u + du, self.v + dv, self.width, self.height)

    @property
    def size(self) -> int:
        return self.width * self.height


@dataclass
class Frames:
    """Affine frames to render: ``p = origin[f] + u·du[f] + v·dv[f]`` for u < nu, v < nv.

    Attributes
    ----------
    origin, du, dv : ndarray (F, 3)
        Probe-frame position (m) of window pixel (0, 0) and steps per column/row.
    nu, nv : int
        Window width (columns) and height (rows).
    u_lo, v_lo : int
        Image pixel index of the window's first column/row.
    """

    origin: np.ndarray
    du: np.ndarray
    dv: np.ndarray
    nu: int
    nv: int
    u_lo: int = 0
    v_lo: int = 0

    @property
    def n_frames(self) -> int:
        return self.origin.shape[0]

    def points(self) -> np.ndarray:
        """All probe-frame points (F, nv, nu, 3), m."""
        u = np.arange(self.nu)[None, None, :, None]
        v = np.arange(self.nv)[None, :, None, None]
        return (self.origin[:, None, None, :] + u * self.du[:, None, None, :]
                + v * self.dv[:, None, None, :])


def _check_pos_int(name, value, lo=1):
    if int(value) != value or value < lo:
        raise ProbeError(f"{name} must be an integer ≥ {lo}, got {value!r}")


def _check_pos(name, value):
    if not np.isfinite(value) or value <= 0:
        raise ProbeError(f"{name} must be > 0, got {value!r}")


def _grid_sizes(obj, dims: tuple[str, ...], size_field: str) -> None:
    """Check a probe's grid: each of ``dims`` an integer ≥ 3, and ``size_field`` (pixel or voxel
    size, m) one value > 0 per dimension; the sizes are stored back as a tuple of floats."""
    for name in dims:
        _check_pos_int(name, getattr(obj, name), 3)
    sizes = tuple(float(s) for s in getattr(obj, size_field))
    if len(sizes) != len(dims):
        axes = ", ".join(f"s{a}" for a in "xyz"[:len(dims)])
        raise ProbeError(f"{size_field} needs ({axes}), got {sizes}")
    for s in sizes:
        _check_pos(size_field, s)
    setattr(obj, size_field, sizes)


class _CentredGrid:
    """The grid centre (u0, v0) in pixel indices: the probe frame's origin."""

    @property
    def u0(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def v0(self) -> float:
        return (self.height - 1) / 2.0


@dataclass
class Probe2D(_CentredGrid):
    """A 2-D probe: one B-mode image of ``width × height`` pixels (u columns, v rows).

    Parameters
    ----------
    width, height : int
        Image size in pixels (paper: 250 × 250).
    pixel_size : (sx, sy) in m (paper: 0.6 mm × 0.6 mm).
    roi_size : (width, height) of the centred ROI in pixels (paper: 100 × 150).
    roi_offset : (du, dv) pixel shift of the ROI from the centred position.
    convex_radius : m, 0 for a linear probe. A convex probe of that radius of
        curvature, centred ``convex_radius`` above the first image row, with a
        field of view ``convex_fov`` (rad): its scan-converted image is the same
        Cartesian pixel grid with the pixels outside the fan masked to 0.
    """

    width: int = 250
    height: int = 250
    pixel_size: tuple[float, float] = (0.6e-3, 0.6e-3)
    roi_size: tuple[int, int] = (100, 150)
    roi_offset: tuple[int, int] = (0, 0)
    convex_radius: float = 0.0
    convex_fov: float = np.deg2rad(60.0)

    kind = "2d"

    def __post_init__(self):
        _grid_sizes(self, ("width", "height"), "pixel_size")
        rw, rh = (int(x) for x in self.roi_size)
        if not (1 <= rw <= self.width and 1 <= rh <= self.height):
            raise ProbeError(
                f"roi_size {self.roi_size} must fit in the image {self.width}×{self.height}"
            )
        r = self.roi
        if r.u < 0 or r.v < 0 or r.u + r.width > self.width or r.v + r.height > self.height:
            raise ProbeError(
                f"roi_offset {self.roi_offset} moves the ROI {self.roi_size} out of the "
                f"{self.width}×{self.height} image"
            )
        if self.convex_radius < 0:
            raise ProbeError(f"convex_radius must be ≥ 0 (0 = linear), got {self.convex_radius}")

    # -- pixel geometry -------------------------------------------------------------

    @property
    def roi(self) -> ROI:
        rw, rh = (int(x) for x in self.roi_size)
        u = (self.width - rw) // 2 + int(self.roi_offset[0])
        v = (self.height - rh) // 2 + int(self.roi_offset[1])
        return ROI(u, v, rw, rh)

    def pixel_xy(self, u, v):
        """Probe-frame (x, y) in m of pixel indices (eq. 4)."""
        sx, sy = self.pixel_size
        return sx * (np.asarray(u, float) - self.u0), sy * (np.asarray(v, float) - self.v0)

    def roi_xy(self, roi: ROI | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Probe-frame x, y (m) of the ROI pixels, each of shape (height, width)."""
        roi = roi or self.roi
        u = np.arange(roi.u, roi.u + roi.width)
        v = np.arange(roi.v, roi.v + roi.height)
        x, y = self.pixel_xy(u[None, :], v[:, None])
        return np.broadcast_to(x, (roi.height, roi.width)).copy(), np.broadcast_to(
            y, (roi.height, roi.width)).copy()

    def fan_mask(self) -> np.ndarray | None:
        """Boolean (height, width) mask of the convex fan, or None for a linear probe."""
        if self.convex_radius <= 0:
            return None
        sx, sy = self.pixel_size
        x, y = self.pixel_xy(np.arange(self.width)[None, :], np.arange(self.height)[:, None])
        # centre of curvature above the first row
        yc = -self.v0 * sy - self.convex_radius
        dx, dy = x, y - yc
        r = np.hypot(dx, dy)
        ang = np.arctan2(dx, dy)
        return (r >= self.convex_radius) & (np.abs(ang) <= self.convex_fov / 2)

    # -- frames -----------------------------------------------------------------------
    def window(self, margin: int = 0, full: bool = False) -> tuple[int, int, int, int]:
        """Pixel window (u_lo, v_lo, nu, nv): the ROI grown by ``margin`` or the full image."""
        if full:
            return 0, 0, self.width, self.height
        r = self.roi
        return r.u - margin, r.v - margin, r.width + 2 * margin, r.height + 2 * margin

    def _plane(self, u_lo, v_lo, nu, nv, z_offsets) -> Frames:
        sx, sy = self.pixel_size
        z = np.asarray(z_offsets, float).reshape(-1)
        F = z.size
        origin = np.zeros((F, 3))
        origin[:, 0] = sx * (u_lo - self.u0)
        origin[:, 1] = sy * (v_lo - self.v0)
        origin[:, 2] = z
        du = np.tile([sx, 0.0, 0.0], (F, 1))
        dv = np.tile([0.0, sy, 0.0], (F, 1))
        return Frames(origin, du, dv, nu, nv, u_lo, v_lo)

    def frames(self, margin: int = 0, full: bool = False, z_offsets=(0.0,)) -> Frames:
        """Frames of the image (or ROI + margin), one per elevation offset in ``z_offsets`` (m)."""
        return self._plane(*self.window(margin, full), z_offsets)


@dataclass
class MotorizedProbe(Probe2D):
    """A motorized ("wobbler") 3-D probe: the 2-D transducer swept about an axis ∥ x_p.

    The motor axis lies ``motor_offset`` (m) behind the first image row, i.e. at
    ``y_p = −r_m`` with ``r_m = motor_offset + v0·s_y`` from the image origin. Besides the
    central image I_0 it acquires images tilted by ±α (``n_frames = 3``) and ±2α
    (``n_frames = 5``). A pixel of the image tilted by a, at radius ρ = y + r_m, lies at
    ``(x, ρ cos a − r_m, ρ sin a)``.
    """

    alpha: float = np.deg2rad(1.4)
    n_frames: int = 5
    motor_offset: float = 0.04

    kind = "motorized"

    def __post_init__(self):
        super().__post_init__()
        if self.n_frames not in (3, 5):
            raise ProbeError(f"n_frames must be 3 (0, ±α) or 5 (0, ±α, ±2α), got {self.n_frames}")
        if not (0 < self.alpha < np.deg2rad(20)):
            raise ProbeError(f"alpha must be in (0°, 20°), got {np.rad2deg(self.alpha):.3g}°")
        if self.motor_offset < 0:
            raise ProbeError(f"motor_offset must be ≥ 0 m, got {self.motor_offset}")

    @property
    def r_m(self) -> float:
        """Distance (m) from the image origin to the motor axis (along −y_p)."""
        return self.motor_offset + self.v0 * self.pixel_size[1]

    @property
    def angles(self) -> np.ndarray:
        """Tilt of each frame (rad), ordered from most negative to most positive."""
        h = self.n_frames // 2
        return self.alpha * np.arange(-h, h + 1)

    def frames(self, margin: int = 0, full: bool = False, angles=None) -> Frames:
        """Tilted frames (one per angle, default :attr:`angles`) over the ROI + margin."""
        u_lo, v_lo, nu, nv = self.window(margin, full)
        sx, sy = self.pixel_size
        a = self.angles if angles is None else np.asarray(angles, float).reshape(-1)
        F = a.size
        x0 = sx * (u_lo - self.u0)
        rho0 = sy * (v_lo - self.v0) + self.r_m
        origin = np.stack([np.full(F, x0), rho0 * np.cos(a) - self.r_m, rho0 * np.sin(a)], 1)
        du = np.tile([sx, 0.0, 0.0], (F, 1))
        dv = np.stack([np.zeros(F), sy * np.cos(a), sy * np.sin(a)], 1)
        return Frames(origin, du, dv, nu, nv, u_lo, v_lo)

    def rho(self, v) -> np.ndarray:
        """Radius (m) from the motor axis of image rows v."""
        return self.pixel_size[1] * (np.asarray(v, float) - self.v0) + self.r_m


@dataclass
class MatrixProbe(_CentredGrid):
    """A matrix-array 3-D probe: a block of ``width × height × depth`` voxels.

    Voxel (u, v, w) ↦ (s_x (u − u0), s_y (v − v0), s_z (w − w0)) (eq. 28), with the
    origin at the block centre. Paper: 80 × 60 × 41 voxels (the central image and 20
    parallel images on each side).
    """

    width: int = 80
    height: int = 60
    depth: int = 41
    voxel_size: tuple[float, float, float] = (0.6e-3, 0.6e-3, 0.6e-3)

    kind = "matrix"

    def __post_init__(self):
        _grid_sizes(self, ("width", "height", "depth"), "voxel_size")

    @property
    def w0(self) -> float:
        return (self.depth - 1) / 2.0

    @property
    def pixel_size(self) -> tuple[float, float]:
        return self.voxel_size[:2]

    @property
    def roi(self) -> ROI:
        """The whole block's in-plane extent (the features are every voxel)."""
        return ROI(0, 0, self.width, self.height)

    def voxel_xyz(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Probe-frame x, y, z (m) of every voxel, each (depth, height, width)."""
        sx, sy, sz = self.voxel_size
        w, v, u = np.meshgrid(np.arange(self.depth), np.arange(self.height),
                              np.arange(self.width), indexing="ij")
        return sx * (u - self.u0), sy * (v - self.v0), sz * (w - self.w0)

    def frames(self, margin: int = 0) -> Frames:
        """One frame per elevation layer (``depth + 2·margin`` of them), each grown by margin."""
        sx, sy, sz = self.voxel_size
        nu, nv = self.width + 2 * margin, self.height + 2 * margin
        w = np.arange(-margin, self.depth + margin)
        F = w.size
        origin = np.stack([np.full(F, sx * (-margin - self.u0)),
                           np.full(F, sy * (-margin - self.v0)), sz * (w - self.w0)], 1)
        du = np.tile([sx, 0.0, 0.0], (F, 1))
        dv = np.tile([0.0, sy, 0.0], (F, 1))
        return Frames(origin, du, dv, nu, nv, -margin, -margin)


def geometry_mm(probe) -> dict:
    """The probe's geometry in the CLI's units (pixels, mm, degrees), JSON-ready.

    >>> geometry_mm(Probe2D())["pixel_size_mm"]
    [0.6, 0.6]
    """
    if probe.kind == "matrix":
        return {"kind": "matrix", "block_size": [probe.width, probe.height, probe.depth],
                "voxel_size_mm": [round(s * 1e3, 6) for s in probe.voxel_size]}
    d = {"kind": probe.kind, "image_size": [probe.width, probe.height],
         "pixel_size_mm": [round(s * 1e3, 6) for s in probe.pixel_size],
         "roi_size": [int(x) for x in probe.roi_size], "roi_offset": [int(x) for x in probe.roi_offset]}
    if probe.convex_radius > 0:
        d["convex_radius_mm"] = probe.convex_radius * 1e3
        d["convex_fov_deg"] = float(np.rad2deg(probe.convex_fov))
    if probe.kind == "motorized":
        d.update(n_frames=int(probe.n_frames), alpha_deg=round(float(np.rad2deg(probe.alpha)), 6),
                 motor_offset_mm=round(probe.motor_offset * 1e3, 6))
    return d


#: largest ratio of the volume's voxel size to the probe's pixel size: beyond it a pixel samples
#: a small part of one voxel's interpolant and the image shows no structure
MAX_VOXEL_TO_PIXEL = 20.0


def check_scale(volume, probe) -> None:
    """Refuse a volume whose voxels dwarf the probe's pixels (e.g. a spacing given in m where mm
    were meant), or a volume whose whole diagonal is shorter than the probe's ROI (block) side (a
    spacing in mm written where m were meant, or the reverse): the ValueError names both sizes.
    Called before any volume is pre-filtered (a σ of mm over voxels of 0.1 µm never ends)."""
    ps = probe.voxel_size if probe.kind == "matrix" else probe.pixel_size
    vs = min(float(s) for s in volume.spacing)
    if vs > MAX_VOXEL_TO_PIXEL * max(float(s) for s in ps):
        raise ValueError(f"the volume's voxels ({vs * 1e3:g} mm) are {vs / max(ps):.0f}× the probe's pixels "
                         f"({max(ps) * 1e3:g} mm), more than {MAX_VOXEL_TO_PIXEL:g}×: the image cannot show "
                         "structure (check the volume's spacing, or the probe's --pixel-size)")
    if probe.kind == "matrix":
        sides = [n * float(v) for n, v in zip((probe.width, probe.height, probe.depth), probe.voxel_size)]
        what, opts = "block", "--block-size, --voxel-size"
    else:
        sides = [int(n) * float(v) for n, v in zip(probe.roi_size, probe.pixel_size)]
        what, opts = "ROI", "--roi-size, --pixel-size"
    diag = float(np.linalg.norm(volume.extent))
    if diag < min(sides):
        ext = " × ".join(f"{e * 1e3:.3g}" for e in volume.extent)
        sz = " × ".join(f"{x * 1e3:.3g}" for x in sides)
        raise ValueError(f"the volume ({ext} mm, voxels of {vs * 1e3:g} mm) is smaller than the probe's "
                         f"{what} ({sz} mm): no pose can place the {what} inside it (check the volume's "
                         f"spacing, e.g. metres written where mm were meant, or the probe's {opts})")


def scaled_probes(probe):
    """Smaller probes like ``probe`` (same kind and pixel / voxel size), every side scaled by one
    factor from 0.95 down to 0.05 (image ≥ 8, ROI / block ≥ 3 pixels a side, the ROI centred),
    largest first: ``(probe, its size options as CLI text)`` pairs, for a probe that must fit a
    volume.

    >>> [text for _, text in scaled_probes(Probe2D())][:2]
    ['--image-size 237x237 --roi-size 95x142', '--image-size 225x225 --roi-size 90x135']
    """
    import dataclasses

    for k in range(19, 0, -1):
        f = k / 20
        if probe.kind == "matrix":
            w, h, d = (max(3, int(n * f)) for n in (probe.width, probe.height, probe.depth))
            yield dataclasses.replace(probe, width=w, height=h, depth=d), f"--block-size {w}x{h}x{d}"
            continue
        W, H = (max(8, int(n * f)) for n in (probe.width, probe.height))
        rw, rh = (max(3, min(int(n * f), m)) for n, m in zip(probe.roi_size, (W, H)))
        try:
            cand = dataclasses.replace(probe, width=W, height=H, roi_size=(rw, rh), roi_offset=(0, 0))
        except ValueError:
            continue
        yield cand, f"--image-size {W}x{H} --roi-size {rw}x{rh}"
