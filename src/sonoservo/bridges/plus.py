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

Reading MetaImage is done here (the header is text up to ``ElementDataFile``; SimpleITK
refuses PLUS's tracker buffers, ``DimSize = 0 0 n`` with ``ElementType = MET_OTHER``, and does
not name a missing data file); reading NRRD goes through ``pynrrd``. What PLUS's readers do is
done here too: ``UltrasoundImageOrientation`` (NRRD: ``ultrasound image orientation``) flips
the pixels to ``MF`` — line-major codes (``FM``, ``NM``, …, RF data) are flipped to ``FM`` and
transposed, so that rows are depth (:func:`~sonoservo.bridges.plus_sequence.orient_frames`);
the image status of a frame is ``ImageStatus`` (NRRD: ``Status``); a transform without its
``…TransformStatus`` is ``INVALID``; frames without pixels (tracker buffers, calibration
recordings, orientation ``XX``) keep their transforms; ``Kinds`` must say a list of 2-D frames
(a 3-D volume is refused, naming :func:`~sonoservo.imaging.volume.load_volume`).

>>> import tempfile, pathlib
>>> seq = Sequence(np.arange(6, dtype=np.uint8).reshape(1, 2, 3), header={"UltrasoundImageOrientation": "UN"})
>>> path = write_sequence(pathlib.Path(tempfile.mkdtemp()) / "un.seq.nrrd", seq)
>>> read_sequence(path).frames[0].tolist()          # flipped to MF on reading
[[5, 4, 3], [2, 1, 0]]
>>> read_sequence(path, orientation=None).header["UltrasoundImageOrientation"]
'UN'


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
    _MET_TYPES,
    Sequence,
    SequenceError,
    image_to_probe_centered,
    matrix_from_plus,
    matrix_to_plus,
    orient_frames,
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


#: the header names of PLUS's NRRD flavour → the MetaImage names this module keeps
_NRRD_NAMES = {"ultrasound image orientation": "UltrasoundImageOrientation",
               "ultrasound image type": "UltrasoundImageType"}
_VOLUME_HINT = ("; load a volume with sonoservo.imaging.volume.load_volume (or --volume FILE)")


def _check_kinds(kinds: list[str], ndim: int, src: str, field: str) -> None:
    """Refuse what is not a list of 2-D frames: a 3-D volume, a sequence of volumes, colour."""
    k = [x.lower() for x in kinds]
    if "vector" in k:
        raise SequenceError(f"{src}: {field} {' '.join(kinds)}: vector (colour) frames are not supported; "
                            "scalar (grey-level) frames are expected")
    dom = k.count("domain")
    if ndim == 3 and k and (dom == 3 or k[2] not in ("list", "time")):
        raise SequenceError(f"{src}: {field} {' '.join(kinds)}: a 3-D volume, not a sequence of 2-D frames "
                            f"(expected 'domain domain list')" + _VOLUME_HINT)
    if ndim >= 4:
        raise SequenceError(f"{src}: {ndim} axes ({field} {' '.join(kinds) or 'not given'}): a sequence of "
                            "3-D volumes is not supported; a sequence of 2-D frames is expected")


def _build(frames, fields: dict, header: dict, spacing_mm, src: str, orientation: str,
           status_key: str = "ImageStatus") -> Sequence:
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
            st[i] = "INVALID" if s is None else s   # PLUS: a transform without its status is invalid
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
        s = d.pop(status_key, None)
        if s is not None:
            img_status[i] = s
    sp = np.asarray(spacing_mm, dtype=float)[:2] * 1e-3
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise SequenceError(f"{src}: pixel spacing must be > 0, file says {(sp * 1e3).tolist()} mm")
    if orientation == "MF":
        o_file = header.get("UltrasoundImageOrientation", "MF")
        frames, header["UltrasoundImageOrientation"] = orient_frames(frames, o_file, src)
        if frames.size and o_file.strip().upper()[:1] in ("F", "N"):   # line-major: transposed
            sp = sp[::-1]
    return Sequence(frames, transforms, status, ts, sp, img_status, header, per_frame, src)


def _mha_header(path: Path) -> tuple[dict, int]:
    """The MetaImage header fields (in file order) and the offset of the data after it."""
    fields: dict[str, str] = {}
    with open(path, "rb") as f:
        while True:
            raw = f.readline()
            if not raw:
                raise SequenceError(f"{path}: not a MetaImage file: no ElementDataFile line ends the header")
            line = raw.decode("latin-1").strip()
            if not line:
                continue
            key, sep, value = line.partition("=")
            if not sep:
                raise SequenceError(f"{path}: not a MetaImage header line (expected 'Key = value'): {line[:80]!r}")
            key = key.strip()
            fields[key] = value.strip()
            if key.lower() == "elementdatafile":
                return fields, f.tell()
            if len(fields) == 1 and key.lower() not in ("objecttype", "ndims"):
                raise SequenceError(f"{path}: not a MetaImage file (it starts with {key!r}, expected "
                                    "ObjectType or NDims)")


def _mha_ints(path, hdr: dict, key: str, n: int | None = None) -> list[int]:
    text = hdr.get(key)
    try:
        vals = [int(x) for x in str(text).split()]
    except ValueError:
        vals = []
    if text is None or not vals or (n is not None and len(vals) != n) or min(vals) < 0:
        raise SequenceError(f"{path}: {key} = {text!r}: expected {n or 'some'} whole numbers ≥ 0")
    return vals


def _mha_pixels(path: Path, hdr: dict, offset: int, count: int, dtype: np.dtype) -> np.ndarray:
    """``count`` pixels of ``dtype`` from the MetaImage data (local or ElementDataFile)."""
    name = hdr.get("ElementDataFile", "LOCAL")
    if name.upper() == "LOCAL":
        data_path, start = path, offset
    elif name.upper().startswith("LIST") or "%" in name or " " in name:
        raise SequenceError(f"{path}: ElementDataFile = {name}: a list of data files is not supported; "
                            "expected LOCAL or one file name")
    else:
        data_path, start = (path.parent / name), int(hdr.get("HeaderSize", "0") or 0)
        if not data_path.is_file():
            raise SequenceError(f"{path}: ElementDataFile = {name}: the data file {data_path} does not exist")
    nbytes = count * dtype.itemsize
    with open(data_path, "rb") as f:
        f.seek(start)
        raw = f.read()
    if hdr.get("CompressedData", "False").strip().lower() == "true":
        try:
            raw = zlib.decompressobj().decompress(raw, nbytes + 1)
        except zlib.error as exc:
            raise SequenceError(f"{data_path}: CompressedData = True but the data does not inflate ({exc})") from None
    if len(raw) < nbytes:
        raise SequenceError(f"{data_path}: {len(raw)} bytes of pixel data, expected {nbytes} "
                            f"(DimSize {hdr.get('DimSize')}, {hdr.get('ElementType')}): the file is cut short")
    return np.frombuffer(raw[:nbytes], dtype=dtype).astype(dtype.newbyteorder("="), copy=True)


def _read_mha(path: Path, orientation) -> Sequence:
    src = str(path)
    hdr, offset = _mha_header(path)
    nd = _mha_ints(path, hdr, "NDims", 1)[0]
    dims = _mha_ints(path, hdr, "DimSize", nd)
    kinds = hdr.get("Kinds", "").split()
    frames_given = any(k.startswith("Seq_Frame") for k in hdr)
    if nd not in (2, 3):
        raise SequenceError(f"{src}: NDims = {nd} (Kinds {' '.join(kinds) or 'not given'}): a sequence of 2-D "
                            "frames is expected (NDims = 3, Kinds = domain domain list)")
    if kinds and len(kinds) != nd:
        raise SequenceError(f"{src}: Kinds = {' '.join(kinds)}: {len(kinds)} entries for NDims = {nd}")
    _check_kinds(kinds, nd, src, "Kinds")
    if nd == 3 and dims[2] > 1 and not frames_given:   # PLUS writes 'Kinds = domain domain list' on volumes too
        raise SequenceError(f"{src}: a 3-D image ({' × '.join(map(str, dims))}) without per-frame fields "
                            "(Seq_Frame…): a volume (e.g. a reconstruction), not a PLUS sequence" + _VOLUME_HINT)
    channels = int(hdr.get("ElementNumberOfChannels", "1") or 1)
    if channels != 1:
        raise SequenceError(f"{src}: ElementNumberOfChannels = {channels}; scalar (grey-level) frames are expected")
    W, H = dims[0], dims[1]
    n = dims[2] if nd == 3 else 1
    et = hdr.get("ElementType", "")
    if W * H == 0:       # a tracker buffer: transforms, no pixels (PLUS writes MET_OTHER or any type)
        dtype = np.dtype(_MET_TYPES.get(et, np.uint8))
        arr = np.zeros((n, H, W), dtype)
    else:
        if et not in _MET_TYPES:
            raise SequenceError(f"{src}: ElementType = {et!r}: expected one of {', '.join(_MET_TYPES)}")
        dtype = np.dtype(_MET_TYPES[et]).newbyteorder(
            ">" if hdr.get("BinaryDataByteOrderMSB", "False").strip().lower() == "true" else "<")
        arr = _mha_pixels(path, hdr, offset, n * H * W, dtype).reshape(n, H, W)
    fields, header = {}, {}
    for k, v in hdr.items():
        if k.startswith("Seq_Frame"):
            fields[k] = v
        elif k.lower() not in _MHA_STRUCTURAL:
            header[k] = v
    sp = [float(x) for x in hdr.get("ElementSpacing", "1 1 1").split()[:2]] or [1.0, 1.0]
    return _build(arr, fields, header, sp, src, orientation)


def _nrrd_data_file(path: Path, hdr: dict) -> None:
    """A detached NRRD's data file must exist (named in the error)."""
    name = hdr.get("data file", hdr.get("datafile"))
    if name is None:
        return
    name = str(name).strip()
    if name.upper().startswith("LIST") or "%" in name or " " in name:
        raise SequenceError(f"{path}: data file: {name}: a list of data files is not supported")
    full = path.parent / name
    if not full.is_file():
        raise SequenceError(f"{path}: data file: {name}: the data file {full} does not exist")


def _read_nrrd(path: Path, orientation) -> Sequence:
    try:
        import nrrd
    except ImportError:
        raise SequenceError(f"{path}: reading NRRD sequences needs the 'pynrrd' package "
                            "(pip install pynrrd)") from None
    src = str(path)
    try:
        hdr = nrrd.read_header(src)
        sizes = [int(x) for x in hdr.get("sizes", [])]
        kinds = [str(k) for k in hdr.get("kinds", [])]
        _check_kinds(kinds, len(sizes), src, "kinds")
        if len(sizes) >= 2 and sizes[0] * sizes[1] == 0:   # a tracker buffer: no pixels to read
            data = np.zeros((sizes[2] if len(sizes) > 2 else 1, sizes[1], sizes[0]), np.uint8)
        else:
            _nrrd_data_file(path, hdr)
            data, hdr = nrrd.read(src, index_order="C")
    except SequenceError:
        raise
    except Exception as exc:  # pynrrd raises its own NRRDError and OSError subclasses
        raise SequenceError(f"{src}: unreadable NRRD ({exc})") from None
    if data.ndim == 2:
        data = data[None]
    if data.ndim != 3:
        raise SequenceError(f"{src}: a sequence of 2-D frames is expected, the NRRD has {data.ndim} axes "
                            f"(kinds {kinds})")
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
        elif k.lower() in _NRRD_NAMES:
            header[_NRRD_NAMES[k.lower()]] = str(v).strip()
        elif k.lower() not in _NRRD_STRUCTURAL:
            header[k] = str(v).strip()
    # PLUS's NRRD flavour names the image status of a frame "Status"
    return _build(np.ascontiguousarray(data), fields, header, sp, src, orientation, status_key="Status")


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
        # the image status of a frame: "ImageStatus" in MetaImage, "Status" in PLUS's NRRD flavour
        out.append((p + ("Status" if nrrd else "ImageStatus"),
                    _check_text(f"frame {i} image status", seq.image_status[i], nrrd)))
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
    if nrrd:   # PLUS's NRRD flavour names these two with spaces, in lower case
        back = {v: k for k, v in _NRRD_NAMES.items()}
        hdr = {back.get(k, k): v for k, v in hdr.items()}
    return hdr


def _write_mha(path: Path, seq: Sequence, compress: bool) -> None:
    frames = np.ascontiguousarray(seq.frames)
    dt = frames.dtype.newbyteorder("<") if frames.dtype.byteorder == ">" else frames.dtype
    raw = frames.astype(dt, copy=False).tobytes()
    compress = compress and len(raw) > 0   # a tracker buffer (no pixels): nothing to compress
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
