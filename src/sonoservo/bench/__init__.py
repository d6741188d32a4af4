"""Benchmarks: stage timings (:mod:`.stages`) and whole servo iterations (:mod:`.servo`)."""

from .stages import *  # noqa: F401,F403
from .stages import __all__  # noqa: F401
