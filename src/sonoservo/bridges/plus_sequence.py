"""The tracked image sequence of a PLUS file in SI units (:class:`Sequence`), its errors, and
the unit conversions at the PLUS boundary (:func:`matrix_from_plus`, :func:`matrix_to_plus`)
and this project's pixel → probe map (:func:`image_to_probe_centered`). Reading and writing
the files is :mod:`sonoservo.bridges.plus`, whose docstring describes the formats.
"""

from __future__ import annotations

import re
from collections import deque
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Sequence",
    "SequenceError",
    "image_to_probe_centered",
    "orient_frames",
    "matrix_from_plus",
    "matrix_to_plus",
]

_SPLIT_RE = re.compile(r"(?<=[A-Za-z0-9])To(?=[A-Z])")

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
    """Pixel → probe map (4×4, m per pixel) of this project's probe frame (docs/MODEL.md §1, eq. 4):
    pixel (u, v) ↦ (s_x (u − u0), s_y (v − v0), 0) with (u0, v0) the image centre."""
    sx, sy = (float(s) for s in np.asarray(pixel_spacing, dtype=float).reshape(2))
    M = np.eye(4)
    M[0, 0], M[1, 1] = sx, sy
    M[0, 3] = -sx * (width - 1) / 2.0
    M[1, 3] = -sy * (height - 1) / 2.0
    return M


# ---------------------------------------------------------------------------------------
# image orientation (PLUS's US_IMAGE_ORIENTATION codes)
# ---------------------------------------------------------------------------------------
def orient_frames(frames: np.ndarray, orientation: str | None, src: str = "<array>") -> tuple[np.ndarray, str]:
    """Frames (n, rows, columns) stored in PLUS orientation ``orientation`` → PLUS's working
    orientation ``MF`` (marked side at u = 0, far from the transducer at the bottom, v = depth),
    and the orientation they are now in.

    B-mode codes (``MF``, ``MN``, ``UF``, ``UN``: columns then rows) are flipped as PLUS does;
    line-major codes (``FM``, ``NM``, ``FU``, ``NU``: columns along the depth, one scan line
    per row, as RF data is stored) are flipped to ``FM`` as PLUS does, then transposed, so that
    rows are depth here too. A third letter (``A``/``D``, the volume slice order) is kept.
    ``XX`` (unknown) is left as stored when the frames hold pixels (the returned code stays
    ``XX``); frames without pixels (a tracker buffer) need no orientation.

    >>> f = np.arange(6).reshape(1, 2, 3)
    >>> orient_frames(f, "UN")[0][0].tolist(), orient_frames(f, "UN")[1]
    ([[5, 4, 3], [2, 1, 0]], 'MF')
    >>> g, o = orient_frames(f, "NM")   # 2 scan lines of 3 samples, near→far reversed
    >>> g.shape, o, g[0, :, 0].tolist()
    ((1, 3, 2), 'MF', [2, 1, 0])
    """
    o = (orientation or "MF").strip().upper()
    if o == "XX" or frames.size == 0:
        return frames, (orientation or "MF").strip()
    a, b, rest = o[:1], o[1:2], o[2:]
    if a in ("M", "U") and b in ("F", "N") and rest in ("", "A", "D"):
        if a == "U":
            frames = frames[:, :, ::-1]
        if b == "N":
            frames = frames[:, ::-1, :]
        return np.ascontiguousarray(frames), "MF" + rest
    if a in ("F", "N") and b in ("M", "U") and rest in ("", "A", "D"):
        if a == "N":
            frames = frames[:, :, ::-1]
        if b == "U":
            frames = frames[:, ::-1, :]
        return np.ascontiguousarray(frames.transpose(0, 2, 1)), "MF" + rest
    raise SequenceError(f"{src}: UltrasoundImageOrientation {orientation!r} not understood (expected a PLUS "
                        "code: MF, MN, UF, UN (B-mode), FM, NM, FU, NU (line-major, e.g. RF), optionally "
                        "followed by A or D, or XX for unknown)")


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
        for name, T in tr.items():
            _check_rigid(src, name, T, self.valid(name))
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


#: the largest |RᵀR − I| of a tracked (rigid) transform, and of the normalised RᵀR of a pixel
#: transform (its columns the pixel spacing): rounding in the file, not a scale or a shear
RIGID_TOLERANCE = 1e-2


def _check_rigid(src: str, name: str, T: np.ndarray, ok: np.ndarray) -> None:
    """The frames of transform ``name`` whose status is OK hold a rigid motion (a pixel transform,
    ``Image…``: orthogonal columns of any length, the pixel spacing) with a last row (0, 0, 0, 1);
    else a SequenceError naming the file, the transform, the frame and what is wrong."""
    good = ok & np.all(np.isfinite(T.reshape(len(T), -1)), axis=1)
    if not good.any():
        return
    M = T[good]
    frames = np.flatnonzero(good)
    row = np.abs(M[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    R = M[:, :3, :3]
    G = np.einsum("nki,nkj->nij", R, R)
    if _pixel_domain(name):
        d = np.sqrt(np.maximum(np.einsum("nii->ni", G), 1e-300))
        dev = np.abs(G / d[:, :, None] / d[:, None, :] - np.eye(3)).max(axis=(1, 2))
        dev = np.where(np.abs(np.linalg.det(R)) > 0, dev, np.inf)
        what = "its columns are not orthogonal (a shear, or a singular matrix)"
    else:
        dev = np.where(np.linalg.det(R) > 0, np.abs(G - np.eye(3)).max(axis=(1, 2)), np.inf)
        what = "its rotation part is not a rotation (a scale, a shear or a reflection)"
    for bad, why in ((row > 1e-6, "its last row is not (0, 0, 0, 1)"), (dev > RIGID_TOLERANCE, what)):
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise SequenceError(f"{src}: transform {name!r}, frame {int(frames[k])}: {why} ({int(bad.sum())} "
                                f"frame(s) with status OK are so); fix the file's matrices or mark those frames' "
                                f"status INVALID")


def _split_name(name: str, src: str = "") -> tuple[str, str]:
    parts = _SPLIT_RE.split(name)
    if len(parts) != 2 or not parts[0] or not parts[1]:
        raise SequenceError(f"{src}: transform name {name!r} is not of the form 'FromToTo' "
                            "(e.g. 'ProbeToReference')")
    return parts[0], parts[1]
