"""Offline replay (``sonoservo replay``): the servo run on a recorded tracked sequence (PLUS
``.igs.mha`` / ``.seq.nrrd``, :func:`~sonoservo.bridges.plus.read_sequence`) as if it drove
the probe, without moving anything.

Each frame of the recording goes through the live loop's pipeline
(:mod:`sonoservo.tasks.live`): a sensor of external images
(:meth:`Sensor.for_images <sonoservo.features.sensor.Sensor.for_images>`: ROI, in-plane
pre-filter, on-line gradient estimator) and one :meth:`IntensityServo.step
<sonoservo.servo.servo.IntensityServo.step>` whose odometry is the recorded motion of the image
frame between frames, T_{k−1}⁻¹·T_k. The desired image is one frame of the recording
(``desired_frame``). The probe does not follow the commands: the recording shows the motion
that actually happened, and the trace sets the twist the law would have commanded beside it.

Poses. The image frame is this project's (docs/MODEL.md §1): origin at the image centre, x along
the columns u, y along the rows v (depth), z = x × y. Its pose in the reference frame comes from
the tracked transform (``transform``; default the first of ``ProbeToReference`` — chained, e.g.
through ``ReferenceToTracker`` —, ``ProbeToTracker``, ``ImageToReference``, ``ImageToTracker``
that the recording can form) and the pixel → probe calibration (``image_to_probe``, m per
pixel, PLUS's ImageToProbe with its top rows ÷ 1000; else the recording's own ``ImageToProbe``;
else the probe frame is taken as the centred image frame with ``pixel_spacing`` or the file's
spacing, which PLUS writes as 1 mm). With a calibration the pixel size is its column norms and
the frame its orthonormalised columns.

No open-loop start: the estimator learns gz from the recorded motion, and until it has a
sample the law has no elevation gradient (``law`` = 0 in the trace: L̂ᵀL̂ singular).

Trace (one row per frame, mm, deg, s; NaN where not defined) — :data:`REPLAY_COLUMNS`:
``frame``, ``time_s`` (from the first frame), ``used`` (image and pose valid), ``law`` (the
law gave a twist), ``visual_error`` (RMS grey levels), ``correlation`` (ρ(s, s*)), ``v*``/``w*``
the commanded twist (probe frame, mm/s, deg/s), ``m*`` the recorded motion from the previous
used frame as a twist (log(T_{k−1}⁻¹T_k)/Δt, the previous frame's axes), ``tx_mm``…``rz_deg``
the pose error to the desired frame's recorded pose (T*⁻¹T_k, θu), ``cos_goal`` the cosine
between the commanded twist and the displacement to the desired pose log(T_k⁻¹T*) (6-vectors in
mm and deg), ``cos_goal_translation`` the same on the translations, ``cos_recorded`` the cosine
with the recorded step from this frame toward the desired one (the next frame before it, the
previous after it), ``gz_samples`` of the estimator.

Example: a sweep along the elevation axis of a smooth volume, the desired frame in its middle.

>>> import numpy as np
>>> from sonoservo import se3
>>> from sonoservo.bridges.plus import Sequence
>>> from sonoservo.features.sensor import FeatureConfig, make_sensor
>>> from sonoservo.imaging.phantom import default_phantom
>>> from sonoservo.imaging.probes import Probe2D
>>> probe = Probe2D(width=70, height=70, pixel_size=(0.5e-3, 0.5e-3), roi_size=(40, 40))
>>> render = make_sensor(default_phantom("small"), "2d", FeatureConfig(gradient="exact", smoothing=(0,)), probe=probe)
>>> poses = np.stack([se3.pose_from_mm_deg([0, 0, z, 0, 0, 0]) for z in np.linspace(-2, 2, 9)])
>>> seq = Sequence(np.stack([render.full_image(T) for T in poses]), {"ProbeToReference": poses},
...                timestamps=0.04 * np.arange(9), pixel_spacing=(0.5e-3, 0.5e-3))
>>> res = run_replay(seq, ReplayConfig(desired_frame=4, roi_size=(40, 40),
...                                    features=FeatureConfig(smoothing=(1e-3,))))
>>> res.trace.shape[0], res.reason.value
(9, 'iteration_limit')
>>> bool(res.summary()["twist_pose_error_correlation"] < 0)   # it points back to frame 4
True
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from sonoservo import se3
from sonoservo.features.sensor import FeatureConfig, Sensor
from sonoservo.imaging.intensity import GreyMap, parse_intensity_range
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.servo import IntensityServo, ServoConfig
from sonoservo.servo.stops import StopConfig, StopReason

__all__ = ["REPLAY_COLUMNS", "ReplayConfig", "ReplayError", "ReplayResult", "run_replay"]

_TWIST = ["vx_mm_s", "vy_mm_s", "vz_mm_s", "wx_deg_s", "wy_deg_s", "wz_deg_s"]
_MOTION = ["mx_mm_s", "my_mm_s", "mz_mm_s", "mwx_deg_s", "mwy_deg_s", "mwz_deg_s"]
_ERROR = ["tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg"]
#: the trace columns (module docstring)
REPLAY_COLUMNS = (["frame", "time_s", "used", "law", "visual_error", "correlation"] + _TWIST + _MOTION + _ERROR
                  + ["cos_goal", "cos_goal_translation", "cos_recorded", "gz_samples"])
_CI = {c: i for i, c in enumerate(REPLAY_COLUMNS)}
_POSE_NAMES = ("ProbeToReference", "ProbeToTracker", "ImageToReference", "ImageToTracker")


class ReplayError(ValueError):
    """A recording or a setting a replay cannot use; the message names the file and the value."""


@dataclass
class ReplayConfig:
    """Settings of :func:`run_replay` (SI units).

    desired_frame : index of the frame whose image is the desired one (0 … n − 1).
    features : σ of the in-plane pre-filter (m; the finest of a list), the on-line estimator
        (``n_ls``, ``beta``, ``d0``, ``online_reference``); no open-loop start (``n_init`` = 0).
    control : gain λ (1/s), law, saturation; ``matrix`` must be ``"current"``.
    roi_size, roi_offset : (width, height) and (du, dv) pixels, centred then shifted.
    transform : the tracked pose (``"ProbeToReference"``, ``"ImageToReference"``, …); None: the
        first of ``ProbeToReference``, ``ProbeToTracker``, ``ImageToReference``,
        ``ImageToTracker`` the recording can form.
    image_to_probe : (4, 4) pixel → probe calibration, m per pixel (None: the recording's
        ``ImageToProbe``, else the centred image frame).
    pixel_spacing : (s_u, s_v) m overriding the file's, when there is no calibration.
    period : s between frames when the recording has no increasing timestamps.
    black_level : grey level at or below which an ROI pixel is "no echo" (on the mapped scale).
    intensity_range : ``"auto"``, ``"none"`` or (lo, hi): the frames' grey-level map, fixed from the
        desired frame (:class:`~sonoservo.imaging.intensity.GreyMap`, docs/MODEL.md §2.1).

    >>> ReplayConfig(desired_frame=3).features.smoothing
    (0.004,)
    """

    desired_frame: int = 0
    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(smoothing=(4e-3,)))
    control: ControlConfig = field(default_factory=ControlConfig)
    roi_size: tuple = (100, 150)
    roi_offset: tuple = (0, 0)
    transform: str | None = None
    image_to_probe: np.ndarray | None = None
    pixel_spacing: tuple | None = None
    period: float = 0.04
    black_level: float = 0.0
    intensity_range: str | tuple = "auto"

    def __post_init__(self):
        try:
            self.intensity_range = parse_intensity_range(self.intensity_range)
        except ValueError as exc:
            raise ReplayError(str(exc)) from None
        if int(self.desired_frame) != self.desired_frame or self.desired_frame < 0:
            raise ReplayError(f"desired_frame must be a frame index ≥ 0, got {self.desired_frame!r}")
        self.desired_frame = int(self.desired_frame)
        self.features = dataclasses.replace(self.features, smoothing=(self.features.smoothing[-1],), n_init=0,
                                            gradient="online", prefilter="image")
        if self.control.matrix != "current":
            raise ReplayError(f"control.matrix must be 'current' on recorded images, got {self.control.matrix!r}")
        for name, n_min in (("roi_size", 3), ("roi_offset", None)):
            v = tuple(getattr(self, name))
            if len(v) != 2 or any(int(x) != x or (n_min is not None and x < n_min) for x in v):
                raise ReplayError(f"{name} must be two integers{'' if n_min is None else f' ≥ {n_min}'} "
                                  f"(pixels), got {getattr(self, name)!r}")
            setattr(self, name, (int(v[0]), int(v[1])))
        if not (math.isfinite(self.period) and self.period > 0):
            raise ReplayError(f"period must be > 0 s, got {self.period!r}")
        if self.image_to_probe is not None:
            M = np.asarray(self.image_to_probe, float)
            if M.shape != (4, 4) or not np.all(np.isfinite(M)):
                raise ReplayError(f"image_to_probe must be a finite 4×4 matrix (m per pixel), got shape {M.shape}")
            if self.pixel_spacing is not None:
                raise ReplayError("give image_to_probe or pixel_spacing, not both: the calibration sets the pixel size")
            self.image_to_probe = M
        if self.pixel_spacing is not None:
            sp = np.asarray(self.pixel_spacing, float).reshape(-1)
            sp = np.repeat(sp, 2) if sp.size == 1 else sp
            if sp.shape != (2,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
                raise ReplayError(f"pixel_spacing must be one or two sizes > 0 m, got {self.pixel_spacing!r}")
            self.pixel_spacing = (float(sp[0]), float(sp[1]))


@dataclass
class ReplayResult:
    """Outcome of :func:`run_replay`: ``trace`` (n, len(:data:`REPLAY_COLUMNS`)), one row per frame;
    ``reason`` ITERATION_LIMIT (the whole recording was replayed); ``extra`` the set-up."""

    reason: StopReason
    message: str
    trace: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def columns(self) -> list[str]:
        return list(REPLAY_COLUMNS)

    def column(self, name: str) -> np.ndarray:
        return self.trace[:, _CI[name]]

    def summary(self) -> dict:
        """JSON-ready statistics (mm, deg, s): how often and how well the commanded twist pointed
        back to the desired frame."""
        return {"task": "replay", "reason": self.reason.value, "message": self.message,
                **self.extra, **_statistics(self.trace)}


def _num(x) -> float | None:
    x = float(x)
    return round(x, 6) if math.isfinite(x) else None


def _statistics(tr: np.ndarray) -> dict:
    """Summary of a replay trace (see :meth:`ReplayResult.summary`)."""
    law = tr[:, _CI["law"]] == 1
    v = tr[law][:, [_CI[c] for c in _TWIST]]
    e = tr[law][:, [_CI[c] for c in _ERROR]]
    per_axis = {}
    for i, c in enumerate(_ERROR):
        ok = np.isfinite(v[:, i]) & np.isfinite(e[:, i])
        good = ok.sum() >= 3 and np.std(v[ok, i]) > 0 and np.std(e[ok, i]) > 0
        per_axis[c.split("_")[0]] = _num(np.corrcoef(v[ok, i], e[ok, i])[0, 1]) if good else None
    vv, ee = v.reshape(-1), e.reshape(-1)
    ok = np.isfinite(vv) & np.isfinite(ee)
    pooled = np.corrcoef(vv[ok], ee[ok])[0, 1] if ok.sum() >= 3 and np.std(vv[ok]) > 0 and np.std(ee[ok]) > 0 \
        else np.nan
    C = tr[:, _CI["visual_error"]]
    cosines = {}
    for name in ("cos_goal", "cos_goal_translation", "cos_recorded"):
        c = tr[law, _CI[name]]
        c = c[np.isfinite(c)]
        cosines[f"{name}_mean"] = _num(c.mean()) if c.size else None
        cosines[f"{name}_median"] = _num(np.median(c)) if c.size else None
        cosines[f"{name}_positive_fraction"] = _num(np.mean(c > 0)) if c.size else None
    return {
        "frames": int(len(tr)), "frames_used": int(np.sum(tr[:, _CI["used"]] == 1)), "frames_with_twist": int(law.sum()),
        "twist_pose_error_correlation": _num(pooled), "twist_pose_error_correlation_per_axis": per_axis,
        **cosines,
        "visual_error_min": _num(np.nanmin(C)) if np.any(np.isfinite(C)) else None,
        "visual_error_max": _num(np.nanmax(C)) if np.any(np.isfinite(C)) else None,
        "gz_samples": int(np.nanmax(tr[:, _CI["gz_samples"]])) if np.any(np.isfinite(tr[:, _CI["gz_samples"]])) else 0,
    }


# ---------------------------------------------------------------------------------------
# poses of the image frame
# ---------------------------------------------------------------------------------------
def _centred_frame(M: np.ndarray, W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """The rigid pose of the centred image frame and the pixel size (s_u, s_v) m of a pixel →
    reference map ``M`` (4×4, m per pixel): its columns orthonormalised (Gram–Schmidt)."""
    c0, c1 = M[:3, 0], M[:3, 1]
    su, sv = float(np.linalg.norm(c0)), float(np.linalg.norm(c1))
    x = c0 / su
    y = c1 - (c1 @ x) * x
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, np.cross(x, y)
    T[:3, 3] = (M @ np.array([(W - 1) / 2.0, (H - 1) / 2.0, 0.0, 1.0]))[:3]
    return T, np.array([su, sv])


def _pixel_map(seq, cfg: ReplayConfig) -> tuple[str, np.ndarray, np.ndarray, str]:
    """(transform used, pixel → reference maps (n, 4, 4) m per pixel, valid (n,), calibration used)."""
    from sonoservo.bridges.plus import image_to_probe_centered

    names = (cfg.transform,) if cfg.transform else _POSE_NAMES
    for name in names:
        try:
            T, ok = seq.transform(name)
            break
        except (KeyError, ValueError):
            continue
    else:
        have = ", ".join(sorted(seq.transforms)) or "none"
        raise ReplayError(f"{seq.source}: no recorded probe pose: cannot form {' or '.join(names)} from the "
                          f"transforms of the file ({have}); a replay needs a tracked sequence (transform=… / --transform "
                          f"NAME picks another probe, e.g. ToolToTracker)")
    W, H = seq.image_size
    if name.startswith("Image"):
        return name, T, ok, f"{name} (pixel map of the file)"
    probe = name.split("To")[0]
    M, how = cfg.image_to_probe, "image_to_probe (given)"
    if M is None and f"ImageTo{probe}" in seq.transforms:
        Mc, okc = seq.transform(f"ImageTo{probe}")
        if okc.any():
            M, how = Mc[np.flatnonzero(okc)[0]], f"ImageTo{probe} of the file"
            if cfg.pixel_spacing is not None:
                raise ReplayError(f"pixel_spacing (--pixel-size) given, but {seq.source} holds its own ImageTo{probe} "
                                  f"calibration, which sets the pixel size; leave it out, or replace the "
                                  f"calibration (image_to_probe, --image-to-probe)")
    if M is None:
        sp = cfg.pixel_spacing or tuple(seq.pixel_spacing)
        M = image_to_probe_centered(W, H, sp)
        how = (f"none: the {probe} frame is the centred image frame, pixel "
               f"{sp[0] * 1e3:.4g} × {sp[1] * 1e3:.4g} mm ({'given' if cfg.pixel_spacing else 'from the file'})")
    return name, T @ M, ok, how


def _image_poses(seq, cfg: ReplayConfig):
    """(transform, rigid image-frame poses (n, 4, 4) m, valid (n,), pixel size (2,) m, calibration)."""
    name, Mpix, ok, how = _pixel_map(seq, cfg)
    W, H = seq.image_size
    n = seq.n_frames
    ok = ok & np.all(np.isfinite(Mpix.reshape(n, -1)), axis=1)
    T = np.full((n, 4, 4), np.nan)
    sizes = []
    for k in np.flatnonzero(ok):
        T[k], s = _centred_frame(Mpix[k], W, H)
        sizes.append(s)
    sp = np.median(np.array(sizes), axis=0) if sizes else np.array(seq.pixel_spacing)
    return name, T, ok, sp, how


def _times(seq, period: float) -> tuple[np.ndarray, str]:
    t = np.asarray(seq.timestamps, float)
    if np.all(np.isfinite(t)) and (len(t) < 2 or np.all(np.diff(t) > 0)):
        return t - t[0], "timestamps"
    return period * np.arange(seq.n_frames), f"period {period:g} s (the timestamps are absent or not increasing)"


# ---------------------------------------------------------------------------------------
# the replay
# ---------------------------------------------------------------------------------------
def _load(sequence):
    from sonoservo.bridges.plus import Sequence, read_sequence

    seq = sequence if isinstance(sequence, Sequence) else read_sequence(Path(sequence))
    W, H = seq.image_size
    if W * H == 0:
        raise ReplayError(f"{seq.source}: the frames hold no pixels ({W}×{H}: a tracker buffer); "
                          "a replay needs the images")
    return seq


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    return float(a @ b) / (na * nb) if na > 0 and nb > 0 and math.isfinite(na * nb) else float("nan")


def _toward(usable: np.ndarray, k: int, N: int) -> int | None:
    """The usable frame next to ``k`` on the way to the desired frame ``N``."""
    if k == N:
        return None
    step = 1 if k < N else -1
    j = k + step
    while 0 <= j < len(usable) and not usable[j]:
        j += step
    return j if 0 <= j < len(usable) else None


def _row(k, t, cmd, servo, T, N, prev, usable, times) -> np.ndarray:
    """One trace row for the used frame ``k`` (``prev``: the previous used frame or None)."""
    r = np.full(len(REPLAY_COLUMNS), np.nan)
    r[_CI["frame"]], r[_CI["time_s"]], r[_CI["used"]] = k, t, 1
    r[_CI["law"]] = 1.0 if cmd.reason is None else 0.0
    r[_CI["visual_error"]], r[_CI["correlation"]] = cmd.visual_error, cmd.correlation
    v = se3.mm_deg_from_vector(cmd.twist) if cmd.reason is None else np.full(6, np.nan)
    r[_CI["vx_mm_s"]:_CI["vx_mm_s"] + 6] = v
    if prev is not None and times[k] > times[prev]:
        r[_CI["mx_mm_s"]:_CI["mx_mm_s"] + 6] = se3.mm_deg_from_vector(
            se3.log_pose(se3.inv(T[prev]) @ T[k]) / (times[k] - times[prev]))
    r[_CI["tx_mm"]:_CI["tx_mm"] + 6] = se3.mm_deg_from_pose(se3.inv(T[N]) @ T[k])
    if cmd.reason is None:
        goal = se3.mm_deg_from_vector(se3.log_pose(se3.inv(T[k]) @ T[N]))
        r[_CI["cos_goal"]], r[_CI["cos_goal_translation"]] = _cos(v, goal), _cos(v[:3], goal[:3])
        j = _toward(usable, k, N)
        if j is not None:
            r[_CI["cos_recorded"]] = _cos(v, se3.mm_deg_from_vector(se3.log_pose(se3.inv(T[k]) @ T[j])))
    r[_CI["gz_samples"]] = servo.sensor.estimator.n_samples
    return r


def _setup(seq, cfg: ReplayConfig):
    """(sensor, servo, image poses, usable frames, set-up notes, the frames' grey-level map)."""
    n = seq.n_frames
    N = cfg.desired_frame
    if not 0 <= N < n:
        raise ReplayError(f"{seq.source}: desired frame {N} is out of range: the sequence has {n} frames (0..{n - 1})")
    name, T, ok, sp, how = _image_poses(seq, cfg)
    img_ok = np.array([str(s).upper() == "OK" for s in seq.image_status])
    usable = ok & img_ok
    if not usable[N]:
        why = "its image status is " + str(seq.image_status[N]) if not img_ok[N] else f"its {name} is not valid"
        raise ReplayError(f"{seq.source}: desired frame {N} cannot be the target: {why}")
    W, H = seq.image_size
    try:
        sensor = Sensor.for_images((H, W), tuple(sp), cfg.features, roi_size=cfg.roi_size,
                                   roi_offset=cfg.roi_offset, black_level=cfg.black_level)
    except ValueError as exc:
        raise ReplayError(f"{seq.source}: {exc}") from None
    stop = StopConfig(max_iter=10 ** 9, max_outside=1.0)
    servo = IntensityServo(sensor, ServoConfig(control=cfg.control, stop=stop, period=cfg.period,
                                               task="tracking", noise_aware_stop=False))
    grey = GreyMap.for_image(seq.frames[N], cfg.intensity_range)   # fixed from the desired frame
    desired = np.array(grey(np.asarray(seq.frames[N], np.float32)), np.float32)
    servo.warm_up(desired)
    try:
        servo.set_desired(desired)
    except ValueError as exc:
        raise ReplayError(f"{seq.source}: desired frame {N}: {exc}") from None
    r = sensor.probe.roi
    notes = {"transform": name, "calibration": how, "pixel_size_mm": [float(x * 1e3) for x in sp],
             "image_size": [W, H], "roi": {"u": r.u, "v": r.v, "width": r.width, "height": r.height},
             "desired_frame": N, "desired_pose": [float(x) for x in se3.mm_deg_from_pose(T[N])],
             "intensity_map": grey.record()}
    return sensor, servo, T, usable, notes, grey


def run_replay(sequence, config: ReplayConfig | None = None) -> ReplayResult:
    """Replay the servo on a recorded tracked sequence (see the module docstring).

    Parameters
    ----------
    sequence : a :class:`~sonoservo.bridges.plus.Sequence` or the path of a PLUS sequence file.
    config : :class:`ReplayConfig`.

    Returns a :class:`ReplayResult` with one trace row per frame (:data:`REPLAY_COLUMNS`).
    Raises :class:`ReplayError` (or :class:`~sonoservo.bridges.plus.SequenceError`) on a file or a
    setting it cannot use: a desired frame out of range, no tracked pose, no pixels.
    """
    cfg = config or ReplayConfig()
    seq = _load(sequence)
    times, time_source = _times(seq, cfg.period)
    with threadpool_limits(1):
        sensor, servo, T, usable, notes, grey = _setup(seq, cfg)
        rows, prev = [], None
        for k in range(seq.n_frames):
            if not usable[k]:
                r = np.full(len(REPLAY_COLUMNS), np.nan)
                r[_CI["frame"]], r[_CI["time_s"]], r[_CI["used"]], r[_CI["law"]] = k, times[k], 0, 0
                rows.append(r)
                continue
            odo = None if prev is None else se3.inv(T[prev]) @ T[k]
            cmd = servo.step(grey(np.asarray(seq.frames[k], np.float32)), odometry=odo)
            rows.append(_row(k, times[k], cmd, servo, T, cfg.desired_frame, prev, usable, times))
            prev = k
    fc, cc = cfg.features, cfg.control
    extra = {"sequence": seq.source, **notes, "time_source": time_source, "gain": cc.gain, "law": cc.law,
             "smoothing_mm": [fc.smoothing[-1] * 1e3], "online_reference": fc.online_reference}
    n_used = int(usable.sum())
    msg = f"replayed all {seq.n_frames} frames ({n_used} with a valid image and pose) against frame {cfg.desired_frame}"
    return ReplayResult(StopReason.ITERATION_LIMIT, msg, np.array(rows).reshape(-1, len(REPLAY_COLUMNS)), extra)
