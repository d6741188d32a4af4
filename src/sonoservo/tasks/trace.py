"""A task's per-iteration record with named columns (trace.csv).

Every task (positioning, tracking, the live loop) writes its trace through a :class:`Trace`:
a preallocated array (no allocation in the loop) addressed by column name or by the name
of a group of columns (``"pose_error"`` → the six columns tx_mm … rz_deg), so that no code
indexes ``row[4:10]``.

>>> tr = Trace(["iteration", "tx_mm", "ty_mm"], 3, groups={"t": ["tx_mm", "ty_mm"]})
>>> tr[0, "iteration"] = 0
>>> tr[0, "t"] = (1.5, -2.0)
>>> tr.rows(1).tolist()
[[0.0, 1.5, -2.0]]
>>> tr.column("ty_mm", 1).tolist()
[-2.0]
"""

from __future__ import annotations

import numpy as np

__all__ = ["Trace"]


class Trace:
    """``n`` rows × named columns (float64), filled with ``fill``; groups name column runs."""

    def __init__(self, columns, n: int, groups: dict | None = None, fill: float = 0.0):
        self.columns = list(columns)
        self._index = {c: i for i, c in enumerate(self.columns)}
        if len(self._index) != len(self.columns):
            raise ValueError(f"trace columns must be unique, got {self.columns}")
        for g, names in (groups or {}).items():
            idx = [self._index[c] for c in names]
            if idx != list(range(idx[0], idx[0] + len(idx))):
                raise ValueError(f"trace group {g!r} must be consecutive columns, got {names}")
            self._index[g] = slice(idx[0], idx[0] + len(idx))
        self.data = np.full((int(n), len(self.columns)), fill, dtype=float)

    def index(self, name: str):
        """Column index (int) or group slice of ``name``."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no trace column {name!r}; columns: {', '.join(self.columns)}") from None

    def __setitem__(self, key, value) -> None:
        k, name = key
        self.data[k, self.index(name)] = value

    def __getitem__(self, key):
        k, name = key
        return self.data[k, self.index(name)]

    def rows(self, n: int) -> np.ndarray:
        """A copy of the first ``n`` rows."""
        return self.data[:n].copy()

    def column(self, name: str, n: int | None = None) -> np.ndarray:
        """A column (or group) of the first ``n`` rows (all when None)."""
        return self.data[: len(self.data) if n is None else n, self.index(name)]
