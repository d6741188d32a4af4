"""The servo history's bounded memory (sonoservo.servo.history): a servo that runs for hours keeps
at most ``max_rows`` rows, the newest."""

from __future__ import annotations

import numpy as np
import pytest

from sonoservo.servo.history import HISTORY_COLUMNS, MAX_HISTORY_ROWS, Command, ServoHistory


def _cmd(k):
    return Command(np.full(6, 1e-3 * k), None, "", float(k), 1.0, 1.0, 0.0, 0.0, False, False, np.zeros(6), k)


def test_history_keeps_the_newest_rows_within_its_bound():
    h = ServoHistory(capacity=8, max_rows=100)
    sizes = set()
    for k in range(1000):
        h.append(_cmd(k))
        sizes.add(h.nbytes)
        assert len(h) <= 100
    assert max(sizes) == 100 * len(HISTORY_COLUMNS) * 8            # the storage stopped growing
    it = h["iteration"]
    assert it[-1] == 999 and np.array_equal(it, np.arange(1000 - len(h), 1000))   # the newest, in order
    assert h.total == 1000 and h.dropped == 1000 - len(h) and len(h) >= 50
    assert h["vx_mm_s"][-1] == pytest.approx(999.0)                 # converted to mm/s
    h.clear()
    assert len(h) == 0 and h.total == 0


def test_history_default_bound_and_unbounded():
    assert ServoHistory().max_rows == MAX_HISTORY_ROWS
    h = ServoHistory(capacity=4, max_rows=None)
    for k in range(50):
        h.append(_cmd(k))
    assert len(h) == 50 and h.dropped == 0
    with pytest.raises(ValueError, match="max_rows"):
        ServoHistory(max_rows=1)
