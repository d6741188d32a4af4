"""The coarse-to-fine schedule of the Gaussian pre-filter during a servo run.

:class:`CoarseToFine` holds a non-increasing sequence of pre-filter σ (m, see
:mod:`sonoservo.features.prefilter`) and moves to the next, finer σ once the visual
error (grey levels, one scalar per iteration) has stopped decreasing for ``patience``
iterations. Starting coarse widens the convergence domain; ending at σ = 0 (or the
finest σ) gives the accuracy of the raw intensities.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CoarseToFine", "switch_excursion", "escalate_sigma", "EXCURSION_STEPS"]

#: periods of the elevation excursion after a level switch (:func:`switch_excursion`)
EXCURSION_STEPS = 3


def escalate_sigma(escalate, smoothing) -> float | None:
    """The σ (m) a stalled coarse level escalates to: ``FeatureConfig.c2f_escalate`` resolved
    against the schedule ``smoothing`` (m, coarse to fine); ``"auto"`` is twice the first σ of a
    schedule of two levels or more.

    >>> escalate_sigma("auto", (8e-3, 4e-3)), escalate_sigma("auto", (4e-3,)), escalate_sigma(None, (8e-3, 4e-3))
    (0.016, None, None)
    """
    if escalate != "auto":
        return None if escalate is None else float(escalate)
    first = float(smoothing[0])
    return 2.0 * first if len(smoothing) >= 2 and first > 0 else None


class CoarseToFine:
    """Coarse-to-fine schedule of the pre-filter σ during a servo run.

    Parameters
    ----------
    sigmas : non-increasing sequence of σ (m, ≥ 0), e.g. (2e-3, 1e-3, 0.5e-3).
    patience : number of consecutive updates without enough decrease before moving on.
    min_rel_decrease : an error counts as a decrease when below best·(1 − this).

    :meth:`update` takes the visual error of the current iteration (grey levels) and
    returns True when it switched to the next σ (the caller then re-filters, and
    recomputes s* and the desired-pose gradient if it uses them). The best error is
    reset at each switch since errors at different σ are not comparable.
    """

    def __init__(self, sigmas, patience=20, min_rel_decrease=0.01, escalate=None, escalate_ratio=0.5):
        s = np.asarray(sigmas, dtype=float).reshape(-1)
        if s.size == 0 or np.any(~np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"sigmas must be a non-empty sequence of σ ≥ 0 (m), got {sigmas!r}")
        if np.any(np.diff(s) > 0):
            raise ValueError(f"sigmas must be non-increasing (coarse to fine), got {sigmas!r}")
        if int(patience) != patience or patience < 1:
            raise ValueError(f"patience must be an integer ≥ 1, got {patience!r}")
        min_rel_decrease = float(min_rel_decrease)
        if not (0.0 <= min_rel_decrease < 1.0):
            raise ValueError(f"min_rel_decrease must be in [0, 1), got {min_rel_decrease!r}")
        self.base_sigmas = tuple(float(x) for x in s)
        self.patience = int(patience)
        self.min_rel_decrease = min_rel_decrease
        if escalate is not None and not (math.isfinite(escalate) and escalate > self.base_sigmas[0]):
            raise ValueError(f"escalate must be a σ (m) above the coarsest of the schedule "
                             f"{self.base_sigmas[0]:g} m, or None, got {escalate!r}")
        if not (0.0 < float(escalate_ratio) <= 1.0):
            raise ValueError(f"escalate_ratio must be in (0, 1], got {escalate_ratio!r}")
        self.escalate, self.escalate_ratio = escalate, float(escalate_ratio)
        self.reset()

    def reset(self) -> None:
        """Back to the coarsest σ (and the schedule as given)."""
        self.sigmas = self.base_sigmas
        self.index = 0
        self._best = math.inf
        self._stall = 0
        self._first = None       # the level's first visual error
        self.escalated = False

    @property
    def sigma(self) -> float:
        """Current σ (m)."""
        return self.sigmas[self.index]

    @property
    def at_finest(self) -> bool:
        return self.index == len(self.sigmas) - 1

    @property
    def level_progress(self) -> float:
        """The level's best visual error over its first (1.0 before its first update)."""
        if self._first is None or not self._first > 0 or not math.isfinite(self._best):
            return 1.0
        return self._best / self._first

    def update(self, visual_error) -> bool:
        """Record this iteration's visual error; True when the schedule moved to the next σ."""
        e = float(visual_error)
        if not math.isfinite(e) or e < 0:
            raise ValueError(f"visual_error must be a finite number ≥ 0, got {visual_error!r}")
        if self._first is None:
            self._first = e
        if e < self._best * (1.0 - self.min_rel_decrease):
            self._best = e
            self._stall = 0
            return False
        self._stall += 1
        if self._stall >= self.patience:
            return self.advance(e)
        return False

    def advance(self, stalled_error=None) -> bool:
        """Move to the next σ now (e.g. the coarse task converged); False at the finest.

        ``stalled_error``: the visual error of a level that stalled (no progress for
        ``patience`` updates, or a local minimum). With ``escalate`` (a σ coarser than the
        schedule's), a coarse level that stalled above ``escalate_ratio`` × its first error
        goes up to that σ once, instead of down (docs/METHOD.md §1d), and then down again
        through the level it left."""
        if self.at_finest:
            return False
        if (self.escalate is not None and not self.escalated and stalled_error is not None
                and self._first is not None and float(stalled_error) > self.escalate_ratio * self._first):
            self.sigmas = self.sigmas[:self.index] + (float(self.escalate),) + self.sigmas[self.index:]
            self.escalated = True
        else:
            self.index += 1
        self._best = math.inf
        self._stall = 0
        self._first = None
        return True


def switch_excursion(j: int, amplitude: float, period: float) -> float:
    """The elevation speed (m/s, along z_p) added to the law's twist at step ``j`` ≥ 0 after a
    level switch that carried the on-line gz estimate: −a, +2a, −a over three periods
    (a = ``amplitude`` m, each period ``period`` s), then 0. The probe goes to −a, crosses to
    +a and comes back: the estimator, re-keyed at −a, gets one sample of 2a elevation at the
    new σ (a sample needs 2a ≥ d0) while the probe never moves more than a from where the
    law takes it (the restart's open-loop start moves n_init·init_speed·dt, 4 mm by default).

    >>> [round(switch_excursion(j, 0.3e-3, 0.04) * 1e3, 2) for j in range(4)]
    [-7.5, 15.0, -7.5, 0.0]
    """
    if int(j) != j or j < 0:
        raise ValueError(f"j (steps since the switch) must be an integer ≥ 0, got {j!r}")
    amplitude, period = float(amplitude), float(period)
    if not (math.isfinite(amplitude) and amplitude >= 0):
        raise ValueError(f"amplitude must be a finite elevation ≥ 0 (m), got {amplitude!r}")
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"period must be > 0 s, got {period!r}")
    if j >= EXCURSION_STEPS:
        return 0.0
    return (-1.0, 2.0, -1.0)[j] * amplitude / period
