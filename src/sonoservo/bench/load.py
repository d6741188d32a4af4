"""A CPU-bound process on another core, for ``sonoservo bench --load``.

:class:`CPULoad` starts ``python -c <busy loop>`` as a child process (``subprocess``, not
``fork``: a process that has run a parallel numba kernel under GNU OpenMP must not fork),
pins it with :func:`os.sched_setaffinity` to one CPU of ours (the last one, where there are
two or more) and stops it on exit of the ``with`` block, whatever ends the block (an
exception, Ctrl-C). The child also exits by itself within about 50 ms when its parent dies
(it checks its parent id), so it is never left running::

    with CPULoad() as load:
        ...                      # time things with one core busy
    load.describe()              # how the load was made (JSON-ready)
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

__all__ = ["CPULoad", "BUSY_LOOP"]

#: the child's program: a pure-Python busy loop that checks its parent every ~1e6 turns
BUSY_LOOP = ("import os, sys\n"
             "ppid = os.getppid()\n"
             "while True:\n"
             "    for _ in range(200000):\n"
             "        pass\n"
             "    if os.getppid() != ppid:\n"
             "        sys.exit(0)\n")


def _our_cpus() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return list(range(os.cpu_count() or 1))


class CPULoad:
    """One CPU-bound child process, pinned to ``cpu`` (default: the last CPU we may run on).

    Use as a context manager (or :meth:`start` / :meth:`stop`). ``settle_s`` (s): time given
    to the child to start spinning before :meth:`start` returns.
    """

    def __init__(self, cpu: int | None = None, settle_s: float = 0.3):
        cpus = _our_cpus()
        if cpu is not None and cpu not in cpus:
            raise ValueError(f"load cpu must be one of the CPUs this process may use {cpus}, got {cpu!r}")
        self.cpu = cpus[-1] if cpu is None else int(cpu)
        self.settle_s = float(settle_s)
        self.proc: subprocess.Popen | None = None
        self.pinned = False
        self.load_average_start: list[float] | None = None
        self.load_average_end: list[float] | None = None

    @property
    def running(self) -> bool:
        """True while the child process is alive."""
        return self.proc is not None and self.proc.poll() is None

    @property
    def pid(self) -> int | None:
        """The child's process id (None before :meth:`start`)."""
        return None if self.proc is None else self.proc.pid

    def start(self) -> "CPULoad":
        """Start the busy child and pin it; returns self. Starting twice is an error."""
        if self.running:
            raise RuntimeError("CPULoad already started")
        self.proc = subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:   # from here on, whatever interrupts (Ctrl-C included) stops the child
            try:
                os.sched_setaffinity(self.proc.pid, {self.cpu})
                self.pinned = True
            except (AttributeError, OSError):  # pragma: no cover - not Linux, or not allowed
                self.pinned = False
            time.sleep(self.settle_s)
            self.load_average_start = _loadavg()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the child (terminate, then kill after 2 s) and reap it; safe to call twice."""
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            self.load_average_end = _loadavg()
            p.terminate()
            try:
                p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - SIGTERM is not ignored
                p.kill()
                p.wait()

    def describe(self) -> dict:
        """How the load was made (JSON-ready)."""
        where = f"pinned to CPU {self.cpu} (os.sched_setaffinity)" if self.pinned else "not pinned"
        return {"method": f"one child process running a pure-Python busy loop (subprocess, {where})",
                "processes": 1, "cpu": self.cpu if self.pinned else None, "pid": self.pid,
                "load_average_start": self.load_average_start, "load_average_end": self.load_average_end}

    def __enter__(self) -> "CPULoad":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def __del__(self):  # last resort: never leave the child running
        try:
            self.stop()
        except Exception:  # pragma: no cover
            pass


def _loadavg() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None
