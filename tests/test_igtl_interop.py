"""Interoperability with the official OpenIGTLink C++ library (Debian's ``libopenigtlink-dev``,
1.11, which reads header version 1 only): a receiver built on it decodes serve-sim's TRANSFORM
and IMAGE messages (CRC checked by the library, the image placed by its matrix), and
``sonoservo run`` servos on the frames of a server built on it that leaves the timestamps at 0
(as the library's example servers do).

The two programs are compiled here with ``g++ -I/usr/include/openigtlink ... -lOpenIGTLink``;
the tests skip, saying why, where the library or a compiler is absent (install with
``apt-get install libopenigtlink-dev g++``; CI does).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyigtl")

from sonoservo import se3  # noqa: E402
from sonoservo.cli import main  # noqa: E402

INCLUDE = Path("/usr/include/openigtlink")
ENV = dict(os.environ, NUMBA_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")

RECV_CXX = r'''// Receives N messages with the official OpenIGTLink library and prints what it decoded.
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include "igtlOSUtil.h"
#include "igtlMessageHeader.h"
#include "igtlImageMessage.h"
#include "igtlTransformMessage.h"
#include "igtlClientSocket.h"

int main(int argc, char* argv[]) {
  if (argc != 4) { std::fprintf(stderr, "usage: recv HOST PORT N\n"); return 2; }
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(argv[1], std::atoi(argv[2])) != 0) { std::printf("ERROR connect\n"); return 1; }
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  for (int n = 0; n < std::atoi(argv[3]); ) {
    header->InitPack();
    int r = socket->Receive(header->GetPackPointer(), header->GetPackSize());
    if (r != header->GetPackSize()) { std::printf("ERROR header %d\n", r); return 1; }
    header->Unpack();
    igtlUint32 sec, nsec;
    igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
    header->GetTimeStamp(ts);
    ts->GetTimeStamp(&sec, &nsec);
    if (std::strcmp(header->GetDeviceType(), "IMAGE") == 0) {
      igtl::ImageMessage::Pointer m = igtl::ImageMessage::New();
      m->SetMessageHeader(header);
      m->AllocatePack();
      socket->Receive(m->GetPackBodyPointer(), m->GetPackBodySize());
      int c = m->Unpack(1);
      int size[3]; float sp[3]; igtl::Matrix4x4 M;
      m->GetDimensions(size); m->GetSpacing(sp); m->GetMatrix(M);
      std::printf("IMAGE %s crc=%s type=%d size=%d,%d,%d spacing=%g,%g,%g", m->GetDeviceName(),
                  (c & igtl::MessageHeader::UNPACK_BODY) ? "ok" : "bad", m->GetScalarType(),
                  size[0], size[1], size[2], sp[0], sp[1], sp[2]);
      std::printf(" matrix=");
      for (int i = 0; i < 3; i++) for (int j = 0; j < 4; j++) std::printf("%s%.6g", (i || j) ? "," : "", M[i][j]);
      unsigned char* px = (unsigned char*) m->GetScalarPointer();
      std::printf(" first=%d ts=%u\n", (c & igtl::MessageHeader::UNPACK_BODY) ? px[0] : -1, sec);
    } else if (std::strcmp(header->GetDeviceType(), "TRANSFORM") == 0) {
      igtl::TransformMessage::Pointer m = igtl::TransformMessage::New();
      m->SetMessageHeader(header);
      m->AllocatePack();
      socket->Receive(m->GetPackBodyPointer(), m->GetPackBodySize());
      int c = m->Unpack(1);
      igtl::Matrix4x4 M; m->GetMatrix(M);
      std::printf("TRANSFORM %s crc=%s matrix=", m->GetDeviceName(), (c & igtl::MessageHeader::UNPACK_BODY) ? "ok" : "bad");
      for (int i = 0; i < 3; i++) for (int j = 0; j < 4; j++) std::printf("%s%.6g", (i || j) ? "," : "", M[i][j]);
      std::printf(" ts=%u\n", sec);
    } else {
      std::printf("OTHER %s\n", header->GetDeviceType());
      socket->Skip(header->GetBodySizeToRead(), 0);
    }
    std::fflush(stdout);
    n++;
  }
  socket->CloseSocket();
  return 0;
}
'''

ZERO_SERVER_CXX = r'''// An image server on the official OpenIGTLink library that, like its examples, leaves the
// timestamps at 0: the desired view (DesiredToReference, DesiredImage) then N frames
// (ProbeToReference, Image) of a W x H uint8 texture at 25 Hz.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include "igtlOSUtil.h"
#include "igtlImageMessage.h"
#include "igtlTransformMessage.h"
#include "igtlServerSocket.h"

static int send_frame(igtl::Socket* s, const char* pose, const char* image, int W, int H, double shift) {
  igtl::Matrix4x4 M; igtl::IdentityMatrix(M);
  igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
  t->SetDeviceName(pose); t->SetMatrix(M); t->SetTimeStamp(0, 0); t->Pack();
  if (!s->Send(t->GetPackPointer(), t->GetPackSize())) return 0;
  int size[3] = {W, H, 1}; float sp[3] = {0.6f, 0.6f, 0.6f}; int off[3] = {0, 0, 0};
  igtl::ImageMessage::Pointer m = igtl::ImageMessage::New();
  m->SetDimensions(size); m->SetSpacing(sp); m->SetScalarType(igtl::ImageMessage::TYPE_UINT8);
  m->SetDeviceName(image); m->SetSubVolume(size, off); m->AllocateScalars();
  unsigned char* px = (unsigned char*) m->GetScalarPointer();
  for (int v = 0; v < H; v++) for (int u = 0; u < W; u++) {
    double g = 128 + 50 * std::sin((u + shift) / 4.0) * std::cos(v / 5.0) + 20 * std::sin((u + v) / 3.0);
    px[v * W + u] = (unsigned char) (g < 0 ? 0 : g > 255 ? 255 : g);
  }
  m->SetMatrix(M); m->SetTimeStamp(0, 0); m->Pack();
  return s->Send(m->GetPackPointer(), m->GetPackSize());
}

int main(int argc, char* argv[]) {
  if (argc != 3) { std::fprintf(stderr, "usage: zero_server PORT N\n"); return 2; }
  igtl::ServerSocket::Pointer server = igtl::ServerSocket::New();
  if (server->CreateServer(std::atoi(argv[1])) < 0) { std::printf("ERROR listen\n"); return 1; }
  std::printf("listening\n"); std::fflush(stdout);
  igtl::Socket::Pointer s;
  for (int i = 0; i < 600 && !s.IsNotNull(); i++) s = server->WaitForConnection(100);
  if (!s.IsNotNull()) { std::printf("ERROR no client\n"); return 1; }
  send_frame(s, "DesiredToReference", "DesiredImage", 64, 64, 0.0);
  int n = std::atoi(argv[2]);
  for (int k = 0; k < n; k++) {
    if (!send_frame(s, "ProbeToReference", "Image", 64, 64, 0.3 * std::sin(k / 5.0))) break;
    igtl::Sleep(40);
  }
  s->CloseSocket();
  std::printf("done\n");
  return 0;
}
'''


def _why_not() -> str | None:
    if shutil.which("g++") is None:
        return "no C++ compiler (g++) to build against the official OpenIGTLink library"
    if not (INCLUDE / "igtlImageMessage.h").exists():
        return ("the official OpenIGTLink library is not installed (/usr/include/openigtlink is "
                "absent): apt-get install libopenigtlink-dev")
    return None


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    """{name: path} of the programs built on the official library (skip when it is absent)."""
    why = _why_not()
    if why:
        pytest.skip(why)
    d = tmp_path_factory.mktemp("igtl_official")
    out = {}
    for name, src in (("recv", RECV_CXX), ("zero_server", ZERO_SERVER_CXX)):
        (d / f"{name}.cxx").write_text(src)
        r = subprocess.run(["g++", "-O1", f"-I{INCLUDE}", str(d / f"{name}.cxx"), "-o", str(d / name),
                            "-lOpenIGTLink"], capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            pytest.skip(f"cannot build {name} against the official OpenIGTLink library: {r.stderr[-400:]}")
        out[name] = str(d / name)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _floats(text):
    return np.array([float(x) for x in text.split(",")])


def _fields(line):
    return dict(kv.split("=", 1) for kv in line.split()[2:])


def test_official_receiver_decodes_serve_sim_images_and_transforms(official):
    from sonoservo.bridges.serve_sim import SimServerConfig, SimServerProcess

    pose_mm_deg = (2.0, -3.0, 1.0, 5.0, -4.0, 10.0)
    pose = tuple(np.concatenate([np.array(pose_mm_deg[:3]) * 1e-3, np.deg2rad(pose_mm_deg[3:])]))
    W, H = 48, 32
    cfg = SimServerConfig(pose=pose, image_size=(W, H), max_frames=3, client_timeout=60.0, once=True)
    with SimServerProcess(cfg, phantom_size="small", start_timeout=180.0) as srv:
        # the desired view (TRANSFORM + IMAGE), then per frame ErrorToDesired, ProbeToReference, Image
        r = subprocess.run([official["recv"], "127.0.0.1", str(srv.port), "8"], capture_output=True,
                           text=True, timeout=120)
    lines = r.stdout.splitlines()
    assert r.returncode == 0 and len(lines) == 8, (r.returncode, r.stdout, r.stderr)
    kinds = [ln.split()[:2] for ln in lines]
    assert kinds[:2] == [["TRANSFORM", "DesiredToReference"], ["IMAGE", "DesiredImage"]], kinds
    assert kinds[2:5] == [["TRANSFORM", "ErrorToDesired"], ["TRANSFORM", "ProbeToReference"], ["IMAGE", "Image"]]
    assert all("crc=ok" in ln for ln in lines), lines
    f = _fields(lines[1])
    assert f["size"] == f"{W},{H},1" and f["type"] == "3"  # uint8, i along u, j along v
    np.testing.assert_allclose(_floats(f["spacing"])[:2], [0.6, 0.6], rtol=1e-5)
    M = _floats(f["matrix"]).reshape(3, 4)  # unit axes and the image centre, mm
    T = se3.pose_from_vector(np.asarray(pose))
    np.testing.assert_allclose(M[:, 0], T[:3, 0], atol=1e-5)
    np.testing.assert_allclose(M[:, 1], T[:3, 1], atol=1e-5)
    np.testing.assert_allclose(M[:, 3], T[:3, 3] * 1e3, atol=1e-3)  # the centre pixel is the probe origin
    Tm = _floats(_fields(lines[0])["matrix"]).reshape(3, 4)
    np.testing.assert_allclose(Tm[:, 3], T[:3, 3] * 1e3, atol=1e-3)


def test_run_servos_on_an_official_server_that_sends_timestamp_zero(official, tmp_path):
    port = _free_port()
    srv = subprocess.Popen([official["zero_server"], str(port), "150"], stdout=subprocess.PIPE, text=True)
    try:
        assert srv.stdout.readline().strip() == "listening"
        out = tmp_path / "run"
        rc = main(["run", "--igtl", f"127.0.0.1:{port}", "--roi-size", "30x30", "--smoothing", "1",
                   "--max-iter", "40", "--connect-timeout", "10", "--first-frame-timeout", "10",
                   "--stale-periods", "25", "--out", str(out), "--no-plots", "--quiet"])
        res = json.loads((out / "result.json").read_text())
    finally:
        srv.kill()
        srv.wait(10)
    assert res["reason"] != "stale_image" and res["iterations"] >= 20, res  # was 0 iterations
    assert res["frame_timestamps"].startswith("arrival") and res["bad_crc"] == 0, res
    assert rc in (0, 1), res
