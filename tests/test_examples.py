"""The examples run as scripts: ``examples/own_loop.py`` (a positioning loop of one's own around
IntensityServo on a simulated probe) and ``examples/igtl_loop.py`` (the same loop on the frames
of a serve-sim child over OpenIGTLink) exit 0 and print a final pose error below 0.1 mm / 0.1°."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
_FINAL = re.compile(r"^final error \(mm, deg\):((?:\s+[-+]?\d+\.\d+){6})", re.M)


def run_example(name: str, timeout: float = 300.0) -> tuple[subprocess.CompletedProcess, np.ndarray]:
    proc = subprocess.run([sys.executable, str(EXAMPLES / name)], capture_output=True, text=True,
                          timeout=timeout, cwd=EXAMPLES.parent)
    out = proc.stdout + proc.stderr
    m = _FINAL.search(proc.stdout)
    assert m is not None, f"{name} printed no final error line:\n{out}"
    return proc, np.array([float(x) for x in m.group(1).split()])


def check_converged(name: str) -> str:
    proc, err = run_example(name)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"{name} exited {proc.returncode}:\n{out}"
    assert "stop: converged" in proc.stdout, out
    assert np.all(np.isfinite(err)), out
    assert np.abs(err[:3]).max() < 0.1 and np.abs(err[3:]).max() < 0.1, out
    return proc.stdout


def test_own_loop_converges():
    out = check_converged("own_loop.py")
    assert "start error (mm, deg): +10.0 -8.0 +10.0 -10.0 -10.0 +6.0" in out  # the Fig. 6 start


@pytest.mark.skipif(importlib.util.find_spec("pyigtl") is None, reason="pyigtl is not installed")
def test_igtl_loop_converges():
    out = check_converged("igtl_loop.py")
    assert "(ErrorToDesired)" in out and "serve-sim on 127.0.0.1:" in out
