"""On-line estimation of the out-of-plane gradient gz of a 2-D probe (docs/MODEL.md §6.2,
eq. 17–26; paper §IV-B).

A 2-D probe sees one plane, so the elevation component gz of ∇I cannot be filtered
from a single image. :class:`OnlineGradientEstimator` takes (gx, gy) from a 2-D Sobel
(:func:`~.sobel.sobel_2d`, grey levels per metre) and estimates gz per ROI pixel by
sliding least squares over the last N_LS samples (Y = gz·F, F = the elevation
displacement z' in m, Y the unexplained intensity change in grey levels), each sample
of age a (in samples, the newest a = 0) weighted by the forgetting factor β^a; gz is
in grey levels per metre. Images are float32 (nv + 2m, nu + 2m), the ROI grown by
:func:`online_margin` pixels; the outputs are (nv, nu). Motions are 4×4 poses of the
new frame in the previous one (m).

:func:`init_motion_twist` gives the open-loop elevation motion (m/s) of the first
iterations that feeds the estimator its first samples.

Speed: serial numba kernels; OnlineGradientEstimator.update 0.07–0.11 ms per call for a
100×150 ROI (median, 2-core development machine, load 2–4).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from sonoservo.features.sobel import _pixel_size, _pos, _sobel2d_kernel

__all__ = [
    "OnlineGradientEstimator",
    "init_motion_twist",
    "online_margin",
]

#: weights (c1, c0) of the Sobel (gx, gy) at k+1 and k in the in-plane prediction
_MODES = {"mean": (0.5, 0.5), "current": (1.0, 0.0), "previous": (0.0, 1.0)}


class OnlineGradientEstimator:
    """Per-pixel on-line estimate of the out-of-plane gradient gz (docs/MODEL.md §6.2, eq. 17–26).

    Parameters
    ----------
    x, y : float (nv, nu) — probe-frame coordinates (m) of the ROI pixels
        (``probe.roi_xy()``; see :meth:`from_probe`).
    pixel_size : (sx, sy) in m.
    n_ls : sliding-window length N_LS (≥ 1; paper 3).
    beta : forgetting factor β in (0, 1] (paper 0.9).
    eps : threshold ε on R_k (m²); default d0².
    d0 : minimal relevant out-of-plane distance (m); default the mean pixel size.
        Give eps or d0, not both.
    gz0 : initial gz (grey/m), scalar or (nv, nu); default 0.
    in_plane : which (gx, gy) predict the in-plane part of the intensity change:
        ``"mean"`` (default) the mean of the Sobel gradients at k and k+1 (trapezoidal,
        second-order in the displacement), ``"current"`` those at k+1 (the paper's
        choice), ``"previous"`` those at k.
    reference : ``"keyframe"`` (default, ours) or ``"previous"`` (the paper read literally).
        With ``"previous"`` each sample compares two consecutive images, so at a 25 Hz
        servo rate (0.01–0.4 mm of elevation motion per period) R_k rarely exceeds
        ε = d0² and gz stays frozen at its initial estimate. With ``"keyframe"`` the
        sample compares the current image with the image at the last update (the
        *keyframe*), using the odometry accumulated since: a sample is taken, and the
        keyframe moved to the current image, once the RMS elevation displacement z' of
        the ROI pixels since the keyframe reaches d0 ("enough out-of-plane motion
        since the last update"), or the in-plane displacement exceeds
        ``max_inplane_px`` pixels (then the keyframe is refreshed without a sample,
        since the first-order in-plane prediction would be poor).
    max_inplane_px : see ``reference``.
    track : keyframe mode only — warp the gz map and the stored samples by the in-plane
        part of each measured motion, so that they stay attached to the tissue rather
        than to the pixel (a pixel sees another physical point once the probe moves
        in-plane; without this the estimate lags by the in-plane displacement).
    photometric : keyframe mode only — ``"constant"`` (default: grey levels keep their
        value between images), ``"gain"`` or ``"affine"``: a scanner's gain (an offset of
        the log-compressed grey levels) or gain and contrast may change between the
        keyframe and the current image; the change is fitted on each sample (least squares
        of Y − gz·F on [1] or [1, I] over the ROI, with the current gz) and removed from Y,
        so that it is not read as an elevation derivative (docs/MODEL.md §11).

    Model. Between iterations k and k+1, T_k_k1 = (R, t) is the pose of the frame at
    k+1 in the frame at k (odometry). Pixel P = (x, y, 0) at k+1 sees the physical
    point P' = R·P + t of frame k, so (eq. 20–22)
    Y = I_{k+1}(P) − I_k(P) − gx (x' − x) − gy (y' − y) = gz · z',   F = z',
    and (eq. 25–26) R_k = Σ β^(k−j) F_j², Q_k = Σ β^(k−j) F_j Y_j over the last N_LS
    samples, gz = Q_k / R_k where R_k > ε, else gz is kept. The samples live in a ring
    buffer (N_LS, nv, nu) allocated once.
    """

    def __init__(self, x, y, pixel_size, n_ls=3, beta=0.9, eps=None, d0=None, gz0=0.0,
                 in_plane="mean", reference="keyframe", max_inplane_px=6.0,
                 track=True, photometric="constant"):
        if reference not in ("keyframe", "previous"):
            raise ValueError(f"reference must be 'keyframe' or 'previous', got {reference!r}")
        self.reference = reference
        self.max_inplane_px = float(max_inplane_px)
        #: margin (pixels) of the images to feed: 1 for the Sobel, plus the in-plane
        #: displacement the keyframe warp may need
        self.margin = online_margin(reference, self.max_inplane_px)
        self.track = bool(track) and reference == "keyframe"
        self.set_photometric(photometric)
        x = np.asarray(x, dtype=np.float32)
        y = np.asarray(y, dtype=np.float32)
        if x.ndim != 2 or x.shape != y.shape:
            raise ValueError(f"x and y must be 2-D arrays of the same shape, got {x.shape} and {y.shape}")
        self.x = np.ascontiguousarray(x)
        self.y = np.ascontiguousarray(y)
        self.shape = x.shape
        self.pixel_size = _pixel_size(pixel_size)
        if int(n_ls) != n_ls or n_ls < 1:
            raise ValueError(f"n_ls must be an integer ≥ 1, got {n_ls!r}")
        self.n_ls = int(n_ls)
        beta = float(beta)
        if not (0.0 < beta <= 1.0):
            raise ValueError(f"beta must be in (0, 1], got {beta!r}")
        self.beta = beta
        if eps is not None and d0 is not None:
            raise ValueError("give either eps or d0, not both")
        if eps is None:
            d0 = float(np.mean(self.pixel_size)) if d0 is None else _pos("d0", d0)
            eps = d0 * d0
        else:
            eps = float(eps)
            if not math.isfinite(eps) or eps < 0:
                raise ValueError(f"eps must be a finite number ≥ 0 (m²), got {eps!r}")
        self.eps = eps
        if in_plane not in _MODES:
            raise ValueError(f"in_plane must be one of {sorted(_MODES)}, got {in_plane!r}")
        self.in_plane = in_plane
        gz0 = np.asarray(gz0, dtype=np.float32)
        if gz0.shape not in ((), self.shape) or not np.all(np.isfinite(gz0)):
            raise ValueError(f"gz0 must be a finite scalar or an array of shape {self.shape}")
        self._gz0 = gz0
        # weights β^(age) of ring slot l when the newest sample is in slot s: row s
        ages = (np.arange(self.n_ls)[:, None] - np.arange(self.n_ls)[None, :]) % self.n_ls
        self._bw = beta ** ages.astype(np.float64)
        nv, nu = self.shape
        self._I0 = np.zeros((nv, nu), np.float32)
        self._gx = np.zeros((nv, nu), np.float32)
        self._gy = np.zeros((nv, nu), np.float32)
        self._upd = np.zeros((nv, nu), np.bool_)
        # one array holding θ and the ring samples, warped together (track=True)
        self._maps = np.zeros((1 + 2 * self.n_ls, nv, nu), np.float32)
        self._wtmp = np.empty_like(self._maps)
        self._gz = self._maps[0]
        self._F = self._maps[1:1 + self.n_ls]
        self._Y = self._maps[1 + self.n_ls:]
        self._cgx = np.zeros((nv, nu), np.float32)
        self._cgy = np.zeros((nv, nu), np.float32)
        self.d0 = math.sqrt(self.eps)
        # corners/RMS helpers for the keyframe test: moments of the pixel coordinates
        xx = self.x.astype(np.float64)
        yy = self.y.astype(np.float64)
        self._mom = np.array([np.mean(xx * xx), np.mean(yy * yy), np.mean(xx * yy), np.mean(xx), np.mean(yy)])
        self._xy_max = float(np.max(np.abs(xx))), float(np.max(np.abs(yy)))
        self.reset()

    def set_photometric(self, model: str) -> None:
        """The intensity change allowed between the keyframe and the current image:
        ``"constant"``, ``"gain"`` (an offset) or ``"affine"`` (offset and contrast); the
        servo's intensity models ``affine+depth`` maps to ``"affine"``."""
        model = {"affine+depth": "affine"}.get(model, model)
        if model not in ("constant", "gain", "affine"):
            raise ValueError(f"photometric must be 'constant', 'gain' or 'affine', got {model!r}")
        self.photometric = model

    @classmethod
    def from_probe(cls, probe, **kwargs) -> OnlineGradientEstimator:
        """Estimator for the ROI of a :class:`~sonoservo.imaging.probes.Probe2D` (its pixel x, y)."""
        x, y = probe.roi_xy()
        return cls(x, y, probe.pixel_size, **kwargs)

    def reset(self) -> None:
        """Forget every sample and the previous image; gz back to gz0."""
        self._F.fill(0.0)
        self._Y.fill(0.0)
        self._gz[...] = self._gz0
        self._upd.fill(False)
        self._slot = -1
        self._has_prev = False
        self.n_images = 0
        self._M_acc = np.eye(4)
        self.n_samples = 0
        self._g_ref = None

    def carried_state(self) -> tuple[np.ndarray, float]:
        """What a level switch of the pre-filter can carry to the estimator of the new σ:
        (a copy of the gz map (nv, nu) grey/m, the RMS of the in-plane Sobel gradient
        (gx, gy) of the last image, grey/m; 0 before any image). See :meth:`adopt`."""
        if self.n_images == 0:
            return self._gz.copy(), 0.0
        g2 = np.mean(self.gx.astype(np.float64) ** 2) + np.mean(self.gy.astype(np.float64) ** 2)
        return self._gz.copy(), float(math.sqrt(g2 / 2.0))

    def adopt(self, gz, inplane_rms: float = 0.0) -> None:
        """Start from a carried gz map instead of gz0 (a level switch of the pre-filter,
        docs/MODEL.md §6.2): every sample and the keyframe are dropped (they belong to the old
        σ), the gz map becomes ``gz`` (nv, nu) grey/m and, with ``inplane_rms`` > 0 (grey/m,
        the RMS of the in-plane gradient of the last image at the old σ, from
        :meth:`carried_state`), the next image rescales it by RMS(gx, gy) of that image / it:
        smoothing a statistically isotropic texture changes its three derivatives alike, so
        the in-plane gradients measured at both σ give the elevation one's change.

        >>> import numpy as np
        >>> x, y = np.meshgrid(np.arange(8) * 5e-4, 0.01 + np.arange(6) * 5e-4)
        >>> est = OnlineGradientEstimator(x, y, (5e-4, 5e-4))
        >>> est.adopt(np.full((6, 8), 3e4, np.float32))
        >>> float(est.gz[0, 0]), est.n_samples
        (30000.0, 0)
        """
        gz = np.asarray(gz, dtype=np.float32)
        if gz.shape != self.shape or not np.all(np.isfinite(gz)):
            raise ValueError(f"gz must be a finite array of shape {self.shape} (grey/m), got shape {gz.shape}")
        inplane_rms = float(inplane_rms)
        if not (math.isfinite(inplane_rms) and inplane_rms >= 0):
            raise ValueError(f"inplane_rms must be a finite number ≥ 0 (grey/m), got {inplane_rms!r}")
        self.reset()
        self._gz[...] = gz
        self._g_ref = inplane_rms if inplane_rms > 0 else None

    def rekey(self) -> None:
        """Make the next image the keyframe (or, reference ``"previous"``, the image the next
        sample compares with) without a sample; the gz map and the samples are kept."""
        self._has_prev = False

    def _rescale_adopted(self) -> None:
        """The first image after :meth:`adopt`: gz × RMS(gx, gy) now / RMS at the old σ."""
        g2 = np.mean(self.gx.astype(np.float64) ** 2) + np.mean(self.gy.astype(np.float64) ** 2)
        r = math.sqrt(g2 / 2.0) / self._g_ref
        self._g_ref = None
        if math.isfinite(r) and r > 0:
            self._gz *= np.float32(r)

    @property
    def gz(self) -> np.ndarray:
        """Current gz estimate (nv, nu), grey/m (internal array: copy to keep)."""
        return self._gz

    @property
    def gx(self) -> np.ndarray:
        """Sobel gx of the last image (nv, nu), grey/m (internal array)."""
        return self._gx if self.reference == "previous" else self._cgx

    @property
    def gy(self) -> np.ndarray:
        """Sobel gy of the last image (nv, nu), grey/m (internal array)."""
        return self._gy if self.reference == "previous" else self._cgy

    def _rms_z(self, M) -> float:
        """RMS over the ROI of z' = m20 x + m21 y + m23 (m)."""
        a, b, c = M[2, 0], M[2, 1], M[2, 3]
        mxx, myy, mxy, mx, my = self._mom
        v = a * a * mxx + b * b * myy + 2 * a * b * mxy + 2 * a * c * mx + 2 * b * c * my + c * c
        return math.sqrt(max(v, 0.0))

    def _max_inplane(self, M) -> float:
        """Largest in-plane displacement (m) of an ROI corner."""
        xm, ym = self._xy_max
        best = 0.0
        for sx_ in (-xm, xm):
            for sy_ in (-ym, ym):
                dx = (M[0, 0] - 1) * sx_ + M[0, 1] * sy_ + M[0, 3]
                dy = M[1, 0] * sx_ + (M[1, 1] - 1) * sy_ + M[1, 3]
                best = max(best, math.hypot(dx, dy))
        return best

    @property
    def updated(self) -> np.ndarray:
        """Boolean (nv, nu): pixels whose gz was re-estimated (R > ε) at the last update."""
        return self._upd

    def update(self, image, T_k_k1=None):
        """Feed the image at iteration k+1 and the motion since the previous image.

        Parameters
        ----------
        image : float32 (nv + 2, nu + 2) — the ROI grown by a 1-pixel margin.
        T_k_k1 : 4×4 pose of the frame of this image in the frame of the previous one
            (m); ignored for the first image after construction/reset (may be None).

        Returns (gx, gy, gz), each (nv, nu) grey/m: the Sobel in-plane gradient of this
        image and the current gz estimate. They are the estimator's internal arrays,
        overwritten by the next update: copy them to keep them.
        """
        img = np.asarray(image)
        nv, nu = self.shape
        m = self.margin
        if img.shape != (nv + 2 * m, nu + 2 * m):
            raise ValueError(
                f"image must be the ROI + {m}-pixel margin (estimator.margin), shape "
                f"{(nv + 2 * m, nu + 2 * m)}, got {img.shape}")
        if img.dtype != np.float32 or not img.flags.c_contiguous:
            img = np.ascontiguousarray(img, dtype=np.float32)
        if self._has_prev:
            if T_k_k1 is None:
                raise ValueError("T_k_k1 (4×4 relative pose) is required after the first image")
            M = np.asarray(T_k_k1, dtype=np.float64)
            if M.shape != (4, 4) or not np.all(np.isfinite(M)):
                raise ValueError(f"T_k_k1 must be a finite 4×4 pose, got shape {M.shape}")
            slot = (self._slot + 1) % self.n_ls
        else:
            M = np.eye(4)
            slot = max(self._slot, 0)
        sx, sy = self.pixel_size
        c1, c0 = _MODES[self.in_plane]
        if self.reference == "keyframe":
            return self._update_keyframe(img, M)
        _online_kernel(img, self.x, self.y, M, self._has_prev, c1, c0,
                       1.0 / sx, 1.0 / sy, self._I0, self._gx, self._gy, self._F, self._Y,
                       slot, self._bw[slot], self.eps, self._gz, self._upd)
        if self._has_prev:
            self._slot = slot
            self.n_samples += 1
        elif self._g_ref is not None:
            self._rescale_adopted()
        self._has_prev = True
        self.n_images += 1
        return self._gx, self._gy, self._gz

    def _update_keyframe(self, img, M):
        """Keyframe mode: Y = I_{k}(P) − I_key(x', y') with the keyframe image warped to the
        in-plane position (x', y') of P' = M·P (bilinear), F = z'."""
        sx, sy = self.pixel_size
        m = self.margin
        nv, nu = self.shape
        self.n_images += 1
        core = img[m - 1:m + nv + 1, m - 1:m + nu + 1]
        _sobel2d_kernel(core, 1.0 / sx, 1.0 / sy, self._cgx, self._cgy)
        self._upd.fill(False)
        if not self._has_prev:
            self._key = img.copy()
            self._has_prev = True
            self._M_acc = np.eye(4)
            if self._g_ref is not None:
                self._rescale_adopted()
            return self._cgx, self._cgy, self._gz
        self._M_acc = self._M_acc @ M
        Ma = self._M_acc
        if self.track:
            # keep θ attached to the tissue: warp it by this period's in-plane motion
            _warp_maps(self._maps[:1], self.x, self.y, M, 1.0 / sx, 1.0 / sy, self._wtmp[:1])
        take = self._rms_z(Ma) >= self.d0
        refresh = take or self._max_inplane(Ma) > self.max_inplane_px * min(sx, sy)
        if refresh and self.track and self.n_samples > 0:
            # the stored samples were taken at the keyframe: bring them to this frame
            _warp_maps(self._maps[1:], self.x, self.y, Ma, 1.0 / sx, 1.0 / sy, self._wtmp[1:])
        if take and self._max_inplane(Ma) <= (m - 1.5) * min(sx, sy):
            slot = (self._slot + 1) % self.n_ls
            _keyframe_kernel(img, self._key, self.x, self.y, Ma, m, 1.0 / sx, 1.0 / sy,
                             self._F[slot], self._Y[slot])
            if self.photometric != "constant":
                self._remove_photometric(img[m:m + nv, m:m + nu], self._F[slot], self._Y[slot])
            _ls_kernel(self._F, self._Y, self._bw[slot], self.eps, self._gz, self._upd)
            self._slot = slot
            self.n_samples += 1
        if refresh:  # the keyframe moves to this image (with or without a sample)
            self._key[...] = img
            self._M_acc = np.eye(4)
        return self._cgx, self._cgy, self._gz

    def _remove_photometric(self, I, F, Y) -> None:
        """Fit Y − gz·F ≈ a (+ b·I) over the pixels of the sample and remove it from Y."""
        ok = F != 0.0
        if np.count_nonzero(ok) < 16:
            return
        r = (Y - self._gz * F)[ok].astype(np.float64)
        if self.photometric == "gain":
            Y[ok] -= np.float32(np.median(r))
            return
        Iv = I[ok].astype(np.float64)
        A = np.stack([np.ones_like(Iv), Iv], axis=1)
        coef = np.linalg.lstsq(A, r, rcond=None)[0]
        Y[ok] -= (coef[0] + coef[1] * Iv).astype(np.float32)


@nb.njit(cache=True, fastmath=True)
def _online_kernel(img, x, y, M, has_prev, c1, c0, inv_sx, inv_sy, I0, gx, gy, Fb, Yb, slot,
                   bw, eps, theta, upd):
    """One step of the on-line estimator (see OnlineGradientEstimator.update).

    In-plane gradient used in Y: c1·g(k+1) + c0·g(k). Row-wise passes so that the
    inner loops vectorise.
    """
    nv, nu = x.shape
    n_ls = Fb.shape[0]
    ax = np.float32(0.125 * inv_sx)
    ay = np.float32(0.125 * inv_sy)
    m00 = np.float32(M[0, 0] - 1.0)
    m01 = np.float32(M[0, 1])
    m03 = np.float32(M[0, 3])
    m10 = np.float32(M[1, 0])
    m11 = np.float32(M[1, 1] - 1.0)
    m13 = np.float32(M[1, 3])
    m20 = np.float32(M[2, 0])
    m21 = np.float32(M[2, 1])
    m23 = np.float32(M[2, 3])
    c1 = np.float32(c1)
    c0 = np.float32(c0)
    eps = np.float32(eps)
    g1x = np.empty(nu, np.float32)
    g1y = np.empty(nu, np.float32)
    R = np.empty(nu, np.float32)
    Q = np.empty(nu, np.float32)
    for i in range(nv):
        for k in range(nu):
            g1x[k] = ax * ((img[i, k + 2] - img[i, k]) + 2.0 * (img[i + 1, k + 2] - img[i + 1, k])
                           + (img[i + 2, k + 2] - img[i + 2, k]))
            g1y[k] = ay * ((img[i + 2, k] - img[i, k]) + 2.0 * (img[i + 2, k + 1] - img[i, k + 1])
                           + (img[i + 2, k + 2] - img[i, k + 2]))
        if has_prev:
            for k in range(nu):
                xx = x[i, k]
                yy = y[i, k]
                ddx = m00 * xx + m01 * yy + m03
                ddy = m10 * xx + m11 * yy + m13
                gxm = c1 * g1x[k] + c0 * gx[i, k]
                gym = c1 * g1y[k] + c0 * gy[i, k]
                Fb[slot, i, k] = m20 * xx + m21 * yy + m23
                Yb[slot, i, k] = img[i + 1, k + 1] - I0[i, k] - gxm * ddx - gym * ddy
            for k in range(nu):
                R[k] = 0.0
                Q[k] = 0.0
            for l in range(n_ls):
                w = np.float32(bw[l])
                for k in range(nu):
                    fl = Fb[l, i, k]
                    R[k] += w * fl * fl
                    Q[k] += w * fl * Yb[l, i, k]
            for k in range(nu):
                ok = R[k] > eps
                upd[i, k] = ok
                theta[i, k] = Q[k] / R[k] if ok else theta[i, k]
        for k in range(nu):
            I0[i, k] = img[i + 1, k + 1]
            gx[i, k] = g1x[k]
            gy[i, k] = g1y[k]


@nb.njit(cache=True, fastmath=True)
def _warp_maps(maps, x, y, M, inv_sx, inv_sy, tmp):
    """maps[:, P] ← maps[:, (x', y')] (bilinear), P' = M·P; pixels mapped outside keep theirs."""
    K, nv, nu = maps.shape
    if K == 1:
        _warp_one(maps[0], x[0, 0], y[0, 0], (x[0, nu - 1] - x[0, 0]) / max(nu - 1, 1),
                  (y[nv - 1, 0] - y[0, 0]) / max(nv - 1, 1), M, inv_sx, inv_sy,
                  tmp[0])
        return
    # regular pixel grid: the source position is affine in (i, k); one position, K maps
    # the grid step from the whole span: float32 neighbours differ by ~1e-5 of a step
    dx = (x[0, nu - 1] - x[0, 0]) / max(nu - 1, 1)
    dy = (y[nv - 1, 0] - y[0, 0]) / max(nv - 1, 1)
    x00 = x[0, 0]
    y00 = y[0, 0]
    a00 = M[0, 0] * dx * inv_sx
    a01 = M[0, 1] * dy * inv_sx
    a10 = M[1, 0] * dx * inv_sy
    a11 = M[1, 1] * dy * inv_sy
    b0 = (M[0, 0] * x00 + M[0, 1] * y00 + M[0, 3] - x00) * inv_sx
    b1 = (M[1, 0] * x00 + M[1, 1] * y00 + M[1, 3] - y00) * inv_sy
    for i in range(nv):
        for k in range(nu):
            uu = b0 + a01 * i + a00 * k
            vv = b1 + a11 * i + a10 * k
            if uu < 0.0 or vv < 0.0 or uu >= nu - 1 or vv >= nv - 1:
                for c in range(K):
                    tmp[c, i, k] = maps[c, i, k]
                continue
            iu = int(uu)
            iv = int(vv)
            fu = np.float32(uu - iu)
            fv = np.float32(vv - iv)
            w00 = (1 - fu) * (1 - fv)
            w01 = fu * (1 - fv)
            w10 = (1 - fu) * fv
            w11 = fu * fv
            for c in range(K):
                tmp[c, i, k] = (w00 * maps[c, iv, iu] + w01 * maps[c, iv, iu + 1]
                                + w10 * maps[c, iv + 1, iu] + w11 * maps[c, iv + 1, iu + 1])
    maps[...] = tmp


@nb.njit(cache=True, fastmath=True)
def _warp_one(m, x00, y00, dx, dy, M, inv_sx, inv_sy, tmp):
    """One map, regular pixel grid (x = x00 + k·dx, y = y00 + i·dy): branch-free bilinear,
    source positions clamped to the grid (a pixel mapped outside takes the edge value)."""
    nv, nu = m.shape
    umax = np.float32(nu - 1.001)
    vmax = np.float32(nv - 1.001)
    a00 = np.float32(M[0, 0] * dx * inv_sx)
    a01 = np.float32(M[0, 1] * dy * inv_sx)
    a10 = np.float32(M[1, 0] * dx * inv_sy)
    a11 = np.float32(M[1, 1] * dy * inv_sy)
    b0 = (M[0, 0] * x00 + M[0, 1] * y00 + M[0, 3] - x00) * inv_sx
    b1 = (M[1, 0] * x00 + M[1, 1] * y00 + M[1, 3] - y00) * inv_sy
    for i in range(nv):
        ru = np.float32(b0 + a01 * i)
        rv = np.float32(b1 + a11 * i)
        for k in range(nu):
            uu = min(max(ru + a00 * k, np.float32(0.0)), umax)
            vv = min(max(rv + a10 * k, np.float32(0.0)), vmax)
            iu = np.int32(uu)
            iv = np.int32(vv)
            fu = uu - iu
            fv = vv - iv
            tmp[i, k] = ((1 - fv) * ((1 - fu) * m[iv, iu] + fu * m[iv, iu + 1])
                         + fv * ((1 - fu) * m[iv + 1, iu] + fu * m[iv + 1, iu + 1]))
    m[...] = tmp


@nb.njit(cache=True, fastmath=True)
def _keyframe_kernel(img, key, x, y, M, m, inv_sx, inv_sy, F, Y):
    """F = z' and Y = img(P) − key(x', y') (bilinear) for every ROI pixel P."""
    nv, nu = x.shape
    x00 = x[0, 0]
    y00 = y[0, 0]
    H, W = key.shape
    for i in range(nv):
        for k in range(nu):
            xx = x[i, k]
            yy = y[i, k]
            xp = M[0, 0] * xx + M[0, 1] * yy + M[0, 3]
            yp = M[1, 0] * xx + M[1, 1] * yy + M[1, 3]
            zp = M[2, 0] * xx + M[2, 1] * yy + M[2, 3]
            uu = (xp - x00) * inv_sx + m
            vv = (yp - y00) * inv_sy + m
            iu = int(np.floor(uu))
            iv = int(np.floor(vv))
            if iu < 0 or iv < 0 or iu >= W - 1 or iv >= H - 1:
                F[i, k] = 0.0
                Y[i, k] = 0.0
                continue
            fu = uu - iu
            fv = vv - iv
            kv = ((1 - fv) * ((1 - fu) * key[iv, iu] + fu * key[iv, iu + 1])
                  + fv * ((1 - fu) * key[iv + 1, iu] + fu * key[iv + 1, iu + 1]))
            F[i, k] = zp
            Y[i, k] = img[i + m, k + m] - kv


@nb.njit(cache=True, fastmath=True)
def _ls_kernel(Fb, Yb, bw, eps, theta, upd):
    """Sliding least squares (eq. 24–26) over the ring: θ = Q/R where R > ε."""
    n_ls, nv, nu = Fb.shape
    for i in range(nv):
        for k in range(nu):
            R = 0.0
            Q = 0.0
            for l in range(n_ls):
                f = Fb[l, i, k]
                R += bw[l] * f * f
                Q += bw[l] * f * Yb[l, i, k]
            ok = R > eps
            upd[i, k] = ok
            if ok:
                theta[i, k] = Q / R


def online_margin(reference="keyframe", max_inplane_px=6.0) -> int:
    """Image margin (pixels) the on-line estimator needs around the ROI."""
    return 1 if reference == "previous" else 2 + int(math.ceil(max_inplane_px))


def init_motion_twist(k, n_init=5, speed=0.02):
    """Open-loop initialisation of the on-line estimator (paper §V: 5 iterations).

    Returns the probe twist (vx, vy, vz, wx, wy, wz) = (0, 0, speed, 0, 0, 0) (m/s,
    probe frame) for iterations 0 ≤ k < n_init, and None afterwards (closed loop).
    For the first samples to count, the elevation step speed·dt must exceed d0 (about
    one pixel): e.g. 0.6 mm pixels at dt = 40 ms need speed ≥ 15 mm/s; the default
    20 mm/s moves 0.8 mm per iteration there.
    """
    if int(k) != k or k < 0:
        raise ValueError(f"k (iteration index) must be an integer ≥ 0, got {k!r}")
    if int(n_init) != n_init or n_init < 0:
        raise ValueError(f"n_init must be an integer ≥ 0, got {n_init!r}")
    speed = float(speed)
    if not math.isfinite(speed) or speed == 0.0:
        raise ValueError(f"speed must be a finite non-zero elevation speed (m/s), got {speed!r}")
    if k >= n_init:
        return None
    return np.array([0.0, 0.0, speed, 0.0, 0.0, 0.0])
