"""Measurement noise of the simulated world (docs/MODEL.md §2 "Disturbances"): image and pose noise.

:class:`IntensityNoise` adds N(0, σ²) to rendered images, in grey levels. The paper gives
"a variance of 3 grey levels": it is taken literally as σ² = 3 grey² (σ ≈ 1.73 grey).

:class:`PoseNoise` perturbs a measured pose (4×4, m) as ``T · exp(n)``, ``n`` Gaussian per
axis in the *body* frame of ``T`` (m for translation, rad for rotation); the paper's "3 mm
and 1°" are used as *standard deviations* (a variance in mm would not be a length).
"""

from __future__ import annotations

import math

import numpy as np

from sonoservo.se3 import exp_twist

__all__ = ["IntensityNoise", "PoseNoise"]


#: the largest intensity-noise variance (grey²): σ = 255, the whole 8-bit range
MAX_VARIANCE = 255.0 ** 2


class IntensityNoise:
    """Additive Gaussian noise N(0, σ²) on rendered grey levels.

    Parameters
    ----------
    variance : float
        σ² in grey² (≥ 0). The paper's "variance of 3 grey levels" is taken as σ² = 3
        (σ ≈ 1.73 grey levels). 0 disables the noise.
    seed : int, numpy Generator or None
        Seed of the generator (deterministic for a given seed and call sequence).
    clip : (lo, hi) or None
        Optionally clip the noisy grey levels, e.g. (0, 255); default none.
    """

    def __init__(self, variance: float = 3.0, seed=None, clip: tuple[float, float] | None = None):
        variance = float(variance)
        if not (math.isfinite(variance) and 0 <= variance <= MAX_VARIANCE):
            raise ValueError(f"variance: must be in [0, {MAX_VARIANCE:g}] grey² (σ ≤ 255 grey levels), got {variance}")
        if clip is not None:
            lo, hi = (float(c) for c in clip)
            if not lo < hi:
                raise ValueError(f"clip: expected (lo, hi) with lo < hi, got {clip}")
            clip = (lo, hi)
        self.variance = variance
        self.sigma = math.sqrt(variance)
        self.clip = clip
        self.rng = np.random.default_rng(seed)
        self._buf: np.ndarray | None = None

    def _noise(self, shape, dtype) -> np.ndarray:
        dt = np.float32 if dtype == np.float32 else np.float64
        if self._buf is None or self._buf.shape != tuple(shape) or self._buf.dtype != dt:
            self._buf = np.empty(shape, dtype=dt)
        self.rng.standard_normal(dtype=dt, out=self._buf)
        self._buf *= dt(self.sigma)
        return self._buf

    def apply(self, images: np.ndarray, inplace: bool = False, out: np.ndarray | None = None) -> np.ndarray:
        """Return ``images + noise`` (same shape; float32 stays float32).

        ``inplace=True`` adds the noise into ``images`` (a float array) and returns it;
        ``out`` writes the result into a given float array of the same shape. The noise is
        drawn into a buffer kept between calls (no allocation in a loop of equal shapes).
        """
        images = np.asarray(images)
        if inplace and out is not None:
            raise ValueError("IntensityNoise.apply: give either inplace=True or out, not both")
        if inplace:
            if not np.issubdtype(images.dtype, np.floating):
                raise ValueError(f"IntensityNoise.apply: inplace needs a float array, got {images.dtype}")
            out = images
        elif out is None:
            out = np.array(images, dtype=images.dtype if images.dtype == np.float64 else np.float32)
        else:
            if out.shape != images.shape or not np.issubdtype(out.dtype, np.floating):
                raise ValueError(
                    f"IntensityNoise.apply: out must be a float array of shape {images.shape}, "
                    f"got {out.dtype} {out.shape}"
                )
            if out is not images:
                out[...] = images
        if self.sigma > 0:
            out += self._noise(out.shape, out.dtype)
        if self.clip is not None:
            np.clip(out, self.clip[0], self.clip[1], out=out)
        return out

    __call__ = apply

    def __repr__(self) -> str:
        return f"IntensityNoise(variance={self.variance}, clip={self.clip})"


class PoseNoise:
    """Gaussian noise on a measured pose: ``T_measured = T · exp(n)``.

    ``n = (n_v, n_ω)`` with each translation component N(0, σ_t²) and each rotation
    component N(0, σ_r²), in the body frame of ``T``. The paper's "3 mm and 1°" are used as
    the standard deviations σ_t = 3e-3 m and σ_r = 1° (in rad).
    """

    def __init__(self, sigma_translation: float = 3e-3, sigma_rotation: float = float(np.deg2rad(1.0)), seed=None):
        for name, v in (("sigma_translation (m)", sigma_translation), ("sigma_rotation (rad)", sigma_rotation)):
            if not (math.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"{name}: must be ≥ 0, got {v}")
        self.sigma_translation = float(sigma_translation)
        self.sigma_rotation = float(sigma_rotation)
        self.rng = np.random.default_rng(seed)

    def sample(self) -> np.ndarray:
        """One noise twist (6,) (m, rad)."""
        z = self.rng.standard_normal(6)
        z[:3] *= self.sigma_translation
        z[3:] *= self.sigma_rotation
        return z

    def perturb(self, T: np.ndarray) -> np.ndarray:
        """The noisy measurement (4×4) of the pose ``T``."""
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"PoseNoise.perturb: expected a 4×4 pose, got shape {T.shape}")
        return T @ exp_twist(self.sample())

    __call__ = perturb

    def __repr__(self) -> str:
        return f"PoseNoise(sigma_translation={self.sigma_translation}, sigma_rotation={self.sigma_rotation})"
