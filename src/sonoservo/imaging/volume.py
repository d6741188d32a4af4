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

import math
import os
import re
import struct
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Volume", "VolumeError", "check_volume_file", "load_volume", "save_volume", "SUPPORTED_SUFFIXES"]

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
    source : where it came from (a path, ``<array>``).
    intensity_map : None, or how its intensities were mapped to grey levels 0–255
        (:func:`sonoservo.imaging.intensity.to_grey_levels`).
    """

    data: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    source: str = "<array>"
    intensity_map: dict | None = None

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
        big = float(np.max(np.abs(arr))) if arr.dtype == np.float64 and arr.size else 0.0
        if big > float(np.finfo(np.float32).max):   # kept in float32: these would become inf
            raise VolumeError(f"{src}: voxel values up to {big:.3g} exceed the float32 range (±3.4e38) the volume is "
                              f"kept in; store it on a smaller scale")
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


#: the farthest a volume's origin may lie from its file's frame (mm): 100 m
MAX_ORIGIN_MM = 1e5


def load_volume(path: str | Path) -> Volume:
    """Load a 3-D volume from NRRD, MetaImage (.mha/.mhd) or NIfTI.

    Spacing and origin are converted from mm (on disk) to m. The header is checked before
    the voxels are read (:func:`check_volume_file`): a file
    shorter than its header says raises :class:`VolumeError` "truncated … expected N bytes,
    got M"; a PLUS tracked image sequence (``.igs.mha``: 2-D frames with a transform each)
    is refused with how to make a volume of it. Multi-component images, 2-D images,
    non-positive spacing and non-finite voxels, origin or direction raise VolumeError naming
    the file.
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
    check_volume_file(path)
    try:
        with _stderr_captured() as said:
            img = sitk.ReadImage(str(path))
    except (RuntimeError, MemoryError, OverflowError) as exc:
        raise VolumeError(f"{path}: unreadable, corrupt or truncated ({_reason(exc, said)})") from None
    failed = [x for x in said if _READ_FAILED.search(x)]
    if failed:   # MetaIO prints "Uncompress failed" and still returns an image of zeros
        raise VolumeError(f"{path}: unreadable, corrupt or truncated ({' '.join(failed[:3])})")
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
    origin = np.array(img.GetOrigin(), dtype=float)
    direction = np.array(img.GetDirection(), dtype=float).reshape(3, 3)
    if not (np.all(np.isfinite(origin)) and np.all(np.isfinite(direction))):
        raise VolumeError(f"{path}: non-finite origin {origin.tolist()} mm or direction {direction.tolist()}")
    if np.max(np.abs(origin)) > MAX_ORIGIN_MM:
        raise VolumeError(f"{path}: origin {origin.tolist()} mm is more than {MAX_ORIGIN_MM / 1e3:g} m from the "
                          "scanner's frame: the header is corrupt")
    err = float(np.max(np.abs(direction.T @ direction - np.eye(3))))
    if err > 1e-3:
        raise VolumeError(f"{path}: its direction cosines {np.round(direction, 4).tolist()} are not a rotation "
                          f"(columns not orthonormal: |DᵀD − I| = {err:.3g}); the voxel grid must be rectilinear")
    return Volume(data=arr, spacing=spacing_mm * 1e-3, origin=origin * 1e-3, direction=direction,
                  source=str(path))


#: what the C++ readers print when they could not read the voxels but return an image anyway
_READ_FAILED = re.compile(r"failed|cannot read|could not read|unable to read", re.I)


@contextmanager
def _stderr_captured():
    """Collect what the C++ readers print on file descriptor 2 (MetaIO's reasons) into a list
    of lines instead of the user's terminal."""
    said: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:  # pragma: no cover (no fd 2)
        yield said
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            said.extend(x.strip() for x in tmp.read(1 << 16).decode("utf-8", "replace").splitlines() if x.strip())


def _reason(exc: BaseException, said: list[str]) -> str:
    """One line: the reader's own lines (MetaIO prints them) or the exception's last line."""
    lines = [x.strip() for x in str(exc).strip().splitlines() if x.strip()]
    first = lines[-1] if lines else type(exc).__name__
    if said and ("No such file" in first or not lines):
        return " ".join(said[:3])
    return first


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


# ---------------------------------------------------------------------------------------
# header checks before SimpleITK reads the voxels
# ---------------------------------------------------------------------------------------
#: a header asking for more voxels than this is taken as corrupt (8 GiB of float32)
MAX_VOXELS = 2**31

_META_BYTES = {"MET_UCHAR": 1, "MET_CHAR": 1, "MET_USHORT": 2, "MET_SHORT": 2, "MET_UINT": 4, "MET_INT": 4,
               "MET_LONG_LONG": 8, "MET_ULONG_LONG": 8, "MET_FLOAT": 4, "MET_DOUBLE": 8}
_NRRD_BYTES = {**dict.fromkeys(("uchar", "unsigned char", "uint8", "uint8_t", "signed char", "int8", "int8_t",
                                "char"), 1),
               **dict.fromkeys(("short", "short int", "signed short", "signed short int", "int16", "int16_t",
                                "ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), 2),
               **dict.fromkeys(("int", "signed int", "int32", "int32_t", "uint", "unsigned int", "uint32",
                                "uint32_t", "float"), 4),
               **dict.fromkeys(("longlong", "long long", "long long int", "signed long long",
                                "signed long long int", "int64", "int64_t", "ulonglong", "unsigned long long",
                                "unsigned long long int", "uint64", "uint64_t", "double"), 8)}
_NIFTI_HEADER = 348
_PLUS_HINT = ("reconstruct a 3-D volume from it first (in Python: sonoservo.bridges.reconstruct_volume("
              "sonoservo.bridges.read_sequence(PATH), ...), or PLUS VolumeReconstructor / 3D Slicer's "
              "volume reconstruction) and pass the reconstructed volume")


def check_volume_file(path: str | Path) -> None:
    """Check a volume file's header against its size before its voxels are read.

    MetaImage (.mha/.mhd) and NRRD (.nrrd/.nhdr) text headers and the NIfTI-1 binary header
    (.nii, .nii.gz) are read; raises :class:`VolumeError` naming the file when the header is
    cut off or malformed, asks for more than :data:`MAX_VOXELS` voxels, its data file is
    missing, the data are shorter than the header says ("truncated: expected N bytes of
    voxel data, got M"), or the file is a PLUS tracked image sequence (2-D frames with a
    transform each), not a volume. Sizes are in bytes.
    """
    path = Path(path)
    suffix = _suffix(path)
    try:
        if suffix in (".mha", ".mhd"):
            _check_meta(path)
        elif suffix in (".nrrd", ".nhdr"):
            _check_nrrd(path)
        elif suffix in (".nii", ".nii.gz"):
            _check_nifti(path, gz=suffix == ".nii.gz")
    except OSError as exc:
        raise VolumeError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _text_header(path: Path, last_key, sep: str) -> tuple[dict, int | None, set]:
    """The ``key SEP value`` lines of a text header, its length in bytes (None: no end found)
    and the PLUS frame numbers (``Seq_FrameNNNN_…`` keys). ``last_key(key, line)`` says
    whether the line ends the header."""
    fields, frames, n = {}, set(), 0
    with open(path, "rb") as fh:
        while True:
            raw = fh.readline(1 << 16)
            if not raw:
                return fields, None, frames
            n += len(raw)
            line = raw.decode("latin-1").rstrip("\r\n")
            key, _, value = line.partition(sep)
            key = key.strip()
            if key.startswith("Seq_Frame"):
                frames.add(key[9:].split("_", 1)[0])
            elif _:
                fields[key.lower()] = value.strip().lstrip("=").strip()
            if last_key(key, line):
                return fields, n, frames


def _digits(text: str) -> bool:
    """``text`` is a non-empty run of ASCII digits 0–9 (``str.isdigit`` also takes '¹' or '٣',
    which ``int`` refuses)."""
    return text.isascii() and text.isdigit()


def _whole_numbers(path: Path, field: str, text: str, n: int | None = None) -> list[int]:
    parts = text.replace(",", " ").split()
    if not parts or not all(_digits(p) for p in parts) or (n is not None and len(parts) != n):
        want = f"{n} whole numbers" if n is not None else "whole numbers"
        raise VolumeError(f"{path}: corrupt header: {field} = {text!r}, expected {want} > 0")
    vals = [int(p) for p in parts]
    if min(vals) < 1:
        raise VolumeError(f"{path}: corrupt header: {field} = {text!r}, expected {n or ''} whole numbers > 0")
    return vals


def _expected_bytes(path: Path, field: str, dims: list[int], nbytes: int) -> int:
    nvox = math.prod(dims)
    if nvox > MAX_VOXELS:
        raise VolumeError(f"{path}: {field} = {' '.join(map(str, dims))} asks for {nvox:.3g} voxels, more than "
                          f"{MAX_VOXELS:.3g}: the header is corrupt (or the volume far too large to load)")
    return nvox * nbytes


def _short(path: Path, what: str, expected: int, got: int) -> VolumeError:
    return VolumeError(f"{path}: truncated or corrupt: expected {expected} bytes of {what}, got {got}")


def _slice_bytes(dims, expected: int) -> int:
    """The bytes of one slice (the last axis) of ``expected`` bytes of voxels: a header edited to fewer
    slices than its data holds leaves at least that much unread (less may be a writer's padding)."""
    return max(expected // max(int(dims[-1]), 1), 1) if dims else 1


def _long(path: Path, what: str, field: str, value: str, expected: int, got: int) -> VolumeError:
    return VolumeError(f"{path}: {got} bytes of {what}, {got - expected} more than its header's {field} = {value} "
                       f"asks for ({expected}): the header and the data disagree (the rest would be left unread)")


def _plus_sequence(path: Path, frames: set, dims: list[int]) -> VolumeError:
    n = len(frames) or (dims[-1] if dims else 0)
    size = "×".join(map(str, dims[:2])) if len(dims) >= 2 else "?"
    return VolumeError(f"{path}: a PLUS tracked image sequence ({n} 2-D frames of {size} pixels, each with "
                       f"its own transform), not a 3-D volume; {_PLUS_HINT}")


def _data_file(path: Path, name: str) -> Path:
    data = path.parent / name
    if not data.is_file():
        raise VolumeError(f"{path}: its data file {str(data)!r} (ElementDataFile / data file) is not found")
    return data


#: MetaImage header fields of numbers (lower-case key → the name in the file)
_META_NUMBERS = {"offset": "Offset", "origin": "Origin", "position": "Position", "elementspacing": "ElementSpacing",
                 "elementsize": "ElementSize", "transformmatrix": "TransformMatrix", "rotation": "Rotation",
                 "orientation": "Orientation", "centerofrotation": "CenterOfRotation"}


def _finite_numbers(text: str) -> bool:
    """Whether ``text`` is one or more whitespace-separated finite numbers."""
    parts = text.split()
    try:
        return bool(parts) and all(math.isfinite(float(p)) for p in parts)
    except ValueError:
        return False


def _check_meta(path: Path) -> None:
    fields, hlen, frames = _text_header(path, lambda k, line: k == "ElementDataFile", "=")
    if hlen is None:
        raise VolumeError(f"{path}: not a MetaImage file, or its header is cut off (no ElementDataFile line)")
    ndims = fields.get("ndims", "3")
    if not _digits(ndims.strip()) or not 1 <= int(ndims) <= 8:
        raise VolumeError(f"{path}: corrupt header: NDims = {ndims!r}, expected a whole number in [1, 8]")
    if "dimsize" not in fields:
        raise VolumeError(f"{path}: corrupt header: no DimSize line")
    dims = _whole_numbers(path, "DimSize", fields["dimsize"], int(ndims))
    if frames or "ultrasoundimageorientation" in fields:
        raise _plus_sequence(path, frames, dims)
    for key, name in _META_NUMBERS.items():   # ITK reads 'nan' or a word there as 0, silently
        if key in fields and not _finite_numbers(fields[key]):
            raise VolumeError(f"{path}: corrupt header: {name} = {fields[key]!r}, expected finite numbers")
    for key in ("transformmatrix", "rotation", "orientation"):
        m = fields.get(key, "").split()
        if len(m) == 9 and abs(np.linalg.det(np.array(m, float).reshape(3, 3))) < 1e-6:
            raise VolumeError(f"{path}: corrupt header: {_META_NUMBERS[key]} = {fields[key]!r} is singular (its "
                              "axes are not independent)")
    etype = fields.get("elementtype", "")
    channels = fields.get("elementnumberofchannels", "1")
    where = fields.get("elementdatafile", "")
    nch = max(int(channels), 1) if _digits(channels) else 1
    expected = _expected_bytes(path, "DimSize", dims, _META_BYTES.get(etype, 1) * nch)
    if etype not in _META_BYTES or not _digits(channels) or where.upper() == "LIST" or "%" in where:
        return  # SimpleITK decides (and says why)
    if where.upper() == "LOCAL":
        data, got = path, path.stat().st_size - hlen
    else:
        data = _data_file(path, where)
        skip = fields.get("headersize", "0")
        got = data.stat().st_size - (int(skip) if _digits(skip) else 0)
    compressed = fields.get("compresseddata", "false").lower() == "true"
    csize = fields.get("compresseddatasize", "")
    what = "voxel data" + ("" if data == path else f" in {data.name}")
    if compressed and _digits(csize) and got < int(csize):
        raise _short(path, "compressed " + what, int(csize), got)
    if compressed:   # MetaIO fills what it could not inflate with zeros, and says so only on stderr
        _check_inflated(path, data, data.stat().st_size - got, expected, what)
    if not compressed and got < expected:
        raise _short(path, what, expected, got)
    from_end = fields.get("headersize", "0").strip() == "-1"   # the data are the file's last bytes
    if not compressed and not from_end and got >= expected + _slice_bytes(dims, expected):
        raise _long(path, what, "DimSize", fields["dimsize"], expected, got)


def _check_inflated(path: Path, data: Path, start: int, expected: int, what: str) -> None:
    """The zlib stream of ``data`` from byte ``start`` inflates to at least ``expected`` bytes."""
    import zlib

    z, n = zlib.decompressobj(), 0
    try:
        with open(data, "rb") as fh:
            fh.seek(start)
            while n < expected and not z.eof:
                chunk = fh.read(1 << 20)
                if not chunk:
                    break
                n += len(z.decompress(chunk, expected - n + 1))
                while z.unconsumed_tail and n < expected:
                    n += len(z.decompress(z.unconsumed_tail, expected - n + 1))
    except zlib.error as exc:
        raise VolumeError(f"{path}: corrupt: its compressed {what} is not a valid zlib stream ({exc})") from None
    if n < expected:
        raise _short(path, what + " once inflated", expected, n)


def _check_nrrd(path: Path) -> None:
    with open(path, "rb") as fh:
        magic = fh.read(8)
    if not magic.startswith(b"NRRD"):
        raise VolumeError(f"{path}: not a NRRD file (it does not start with 'NRRD000x')")
    fields, hlen, frames = _text_header(path, lambda k, line: line.strip() == "", ":")
    for name in ("sizes", "type", "dimension"):
        if name not in fields:
            raise VolumeError(f"{path}: corrupt header: no '{name}:' line")
    dim = fields["dimension"]
    dims = _whole_numbers(path, "sizes", fields["sizes"], int(dim) if _digits(dim) else -1)
    if frames:
        raise _plus_sequence(path, frames, dims)
    sd = fields.get("space directions", "").split()
    if len(dims) == 3 and len(sd) == 3 and "none" in (d.lower() for d in sd):
        raise VolumeError(f"{path}: 'space directions: {fields['space directions']}': an axis without a direction "
                          "(none) is not spatial, so this is not a 3-D volume (ITK would give it 1 mm spacing)")
    enc = fields.get("encoding", "raw").lower()
    where = fields.get("data file", fields.get("datafile", ""))
    nbytes = _NRRD_BYTES.get(fields["type"].lower())
    expected = _expected_bytes(path, "sizes", dims, nbytes or 1)
    if nbytes is None or enc != "raw" or where.upper().startswith("LIST") or " " in where:
        return
    if where:
        data = _data_file(path, where)
        got = data.stat().st_size
    elif hlen is None:
        raise VolumeError(f"{path}: corrupt header: no blank line before the data and no data file")
    else:
        data, got = path, path.stat().st_size - hlen
    skip = fields.get("byte skip", "0")
    got -= int(skip) if _digits(skip) else 0
    what = "voxel data" + ("" if data == path else f" in {data.name}")
    if got < expected:
        raise _short(path, what, expected, got)
    if got >= expected + _slice_bytes(dims, expected) and skip.strip() != "-1":
        raise _long(path, what, "sizes", fields["sizes"], expected, got)


def _gzip_length(path: Path, head: int) -> tuple[bytes, int]:
    """The first ``head`` decompressed bytes of a gzip file and its decompressed length."""
    import gzip
    import zlib

    first, n = b"", 0
    try:
        with gzip.open(path, "rb") as fh:
            while chunk := fh.read(1 << 20):
                if len(first) < head:
                    first += chunk[: head - len(first)]
                n += len(chunk)
    except EOFError:
        raise VolumeError(f"{path}: truncated: the gzip stream ends early (after {n} decompressed bytes)") from None
    except (gzip.BadGzipFile, zlib.error) as exc:
        raise VolumeError(f"{path}: corrupt: not a valid gzip stream ({exc})") from None
    return first, n


def _check_nifti(path: Path, gz: bool) -> None:
    if gz:
        hdr, size = _gzip_length(path, _NIFTI_HEADER)
    else:
        with open(path, "rb") as fh:
            hdr = fh.read(_NIFTI_HEADER)
        size = path.stat().st_size
    if len(hdr) < _NIFTI_HEADER:
        raise _short(path, "NIfTI header", _NIFTI_HEADER, len(hdr))
    order = next((o for o in "<>" if struct.unpack(o + "i", hdr[:4])[0] == _NIFTI_HEADER), None)
    if order is None:
        return  # NIfTI-2 or not NIfTI: SimpleITK decides
    dim = struct.unpack(order + "8h", hdr[40:56])
    bitpix = struct.unpack(order + "h", hdr[72:74])[0]
    offset = struct.unpack(order + "f", hdr[108:112])[0]
    if not 1 <= dim[0] <= 7 or min(dim[1:dim[0] + 1]) < 1:
        raise VolumeError(f"{path}: corrupt header: dim = {list(dim)}, expected dim[0] in [1, 7] and sizes ≥ 1")
    if bitpix not in (8, 16, 24, 32, 64, 128, 256) or not (math.isfinite(offset) and 0 <= offset < 2**31):
        raise VolumeError(f"{path}: corrupt header: bitpix = {bitpix}, vox_offset = {offset}")
    expected = _expected_bytes(path, "dim", list(dim[1:dim[0] + 1]), 1) * bitpix // 8
    got = size - int(offset)
    if got < expected:
        raise _short(path, "voxel data", expected, got)
