"""The ultrasound volume: voxels, spacing, origin, direction; I/O through SimpleITK.

Memory layout: ``Volume.data`` is a C-contiguous float32 array indexed ``[k, j, i]``
(z, y, x) — the order of ``SimpleITK.GetArrayFromImage`` — so one acquired B-mode
image (fixed k) is contiguous. Spacing, origin and direction are given in (x, y, z)
order, SI units (m). On disk (ITK convention) spacing and origin are in mm.

The *volume frame* F_v used by the simulator (docs/MODEL.md §1): origin at the centre of the
voxel grid, axes along the index axes (i → x, j → y, k → z), metric. Voxel (i, j, k)
sits at ``((i − (n_i − 1)/2)·s_i, (j − (n_j − 1)/2)·s_j, (k − (n_k − 1)/2)·s_k)``.
``origin``/``direction`` keep the grid's pose in the scanner/world frame of the file
(``T_world_volume``) so that nothing is lost on a round trip.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Volume", "VolumeError", "load_volume", "save_volume", "SUPPORTED_SUFFIXES"]

SUPPORTED_SUFFIXES = (".nrrd", ".nhdr", ".mha", ".mhd", ".nii", ".nii.gz")

_SUPPORTED_DTYPES = (
    np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.float32, np.float64,
)


class VolumeError(ValueError):
    """A volume file or array that cannot be used; the message names file and problem."""


@dataclass
class Volume:
    """A 3-D ultrasound volume.

    Parameters
    ----------
    data : ndarray, shape (nz, ny, nx)
        Voxel intensities (grey levels), indexed ``[k, j, i]``; stored as float32.
    spacing : (3,) float
        Voxel size along x, y, z in metres (> 0).
    origin : (3,) float
        World position (m) of voxel (0, 0, 0), as in ITK.
    direction : (3, 3) float
        Direction cosines (columns = index axes in the world), as in ITK.
    """

    data: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    source: str = "<array>"

    def __post_init__(self):
        src = self.source
        arr = np.asarray(self.data)
        if arr.ndim != 3:
            raise VolumeError(f"{src}: a volume must be 3-D, got {arr.ndim}-D of shape {arr.shape}")
        if min(arr.shape) < 2:
            raise VolumeError(f"{src}: every axis needs at least 2 voxels, shape is {arr.shape}")
        if arr.dtype == bool or not any(arr.dtype == d for d in _SUPPORTED_DTYPES):
            raise VolumeError(
                f"{src}: unsupported pixel type {arr.dtype}; expected a scalar integer or float type"
            )
        if not np.all(np.isfinite(arr)):
            n = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
            raise VolumeError(f"{src}: {n} non-finite voxel(s) (NaN or inf)")
        self.data = np.ascontiguousarray(arr, dtype=np.float32)
        sp = np.asarray(self.spacing, dtype=float).reshape(-1)
        if sp.shape != (3,):
            raise VolumeError(f"{src}: spacing must have 3 values (x, y, z), got {sp}")
        if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
            raise VolumeError(f"{src}: spacing must be finite and > 0, got {sp} m")
        self.spacing = sp
        self.origin = np.asarray(self.origin, dtype=float).reshape(3)
        self.direction = np.asarray(self.direction, dtype=float).reshape(3, 3)

    # -- geometry -------------------------------------------------------------------
    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Number of voxels along (x, y, z) = (n_i, n_j, n_k)."""
        nz, ny, nx = self.data.shape
        return nx, ny, nz

    @property
    def extent(self) -> np.ndarray:
        """Size (m) of the grid along x, y, z, from first to last voxel centre."""
        return (np.array(self.shape_xyz) - 1) * self.spacing

    @property
    def center_index(self) -> np.ndarray:
        """Continuous index (i, j, k) of the volume-frame origin."""
        return (np.array(self.shape_xyz, dtype=float) - 1.0) / 2.0

    def index_from_point(self, p: np.ndarray) -> np.ndarray:
        """Continuous index (…, 3) in (i, j, k) order of volume-frame points (…, 3) in m."""
        return np.asarray(p) / self.spacing + self.center_index

    def point_from_index(self, ijk: np.ndarray) -> np.ndarray:
        """Volume-frame points (m) of continuous indices (…, 3) in (i, j, k) order."""
        return (np.asarray(ijk, dtype=float) - self.center_index) * self.spacing

    def contains(self, p: np.ndarray) -> np.ndarray:
        """Whether volume-frame points (…, 3) lie inside the grid (first..last voxel centre)."""
        idx = self.index_from_point(p)
        n = np.array(self.shape_xyz) - 1
        return np.all((idx >= 0) & (idx <= n), axis=-1)

    @property
    def T_world_volume(self) -> np.ndarray:
        """Pose (4×4, m) of the volume frame F_v in the file's world frame."""
        T = np.eye(4)
        T[:3, :3] = self.direction
        T[:3, 3] = self.origin + self.direction @ (self.center_index * self.spacing)
        return T

    def copy(self) -> "Volume":
        return Volume(self.data.copy(), self.spacing.copy(), self.origin.copy(),
                      self.direction.copy(), self.source)

    def __repr__(self) -> str:
        nx, ny, nz = self.shape_xyz
        sp = self.spacing * 1e3
        return (f"Volume({nx}×{ny}×{nz} voxels of {sp[0]:.3g}×{sp[1]:.3g}×{sp[2]:.3g} mm, "
                f"source={self.source!r})")


def _suffix(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".nii.gz"):
        return ".nii.gz"
    return path.suffix.lower()


def load_volume(path: str | Path) -> Volume:
    """Load a 3-D volume from NRRD, MetaImage (.mha/.mhd) or NIfTI.

    Spacing and origin are converted from mm (on disk) to m. Multi-component images,
    2-D images, non-positive spacing and non-finite voxels raise :class:`VolumeError`
    naming the file.
    """
    import SimpleITK as sitk

    path = Path(path)
    if not path.exists():
        raise VolumeError(f"{path}: no such file")
    if not path.is_file():
        raise VolumeError(f"{path}: not a regular file")
    if _suffix(path) not in SUPPORTED_SUFFIXES:
        raise VolumeError(
            f"{path}: unsupported file type {_suffix(path)!r}; expected one of {', '.join(SUPPORTED_SUFFIXES)}"
        )
    try:
        img = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unknown error"
        raise VolumeError(f"{path}: unreadable ({first})") from None
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise VolumeError(
            f"{path}: {img.GetNumberOfComponentsPerPixel()} components per pixel; a scalar volume is expected"
        )
    if img.GetDimension() != 3:
        raise VolumeError(f"{path}: a 3-D image is expected, this one is {img.GetDimension()}-D")
    arr = sitk.GetArrayFromImage(img)
    spacing_mm = np.array(img.GetSpacing(), dtype=float)
    if np.any(~np.isfinite(spacing_mm)) or np.any(spacing_mm <= 0):
        raise VolumeError(f"{path}: spacing must be > 0, file says {spacing_mm.tolist()} mm")
    return Volume(
        data=arr,
        spacing=spacing_mm * 1e-3,
        origin=np.array(img.GetOrigin(), dtype=float) * 1e-3,
        direction=np.array(img.GetDirection(), dtype=float).reshape(3, 3),
        source=str(path),
    )


def save_volume(volume: Volume, path: str | Path, dtype=None) -> Path:
    """Save a volume to NRRD, MetaImage or NIfTI (by suffix), spacing/origin in mm.

    ``dtype`` (e.g. ``np.uint8``) converts on write; values out of that type's range
    raise rather than wrap.
    """
    import SimpleITK as sitk

    path = Path(path)
    if _suffix(path) not in SUPPORTED_SUFFIXES:
        raise VolumeError(
            f"{path}: unsupported file type {_suffix(path)!r}; expected one of {', '.join(SUPPORTED_SUFFIXES)}"
        )
    arr = volume.data
    if dtype is not None:
        dtype = np.dtype(dtype)
        if np.issubdtype(dtype, np.integer):
            info = np.iinfo(dtype)
            lo, hi = float(arr.min()), float(arr.max())
            if lo < info.min or hi > info.max:
                raise VolumeError(
                    f"{path}: values span [{lo}, {hi}], outside the range of {dtype} [{info.min}, {info.max}]"
                )
            arr = np.rint(arr).astype(dtype)
        else:
            arr = arr.astype(dtype)
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(tuple(float(s) for s in volume.spacing * 1e3))
    img.SetOrigin(tuple(float(o) for o in volume.origin * 1e3))
    img.SetDirection(tuple(float(d) for d in volume.direction.reshape(-1)))
    path.parent.mkdir(parents=True, exist_ok=True)
    sitk.WriteImage(img, str(path), True)
    return path
