"""The ROS 2 image source (`sonoservo run --source ros2`, bridges/ros2_source.py): the message
conversions and the CLI's checks without rclpy, and, with the rclpy wheels, the loop closed on
loopback: a test publisher renders simulated B-mode frames of the small phantom at a probe that
follows the TwistStamped commands, and publishes them with the PoseStamped of the same stamp."""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from types import SimpleNamespace as NS

import numpy as np
import pytest

from sonoservo import se3
from sonoservo.bridges.ros2_source import ENCODINGS, ImageEncodingError, image_from_msg, pose_from_msg, stamp_seconds
from sonoservo.cli import main

# the initial error of tests/test_live.py: in the basin of the on-line method on the small phantom
ERR_MM_DEG = (1.0, 1.5, 0.0, 1.5, 0.0, 1.0)
ERR = np.concatenate([np.array(ERR_MM_DEG[:3]) * 1e-3, np.deg2rad(ERR_MM_DEG[3:])])
IMAGE = (96, 96)
PERIOD = 0.04
# the settings of test_live's live_config, as options
LOOP_OPTS = ["--first-frame-timeout", "30", "--pixel-size", "0.6", "--roi-size", "60x60", "--smoothing", "2",
             "--gain", "2", "--init-speed", "10", "--d0", "1.2", "--period", str(PERIOD), "--stale-periods", "25",
             "--no-plots", "--quiet"]


def _msg(a, encoding, big=False, pad=0):
    a = np.ascontiguousarray(a, a.dtype.newbyteorder(">" if big else "<"))
    rows = [r.tobytes() + b"\0" * pad for r in a]
    return NS(height=a.shape[0], width=a.shape[1], encoding=encoding, is_bigendian=int(big),
              step=a.shape[1] * a.dtype.itemsize + pad, data=b"".join(rows))


# ---------------------------------------------------------------------------------------
# without rclpy
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("encoding, dtype, big, pad", [("mono8", np.uint8, False, 3), ("8UC1", np.uint8, False, 0),
                                                       ("mono16", np.uint16, True, 2), ("16UC1", np.uint16, False, 0),
                                                       ("32FC1", np.float32, False, 4), ("64FC1", np.float64, True, 0)])
def test_image_encodings_endianness_and_row_step(encoding, dtype, big, pad):
    a = (np.arange(4 * 5).reshape(4, 5) * 3 + 1).astype(dtype)
    got = image_from_msg(_msg(a, encoding, big, pad))
    assert got.dtype == np.float32 and got.shape == (4, 5)
    np.testing.assert_array_equal(got, a.astype(np.float32))
    assert set(ENCODINGS) >= {"mono8", "mono16", "32FC1"}


def test_other_encodings_and_short_data_are_refused_by_name():
    a = np.zeros((4, 5), np.uint8)
    for enc in ("rgb8", "bgra8", "bayer_rggb8", "16SC1"):
        with pytest.raises(ImageEncodingError, match=f"'/us/image'.*encoding '{enc}' is not supported.*mono8"):
            image_from_msg(_msg(a, enc), "/us/image")
    m = _msg(a, "mono8")
    m.data = m.data[:-1]
    with pytest.raises(ImageEncodingError, match="19 bytes of data, height 4 × step 5 = 20"):
        image_from_msg(m)
    m = _msg(a, "mono16")
    m.step = 5
    with pytest.raises(ImageEncodingError, match="step 5 bytes is less than width 5 × 2"):
        image_from_msg(m)


def test_stamp_and_pose_conversions():
    assert stamp_seconds(NS(sec=1_700_000_000, nanosec=250_000_000)) == pytest.approx(1_700_000_000.25, abs=1e-6)
    T = se3.pose_from_vector([0.01, -0.02, 0.03, 0.1, -0.2, 0.3])
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:3, :3]).as_quat() * 2.0  # not normalised: normalised here
    p = NS(position=NS(x=0.01, y=-0.02, z=0.03), orientation=NS(x=q[0], y=q[1], z=q[2], w=q[3]))
    np.testing.assert_allclose(pose_from_msg(p), T, atol=1e-12)
    p.orientation = NS(x=0.0, y=0.0, z=0.0, w=0.0)
    with pytest.raises(ValueError, match="non-zero quaternion"):
        pose_from_msg(p)


def test_run_source_ros2_without_rclpy_is_a_clear_error(tmp_path, monkeypatch, capsys):
    for mod in ("rclpy", "sensor_msgs", "sensor_msgs.msg", "std_msgs", "std_msgs.msg"):
        monkeypatch.setitem(sys.modules, mod, None)  # import fails as where the wheels are absent
    out = tmp_path / "run"
    rc = main(["run", "--source", "ros2", "--pixel-size", "0.6", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "--source ros2" in err and "rclpy" in err and "pip install 'sonoservo[ros2]'" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()  # checked before any work


@pytest.mark.parametrize("argv, words", [
    (["run", "--out", "X"], ["--igtl HOST:PORT is needed with --source igtl", "--source ros2"]),
    (["run", "--source", "ros2", "--igtl", "1", "--out", "X"], ["--igtl is for --source igtl"]),
    (["run", "--source", "ros2", "--robot", "igtl", "--out", "X"], ["--robot igtl needs --source igtl"]),
    (["run", "--source", "ros2", "--ros2-image-topic", "", "--out", "X"], ["--ros2-image-topic"]),
    (["run", "--igtl", "1", "--out", "X", "--ros-args", "-p", "a:=b"], ["--ros-args is for --source ros2"]),
])
def test_run_source_options_are_checked_before_any_work(argv, words, tmp_path, capsys):
    argv = [str(tmp_path / "run") if a == "X" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)
    assert not (tmp_path / "run").exists()


def test_run_help_documents_the_ros2_options(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["run", "--help"])
    assert ex.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for w in ("--source {igtl,ros2}", "--ros2-image-topic TOPIC", "--ros2-desired-topic TOPIC",
              "--ros2-status-topic TOPIC", "--ros2-frame-id FRAME", "--ros2-node-name NAME", "--ros-args",
              "--ros2-pose-topic TOPIC", "--ros2-twist-topic TOPIC", "sensor_msgs/Image", "mono16", "32FC1",
              "header.stamp", "geometry_msgs/PoseStamped", "TwistStamped", "std_msgs/String", "transient_local",
              "pixel_size", "-p NAME:=VALUE", "docs/ROS2.md", "latency"):
        assert w in text, w


# ---------------------------------------------------------------------------------------
# on loopback, with the rclpy wheels
# ---------------------------------------------------------------------------------------
# DDS on 127.0.0.1 only, the participants found at their unicast ports: a test here makes up to
# three (scanner, source, robot) and the earlier tests of the process have used other ids
_LOOPBACK_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<dds xmlns="http://www.eprosima.com"><profiles>
  <transport_descriptors><transport_descriptor>
    <transport_id>loopback_udp</transport_id><type>UDPv4</type>
    <interfaces><allowlist><interface name="127.0.0.1" netmask_filter="OFF"/></allowlist></interfaces>
  </transport_descriptor></transport_descriptors>
  <participant profile_name="loopback_only" is_default_profile="true"><rtps>
    <userTransports><transport_id>loopback_udp</transport_id></userTransports>
    <useBuiltinTransports>false</useBuiltinTransports>
    <builtin><initialPeersList>{peers}</initialPeersList></builtin>
  </rtps></participant>
</profiles></dds>
"""

@pytest.fixture
def ros2_loopback(tmp_path, monkeypatch):
    """rclpy and the messages, DDS kept on 127.0.0.1 and a domain of this process (as
    test_robot_adapters' ROS 2 test)."""
    for mod in ("rclpy", "sensor_msgs.msg", "std_msgs.msg", "geometry_msgs.msg"):
        pytest.importorskip(mod, reason=f"{mod} absent: the optional extra sonoservo[ros2] is not installed")
    domain = 1 + os.getpid() % 100
    ports = [7400 + 250 * domain + 10 + 2 * i for i in range(40)]  # RTPS metatraffic unicast of participant i
    peers = "".join(f"<locator><udpv4><address>127.0.0.1</address><port>{p}</port></udpv4></locator>" for p in ports)
    profile = tmp_path / "fastdds_loopback.xml"
    profile.write_text(_LOOPBACK_PROFILE.format(peers=peers))
    monkeypatch.setenv("FASTDDS_DEFAULT_PROFILES_FILE", str(profile))
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)
    monkeypatch.delenv("ROS_LOCALHOST_ONLY", raising=False)
    return tmp_path


class _Publisher:
    """The scanner and the robot of the test, in a thread with its own rclpy context: each
    TwistStamped received moves the simulated probe for one period (probe frame, as serve-sim
    runs a command for its duration); every period it renders the frame at the probe and
    publishes it (mono8, or ``encoding``) with the PoseStamped of the same stamp; the desired
    view once, transient local. It records the twists and the status messages."""

    def __init__(self, volume, ns: str, start, encoding: str = "mono8", desired=True, robot=True, zero_stamps=False):
        import rclpy
        from geometry_msgs.msg import PoseStamped, TwistStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image
        from std_msgs.msg import String

        from sonoservo.bridges.serve_sim import SimScene, SimServerConfig
        from sonoservo.sim.carriers import FreeProbe

        self.scene = SimScene(volume, IMAGE, (0.6e-3, 0.6e-3))
        self.T_des = SimServerConfig().desired_pose
        self.probe = FreeProbe(self.T_des @ se3.pose_from_vector(start))
        self.encoding, self.ns, self.robot, self.zero_stamps = encoding, ns, robot, zero_stamps
        self.Image, self.PoseStamped = Image, PoseStamped
        self.twists, self.statuses, self.stamps, self.poses = [], [], [], []
        self.ctx = rclpy.Context()
        rclpy.init(args=["test_publisher"], context=self.ctx)
        self.node = rclpy.create_node("sonoservo_test_scanner", context=self.ctx)
        self.img_pub = self.node.create_publisher(Image, f"{ns}/image", 10)
        self.pose_pub = self.node.create_publisher(PoseStamped, f"{ns}/pose", 10)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.des_pub = self.node.create_publisher(Image, f"{ns}/desired", latched)
        self.node.create_subscription(TwistStamped, f"{ns}/twist", self._on_twist, 50)
        self.node.create_subscription(String, f"{ns}/status", lambda m: self.statuses.append(json.loads(m.data)),
                                      QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                                                 durability=DurabilityPolicy.TRANSIENT_LOCAL))
        if desired:
            self.des_pub.publish(self._image(self.scene.render(self.T_des), self._now()))
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _now(self):
        return self.node.get_clock().now().to_msg()

    def _on_twist(self, m):
        self.twists.append(m)  # called in the thread of _run (its executor): no lock
        t, w = m.twist.linear, m.twist.angular
        self.probe.step(np.array([t.x, t.y, t.z, w.x, w.y, w.z]), PERIOD)

    def _image(self, img, stamp):
        m = self.Image()
        m.header.stamp, m.header.frame_id = stamp, "us_image"
        m.height, m.width, m.encoding, m.is_bigendian = img.shape[0], img.shape[1], self.encoding, 0
        data = img.tobytes() if self.encoding == "mono8" else np.repeat(img[..., None], 3, 2).tobytes()
        m.step = len(data) // img.shape[0]
        m.data = data
        return m

    def error(self) -> np.ndarray:
        """T_desired⁻¹·T of the probe as (t m, θu rad)."""
        return se3.vector_from_pose(se3.inv(self.T_des) @ self.probe.T)

    def _peers_found(self) -> bool:
        """The source's image and pose subscriptions, and the robot's twist publisher and pose
        subscription, matched."""
        robot = not self.robot or self.node.count_publishers(f"{self.ns}/twist") > 0
        poses = self.pose_pub.get_subscription_count() >= (2 if self.robot else 1)
        return self.img_pub.get_subscription_count() > 0 and poses and robot

    def _run(self):
        from rclpy.executors import SingleThreadedExecutor
        from scipy.spatial.transform import Rotation

        ex = SingleThreadedExecutor(context=self.ctx)
        ex.add_node(self.node)
        # stream once the source and the robot are there (DDS discovery can take seconds on a
        # loaded machine, and twists sent before it would be lost)
        end = time.monotonic() + 30.0
        while self.running and time.monotonic() < end and not self._peers_found():
            ex.spin_once(timeout_sec=0.02)
        while self.running and self.ctx.ok():
            stamp = self._now()
            if self.zero_stamps:  # a driver that sets no stamp
                stamp.sec, stamp.nanosec = 0, 0
            T = self.probe.T.copy()
            pose = self.PoseStamped()
            pose.header.stamp, pose.header.frame_id = stamp, "reference"
            q = Rotation.from_matrix(T[:3, :3]).as_quat()
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(x) for x in T[:3, 3])
            o = pose.pose.orientation
            o.x, o.y, o.z, o.w = (float(x) for x in q)
            self.pose_pub.publish(pose)
            self.img_pub.publish(self._image(self.scene.render(T), stamp))
            self.stamps.append(stamp_seconds(stamp))
            self.poses.append(T)
            end = time.monotonic() + PERIOD
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=max(0.0, end - time.monotonic()))
        ex.shutdown(timeout_sec=1.0)

    def close(self):
        import rclpy

        end = time.monotonic() + 2.0  # the last status messages still in flight
        while time.monotonic() < end and not any(s["state"] == "stopped" for s in self.statuses):
            time.sleep(0.05)
        self.running = False
        self.thread.join(timeout=5.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


@pytest.fixture(scope="module")
def small_phantom():
    from sonoservo.imaging.phantom import default_phantom

    return default_phantom(size="small")


def _topics(ns):
    return ["--ros2-image-topic", f"{ns}/image", "--ros2-pose-topic", f"{ns}/pose", "--ros2-desired-topic",
            f"{ns}/desired", "--ros2-twist-topic", f"{ns}/twist", "--ros2-status-topic", f"{ns}/status"]


def test_run_source_ros2_closes_the_loop_on_loopback(ros2_loopback, small_phantom, capsys):
    ns = "/sonoservo_ros2src_loop"
    pub = _Publisher(small_phantom, ns, ERR)
    out = ros2_loopback / "run"
    try:
        rc = main(["run", "--source", "ros2", *_topics(ns), "--ros2-frame-id", "us_probe", "--max-iter", "60",
                   *LOOP_OPTS, "--out", str(out)])
    finally:
        pub.close()
    cap = capsys.readouterr()
    assert rc == 0, (cap.err, f"{len(pub.twists)} twists received")
    res = json.loads((out / "result.json").read_text())
    assert res["source"] == "ros2" and res["reason"] in ("iteration_limit", "converged"), res["message"]
    assert res["iterations"] >= 30 and res["frame_timestamps"] == "sender"
    r2 = res["ros2"]
    assert r2["image_topic"] == f"{ns}/image" and r2["probe_frame_id"] == "us_probe"
    assert r2["pixel_size"] == pytest.approx([0.6e-3, 0.6e-3]) and res["pixel_size_mm"] == pytest.approx([0.6, 0.6])
    lat = r2["latency_s"]
    assert lat["frames"] >= res["iterations"] and all(np.isfinite(v) for v in lat.values())
    sent = np.array(pub.stamps)
    # TwistStamped in the probe frame named by --ros2-frame-id, stamped after the first frame
    assert len(pub.twists) >= res["iterations"]
    assert {m.header.frame_id for m in pub.twists} == {"us_probe"}
    assert min(stamp_seconds(m.header.stamp) for m in pub.twists) >= sent[0] - 1e-6
    v = np.array([[m.twist.linear.x, m.twist.linear.y, m.twist.linear.z,
                   m.twist.angular.x, m.twist.angular.y, m.twist.angular.z] for m in pub.twists])
    assert np.all(np.isfinite(v)) and np.abs(v).max() > 0
    # the twists reduced the error of the displaced start (the probe followed them)
    e1 = pub.error()
    assert np.linalg.norm(e1[:3]) < 0.6 * np.linalg.norm(ERR[:3]), e1
    assert np.linalg.norm(e1[3:]) < 0.6 * np.linalg.norm(ERR[3:]), e1
    assert res["final_visual_error"] < 0.5 * res["initial_visual_error"]
    # the status topic: the states, then the stop with its reason
    states = [s["state"] for s in pub.statuses]
    assert "servoing" in states and states[-1] == "stopped", states
    assert pub.statuses[-1]["reason"] == res["reason"] and pub.statuses[-1]["iterations"] == res["iterations"]


def test_source_frames_carry_the_stamp_and_the_pose_of_that_stamp(ros2_loopback, small_phantom):
    from sonoservo.bridges.ros2_source import ROS2ImageSource

    ns = "/sonoservo_test_api"
    pub = _Publisher(small_phantom, ns, ERR, robot=False)
    src = ROS2ImageSource(f"{ns}/image", pose_topic=f"{ns}/pose", desired_topic=f"{ns}/desired",
                          status_topic=f"{ns}/status", pixel_size=(0.6e-3, 0.5e-3), node_name="sonoservo_api_test",
                          ros_args=["-p", "probe_frame_id:=tip"])
    try:
        d = src.desired_frame(10.0)
        frames = [src.wait_frame(10.0) for _ in range(3)]
        src.publish_status("stopped", reason="converged", message="test")
        facts = src.facts()
    finally:
        src.close()
        pub.close()
    assert d.image.shape == (IMAGE[1], IMAGE[0]) and d.pose is None  # no PoseStamped of its stamp
    np.testing.assert_array_equal(d.image, pub.scene.render(pub.T_des).astype(np.float32))
    for f in frames:
        i = int(np.argmin(np.abs(np.array(pub.stamps) - f.timestamp)))
        assert f.timestamp == pytest.approx(pub.stamps[i], abs=1e-9) and f.timestamp_source == "sender"
        np.testing.assert_allclose(f.pose, pub.poses[i], atol=1e-9)  # the pose of the same stamp
        assert f.pose_matched and f.image.dtype == np.float32 and f.image.shape == (IMAGE[1], IMAGE[0])
        np.testing.assert_allclose(f.spacing, [0.6e-3, 0.5e-3])
    assert [f.index for f in frames] == sorted({f.index for f in frames})
    assert src.params["probe_frame_id"] == "tip"  # the ROS argument over the default
    assert facts["latency_s"]["frames"] == 3 and facts["images_received"] >= 3
    assert [s["state"] for s in pub.statuses][-1] == "stopped" and pub.statuses[-1]["reason"] == "converged"


def test_source_frames_without_stamps_take_their_arrival_time(ros2_loopback, small_phantom):
    from sonoservo.bridges.ros2_source import ROS2ImageSource

    ns = "/sonoservo_test_nostamp"
    pub = _Publisher(small_phantom, ns, ERR, robot=False, desired=False, zero_stamps=True)
    src = ROS2ImageSource(f"{ns}/image", pose_topic=f"{ns}/pose", desired_topic=None, status_topic=None,
                          pixel_size=(0.6e-3, 0.6e-3), node_name="sonoservo_nostamp_test")
    try:
        t0 = time.time()
        src.wait_frame(10.0)
        while src.latest_pose() is None and time.time() < t0 + 10.0:  # a frame takes the pose received before it
            src.wait_frame(10.0)
        frames = [src.wait_frame(10.0) for _ in range(3)]
        facts = src.facts()
    finally:
        src.close()
        pub.close()
    assert src.timestamp_source == "arrival"
    for f in frames:
        assert f.timestamp_source == "arrival" and t0 - 1.0 < f.timestamp < time.time()
        assert f.pose is not None and any(np.allclose(f.pose, T, atol=1e-9) for T in pub.poses)
    assert frames[0].timestamp < frames[1].timestamp < frames[2].timestamp
    assert facts["latency_s"] is None  # no stamp, no latency


def test_run_source_ros2_refuses_a_colour_stream_and_reports_a_silent_one(ros2_loopback, small_phantom, capsys):
    ns = "/sonoservo_test_rgb"
    pub = _Publisher(small_phantom, ns, ERR, encoding="rgb8", desired=False)
    try:
        rc = main(["run", "--source", "ros2", *_topics(ns), "--desired", "first", *LOOP_OPTS,
                   "--out", str(ros2_loopback / "rgb")])
    finally:
        pub.close()
    err = capsys.readouterr().err
    assert rc == 3, err
    assert f"'{ns}/image'" in err and "encoding 'rgb8' is not supported" in err and "Traceback" not in err
    assert pub.statuses and pub.statuses[-1]["state"] == "stopped" and pub.statuses[-1]["reason"] == "error"
    res = json.loads((ros2_loopback / "rgb" / "result.json").read_text())
    assert res["reason"] == "error" and "rgb8" in res["message"]
    # nobody publishes: no desired view (exit 2, the choices named), no first image (stale_image)
    rc = main(["run", "--source", "ros2", *_topics("/nobody"), *LOOP_OPTS, "--first-frame-timeout", "0.3",
               "--out", str(ros2_loopback / "none")])
    err = capsys.readouterr().err
    assert rc == 2 and "no sensor_msgs/Image on the desired-image topic '/nobody/desired'" in err, err
    assert "--desired first" in err and "Traceback" not in err
    rc = main(["run", "--source", "ros2", *_topics("/nobody"), "--desired", "first", *LOOP_OPTS,
               "--first-frame-timeout", "0.3", "--out", str(ros2_loopback / "none2")])
    err = capsys.readouterr().err
    assert rc == 1 and "stale_image" in err and "no new sensor_msgs/Image on '/nobody/image' within 0.3 s" in err, err
