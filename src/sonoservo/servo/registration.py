"""Slice-to-volume registration: the pose of a 2-D image in a prior volume (docs/GLOBAL.md §2).

Score: the normalised cross-correlation (NCC) of the image with the slice of the prior
rendered at a candidate pose (Catmull–Rom, :func:`~sonoservo.imaging.render.render_frames`;
a point outside the prior reads 0), over the whole image.

Search, coarse to fine over a pyramid of the image (block means of ``f × f`` pixels, pixel
``f·s``) and of the prior (a box filter and a subsampling to about the same voxel size):

1. **coarse** (the first level): a grid over the out-of-plane dof and the rotations:
   the elevation ``t_z`` of the prior's frame (``z_range``, ``z_step``) × θu = (rx, ry, rz)
   each in ``±rot_range`` by ``rot_step``; for each, one plane larger than the image
   (``xy_range`` on each side) is rendered and the in-plane translations (x_p, y_p) are
   scored at every whole coarse pixel at once (the masked NCC's sums as FFT correlations), so the grid
   covers the 6 dof in one vectorised render. The ``n_starts`` best candidates, at least
   ``rot_step`` or ``2 z_step`` apart, go on.
2. **refinement** (every level, the coarse one included, down to ``finest_pixel``): a compass
   search on the 6 dof of ``T · exp(δ)`` (the 12 neighbours ±step along each of (t, θu) scored
   in one render, move to the best, halve the steps when none improves), from each start at the
   coarse level, then from the best one; the last level runs until the steps fall below ``tol``.

The score is the masked NCC over the pixels valid in both images (a grey level ≤ 0 is outside
a volume) times √(overlap fraction), 0 below half the image (:func:`batch_ncc`).

:class:`SliceRegistration` keeps the prior's pyramid between calls (build it once per prior).

>>> from sonoservo.imaging.phantom import default_phantom
>>> from sonoservo.imaging.probes import Probe2D
>>> from sonoservo.imaging.render import render_frames
>>> from sonoservo import se3
>>> vol = default_phantom("small")
>>> probe = Probe2D(width=64, height=64, roi_size=(32, 32))
>>> T = se3.pose_from_mm_deg([3, -2, 4, 5, -4, 6])
>>> img = render_frames(vol, T, probe.frames(full=True)).images[0]
>>> cfg = RegistrationConfig(rot_range=np.deg2rad(10), rot_step=np.deg2rad(5), z_range=8e-3)
>>> r = register_slice(img, probe.pixel_size, vol, cfg)
>>> err = se3.mm_deg_from_pose(se3.inv(T) @ r.pose)
>>> bool(np.abs(err[:3]).max() < 0.5 and np.abs(err[3:]).max() < 0.5), r.score > 0.8
(True, True)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from sonoservo import se3
from sonoservo.imaging.probes import Frames
from sonoservo.imaging.render import render_frames
from sonoservo.imaging.volume import Volume

__all__ = ["RegistrationConfig", "RegistrationResult", "SliceRegistration", "register_slice", "ncc",
           "check_prior_texture", "MIN_PRIOR_CONTRAST",
           "batch_ncc", "render_poses"]

#: poses rendered per call (bounds the memory of a batch)
_CHUNK = 4096


@dataclass
class RegistrationConfig:
    """Settings of :class:`SliceRegistration` (SI units).

    coarse_size : pixels across the image's larger side at the coarse level (sets its factor).
    finest_pixel : m, pixel size of the last refinement level (not below the image's own).
    xy_range : m, half-range of the in-plane translations searched (None: 40 mm or
        half the prior's larger x/y extent if less); z_range : m, half-range of the elevation grid about ``center``
        (None: half the prior's z extent); z_step : m (None: the coarse pixel).
    rot_range, rot_step : rad, half-range and step of each θu component of the grid.
    n_starts : coarse candidates refined.
    tol : (m, rad), the compass steps at which the last level stops.
    max_iter : compass iterations per start and level.
    coarse : run the coarse search (False: refine from ``T_init`` only).
    center : (4, 4) centre of the search in the prior's frame (default identity).
    """

    coarse_size: int = 32
    finest_pixel: float = 1.2e-3
    xy_range: float | None = None
    z_range: float | None = None
    z_step: float | None = None
    rot_range: float = float(np.deg2rad(30.0))
    rot_step: float = float(np.deg2rad(15.0))
    n_starts: int = 4
    tol: tuple = (0.05e-3, float(np.deg2rad(0.05)))
    max_iter: int = 300
    coarse: bool = True
    center: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        if int(self.coarse_size) != self.coarse_size or self.coarse_size < 4:
            raise ValueError(f"coarse_size must be an integer ≥ 4, got {self.coarse_size!r}")
        for name in ("finest_pixel", "rot_step"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("xy_range", "z_range", "z_step"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v >= (0 if name != "z_step" else 1e-9)):
                raise ValueError(f"{name} must be ≥ 0 m (z_step > 0) or None, got {v!r}")
        if not (np.isfinite(self.rot_range) and 0 <= self.rot_range <= np.pi / 2):
            raise ValueError(f"rot_range must be in [0, π/2] rad, got {self.rot_range!r}")
        if int(self.n_starts) < 1 or int(self.max_iter) < 1:
            raise ValueError("n_starts and max_iter must be ≥ 1")
        c = np.asarray(self.center, float)
        if c.shape != (4, 4) or not np.all(np.isfinite(c)):
            raise ValueError(f"center must be a finite 4×4 pose, got shape {c.shape}")
        self.center = c


@dataclass
class RegistrationResult:
    """The pose found (4×4, image frame in the prior's F_v, m), its NCC score at the finest
    level, the coarse candidates (K, 4, 4) and their scores (K,), the number of poses scored,
    the levels' pixel sizes (m), and the time (s) of each stage."""

    pose: np.ndarray
    score: float
    candidates: np.ndarray
    candidate_scores: np.ndarray
    evaluations: int
    level_pixels: tuple
    timings: dict

    def summary(self) -> dict:
        """JSON-ready: pose (mm, deg), score, evaluations, levels (mm), timings (s)."""
        return {"pose_mm_deg": [round(float(x), 4) for x in se3.mm_deg_from_pose(self.pose)],
                "score": round(float(self.score), 5), "evaluations": int(self.evaluations),
                "level_pixels_mm": [round(p * 1e3, 4) for p in self.level_pixels],
                "candidate_scores": [round(float(s), 4) for s in self.candidate_scores],
                "timings_s": {k: round(v, 3) for k, v in self.timings.items()}}


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised cross-correlation of two arrays of one shape (0 when either is flat).

    >>> x = np.arange(12.0).reshape(3, 4)
    >>> round(ncc(x, 2 * x + 1), 6), round(ncc(x, -x), 6)
    (1.0, -1.0)
    """
    return float(batch_ncc(np.asarray(b, np.float64)[None], _normalised(np.asarray(a, np.float64)))[0])


def _normalised(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, np.float64)
    t = t - t.mean()
    n = np.sqrt((t * t).sum())
    return t / n if n > 0 else t


def batch_ncc(images: np.ndarray, template_hat: np.ndarray, mask: np.ndarray | None = None,
              min_overlap: float = 0.5) -> np.ndarray:
    """NCC (N,) of each of ``images`` (N, h, w) with the template (h, w).

    Without ``mask``: ``template_hat`` zero-mean unit-norm, over all pixels. With ``mask``
    (h, w) bool (the template's valid pixels; ``template_hat`` is then the raw template), the
    masked NCC over the pixels valid in both (an image pixel ≤ 0 lies outside the volume:
    invalid); 0 where they share less than ``min_overlap`` of the template's valid pixels.
    """
    x = images.reshape(images.shape[0], -1).astype(np.float64)
    if mask is None:
        x = x - x.mean(axis=1, keepdims=True)
        den = np.sqrt((x * x).sum(axis=1))
        num = x @ template_hat.reshape(-1)
        return np.where(den > 1e-9, num / np.maximum(den, 1e-300), 0.0)
    m = mask.reshape(-1)
    t = template_hat.reshape(-1).astype(np.float64)[m]
    x = x[:, m]
    w = (x > 0).astype(np.float64)
    n = w.sum(axis=1)
    sp, st = (w * x).sum(1), w @ t
    spp, stt, spt = (w * x * x).sum(1), w @ (t * t), (w * x) @ t
    return _masked_ratio(n, sp, st, spp, stt, spt, min_overlap * m.sum(), m.sum())


def _masked_ratio(n, sp, st, spp, stt, spt, n_min, n_all):
    """Masked NCC from the weighted sums (Padfield's form) times √(n / n_all), the fraction of the
    template's valid pixels that overlap (a small overlap does not win by chance); 0 where
    ``n < n_min`` or flat."""
    nn = np.maximum(n, 1.0)
    cov = spt - sp * st / nn
    vp = np.maximum(spp - sp * sp / nn, 0.0)
    vt = np.maximum(stt - st * st / nn, 0.0)
    den = np.sqrt(vp * vt)
    ok = (n >= max(n_min, 2)) & (den > 1e-9 * np.maximum(n, 1.0))
    return np.where(ok, cov / np.maximum(den, 1e-300) * np.sqrt(np.minimum(n / max(n_all, 1), 1.0)), 0.0)


def render_poses(volume: Volume, poses: np.ndarray, frame: Frames, offset=None) -> np.ndarray:
    """Render one frame of a probe at each of ``poses`` (N, 4, 4) (m) in ``volume``: (N, nv, nu).

    ``offset`` (3,) m is added to every point (a pyramid level's shift of frame). The N frames
    are mapped into F_v here and rendered in one call (the renderer's F axis).

    >>> from sonoservo.imaging.probes import Probe2D
    >>> v = Volume(np.ones((10, 10, 10), np.float32), (1e-3,) * 3)
    >>> render_poses(v, np.stack([np.eye(4)] * 3), Probe2D(5, 5, roi_size=(3, 3)).frames(full=True)).shape
    (3, 5, 5)
    """
    P = np.asarray(poses, float).reshape(-1, 4, 4)
    R, t = P[:, :3, :3], P[:, :3, 3]
    d = np.zeros(3) if offset is None else np.asarray(offset, float)
    out = np.empty((P.shape[0], frame.nv, frame.nu), np.float32)
    for a in range(0, P.shape[0], _CHUNK):
        b = min(a + _CHUNK, P.shape[0])
        o = np.einsum("nij,j->ni", R[a:b], frame.origin[0]) + t[a:b] + d
        fr = Frames(np.ascontiguousarray(o), np.ascontiguousarray(R[a:b] @ frame.du[0]),
                    np.ascontiguousarray(R[a:b] @ frame.dv[0]), frame.nu, frame.nv)
        render_frames(volume, np.eye(4), fr, out=out[a:b])
    return out


def _block_mean(img: np.ndarray, f: int) -> np.ndarray:
    H, W = img.shape
    h, w = H // f, W // f
    return img[:h * f, :w * f].reshape(h, f, w, f).mean(axis=(1, 3))


def _level_frame(shape, pixel_size, f: int, pad: int = 0) -> Frames:
    """The frame of the ``f``-block image of an (H, W) image of ``pixel_size`` (m), grown by
    ``pad`` coarse pixels on every side (probe-frame coordinates of the block centres)."""
    H, W = shape
    sx, sy = pixel_size
    u0, v0 = (W - 1) / 2.0, (H - 1) / 2.0
    h, w = H // f, W // f
    origin = np.array([[sx * ((f - 1) / 2.0 - u0 - pad * f), sy * ((f - 1) / 2.0 - v0 - pad * f), 0.0]])
    return Frames(origin, np.array([[sx * f, 0.0, 0.0]]), np.array([[0.0, sy * f, 0.0]]), w + 2 * pad, h + 2 * pad)


def _downsample_volume(volume: Volume, voxel: float) -> tuple[Volume, np.ndarray]:
    """The prior box-filtered and subsampled to about ``voxel`` (m) per axis, and the offset (3,) m
    that maps a point of the original F_v into the new one (the grids' centres differ)."""
    from scipy.ndimage import uniform_filter1d

    f = np.maximum(1, np.rint(voxel / volume.spacing).astype(int))   # (x, y, z)
    data = volume.data
    start = []
    for axis, fa in zip((2, 1, 0), f):                               # data is [k, j, i]
        if fa > 1:
            data = uniform_filter1d(data, int(fa), axis=axis, mode="nearest")
        start.append(fa // 2 if fa > 1 else 0)
    sl = tuple(slice(s, None, int(fa)) for s, fa in zip(start[::-1], f[::-1]))
    low = Volume(np.ascontiguousarray(data[sl]), volume.spacing * f, source=volume.source + f" [/{f.tolist()}]")
    s0 = np.array(start, float) - 0.5 * (f % 2 == 0) * (f > 1)   # index of low voxel 0 (filter centre)
    off = (volume.center_index - s0) * volume.spacing - low.center_index * low.spacing
    return low, off


#: the least standard deviation (grey levels) of a prior's echo voxels (> 0) worth registering on
MIN_PRIOR_CONTRAST = 0.05


def check_prior_texture(prior: Volume) -> None:
    """Refuse a prior volume with nothing to register on: no voxel above 0 (0 reads as outside),
    or echo voxels that vary by less than :data:`MIN_PRIOR_CONTRAST` grey levels (a constant
    volume). The ValueError names the volume's source. Every second voxel on each axis is read.

    >>> import numpy as np
    >>> check_prior_texture(Volume(np.full((8, 8, 8), 40, np.float32), (1e-3,) * 3, source="flat.mha"))
    Traceback (most recent call last):
    ...
    ValueError: prior volume flat.mha: no texture to register on: its echo voxels vary by 0.000 grey levels (standard deviation), below 0.05
    """
    d = np.asarray(prior.data)[::2, ::2, ::2]
    echo = d[d > 0]
    name = prior.source
    if echo.size == 0:
        raise ValueError(f"prior volume {name}: no voxel above 0 grey levels (0 reads as outside the "
                         "volume): nothing to register on")
    sd = float(np.std(echo, dtype=np.float64))
    if not sd >= MIN_PRIOR_CONTRAST:
        raise ValueError(f"prior volume {name}: no texture to register on: its echo voxels vary by "
                         f"{sd:.3f} grey levels (standard deviation), below {MIN_PRIOR_CONTRAST:g}")


class SliceRegistration:
    """Registration of 2-D images in one prior volume (module docstring); keeps the prior's
    pyramid. ``register(image, pixel_size, T_init=None) -> RegistrationResult``."""

    def __init__(self, prior: Volume, config: RegistrationConfig | None = None):
        if not isinstance(prior, Volume):
            raise ValueError(f"prior must be a sonoservo Volume, got {type(prior).__name__}")
        check_prior_texture(prior)
        self.prior = prior
        self.config = config or RegistrationConfig()
        self._levels: dict = {}

    def level_volume(self, voxel: float) -> tuple[Volume, np.ndarray]:
        """The prior at about ``voxel`` (m) and its offset (cached)."""
        key = round(float(voxel), 9)
        if key not in self._levels:
            if np.all(voxel <= self.prior.spacing * 1.5):
                self._levels[key] = (self.prior, np.zeros(3))
            else:
                self._levels[key] = _downsample_volume(self.prior, voxel)
        return self._levels[key]

    def factors(self, shape, pixel_size) -> list[int]:
        """Image block factors of the levels, coarse first (halving down to ``finest_pixel``)."""
        g = max(1, int(round(max(shape) / self.config.coarse_size)))
        finest = max(1, int(round(self.config.finest_pixel / max(pixel_size))))
        out = [g]
        while out[-1] > finest:
            out.append(max(finest, out[-1] // 2))
        return out

    def register(self, image, pixel_size, T_init=None, coarse: bool | None = None) -> RegistrationResult:
        """The pose of ``image`` (H, W) grey levels, pixels of ``pixel_size`` (s_x, s_y) m, in the
        prior's F_v; ``T_init`` (4×4) starts the refinement when the coarse search is off
        (``coarse``: None = the config's ``coarse``, False = refine from ``T_init`` only)."""
        img = np.asarray(image, np.float64)
        if img.ndim != 2 or min(img.shape) < 4 or not np.all(np.isfinite(img)):
            raise ValueError(f"image must be a finite 2-D array of at least 4×4 pixels, got shape {img.shape}")
        px = tuple(float(s) for s in np.asarray(pixel_size, float).reshape(2))
        if min(px) <= 0:
            raise ValueError(f"pixel_size must be > 0 m, got {pixel_size!r}")
        cfg, timings, t0 = self.config, {}, time.perf_counter()
        facs = self.factors(img.shape, px)
        pix = tuple(f * max(px) for f in facs)
        self._n_eval = 0
        if cfg.coarse if coarse is None else coarse:
            starts, scores = self._coarse(img, px, facs[0])
        else:
            starts = np.asarray(cfg.center if T_init is None else T_init, float).reshape(1, 4, 4)
            scores = np.full(1, np.nan)
        timings["coarse"] = time.perf_counter() - t0
        cur, score = starts, float("nan")
        for li, f in enumerate(facs):
            t1 = time.perf_counter()
            res = [self._compass(img, px, f, T, li == len(facs) - 1) for T in cur]
            best = int(np.argmax([s for _, s in res]))
            cur, score = np.asarray([res[best][0]]), float(res[best][1])
            timings[f"refine_{f * max(px) * 1e3:.3g}mm"] = time.perf_counter() - t1
        timings["total"] = time.perf_counter() - t0
        return RegistrationResult(cur[0], float(score), starts, scores, self._n_eval, pix, timings)

    def _coarse(self, img, px, f):
        """The coarse grid (module docstring): the ``n_starts`` best poses and their NCC."""
        cfg = self.config
        ext = self.prior.extent
        pix = f * max(px)
        vol, off = self.level_volume(pix)
        tmpl = _block_mean(img, f)
        h, w = tmpl.shape
        xy = cfg.xy_range if cfg.xy_range is not None else min(0.04, 0.5 * max(ext[0], ext[1]))
        pad = int(np.ceil(xy / pix))
        zr = cfg.z_range if cfg.z_range is not None else 0.5 * ext[2]
        zs = cfg.z_step if cfg.z_step is not None else pix
        nz = int(np.floor(zr / zs + 1e-9))
        zs_all = np.arange(-nz, nz + 1) * zs
        nr = int(np.floor(cfg.rot_range / cfg.rot_step + 1e-9))
        angles = np.arange(-nr, nr + 1) * cfg.rot_step
        rots = np.array(np.meshgrid(angles, angles, angles, indexing="ij")).reshape(3, -1).T
        poses = np.array([cfg.center @ se3.pose_from_vector([0, 0, z, *r]) for z in zs_all for r in rots])
        frame = _level_frame(img.shape, px, f, pad)
        best_s = np.empty(len(poses))
        best_uv = np.empty((len(poses), 2), int)
        mask = _block_mean((img > 0).astype(np.float64), f) > 0.5
        for a in range(0, len(poses), 1024):
            planes = render_poses(vol, poses[a:a + 1024], frame, off)
            sc = _shift_ncc(planes, tmpl, mask)
            flat = sc.reshape(sc.shape[0], -1).argmax(axis=1)
            best_s[a:a + 1024] = sc.reshape(sc.shape[0], -1)[np.arange(sc.shape[0]), flat]
            best_uv[a:a + 1024] = np.stack(np.unravel_index(flat, sc.shape[1:]), 1)
        self._n_eval += len(poses) * (2 * pad + 1) ** 2
        shift = np.zeros((len(poses), 4, 4))
        shift[:] = np.eye(4)
        shift[:, 0, 3] = (best_uv[:, 1] - pad) * pix * px[0] / max(px)
        shift[:, 1, 3] = (best_uv[:, 0] - pad) * pix * px[1] / max(px)
        cand = poses @ shift
        return _distinct(cand, best_s, cfg.n_starts, cfg.rot_step, 2 * zs)

    def _compass(self, img, px, f, T, last: bool):
        """Compass search at the level of factor ``f`` from ``T``: (pose, NCC)."""
        cfg = self.config
        pix = f * max(px)
        vol, off = self.level_volume(pix)
        tmpl = _block_mean(img, f)
        mask = _block_mean((img > 0).astype(np.float64), f) > 0.5
        frame = _level_frame(img.shape, px, f)
        half = 0.5 * max(img.shape) * max(px)
        step = np.array([2 * pix, 2 * pix / half])
        stop = np.array(cfg.tol) if last else step / 8
        dirs = np.vstack([np.eye(6), -np.eye(6)])
        score = float(batch_ncc(render_poses(vol, T[None], frame, off), tmpl, mask)[0])
        self._n_eval += 1
        for _ in range(cfg.max_iter):
            if np.all(step < stop):
                break
            d = dirs * np.repeat(step, 3)[None, :]
            cand = np.array([T @ se3.exp_twist(x) for x in d])
            sc = batch_ncc(render_poses(vol, cand, frame, off), tmpl, mask)
            self._n_eval += len(cand)
            k = int(np.argmax(sc))
            if sc[k] > score + 1e-7:
                T, score = cand[k], float(sc[k])
            else:
                step = step / 2
        return T, score


def _shift_ncc(planes: np.ndarray, tmpl: np.ndarray, mask: np.ndarray, min_overlap: float = 0.5) -> np.ndarray:
    """Masked NCC (B, Hp−h+1, Wp−w+1) of the template (h, w) (valid where ``mask``) at every
    shift in ``planes`` (B, Hp, Wp) (valid where > 0): the six weighted sums as correlations by FFT."""
    from scipy import fft

    B, Hp, Wp = planes.shape
    h, w = tmpl.shape
    sh = (fft.next_fast_len(Hp, real=True), fft.next_fast_len(Wp, real=True))
    mp = (planes > 0).astype(np.float32)
    P = (planes - np.float32(128.0)) * mp          # centred grey levels: float32 sums stay exact enough
    mt = mask.astype(np.float32)
    t = np.where(mask, tmpl - 128.0, 0.0).astype(np.float32)
    Fp = [fft.rfft2(a, sh, workers=-1) for a in (mp, P, P * P)]
    Ft = [np.conj(fft.rfft2(a, sh))[None] for a in (mt, t, t * t)]

    def corr(a, b):
        return fft.irfft2(a * b, sh, workers=-1)[:, :Hp - h + 1, :Wp - w + 1]

    n, sp, st = corr(Fp[0], Ft[0]), corr(Fp[1], Ft[0]), corr(Fp[0], Ft[1])
    spp, stt, spt = corr(Fp[2], Ft[0]), corr(Fp[0], Ft[2]), corr(Fp[1], Ft[1])
    return _masked_ratio(np.rint(n).astype(np.float64), sp.astype(np.float64), st.astype(np.float64),
                         spp.astype(np.float64), stt.astype(np.float64), spt.astype(np.float64),
                         min_overlap * mask.sum(), mask.sum())


def _distinct(poses, scores, k: int, rot_sep: float, t_sep: float):
    """The ``k`` best poses (and scores), each at least ``rot_sep`` rad or ``t_sep`` m from the others."""
    order = np.argsort(-scores)
    chosen = []
    for i in order:
        ok = True
        for j in chosen:
            d = se3.inv(poses[j]) @ poses[i]
            if np.linalg.norm(d[:3, 3]) < t_sep and np.linalg.norm(se3.thetau_from_rot(d[:3, :3])) < rot_sep:
                ok = False
                break
        if ok:
            chosen.append(i)
            if len(chosen) == k:
                break
    idx = np.array(chosen, int)
    return poses[idx], scores[idx]


def register_slice(image, pixel_size, prior: Volume, config: RegistrationConfig | None = None,
                   T_init=None) -> RegistrationResult:
    """The pose (4×4, m) of ``image`` (H, W) with pixels ``pixel_size`` (m) in ``prior``'s F_v:
    ``SliceRegistration(prior, config).register(image, pixel_size, T_init)`` (module docstring)."""
    return SliceRegistration(prior, config).register(image, pixel_size, T_init)
