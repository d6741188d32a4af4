"""OpenIGTLink bridge (through ``pyigtl``): images and probe poses in, commands out.

Wire protocol
-------------
Lengths are millimetres on the wire (OpenIGTLink, PLUS and 3D Slicer use mm) and metres in
this API; the conversion happens here and nowhere else.

From the imaging side (a PLUS server, or :class:`IGTLSimServerEndpoint`) to the servo side:

``IMAGE "Image"``
    One B-mode frame sent as a one-slice volume whose (k, j, i) axes are (1, v, u): ``i``
    runs along the columns u, ``j`` along the rows v (depth), so the receiver's ``[v, u]``
    array is the sender's. The message's ijk→world matrix carries the pixel spacing (column
    norms) and, from :class:`IGTLSimServerEndpoint`, the image's pose in the reference frame
    (PLUS's ``EmbeddedTransformToFrame``), so 3D Slicer shows the slice in place; it is sent
    as RAS (the frame of TRANSFORM messages). OpenIGTLink's matrix: the i, j, k axes scaled by
    the pixel size and the position of the image's centre pixel ((W−1)/2, (H−1)/2, 0).
``TRANSFORM "ProbeToReference"``
    The probe pose T_reference_probe (4×4, mm) with the same timestamp as the IMAGE it
    belongs to. :class:`IGTLImageSource` pairs them by timestamp (exact match first, waiting
    up to ``pose_wait`` for it: PLUS may send the TRANSFORM after the IMAGE; else the latest
    earlier pose, flagged by ``Frame.pose_timestamp``).
``IMAGE "DesiredImage"`` and ``TRANSFORM "DesiredToReference"`` (per connection)
    The desired view of a session and its probe pose (mm), sent once, first, on each client
    connection by :class:`~sonoservo.bridges.serve_sim.SimServer`;
    :meth:`IGTLImageSource.desired_frame` reads it (and never takes it as a stream frame), so
    a client's target is always the one its own connection received.
``STRING "ProbeWrench"`` (optional)
    JSON ``{"force_N": [fx, fy, fz], "torque_Nm": [tx, ty, tz], "frame": "probe"}``.

Header version, timestamps, CRC
-------------------------------
Messages are sent with header version 1 by default (what OpenIGTLink 1.x, PLUS-era peers and
every later release read); ``header_version=2`` (``--igtl-version 2``) sends OpenIGTLink 3's
extended header, whose message id carries the IMAGE's frame counter. A received message whose
body does not match its header's CRC-64 (ECMA-182, :func:`~sonoservo.bridges.igtl_wire.crc64`)
is dropped with one log line and counted (:attr:`IGTLLink.bad_crc`). A frame whose timestamp is
0 (the sender gives none, as the official OpenIGTLink example servers) takes its arrival time,
and the TRANSFORM received just before it as its pose (:attr:`IGTLFrame.timestamp_source`).

3D Slicer scene (:class:`~sonoservo.bridges.igtl_endpoints.ScenePublisher`, ``--slicer``)
---------------------------------------------------------------------------------------
A client of a Slicer OpenIGTLinkIF server connector: per frame ``TRANSFORM "ProbeToReference"``,
``IMAGE "Image"`` placed in the reference frame as above, and ``TRANSFORM "DesiredProbe"``, the
desired pose (docs/SLICER.md).

Commands, from the servo side to the imaging/robot side (the chosen command channel):

``STRING "ProbeVelocity"``
    A probe twist as JSON ``{"linear_mm_s": [vx, vy, vz], "angular_rad_s": [wx, wy, wz],
    "frame": "probe" | "base", "seq": n, "duration_s": dt | null}``. A STRING rather than a
    TRANSFORM because a twist is not a pose (a TRANSFORM would be drawn as one by Slicer) and
    the JSON says its units, its frame ("probe": docs/MODEL.md §1 body twist in F_p; "base": the same
    motion — velocity of the probe origin and angular velocity — expressed in the axes of the
    reference frame), a sequence number (gaps and reordering are visible) and how long it is
    meant to act (``duration_s``: the sender's control period, or null for "until the next
    command"). A zero twist means stop.
``TRANSFORM "TargetToReference"``
    Alternatively, a target probe pose T_reference_probe* (mm) for peers that move to poses
    (Slicer can send one). (OpenIGTLink device names hold at most 20 bytes, which rules out
    longer names such as "CommandedProbeToReference"; longer names are refused here.)

Connections
-----------
A connection is a session: a server drops what a previous client left, a client never
reconnects by itself. A peer that closes, resets, stalls in the middle of a message, or sends
bytes that are not OpenIGTLink (a header that is not one, a body over
:data:`~sonoservo.bridges.igtl_wire.MAX_BODY_BYTES`, a body that cannot be decoded) ends the
connection with one log line, and :attr:`IGTLLink.fault` says what was received from where.

Modules
-------
The wire format (names, units, the JSON of commands) is :mod:`sonoservo.bridges.igtl_wire`,
the connection with its lossless inbox (and the ``pyigtl`` pitfalls it handles)
:mod:`sonoservo.bridges.igtl_link`, the image source and the sim-server endpoint
:mod:`sonoservo.bridges.igtl_endpoints`; this module gathers their public names.
"""

from __future__ import annotations

from sonoservo.bridges import igtl_endpoints, igtl_link, igtl_wire
from sonoservo.bridges.igtl_endpoints import *  # noqa: F401,F403
from sonoservo.bridges.igtl_link import *  # noqa: F401,F403
from sonoservo.bridges.igtl_wire import *  # noqa: F401,F403

__all__ = [*igtl_wire.__all__, *igtl_link.__all__, *igtl_endpoints.__all__]
