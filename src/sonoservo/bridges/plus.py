"""PLUS toolkit sequence files: reading, writing and recording tracked image sequences.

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

The :class:`Sequence` itself and the unit conversions are in
:mod:`sonoservo.bridges.plus_sequence`, the freehand reconstruction (:func:`reconstruct_volume`)
in :mod:`sonoservo.bridges.reconstruct`; this module reads and writes the files and gathers
the public names.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import numpy as np

from sonoservo.bridges.plus_sequence import (
    _MET_NAMES,
    Sequence,
    SequenceError,
    image_to_probe_centered,
    matrix_from_plus,
    matrix_to_plus,
)
from sonoservo.bridges.reconstruct import reconstruct_volume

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
