"""What one servo iteration returns and what the servo records (docs/MODEL.md §5):
:class:`Command` (the twist to apply, the stop reason and the step's diagnostics) and
:class:`ServoHistory` (the last steps as named columns, bounded memory, written as CSV).

>>> h = ServoHistory()
>>> len(h), "visual_error" in HISTORY_COLUMNS
(0, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sonoservo.servo.stops import StopReason

__all__ = ["Command", "ServoHistory", "HISTORY_COLUMNS", "MAX_HISTORY_ROWS"]


@dataclass(slots=True)
class Command:
    """What one :meth:`IntensityServo.step` returns.

    twist : (6,) probe-frame twist (v m/s, ω rad/s) to apply for one period (zero on a stop).
    reason : the :class:`~sonoservo.servo.stops.StopReason` when the run must end, else None;
        ``message`` says why. ``stop`` is ``reason is not None``.
    visual_error : C (grey levels); correlation : ρ(s, s*) ∈ [−1, 1] (tracking, or with a
        loss test; NaN otherwise); condition : cond(L̂ᵀL̂)
        (NaN during the open-loop start); sigma : the pre-filter σ of this step (m);
        outside : fraction of the ROI outside the volume (or "no echo"); open_loop : this
        step is the estimator's open-loop start; saturated : the twist was scaled down;
        feedforward : (6,) predicted target twist added to this twist (zeros without a
            predictor, during the open-loop start and on a stop);
        iteration : step index (0-based); switched : the coarse-to-fine schedule moved to
        the next σ after this step.
    compensated_error : the visual error the stop tests use: C itself, or with a robust law
        the weighted RMS of e less its photometric fit (grey levels); usable : the mean
        weight of the ROI (1 without weights); photometric : θ of the intensity model
        (offset grey levels, contrast, depth slope per mm; empty for ``constant``).
    """

    twist: np.ndarray
    reason: StopReason | None
    message: str
    visual_error: float
    correlation: float
    condition: float
    sigma: float
    outside: float
    open_loop: bool
    saturated: bool
    feedforward: np.ndarray
    iteration: int
    switched: bool = False
    compensated_error: float = float("nan")
    usable: float = 1.0
    photometric: tuple = ()

    @property
    def stop(self) -> bool:
        return self.reason is not None


#: columns of :class:`ServoHistory` (CSV units: mm, deg, s, grey levels)
HISTORY_COLUMNS = ("iteration", "visual_error", "correlation", "condition", "sigma_mm", "outside",
                   "open_loop", "saturated", "vx_mm_s", "vy_mm_s", "vz_mm_s", "wx_deg_s", "wy_deg_s",
                   "wz_deg_s", "ffx_mm_s", "ffy_mm_s", "ffz_mm_s", "ffwx_deg_s", "ffwy_deg_s", "ffwz_deg_s",
                   "compensated_error", "usable")
_HC = {c: i for i, c in enumerate(HISTORY_COLUMNS)}
_MMDEG = np.array([1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi])
#: from the SI values a step stores to the columns' units (σ m → mm, twists → mm/s, deg/s)
_TO_UNITS = np.concatenate([[1.0, 1.0, 1.0, 1.0, 1e3, 1.0, 1.0, 1.0], _MMDEG, _MMDEG, [1.0, 1.0]])


#: rows a :class:`ServoHistory` keeps by default: the last 16 384 steps (2.9 MB; 11 min at 25 Hz)
MAX_HISTORY_ROWS = 1 << 14


class ServoHistory:
    """The last steps of a servo, as named columns (:data:`HISTORY_COLUMNS`, mm/deg units).

    Rows are stored in SI in one array (amortised O(1) per step) and converted to the columns'
    units when read: ``history["visual_error"]`` is a column, ``len(history)`` the number of rows
    kept, :meth:`to_csv` writes them. The memory is bounded: at most ``max_rows`` rows are kept
    (default :data:`MAX_HISTORY_ROWS`, 176 bytes a row); when full, the older half is discarded
    (``dropped`` counts the discarded rows, ``total`` every step appended), so that a servo that
    runs for hours (tracking, the live loop) keeps a flat memory. ``max_rows=None``: unbounded.

    >>> h = ServoHistory()
    >>> len(h), h.columns[:3]
    (0, ('iteration', 'visual_error', 'correlation'))
    >>> h = ServoHistory(capacity=2, max_rows=4)
    >>> cmd = Command(np.zeros(6), None, "", 1.0, 1.0, 1.0, 0.0, 0.0, False, False, np.zeros(6), 0)
    >>> for k in range(7):
    ...     cmd.iteration = k; h.append(cmd)
    >>> h["iteration"].tolist(), h.dropped, h.total
    ([4.0, 5.0, 6.0], 4, 7)
    """

    columns = HISTORY_COLUMNS

    def __init__(self, capacity: int = 1024, max_rows: int | None = MAX_HISTORY_ROWS):
        if max_rows is not None and not (isinstance(max_rows, (int, np.integer)) and max_rows >= 2):
            raise ValueError(f"max_rows must be an integer ≥ 2 (or None: unbounded), got {max_rows!r}")
        self.max_rows = None if max_rows is None else int(max_rows)
        cap = max(int(capacity), 1)
        self._a = np.zeros((cap if self.max_rows is None else min(cap, self.max_rows), len(HISTORY_COLUMNS)))
        self._n = 0
        self.dropped = 0

    def __len__(self) -> int:
        return self._n

    @property
    def total(self) -> int:
        """Steps appended since the last :meth:`clear` (kept + dropped)."""
        return self._n + self.dropped

    @property
    def nbytes(self) -> int:
        """Bytes of the row storage (allocated, kept or not)."""
        return int(self._a.nbytes)

    def clear(self) -> None:
        self._n = 0
        self.dropped = 0

    def append(self, cmd: Command) -> None:
        if self._n == len(self._a):
            if self.max_rows is not None and self._n >= self.max_rows:   # full: keep the newer half
                half = self._n // 2
                self._a[: self._n - half] = self._a[half: self._n]
                self._n -= half
                self.dropped += half
            else:
                grow = len(self._a) if self.max_rows is None else min(len(self._a), self.max_rows - len(self._a))
                self._a = np.concatenate([self._a, np.zeros((grow, self._a.shape[1]))])
        r = self._a[self._n]
        r[:8] = (cmd.iteration, cmd.visual_error, cmd.correlation, cmd.condition, cmd.sigma, cmd.outside,
                 cmd.open_loop, cmd.saturated)
        r[8:14] = cmd.twist
        r[14:20] = cmd.feedforward
        r[20] = cmd.compensated_error
        r[21] = cmd.usable
        self._n += 1

    @property
    def array(self) -> np.ndarray:
        """(steps, len(columns)) the rows in the columns' units (a copy)."""
        return self._a[: self._n] * _TO_UNITS

    def __getitem__(self, name: str) -> np.ndarray:
        i = _HC[name]
        return self._a[: self._n, i] * _TO_UNITS[i]

    def to_csv(self, path) -> None:
        """Write the rows with a header line (comma separated)."""
        np.savetxt(path, self.array, delimiter=",", header=",".join(self.columns), comments="", fmt="%.9g")
