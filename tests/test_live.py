"""The servo loop on external images (live.py) and the simulated set-up behind OpenIGTLink
(serve-sim): the loop closes over a serve-sim child process on 127.0.0.1, a server that stops
streaming makes the supervisor stop the robot (STALE_IMAGE, zero twist on the wire), the
`run` CLI against a `serve-sim` process writes result.json, the help texts, the motion model
of the server, and the loop's other stops on an in-process source."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pyigtl")

from sonoservo import se3
from sonoservo.bridges.igtl import Command, IGTLImageSource
from sonoservo.bridges.robots import IGTLRobot, SimRobot
from sonoservo.bridges.serve_sim import (
    LocalSimSource,
    SimScene,
    SimServerConfig,
    SimServerProcess,
    _Motion,
)
from sonoservo.cli import main
from sonoservo.servo.laws import ControlConfig
from sonoservo.servo.stops import StopConfig
from sonoservo.tasks.live import LIVE_TRACE_COLUMNS, LiveConfig, run_live
from sonoservo.servo.safety import SafetyConfig, SafetySupervisor
from sonoservo.features.sensor import FeatureConfig
from sonoservo.servo.stops import StopReason

# a small initial error (|t| = 1.8 mm, |θu| = 2.1°) in the basin of the in-plane-filtered
# on-line method on the small phantom
ERR_MM_DEG = (1.0, 1.5, 0.0, 1.5, 0.0, 1.0)
ERR = tuple(np.concatenate([np.array(ERR_MM_DEG[:3]) * 1e-3, np.deg2rad(ERR_MM_DEG[3:])]))
IMAGE = (96, 96)  # the small phantom is 96 × 96 × 64 voxels of 0.6 mm
_P0, _T0 = LIVE_TRACE_COLUMNS.index("pose_x_mm"), LIVE_TRACE_COLUMNS.index("true_tx_mm")
POSE_COLS, TRUE_COLS = slice(_P0, _P0 + 6), slice(_T0, _T0 + 6)  # measured pose, true error


def live_config(max_iter, **kw):
    fc = FeatureConfig(smoothing=(2e-3,), init_speed=0.01, d0=1.2e-3)
    return LiveConfig(features=fc, control=ControlConfig(gain=2.0), stop=StopConfig(max_iter=max_iter),
                      roi_size=(60, 60), first_frame_timeout=30.0, **kw)


@pytest.fixture(scope="module")
def small_phantom():
    from sonoservo.imaging.phantom import default_phantom

    vol = default_phantom(size="small")  # also fills the disk cache the child processes read
    # compile (or load) the numba kernels here, once, and refresh their disk cache: the server
    # processes then load them instead of compiling while a client waits on them
    SimScene(vol, IMAGE, (0.6e-3, 0.6e-3)).render(np.eye(4))
    from sonoservo.servo import IntensityServo
    from sonoservo.tasks.live import make_sensor_for

    sensor = make_sensor_for((IMAGE[1], IMAGE[0]), (0.6e-3, 0.6e-3), live_config(10))
    IntensityServo(sensor).warm_up(np.random.default_rng(0).uniform(0, 255, (IMAGE[1], IMAGE[0])).astype(np.float32))
    return vol


# ---------------------------------------------------------------------------------------
# over the wire
# ---------------------------------------------------------------------------------------
def test_loop_closes_over_serve_sim(small_phantom):
    cfg = SimServerConfig(initial_error=ERR, image_size=IMAGE, duration=60.0, once=True)
    with SimServerProcess(cfg, phantom_size="small", start_timeout=180.0) as srv:
        src = IGTLImageSource("127.0.0.1", srv.port, connect_timeout=10.0, pose_wait=0.02)
        robot = IGTLRobot(source=src)
        # a tolerant watchdog (1 s): a loaded test machine may stall a process for a while
        sup = SafetySupervisor(SafetyConfig(period=0.04, stale_periods=25))
        try:
            res = run_live(src, robot, live_config(100), supervisor=sup)
        finally:
            robot.close()
            src.close()
        stats = srv.stop()
    assert res.reason in (StopReason.ITERATION_LIMIT, StopReason.CONVERGED), res.message
    tr = res.trace
    assert tr.shape == (res.iterations, len(LIVE_TRACE_COLUMNS)) and 20 < res.iterations <= 100
    # the first frame was the desired view; the servo starts at the initial error
    assert res.extra["pose_error_source"] == "ErrorToDesired"
    np.testing.assert_allclose(tr[0, 4:10], ERR_MM_DEG, atol=0.05)
    np.testing.assert_allclose(res.desired_pose, np.eye(4), atol=1e-6)
    C0, C1 = tr[0, 2], tr[-1, 2]
    assert C0 > 3.0 and C1 < 0.3 * C0, (C0, C1)
    e0, e1 = tr[0, 4:10], tr[-1, 4:10]
    assert np.linalg.norm(e1[:3]) < 0.4 * np.linalg.norm(e0[:3])
    assert np.linalg.norm(e1[3:]) < 0.4 * np.linalg.norm(e0[3:])
    # the measured pose columns are the received ProbeToReference (= the error here)
    np.testing.assert_allclose(tr[:, POSE_COLS], tr[:, TRUE_COLS], atol=1e-3)
    # the server moved by the commands it received
    assert stats is not None and stats["commands"] >= res.iterations and stats["invalid_commands"] == 0
    assert np.linalg.norm(stats["final_error"][:3]) < 0.5 * np.linalg.norm(ERR_MM_DEG[:3])


def test_stale_image_stops_the_robot_with_a_zero_twist(small_phantom, tmp_path):
    log_file = tmp_path / "commands.jsonl"
    cfg = SimServerConfig(initial_error=ERR, image_size=IMAGE, max_frames=25, linger=20.0,
                          command_log=str(log_file))
    with SimServerProcess(cfg, phantom_size="small", start_timeout=180.0) as srv:
        src = IGTLImageSource("127.0.0.1", srv.port, connect_timeout=10.0, pose_wait=0.02)
        robot = IGTLRobot(source=src)
        sup = SafetySupervisor(SafetyConfig(period=0.04, stale_periods=5))
        try:
            res = run_live(src, robot, live_config(1000), supervisor=sup)
            sent = robot.seq
            time.sleep(0.3)  # let the last command reach the server before it is told to stop
        finally:
            robot.close()
            src.close()
        srv.stop()
    assert res.reason is StopReason.STALE_IMAGE, res.message
    assert "old" in res.message or "periods" in res.message
    assert 0 < res.iterations < 25
    stops = [ev for ev in res.events if ev.kind == "stop"]
    assert [ev.reason for ev in stops] == [StopReason.STALE_IMAGE]
    assert res.summary()["reason"] == "stale_image"
    cmds = [json.loads(line) for line in log_file.read_text().splitlines()]
    by_seq = {c["seq"]: c for c in cmds}
    assert sent in by_seq, "the stop command did not arrive"
    assert by_seq[sent]["twist"] == [0.0] * 6 and by_seq[sent]["duration_s"] is None
    # before the stop, the loop was commanding motion
    assert any(np.linalg.norm(c["twist"]) > 0 for c in cmds if c["seq"] < sent)


def _read_lines(stream, q):
    for line in stream:
        q.put(line)
    q.put(None)


class _SlicerStub:
    """A 3D Slicer OpenIGTLinkIF server connector on 127.0.0.1: records what one client sends
    (the fake peer of tests/test_net_faults.py, reading until the client leaves)."""

    def __init__(self):
        from test_net_faults import FakeServer

        self.peer = FakeServer(lambda conn, peer: peer.drain(conn, 300.0))
        self.port = self.peer.port

    def check_scene(self, W, H, s, desired):
        """Each IMAGE's pixel (0, 0) and (W−1, H−1) land where its TRANSFORM ProbeToReference
        (same timestamp) puts them; DesiredProbe is ``desired`` (mm)."""
        self.peer.thread.join(20)  # the sender has closed: everything it sent was read
        self.messages = self.peer.received
        poses = {m.timestamp: np.asarray(m.matrix, float) for m in self.messages
                 if m.message_type == "TRANSFORM" and m.device_name == "ProbeToReference"}
        images = [m for m in self.messages if m.message_type == "IMAGE"]
        assert images and all(m.header_version == 1 for m in self.messages)
        for m in images:
            T = poses[m.timestamp]
            M = np.asarray(m.ijk_to_world_matrix, float)  # pyigtl: pixel (i, j, k) → RAS, mm
            for u, v in [(0, 0), (W - 1, H - 1)]:
                p = T @ [(u - (W - 1) / 2) * s, (v - (H - 1) / 2) * s, 0.0, 1.0]
                np.testing.assert_allclose(M @ [u, v, 0, 1], p, atol=1e-2)
        des = [np.asarray(m.matrix, float) for m in self.messages if m.device_name == "DesiredProbe"]
        assert len(des) == len(images)
        np.testing.assert_allclose(des[-1], desired, atol=1e-4)
        return len(images)

    def close(self):
        self.peer.close()


def test_cli_run_against_a_serve_sim_process(small_phantom, tmp_path, capsys):
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    slicer_sim, slicer_run = _SlicerStub(), _SlicerStub()
    cmd = [sys.executable, "-m", "sonoservo", "serve-sim", "--igtl", "0", "--phantom-size", "small",
           "--image-size", "96,96", "--initial-error", ",".join(str(x) for x in ERR_MM_DEG),
           "--duration", "60", "--once", "--client-timeout", "120", "--quiet",
           "--slicer", f"127.0.0.1:{slicer_sim.port}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_read_lines, args=(proc.stdout, lines), daemon=True).start()
    try:
        port = None
        end = time.monotonic() + 180
        while port is None and time.monotonic() < end:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
            assert line is not None, "serve-sim exited before listening"
            if "listening on" in line:
                port = int(line.rsplit(":", 1)[1])
        assert port, "serve-sim did not print its port"
        out = tmp_path / "run"
        has_rerun = importlib.util.find_spec("rerun") is not None   # the extra sonoservo[rerun]
        record = ["--record", str(out / "run.rrd")] if has_rerun else []
        rc = main(["run", "--igtl", f"127.0.0.1:{port}", "--robot", "igtl", "--max-iter", "20",
                   "--roi-size", "60,60", "--smoothing", "2", "--d0", "1.2", "--init-speed", "10",
                   "--first-frame-timeout", "30", "--stale-periods", "25", "--out", str(out),
                   "--no-plots", "--quiet", "--weights", "huber", "--intensity-model", "gain",
                   "--slicer", str(slicer_run.port), *record])
        printed = capsys.readouterr().out
        assert rc == 0, printed
        res = json.loads((out / "result.json").read_text())
        assert res["reason"] == "iteration_limit" and res["iterations"] == 20
        assert res["robot"] == "igtl" and res["pose_error_source"] == "ErrorToDesired"
        assert res["image_size"] == [96, 96] and res["roi"]["width"] == 60
        assert res["weights"] == "huber" and res["intensity_model"] == "gain"
        assert res["igtl_version"] == 1 and res["bad_crc"] == 0 and res["frame_timestamps"] == "sender"
        assert res["slicer"]["published"] == 20 and not res["slicer"]["lost"]
        # frame received → twist sent and the image latency, from the frames' arrival and timestamps:
        # one measurement per twist sent (the open-loop start's frames command too)
        lt, la = res["frame_to_twist_ms"], res["image_latency_ms"]
        assert 0 < lt["n"] <= 20 and 0 <= lt["p50"] <= lt["p99"] <= lt["max"] < 1e4
        assert la["n"] == lt["n"] and la["p50"] >= lt["p50"] - 1.0 and res["latency_warnings"] == []
        assert "frame received → twist sent: p50" in printed
        if has_rerun:   # the Rerun recording of the live run, among its outputs
            assert (out / "run.rrd").stat().st_size > 0 and "run.rrd" in res["outputs"]
        header = (out / "trace.csv").read_text().splitlines()[0]
        assert header.split(",") == LIVE_TRACE_COLUMNS
        trace = np.loadtxt(out / "trace.csv", delimiter=",", skiprows=1)
        assert trace.shape == (20, len(LIVE_TRACE_COLUMNS))
        assert "iteration_limit" in printed
        assert proc.wait(timeout=20) == 0  # --once: it ends when the client leaves
        tail = []
        while (line := lines.get(timeout=5)) is not None:
            tail.append(line)
        assert any("client_left" in t for t in tail)
        # 3D Slicer saw the probe plane in place: serve-sim's true pose, run's measured one
        assert slicer_sim.check_scene(96, 96, 0.6, np.eye(4)) >= 20
        assert slicer_run.check_scene(96, 96, 0.6, np.eye(4)) == 20
    finally:
        slicer_sim.close()
        slicer_run.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_cli_run_reports_an_unreachable_server(tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a free port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = main(["run", "--igtl", f"127.0.0.1:{port}", "--connect-timeout", "0.5", "--out", str(tmp_path)])
    assert rc == 3 and f"127.0.0.1:{port}" in capsys.readouterr().err
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["reason"] == "error" and "no OpenIGTLink server answered" in res["message"]
    assert main(["run", "--igtl", "localhost", "--out", str(tmp_path)]) == 2
    assert "HOST:PORT" in capsys.readouterr().err


def test_help_texts(capsys):
    for name, needles in (("serve-sim", ["ProbeVelocity", "ProbeToReference", "ErrorToDesired", "IMAGE",
                                         "mm", "deg", "Hz", "--initial-error", "free port"]),
                          ("run", ["HOST:PORT", "--robot", "mm/s", "deg/s", "result.json", "trace.csv",
                                   "stale_image", "--max-iter", "grey levels", "ErrorToDesired"])):
        with pytest.raises(SystemExit) as ex:
            main([name, "--help"])
        assert ex.value.code == 0
        text = capsys.readouterr().out
        for w in needles:
            assert w in text, (name, w)


# ---------------------------------------------------------------------------------------
# the server's motion model (no network)
# ---------------------------------------------------------------------------------------
def _twist_cmd(v, frame="probe", duration=None):
    return Command("twist", 0.0, twist=np.asarray(v, float), frame=frame, duration=duration)


def test_motion_integrates_held_twists_with_duration_and_clamps():
    cfg = SimServerConfig(max_linear_speed=0.01, max_angular_speed=np.deg2rad(10))
    m = _Motion(np.eye(4), cfg)
    m.advance(0.0)
    m.command(_twist_cmd([0.005, 0, 0, 0, 0, 0]), 0.0)  # held until the next command
    m.advance(1.0)
    np.testing.assert_allclose(m.T[:3, 3], [0.005, 0, 0], atol=1e-12)
    m.command(_twist_cmd([0, 0.05, 0, 0, 0, 0], duration=0.5), 1.0)  # clamped to 10 mm/s, 0.5 s
    m.advance(3.0)
    np.testing.assert_allclose(m.T[:3, 3], [0.005, 0.005, 0], atol=1e-12)
    # a base-frame twist is the same motion expressed in the volume axes
    R = se3.pose_from_mm_deg([0, 0, 0, 0, 0, 90])
    m2 = _Motion(R, cfg)
    m2.advance(0.0)
    m2.command(_twist_cmd([0.004, 0, 0, 0, 0, 0], frame="base", duration=1.0), 0.0)
    m2.advance(2.0)
    np.testing.assert_allclose(m2.T[:3, 3], [0.004, 0, 0], atol=1e-12)
    # a target pose is reached at the clamped speed
    m3 = _Motion(np.eye(4), cfg)
    m3.advance(0.0)
    m3.command(Command("pose", 0.0, pose=se3.pose_from_mm_deg([3, 0, 0, 0, 0, 0])), 0.0)
    m3.advance(0.1)
    np.testing.assert_allclose(m3.T[:3, 3], [0.001, 0, 0], atol=1e-9)
    m3.advance(1.0)
    np.testing.assert_allclose(m3.T[:3, 3], [0.003, 0, 0], atol=1e-9)


def test_motion_step_mode_and_config_errors():
    m = _Motion(np.eye(4), SimServerConfig(integration="step", rate=20.0))
    m.command(_twist_cmd([0.01, 0, 0, 0, 0, 0], duration=0.1), 5.0)
    m.command(_twist_cmd([0.01, 0, 0, 0, 0, 0]), 5.0)  # no duration: one frame period
    np.testing.assert_allclose(m.T[:3, 3], [0.0015, 0, 0], atol=1e-12)
    for kw, word in ((dict(rate=0), "rate"), (dict(image_size=(2, 100)), "image_size"),
                     (dict(pose=(0, 0, 0)), "pose"), (dict(integration="euler"), "integration"),
                     (dict(desired_frames=-1), "desired_frames"), (dict(intensity_noise=-1), "intensity_noise")):
        with pytest.raises(ValueError, match=word):
            SimServerConfig(**kw)
    cfg = SimServerConfig(initial_error=ERR)
    assert cfg.desired_frames == 1
    np.testing.assert_allclose(se3.mm_deg_from_pose(cfg.start_pose), ERR_MM_DEG, atol=1e-9)


# ---------------------------------------------------------------------------------------
# the loop on an in-process source (no network)
# ---------------------------------------------------------------------------------------
class _JumpSource(LocalSimSource):
    """Frame 0 at the desired pose, then the robot is moved to the initial error."""

    def wait_frame(self, timeout=1.0, newest=True):
        if self.n == 1:
            self.robot.set_pose(self.desired @ se3.pose_from_vector(np.asarray(ERR)))
        return super().wait_frame(timeout, newest)


def test_local_loop_converges_and_stops_robot(small_phantom):
    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    src = _JumpSource(scene, robot, desired=np.eye(4))
    res = run_live(src, robot, live_config(400), desired="first")
    assert res.reason is StopReason.CONVERGED, res.message
    assert res.converged and res.summary()["converged"]
    assert np.linalg.norm(res.final_pose_error[:3]) < 0.05 and np.linalg.norm(res.final_pose_error[3:]) < 0.1
    assert np.all(robot.last_twist == 0)  # stopped at the end
    # the first frames are the open-loop elevation motion, out and back
    np.testing.assert_allclose(res.trace[:5, 10:16], [[0, 0, 10, 0, 0, 0]] * 5, atol=1e-9)
    np.testing.assert_allclose(res.trace[5:10, 10:16], [[0, 0, -10, 0, 0, 0]] * 5, atol=1e-9)


def test_local_loop_safety_stops(small_phantom):
    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    # the probe drifts out of the volume: the "no echo" ROI fraction stops it
    robot = SimRobot(pose=se3.pose_from_mm_deg([0, 0, 15, 0, 0, 0]), dt=0.04)
    src = LocalSimSource(scene, robot)
    cfg = live_config(500)
    cfg.features.init_speed = 0.05
    cfg.features.n_init = 500  # open loop along +z until it leaves the 38 mm-thick volume
    sup = SafetySupervisor(SafetyConfig(period=0.04, max_linear_speed=0.06, max_linear_accel=10.0))
    res = run_live(src, robot, cfg, supervisor=sup, desired="first")
    assert res.reason is StopReason.ROI_OUT_OF_VOLUME, res.message
    assert res.trace[-1, 16] > 0.5 and robot.pose()[2, 3] > 0.019
    # the workspace box
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    sup = SafetySupervisor(SafetyConfig(period=0.04, workspace_min=(-0.01, -0.01, -0.001),
                                        workspace_max=(0.01, 0.01, 0.001)))
    res = run_live(LocalSimSource(scene, robot), robot, live_config(100), supervisor=sup, desired="first")
    assert res.reason is StopReason.WORKSPACE and "workspace" in res.message
    assert robot.pose()[2, 3] <= 0.001 + 1e-9
    # no image at all
    res = run_live(LocalSimSource(scene, robot, max_frames=0), robot, live_config(10), desired="first")
    assert res.reason is StopReason.STALE_IMAGE and res.iterations == 0
    assert res.summary()["final_pose_error"] is None
    # a blank image has no gradient
    blank = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    blank.render = lambda T: np.full(IMAGE[::-1], 100, np.uint8)
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    res = run_live(LocalSimSource(blank, robot), robot, live_config(100), desired="first")
    assert res.reason is StopReason.SINGULAR


def test_a_frame_with_nan_pixels_is_dropped_and_counted(small_phantom):
    """A float stream's frame with NaN / inf pixels in the ROI is not servoed on (it used to stop
    the run as 'diverged: non-finite visual error'): dropped, counted, the loop goes on and converges."""
    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    render, n = scene.render, [0]

    def faulty(T):
        n[0] += 1
        img = render(T).astype(np.float32)
        if n[0] in (12, 13):
            img[IMAGE[1] // 2, IMAGE[0] // 2] = np.nan if n[0] == 12 else np.inf
        return img

    scene.render = faulty
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    res = run_live(_JumpSource(scene, robot, desired=np.eye(4)), robot, live_config(400), desired="first")
    assert res.reason is StopReason.CONVERGED, res.message
    assert res.extra["corrupt_frames"] == 2 and "2 frames with NaN or infinite pixels were dropped" in res.message
    assert np.all(np.isfinite(res.trace[:, LIVE_TRACE_COLUMNS.index("visual_error")]))


@pytest.mark.parametrize("encoding", ["uint16", "float01"])
def test_a_16_bit_or_unit_float_stream_is_mapped_to_grey_levels_and_converges(small_phantom, encoding):
    """Frames off the 0–255 scale (a 12-bit scanner in a 16-bit container, floats in [0, 1]) are
    mapped from the desired image's range (docs/MODEL.md §2.1); as sent, a [0, 1] stream's visual
    error is below the 1-grey-level tolerance from the first frame."""
    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    render = scene.render
    if encoding == "uint16":
        scene.render = lambda T: (render(T).astype(np.uint16) * 16 + 7)
    else:
        scene.render = lambda T: render(T).astype(np.float32) / 255.0
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    res = run_live(_JumpSource(scene, robot, desired=np.eye(4)), robot, live_config(400), desired="first")
    assert res.reason is StopReason.CONVERGED, res.message
    assert np.linalg.norm(res.final_pose_error[:3]) < 0.05 and np.linalg.norm(res.final_pose_error[3:]) < 0.1
    m = res.extra["intensity_map"]
    assert m["mode"] == "auto" and m["to"] == [0.0, 255.0] and m["from"][1] > m["from"][0]
    ve = res.trace[:, LIVE_TRACE_COLUMNS.index("visual_error")]
    assert np.nanmax(ve) > 1.0                       # on the grey-level scale, not the stream's
    # an 8-bit stream is not mapped
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    res8 = run_live(_JumpSource(SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3)), robot, desired=np.eye(4)),
                    robot, live_config(3), desired="first")
    assert res8.extra["intensity_map"] is None
    with pytest.raises(ValueError, match="--intensity-range"):
        live_config(3, intensity_range=(5.0, 5.0))


def test_live_config_and_geometry_errors(small_phantom):
    # no coarse-to-fine on external images: the finest σ of a schedule
    assert LiveConfig(features=FeatureConfig(smoothing=(2e-3, 1e-3))).features.smoothing == (1e-3,)
    with pytest.raises(ValueError, match="matrix"):
        LiveConfig(control=ControlConfig(matrix="desired"))
    with pytest.raises(ValueError, match="roi_size"):
        LiveConfig(roi_size=(0, 10))
    scene = SimScene(small_phantom, (30, 30), (0.6e-3, 0.6e-3))
    robot = SimRobot()
    with pytest.raises(ValueError, match="too small"):
        run_live(LocalSimSource(scene, robot), robot, live_config(10), desired="first")
    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    with pytest.raises(ValueError, match="desired image"):
        run_live(LocalSimSource(scene, robot), robot, live_config(10), desired=np.zeros((10, 10)))


def test_local_loop_with_a_given_desired_image_and_a_slow_start(small_phantom, monkeypatch):
    """A desired image given: the first frame is the first iteration; a slow start (kernel
    loading) must not trip the stale-image watchdog; no pose error is known."""
    from sonoservo.tasks import live

    warm = live.IntensityServo.warm_up

    def slow_warm_up(servo, frame):
        warm(servo, frame)
        time.sleep(0.5)  # > stale_periods × period

    monkeypatch.setattr(live.IntensityServo, "warm_up", slow_warm_up)
    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    desired = scene.render(np.eye(4))
    robot = SimRobot(pose=se3.pose_from_vector(np.asarray(ERR)), dt=0.04)
    sup = SafetySupervisor(SafetyConfig(period=0.04, stale_periods=5))
    res = run_live(LocalSimSource(scene, robot), robot, live_config(150), supervisor=sup, desired=desired)
    assert res.reason in (StopReason.ITERATION_LIMIT, StopReason.CONVERGED), res.message
    C0, C1 = res.trace[0, 2], res.trace[-1, 2]
    assert C0 > 3.0 and C1 < 0.3 * C0, (C0, C1)
    assert np.linalg.norm(se3.mm_deg_from_pose(robot.pose())[:3]) < 0.5 * np.linalg.norm(ERR_MM_DEG[:3])
    s = res.summary()
    assert s["pose_error_source"] == "none" and s["final_pose_error"] is None
    assert np.all(np.isnan(res.trace[:, 4:10])) and np.all(np.isfinite(res.trace[:, POSE_COLS]))
    json.dumps(s)  # JSON-ready


# ---------------------------------------------------------------------------------------
# the robust law on the live loop: a gain step on the frames
# ---------------------------------------------------------------------------------------
GAIN_STEP = "gain:step=6dB,at=0.2s"


def test_served_frames_carry_the_gain_step(small_phantom):
    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3), dtype="float32", imaging=GAIN_STEP)
    plain = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3), dtype="float32")
    scene.set_time(0.1)
    assert np.median(np.abs(scene.render(np.eye(4)) - plain.render(np.eye(4)))) < 1e-4  # before the step
    scene.set_time(0.3)
    d = scene.render(np.eye(4)) - plain.render(np.eye(4))
    assert np.median(d) == pytest.approx(25.5, abs=0.01)  # 6 dB of 60 dB over 255 grey levels
    with pytest.raises(ValueError, match="imaging"):
        SimServerConfig(imaging="gain:bogus=1")


def _gain_step_run(vol, model):
    scene = SimScene(vol, IMAGE, (0.6e-3, 0.6e-3), imaging=GAIN_STEP)
    robot = SimRobot(pose=se3.pose_from_vector(np.asarray(ERR)), dt=0.04)
    src = LocalSimSource(scene, robot, desired=np.eye(4), frame_period=0.04)
    cfg = live_config(200, intensity_model=model)
    res = run_live(src, robot, cfg, desired=None)
    e = se3.mm_deg_from_pose(robot.pose())
    return res, np.linalg.norm(e[:3]), np.linalg.norm(e[3:])


def test_live_loop_with_a_gain_step_converges_with_the_gain_model(small_phantom):
    res, t_mm, r_deg = _gain_step_run(small_phantom, "gain")
    assert res.reason is StopReason.CONVERGED, res.message
    assert t_mm < 0.1 and r_deg < 0.2, (t_mm, r_deg)
    assert res.summary()["intensity_model"] == "gain" and res.summary()["weights"] == "none"
    plain, t0_mm, r0_deg = _gain_step_run(small_phantom, "constant")
    assert plain.reason is not StopReason.CONVERGED
    assert t0_mm > 10 * t_mm and r0_deg > 10 * r_deg, (t0_mm, r0_deg)
    with pytest.raises(ValueError, match="weights"):
        live_config(10, weights="bogus")


def test_latency_monitor_warns_when_the_image_latency_grows(caplog):
    """A flat latency gives no warning; one growing by 1 ms a frame (a grabber falling behind) is
    warned about once its windowed median has grown by more than 50 ms, and again only once the
    growth has doubled."""
    from sonoservo.tasks.live_latency import LatencyMonitor

    flat, grow = LatencyMonitor(window=50), LatencyMonitor(window=50)
    rng = np.random.default_rng(0)
    for i in range(600):
        t = 1000.0 + i / 60
        flat.add(t, t + 0.002, t - 0.03 - 0.01 * rng.random())
        with caplog.at_level("WARNING", logger="sonoservo.live"):
            grow.add(t, t + 0.002, t - 0.03 - 0.001 * i)
    assert flat.report()["latency_warnings"] == [] and abs(flat.report()["image_latency_ms"]["growth_ms"]) < 5
    w = grow.report()["latency_warnings"]
    assert len(w) == 4 and 50 < w[0]["growth_ms"] < 60 and w[1]["growth_ms"] > 2 * w[0]["growth_ms"]
    assert "image latency grows" in caplog.text
    r = grow.report()
    assert r["frame_to_twist_ms"]["p50"] == pytest.approx(2.0) and r["image_latency_ms"]["growth_ms"] > 500
    with pytest.raises(ValueError, match="window"):
        LatencyMonitor(window=1)


def test_live_loop_freezes_the_heap_during_the_run_only(small_phantom):
    """The run goes with the heap of before its first frame frozen (no collection walks it:
    docs/METHOD.md §8.4), collections still run on what the loop makes, and the heap is given back
    afterwards."""
    import gc

    seen = []

    class _Probe(_JumpSource):
        def wait_frame(self, timeout=1.0, newest=True):
            seen.append(gc.get_freeze_count())
            for _ in range(200):            # cyclic garbage made in the loop
                a = []
                a.append(a)
            return super().wait_frame(timeout, newest)

    scene = SimScene(small_phantom, IMAGE, (0.6e-3, 0.6e-3))
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    assert gc.get_freeze_count() == 0
    res = run_live(_Probe(scene, robot, desired=np.eye(4)), robot, live_config(60), desired="first")
    assert gc.get_freeze_count() == 0                     # unfrozen on leaving
    assert min(seen) > 1000                               # frozen from before the first frame
    gp = res.extra["gc_pauses"]
    assert gp["heap_frozen"] is True and gp["collections"] >= 1   # the loop's cycles were collected
    assert gp["max_ms"] < 1e3 and set(gp["by_generation"]) == {"0", "1", "2"}
    # switched off: nothing frozen in the loop
    seen.clear()
    robot = SimRobot(pose=np.eye(4), dt=0.04)
    cfg = dataclasses.replace(live_config(30), freeze_heap=False)
    res = run_live(_Probe(scene, robot, desired=np.eye(4)), robot, cfg, desired="first")
    assert max(seen) == 0 and res.extra["gc_pauses"]["heap_frozen"] is False
