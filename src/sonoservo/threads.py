"""How many threads a parallel numba kernel uses, chosen per call by size and by the free cores.

The parallel kernels (the two render kernels of :mod:`sonoservo.imaging.render_kernels`)
ask :func:`threads_for` before every call. With the default policy, ``"auto"``:

- below a measured size break-even (:data:`BREAK_EVEN_SAMPLES`, output samples per call)
  one thread: starting and joining the second thread costs more than it saves;
- from :data:`LOADED_BREAK_EVEN_SAMPLES` on, all threads (large calls gain from a second
  thread even beside other processes, once idle OpenMP threads sleep, see below);
- otherwise as many threads as there are *free* cores, a core counting as free when the
  other processes leave at least ``1 - busy_fraction`` of it (default 75 %). A parallel
  region waits for its slowest thread: with another process on the second core, the
  second thread waits for its time slice and a 0.4 ms iteration takes 6–8 ms. The load
  of the other processes is measured from ``/proc/stat`` (the busy time of the CPUs we may
  run on, minus our own CPU time, over the last window), refreshed at most every
  ``refresh_s`` (0.5 s): about 1 µs per call, 30 µs per refresh. Without ``/proc/stat``
  the 1-minute load average stands in for it.

The result never exceeds numba's thread count of the calling thread
(``numba.set_num_threads``, NUMBA_NUM_THREADS), nor the CPUs in ``os.sched_getaffinity``.
Results do not depend on the thread count (each output row is computed by one thread).

Settings: the environment variable ``SONOSERVO_THREADS`` = ``auto`` (default) or a fixed
count ``1`` … NUMBA_NUM_THREADS (always that many, whatever the size and the load; ``2`` on
two cores is the behaviour before this policy), read at the first call; or in code
:func:`set_thread_policy`::

    >>> from sonoservo.threads import set_thread_policy, threads_for, get_thread_policy
    >>> old = set_thread_policy("1")
    >>> threads_for(10**6)
    1
    >>> _ = set_thread_policy(old)
    >>> threads_for(100)            # below the break-even: one thread
    1
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

__all__ = ["ThreadPolicy", "threads_for", "set_thread_policy", "get_thread_policy", "other_load",
           "BREAK_EVEN_SAMPLES", "LOADED_BREAK_EVEN_SAMPLES", "ENV_VAR"]

ENV_VAR = "SONOSERVO_THREADS"

#: output samples per call below which one thread is faster (measured, docs/METHOD.md §6);
#: per kernel: "render" (values), "render_grad" (values and gradient)
BREAK_EVEN_SAMPLES = {"render": 5000, "render_grad": 2000}
#: output samples per call from which all threads are used even when the other cores are
#: busy (with passive OpenMP waits, measured: the 80×60×41 block, 196 800 samples, was faster
#: with two threads under load; the 250×250 plane, 62 500, was not)
LOADED_BREAK_EVEN_SAMPLES = {"render": 150000, "render_grad": 150000}


def _max_threads() -> int:
    import numba

    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(int(numba.config.NUMBA_NUM_THREADS), cpus))


@dataclass
class ThreadPolicy:
    """The thread policy: ``mode`` = ``"auto"`` or a fixed count (int ≥ 1).

    break_even : output samples per call below which ``auto`` uses one thread, per kernel.
    loaded_break_even : output samples per call from which ``auto`` uses all threads whatever
        the load, per kernel.
    busy_fraction : a core counts as busy when other processes use more than this fraction of it.
    refresh_s : the other processes' load is measured at most this often (s).
    """

    mode: str | int = "auto"
    break_even: dict = field(default_factory=lambda: dict(BREAK_EVEN_SAMPLES))
    loaded_break_even: dict = field(default_factory=lambda: dict(LOADED_BREAK_EVEN_SAMPLES))
    busy_fraction: float = 0.25
    refresh_s: float = 0.5
    # measurement state
    _fixed: int | None = field(default=None, repr=False)
    _t: float = field(default=-1e9, repr=False)
    _free: int = field(default=1, repr=False)
    _sample: tuple | None = field(default=None, repr=False)
    _others: float = field(default=0.0, repr=False)

    def __post_init__(self):
        self.mode = _parse_mode(self.mode)
        self._fixed = None if self.mode == "auto" else int(self.mode)
        if not 0.0 < self.busy_fraction < 1.0:
            raise ValueError(f"busy_fraction must be in (0, 1), got {self.busy_fraction!r}")
        if not self.refresh_s > 0:
            raise ValueError(f"refresh_s must be > 0 (s), got {self.refresh_s!r}")
        self._cpus = _affinity()
        self._cap = _max_threads()
        self._free = self._cap

    def threads_for(self, n_samples: int, kernel: str = "render") -> int:
        """Threads for one call of ``kernel`` writing ``n_samples`` output samples."""
        if self._fixed is not None:
            return self._fixed
        if n_samples < self.break_even.get(kernel, 0) or self._cap == 1:
            return 1
        if n_samples >= self.loaded_break_even.get(kernel, 1 << 62):
            return self._cap
        now = time.monotonic()
        if now - self._t >= self.refresh_s:
            self.refresh(now)
        return self._free

    def refresh(self, now: float | None = None) -> float:
        """Measure the other processes' load now (cores busy, over the window since the last
        refresh) and update the free-core count; returns the load (cores)."""
        now = time.monotonic() if now is None else now
        sample = _cpu_sample(self._cpus)
        stale = now - self._t > 4 * self.refresh_s
        if sample is None or self._sample is None:
            others = _loadavg_others()
        else:
            others = _others_between(self._sample, sample, len(self._cpus))
        self._sample, self._t, self._others = sample, now, others
        if stale:   # a long window averages old load: measure a short fresh one soon (0.1 s)
            self._t = now - self.refresh_s + 0.1
        free = len(self._cpus) - others
        self._free = max(1, min(self._cap, int(free + self.busy_fraction)))
        return others

    def describe(self) -> dict:
        """The policy and its last measurement (JSON-ready)."""
        return {"mode": self.mode, "break_even_samples": dict(self.break_even),
                "loaded_break_even_samples": dict(self.loaded_break_even),
                "busy_fraction": self.busy_fraction, "refresh_s": self.refresh_s, "max_threads": self._cap,
                "other_load_cores": round(self._others, 3), "free_threads": self._free,
                "omp_wait_policy": OMP_WAIT}


def _parse_mode(mode) -> str | int:
    cap = _max_threads()
    if isinstance(mode, str):
        s = mode.strip().lower()
        if s == "auto":
            return "auto"
        if not (s.isascii() and s.isdigit()):
            raise ValueError(f"{ENV_VAR} / thread policy must be 'auto' or a thread count 1…{cap}, got {mode!r}")
        mode = int(s)
    if isinstance(mode, bool) or not isinstance(mode, int) or not 1 <= mode <= cap:
        raise ValueError(f"{ENV_VAR} / thread policy must be 'auto' or a thread count 1…{cap} (the CPUs "
                         f"numba may use here), got {mode!r}")
    return mode


def _affinity() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover
        return list(range(os.cpu_count() or 1))


def _cpu_sample(cpus) -> tuple | None:
    """(busy jiffies, total jiffies) of ``cpus`` from /proc/stat and our CPU time (s), or None."""
    try:
        with open("/proc/stat", "rb") as fh:
            text = fh.read()
    except OSError:
        return None
    want = {b"cpu%d" % c for c in cpus}
    busy = total = 0
    for line in text.split(b"\n"):
        if not line.startswith(b"cpu") or line.startswith(b"cpu "):
            continue
        parts = line.split()
        if parts[0] not in want:
            continue
        v = [int(x) for x in parts[1:9]]   # user nice system idle iowait irq softirq steal
        total += sum(v)
        busy += sum(v) - v[3] - v[4]
    if total == 0:
        return None
    t = os.times()
    return busy, total, t.user + t.system


_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _others_between(a: tuple, b: tuple, ncpu: int) -> float:
    """Cores used by other processes between two samples (busy − ours)."""
    d_total = b[1] - a[1]
    if d_total <= 0:
        return 0.0
    per_cpu = d_total / ncpu                        # jiffies of one CPU over the window
    others = (b[0] - a[0]) - (b[2] - a[2]) * _HZ    # busy jiffies minus ours
    return max(0.0, others / per_cpu)


def _loadavg_others() -> float:
    """Other processes' load (cores) from the 1-minute load average, ours counted as one."""
    try:
        return max(0.0, os.getloadavg()[0] - 1.0)
    except (AttributeError, OSError):  # pragma: no cover
        return 0.0


def _passive_openmp_waits() -> str:
    """Make GNU OpenMP's idle threads sleep instead of spinning (``OMP_WAIT_POLICY=passive``)
    unless the user chose (OMP_WAIT_POLICY or GOMP_SPINCOUNT set, or
    ``SONOSERVO_OMP_WAIT=keep``). It must be set before numba loads its OpenMP layer
    (libgomp reads it once); returns what happened, for the bench report."""
    if os.environ.get("SONOSERVO_OMP_WAIT", "").lower() == "keep":
        return "kept (SONOSERVO_OMP_WAIT=keep)"
    if "OMP_WAIT_POLICY" in os.environ or "GOMP_SPINCOUNT" in os.environ:
        return f"user's (OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, " \
               f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT')})"
    try:
        with open("/proc/self/maps") as fh:
            loaded = "libgomp" in fh.read()
    except OSError:  # pragma: no cover - not Linux
        loaded = False
    os.environ["OMP_WAIT_POLICY"] = "passive"
    return "passive (set by sonoservo" + (", too late: libgomp was already loaded)" if loaded else ")")


#: what :func:`_passive_openmp_waits` did at import (reported by ``sonoservo bench``)
OMP_WAIT = _passive_openmp_waits()

_POLICY: ThreadPolicy | None = None


def get_thread_policy() -> ThreadPolicy:
    """The process's policy (made from ``SONOSERVO_THREADS`` at the first call)."""
    global _POLICY
    if _POLICY is None:
        _POLICY = ThreadPolicy(os.environ.get(ENV_VAR, "auto") or "auto")
    return _POLICY


def set_thread_policy(policy: "ThreadPolicy | str | int") -> ThreadPolicy:
    """Replace the process's policy: a :class:`ThreadPolicy`, ``"auto"`` or a fixed count;
    returns the previous policy (pass it back to restore)."""
    global _POLICY
    old = get_thread_policy()
    _POLICY = policy if isinstance(policy, ThreadPolicy) else ThreadPolicy(policy)
    return old


def threads_for(n_samples: int, kernel: str = "render") -> int:
    """Threads for one call of a parallel kernel writing ``n_samples`` output samples
    (``kernel``: ``"render"`` or ``"render_grad"``), by the process's policy."""
    p = _POLICY if _POLICY is not None else get_thread_policy()
    return p.threads_for(n_samples, kernel)


def other_load() -> float:
    """Cores used by other processes now (a fresh measurement over the last window)."""
    return get_thread_policy().refresh()
