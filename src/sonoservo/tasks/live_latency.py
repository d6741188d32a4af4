"""What the live loop measures of its own timing (``sonoservo run``, docs/MODEL.md §12.4).

For every frame the loop processes, :class:`LatencyMonitor` records

- **frame → twist**: from the frame's arrival (``IGTLFrame.arrival``, ``time.time()`` when the
  message was read off the socket or the ROS topic) to the twist sent to the robot: the
  controller's own delay (waiting in the queue, the servo step, the safety supervisor);
- **image latency**: from the frame's timestamp (the scanner's acquisition time as PLUS,
  OpenIGTLink or the ROS header carries it; the arrival time when the sender gives none) to the
  twist sent: the delay of the image the command is based on, as the robot sees it.

It reports the median, p99 and maximum of both, and watches the image latency grow (a
grabber falling behind: users report lags that build up over a session): once at least two
windows of ``window`` frames are in, when the median of the last window exceeds the median of
the first by more than ``warn_growth`` seconds it logs a warning, once per doubling of the
growth, and records it (``latency_warnings``).

>>> m = LatencyMonitor(window=10, warn_growth=0.05)
>>> for i in range(40):
...     m.add(received=100.0 + i, sent=100.0 + i + 0.002, image_time=100.0 + i - 0.03 - 0.003 * i)
>>> r = m.report()
>>> r["frame_to_twist_ms"]["p50"], r["image_latency_ms"]["growth_ms"] > 50, len(r["latency_warnings"])
(2.0, True, 1)
"""

from __future__ import annotations

import logging
from array import array

import numpy as np

log = logging.getLogger("sonoservo.live")

__all__ = ["LatencyMonitor"]


def _q(v: np.ndarray) -> dict:
    if not v.size:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(v.size), "p50": round(float(np.median(v)), 3), "p99": round(float(np.percentile(v, 99)), 3),
            "max": round(float(v.max()), 3)}


class LatencyMonitor:
    """Frame → twist and image latency of the live loop (module docstring).

    window : frames per window of the growth test (≥ 2); warn_growth : s of growth of the
    windowed median image latency that raises a warning (> 0).
    """

    def __init__(self, window: int = 100, warn_growth: float = 0.05):
        if int(window) != window or window < 2:
            raise ValueError(f"window must be an integer ≥ 2, got {window!r}")
        if not (np.isfinite(warn_growth) and warn_growth > 0):
            raise ValueError(f"warn_growth must be > 0 s, got {warn_growth!r}")
        self.window, self.warn_growth = int(window), float(warn_growth)
        self._loop, self._age = array("d"), array("d")
        self.warnings: list[dict] = []
        self._next_warn = self.warn_growth

    def add(self, received: float | None, sent: float, image_time: float | None) -> None:
        """One processed frame: its arrival time, the time its twist was sent and its
        timestamp (s, the same clock, ``time.time()``); None: not known (not recorded)."""
        if received is not None:
            self._loop.append((sent - received) * 1e3)
        if image_time is not None:
            self._age.append((sent - image_time) * 1e3)
            self._check()

    def _check(self) -> None:
        n, w = len(self._age), self.window
        if n < 2 * w or n % max(1, w // 4):
            return
        a = np.frombuffer(self._age, dtype=float)
        first, last = float(np.median(a[:w])), float(np.median(a[-w:]))
        growth = (last - first) * 1e-3
        if growth > self._next_warn:
            self.warnings.append({"frame": n, "first_median_ms": round(first, 3), "last_median_ms": round(last, 3),
                                  "growth_ms": round(growth * 1e3, 3)})
            log.warning("the image latency grows: median %.1f ms over the last %d frames, %.1f ms over the "
                        "first %d (+%.0f ms): the scanner or its link falls behind", last, w, first, w, growth * 1e3)
            self._next_warn = 2.0 * growth

    def report(self) -> dict:
        """result.json's record: ``frame_to_twist_ms`` and ``image_latency_ms`` (n, p50, p99, max;
        the latter with the first and last windows' medians and their difference), and
        ``latency_warnings``."""
        loop = np.frombuffer(self._loop, dtype=float) if len(self._loop) else np.zeros(0)
        age = np.frombuffer(self._age, dtype=float) if len(self._age) else np.zeros(0)
        img = _q(age)
        if age.size >= 2 * self.window:
            f, la = float(np.median(age[:self.window])), float(np.median(age[-self.window:]))
            img.update(first_window_median=round(f, 3), last_window_median=round(la, 3), growth_ms=round(la - f, 3),
                       window=self.window)
        return {"frame_to_twist_ms": _q(loop), "image_latency_ms": img, "latency_warnings": list(self.warnings)}
