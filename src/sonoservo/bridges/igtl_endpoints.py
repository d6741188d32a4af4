"""The two ends of an OpenIGTLink imaging set-up: the servo side's :class:`IGTLImageSource`
(frames and probe poses in, as :class:`IGTLFrame`) and the simulator side's
:class:`IGTLSimServerEndpoint` (frames out, commands in). Messages, names and units are
those of :mod:`sonoservo.bridges.igtl`; both run over an
:class:`~sonoservo.bridges.igtl_link.IGTLLink`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from sonoservo.bridges.igtl_link import IGTLLink
from sonoservo.bridges.igtl_wire import (
    _RAS_FROM_LPS,
    _TIME_TOL,
    DEFAULT_PORT,
    DESIRED_NAME,
    DESIRED_POSE_NAME,
    IMAGE_NAME,
    POSE_NAME,
    WRENCH_NAME,
    Command,
    IGTLError,
    _check_vec,
    decode_command,
    encode_wrench,
)

__all__ = ["IGTLFrame", "IGTLImageSource", "IGTLSimServerEndpoint", "LinkPeer", "ScenePublisher",
           "SCENE_DESIRED_NAME"]

log = logging.getLogger("sonoservo.bridges.igtl_link")

#: TRANSFORM of the desired probe pose published to 3D Slicer (:class:`ScenePublisher`)
SCENE_DESIRED_NAME = "DesiredProbe"


def centred_image_to_probe(W: int, H: int, sx: float, sy: float) -> np.ndarray:
    """Pixel (u, v, 0, 1) → the probe frame (m): x_p along u, y_p along v (depth), origin at the
    image centre (docs/MODEL.md §1)."""
    P = np.eye(4)
    P[0, 0], P[1, 1], P[0, 3], P[1, 3] = sx, sy, -sx * (W - 1) / 2, -sy * (H - 1) / 2
    return P


class LinkPeer:
    """The address and state of an object's OpenIGTLink ``link``
    (:class:`~sonoservo.bridges.igtl_link.IGTLLink`)."""

    link: IGTLLink

    @property
    def port(self) -> int:
        """TCP port (the server's own, or the one connected to)."""
        return self.link.port

    @property
    def host(self) -> str:
        return self.link.host

    @property
    def connected(self) -> bool:
        return self.link.connected

    def close(self) -> None:
        """Close the link."""
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------
# the servo side: frames in
# ---------------------------------------------------------------------------------------
@dataclass
class IGTLFrame:
    """One received B-mode frame (SI units).

    Attributes
    ----------
    image : float32 (nv, nu), indexed ``[v, u]``.
    spacing : (2,) m — (s_u, s_v), from the IMAGE matrix (or the source's override).
    timestamp : s, the sender's clock; the arrival time (``time.time()``) when the sender gives
        none (timestamp 0, as the official OpenIGTLink examples send): ``timestamp_source``
        says which (``"sender"`` or ``"arrival"``).
    index : int — count of IMAGE messages received by this link before this one (gaps
        between successive frames = frames the consumer skipped).
    message_id : the sender's frame counter (header v2 message id), or None.
    pose : (4, 4) m — T_reference_probe from TRANSFORM ``pose_name``, or None.
    pose_timestamp : timestamp of that TRANSFORM (equal to ``timestamp`` when paired exactly).
    image_to_reference : (4, 4) m per pixel — the IMAGE's ijk→world matrix (RAS), pixel
        (u, v, 0, 1) → reference frame.
    device_name : str.
    timestamp_source : ``"sender"`` or ``"arrival"``.
    arrival : s, ``time.time()`` when the message arrived (None: not known, e.g. a simulated
        frame); the live loop measures frame received → twist sent from it.
    """

    image: np.ndarray
    spacing: np.ndarray
    timestamp: float
    index: int
    message_id: int | None
    pose: np.ndarray | None
    pose_timestamp: float | None
    image_to_reference: np.ndarray
    device_name: str
    timestamp_source: str = "sender"
    arrival: float | None = None

    @property
    def pose_matched(self) -> bool:
        """Whether the pose carries the image's own timestamp."""
        return self.pose_timestamp is not None and abs(self.pose_timestamp - self.timestamp) <= _TIME_TOL


class IGTLImageSource(LinkPeer):
    """Client that receives frames (IMAGE) and probe poses (TRANSFORM) from PLUS, 3D Slicer
    or :class:`IGTLSimServerEndpoint`.

    Parameters
    ----------
    host, port : the OpenIGTLink server.
    image_name : IMAGE device name to accept (None: any).
    pose_name : TRANSFORM holding T_reference_probe (``"ProbeToReference"``), None for none.
    pixel_spacing : (s_u, s_v) m overriding the IMAGE's (PLUS sends 1 mm unless configured).
    connect_timeout : s (> 0).
    pose_wait : s to wait for the TRANSFORM with an image's timestamp once a pose stream exists.
    link : an existing :class:`IGTLLink` to share (then ``host``/``port`` are ignored).
    stall_timeout : s a message may stop half-way before the connection is given up.
    header_version : OpenIGTLink header version of what this client sends (1 or 2).

    With ``image_name`` None the IMAGE ``DesiredImage`` (a session's desired view, read by
    :meth:`desired_frame`) is not taken as a frame. When the connection ends (the server left,
    reset it, or sent bytes that are not OpenIGTLink), :meth:`wait_frame` raises
    :class:`IGTLError` saying what happened.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *, image_name: str | None = None,
                 pose_name: str | None = POSE_NAME, pixel_spacing=None, connect_timeout: float = 5.0,
                 pose_wait: float = 0.05, link: IGTLLink | None = None, stall_timeout: float = 5.0,
                 header_version: int = 1):
        self._owns = link is None
        self.link = (IGTLLink.connect(host, port, timeout=connect_timeout, stall_timeout=stall_timeout,
                                      header_version=header_version) if link is None else link)
        self.image_name = image_name
        self.pose_name = pose_name
        self.pose_wait = float(pose_wait)
        if pixel_spacing is not None:
            sp = _check_vec("pixel_spacing", pixel_spacing, 2)
            if np.any(sp <= 0):
                raise ValueError(f"pixel_spacing must be > 0 m, got {pixel_spacing!r}")
            self.pixel_spacing = sp
        else:
            self.pixel_spacing = None
        self._last_index: int | None = None
        self._exclude = () if image_name is not None else (DESIRED_NAME,)
        #: ``"sender"``, or ``"arrival"`` once an IMAGE came with timestamp 0 (None: no IMAGE yet)
        self.timestamp_source: str | None = None

    def _frame(self, message, index: int, wait_pose: bool, pose_name: str | None = None) -> IGTLFrame:
        img = np.asarray(message.image)
        if img.ndim == 4:
            if img.shape[3] != 1:
                raise IGTLError(f"IMAGE {message.device_name!r} has {img.shape[3]} components; grey levels expected")
            img = img[..., 0]
        M_mm = np.asarray(message.ijk_to_world_matrix, dtype=float)
        if img.ndim == 3 and img.shape[0] == 1:
            img2 = img[0]
            cu, cv = M_mm[:3, 0], M_mm[:3, 1]
        elif img.ndim == 3 and img.shape[2] == 1:
            # pyigtl's own 2-D convention: (H, W) packed as i = 1, j = W, k = H
            img2 = img[:, :, 0]
            cu, cv = M_mm[:3, 1], M_mm[:3, 2]
            M_mm = M_mm[:, [1, 2, 0, 3]]
        elif img.ndim == 2:
            img2 = img
            cu, cv = M_mm[:3, 0], M_mm[:3, 1]
        else:
            raise IGTLError(f"IMAGE {message.device_name!r} is a {img.shape} volume; one 2-D frame expected")
        if getattr(message, "world_coordinate_system", "ras") == "lps":
            M_mm = _RAS_FROM_LPS @ M_mm
        spacing = np.array([np.linalg.norm(cu), np.linalg.norm(cv)]) * 1e-3
        if self.pixel_spacing is not None:
            spacing = self.pixel_spacing.copy()
        image_to_ref = M_mm.copy()
        image_to_ref[:3, :] *= 1e-3
        ts = float(message.timestamp)
        pose = pose_ts = None
        pose_name = pose_name or self.pose_name
        wall, seq = getattr(message, "_sonoservo_arrival", (time.time(), None))
        if ts == 0.0:  # the sender gives no time: the arrival time, the pose received before it
            self._no_timestamp(message)
            got = None if pose_name is None or seq is None else self.link.transform_arrived_before(pose_name, seq)
            pose, pose_ts = (None, None) if got is None else (got[0], wall)
            ts, pose_name = wall, None
        elif self.timestamp_source is None:
            self.timestamp_source = "sender"
        if pose_name is not None:
            got = self.link.transform_at(pose_name, ts)
            if got is None and wait_pose and self.link.has_transform(pose_name):
                got = self.link.transform_at(pose_name, ts, timeout=self.pose_wait)
            if got is None and pose_name == self.pose_name:
                got = self.link.transform_before(pose_name, ts)
            if got is not None:
                pose, pose_ts = got
        mid = int(message.message_id) if getattr(message, "header_version", 1) >= 2 else None
        return IGTLFrame(np.ascontiguousarray(img2, dtype=np.float32), spacing, ts, index, mid,
                         pose, pose_ts, image_to_ref, message.device_name,
                         "arrival" if float(message.timestamp) == 0.0 else "sender", wall)

    def _no_timestamp(self, message) -> None:
        if self.timestamp_source != "arrival":
            self.timestamp_source = "arrival"
            log.info("OpenIGTLink server %s:%s: IMAGE %r carries no timestamp (0): each frame takes its "
                     "arrival time, and the TRANSFORM received just before it as its pose",
                     self.link.host, self.link.port, message.device_name)

    def latest(self) -> IGTLFrame | None:
        """The newest frame received (possibly one already returned: see ``index``), without
        waiting; None before the first one."""
        got = self.link.next_image(None, 0.0, self.image_name, exclude=self._exclude)
        if got is None:
            return None
        msg, idx = got
        self._last_index = idx if self._last_index is None else max(self._last_index, idx)
        return self._frame(msg, idx, wait_pose=False)

    def wait_frame(self, timeout: float = 1.0, newest: bool = True) -> IGTLFrame:
        """The newest frame not yet returned by this source (``newest=False``: the next one
        in order, as long as the link's ring still holds it), waiting up to ``timeout`` s;
        :class:`TimeoutError` if none arrives (saying what did), :class:`IGTLError` if the
        connection has ended (saying how)."""
        got = self.link.next_image(self._last_index, timeout, self.image_name, newest, self._exclude)
        if got is None:
            self._check_link()
            raise TimeoutError(f"no new IMAGE{'' if self.image_name is None else ' ' + repr(self.image_name)} "
                               f"from {self.link.host}:{self.link.port} within {timeout:g} s "
                               f"({self.link.pending()})")
        msg, idx = got
        self._last_index = idx
        return self._frame(msg, idx, wait_pose=True)

    def _check_link(self) -> None:
        if self.link.fault is not None and self.link.role == "client":
            raise IGTLError(f"the connection ended: {self.link.fault}")

    def desired_frame(self, timeout: float = 10.0, name: str = DESIRED_NAME) -> IGTLFrame:
        """The desired view the server sent on this connection (IMAGE ``name``, with its pose
        TRANSFORM ``DesiredToReference`` when sent), waiting up to ``timeout`` s; TimeoutError
        if it sent none (a scanner or PLUS server sends none: choose the desired image another
        way), :class:`IGTLError` if the connection ended."""
        got = self.link.next_image(None, timeout, name, newest=False)
        if got is None:
            self._check_link()
            raise TimeoutError(f"the server at {self.link.host}:{self.link.port} sent no IMAGE {name!r} "
                               f"(the desired view of this session) within {timeout:g} s ({self.link.pending()})")
        msg, idx = got
        return self._frame(msg, idx, wait_pose=True, pose_name=DESIRED_POSE_NAME)

    def latest_pose(self) -> np.ndarray | None:
        """Newest T_reference_probe (4×4, m) received, or None."""
        if self.pose_name is None:
            return None
        got = self.link.latest_transform(self.pose_name)
        return None if got is None else got[0]

    def send_pose(self, T, name: str = POSE_NAME, timestamp: float | None = None) -> bool:
        """Send a probe pose (commanded or measured, 4×4 m) as TRANSFORM ``name``."""
        return self.link.send_transform(name, T, timestamp)

    def close(self) -> None:
        """Close the link if this source made it."""
        if self._owns:
            self.link.close()


# ---------------------------------------------------------------------------------------
# the simulator side: frames out, commands in
# ---------------------------------------------------------------------------------------
class IGTLSimServerEndpoint(LinkPeer):
    """Server end of a simulated set-up: streams frames (TRANSFORM pose, then IMAGE) and
    receives commands. Create it in the main thread.

    Parameters
    ----------
    port : 0 for a free port (read ``.port``).
    image_name, pose_name : device names sent (``"Image"``, ``"ProbeToReference"``).
    """

    def __init__(self, port: int = 0, *, image_name: str = IMAGE_NAME, pose_name: str = POSE_NAME,
                 local_only: bool = True, iface: str | None = None, **link_kw):
        self.link = IGTLLink.serve(port, local_only=local_only, iface=iface, **link_kw)
        self.image_name = image_name
        self.pose_name = pose_name
        self._frame_id = 0

    @property
    def session(self) -> int:
        """Count of the clients accepted so far (the current one's number)."""
        return self.link.session

    def wait_client(self, timeout: float = 5.0) -> bool:
        """Wait up to ``timeout`` s for a client; True once one is connected."""
        return self.link.wait_connected(timeout)

    def send_frame(self, image, spacing, pose=None, timestamp: float | None = None,
                   frame_id: int | None = None, image_to_probe=None, desired: bool = False) -> bool:
        """Send one frame: TRANSFORM ``pose_name`` (T_reference_probe, m) then IMAGE with the
        same timestamp, its matrix placing the image in the reference frame.

        ``image`` [v, u]; ``spacing`` (s_u, s_v) m; ``image_to_probe`` (4×4, m per pixel)
        defaults to the centred probe frame (docs/MODEL.md §1). False (nothing sent) without a client.
        ``desired``: send it as the session's desired view instead (IMAGE ``DesiredImage``,
        TRANSFORM ``DesiredToReference``).
        """
        ts = time.time() if timestamp is None else float(timestamp)
        if frame_id is None:
            frame_id = self._frame_id
        self._frame_id = int(frame_id) + 1
        im = np.asarray(image)
        if im.ndim != 2:
            raise ValueError(f"image must be 2-D [v, u], got shape {im.shape}")
        H, W = im.shape
        sx, sy = _check_vec("spacing", spacing, 2)
        if image_to_probe is None:
            P = centred_image_to_probe(W, H, sx, sy)
        else:
            P = np.asarray(image_to_probe, dtype=float)
        if pose is not None:
            if not self.link.send_transform(DESIRED_POSE_NAME if desired else self.pose_name, pose, ts):
                return False
            M = np.asarray(pose, dtype=float) @ P
        else:
            M = P
        return self.link.send_image(im, (sx, sy), M, DESIRED_NAME if desired else self.image_name, ts, frame_id)

    def send_pose(self, T, timestamp: float | None = None) -> bool:
        """Send TRANSFORM ``pose_name`` alone (4×4, m)."""
        return self.link.send_transform(self.pose_name, T, timestamp)

    def send_wrench(self, w, frame: str = "probe", timestamp: float | None = None) -> bool:
        """Send STRING ``ProbeWrench`` (force N, torque N·m)."""
        return self.link.send_string(WRENCH_NAME, encode_wrench(w, frame), timestamp)

    def poll_commands(self) -> list[Command]:
        """Commands received since the last call, oldest first (none are lost to pyigtl)."""
        return [decode_command(m) for m in self.link.pop_messages()]

    def wait_command(self, timeout: float = 1.0) -> Command | None:
        """The oldest pending command, waiting up to ``timeout`` s; None if none came."""
        m = self.link.wait_message(timeout)
        return None if m is None else decode_command(m)


# ---------------------------------------------------------------------------------------
# a 3-D scene for 3D Slicer: the image in place, the probe and the desired pose
# ---------------------------------------------------------------------------------------
class ScenePublisher(LinkPeer):
    """Client that publishes the scene to 3D Slicer (an OpenIGTLinkIF connector in server
    mode at ``host:port``): per frame TRANSFORM ``ProbeToReference`` (the probe pose), IMAGE
    ``image_name`` whose matrix places the image in the reference (volume) frame, and TRANSFORM
    ``DesiredProbe`` (the desired pose), all in mm with the frame's timestamp.

    The IMAGE's matrix is OpenIGTLink's: columns i (along u), j (along v, depth) and k (the
    plane normal), each the unit axis times the pixel size, and the position of the image's
    centre pixel ((W−1)/2, (H−1)/2); pixel (u, v) is at ``pose · P · (u, v, 0, 1)`` with ``P``
    the centred pixel → probe map of docs/MODEL.md §1. The reference frame is sent as Slicer's
    RAS. Publishing never stops the caller: when Slicer leaves, one line says so and the
    following frames are not published (:attr:`lost`).
    """

    def __init__(self, host: str, port: int, *, connect_timeout: float = 5.0, header_version: int = 1,
                 image_name: str = IMAGE_NAME, pose_name: str = POSE_NAME, desired_name: str = SCENE_DESIRED_NAME):
        try:
            self.link = IGTLLink.connect(host, port, timeout=connect_timeout, header_version=header_version)
        except IGTLError as exc:
            raise IGTLError(f"3D Slicer (an OpenIGTLinkIF server connector) at {host}:{port}: {exc}") from None
        self.image_name, self.pose_name, self.desired_name = image_name, pose_name, desired_name
        self.published = 0
        self.lost = False

    def publish(self, image, spacing, pose, desired=None, timestamp: float | None = None,
                image_to_reference=None) -> bool:
        """Publish one frame: ``image`` [v, u], ``spacing`` (s_u, s_v) m, ``pose`` the probe
        pose T_reference_probe (4×4, m; None: only ``image_to_reference``, the pixel → reference
        map, 4×4 m per pixel), ``desired`` the desired pose (4×4 m or None). False once Slicer
        has left."""
        if self.lost:
            return False
        ts = time.time() if timestamp is None else float(timestamp)
        im = np.asarray(image)
        sx, sy = _check_vec("spacing", spacing, 2)
        if image_to_reference is None:
            if pose is None:
                raise ValueError("publish needs the probe pose or the image_to_reference matrix")
            image_to_reference = np.asarray(pose, float) @ centred_image_to_probe(im.shape[1], im.shape[0], sx, sy)
        ok = True
        if pose is not None:
            ok = self.link.send_transform(self.pose_name, pose, ts)
        ok = ok and self.link.send_image(im, (sx, sy), image_to_reference, self.image_name, ts, self.published)
        if ok and desired is not None:
            ok = self.link.send_transform(self.desired_name, desired, ts)
        if not ok:
            self.lost = True
            log.warning("3D Slicer at %s:%s: the connection ended (%s); the scene is no longer published",
                        self.link.host, self.link.port, self.link.fault or "no peer")
            return False
        self.published += 1
        return True
