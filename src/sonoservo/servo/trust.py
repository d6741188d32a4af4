"""A trust-region / adaptive-step law for the servo loop (``ControlConfig.trust``,
docs/METHOD.md §1d).

Each iteration of the servo moves the probe by the commanded twist for one period; the next
image gives the actual cost. With the cost f = ½‖e‖²/N (e = s − s*, N features), the linear
model s(T·exp δ) ≈ s + L̂δ predicts for the step δ = v·dt that was applied

    pred = f_k − m(δ) = −(bᵀδ + ½ δᵀHδ)/N,      H = L̂ᵀL̂, b = L̂ᵀe   (of iteration k)

and the next image measures ``actual = f_k − f_k+1``. Their ratio ρ = actual / pred says
whether the model's descent is the cost's own (ρ ≈ 1) or not (ρ ≤ 0: the cost grew). As
trust-region methods do, the law then adapts for the next step:

``"damping"``
    the Levenberg–Marquardt damping μ of v = −λ(H + μ diag H)⁻¹b: ρ < 0.25 → μ ← max(4μ,
    μ0), ρ > 0.75 → μ ← μ/3 (below μ0/10 it is 0: Gauss–Newton), bounded by ``trust_limit``.
    A damped step turns towards the (scaled) gradient and is shorter.
``"step"``
    a scale α ∈ [1/trust_limit, 1] of the law's twist (``law``, ``mu``): ρ < 0.25 → α/2, ρ > 0.75 → 2α.

The ratio is not used (the state relaxes towards the undamped law) when the predicted
decrease is below the noise of the measured one — near the goal, where pixel noise dominates
e — nor across a change of the features (a level switch of the pre-filter, a shift of the
ROI: ``Sensor.revision``), where f_k and f_k+1 are not comparable.
"""

from __future__ import annotations

import math

import numpy as np

from sonoservo.servo.laws import TRUST_MODES, control_velocity

__all__ = ["TRUST_MODES", "TrustRegion", "RHO_LOW", "RHO_HIGH", "MU0"]

RHO_LOW, RHO_HIGH = 0.25, 0.75   # ρ below: shrink (damp more); above: expand (damp less)
MU0 = 0.01                       # the first damping after a poor step (from Gauss–Newton)


class TrustRegion:
    """The adaptive state of one servo run (one per :class:`~sonoservo.servo.IntensityServo`).

    mode : ``"damping"`` or ``"step"``; limit : the largest μ (damping) or the inverse of
    the smallest step scale (step); gain : λ (1/s); period : dt (s).

    >>> import numpy as np
    >>> tr = TrustRegion("step", 16.0, gain=1.0, period=0.04)
    >>> H, b = np.eye(6), np.full(6, 1.0)
    >>> e = np.full(10, 2.0, np.float32)
    >>> v = tr.law(H, b, e, revision=1)           # the first step: Gauss–Newton
    >>> v = tr.law(H, b, 2 * e, revision=1, v_prev=v)   # the cost grew: ρ < 0
    >>> tr.rho < 0, tr.scale
    (True, 0.5)
    """

    def __init__(self, mode: str, limit: float, gain: float, period: float, law: str = "gn", mu: float = 0.01):
        if mode not in ("damping", "step"):
            raise ValueError(f"trust must be one of {', '.join(TRUST_MODES)}, got {mode!r}")
        if not (math.isfinite(limit) and limit >= 1):
            raise ValueError(f"trust_limit must be a finite number ≥ 1, got {limit!r}")
        self.mode, self.limit, self.gain, self.period = mode, float(limit), float(gain), float(period)
        self.base_law, self.base_mu = law, float(mu)   # the law the step mode scales
        self.mu, self.scale = 0.0, 1.0
        self.rho = float("nan")
        self.n_shrink = self.n_expand = 0   # counts, for the tests and the docs
        self._H = np.zeros((6, 6))
        self._b = np.zeros(6)
        self._f = None
        self._rev = None

    def reset(self) -> None:
        """A new start (a new task, a level switch): the undamped law, no last step."""
        self.mu, self.scale = 0.0, 1.0
        self._f, self._rev = None, None
        self.rho = float("nan")

    def _adapt(self, rho: float) -> None:
        self.rho = rho
        if rho < RHO_LOW:
            self.n_shrink += 1
            if self.mode == "damping":
                self.mu = min(max(4.0 * self.mu, MU0), self.limit)
            else:
                self.scale = max(0.5 * self.scale, 1.0 / self.limit)
        elif rho > RHO_HIGH:
            self.n_expand += 1
            self._relax()

    def _relax(self) -> None:
        if self.mode == "damping":
            self.mu = self.mu / 3.0 if self.mu / 3.0 >= MU0 / 10.0 else 0.0
        else:
            self.scale = min(2.0 * self.scale, 1.0)

    def law(self, H, b, e, revision: int, v_prev=None, noise_floor: float = 0.0) -> np.ndarray:
        """The twist (6,) of this iteration from its normal equations (H, b) and error e,
        after the ratio ρ of the last applied step ``v_prev`` (m/s, rad/s; None: none, as at
        a start) has adapted μ or the scale. ``noise_floor``: the RMS visual error of the
        noise alone (grey levels; the servo measures it at the desired frame)."""
        n = e.size
        f = 0.5 * float(np.dot(e, e)) / n
        self.rho = float("nan")
        if self._f is not None and v_prev is not None and revision == self._rev:
            d = np.asarray(v_prev, float) * self.period
            pred = -(float(self._b @ d) + 0.5 * float(d @ self._H @ d)) / n
            # the measured decrease carries the noise of two looks: ≈ ½(2·nf)·(2·√(2f)) per pixel
            noise = 2.0 * noise_floor * math.sqrt(2.0 * max(f, self._f)) + 1e-12
            if pred > noise:
                self._adapt((self._f - f) / pred)
            else:
                self._relax()
        self._f, self._rev = f, revision
        self._H[...] = H
        self._b[...] = b
        if self.mode == "damping":
            return control_velocity(H, b, self.gain, "lm" if self.mu > 0 else "gn", self.mu)
        return self.scale * control_velocity(H, b, self.gain, self.base_law, self.base_mu)
