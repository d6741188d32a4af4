"""The global stage of positioning (docs/GLOBAL.md §3): from far away to the intensity law's basin.

:func:`global_stage` registers the current image (rendered at ``T_start`` from the rendering
volume, as the scanner would give it) in a prior volume of the region
(:mod:`sonoservo.servo.registration`), registers the desired image the same way (or takes the
desired pose in the prior's frame), and moves the probe by the relative pose between the
two, ``ΔT = T̂_prior_cur⁻¹ · T̂_prior_des``, under pose control: a bounded-velocity pose servo
on a :class:`~sonoservo.sim.carriers.FreeProbe`, ``v = λ log(T⁻¹ T_goal)`` scaled down to
``max_speed``, so only the robot's relative motion (its encoders) is used and the prior's
frame need not be known in the robot's. The pose reached is where the intensity law takes
over (:func:`positioning_from`, then :func:`~sonoservo.tasks.positioning.run_positioning`).

:func:`bounded_search` is the stage without a prior volume: an elevation sweep and a grid of
tilts about the current pose, within limits, imaged from the rendering volume; it returns the
pose whose image best matches the desired image (masked NCC).

>>> from sonoservo.imaging.phantom import default_phantom
>>> from sonoservo.imaging.probes import Probe2D
>>> vol = default_phantom("small")
>>> probe = Probe2D(width=64, height=64, roi_size=(32, 32))
>>> reg = RegistrationConfig(rot_range=np.deg2rad(10), rot_step=np.deg2rad(5), z_range=8e-3)
>>> T0 = se3.pose_from_mm_deg([4, -3, 5, 6, -5, 4])
>>> r = global_stage(vol, vol, T0, np.eye(4), probe, GlobalConfig(registration=reg))
>>> bool(np.abs(se3.mm_deg_from_pose(r.pose)).max() < 1.0), r.reached
(True, True)
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from sonoservo import se3
from sonoservo.imaging.probes import Probe2D
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume
from sonoservo.servo.registration import RegistrationConfig, RegistrationResult, SliceRegistration, batch_ncc
from sonoservo.sim.carriers import FreeProbe

__all__ = ["GlobalConfig", "GlobalResult", "global_stage", "pose_servo", "SearchConfig", "SearchResult",
           "bounded_search", "positioning_from", "global_start", "outside_box", "RegistrationConfig"]


@dataclass
class GlobalConfig:
    """The global stage (SI units).

    registration : the slice-to-volume registration's settings.
    period : s, control period of the pose servo; gain : λ (1/s).
    max_speed : (m/s, rad/s) bounds of the commanded twist (translation, rotation norms).
    tol : (m, rad) the pose servo stops within this of the goal; max_time : s.
    box : (m, rad) the safety box of the move: a goal (or a pose on the path to it) farther than
        this translation norm or rotation angle from the start pose is not moved to (the default
        holds every start up to 30 mm / 30° per axis: 52 mm, 52°).
    """

    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    period: float = 0.04
    gain: float = 2.0
    max_speed: tuple = (0.02, float(np.deg2rad(20.0)))
    tol: tuple = (0.01e-3, float(np.deg2rad(0.01)))
    max_time: float = 30.0
    box: tuple = (0.08, float(np.deg2rad(60.0)))

    def __post_init__(self):
        for name in ("period", "gain", "max_time"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("max_speed", "tol", "box"):
            v = np.asarray(getattr(self, name), float)
            if v.shape != (2,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ValueError(f"{name} must be (translation, rotation) > 0, got {getattr(self, name)!r}")


@dataclass
class GlobalResult:
    """What the global stage did.

    pose : (4, 4) the probe pose reached (rendering volume's F_v, m).
    goal : (4, 4) the pose it aimed at; move : (4, 4) the relative move ΔT commanded.
    current, desired : the registrations of the current and (when given as an image) desired
        images in the prior (:class:`~sonoservo.servo.registration.RegistrationResult`).
    path : (n, 4, 4) poses of the pose servo; motion_time : s of motion; reached : within tol.
    compute_time : s of registration (wall clock).
    refused : "" or why the move was not made (its goal outside ``GlobalConfig.box``): then
        ``path`` is the start pose alone and ``reached`` is False.
    """

    pose: np.ndarray
    goal: np.ndarray
    move: np.ndarray
    current: RegistrationResult
    desired: RegistrationResult | None
    path: np.ndarray
    motion_time: float
    reached: bool
    compute_time: float
    refused: str = ""

    def summary(self) -> dict:
        """JSON-ready (mm, deg, s)."""
        return {"pose_mm_deg": [round(float(x), 4) for x in se3.mm_deg_from_pose(self.pose)],
                "move_mm_deg": [round(float(x), 4) for x in se3.mm_deg_from_pose(self.move)],
                "current_registration": self.current.summary(),
                "desired_registration": self.desired.summary() if self.desired is not None else None,
                "motion_time_s": round(self.motion_time, 3), "reached": bool(self.reached),
                "compute_time_s": round(self.compute_time, 3), **({"refused": self.refused} if self.refused else {})}


def outside_box(T_start, poses, box) -> str:
    """"" when every pose of ``poses`` ((n, 4, 4) or (4, 4), m) lies within ``box`` = (m, rad) of
    ``T_start`` (translation norm, rotation angle of ``T_start⁻¹ · T``), else why not (mm, deg).

    >>> outside_box(np.eye(4), se3.pose_from_mm_deg([30, 0, 0, 0, 0, 0]), (0.08, 1.0))
    ''
    >>> outside_box(np.eye(4), se3.pose_from_mm_deg([90, 0, 0, 0, 0, 0]), (0.08, 1.0))[:30]
    'the move reaches 90.0 mm, 0.0°'
    """
    P = np.asarray(poses, float).reshape(-1, 4, 4)
    Ti = se3.inv(np.asarray(T_start, float))
    worst_t = worst_r = 0.0
    for T in P:
        v = se3.vector_from_pose(Ti @ T)
        worst_t, worst_r = max(worst_t, float(np.linalg.norm(v[:3]))), max(worst_r, float(np.linalg.norm(v[3:])))
    if worst_t <= box[0] and worst_r <= box[1]:
        return ""
    return (f"the move reaches {worst_t * 1e3:.1f} mm, {np.rad2deg(worst_r):.1f}° from the start pose, outside the "
            f"safety box ({box[0] * 1e3:g} mm, {np.rad2deg(box[1]):g}°); the probe was not moved there")


def pose_servo(T_start, T_goal, config: GlobalConfig | None = None) -> tuple[np.ndarray, float, bool]:
    """Move a free-flying probe from ``T_start`` to ``T_goal`` (4×4, m): ``v = λ log(T⁻¹ T_goal)``,
    scaled down to ``max_speed``, integrated over ``period``. Returns (path (n, 4, 4), motion time
    s, reached).

    >>> path, t, ok = pose_servo(np.eye(4), se3.pose_from_mm_deg([20, 0, 0, 0, 0, 10]))
    >>> ok, bool(np.allclose(path[-1], se3.pose_from_mm_deg([20, 0, 0, 0, 0, 10]), atol=1e-4)), t > 1.0
    (True, True, True)
    """
    cfg = config or GlobalConfig()
    robot = FreeProbe(np.asarray(T_start, float))
    vmax, wmax = (float(x) for x in cfg.max_speed)
    tol_t, tol_r = (float(x) for x in cfg.tol)
    path = [robot.pose().copy()]
    n_max = int(np.ceil(cfg.max_time / cfg.period))
    for _ in range(n_max):
        e = se3.log_pose(se3.inv(robot.pose()) @ T_goal)
        if np.linalg.norm(e[:3]) < tol_t and np.linalg.norm(e[3:]) < tol_r:
            return np.array(path), (len(path) - 1) * cfg.period, True
        v = cfg.gain * e
        scale = max(1.0, np.linalg.norm(v[:3]) / vmax, np.linalg.norm(v[3:]) / wmax)
        # never overshoot within one period
        scale = max(scale, cfg.gain * cfg.period)
        path.append(robot.step(v / scale, cfg.period).copy())
    e = se3.log_pose(se3.inv(robot.pose()) @ T_goal)
    return np.array(path), n_max * cfg.period, bool(np.linalg.norm(e[:3]) < tol_t and np.linalg.norm(e[3:]) < tol_r)


def _planned_move(T_start, goal, config: GlobalConfig):
    """The pose servo's path to ``goal`` planned (:func:`pose_servo`) and checked against
    ``config.box`` (:func:`outside_box`, the path and the goal itself): (path, motion time s,
    reached, refused); a refused move is not made: the path is the start pose alone."""
    path, t_move, ok = pose_servo(T_start, goal, config)
    refused = outside_box(T_start, np.concatenate([path, np.asarray(goal, float)[None]]), config.box)
    if refused:
        return np.asarray(T_start, float)[None].copy(), 0.0, False, refused
    return path, t_move, ok, ""


def _image(volume: Volume, T, probe: Probe2D) -> np.ndarray:
    return render_frames(volume, T, probe.frames(full=True)).images[0].copy()


def global_stage(volume: Volume, prior: Volume | SliceRegistration, T_start, desired, probe: Probe2D | None = None,
                 config: GlobalConfig | None = None) -> GlobalResult:
    """Register, move, hand over (module docstring).

    Parameters
    ----------
    volume : the rendering volume (what the scanner sees); its F_v is the simulator's world.
    prior : the prior Volume of the region, or a :class:`SliceRegistration` of it (its pyramid
        is reused across calls).
    T_start : (4, 4) the probe's pose in ``volume``'s F_v (m); only its image is used.
    desired : (4, 4) the desired probe pose in the *prior's* F_v, or the desired image (H, W)
        (of ``probe``'s size), registered in the prior too.
    probe : the 2-D probe (default: the paper's).
    config : :class:`GlobalConfig`.
    """
    cfg = config or GlobalConfig()
    probe = probe or Probe2D()
    reg = prior if isinstance(prior, SliceRegistration) else SliceRegistration(prior, cfg.registration)
    T_start = np.asarray(T_start, float)
    t0 = time.perf_counter()
    cur = reg.register(_image(volume, T_start, probe), probe.pixel_size)
    d = np.asarray(desired, float)
    if d.shape == (4, 4):
        des, T_prior_des = None, d
    elif d.shape == (probe.height, probe.width):
        des = reg.register(d, probe.pixel_size)
        T_prior_des = des.pose
    else:
        raise ValueError(f"desired must be a 4×4 pose in the prior's frame or a {probe.height}×{probe.width} "
                         f"image, got shape {d.shape}")
    compute = time.perf_counter() - t0
    move = se3.inv(cur.pose) @ T_prior_des
    goal = T_start @ move
    path, t_move, ok, refused = _planned_move(T_start, goal, cfg)
    return GlobalResult(path[-1], goal, move, cur, des, path, t_move, ok, compute, refused)


def positioning_from(pose, T_desired, base=None, **changes):
    """The :class:`~sonoservo.tasks.positioning.PositioningConfig` that starts the intensity law at
    ``pose`` (4×4, F_v) towards ``T_desired`` (4×4): ``initial_error = T_des⁻¹ · pose`` as (t, θu),
    the other fields from ``base`` (default ``PositioningConfig()``) and ``changes``.

    >>> cfg = positioning_from(se3.pose_from_mm_deg([1, 0, 0, 0, 0, 0]), np.eye(4))
    >>> np.round(np.asarray(cfg.initial_error) * 1e3, 3).tolist()[:3]
    [1.0, 0.0, 0.0]
    """
    from sonoservo.tasks.positioning import PositioningConfig

    base = base if base is not None else PositioningConfig()
    err = se3.vector_from_pose(se3.inv(np.asarray(T_desired, float)) @ np.asarray(pose, float))
    return dataclasses.replace(base, initial_error=tuple(float(x) for x in err),
                               desired_pose=tuple(float(x) for x in se3.vector_from_pose(T_desired)), **changes)


@dataclass
class SearchConfig:
    """The bounded search without a prior (SI units): an elevation sweep ``±z_range`` by
    ``z_step`` about the current pose, then tilts (θu_x, θu_y) ``±tilt_range`` by ``tilt_step``
    at the best elevation, then the sweep again at the best tilt; ``speed`` (m/s, rad/s) times
    the motion. The limits are the safety box of the search: ``z_range`` ≤ 100 mm,
    ``tilt_range`` ≤ 90°, at most :attr:`MAX_IMAGES` images in all.

    >>> SearchConfig().n_images()
    523
    """

    #: most images one search may take (its memory and time grow with them)
    MAX_IMAGES = 20000

    z_range: float = 0.02
    z_step: float = 1e-3
    tilt_range: float = float(np.deg2rad(20.0))
    tilt_step: float = float(np.deg2rad(2.0))
    speed: tuple = (0.01, float(np.deg2rad(10.0)))

    def __post_init__(self):
        for name in ("z_range", "z_step", "tilt_range", "tilt_step"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.z_range > 0.1 or self.tilt_range > np.pi / 2 + 1e-12:
            raise ValueError(f"the search's half-ranges must be ≤ 100 mm and ≤ 90°, got {self.z_range * 1e3:g} mm, "
                             f"{np.rad2deg(self.tilt_range):g}°")
        v = np.asarray(self.speed, float)
        if v.shape != (2,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"speed must be (m/s, rad/s) > 0, got {self.speed!r}")
        if self.n_images() > self.MAX_IMAGES:
            raise ValueError(f"the search would take {self.n_images()} images (at most {self.MAX_IMAGES}): "
                             f"larger steps or smaller ranges")

    def n_images(self) -> int:
        """Images the search takes: the elevation sweep, the raster of tilts, the finer sweep."""
        nz = int(np.floor(self.z_range / self.z_step + 1e-9))
        na = int(np.floor(self.tilt_range / self.tilt_step + 1e-9))
        return (2 * nz + 1) + (2 * na + 1) ** 2 + (2 * nz + 1)


@dataclass
class SearchResult:
    """pose : (4, 4) best pose found (F_v); score : its NCC with the desired image; poses (n, 4, 4)
    and scores (n,) of every image taken; motion_time : s along the search path."""

    pose: np.ndarray
    score: float
    poses: np.ndarray
    scores: np.ndarray
    motion_time: float


def bounded_search(volume: Volume, T_start, desired_image, probe: Probe2D | None = None,
                   config: SearchConfig | None = None) -> SearchResult:
    """Search about ``T_start`` (module docstring) for the image that best matches ``desired_image``.

    >>> from sonoservo.imaging.phantom import default_phantom
    >>> vol = default_phantom("small")
    >>> probe = Probe2D(width=64, height=64, roi_size=(32, 32))
    >>> want = _image(vol, np.eye(4), probe)
    >>> r = bounded_search(vol, se3.pose_from_mm_deg([0, 0, 6, 4, 0, 0]), want, probe)
    >>> bool(abs(se3.mm_deg_from_pose(r.pose)[2]) < 1.5), r.score > 0.5
    (True, True)
    """
    cfg = config or SearchConfig()
    probe = probe or Probe2D()
    want = np.asarray(desired_image, np.float64)
    if want.shape != (probe.height, probe.width):
        raise ValueError(f"desired_image must be {probe.height}×{probe.width}, got {want.shape}")
    mask = want > 0
    frames = probe.frames(full=True)
    nz = int(np.floor(cfg.z_range / cfg.z_step + 1e-9))
    zs = np.arange(-nz, nz + 1) * cfg.z_step
    na = int(np.floor(cfg.tilt_range / cfg.tilt_step + 1e-9))
    a = np.arange(-na, na + 1) * cfg.tilt_step
    T0 = np.asarray(T_start, float)
    poses, scores = [], []

    def take(cands):
        imgs = np.stack([render_frames(volume, T, frames).images[0] for T in cands])
        sc = batch_ncc(imgs, want, mask)
        poses.extend(cands)
        scores.extend(sc)
        return cands[int(np.argmax(sc))]

    best_z = take([T0 @ se3.pose_from_vector([0, 0, z, 0, 0, 0]) for z in zs])
    best = take([best_z @ se3.pose_from_vector([0, 0, 0, rx, ry, 0]) for rx in a for ry in a])
    best = take([best @ se3.pose_from_vector([0, 0, z, 0, 0, 0]) for z in zs / 4])
    P, S = np.array(poses), np.array(scores)
    k = int(np.argmax(S))
    vt, vr = (float(x) for x in cfg.speed)
    # path: the two sweeps (out and back) and the raster of tilts
    t = 2 * (2 * cfg.z_range) / vt + 2 * (2 * cfg.z_range / 4) / vt + (len(a) + 1) * (2 * cfg.tilt_range) / vr
    return SearchResult(P[k], float(S[k]), P, S, t)


def _other_candidates(volume, reg, r: GlobalResult, T_start, img0, want, probe, threshold, floor,
                      config: GlobalConfig | None = None) -> dict:
    """After a discarded move: refine from each other coarse candidate of the current image's
    registration (skipping those that refine to the pose already tried, within 2 mm / 2°), move
    there under pose control and check the image reached (masked NCC above ``threshold``); the
    first that passes is kept. When none does, the best one is kept if its NCC is above
    ``floor`` (the start's NCC plus a margin: clearly nearer the desired view than the start),
    after a move back to it. Returns {pose (or None), ncc, motion_time (s, moves made including
    the returns of the discarded ones), tried (per candidate: hand-over pose, NCC; or the pose
    not moved to, outside ``config.box``, and why)}."""
    cfg = config or GlobalConfig()
    T_prior_des = r.desired.pose if r.desired is not None else None
    tried, t, seen, best = [], 0.0, [r.current.pose], (-np.inf, None, 0.0)
    for c in r.current.candidates:
        alt = reg.register(img0, probe.pixel_size, T_init=c, coarse=False)
        if any(_close(alt.pose, q) for q in seen) or T_prior_des is None:
            continue
        seen.append(alt.pose)
        goal = T_start @ se3.inv(alt.pose) @ T_prior_des
        path, t_move, _, refused = _planned_move(T_start, goal, cfg)
        if refused:
            tried.append({"pose_mm_deg": [round(float(x), 3) for x in se3.mm_deg_from_pose(goal)],
                          "score": round(alt.score, 4), "refused": refused})
            continue
        ncc = float(batch_ncc(_image(volume, path[-1], probe)[None], want, want > 0)[0])
        tried.append({"pose_mm_deg": [round(float(x), 3) for x in se3.mm_deg_from_pose(path[-1])],
                      "ncc": round(ncc, 4), "score": round(alt.score, 4)})
        if ncc > threshold:
            return {"pose": path[-1], "ncc": ncc, "motion_time": t + t_move, "tried": tried}
        t += 2.0 * t_move
        if ncc > best[0]:
            best = (ncc, path[-1], t_move)
    if best[1] is not None and best[0] > floor:
        return {"pose": best[1], "ncc": best[0], "motion_time": t + best[2], "tried": tried}
    return {"pose": None, "ncc": float("nan"), "motion_time": t, "tried": tried}


def _close(A, B, mm: float = 2.0, deg: float = 2.0) -> bool:
    e = se3.mm_deg_from_pose(se3.inv(A) @ B)
    return bool(np.linalg.norm(e[:3]) < mm and np.linalg.norm(e[3:]) < deg)


def global_start(volume: Volume, config, prior: Volume | None = None, search: bool = False, min_ncc: float = 0.2,
                 min_gain: float = 0.1, stage_config: GlobalConfig | None = None):
    """The far-start front end of a positioning task: from the start of ``config`` (a
    :class:`~sonoservo.tasks.positioning.PositioningConfig`: its desired pose and initial
    error), the global stage with ``prior`` (a prior Volume of the region) or the
    :func:`bounded_search` (``search``), then the config whose initial error is the pose
    reached — the intensity law takes over from there. The image reached is checked against the
    desired one: when it matches worse than the start image did, or below ``min_ncc`` (masked
    NCC; a wrong registration), the stage's move is undone and, with a prior, the registration's
    other coarse candidates are refined and tried in turn, each checked the same way
    (``alternatives``); when none passes, the best of them is kept if its NCC exceeds the start's
    by ``min_gain``, else the law starts from the start pose (``kept`` False).
    ``motion_time_s`` counts every move made, the returns of discarded ones included. No pose
    outside ``stage_config.box`` (:class:`GlobalConfig`; default: the box of 80 mm / 60° about
    the start) is moved to: such a move is reported (``refused``) and treated as discarded. Returns (config, summary dict in mm, deg, s). The desired image is the one the probe sees at the desired pose; the stage needs the
    2-D probe and the free-flying carrier (its pose servo moves a free probe).

    >>> from sonoservo.imaging.phantom import default_phantom
    >>> from sonoservo.tasks.positioning import PositioningConfig
    >>> probe = Probe2D(width=64, height=64, roi_size=(32, 32))
    >>> cfg = PositioningConfig.from_mm_deg(initial_error=(0, 0, 6, 4, 0, 0), probe_model=probe)
    >>> new, info = global_start(default_phantom("small"), cfg, search=True)
    >>> info["stage"], bool(abs(np.asarray(new.initial_error)[2]) < 1.5e-3)
    ('search', True)
    """
    if (prior is None) == (not search):
        raise ValueError("global_start needs a prior volume or search=True (not both, not neither)")
    if config.probe != "2d" or config.robot != "free":
        raise ValueError(f"the global stage needs the 2d probe and the free carrier, got probe {config.probe!r} "
                         f"and robot {config.robot!r}")
    gcfg = stage_config or GlobalConfig()
    probe = config.make_probe()
    T_des = se3.pose_from_vector(np.asarray(config.desired_pose, float))
    T_start = T_des @ se3.pose_from_vector(np.asarray(config.initial_error, float))
    want = _image(volume, T_des, probe)
    img0 = _image(volume, T_start, probe)
    ncc0 = float(batch_ncc(img0[None], want, want > 0)[0])
    if prior is not None:
        reg = prior if isinstance(prior, SliceRegistration) else SliceRegistration(prior, gcfg.registration)
        r = global_stage(volume, reg, T_start, want, probe, gcfg)
        pose, info = r.pose, {"stage": "prior volume", **r.summary()}
    else:
        s = bounded_search(volume, T_start, want, probe)
        pose, info = s.pose, {"stage": "search", "pose_mm_deg": [round(float(x), 4) for x in se3.mm_deg_from_pose(s.pose)],
                              "score": round(s.score, 4), "images": int(len(s.scores)),
                              "motion_time_s": round(s.motion_time, 3)}
        refused = outside_box(T_start, s.pose, gcfg.box)   # the search's limits may exceed a smaller box
        if refused:
            pose, info["refused"] = T_start, refused
    # the check the stage cannot do itself: does the image reached look more like the desired one
    # than the start image did (masked NCC)? If not (a wrong registration), back to the start
    ncc = float(batch_ncc(_image(volume, pose, probe)[None], want, want > 0)[0])
    info["ncc_start"], info["ncc_reached"], info["min_ncc"] = round(ncc0, 4), round(ncc, 4), float(min_ncc)
    info["kept"] = bool(ncc > max(ncc0, min_ncc))
    if prior is not None and not info["kept"]:
        # the move is undone (there and back), then the other coarse candidates of the registration
        # are tried in turn, each refined and checked the same way (docs/GLOBAL.md §3)
        t_moved = 2.0 * r.motion_time
        alt = _other_candidates(volume, reg, r, T_start, img0, want, probe, max(ncc0, min_ncc), ncc0 + min_gain, gcfg)
        info["alternatives"] = alt["tried"]
        t_moved += alt["motion_time"]
        if alt["pose"] is not None:
            pose, info["kept"], info["ncc_reached"] = alt["pose"], True, round(alt["ncc"], 4)
        info["motion_time_s"] = round(t_moved, 3)
    if not info["kept"]:
        pose = T_start   # the intensity law starts where the probe was (it is moved back there)
    info["start_error_mm_deg"] = [round(float(x), 4) for x in se3.mm_deg_from_pose(se3.inv(T_des) @ T_start)]
    info["handover_error_mm_deg"] = [round(float(x), 4) for x in se3.mm_deg_from_pose(se3.inv(T_des) @ pose)]
    return positioning_from(pose, T_des, config), info
