"""A servo law that holds on under real imaging effects (docs/MODEL.md §11): per-pixel weights
in the normal equations and the joint estimation of an intensity change.

Weights (``RobustConfig.weights``, e.g. ``"tukey+confidence"``):

- an M-estimator on the residual r (the visual error less its photometric fit), with the
  robust scale σ̂ = 1.4826 · median|r − median r| (MAD):
  Huber  w = 1 for |r| ≤ kσ̂, kσ̂/|r| beyond (k = 1.345);
  Tukey  w = (1 − (r/cσ̂)²)² for |r| < cσ̂, 0 beyond (c = 4.685);
  one reweighting per servo iteration (the servo is itself the iteration of IRLS);
- an ultrasound confidence map computed from the current image itself
  (:func:`confidence_map`): low where there is no echo (shadow, lost contact) and below
  strong reflectors;
- the product of both when combined. The weighted normal equations are those of the rows
  √w·L and √w·e: since every row of L (eq. 13/29) is linear in ∇I, they are the plain fused
  normal equations of √w·∇I and √w·e (L is never formed).

Intensity model (``RobustConfig.intensity``): on a log-compressed B-mode image a scanner's
gain change of G dB shifts every grey level by G·255/DR (DR the displayed dynamic range)
and a TGC change shifts them in proportion to depth. The features are modelled as
s = s_geom(r) + P θ with P the photometric columns (N, m) and θ nuisance parameters:

- ``constant``: m = 0 (the paper);
- ``gain``: P = [1] (an offset: a gain change in dB);
- ``affine``: P = [1, s] (offset and contrast);
- ``affine+depth``: P = [1, s, y] (and a depth-proportional offset: TGC).

The extended interaction matrix is [L, P] (its finite-difference check is in the tests);
the error is explained as e ≈ L x + P θ (weighted least squares), whose normal equations
[[H, B], [Bᵀ, D]] [x; θ] = [b; d] (B = LᵀWP, D = PᵀWP, d = PᵀWe) are reduced by the Schur
complement of the photometric block:  H' = H − B D⁻¹ Bᵀ,  b' = b − B D⁻¹ d,  x = H'⁻¹ b',
v = −λ x (Gauss–Newton; LM damps H'), and θ = D⁻¹(d − Bᵀx) is reported. The stop tests use
the compensated error e − Pθ.

>>> import numpy as np
>>> RobustConfig(weights="tukey+confidence", intensity="affine").terms
('tukey', 'confidence')
>>> w = np.empty(5, np.float32)
>>> [round(float(x), 3) for x in m_weights(np.array([0.0, 1, -1, 2, 50], np.float32), 1.0, "tukey", w)]
[1.0, 0.911, 0.911, 0.669, 0.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from sonoservo.servo.interaction import interaction_row

__all__ = ["RobustConfig", "WEIGHTS", "INTENSITY_MODELS", "mad_scale", "m_weights", "confidence_map",
           "photometric_columns", "projected_terms", "reduce_normal_equations", "RobustLaw"]

WEIGHTS = ("none", "huber", "tukey", "confidence")
INTENSITY_MODELS = ("constant", "gain", "affine", "affine+depth")
_N_COLUMNS = dict(zip(INTENSITY_MODELS, range(4)))   # photometric columns of each model: [], [1], [1, s], [1, s, y]
_MAD = 1.4826   # MAD → σ for Gaussian residuals


@dataclass
class RobustConfig:
    """Weights and intensity model of the law (SI; grey levels for intensities).

    weights : ``"none"``, ``"huber"``, ``"tukey"``, ``"confidence"`` or an M-estimator and the
        confidence joined by ``+`` (``"tukey+confidence"``).
    intensity : ``"constant"``, ``"gain"``, ``"affine"`` or ``"affine+depth"`` (module doc).
    huber_k, tukey_c : the M-estimators' constants in units of σ̂ (95 % efficiency).
    scale_floor : smallest σ̂ (grey levels): at an exact match the MAD is 0.
    confidence_beta : attenuation of the confidence per grey level of excess echo and metre
        of depth (1/(grey·m)); confidence_floor : the grey level of "no echo" (noise);
        confidence_smooth : depth (m) over which the echo level is averaged;
        confidence_reflector : echo (× the tissue's median echo) above which a reflector attenuates;
        confidence_erosion : the map is eroded (a minimum filter) over this many pre-filter σ, so
        that the pixels the pre-filter mixed with a shadow or a lost scan line are not trusted
        either (0: no erosion); confidence_cut : confidences below it count as 0 (the noise of a
        lost scan line leaves a trace of "echo": its gradients, e.g. gz between two noisy
        images, are large and must not enter the law even with a small weight).
    min_usable : the run stops (``UNUSABLE_IMAGE``) when the usable part of the ROI falls
        below this fraction (0 disables): with ``confidence``, the mean confidence before its
        erosion (the part that carries signal); else the mean M-estimator weight (the part
        that agrees with the desired image; by the MAD at least about half of it).

    >>> RobustConfig().active
    False
    """

    weights: str = "none"
    intensity: str = "constant"
    huber_k: float = 1.345
    tukey_c: float = 4.685
    scale_floor: float = 0.5
    confidence_beta: float = 8.0
    confidence_floor: float = 8.0
    confidence_smooth: float = 1.5e-3
    confidence_reflector: float = 1.5
    confidence_erosion: float = 1.0
    confidence_cut: float = 0.25
    min_usable: float = 0.25

    def __post_init__(self):
        terms = self.terms
        if len(terms) != len(set(terms)) or any(t not in WEIGHTS for t in terms) or (
                "none" in terms and len(terms) > 1) or sum(t in ("huber", "tukey") for t in terms) > 1:
            raise ValueError(f"weights {self.weights!r}: expected one of {', '.join(WEIGHTS)}, or an "
                             "M-estimator and the confidence joined by '+' (e.g. tukey+confidence)")
        if self.intensity not in INTENSITY_MODELS:
            raise ValueError(f"intensity model {self.intensity!r}: expected one of {', '.join(INTENSITY_MODELS)}")
        for name in ("huber_k", "tukey_c", "scale_floor", "confidence_beta", "confidence_floor",
                     "confidence_smooth", "confidence_reflector"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RobustConfig.{name} must be > 0, got {v!r}")
        if not (math.isfinite(self.confidence_erosion) and self.confidence_erosion >= 0):
            raise ValueError(f"RobustConfig.confidence_erosion must be ≥ 0 (pre-filter σ), got {self.confidence_erosion!r}")
        if not (0.0 <= self.confidence_cut < 1.0):
            raise ValueError(f"RobustConfig.confidence_cut must be in [0, 1), got {self.confidence_cut!r}")
        if not (0.0 <= self.min_usable < 1.0):
            raise ValueError(f"RobustConfig.min_usable must be in [0, 1), got {self.min_usable!r}")

    @property
    def terms(self) -> tuple[str, ...]:
        return tuple(t.strip() for t in str(self.weights).lower().split("+"))

    @property
    def estimator(self) -> str | None:
        """'huber', 'tukey' or None."""
        return next((t for t in self.terms if t in ("huber", "tukey")), None)

    @property
    def confidence(self) -> bool:
        return "confidence" in self.terms

    @property
    def active(self) -> bool:
        return self.terms != ("none",) or self.intensity != "constant"


def mad_scale(r: np.ndarray, floor: float = 0.0) -> float:
    """The robust scale σ̂ = 1.4826 · median|r − median r| of residuals r (grey levels), ≥ floor.

    >>> mad_scale(np.array([0.0, 1, -1, 2, -2, 100]))
    2.2239
    """
    r = np.asarray(r).reshape(-1)
    med = np.median(r)
    return max(float(_MAD * np.median(np.abs(r - med))), float(floor))


@nb.njit(cache=True, fastmath=True)
def _m_weights(r, scale, tukey, k, out):
    inv = 1.0 / (k * scale)
    for i in range(r.shape[0]):
        u = abs(r[i]) * inv
        if tukey:
            out[i] = (1.0 - u * u) ** 2 if u < 1.0 else 0.0
        else:
            out[i] = 1.0 if u <= 1.0 else 1.0 / u
    return out


def m_weights(r: np.ndarray, scale: float, kind: str, out: np.ndarray, k: float | None = None) -> np.ndarray:
    """Huber or Tukey weights (in [0, 1]) of residuals r (N,) for the robust scale σ̂ (grey
    levels); ``k`` defaults to 1.345 (Huber) or 4.685 (Tukey). Written into ``out`` (N,)."""
    tukey = kind == "tukey"
    if k is None:
        k = 4.685 if tukey else 1.345
    return _m_weights(r, float(scale), tukey, float(k), out)


@nb.njit(cache=True, fastmath=True)
def _confidence(img, dy, beta, floor, half, reflector, out):
    nv, nu = img.shape
    m = np.empty((nv, nu))
    for u in range(nu):
        for v in range(nv):                      # the echo averaged over ±half rows
            lo = max(v - half, 0)
            hi = min(v + half + 1, nv)
            acc = 0.0
            for t in range(lo, hi):
                acc += img[t, u]
            m[v, u] = acc / (hi - lo)
    echo = m.ravel()
    echo = echo[echo > floor]
    # the tissue's typical echo: the median of what comes back above the noise floor
    ref = np.median(echo) if echo.size > 0 else floor + 2.0
    ref = max(ref, floor + 2.0)
    lo_ref = floor + 0.5 * (ref - floor)         # echo at half the typical one: full confidence
    strong = reflector * ref                     # echo above this attenuates what lies below
    for u in range(nu):
        reach = 0.0                              # the strongest echo at or below v: the beam got there
        for v in range(nv - 1, -1, -1):
            reach = max(reach, m[v, u])
            sig = (reach - floor) / (lo_ref - floor)
            out[v, u] = 0.0 if sig < 0.0 else (1.0 if sig > 1.0 else sig)
        att = 0.0
        for v in range(nv):
            out[v, u] *= math.exp(-beta * att)
            if m[v, u] > strong:
                att += (m[v, u] - strong) * dy
    return out


def confidence_map(image: np.ndarray, pixel_size: float, beta: float = 8.0, floor: float = 8.0,
                   smooth: float = 1.5e-3, reflector: float = 1.5, out: np.ndarray | None = None) -> np.ndarray:
    """A scan-line ultrasound confidence map (nv, nu) in [0, 1] of a B-mode image (nv, nu)
    whose rows go away from the probe (docs/MODEL.md §11).

    With Ī the echo averaged over ``smooth`` metres of depth along each column (a scan line),
    R(v) = max_{v' ≥ v} Ī(v') the strongest echo at or below depth v (the beam reached
    there) and Ī_m the median echo of the pixels above the noise floor (the tissue's level):
    c = clip((R − floor) / (½(Ī_m − floor)), 0, 1) · exp(−β ∫₀ᵛ max(Ī − reflector·Ī_m, 0) dy).
    The first factor is low where no echo above the noise ``floor`` (grey levels) comes back
    from that depth or deeper: a shadow, lost contact — but not an anechoic region with
    tissue below it; the second decays below strong reflectors (echo above ``reflector`` ×
    the mean; β in 1/(grey·m)) down the scan line. ``pixel_size`` is the axial pixel size (m).

    >>> img = np.full((40, 3), 100.0, np.float32); img[10:12, 1] = 255.0; img[12:, 1] = 2.0
    >>> c = confidence_map(img, 0.5e-3)
    >>> bool(c[30, 0] > 0.9), bool(c[30, 1] < 0.1)
    (True, True)
    """
    img = np.ascontiguousarray(image, np.float32)
    if img.ndim != 2:
        raise ValueError(f"confidence_map needs a 2-D image (rows along depth), got shape {img.shape}")
    out = np.empty(img.shape, np.float32) if out is None else out
    half = max(int(round(0.5 * smooth / pixel_size)), 0)
    return _confidence(img, float(pixel_size), float(beta), float(floor), half, float(reflector), out)


def photometric_columns(model: str, s: np.ndarray, y: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The photometric columns P (m, N) of an intensity model: [1], [1, s] or [1, s, y·1000]
    (y the probe-frame depth in m, taken in mm to keep the columns of comparable scale).

    >>> photometric_columns("affine", np.array([10.0, 20.0]), np.array([0.01, 0.02])).tolist()
    [[1.0, 1.0], [10.0, 20.0]]
    """
    m = _N_COLUMNS[model]
    n = s.size
    P = np.empty((m, n), np.float32) if out is None else out
    if m >= 1:
        P[0] = 1.0
    if m >= 2:
        P[1] = s.reshape(-1)
    if m >= 3:
        P[2] = y.reshape(-1) * 1e3
    return P


@nb.njit(cache=True, fastmath=True)
def _projected(gx, gy, gz, x, y, z, P, B):
    m, n = P.shape
    for r in range(6):
        for c in range(m):
            B[r, c] = 0.0
    for i in range(n):
        ls = interaction_row(gx, gy, gz, x, y, z, i)
        for c in range(m):
            p = np.float64(P[c, i])
            for r in range(6):
                B[r, c] += ls[r] * p


def projected_terms(gx, gy, gz, x, y, z, P: np.ndarray) -> np.ndarray:
    """B = Lᵀ P (6, m) for the interaction rows of ∇I = (gx, gy, gz) at (x, y, z) and the
    columns P (m, N), in one pass without forming L (eq. 13/29).

    >>> B = projected_terms(*[np.ones(2, np.float32)] * 3, *[np.zeros(2, np.float32)] * 3, np.ones((1, 2), np.float32))
    >>> B[:, 0].tolist()
    [2.0, 2.0, 2.0, 0.0, 0.0, 0.0]
    """
    B = np.empty((6, P.shape[0]))
    _projected(gx, gy, gz, x, y, z, np.ascontiguousarray(P, np.float32), B)
    return B


def reduce_normal_equations(H, b, B, D, d):
    """Eliminate the photometric parameters θ from the normal equations of [L, P]:
    returns (H', b', G) with H' = H − B D⁻¹ Bᵀ, b' = b − B D⁻¹ d and G = D⁻¹ (so that
    θ = G (d − Bᵀx) for the solution x = H'⁻¹ b'). D is m×m, B 6×m, d (m,).

    >>> import numpy as np
    >>> Hr, br, _ = reduce_normal_equations(np.eye(6), np.ones(6), np.zeros((6, 1)), np.eye(1), np.ones(1))
    >>> bool(np.allclose(Hr, np.eye(6)) and np.allclose(br, 1))
    True
    """
    G = np.linalg.inv(D)
    BG = B @ G
    return H - BG @ B.T, b - BG @ d, G


class RobustLaw:
    """The per-step state of the weighted / photometric law for one sensor geometry.

    ``prepare(s, e, image, y)`` returns the weights w (N,) (or None) and fills the scaled
    copies that the normal equations take; ``usable`` is the mean weight of the last step;
    ``reduce(...)`` applies the photometric elimination. Buffers are allocated once per
    geometry (N features).
    """

    def __init__(self, config: RobustConfig, n: int, feature_shape: tuple[int, ...], pixel_size: float):
        self.cfg = config
        self.n = n
        self.shape = feature_shape
        self.pixel_size = float(pixel_size)
        m = _N_COLUMNS[config.intensity]
        self.m = m
        self.w = np.ones(n, np.float32)
        self._sw = np.ones(n, np.float32)
        self._r = np.empty(n, np.float32)
        self._mw = np.empty(n, np.float32)
        self._conf = np.empty(feature_shape, np.float32)
        self._g = np.empty((3, n), np.float32)
        self._e = np.empty(n, np.float32)
        self._P = np.empty((m, n), np.float32)
        self._Pw = np.empty((m, n), np.float32)
        self.usable = 1.0
        self.theta = np.zeros(m)
        self.scale = float("nan")
        self.dead_columns = 0.0
        self.signal = 1.0
        self.last = None

    def _photometric_residual(self, e: np.ndarray, w: np.ndarray | None) -> np.ndarray:
        """e less its (weighted) least-squares fit on the photometric columns."""
        if self.m == 0:
            return e
        P = self._P
        Pw = P if w is None else np.multiply(P, w, out=self._Pw)
        D = Pw @ P.T
        th = np.linalg.lstsq(D, Pw @ e, rcond=None)[0]
        np.subtract(e, (th @ P).astype(np.float32), out=self._r)
        return self._r

    def prepare(self, s, e, image, y, sigma: float = 0.0):
        """The weights of this step (None when there are none) from the features s, the error
        e (N,), the ROI image (the feature shape), the depths y (N,, m) and the pre-filter σ (m)."""
        cfg = self.cfg
        if self.m:
            photometric_columns(cfg.intensity, s, y, out=self._P)
        w = None
        if cfg.confidence:
            planes = np.asarray(image).reshape((-1,) + self.shape[-2:])
            conf = self._conf.reshape(planes.shape)
            for k in range(planes.shape[0]):
                confidence_map(planes[k], self.pixel_size, cfg.confidence_beta, cfg.confidence_floor,
                               cfg.confidence_smooth, cfg.confidence_reflector, out=conf[k])
            self.signal = float(conf.mean(dtype=np.float64))   # the part with signal, before the erosion
            self.dead_columns = float(np.mean(conf.max(axis=-2) < 0.1))
            r = int(math.ceil(cfg.confidence_erosion * sigma / self.pixel_size))
            if r > 0:
                from scipy.ndimage import minimum_filter

                size = (1,) * (conf.ndim - 2) + (2 * r + 1, 2 * r + 1)
                conf[...] = minimum_filter(conf, size=size, mode="nearest")
            w = self.w
            w[:] = conf.reshape(-1)
            w[w < cfg.confidence_cut] = 0.0   # a trace of echo in noise is not signal
        if cfg.estimator is not None:
            r = self._photometric_residual(e, w)
            sample = r   # the scale of the residuals where the image carries signal
            if w is not None and np.count_nonzero(w > 0.5) > 10:
                sample = r[w > 0.5]
            self.scale = mad_scale(sample, cfg.scale_floor)
            k = cfg.tukey_c if cfg.estimator == "tukey" else cfg.huber_k
            mw = m_weights(r, self.scale, cfg.estimator, self._mw, k)
            if w is None:
                w = self.w
                w[:] = mw
            else:
                w *= mw
        if cfg.confidence:
            self.usable = self.signal
        else:
            self.usable = 1.0 if w is None else float(w.mean(dtype=np.float64))
        self.last = w
        return w

    def unusable_message(self) -> str:
        """Why the ROI is unusable: the mean weight and, when whole scan lines carry no echo,
        how many (contact loss), else low confidence or outliers (a shadow, an occlusion)."""
        cfg = self.cfg
        msg = (f"only {100 * self.usable:.0f} % of the ROI is usable (mean weight {self.usable:.2f} "
               f"< min_usable {cfg.min_usable:g})")
        if cfg.confidence and self.dead_columns > 0.05:
            return msg + (f": {100 * self.dead_columns:.0f} % of the scan lines carry no echo "
                          "(contact loss?)")
        if cfg.confidence:
            return msg + ": low ultrasound confidence (a shadow or lost contact under part of the ROI)"
        return msg + ": most pixels are outliers to the desired image (an occlusion, a shadow, a gain jump?)"

    def scaled(self, gx, gy, gz, e, w):
        """(√w·gx, √w·gy, √w·gz, √w·e) into the law's buffers (the weighted normal equations)."""
        sw = np.sqrt(w, out=self._sw)
        g = self._g
        np.multiply(gx, sw, out=g[0])
        np.multiply(gy, sw, out=g[1])
        np.multiply(gz, sw, out=g[2])
        np.multiply(e, sw, out=self._e)
        return g[0], g[1], g[2], self._e

    def reduce(self, H, b, g3, x, y, z, e, w):
        """(H', b', ok) with the photometric parameters eliminated (module doc); g3 and e are
        the (scaled) gradient and error, w the weights or None. ok is False (H, b returned
        unchanged) when the photometric block is singular (a uniform ROI)."""
        P = self._P
        if w is None:
            D = (P @ P.T).astype(np.float64)
            Ps = P
        else:
            D = (np.multiply(P, w, out=self._Pw) @ P.T).astype(np.float64)
            Ps = np.multiply(P, self._sw, out=self._Pw)
        if not np.all(np.isfinite(D)) or np.linalg.cond(D) > 1e10:
            return H, b, False
        B = projected_terms(*g3, x, y, z, Ps)
        d = (Ps @ e).astype(np.float64)
        Hr, br, G = reduce_normal_equations(H, b, B, D, d)
        self._B, self._d, self._G = B, d, G
        return Hr, br, True

    def compensated_error(self, e: np.ndarray, w: np.ndarray | None) -> float:
        """The visual error left once the photometric fit θ is removed, weighted by w:
        √(Σ w (e − Pᵀθ)² / Σ w) (grey levels); the stop tests use it."""
        r = e if self.m == 0 else e - (self.theta @ self._P).astype(np.float32)
        if w is None:
            return float(np.sqrt(np.dot(r, r) / r.size))
        sw = float(w.sum(dtype=np.float64))
        return float(np.sqrt(np.dot(w * r, r) / sw)) if sw > 0 else float("inf")

    def estimate_theta(self, x: np.ndarray) -> np.ndarray:
        """θ = D⁻¹(d − Bᵀx) for the geometric solution x = H'⁻¹b' (before the gain λ)."""
        self.theta = self._G @ (self._d - self._B.T @ x)
        return self.theta
