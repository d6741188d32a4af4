"""A steady heap for the control loops: Python's garbage collector kept out of the loop's way.

CPython's cyclic garbage collector runs when enough container objects have been allocated
(generation 0 every 700, generation 1 every 10 of those, generation 2 when the long-lived
objects have grown by a quarter). A collection of the oldest generation walks every tracked
object of the process: with numpy, numba, SimpleITK and the bridges imported there are
70 000–100 000 of them, and one full collection takes 15–60 ms on this project's 2-core
machine (docs/METHOD.md §8.4) – two or three control periods of the live loop at 60 frames/s,
in the middle of an iteration. The servo iteration itself allocates only short-lived arrays
and tuples, which reference counting frees; almost nothing it makes survives.

:func:`steady_heap` is the loop-level remedy (used by the live loop and serve-sim, from before
their first frame): one full collection before the loop, then
:func:`gc.freeze` moves every object that exists to a permanent generation the collector no
longer walks. Collections in the loop then only look at what the loop made since: a few µs.
On leaving, :func:`gc.unfreeze` gives the objects back to the collector (nothing is leaked:
frozen objects stay alive only as long as they are referenced, as before). The collector
stays enabled: cycles made in the loop are still collected.

:class:`GCPauses` records the collections that ran (generation, duration) through
:data:`gc.callbacks`, for the loop's report.

>>> import gc
>>> with steady_heap() as pauses:
...     _ = [[i] for i in range(10)]
...     gc.collect(0) >= 0
True
>>> pauses.count >= 1 and pauses.max_ms >= 0.0
True
>>> gc.get_freeze_count()
0
"""

from __future__ import annotations

import gc
import time
from contextlib import contextmanager

__all__ = ["steady_heap", "GCPauses"]


class GCPauses:
    """Collections of the cyclic garbage collector seen while installed (``gc.callbacks``).

    Attributes: ``count`` (collections), ``total_ms``, ``max_ms`` and ``by_generation``
    (``{0: n0, 1: n1, 2: n2}``). :meth:`summary` gives them as a dict for result.json.
    """

    def __init__(self):
        self.count = 0
        self.total_ms = 0.0
        self.max_ms = 0.0
        self.by_generation = {0: 0, 1: 0, 2: 0}
        self._t0 = None
        self._installed = False

    def _callback(self, phase, info):
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        if self._t0 is None:
            return
        ms = (time.perf_counter() - self._t0) * 1e3
        self._t0 = None
        self.count += 1
        self.total_ms += ms
        self.max_ms = max(self.max_ms, ms)
        g = int(info.get("generation", 0))
        self.by_generation[g] = self.by_generation.get(g, 0) + 1

    def install(self) -> "GCPauses":
        if not self._installed:
            gc.callbacks.append(self._callback)
            self._installed = True
        return self

    def remove(self) -> None:
        if self._installed:
            try:
                gc.callbacks.remove(self._callback)
            except ValueError:  # removed by someone else: nothing to do
                pass
            self._installed = False

    def summary(self) -> dict:
        """``{"collections", "total_ms", "max_ms", "by_generation"}`` (JSON-ready)."""
        return {"collections": self.count, "total_ms": round(self.total_ms, 3),
                "max_ms": round(self.max_ms, 3),
                "by_generation": {str(k): v for k, v in sorted(self.by_generation.items())}}


@contextmanager
def steady_heap(freeze: bool = True):
    """Context manager around a control loop: a full collection, then :func:`gc.freeze`
    (``freeze=True``); :func:`gc.unfreeze` on leaving. Yields a :class:`GCPauses` that counts
    the collections made inside (installed for the duration of the block).

    Nested uses are safe: only the outermost one freezes and unfreezes.

    >>> with steady_heap() as p:
    ...     with steady_heap() as q:
    ...         pass
    >>> gc.get_freeze_count()
    0
    """
    outer = freeze and gc.get_freeze_count() == 0
    if outer:
        gc.collect()
        gc.freeze()
    pauses = GCPauses().install()
    try:
        yield pauses
    finally:
        pauses.remove()
        if outer:
            gc.unfreeze()
