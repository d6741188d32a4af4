"""Network fault harness: a scripted fake OpenIGTLink peer (real wire format: pyigtl's packed
messages, and headers crafted with ``igtl_wire.pack_header``) that sends garbage, resets,
stalls, closes in the middle of a message, sends frames out of order or with old timestamps,
run against ``sonoservo run``; fake clients (a port probe, a garbage sender) against a
``serve-sim`` process before a real ``run``; SIGINT / SIGTERM on both commands; their option
and environment errors (busy port, --iface, unknown host, negative timeouts).

Each case checks the reason in result.json, the exit code, a one-line message naming the peer
and what was received, no "Traceback" on stderr, and the zero twist where a robot link existed.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from sonoservo.bridges.igtl_wire import WireFault, pack_header, read_message  # noqa: E402
from sonoservo.cli import main  # noqa: E402
from sonoservo.tasks.live import LIVE_TRACE_COLUMNS  # noqa: E402

ERR_MM_DEG = (1.0, 1.5, 0.0, 1.5, 0.0, 1.0)  # as tests/test_live.py: in the basin on the small phantom
ENV = dict(os.environ, NUMBA_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
H = W = 64


# ---------------------------------------------------------------------------------------
# the fake peer
# ---------------------------------------------------------------------------------------
def _texture(shift=0.0):
    v, u = np.mgrid[0:H, 0:W].astype(float)
    return np.clip(128 + 50 * np.sin((u + shift) / 4.0) * np.cos(v / 5.0) + 20 * np.sin((u + v) / 3.0),
                   0, 255).astype(np.uint8)


def image_bytes(img, ts, name="Image", mid=0, spacing_mm=0.6):
    M = np.diag([spacing_mm, spacing_mm, spacing_mm, 1.0])
    msg = pyigtl.ImageMessage(img[None], ijk_to_world_matrix=M, world_coordinate_system="ras",
                              timestamp=ts, device_name=name)
    msg.header_version = 2
    msg.message_id = mid
    return msg.pack()


def pose_bytes(ts, name="ProbeToReference", z_mm=0.0):
    T = np.eye(4)
    T[2, 3] = z_mm
    return pyigtl.TransformMessage(T, timestamp=ts, device_name=name).pack()


def frame_bytes(ts, mid, img=None):
    return pose_bytes(ts) + image_bytes(_texture() if img is None else img, ts, mid=mid)


def desired_bytes(ts):
    return pose_bytes(ts, "DesiredToReference") + image_bytes(_texture(), ts, "DesiredImage")


class FakeServer:
    """One scripted OpenIGTLink server connection on 127.0.0.1: ``script(conn, self)`` runs
    in a thread once a client connects; what the client sends is decoded into ``received``."""

    def __init__(self, script):
        self.script = script
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.received: list = []
        self.error = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        self.sock.settimeout(60)
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        try:
            self.script(conn, self)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the client left: expected once it stopped
        except Exception as exc:  # reported by the test
            self.error = exc
        finally:
            conn.close()

    def drain(self, conn, seconds):
        """Read what the client sends for ``seconds`` s."""
        conn.settimeout(0.01)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                m = read_message(conn, stall=2.0)
            except WireFault:
                return
            if m is not None:
                self.received.append(m)

    def twists(self):
        return [json.loads(m.string) for m in self.received
                if m.message_type == "STRING" and m.device_name == "ProbeVelocity"]

    def close(self):
        self.sock.close()
        self.thread.join(10)


def run_cli(port, tmp_path, *extra):
    out = tmp_path / "run"
    rc = main(["run", "--igtl", f"127.0.0.1:{port}", "--roi-size", "30x30", "--smoothing", "1",
               "--max-iter", "60", "--connect-timeout", "10", "--first-frame-timeout", "5",
               "--out", str(out), "--no-plots", "--quiet", *extra])
    res = json.loads((out / "result.json").read_text()) if (out / "result.json").exists() else None
    return rc, res, out


def _one_line(text, needle):
    hits = [ln for ln in text.splitlines() if needle in ln]
    assert hits, (needle, text)
    return hits[0]


# ---------------------------------------------------------------------------------------
# a misbehaving server against `run`
# ---------------------------------------------------------------------------------------
def _garbage(conn, peer):
    conn.sendall(b"GET / HTTP/1.1\r\nHost: scanner\r\nUser-Agent: probe\r\n\r\n" + b"x" * 40)
    peer.drain(conn, 3.0)


def _oversized(conn, peer):
    conn.sendall(pack_header("IMAGE", "Image", 2 ** 40, 1000.0))
    peer.drain(conn, 3.0)


def _reset(conn, peer):
    time.sleep(0.2)
    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))


def _close_mid_message(conn, peer):
    conn.sendall(desired_bytes(1000.0))
    msg = frame_bytes(1000.04, 0)
    conn.sendall(msg[: len(msg) // 2])
    time.sleep(0.3)


@pytest.mark.parametrize("script, words", [
    (_garbage, ["not an OpenIGTLink header", "GET / HTTP"]),
    (_oversized, ["announces a body of 1099511627776 bytes"]),
    (_reset, ["reset by the peer"]),
    (_close_mid_message, ["closed the connection in the middle of IMAGE 'Image'", "bytes)"]),
], ids=["garbage", "oversized-header", "reset", "close-mid-message"])
def test_run_diagnoses_a_misbehaving_server(tmp_path, capfd, script, words):
    peer = FakeServer(script)
    try:
        rc, res, _ = run_cli(peer.port, tmp_path)
    finally:
        peer.close()
    err = capfd.readouterr().err
    assert rc == 3, err
    assert res["reason"] == "error", res
    for w in words:
        assert w in res["message"], (w, res["message"])
    line = _one_line(err, words[0])
    assert f"127.0.0.1:{peer.port}" in line and "no first image" not in line
    assert "Traceback" not in err


def _stall(conn, peer):
    conn.sendall(desired_bytes(1000.0))
    msg = frame_bytes(1000.04, 0)
    conn.sendall(msg[:200])
    peer.drain(conn, 4.0)


def test_run_reports_a_server_that_stalls_in_a_message(tmp_path, capfd):
    peer = FakeServer(_stall)
    try:
        rc, res, _ = run_cli(peer.port, tmp_path, "--first-frame-timeout", "1.5")
    finally:
        peer.close()
    err = capfd.readouterr().err
    assert rc == 1 and res["reason"] == "stale_image", res
    assert "arriving slowly" in res["message"] and "IMAGE 'Image'" in res["message"], res["message"]
    assert "Traceback" not in err
    tw = peer.twists()  # the robot link existed: its stop went out while the message was stalled
    assert tw and tw[-1]["linear_mm_s"] == [0.0] * 3 and tw[-1]["angular_rad_s"] == [0.0] * 3, tw


def _old_frames(conn, peer):
    t = 1000.0
    conn.sendall(desired_bytes(t))
    for k in range(3):
        t += 0.04
        conn.sendall(frame_bytes(t, k, _texture(0.5 * k)))
        peer.drain(conn, 0.04)
    for k in range(80):  # out of order, then older and older: never a new image
        ts = t - 0.02 - 0.01 * k
        conn.sendall(frame_bytes(ts, 100 + k, _texture(3.0)))
        peer.drain(conn, 0.04)
    peer.drain(conn, 1.0)


def test_run_skips_old_and_out_of_order_frames_and_stops_the_robot(tmp_path, capfd):
    peer = FakeServer(_old_frames)
    try:
        rc, res, out = run_cli(peer.port, tmp_path, "--stale-periods", "10")
    finally:
        peer.close()
    err = capfd.readouterr().err
    assert peer.error is None, peer.error
    assert rc == 1 and res["reason"] == "stale_image", res
    assert res["old_frames"] > 0 and "not newer than the last one" in res["message"], res
    tw = peer.twists()
    assert tw and tw[-1]["linear_mm_s"] == [0.0] * 3 and tw[-1]["angular_rad_s"] == [0.0] * 3, tw[-3:]
    assert "Traceback" not in err
    rows = (out / "trace.csv").read_text().splitlines()
    assert len(rows) - 1 == res["iterations"] >= 1


def _no_desired_view(conn, peer):
    for k in range(60):
        conn.sendall(frame_bytes(1000.0 + 0.04 * k, k))
        peer.drain(conn, 0.04)


def test_run_refuses_a_server_without_a_desired_view(tmp_path, capfd):
    peer = FakeServer(_no_desired_view)
    try:
        rc, res, _ = run_cli(peer.port, tmp_path, "--first-frame-timeout", "1")
    finally:
        peer.close()
    err = capfd.readouterr().err
    assert rc == 2 and res is None
    line = _one_line(err, "DesiredImage")
    assert f"127.0.0.1:{peer.port}" in line and "--desired first" in line
    assert "Traceback" not in err


def test_run_unknown_host_and_bad_timing_options(tmp_path, capfd):
    rc, res, _ = run_cli(1, tmp_path, "--igtl", "no-such-host.invalid:18944")
    err = capfd.readouterr().err
    assert rc == 3 and res["reason"] == "error"
    assert "cannot resolve host 'no-such-host.invalid'" in _one_line(err, "resolve")
    for opt, val in (("--connect-timeout", "-1"), ("--connect-timeout", "0"), ("--first-frame-timeout", "-2"),
                     ("--frame-timeout", "0"), ("--duration", "-5"), ("--period", "-0.04")):
        rc = main(["run", "--igtl", "127.0.0.1:1", opt, val, "--out", str(tmp_path / "x")])
        err = capfd.readouterr().err
        assert rc == 2 and opt in err and "> 0" in err, (opt, err)
    assert not (tmp_path / "x").exists() or not (tmp_path / "x" / "result.json").exists()


# ---------------------------------------------------------------------------------------
# serve-sim processes
# ---------------------------------------------------------------------------------------
def _read_lines(stream, q):
    for line in stream:
        q.put(line)
    q.put(None)


class ServeSim:
    """A `sonoservo serve-sim` subprocess (small phantom, 96×96 frames, the initial error)."""

    def __init__(self, *extra):
        cmd = [sys.executable, "-m", "sonoservo", "serve-sim", "--igtl", "0", "--phantom-size", "small",
               "--image-size", "96x96", "--initial-error", ",".join(str(x) for x in ERR_MM_DEG),
               "--client-timeout", "300", "--quiet", *extra]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        self.lines: queue.Queue = queue.Queue()
        self.err: list = []
        threading.Thread(target=_read_lines, args=(self.proc.stdout, self.lines), daemon=True).start()
        threading.Thread(target=lambda: self.err.extend(self.proc.stderr), daemon=True).start()
        self.port = None
        end = time.monotonic() + 180
        while self.port is None and time.monotonic() < end:
            try:
                line = self.lines.get(timeout=1.0)
            except queue.Empty:
                continue
            assert line is not None, f"serve-sim exited before listening: {''.join(self.err)}"
            if "listening on" in line:
                self.port = int(line.rsplit(":", 1)[1])
        assert self.port, "serve-sim did not print its port"

    def end(self, sig):
        """Send ``sig``; (exit code, stdout after the port line, stderr)."""
        self.proc.send_signal(sig)
        rc = self.proc.wait(timeout=30)
        out = []
        while (line := self.lines.get(timeout=10)) is not None:
            out.append(line)
        time.sleep(0.2)
        return rc, "".join(out), "".join(self.err)

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


RUN_OPTS = ["--roi-size", "60x60", "--smoothing", "2", "--d0", "1.2", "--init-speed", "10", "--gain", "2",
            "--first-frame-timeout", "30", "--stale-periods", "25", "--no-plots", "--quiet"]


def test_each_client_gets_its_own_desired_view(tmp_path, capfd):
    """A port probe and a garbage sender come first: `run` still servos to the true target."""
    srv = ServeSim()
    try:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10):
            time.sleep(0.3)  # connect and close
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
            s.sendall(b"\x00\x07garbage, not OpenIGTLink" * 4)
            time.sleep(0.5)
        out = tmp_path / "run"
        rc = main(["run", "--igtl", f"127.0.0.1:{srv.port}", "--max-iter", "150", "--out", str(out), *RUN_OPTS])
        captured = capfd.readouterr()
        assert rc == 0, captured
        res = json.loads((out / "result.json").read_text())
        assert res["reason"] in ("converged", "iteration_limit") and res["pose_error_source"] == "ErrorToDesired"
        trace = np.loadtxt(out / "trace.csv", delimiter=",", skiprows=1)
        t0 = LIVE_TRACE_COLUMNS.index("true_tx_mm")
        e0 = trace[0, t0:t0 + 6]  # the true error published by serve-sim at the first servo frame
        np.testing.assert_allclose(e0, ERR_MM_DEG, atol=0.1)  # it started at the start view
        e1 = np.asarray(res["final_pose_error"])
        assert np.linalg.norm(e1[:3]) < 0.3 * np.linalg.norm(ERR_MM_DEG[:3]), e1
        assert np.linalg.norm(e1[3:]) < 0.3 * np.linalg.norm(ERR_MM_DEG[3:]), e1
        assert res["desired_source"].startswith("server: IMAGE 'DesiredImage'")
        rc, sout, serr = srv.end(signal.SIGINT)
    finally:
        srv.kill()
    assert rc == 130 and "serve-sim: interrupted" in sout, (rc, sout, serr)
    assert "Traceback" not in serr and "Traceback" not in captured.err
    assert len([ln for ln in serr.splitlines() if "not an OpenIGTLink header" in ln]) == 1, serr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_run_keeps_its_record_and_stops_the_robot(tmp_path, sig):
    log_file = tmp_path / "commands.jsonl"
    srv = ServeSim("--log-commands", str(log_file))
    out = tmp_path / "run"
    try:
        run = subprocess.Popen([sys.executable, "-m", "sonoservo", "run", "--igtl", f"127.0.0.1:{srv.port}",
                                "--max-iter", "100000", "--out", str(out), *RUN_OPTS],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        try:
            end = time.monotonic() + 180
            while time.monotonic() < end and run.poll() is None:
                if log_file.exists() and len(log_file.read_text().splitlines()) >= 15:
                    break
                time.sleep(0.1)
            assert run.poll() is None, run.communicate()
            run.send_signal(sig)
            rout, rerr = run.communicate(timeout=60)
        finally:
            if run.poll() is None:
                run.kill()
        time.sleep(0.5)
        src, sout, serr = srv.end(signal.SIGTERM if sig == signal.SIGINT else signal.SIGINT)
    finally:
        srv.kill()
    assert run.returncode == 130, (rout, rerr)
    assert "Traceback" not in rerr and "interrupted" in rerr, rerr
    res = json.loads((out / "result.json").read_text())
    assert res["reason"] == "interrupted" and signal.Signals(sig).name in res["message"]
    rows = (out / "trace.csv").read_text().splitlines()
    assert len(rows) - 1 == res["iterations"] >= 10
    cmds = [json.loads(line) for line in log_file.read_text().splitlines()]
    assert cmds[-1]["twist"] == [0.0] * 6, cmds[-1]
    assert any(np.linalg.norm(c["twist"]) > 0 for c in cmds)
    assert src == 130 and "interrupted" in sout and "Traceback" not in serr, (src, sout, serr)


def test_run_interrupted_while_waiting_for_the_desired_view(tmp_path):
    connected = threading.Event()

    def silent(conn, peer):
        connected.set()
        peer.drain(conn, 30.0)

    peer = FakeServer(silent)
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "sonoservo", "run", "--igtl", f"127.0.0.1:{peer.port}",
                            "--first-frame-timeout", "60", "--out", str(out), "--no-plots", "--quiet"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        assert connected.wait(60), run.communicate()
        time.sleep(0.3)
        run.send_signal(signal.SIGTERM)
        _, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
        peer.close()
    assert run.returncode == 130 and "Traceback" not in err, err
    res = json.loads((out / "result.json").read_text())
    assert res["reason"] == "interrupted" and res["iterations"] == 0
    assert "SIGTERM" in res["message"] and "waiting for the desired view" in res["message"], res["message"]
    assert (out / "trace.csv").read_text().splitlines()[0].startswith("iteration,")


def test_serve_sim_on_a_busy_port(capfd):
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        rc = main(["serve-sim", "--igtl", str(port), "--phantom-size", "small", "--image-size", "96x96"])
    err = capfd.readouterr().err
    assert rc == 3 and f"127.0.0.1:{port}" in _one_line(err, "in use") and "Traceback" not in err


def test_serve_sim_iface(capfd):
    rc = main(["serve-sim", "--igtl", "0", "--iface", "lo", "--phantom-size", "small", "--image-size", "96x96",
               "--client-timeout", "0.3", "--quiet"])
    cap = capfd.readouterr()
    assert rc == 1 and "listening on 127.0.0.1:" in cap.out and "no_client" in cap.out, cap
    rc = main(["serve-sim", "--igtl", "0", "--iface", "nosuch0", "--phantom-size", "small", "--image-size", "96x96"])
    err = capfd.readouterr().err
    assert rc == 3 and "'nosuch0'" in _one_line(err, "no such network interface") and "lo" in err


def test_serve_sim_bad_timing_options_and_output_paths(capfd, tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    for opt, val in (("--client-timeout", "-1"), ("--duration", "0"), ("--linger", "-2"), ("--rate", "-5"),
                     ("--log-commands", str(tmp_path / "notes.txt" / "c.jsonl")),
                     ("--save-desired", str(tmp_path / "desired.png"))):
        rc = main(["serve-sim", opt, val])
        err = capfd.readouterr().err
        assert rc == 2 and opt in err and "Traceback" not in err, (opt, err)


# ---------------------------------------------------------------------------------------
# senders without timestamps (the official OpenIGTLink examples) and corrupted messages
# ---------------------------------------------------------------------------------------
def _zero_timestamps(conn, peer):
    conn.sendall(desired_bytes(0))
    for k in range(120):
        img = _texture(0.3 * np.sin(k / 5.0))
        data = frame_bytes(0, k, img)
        if k % 10 == 5:  # one corrupted IMAGE in ten: its last pixel changed after the CRC
            data = bytearray(data)
            data[-1] ^= 0x55
            data = bytes(data)
        conn.sendall(data)
        peer.drain(conn, 0.04)
    peer.drain(conn, 1.0)


def test_run_servos_on_frames_without_timestamps_and_drops_bad_crcs(tmp_path, capfd):
    peer = FakeServer(_zero_timestamps)
    try:
        rc, res, out = run_cli(peer.port, tmp_path, "--max-iter", "30", "--stale-periods", "25")
    finally:
        peer.close()
    err = capfd.readouterr().err
    assert peer.error is None, peer.error
    assert res["reason"] != "stale_image" and res["iterations"] >= 20, res  # was 0 before
    assert res["frame_timestamps"].startswith("arrival") and res["old_frames"] == 0, res
    assert res["bad_crc"] >= 3 and res["igtl_version"] == 1, res
    assert "Traceback" not in err
    tw = peer.twists()
    assert tw and tw[-1]["linear_mm_s"] == [0.0] * 3


def test_an_unreachable_slicer_is_one_line_naming_it(tmp_path, capfd):
    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    peer = FakeServer(lambda conn, p: p.drain(conn, 5.0))
    try:
        rc, res, _ = run_cli(peer.port, tmp_path, "--slicer", str(dead), "--connect-timeout", "0.5")
    finally:
        peer.close()
    err = capfd.readouterr().err
    assert rc == 3 and res["reason"] == "error", res
    assert f"--slicer: 3D Slicer (an OpenIGTLinkIF server connector) at 127.0.0.1:{dead}" in res["message"]
    assert "Traceback" not in err
    rc = main(["serve-sim", "--igtl", "0", "--phantom-size", "small", "--image-size", "32x32", "--quiet",
               "--slicer", f"127.0.0.1:{dead}", "--client-timeout", "1"])
    err = capfd.readouterr().err
    assert rc == 3 and f"3D Slicer (an OpenIGTLinkIF server connector) at 127.0.0.1:{dead}" in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert main(["serve-sim", "--slicer", "nowhere", "--imaging", "none"]) == 2
    assert "--slicer: expected HOST:PORT" in capfd.readouterr().err
    assert main(["serve-sim", "--imaging", "gain:bogus=1"]) == 2
    assert "--imaging" in capfd.readouterr().err
