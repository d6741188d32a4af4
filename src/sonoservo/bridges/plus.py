"""PLUS toolkit sequence files and freehand 3-D reconstruction from a tracked sweep.

Formats
-------
A PLUS *sequence* (``.igs.mha``, ``.seq.mha``, ``.mhd``, ``.seq.nrrd``, ``.igs.nrrd``) is a
MetaImage or NRRD file whose third axis is the frame index ("kinds: domain domain list"),
with per-frame header fields::

    Seq_Frame0000_ProbeToTrackerTransform = 16 numbers, row-major, mm
    Seq_Frame0000_ProbeToTrackerTransformStatus = OK | INVALID
    Seq_Frame0000_Timestamp = 215.102186
    Seq_Frame0000_ImageStatus = OK

and global fields such as ``UltrasoundImageOrientation`` (``MF``: marked side on the left,
far from the transducer at the bottom — the orientation PLUS works in).

:func:`read_sequence` returns a :class:`Sequence` in SI units: transforms are 4×4 in metres
(translation ÷ 1000; a transform *from the pixel frame* — a name starting with ``Image``,
such as ``ImageToProbe`` — maps pixel indices, so its whole top three rows are ÷ 1000),
pixel spacing in metres, frames indexed ``[n, v, u]`` (row v = depth) and flipped to ``MF``
if the file says otherwise, as PLUS does. :func:`write_sequence` writes the same layout back
(MetaImage written here, because SimpleITK's writer is quadratic in the number of header
fields: 1.5 s for 10 000 fields, 3.8 s for 15 000; NRRD through ``pynrrd``, because ITK cannot
read a 2-D + list NRRD), so PLUS, 3D Slicer (Sequences) and this module read it.

Reading MetaImage goes through SimpleITK, which exposes the per-frame fields as metadata
keys; reading NRRD goes through ``pynrrd``.

Reconstruction
--------------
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
"""

from __future__ import annotations

import re
import zlib
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from sonoservo.imaging.volume import Volume

__all__ = [
    "Sequence",
    "SequenceError",
    "SequenceRecorder",
    "read_sequence",
    "write_sequence",
    "reconstruct_volume",
    "image_to_probe_centered",
    "matrix_from_plus",
    "matrix_to_plus",
    "SEQUENCE_SUFFIXES",
]

SEQUENCE_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")

_FRAME_RE = re.compile(r"^Seq_Frame(\d+)_(.+)$")
_SPLIT_RE = re.compile(r"(?<=[A-Za-z0-9])To(?=[A-Z])")

# Fields that describe the file layout (written by the writers themselves, not kept).
_MHA_STRUCTURAL = {
    "objecttype", "ndims", "binarydata", "binarydatabyteordermsb", "compresseddata",
    "compresseddatasize", "dimsize", "elementspacing", "elementtype", "elementdatafile",
    "offset", "position", "origin", "transformmatrix", "rotation", "orientation",
    "centerofrotation", "anatomicalorientation", "kinds", "elementnumberofchannels",
    "headersize", "modality", "elementsize",
}
_NRRD_STRUCTURAL = {
    "type", "dimension", "space", "space dimension", "sizes", "space directions", "kinds",
    "endian", "encoding", "space origin", "spacings", "thicknesses", "axis mins", "axis maxs",
    "centerings", "labels", "units", "space units", "data file", "datafile", "line skip",
    "lineskip", "byte skip", "byteskip", "content", "min", "max", "old min", "old max",
    "measurement frame", "sample units",
}

_MET_TYPES = {
    "MET_UCHAR": np.uint8, "MET_CHAR": np.int8, "MET_USHORT": np.uint16, "MET_SHORT": np.int16,
    "MET_UINT": np.uint32, "MET_INT": np.int32, "MET_FLOAT": np.float32, "MET_DOUBLE": np.float64,
}
_MET_NAMES = {np.dtype(v): k for k, v in _MET_TYPES.items()}


class SequenceError(ValueError):
    """A sequence file or array that cannot be used; the message names file and problem."""


# ---------------------------------------------------------------------------------------
# units at the PLUS boundary
# ---------------------------------------------------------------------------------------
def _pixel_domain(name: str) -> bool:
    return name.startswith("Image")


def matrix_from_plus(M_mm, name: str = "") -> np.ndarray:
    """A PLUS 4×4 (mm) → SI: translation ÷ 1000, or — for a transform from the pixel frame
    (``name`` starting with ``Image``) — the whole top three rows ÷ 1000 (pixel → m)."""
    M = np.array(M_mm, dtype=float).reshape(4, 4)
    if _pixel_domain(name):
        M[:3, :] *= 1e-3
    else:
        M[:3, 3] *= 1e-3
    return M


def matrix_to_plus(M_m, name: str = "") -> np.ndarray:
    """Inverse of :func:`matrix_from_plus` (SI → PLUS mm)."""
    M = np.array(M_m, dtype=float).reshape(4, 4)
    if _pixel_domain(name):
        M[:3, :] *= 1e3
    else:
        M[:3, 3] *= 1e3
    return M


def image_to_probe_centered(width: int, height: int, pixel_spacing) -> np.ndarray:
    """Pixel → probe map (4×4, m per pixel) of this project's probe frame (SPEC §1, eq. 4):
    pixel (u, v) ↦ (s_x (u − u0), s_y (v − v0), 0) with (u0, v0) the image centre."""
    sx, sy = (float(s) for s in np.asarray(pixel_spacing, dtype=float).reshape(2))
    M = np.eye(4)
    M[0, 0], M[1, 1] = sx, sy
    M[0, 3] = -sx * (width - 1) / 2.0
    M[1, 3] = -sy * (height - 1) / 2.0
    return M


# ---------------------------------------------------------------------------------------
# the sequence
# ---------------------------------------------------------------------------------------
@dataclass
class Sequence:
    """A tracked image sequence (SI units).

    Attributes
    ----------
    frames : ndarray (n, H, W)
        Images indexed ``[frame, v, u]``, dtype as stored (usually uint8), ``MF`` orientation.
    transforms : dict name → ndarray (n, 4, 4)
        Per-frame transforms by PLUS name without the ``Transform`` suffix
        (``"ProbeToTracker"``), metres (see :func:`matrix_from_plus`).
    transform_status : dict name → ndarray (n,) of str
        ``"OK"``, ``"INVALID"`` (or any other PLUS status; ``"MISSING"`` where absent).
    timestamps : ndarray (n,)
        Seconds (NaN where absent).
    pixel_spacing : ndarray (2,)
        (s_u, s_v) in m from the file (PLUS itself ignores it: the calibration holds the scale).
    image_status : ndarray (n,) of str
    header : dict
        Other global fields (``UltrasoundImageOrientation``, ``UltrasoundImageType``, …).
    frame_fields : list of dict
        Other per-frame fields (``FrameNumber``, ``UnfilteredTimestamp``, …), as text.
    """

    frames: np.ndarray
    transforms: dict = field(default_factory=dict)
    transform_status: dict = field(default_factory=dict)
    timestamps: np.ndarray | None = None
    pixel_spacing: np.ndarray = field(default_factory=lambda: np.array([1e-3, 1e-3]))
    image_status: np.ndarray | None = None
    header: dict = field(default_factory=dict)
    frame_fields: list = field(default_factory=list)
    source: str = "<array>"

    def __post_init__(self):
        src = self.source
        fr = np.asarray(self.frames)
        if fr.ndim == 2:
            fr = fr[None]
        if fr.ndim != 3:
            raise SequenceError(f"{src}: frames must be (n, H, W), got shape {fr.shape}")
        if fr.dtype == bool or np.dtype(fr.dtype) not in _MET_NAMES:
            raise SequenceError(f"{src}: unsupported pixel type {fr.dtype}; expected a scalar "
                                f"integer or float type ({', '.join(str(d) for d in _MET_NAMES)})")
        self.frames = fr
        n = fr.shape[0]
        tr = {}
        for name, T in dict(self.transforms).items():
            if not isinstance(name, str) or not name or not re.fullmatch(r"[A-Za-z0-9_]+", name):
                raise SequenceError(f"{src}: transform name {name!r} must be letters, digits or _")
            T = np.asarray(T, dtype=float)
            if T.shape == (4, 4):
                T = np.broadcast_to(T, (n, 4, 4)).copy()
            if T.shape != (n, 4, 4):
                raise SequenceError(f"{src}: transform {name!r} must be (n={n}, 4, 4), got {T.shape}")
            tr[name] = T
        self.transforms = tr
        st = {}
        for name in tr:
            s = dict(self.transform_status).get(name)
            s = np.full(n, "OK", dtype=object) if s is None else np.asarray(s, dtype=object).reshape(-1)
            if s.shape != (n,):
                raise SequenceError(f"{src}: status of {name!r} must have n={n} entries, got {s.shape}")
            st[name] = s
        extra = set(dict(self.transform_status)) - set(tr)
        if extra:
            raise SequenceError(f"{src}: status given for unknown transform(s) {sorted(extra)}")
        self.transform_status = st
        ts = np.full(n, np.nan) if self.timestamps is None else np.asarray(self.timestamps, float).reshape(-1)
        if ts.shape != (n,):
            raise SequenceError(f"{src}: timestamps must have n={n} entries, got {ts.shape}")
        self.timestamps = ts
        sp = np.asarray(self.pixel_spacing, dtype=float).reshape(-1)
        if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
            raise SequenceError(f"{src}: pixel_spacing must be 2 values > 0 (m), got {sp}")
        self.pixel_spacing = sp
        im = np.full(n, "OK", dtype=object) if self.image_status is None else np.asarray(self.image_status, dtype=object).reshape(-1)
        if im.shape != (n,):
            raise SequenceError(f"{src}: image_status must have n={n} entries, got {im.shape}")
        self.image_status = im
        ff = list(self.frame_fields) if self.frame_fields else [{} for _ in range(n)]
        if len(ff) != n:
            raise SequenceError(f"{src}: frame_fields must have n={n} entries, got {len(ff)}")
        self.frame_fields = [dict(d) for d in ff]
        self.header = {str(k): str(v) for k, v in dict(self.header).items()}

    # -- geometry --------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return self.frames.shape[0]

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) = (number of columns u, number of rows v)."""
        return self.frames.shape[2], self.frames.shape[1]

    def valid(self, name: str) -> np.ndarray:
        """Frames (n,) bool whose transform ``name`` has status OK (direct transforms only)."""
        if name not in self.transform_status:
            raise KeyError(f"{self.source}: no transform {name!r}; has {sorted(self.transforms)}")
        return np.array([str(s).upper() == "OK" for s in self.transform_status[name]])

    def transform(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame transform ``"AToB"`` (n, 4, 4, m) and its validity (n,) bool.

        Stored directly, stored inverted (``"BToA"``), or chained through the frames the
        other transforms connect (e.g. ``ProbeToReference`` from ``ProbeToTracker`` and
        ``ReferenceToTracker``); a frame is valid when every link is OK.
        """
        if name in self.transforms:
            return self.transforms[name].copy(), self.valid(name)
        frm, to = _split_name(name, self.source)
        edges: dict[str, list[tuple[str, str, bool]]] = {}
        for tname in self.transforms:
            try:
                a, b = _split_name(tname, self.source)
            except SequenceError:
                continue
            edges.setdefault(a, []).append((b, tname, False))  # a → b uses T_b_a = tname
            edges.setdefault(b, []).append((a, tname, True))
        # breadth-first search from `frm` to `to`
        prev: dict[str, tuple[str, str, bool] | None] = {frm: None}
        q = deque([frm])
        while q:
            a = q.popleft()
            if a == to:
                break
            for b, tname, inverted in edges.get(a, []):
                if b not in prev:
                    prev[b] = (a, tname, inverted)
                    q.append(b)
        if to not in prev:
            raise KeyError(f"{self.source}: cannot form {name!r} from the transforms "
                           f"{sorted(self.transforms)}")
        n = self.n_frames
        T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        ok = np.ones(n, bool)
        node = to
        while prev[node] is not None:
            a, tname, inverted = prev[node]
            M = self.transforms[tname]
            # T currently maps `node` → `to`; prepend the link a → node.
            good = np.all(np.isfinite(M.reshape(n, -1)), axis=1) & (np.abs(np.linalg.det(
                np.where(np.isfinite(M), M, 0.0))) > 1e-300)
            if inverted:
                link = np.full_like(M, np.nan)
                link[good] = np.linalg.inv(M[good])
            else:
                link = M
            T = T @ link
            ok &= self.valid(tname) & good
            node = a
        return T, ok

    def copy(self) -> "Sequence":
        return Sequence(self.frames.copy(), {k: v.copy() for k, v in self.transforms.items()},
                        {k: v.copy() for k, v in self.transform_status.items()},
                        self.timestamps.copy(), self.pixel_spacing.copy(), self.image_status.copy(),
                        dict(self.header), [dict(d) for d in self.frame_fields], self.source)

    def __repr__(self) -> str:
        n, H, W = self.frames.shape
        sp = self.pixel_spacing * 1e3
        return (f"Sequence({n} frames of {W}×{H} {self.frames.dtype}, pixel {sp[0]:.3g}×{sp[1]:.3g} mm, "
                f"transforms {sorted(self.transforms)}, source={self.source!r})")


def _split_name(name: str, src: str = "") -> tuple[str, str]:
    parts = _SPLIT_RE.split(name)
    if len(parts) != 2 or not parts[0] or not parts[1]:
        raise SequenceError(f"{src}: transform name {name!r} is not of the form 'FromToTo' "
                            "(e.g. 'ProbeToReference')")
    return parts[0], parts[1]


class SequenceRecorder:
    """Collects frames for an experiment log, then :meth:`sequence` / :meth:`write`.

    ``append(image, transforms={"ProbeToReference": T}, timestamp=t)`` with images
    ``[v, u]`` (all of one shape and dtype) and 4×4 transforms in m.
    """

    def __init__(self, pixel_spacing=(1e-3, 1e-3), header: dict | None = None, dtype=None):
        self.pixel_spacing = np.asarray(pixel_spacing, dtype=float)
        self.header = dict(header or {})
        self.dtype = None if dtype is None else np.dtype(dtype)
        self._frames: list[np.ndarray] = []
        self._tr: dict[str, list] = {}
        self._st: dict[str, list] = {}
        self._ts: list[float] = []

    def __len__(self) -> int:
        return len(self._frames)

    def append(self, image, transforms: dict | None = None, timestamp: float | None = None,
               status: dict | None = None) -> None:
        im = np.asarray(image)
        if im.ndim != 2:
            raise SequenceError(f"frame {len(self)}: image must be 2-D [v, u], got shape {im.shape}")
        if self.dtype is not None:
            im = im.astype(self.dtype)
        if self._frames and (im.shape != self._frames[0].shape or im.dtype != self._frames[0].dtype):
            raise SequenceError(f"frame {len(self)}: image {im.shape} {im.dtype} differs from the first "
                                f"{self._frames[0].shape} {self._frames[0].dtype}")
        k = len(self._frames)
        transforms = dict(transforms or {})
        status = dict(status or {})
        for name in set(self._tr) | set(transforms):
            if name not in self._tr:
                self._tr[name] = [np.full((4, 4), np.nan)] * k
                self._st[name] = ["MISSING"] * k
            T = transforms.get(name)
            if T is None:
                self._tr[name].append(np.full((4, 4), np.nan))
                self._st[name].append("MISSING")
            else:
                T = np.asarray(T, dtype=float)
                if T.shape != (4, 4):
                    raise SequenceError(f"frame {k}: transform {name!r} must be 4×4, got {T.shape}")
                self._tr[name].append(T.copy())
                self._st[name].append(status.get(name, "OK" if np.all(np.isfinite(T)) else "INVALID"))
        self._frames.append(im.copy())
        self._ts.append(np.nan if timestamp is None else float(timestamp))

    def sequence(self) -> Sequence:
        if not self._frames:
            raise SequenceError("the recorder holds no frame")
        return Sequence(np.stack(self._frames), {k: np.stack(v) for k, v in self._tr.items()},
                        {k: np.array(v, dtype=object) for k, v in self._st.items()},
                        np.array(self._ts), self.pixel_spacing, None, self.header)

    def write(self, path, compress: bool = True) -> Path:
        return write_sequence(path, self.sequence(), compress=compress)


# ---------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------
def _suffix(path: Path) -> str:
    return path.suffix.lower()


def _orient_to_mf(frames: np.ndarray, orientation: str, src: str) -> np.ndarray:
    o = (orientation or "MF").strip().upper()
    if len(o) < 2 or o[0] not in "MU" or o[1] not in "FN":
        raise SequenceError(f"{src}: UltrasoundImageOrientation {orientation!r} not understood "
                            "(expected MF, MN, UF or UN, optionally followed by A/D)")
    if o[0] == "U":
        frames = frames[:, :, ::-1]
    if o[1] == "N":
        frames = frames[:, ::-1, :]
    return np.ascontiguousarray(frames)


def _build(frames, fields: dict, header: dict, spacing_mm, src: str, orientation: str) -> Sequence:
    n = frames.shape[0]
    per_frame: list[dict[str, str]] = [{} for _ in range(n)]
    for key, value in fields.items():
        m = _FRAME_RE.match(key)
        if not m:
            continue
        i = int(m.group(1))
        if 0 <= i < n:
            per_frame[i][m.group(2)] = str(value).strip()
    names = sorted({k[: -len("Transform")] for d in per_frame for k in d
                    if k.endswith("Transform") and len(k) > len("Transform")})
    transforms, status = {}, {}
    for name in names:
        T = np.full((n, 4, 4), np.nan)
        st = np.full(n, "MISSING", dtype=object)
        for i, d in enumerate(per_frame):
            txt = d.pop(name + "Transform", None)
            s = d.pop(name + "TransformStatus", None)
            if txt is None:
                continue
            try:
                vals = np.array(txt.split(), dtype=float)
            except ValueError:
                raise SequenceError(f"{src}: frame {i}: {name}Transform is not 16 numbers: {txt!r}") from None
            if vals.size != 16:
                raise SequenceError(f"{src}: frame {i}: {name}Transform has {vals.size} numbers, expected 16")
            T[i] = matrix_from_plus(vals.reshape(4, 4), name)
            st[i] = "OK" if s is None else s
        transforms[name], status[name] = T, st
    ts = np.full(n, np.nan)
    img_status = np.full(n, "OK", dtype=object)
    for i, d in enumerate(per_frame):
        t = d.pop("Timestamp", None)
        if t is not None:
            try:
                ts[i] = float(t)
            except ValueError:
                raise SequenceError(f"{src}: frame {i}: Timestamp {t!r} is not a number") from None
        s = d.pop("ImageStatus", None)
        if s is not None:
            img_status[i] = s
    orient = header.get("UltrasoundImageOrientation", "MF")
    if orientation == "MF":
        frames = _orient_to_mf(frames, orient, src)
        header["UltrasoundImageOrientation"] = "MF" + orient.strip()[2:]
    sp = np.asarray(spacing_mm, dtype=float)[:2] * 1e-3
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise SequenceError(f"{src}: pixel spacing must be > 0, file says {(sp * 1e3).tolist()} mm")
    return Sequence(frames, transforms, status, ts, sp, img_status, header, per_frame, src)


def _read_mha(path: Path, orientation) -> Sequence:
    import SimpleITK as sitk

    src = str(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(src)
    try:
        img = reader.Execute()
    except RuntimeError as exc:
        last = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unknown error"
        raise SequenceError(f"{src}: unreadable ({last})") from None
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise SequenceError(f"{src}: {img.GetNumberOfComponentsPerPixel()} components per pixel; "
                            "scalar (grey-level) frames are expected")
    arr = sitk.GetArrayFromImage(img)
    if img.GetDimension() == 2:
        arr = arr[None]
    elif img.GetDimension() != 3:
        raise SequenceError(f"{src}: a sequence of 2-D frames is expected, the file is {img.GetDimension()}-D")
    fields, header = {}, {}
    for k in img.GetMetaDataKeys():
        if k.startswith("ITK_") or k.startswith("NRRD_"):
            continue
        v = img.GetMetaData(k)
        if k.startswith("Seq_Frame"):
            fields[k] = v
        elif k.lower() not in _MHA_STRUCTURAL:
            header[k] = v.strip()
    return _build(arr, fields, header, img.GetSpacing(), src, orientation)


def _read_nrrd(path: Path, orientation) -> Sequence:
    try:
        import nrrd
    except ImportError:
        raise SequenceError(f"{path}: reading NRRD sequences needs the 'pynrrd' package "
                            "(pip install pynrrd)") from None
    src = str(path)
    try:
        data, hdr = nrrd.read(src, index_order="C")
    except Exception as exc:  # pynrrd raises its own NRRDError and OSError subclasses
        raise SequenceError(f"{src}: unreadable NRRD ({exc})") from None
    kinds = [str(k).lower() for k in hdr.get("kinds", [])]
    if data.ndim == 2:
        data = data[None]
    if data.ndim != 3:
        raise SequenceError(f"{src}: a sequence of 2-D frames is expected, the NRRD has {data.ndim} axes "
                            f"(kinds {kinds})")
    if kinds and kinds[0] == "vector":
        raise SequenceError(f"{src}: vector (colour) frames are not supported")
    # spacing of the two image axes (file order: u then v)
    sp = [1.0, 1.0]
    if "space directions" in hdr:
        dirs = np.asarray(hdr["space directions"], dtype=float)
        for a in range(min(2, dirs.shape[0])):
            if np.all(np.isfinite(dirs[a])):
                sp[a] = float(np.linalg.norm(dirs[a]))
    elif "spacings" in hdr:
        s = np.asarray(hdr["spacings"], dtype=float)
        sp = [float(x) if np.isfinite(x) else 1.0 for x in s[:2]]
    fields, header = {}, {}
    for k, v in hdr.items():
        if k.startswith("Seq_Frame"):
            fields[k] = v
        elif k.lower() not in _NRRD_STRUCTURAL:
            header[k] = str(v).strip()
    return _build(np.ascontiguousarray(data), fields, header, sp, src, orientation)


def read_sequence(path, orientation: str | None = "MF") -> Sequence:
    """Read a PLUS sequence (``.igs.mha``, ``.seq.mha``, ``.mhd``, ``.seq.nrrd``, ``.nhdr``).

    Parameters
    ----------
    path : file name.
    orientation : ``"MF"`` (default) flips the frames to PLUS's working orientation as
        ``UltrasoundImageOrientation`` requires; ``None`` keeps them as stored.

    Returns
    -------
    :class:`Sequence` with transforms in m, spacing in m, timestamps in s.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: no such file")
    if not path.is_file():
        raise SequenceError(f"{path}: not a regular file")
    if orientation not in ("MF", None):
        raise SequenceError(f"orientation must be 'MF' or None, got {orientation!r}")
    suf = _suffix(path)
    if suf in (".mha", ".mhd"):
        return _read_mha(path, orientation)
    if suf in (".nrrd", ".nhdr"):
        return _read_nrrd(path, orientation)
    raise SequenceError(f"{path}: unsupported sequence file type {suf!r}; expected one of "
                        f"{', '.join(SEQUENCE_SUFFIXES)} (e.g. .igs.mha, .seq.nrrd)")


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------
def _fmt(x: float) -> str:
    return repr(float(x)) if np.isfinite(x) else "nan"


def _matrix_text(M) -> str:
    return " ".join(_fmt(x) for x in np.asarray(M, float).reshape(-1))


def _check_text(what: str, text: str, nrrd: bool) -> str:
    text = str(text)
    if "\n" in text or "\r" in text:
        raise SequenceError(f"{what}: a header value cannot hold a line break: {text!r}")
    if nrrd and "#" in text:
        raise SequenceError(f"{what}: PLUS drops NRRD header lines that contain '#': {text!r}")
    return text


def _frame_lines(seq: Sequence, nrrd: bool) -> list[tuple[str, str]]:
    out = []
    for i in range(seq.n_frames):
        p = f"Seq_Frame{i:04d}_"
        for name in sorted(seq.transforms):
            st = str(seq.transform_status[name][i])
            T = seq.transforms[name][i]
            if st.upper() == "MISSING" or not np.all(np.isfinite(T)):
                if st.upper() == "MISSING":
                    continue
                T = np.eye(4)
            out.append((p + name + "Transform", _matrix_text(matrix_to_plus(T, name))))
            out.append((p + name + "TransformStatus", _check_text(f"frame {i} {name} status", st, nrrd)))
        if np.isfinite(seq.timestamps[i]):
            out.append((p + "Timestamp", _fmt(seq.timestamps[i])))
        out.append((p + "ImageStatus", _check_text(f"frame {i} image status", seq.image_status[i], nrrd)))
        for k, v in seq.frame_fields[i].items():
            if not re.fullmatch(r"[A-Za-z0-9_]+", str(k)):
                raise SequenceError(f"frame {i}: field name {k!r} must be letters, digits or _")
            out.append((p + str(k), _check_text(f"frame {i} field {k}", v, nrrd)))
    return out


def _header_fields(seq: Sequence, structural: set, nrrd: bool) -> dict[str, str]:
    hdr = {"UltrasoundImageOrientation": "MF", "UltrasoundImageType": "BRIGHTNESS"}
    for k, v in seq.header.items():
        if k.lower() in structural or k.startswith("Seq_Frame"):
            continue
        if not re.fullmatch(r"[A-Za-z0-9_]+", k):
            raise SequenceError(f"header field name {k!r} must be letters, digits or _")
        hdr[k] = _check_text(f"header field {k}", v, nrrd)
    return hdr


def _write_mha(path: Path, seq: Sequence, compress: bool) -> None:
    frames = np.ascontiguousarray(seq.frames)
    dt = frames.dtype.newbyteorder("<") if frames.dtype.byteorder == ">" else frames.dtype
    raw = frames.astype(dt, copy=False).tobytes()
    data = zlib.compress(raw, 6) if compress else raw
    n, H, W = frames.shape
    sp = seq.pixel_spacing * 1e3
    lines = [
        ("ObjectType", "Image"), ("NDims", "3"), ("AnatomicalOrientation", "RAI"),
        ("BinaryData", "True"), ("BinaryDataByteOrderMSB", "False"),
        ("CenterOfRotation", "0 0 0"), ("CompressedData", "True" if compress else "False"),
    ]
    if compress:
        lines.append(("CompressedDataSize", str(len(data))))
    lines += [
        ("DimSize", f"{W} {H} {n}"), ("Kinds", "domain domain list"),
        ("ElementSpacing", f"{_fmt(sp[0])} {_fmt(sp[1])} 1"),
        ("ElementType", _MET_NAMES[np.dtype(frames.dtype)]), ("Offset", "0 0 0"),
        ("TransformMatrix", "1 0 0 0 1 0 0 0 1"),
    ]
    lines += list(_header_fields(seq, _MHA_STRUCTURAL, False).items())
    lines += _frame_lines(seq, False)
    lines.append(("ElementDataFile", "LOCAL"))
    text = "".join(f"{k} = {v}\n" for k, v in lines)
    with open(path, "wb") as f:
        f.write(text.encode("ascii", errors="strict"))
        f.write(data)


def _write_nrrd(path: Path, seq: Sequence, compress: bool) -> None:
    try:
        import nrrd
    except ImportError:
        raise SequenceError(f"{path}: writing NRRD sequences needs the 'pynrrd' package "
                            "(pip install pynrrd)") from None
    sp = seq.pixel_spacing * 1e3
    hdr = {
        "kinds": ["domain", "domain", "list"],
        "space dimension": 2,
        "space directions": np.array([[sp[0], 0.0], [0.0, sp[1]], [np.nan, np.nan]]),
        "space origin": np.zeros(2),
        "endian": "little",
        "encoding": "gzip" if compress else "raw",
    }
    hdr.update(_header_fields(seq, _NRRD_STRUCTURAL, True))
    hdr.update(dict(_frame_lines(seq, True)))
    frames = np.ascontiguousarray(seq.frames)
    if frames.dtype.byteorder == ">":
        frames = frames.astype(frames.dtype.newbyteorder("<"))
    nrrd.write(str(path), frames, hdr, index_order="C")


def write_sequence(path, seq: Sequence, compress: bool = True) -> Path:
    """Write ``seq`` as a PLUS sequence file: MetaImage (``.mha``, e.g. ``.igs.mha``) or NRRD
    (``.nrrd``, e.g. ``.seq.nrrd``), with per-frame transforms in mm, their status,
    timestamps and image status, ``UltrasoundImageOrientation = MF``. Returns the path."""
    path = Path(path)
    if not isinstance(seq, Sequence):
        raise SequenceError(f"{path}: expected a Sequence, got {type(seq).__name__}")
    suf = _suffix(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suf == ".mha":
        _write_mha(path, seq, compress)
    elif suf == ".nrrd":
        _write_nrrd(path, seq, compress)
    else:
        raise SequenceError(f"{path}: cannot write {suf!r}; use .mha (.igs.mha, .seq.mha) or .nrrd (.seq.nrrd)")
    return path


# ---------------------------------------------------------------------------------------
# reconstruction
# ---------------------------------------------------------------------------------------
@njit(cache=True)
def _splat_nearest(img, A, u_lo, v_lo, u_hi, v_hi, acc, wsum):
    """Add pixel values of ``img`` [v, u] to the nearest voxel; ``A`` (3, 4) maps
    (u, v, 0, 1) to continuous voxel index (i, j, k)."""
    nz, ny, nx = acc.shape
    for v in range(v_lo, v_hi):
        bx = A[0, 1] * v + A[0, 3]
        by = A[1, 1] * v + A[1, 3]
        bz = A[2, 1] * v + A[2, 3]
        for u in range(u_lo, u_hi):
            i = int(np.floor(A[0, 0] * u + bx + 0.5))
            j = int(np.floor(A[1, 0] * u + by + 0.5))
            k = int(np.floor(A[2, 0] * u + bz + 0.5))
            if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                acc[k, j, i] += img[v, u]
                wsum[k, j, i] += 1.0


@njit(cache=True)
def _splat_linear(img, A, u_lo, v_lo, u_hi, v_hi, acc, wsum):
    """Trilinear splatting: each pixel spreads over its 8 neighbouring voxels."""
    nz, ny, nx = acc.shape
    for v in range(v_lo, v_hi):
        bx = A[0, 1] * v + A[0, 3]
        by = A[1, 1] * v + A[1, 3]
        bz = A[2, 1] * v + A[2, 3]
        for u in range(u_lo, u_hi):
            x = A[0, 0] * u + bx
            y = A[1, 0] * u + by
            z = A[2, 0] * u + bz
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
        ``ImageToProbe`` with its top three rows ÷ 1000). ``None``: the centred probe frame
        of this project with the sequence's pixel spacing (:func:`image_to_probe_centered`).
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
        Clip rectangle of the image used (default: whole image).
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
    if image_to_probe is None:
        M = image_to_probe_centered(W, H, sequence.pixel_spacing)
    else:
        M = np.asarray(image_to_probe, dtype=float)
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise SequenceError(f"image_to_probe must be a finite 4×4 matrix (m per pixel), got shape {M.shape}")
        scale = np.linalg.norm(M[:3, :2], axis=0)
        if np.any(scale <= 0) or np.any(scale > 0.05):
            raise SequenceError(f"image_to_probe scales pixels by {scale * 1e3} mm; expected metres per "
                                "pixel (a PLUS ImageToProbe in mm must be divided by 1000: see matrix_from_plus)")
    sp = np.broadcast_to(np.asarray(spacing, dtype=float).reshape(-1), (3,)).astype(float)
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise SequenceError(f"spacing must be > 0 (m), got {spacing!r}")
    if clip is None:
        u_lo, v_lo, u_hi, v_hi = 0, 0, W, H
    else:
        cu, cv, cw, ch = (int(x) for x in clip)
        u_lo, v_lo = max(cu, 0), max(cv, 0)
        u_hi, v_hi = min(cu + cw, W), min(cv + ch, H)
        if u_hi <= u_lo or v_hi <= v_lo:
            raise SequenceError(f"clip {tuple(clip)} leaves no pixel of the {W}×{H} image")
    use = ok & np.array([str(s).upper() == "OK" for s in sequence.image_status])
    use &= np.all(np.isfinite(T_ref_probe.reshape(sequence.n_frames, -1)), axis=1)
    if frames is not None:
        sel = np.zeros(sequence.n_frames, bool)
        f = np.asarray(frames)
        if f.dtype == bool:
            if f.shape != (sequence.n_frames,):
                raise SequenceError(f"frames mask must have {sequence.n_frames} entries, got {f.shape}")
            sel = f
        else:
            if f.size and (f.min() < -sequence.n_frames or f.max() >= sequence.n_frames):
                raise SequenceError(f"frames indices must be in [0, {sequence.n_frames}), got {f.min()}..{f.max()}")
            sel[f] = True
        use &= sel
    idx = np.flatnonzero(use)
    if idx.size == 0:
        raise SequenceError(f"{src}: no frame with a valid {probe}To{ref} transform and image to reconstruct")
    T_ref_img = T_ref_probe[idx] @ M
    corners = np.array([[u_lo, v_lo, 0, 1], [u_hi - 1, v_lo, 0, 1],
                        [u_lo, v_hi - 1, 0, 1], [u_hi - 1, v_hi - 1, 0, 1]], dtype=float).T
    pts = np.einsum("fij,jc->fci", T_ref_img[:, :3, :], corners).reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    shape_xyz = np.floor((hi - lo) / sp + 1e-9).astype(np.int64) + 1
    nvox = float(np.prod(shape_xyz))
    if nvox > max_voxels:
        raise SequenceError(f"{src}: the sweep spans {(hi - lo) * 1e3} mm, {shape_xyz.tolist()} voxels at "
                            f"{sp * 1e3} mm ({nvox:.3g} > max_voxels={max_voxels:.3g}); use a larger spacing")
    nx, ny, nz = (int(s) for s in shape_xyz)
    acc = np.zeros((nz, ny, nx), dtype=np.float64)
    wsum = np.zeros((nz, ny, nx), dtype=np.float64)
    to_index = np.eye(4)
    to_index[:3, :3] = np.diag(1.0 / sp)
    to_index[:3, 3] = -lo / sp
    kernel = _splat_nearest if interpolation == "nearest" else _splat_linear
    for n_i, f in enumerate(idx):
        A = np.ascontiguousarray((to_index @ T_ref_img[n_i])[:3, :])
        img = np.ascontiguousarray(sequence.frames[f], dtype=np.float32)
        kernel(img, A, u_lo, v_lo, u_hi, v_hi, acc, wsum)
    known = wsum > 1e-12
    values = np.zeros_like(acc)
    np.divide(acc, wsum, out=values, where=known)
    if fill_holes and int(fill_holes) > 0:
        values, known = _fill_holes(values, known, int(fill_holes))
    vol = Volume(values.astype(np.float32), sp, origin=lo, direction=np.eye(3),
                 source=f"{src} (reconstructed in {ref})")
    return (vol, known) if return_mask else vol
