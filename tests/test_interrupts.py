"""An interrupted run keeps what it measured (issue 13, docs/OUTCOMES.md): the CLI as a child
process on a terminal (its progress line shows that it iterates), SIGINT or SIGTERM at a random
point after it started, then exit status 130, result.json with reason ``interrupted`` and the
iterations so far, the trace kept, and no file of an earlier run in the folder."""

from __future__ import annotations

import json
import os
import pty
import random
import select
import signal
import subprocess
import sys
import time

import pytest

from sonoservo.imaging.phantom import default_phantom
from sonoservo.imaging.volume import save_volume

PROBE = ["--image-size", "90x90", "--roi-size", "60x80", "--gradient", "filters", "--smoothing", "2"]
COMMANDS = {
    # slow to converge (λ = 0.02) with a large iteration budget: the signal always comes first
    "positioning": ["positioning", *PROBE, "--gain", "0.02", "--max-iter", "1000000"],
    "tracking": ["tracking", *PROBE, "--motion", "sin:ty=1mm,period=4s", "--duration", "4000",
                 "--max-iter", "1000000"],
}


@pytest.fixture(scope="module")
def vol(tmp_path_factory):
    return str(save_volume(default_phantom("small"), tmp_path_factory.mktemp("v") / "small.nrrd"))


def _read(master) -> bytes:
    """What the child printed in the next 0.2 s (b"" when nothing, or the terminal closed)."""
    r, _, _ = select.select([master], [], [], 0.2)
    try:
        return os.read(master, 4096) if r else b""
    except OSError:   # the child closed its terminal
        return b""


def _start(argv, wait_for: bytes, timeout: float = 120.0):
    """The CLI in a child process whose stderr/stdout is a terminal; returns (process, master fd)
    once ``wait_for`` was printed."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "sonoservo", *argv], stdin=subprocess.DEVNULL,
                            stdout=slave, stderr=slave, close_fds=True)
    os.close(slave)
    seen = b""
    t_end = time.monotonic() + timeout
    while wait_for not in seen:
        if proc.poll() is not None or time.monotonic() > t_end:
            proc.kill()
            raise AssertionError(f"{argv[0]} never printed {wait_for!r}:\n{seen.decode(errors='replace')}")
        seen += _read(master)
    return proc, master, seen


def _finish(proc, master, timeout: float = 120.0) -> str:
    seen = b""
    t_end = time.monotonic() + timeout
    while proc.poll() is None and time.monotonic() < t_end:
        seen += _read(master)
    seen += _read(master)
    proc.wait(timeout=max(1.0, t_end - time.monotonic()))
    os.close(master)
    return seen.decode(errors="replace")


def _check_interrupted(out, min_iterations: int):
    r = json.loads((out / "result.json").read_text())
    assert r["reason"] == "interrupted", r
    assert r["iterations"] >= min_iterations
    rows = (out / "trace.csv").read_text().splitlines()
    assert rows[0].startswith("iteration,time_s")
    assert len(rows) - 1 == r["iterations"]
    names = {f.name for f in out.iterdir()}
    assert "run.gif" not in names and "stale.png" not in names     # nothing of the earlier run
    assert not [n for n in names if n.endswith(".tmp")]
    return r


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_an_interrupted_run_keeps_its_record(tmp_path, vol, command, sig):
    out = tmp_path / "o"
    out.mkdir()
    (out / "run.gif").write_bytes(b"GIF89a")                             # an earlier run's files
    (out / "result.json").write_text(json.dumps({"reason": "converged", "outputs": ["stale.png"]}))
    (out / "stale.png").write_bytes(b"x")
    proc, master, _ = _start([*COMMANDS[command], "--volume", vol, "--out", str(out), "--overwrite"],
                             b"iteration 25/")
    time.sleep(random.uniform(0.0, 0.5))
    proc.send_signal(sig)
    text = _finish(proc, master)
    assert proc.returncode == 130, text
    assert "Traceback" not in text and "interrupted" in text
    _check_interrupted(out, 26)


def test_demo_interrupted_while_starting_keeps_a_record(tmp_path):
    """SIGTERM as soon as the demo prints its first line (while it loads the phantom or sets up,
    or just after its first iterations): exit 130 and a result.json saying interrupted."""
    out = tmp_path / "d"
    proc, master, _ = _start(["demo", "--phantom-size", "default", "--no-video", "--out", str(out)],
                             b"sonoservo demo:")
    proc.send_signal(signal.SIGTERM)
    text = _finish(proc, master)
    assert proc.returncode == 130, text
    assert "Traceback" not in text
    r = _check_interrupted(out, 0)
    assert r["iterations"] == 0 or "after" in r["message"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupted_reproduce_keeps_its_report(tmp_path, sig):
    """SIGINT/SIGTERM while an experiment runs (the embedded phantom: the paper's probes fit):
    exit 130, results.json and report.md written, the unfinished experiments marked as interrupted."""
    default_phantom()   # generated (and cached) here, not inside the child's time
    out = tmp_path / "r"
    proc, master, _ = _start(["reproduce", "--quick", "--workers", "0", "--only", "fig6ef,fig8",
                              "--out", str(out)], b"[1/2] fig6ef")
    time.sleep(random.uniform(0.2, 1.0))
    proc.send_signal(sig)
    text = _finish(proc, master)
    assert proc.returncode == 130, text
    assert "Traceback" not in text
    res = json.loads((out / "results.json").read_text())
    assert res["interrupted"] is True and res["order"] == ["fig6ef", "fig8"]
    assert "fig8" in res["failed"] and "interrupted" in res["experiments"]["fig8"]["error"]
    assert (out / "report.md").is_file()
