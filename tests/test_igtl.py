"""OpenIGTLink bridge on 127.0.0.1: images and poses round-trip with units and [v, u]
orientation, timestamp pairing, lossless command channel, IGTLRobot, a closed servo loop
over the wire, and the pyigtl pitfalls (no peer, non-main thread, long names)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from sonoservo import se3  # noqa: E402
from sonoservo.bridges.igtl import (  # noqa: E402
    IGTLError,
    IGTLImageSource,
    IGTLLink,
    IGTLSimServerEndpoint,
    decode_command,
    encode_twist,
)
from sonoservo.bridges.robots import IGTLRobot, SimRobot  # noqa: E402


@pytest.fixture
def pair():
    """A server endpoint on a free port and a client source connected to it."""
    ep = IGTLSimServerEndpoint(0)
    src = IGTLImageSource("127.0.0.1", ep.port, connect_timeout=3.0, pose_wait=0.3)
    assert ep.wait_client(3.0)
    yield ep, src
    src.close()
    ep.close()


def _image(H=5, W=7, dtype=np.uint8):
    return (np.arange(H * W).reshape(H, W) * 3 % 251).astype(dtype)


def _expected_image_to_ref(T, W, H, sx, sy):
    P = np.eye(4)
    P[0, 0], P[1, 1], P[0, 3], P[1, 3] = sx, sy, -sx * (W - 1) / 2, -sy * (H - 1) / 2
    return T @ P


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_image_and_pose_round_trip(pair, dtype):
    ep, src = pair
    img = _image(dtype=dtype)
    T = se3.pose_from_mm_deg([12.5, -40.0, 95.0, 10.0, -20.0, 35.0])
    assert ep.send_frame(img, (0.3e-3, 0.6e-3), T, timestamp=1234.5, frame_id=41)
    f = src.wait_frame(3.0)
    assert f.image.dtype == np.float32 and f.image.shape == (5, 7)
    np.testing.assert_array_equal(f.image, img.astype(np.float32))
    assert f.image[1, 5] == img[1, 5]  # row v = 1, column u = 5
    np.testing.assert_allclose(f.spacing, [0.3e-3, 0.6e-3], rtol=1e-6)
    np.testing.assert_allclose(f.pose[:3, 3], T[:3, 3], atol=1e-7)  # m (sent as mm, float32)
    np.testing.assert_allclose(f.pose[:3, :3], T[:3, :3], atol=1e-6)
    assert f.pose_matched and f.timestamp == pytest.approx(1234.5, abs=1e-6)
    assert f.message_id is None and f.index == 0  # header v1 (the default) carries no message id
    np.testing.assert_allclose(f.image_to_reference[:3, [0, 1, 3]],
                               _expected_image_to_ref(T, 7, 5, 0.3e-3, 0.6e-3)[:3, [0, 1, 3]], atol=1e-7)
    np.testing.assert_allclose(src.latest_pose(), f.pose)


def test_frames_in_order_or_newest(pair):
    ep, src = pair
    for k in range(4):
        assert ep.send_frame(_image() + k, (1e-3, 1e-3), np.eye(4), timestamp=10.0 + k)
    got = [src.wait_frame(3.0, newest=False) for _ in range(2)]
    assert [g.index for g in got] == [0, 1] and [g.image[0, 0] for g in got] == [0, 1]
    deadline = time.monotonic() + 3.0
    while src.link.images_received < 4 and time.monotonic() < deadline:
        time.sleep(0.005)
    newest = src.wait_frame(1.0)
    assert newest.index == 3 and newest.image[0, 0] == 3 and newest.message_id is None  # v1
    assert src.latest().index == 3
    with pytest.raises(TimeoutError, match="no new IMAGE"):
        src.wait_frame(0.05)


def test_pose_sent_after_image_is_paired_by_timestamp(pair):
    ep, src = pair
    T0 = se3.pose_from_mm_deg([1, 2, 3, 0, 0, 0])
    T1 = se3.pose_from_mm_deg([4, 5, 6, 0, 0, 10])
    assert ep.send_pose(T0, timestamp=5.0)
    assert ep.link.send_image(_image(), (1e-3, 1e-3), None, "Image", 6.0)  # PLUS order: IMAGE first
    time.sleep(0.05)
    assert ep.send_pose(T1, timestamp=6.0)
    f = src.wait_frame(3.0)
    assert f.pose_matched
    np.testing.assert_allclose(f.pose, T1, atol=1e-6)
    # an image whose pose never comes gets the latest earlier one, flagged
    assert ep.link.send_image(_image(), (1e-3, 1e-3), None, "Image", 7.0)
    f2 = src.wait_frame(3.0)
    assert not f2.pose_matched and f2.pose_timestamp == pytest.approx(6.0)


def test_commands_are_lossless_and_in_mm(pair):
    ep, src = pair
    n = 150
    for i in range(n):
        assert src.link.send_string("ProbeVelocity", encode_twist([1e-3 * i, 0, -2e-3, 0, 0.01 * i, 0], seq=i))
        if i % 50 == 0:
            time.sleep(0.01)  # let pyigtl's 100-message send queue drain
    T = se3.pose_from_mm_deg([30, 0, 0, 0, 45, 0])
    assert src.link.send_transform("TargetToReference", T)
    cmds = []
    deadline = time.monotonic() + 5.0
    while len(cmds) < n + 1 and time.monotonic() < deadline:
        cmds += ep.poll_commands()
        time.sleep(0.005)
    assert [c.seq for c in cmds[:n]] == list(range(n))  # pyigtl alone keeps only the last
    assert all(c.kind == "twist" and c.frame == "probe" for c in cmds[:n])
    np.testing.assert_allclose(cmds[7].twist, [7e-3, 0, -2e-3, 0, 0.07, 0])
    assert cmds[n].kind == "pose"
    np.testing.assert_allclose(cmds[n].pose, T, atol=1e-6)
    wire = json.loads(encode_twist([0.004, 0, 0, 0, 0, 0.5], "base", 3, 0.04))
    assert wire == {"linear_mm_s": [4.0, 0.0, 0.0], "angular_rad_s": [0.0, 0.0, 0.5],
                    "frame": "base", "seq": 3, "duration_s": 0.04}
    bad = decode_command(pyigtl.StringMessage("not json", device_name="ProbeVelocity"))
    assert bad.kind == "invalid" and "ProbeVelocity" in bad.error


def test_igtl_robot_sends_twists_and_reads_pose_and_wrench(pair):
    ep, src = pair
    robot = IGTLRobot(source=src, pose_timeout=2.0)
    robot.send_twist([0.002, 0, 0, 0, 0, 0.1], "probe", dt=0.04)
    c = ep.wait_command(3.0)
    assert c.kind == "twist" and c.seq == 1 and c.duration == pytest.approx(0.04)
    np.testing.assert_allclose(c.twist, [0.002, 0, 0, 0, 0, 0.1])
    T = se3.pose_from_mm_deg([5, 6, 7, 8, 9, 10])
    assert ep.send_pose(T)
    deadline = time.monotonic() + 3.0
    while robot.link.latest_transform("ProbeToReference") is None and time.monotonic() < deadline:
        time.sleep(0.005)
    np.testing.assert_allclose(robot.pose(), T, atol=1e-6)
    assert robot.wrench() is None
    assert ep.send_wrench([0, 1.5, 0, 0, 0, 0.01])
    deadline = time.monotonic() + 3.0
    while robot.wrench() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    np.testing.assert_allclose(robot.wrench(), [0, 1.5, 0, 0, 0, 0.01])
    robot.stop()
    c = ep.wait_command(3.0)
    assert c.seq == 2 and np.all(c.twist == 0)
    robot.close()  # shares the source's link: must not close it
    assert src.link.connected


def test_closed_loop_over_the_wire(pair):
    """The server side integrates the commanded twists on a SimRobot and streams its pose;
    the client side runs a proportional pose servo from the poses it receives."""
    ep, src = pair
    sim = SimRobot(pose=se3.pose_from_mm_deg([8, -5, 6, 4, -3, 5]), dt=0.04)
    robot = IGTLRobot(source=src)
    target = np.eye(4)
    img = _image()
    err0 = np.linalg.norm(se3.log_pose(sim.pose()))
    for k in range(40):
        assert ep.send_frame(img, (1e-3, 1e-3), sim.pose(), timestamp=100.0 + 0.04 * k)
        f = src.wait_frame(3.0)
        v = -1.0 * se3.log_pose(se3.inv(target) @ f.pose)  # body-frame P law, λ = 1 /s
        robot.send_twist(v, "probe", dt=0.04)
        c = ep.wait_command(3.0)
        assert c is not None and c.seq == k + 1
        sim.send_twist(c.twist, c.frame, c.duration)
    err = np.linalg.norm(se3.log_pose(sim.pose()))
    assert err < 0.25 * err0  # exp(−λ·40·0.04) ≈ 0.2


def test_no_server_and_wrong_thread_and_long_names():
    with IGTLSimServerEndpoint(0) as ep:  # a port that was free a moment ago
        port = ep.port
    t = time.monotonic()
    with pytest.raises(IGTLError, match=f"127.0.0.1:{port}"):
        IGTLLink.connect("127.0.0.1", port, timeout=0.3)
    assert time.monotonic() - t < 3.0
    errors = []

    def make():
        try:
            IGTLLink.serve(0)
        except IGTLError as exc:
            errors.append(str(exc))

    th = threading.Thread(target=make)
    th.start()
    th.join(5.0)
    assert errors and "main thread" in errors[0]
    with IGTLSimServerEndpoint(0) as ep:
        assert ep.send_frame(_image(), (1e-3, 1e-3)) is False  # no client: dropped, not queued
        with IGTLImageSource("127.0.0.1", ep.port, connect_timeout=3.0) as src:
            assert ep.wait_client(3.0)
            with pytest.raises(ValueError, match="20 bytes"):
                src.link.send_transform("CommandedProbeToReference", np.eye(4))
            with pytest.raises(ValueError, match="port"):
                IGTLLink.connect("127.0.0.1", 70000)


def test_reads_pyigtl_2d_and_lps_images(pair):
    """A plain pyigtl sender: 2-D arrays are packed (i=1, j=W, k=H) and matrices LPS."""
    ep, src = pair
    img = _image(4, 6)
    M = np.diag([0.5, 0.25, 1.0, 1.0])  # mm; pyigtl's (H, W) packing puts W on j, H on k
    M = M[:, [2, 0, 1, 3]]
    msg = pyigtl.ImageMessage(img, ijk_to_world_matrix=M, timestamp=3.0, device_name="Image")
    assert ep.link._send(msg)
    f = src.wait_frame(3.0)
    np.testing.assert_array_equal(f.image, img.astype(np.float32))
    np.testing.assert_allclose(f.spacing, [0.5e-3, 0.25e-3], rtol=1e-6)
    assert f.image_to_reference[0, 0] == pytest.approx(-0.5e-3)  # LPS → RAS flips x and y


def test_each_connection_is_a_session_and_a_client_leaving_prints_no_traceback(capfd):
    """The server sees a client leave at once (no send needed, no pyigtl traceback); the next
    client is a new session: nothing of the first one (commands, queued frames) reaches it;
    the desired view (IMAGE DesiredImage) is read apart from the frames."""
    with IGTLSimServerEndpoint(0) as ep:
        with IGTLImageSource("127.0.0.1", ep.port, connect_timeout=3.0) as a:
            assert ep.wait_client(3.0) and ep.session == 1
            assert a.link.send_string("ProbeVelocity", encode_twist([1e-3, 0, 0, 0, 0, 0], seq=1))
            deadline = time.monotonic() + 3.0
            while ep.link._n_messages == 0 and time.monotonic() < deadline:
                time.sleep(0.005)
        deadline = time.monotonic() + 3.0
        while ep.connected and time.monotonic() < deadline:
            time.sleep(0.005)
        assert not ep.connected and ep.link.fault_kind == "closed"
        assert ep.send_frame(_image(), (1e-3, 1e-3), np.eye(4), timestamp=1.0) is False
        with IGTLImageSource("127.0.0.1", ep.port, connect_timeout=3.0, pose_wait=0.3) as b:
            assert ep.wait_client(3.0) and ep.session == 2
            assert ep.poll_commands() == []  # the first client's command is gone with it
            T = se3.pose_from_mm_deg([1, 2, 3, 0, 0, 5])
            assert ep.send_frame(_image() + 1, (1e-3, 1e-3), T, timestamp=5.0, desired=True)
            assert ep.send_frame(_image(), (1e-3, 1e-3), np.eye(4), timestamp=6.0)
            f = b.wait_frame(3.0, newest=False)
            assert f.device_name == "Image" and f.timestamp == pytest.approx(6.0)
            d = b.desired_frame(3.0)
            assert d.device_name == "DesiredImage" and d.image[0, 0] == 1
            np.testing.assert_allclose(d.pose, T, atol=1e-6)
    assert "Traceback" not in capfd.readouterr().err


def test_a_server_that_leaves_is_diagnosed_by_the_client():
    ep = IGTLSimServerEndpoint(0)
    src = IGTLImageSource("127.0.0.1", ep.port, connect_timeout=3.0)
    try:
        assert ep.wait_client(3.0)
        ep.close()
        with pytest.raises(IGTLError, match=f"127.0.0.1:{ep.port}.*closed the connection"):
            src.wait_frame(5.0)
        with pytest.raises(IGTLError, match="cannot resolve host"):
            IGTLLink.connect("no-such-host.invalid", 18944, timeout=30.0)
    finally:
        src.close()


# ---------------------------------------------------------------------------------------
# the wire as the OpenIGTLink spec writes it, read by a minimal parser written from the spec
# (not the bridge's nor pyigtl's): header version 1 by default, CRC-64 ECMA-182, and the
# IMAGE matrix of the 3D Slicer scene
# ---------------------------------------------------------------------------------------
import contextlib  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402


def spec_crc64(data: bytes) -> int:
    """CRC-64 ECMA-182, bit by bit: polynomial 0x42F0E1EBA9EA3693, init 0, MSB first, no XOR."""
    crc = 0
    for byte in data:
        crc ^= byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ 0x42F0E1EBA9EA3693) if crc & (1 << 63) else (crc << 1)
            crc &= 0xFFFFFFFFFFFFFFFF
    return crc


def spec_read(sock):
    """One message: (version, type, name, sec, frac, body, crc ok) from the 58-byte v1 header
    (uint16 version, char[12] type, char[20] name, uint64 timestamp, uint64 body size, uint64 CRC)."""
    def exact(n):
        buf = b""
        while len(buf) < n:
            chunk = sock.recv(n - len(buf))
            assert chunk, "the peer closed the connection"
            buf += chunk
        return buf

    ver, mtype, name, sec, frac, size, crc = struct.unpack(">H12s20sIIQQ", exact(58))
    body = exact(size)
    return ver, mtype.rstrip(b"\0").decode(), name.rstrip(b"\0").decode(), sec, frac, body, spec_crc64(body) == crc


def spec_image(body):
    """IMAGE body v1: uint16 version, uint8 components, scalar type, endian, coordinate; uint16
    size[3]; float32 T[3], S[3], N[3], P[3] (axes × spacing, P = the image centre); uint16
    sub-volume offset[3], size[3]; the pixels."""
    head = struct.unpack(">HBBBBHHH12f6H", body[:72])
    size = head[5:8]
    t, s, n, p = (np.array(head[8 + 3 * k:11 + 3 * k]) for k in range(4))
    return {"version": head[0], "type": head[2], "coord": head[4], "size": size, "t": t, "s": s, "n": n,
            "centre": p, "pixels": body[72:]}


@contextlib.contextmanager
def _spec_server(connect):
    """A bare server socket on 127.0.0.1 and ``connect(port)``'s client: (client, connection)."""
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(10)
    client = None
    try:
        client = connect(srv.getsockname()[1])
        conn, _ = srv.accept()
        conn.settimeout(10)
        with conn:
            yield client, conn
    finally:
        if client is not None:
            client.close()
        srv.close()


def test_images_go_with_header_version_1_by_default_and_2_on_request():
    for version in (1, 2):
        ep = IGTLSimServerEndpoint(0, header_version=version)
        try:
            with socket.create_connection(("127.0.0.1", ep.port), timeout=10) as sock:
                assert ep.wait_client(5.0)
                ep.send_frame(_image(), (1e-3, 2e-3), np.eye(4), timestamp=12.5, frame_id=7)
                got = [spec_read(sock) for _ in range(2)]
        finally:
            ep.close()
        (v0, t0, n0, *_, ok0), (v1, t1, n1, sec, frac, body, ok1) = got
        assert (t0, n0, t1, n1) == ("TRANSFORM", "ProbeToReference", "IMAGE", "Image")
        assert v0 == v1 == version and ok0 and ok1 and (sec, frac) == (12, 2 ** 31)
        if version == 1:
            im = spec_image(body)
            assert im["version"] == 1 and im["type"] == 3 and im["size"] == (7, 5, 1)  # uint8, i = u, j = v
            assert im["pixels"] == _image().tobytes() and len(body) == 72 + 35
        else:  # the extended header: its size 12, then the message id
            assert struct.unpack(">HHII", body[:12])[0] == 12 and struct.unpack(">HHII", body[:12])[3] == 7


def test_a_message_with_a_bad_crc_is_dropped_and_counted(caplog):
    with _spec_server(lambda port: IGTLImageSource("127.0.0.1", port, pose_name=None)) as (src, conn):
        good = [pyigtl.ImageMessage(np.full((1, 4, 6), k, np.uint8), timestamp=100.0 + k,
                                    device_name="Image").pack() for k in range(3)]
        bad = bytearray(good[1])
        bad[-1] ^= 0xFF  # one pixel changed after the CRC was computed
        with caplog.at_level("WARNING", logger="sonoservo.bridges.igtl_link"):
            conn.sendall(good[0] + bytes(bad) + good[2])
            frames = [src.wait_frame(5.0, newest=False) for _ in range(2)]
            conn.close()
        assert [f.timestamp for f in frames] == [100.0, 102.0]
        assert [int(f.image[0, 0]) for f in frames] == [0, 2]  # the corrupted frame was never used
        assert src.link.bad_crc == 1
        lines = [r.getMessage() for r in caplog.records if "CRC" in r.getMessage()]
        assert len(lines) == 1 and "IMAGE 'Image'" in lines[0] and "127.0.0.1" in lines[0], lines


def test_zero_timestamps_take_the_arrival_time_and_the_pose_before():
    with _spec_server(lambda port: IGTLImageSource("127.0.0.1", port)) as (src, conn):
        t0 = time.time()
        for k in range(3):
            T = np.eye(4)
            T[0, 3] = 10.0 * k  # mm
            conn.sendall(pyigtl.TransformMessage(T, timestamp=0, device_name="ProbeToReference").pack()
                         + pyigtl.ImageMessage(np.full((1, 4, 6), k, np.uint8), timestamp=0,
                                               device_name="Image").pack())
        frames = [src.wait_frame(5.0, newest=False) for _ in range(3)]
        conn.close()
        ts = [f.timestamp for f in frames]
        assert ts[0] >= t0 - 1.0 and ts[0] <= ts[1] <= ts[2] and len(set(ts)) == 3
        assert [f.timestamp_source for f in frames] == ["arrival"] * 3 and src.timestamp_source == "arrival"
        assert [f.pose[0, 3] for f in frames] == pytest.approx([0.0, 0.01, 0.02])  # its own pose, m


def test_scene_for_slicer_places_the_image_where_the_probe_pose_puts_it():
    from sonoservo.bridges.igtl import ScenePublisher

    with _spec_server(lambda port: ScenePublisher("127.0.0.1", port)) as (pub, conn):
        W, H, sx, sy = 9, 5, 0.6e-3, 0.9e-3
        T = se3.pose_from_mm_deg([12.0, -7.0, 30.0, 20.0, -35.0, 50.0])
        Td = se3.pose_from_mm_deg([1.0, 2.0, 3.0, 0.0, 0.0, 10.0])
        assert pub.publish(_image(H, W), (sx, sy), T, Td, timestamp=5.0)
        msgs = {(m[1], m[2]): m for m in (spec_read(conn) for _ in range(3))}
    assert set(msgs) == {("TRANSFORM", "ProbeToReference"), ("IMAGE", "Image"), ("TRANSFORM", "DesiredProbe")}
    assert all(m[0] == 1 and m[6] for m in msgs.values())  # header v1, CRCs right
    im = spec_image(msgs["IMAGE", "Image"][5])
    assert im["size"] == (W, H, 1) and im["coord"] == 1  # RAS
    # pixel (i, j) = centre + (i − (W−1)/2)·T + (j − (H−1)/2)·S (mm), per the spec
    def pixel_mm(i, j):
        return im["centre"] + (i - (W - 1) / 2) * im["t"] + (j - (H - 1) / 2) * im["s"]

    for u, v in [(0, 0), (W - 1, H - 1), (W - 1, 0)]:
        p_probe = np.array([(u - (W - 1) / 2) * sx, (v - (H - 1) / 2) * sy, 0.0, 1.0])  # docs/MODEL.md §1
        np.testing.assert_allclose(pixel_mm(u, v), (T @ p_probe)[:3] * 1e3, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(im["t"]), sx * 1e3, rtol=1e-6)
    np.testing.assert_allclose(np.cross(im["t"], im["s"]) / np.linalg.norm(np.cross(im["t"], im["s"])),
                               T[:3, 2], atol=1e-6)  # the plane normal is the probe's z axis
    desired = np.array(struct.unpack(">12f", msgs["TRANSFORM", "DesiredProbe"][5])).reshape(4, 3).T
    np.testing.assert_allclose(desired[:, :3], Td[:3, :3], atol=1e-6)
    np.testing.assert_allclose(desired[:, 3], Td[:3, 3] * 1e3, atol=1e-4)


def test_the_desired_view_outlives_the_image_ring():
    """A session's DesiredImage stays readable after more frames than the image ring holds have
    arrived (a client slow to ask for it lost it: 'sent no IMAGE DesiredImage' under load)."""
    import pyigtl

    from sonoservo.bridges.igtl_link import IGTLLink
    from sonoservo.bridges.igtl_wire import DESIRED_NAME

    link = IGTLLink(None, "client", "127.0.0.1", 1, max_images=4)
    img = np.zeros((1, 5, 6), np.uint8)
    link._record(pyigtl.ImageMessage(img + 7, device_name=DESIRED_NAME))
    for k in range(10):
        link._record(pyigtl.ImageMessage(img + k, device_name="Image"))
    assert link.dropped_images == 7
    msg, idx = link.next_image(None, 0.0, DESIRED_NAME, newest=False)
    assert idx == 0 and int(np.asarray(msg.image).max()) == 7
    assert link.next_image(idx, 0.0, DESIRED_NAME) is None      # nothing newer of that name
    link.kept_image_names = set()                                # without the keep: gone
    link._kept.clear()
    assert link.next_image(None, 0.0, DESIRED_NAME, newest=False) is None
